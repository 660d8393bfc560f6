"""Muscle paths and moment arms against independent references (finite differences, Newton's FK, statics)."""

import newton
import numpy as np
import pytest
import torch
import warp as wp

from gaitwarp.kernels import muscle_force
from gaitwarp.sim.builder import build_model
from gaitwarp.sim.simulator import Simulator
from gaitwarp.sim.spec import JointType

# Central differences in float32 with h = 5e-3 rad: truncation ~ L''' h^2 / 6 (~1e-6 m) plus rounding
# of a few ulps of L over 2h (~3e-5 m for 1 m paths); moment arms are 1e-3 .. 1e-1 m.
FD_STEP = 5e-3
FD_ATOL = 1e-4


def _random_poses(spec, count, rng, amplitude=0.5):
    """Joint angles uniform in the limits shrunk to +-amplitude rad (coords without the free root), [count, C-7]."""
    lo, hi = [], []
    for b in range(1, spec.body_count):
        n = spec.joint_dof_count[b]
        lo += list(np.maximum(spec.joint_lower[b, :n], -amplitude))
        hi += list(np.minimum(spec.joint_upper[b, :n], amplitude))
    return rng.uniform(lo, hi, size=(count, len(lo)))


@pytest.fixture(scope="module")
def fd_setup(spec):
    """One model whose agents are a base pose and its +-h perturbations of each non-root DoF, for 3 poses."""
    rng = np.random.default_rng(7)
    D = spec.dof_count
    rot_dofs = D - 6
    poses = _random_poses(spec, 3, rng)
    agents = []
    for base in poses:
        agents.append(base)
        for d in range(rot_dofs):
            for sign in (1.0, -1.0):
                q = base.copy()
                q[d] += sign * FD_STEP
                agents.append(q)
    agents = np.array(agents)
    msm = build_model(spec, len(agents), device="cpu")
    sim = Simulator(msm)
    q = sim.torch("joint_q")
    q[:, 7:] = torch.as_tensor(agents, dtype=torch.float32)
    newton.eval_fk(msm.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    sim.eval_jacobians()
    return msm, sim, len(poses), rot_dofs


def _dense_jt(msm, moment_arm_row):
    lay = msm.moment_arm_layout
    dense = np.zeros((msm.muscle_count, msm.dof_count))
    dense[lay.entry_muscle, lay.entry_dof] = moment_arm_row
    return dense


def test_moment_arms_equal_minus_dl_dq(fd_setup):
    msm, sim, pose_count, rot_dofs = fd_setup
    length = sim.torch("length").numpy().astype(np.float64)
    arm = sim.torch("moment_arm").numpy()
    stride = 1 + 2 * rot_dofs
    checked = 0
    for p in range(pose_count):
        base = p * stride
        jt = _dense_jt(msm, arm[base])
        plus = length[base + 1: base + stride: 2]
        minus = length[base + 2: base + stride: 2]
        fd = -(plus - minus) / (2 * FD_STEP)  # [rot_dofs, muscles]
        np.testing.assert_allclose(jt[:, 6:], fd.T, atol=FD_ATOL, err_msg=f"pose {p}")
        checked += np.count_nonzero(np.abs(fd) > 1e-3)
    # The comparison must cover many real moment arms, not only zeros.
    assert checked > 1000


def test_sparse_structure_covers_every_nonzero_moment_arm(fd_setup):
    msm, sim, pose_count, rot_dofs = fd_setup
    length = sim.torch("length").numpy().astype(np.float64)
    lay = msm.moment_arm_layout
    in_structure = np.zeros((msm.muscle_count, msm.dof_count), bool)
    in_structure[lay.entry_muscle, lay.entry_dof] = True
    stride = 1 + 2 * rot_dofs
    fd = -(length[1:stride:2] - length[2:stride:2]) / (2 * FD_STEP)
    outside = np.abs(fd.T[~in_structure[:, 6:]])
    assert outside.max() < FD_ATOL
    assert lay.entry_dof.size < 0.1 * msm.muscle_count * msm.dof_count


def test_path_velocity_is_the_length_rate(spec):
    """dL/dt from body velocities equals the change of L over a short time of rigid motion with those velocities."""
    rng = np.random.default_rng(3)
    msm = build_model(spec, 2, device="cpu")
    sim = Simulator(msm)
    q, qd = sim.torch("joint_q"), sim.torch("joint_qd")
    q[:, 7:] = torch.as_tensor(_random_poses(spec, 2, rng), dtype=torch.float32)
    qd[:] = torch.as_tensor(rng.uniform(-1.0, 1.0, size=qd.shape), dtype=torch.float32)
    h = 1e-3
    q_next = q.clone()
    # Advance every coordinate by qd * h (the free joint's velocity is not a coordinate rate: keep it still).
    qd[:, :6] = 0.0
    q_next[:, 7:] += h * qd[:, 6:]
    newton.eval_fk(msm.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    l0, v0 = sim.torch("length").clone(), sim.torch("velocity").clone()
    q[:] = q_next
    newton.eval_fk(msm.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    l1, v1 = sim.torch("length"), sim.torch("velocity")
    fd = (l1 - l0) / h
    np.testing.assert_allclose(0.5 * (v0 + v1).numpy(), fd.numpy(), atol=2e-3, rtol=1e-2)


def test_muscle_is_an_internal_force(spec):
    """Each muscle alone puts zero net force and zero net moment on the whole body (any pose)."""
    rng = np.random.default_rng(11)
    msm = build_model(spec, 1, device="cpu")
    sim = Simulator(msm)
    sim.torch("joint_q")[0, 7:] = torch.as_tensor(_random_poses(spec, 1, rng)[0], dtype=torch.float32)
    newton.eval_fk(msm.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    M, B = msm.muscle_count, msm.body_count
    mm, ms = msm.muscles, sim.muscle_state
    # One "agent" per muscle, each with only that muscle at 1000 N.
    anchor_world = wp.array(np.repeat(ms.anchor_world.numpy(), M, axis=0), dtype=wp.vec3, device="cpu")
    pull = wp.array(np.repeat(ms.waypoint_pull.numpy(), M, axis=0), dtype=wp.vec3, device="cpu")
    body_q = wp.array(np.tile(sim.state.body_q.numpy(), (M, 1)), dtype=wp.transform, device="cpu")
    body_com = wp.array(np.tile(msm.model.body_com.numpy(), (M, 1)), dtype=wp.vec3, device="cpu")
    tension = wp.array(1000.0 * np.eye(M, dtype=np.float32), dtype=float, device="cpu")
    body_f = wp.zeros(M * B, dtype=wp.spatial_vector, device="cpu")
    wp.launch(muscle_force.apply_muscle_tension, dim=(M, M), device="cpu",
              inputs=[B, body_com, mm.muscle_waypoint_start, mm.anchor_body, mm.anchor_weight, body_q, anchor_world,
                      pull, tension], outputs=[body_f])
    f = body_f.numpy().reshape(M, B, 6).astype(np.float64)
    com = body_q.numpy().reshape(M, B, 7)[:, :, :3]
    net_force = f[:, :, :3].sum(1)
    net_moment = (f[:, :, 3:] + np.cross(com, f[:, :, :3])).sum(1)  # about the world origin
    assert np.abs(f).max() > 100.0
    np.testing.assert_allclose(net_force, 0.0, atol=2e-3)
    np.testing.assert_allclose(net_moment, 0.0, atol=2e-3)


def test_body_wrenches_give_the_jt_generalized_forces(fd_setup, spec):
    """Applied muscle wrenches, mapped onto each DoF axis, equal J^T tension (the two kernels agree)."""
    msm, sim, _, _ = fd_setup
    sim.torch("muscle_excitation")[:] = 0.3
    sim.eval_muscles()
    sim.eval_jacobians()
    sim.advance_activation()
    sim.apply_muscle_forces()
    a = 0
    body_f = wp.to_torch(sim.muscle_body_wrenches()).view(msm.agent_count, msm.body_count, 6)[a].numpy().astype(np.float64)
    body_q = sim.torch("body_q")[a].numpy().astype(np.float64)
    axes = sim.torch("dof_axis")[a].numpy()
    origins = sim.torch("dof_origin")[a].numpy()
    tension = sim.torch("tension")[a].numpy()
    jt = _dense_jt(msm, sim.torch("moment_arm")[a].numpy())
    tau_jt = jt.T @ tension
    masks = msm.muscles.body_ancestor_mask.numpy()
    dof_body = msm.moment_arm_layout.dof_body
    tau_wrench = np.zeros(msm.dof_count)
    for d in range(6, msm.dof_count):
        for b in range(msm.body_count):
            if (masks[b] >> dof_body[d]) & 1:
                torque_about_origin = body_f[b, 3:] + np.cross(body_q[b, :3] - origins[d], body_f[b, :3])
                tau_wrench[d] += axes[d] @ torque_about_origin
    assert np.abs(tau_jt).max() > 10.0
    np.testing.assert_allclose(tau_wrench[6:], tau_jt[6:], atol=1e-2, rtol=1e-4)
    # What the step applies: joint_f = J^T tension, nothing on the free root.
    joint_f = wp.to_torch(sim.control.joint_f).view(msm.agent_count, -1)[a].numpy()
    np.testing.assert_allclose(joint_f, tau_jt, atol=1e-3, rtol=1e-5)
    np.testing.assert_array_equal(joint_f[:6], 0.0)
    # J^T A and J^T P split the same generalized force.
    jta = _dense_jt(msm, sim.torch("jta")[a].numpy())
    act = sim.torch("activation")[a].numpy()
    np.testing.assert_allclose(jta.T @ act + sim.torch("jtp")[a].numpy(), tau_jt, atol=1e-2, rtol=1e-4)


def test_waypoints_at_zero_pose_match_the_source(spec, source_spec):
    """At the (grounded) zero pose every waypoint is at its source position, up to the common ground offset."""
    msm = build_model(spec, 1, device="cpu")
    sim = Simulator(msm)
    w = sim.torch("waypoint_world")[0].numpy().astype(np.float64)
    root = sim.torch("body_q")[0, 0, :3].numpy().astype(np.float64)
    offset = root - source_spec.body_xform[0, :3]
    assert abs(offset[0]) < 1e-7 and abs(offset[2]) < 1e-7 and -0.02 < offset[1] < 0.0
    np.testing.assert_allclose(w, source_spec.waypoint_position + offset, atol=2e-6)
    # Joint types: the free root, 14 three-axis joints and 8 hinges.
    assert list(np.bincount(spec.joint_type)) == [1, 14, 8]
    assert JointType(spec.joint_type[0]) == JointType.FREE
