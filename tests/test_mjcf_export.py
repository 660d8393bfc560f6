"""The MJCF export against our Newton model: sizes, kinematics, tendon lengths, the muscle mapping, stepping.

Reference: MuJoCo C (``mujoco`` 3.17) on the exported model; ours: the Newton model of one agent
(``build_model`` + ``Simulator`` on the Warp "cpu" device).
"""

import mujoco
import newton
import numpy as np
import pytest
import torch

from gaitwarp.kernels import hill
from gaitwarp.sim import mjcf_export
from gaitwarp.sim.builder import build_model
from gaitwarp.sim.muscle_layout import compute_anchors
from gaitwarp.sim.rotations import quat_to_matrix
from gaitwarp.sim.simulator import Simulator
from gaitwarp.sim.spec import JointType

_TOLERANCE = 1e-5
"""Kinematic agreement [m, rad-equivalent]: our Newton model is float32 (about 1e-7 relative at 2 m)."""

_SEED = 0


@pytest.fixture(scope="module")
def mjcf(spec):
    return mjcf_export.spec_to_mjcf(spec)


@pytest.fixture(scope="module")
def mj_model(mjcf):
    return mujoco.MjModel.from_xml_string(mjcf)


@pytest.fixture(scope="module")
def sim1(spec):
    return Simulator(build_model(spec, 1, device="cpu"))


def _hinge_limits(spec):
    """Lower and upper limits of every hinge DoF in our DoF order (the root's 6 DoF excluded)."""
    lower, upper = [], []
    for b in range(spec.body_count):
        jt = JointType(spec.joint_type[b])
        if jt == JointType.FREE:
            continue
        n = 3 if jt == JointType.BALL else 1
        lower += list(spec.joint_lower[b, :n])
        upper += list(spec.joint_upper[b, :n])
    return np.array(lower), np.array(upper)


def _random_pose(rng, lower, upper, spread=None):
    """(root p, root quat xyzw, hinge angles): angles uniform in the limits, or in [-spread, spread] clipped."""
    p = np.array([0.3, 1.0, -0.2]) + 0.1 * rng.standard_normal(3)
    quat = rng.standard_normal(4)
    quat /= np.linalg.norm(quat)
    if spread is None:
        angles = rng.uniform(lower, upper)
    else:
        angles = np.clip(rng.uniform(-spread, spread, lower.shape), lower, upper)
    return p, quat, angles


def _set_pose(sim, mj_model, mj_data, p, quat, angles):
    """Same pose in both: Newton joint_q = (p, quat xyzw, angles); MuJoCo qpos = (p, quat wxyz, angles)."""
    q = sim.torch("joint_q")
    q[0] = torch.tensor(np.concatenate([p, quat, angles]), dtype=torch.float32)
    newton.eval_fk(sim.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    mj_data.qpos[:] = np.concatenate([p, [quat[3], quat[0], quat[1], quat[2]], angles])
    mj_data.qvel[:] = 0.0
    mujoco.mj_fwdPosition(mj_model, mj_data)


def _blended_muscles(spec):
    anchors = compute_anchors(spec)
    starts = spec.muscle_waypoint_start
    return np.array([(anchors.body[starts[m]:starts[m + 1], 1] >= 0).any() for m in range(spec.muscle_count)])


def _waypoint_sites(spec, mj_model):
    """MuJoCo site id of every waypoint (sites are named ``<muscle>_<k>``)."""
    ids = np.empty(spec.waypoint_count, np.int64)
    starts = spec.muscle_waypoint_start
    for m in range(spec.muscle_count):
        for k, w in enumerate(range(starts[m], starts[m + 1])):
            ids[w] = mj_model.site(f"{spec.muscle_name[m]}_{k}").id
    return ids


def test_loads_with_expected_sizes(spec, mjcf, mj_model):
    m = mj_model
    assert m.nbody == 24  # world + 23
    assert m.njnt == 1 + 14 * 3 + 8 == 51
    assert m.nv == 56 and m.nq == 57
    assert m.ntendon == 304 and m.nu == 304 and m.na == 304
    assert m.nsite == spec.waypoint_count
    np.testing.assert_allclose(m.body_mass.sum(), 72.9, rtol=1e-12)
    np.testing.assert_allclose(m.opt.timestep, 1.0 / 480.0, rtol=1e-10)
    np.testing.assert_array_equal(m.opt.gravity, [0.0, -9.81, 0.0])
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # MuJoCo's body order is ours, so its DoF order is ours (DoFs follow bodies in both).
    assert [m.body(i).name for i in range(1, m.nbody)] == spec.body_name
    # Only foot boxes and the plane can collide, never two feet.
    for g in range(m.ngeom):
        body = m.geom_bodyid[g]
        if body == 0:
            assert (m.geom_contype[g], m.geom_conaffinity[g]) == (1, 0)
        elif spec.body_contact[body - 1]:
            assert (m.geom_contype[g], m.geom_conaffinity[g]) == (0, 1)
        else:
            assert (m.geom_contype[g], m.geom_conaffinity[g]) == (0, 0)
    np.testing.assert_allclose(m.geom_friction[:, 0], mjcf_export.FOOT_FRICTION)
    # Explicit lengthranges survive compilation (mode="none": the compiler does not recompute them).
    assert '<lengthrange mode="none"' in mjcf
    assert np.all(m.actuator_lengthrange[:, 1] > m.actuator_lengthrange[:, 0])


def test_loads_in_mujoco_warp(mj_model):
    import mujoco_warp
    import warp as wp

    with wp.ScopedDevice("cpu"):
        mjw_model = mujoco_warp.put_model(mj_model)
    assert mjw_model.nu == 304 and mjw_model.ntendon == 304


def test_write_mjcf_is_atomic_and_loadable(spec, mjcf, tmp_path):
    path = tmp_path / "gaitwarp.xml"
    mjcf_export.write_mjcf(spec, path)
    assert path.read_text() == mjcf
    assert [p.name for p in tmp_path.iterdir()] == ["gaitwarp.xml"]  # no temporary file left behind
    assert mujoco.MjModel.from_xml_path(str(path)).nu == 304


def test_coordinates_follow_newton_layout(spec, mj_model, sim1):
    """Each body's first MuJoCo coordinate sits at Newton's joint_q_start (+0: the free joint is 7 in both)."""
    q_start = sim1.model.joint_q_start.numpy()[:spec.body_count]
    for b in range(spec.body_count):
        jnt = mj_model.body_jntadr[b + 1]
        assert mj_model.jnt_qposadr[jnt] == q_start[b], spec.body_name[b]
        assert mj_model.body_jntnum[b + 1] == {0: 1, 1: 3, 2: 1}[int(spec.joint_type[b])]


def test_standing_zero_pose_matches_newton(spec, mj_model, sim1):
    """qpos0 is our standing pose: lowered so the lowest foot-box corner touches y = 0, like the builder's."""
    sim1.reset()
    q0 = sim1.torch("joint_q")[0].numpy()
    np.testing.assert_allclose(mj_model.qpos0[:3], q0[:3], atol=_TOLERANCE)
    np.testing.assert_allclose(mj_model.qpos0[7:], 0.0)
    d = mujoco.MjData(mj_model)
    mujoco.mj_fwdPosition(mj_model, d)
    body_q = sim1.torch("body_q")[0].numpy()
    np.testing.assert_allclose(d.xpos[1:], body_q[:, :3], atol=_TOLERANCE)


def test_kinematics_match_newton_at_random_poses(spec, mj_model, sim1):
    """Body frames after newton.eval_fk and mujoco.mj_kinematics agree (D6 = three hinges, intrinsic x, y, z)."""
    rng = np.random.default_rng(_SEED)
    lower, upper = _hinge_limits(spec)
    d = mujoco.MjData(mj_model)
    worst = 0.0
    for _ in range(5):
        _set_pose(sim1, mj_model, d, *_random_pose(rng, lower, upper))
        body_q = sim1.torch("body_q")[0].numpy().astype(np.float64)
        np.testing.assert_allclose(d.xpos[1:], body_q[:, :3], atol=_TOLERANCE)
        # Compare rotation matrices (quaternions are defined up to sign).
        rot_newton = quat_to_matrix(body_q[:, 3:])
        rot_mujoco = d.xmat[1:].reshape(-1, 3, 3)
        np.testing.assert_allclose(rot_mujoco, rot_newton, atol=_TOLERANCE)
        worst = max(worst, np.abs(d.xpos[1:] - body_q[:, :3]).max(), np.abs(rot_mujoco - rot_newton).max())
    print(f"max body frame difference: {worst:.2e}")
    sim1.reset()


def test_tendon_lengths_match_muscle_paths(spec, mj_model, sim1):
    """Zero pose: every tendon equals our path. Random poses: single-body paths exactly; blended ones within the
    bound their site offsets allow."""
    d = mujoco.MjData(mj_model)
    sim1.reset()
    mujoco.mj_fwdPosition(mj_model, d)
    np.testing.assert_allclose(d.ten_length, sim1.torch("length")[0].numpy(), atol=_TOLERANCE)

    blended = _blended_muscles(spec)
    assert 0 < blended.sum() < spec.muscle_count
    sites = _waypoint_sites(spec, mj_model)
    starts = spec.muscle_waypoint_start
    rng = np.random.default_rng(_SEED + 1)
    lower, upper = _hinge_limits(spec)
    worst = {}
    for spread in (0.1, None):  # gait-like angles (|q| <= 0.1 rad), then anywhere within the limits
        worst[spread] = 0.0
        for _ in range(5):
            _set_pose(sim1, mj_model, d, *_random_pose(rng, lower, upper, spread))
            ours = sim1.torch("length")[0].numpy().astype(np.float64)
            waypoints = sim1.torch("waypoint_world")[0].numpy().astype(np.float64)
            offset = np.linalg.norm(d.site_xpos[sites] - waypoints, axis=1)
            diff = np.abs(d.ten_length - ours)
            np.testing.assert_allclose(d.ten_length[~blended], ours[~blended], atol=_TOLERANCE)
            # Moving a polyline vertex by delta changes each of its (at most two) segments by at most delta.
            bound = np.array([2.0 * offset[starts[m]:starts[m + 1]].sum() for m in range(spec.muscle_count)])
            assert np.all(diff <= bound + _TOLERANCE)
            worst[spread] = max(worst[spread], diff[blended].max())
    print(f"blended tendons, max |L_mujoco - L_ours|: {1e3 * worst[0.1]:.1f} mm at |q| <= 0.1 rad, "
          f"{1e3 * worst[None]:.1f} mm anywhere within the joint limits")
    sim1.reset()


def _mujoco_force_length(l_norm, lmin, lmax):
    """MuJoCo's active force-length curve (mju_muscleGainLength), for checking the exported parameters."""
    a, b = 0.5 * (lmin + 1.0), 0.5 * (1.0 + lmax)
    x = np.select([l_norm <= a, l_norm <= 1.0, l_norm <= b],
                  [(l_norm - lmin) / (a - lmin), (1.0 - l_norm) / (1.0 - a), (l_norm - 1.0) / (b - 1.0)],
                  (lmax - l_norm) / (lmax - b))
    f = np.where((l_norm <= a) | (l_norm > b), 0.5 * x * x, 1.0 - 0.5 * x * x)
    return np.where((l_norm < lmin) | (l_norm > lmax), 0.0, f)


def test_muscle_mapping_matches_our_fibre_length_and_peak_force(spec, mj_model, sim1):
    """MuJoCo's normalised fibre length is ours; its peak active force is f0; at full activation in the zero pose
    its force is -f0 FL_mujoco(l~) (no passive force: every l~ <= 1 there)."""
    m, d = mj_model, mujoco.MjData(mj_model)
    sim1.reset()
    d.ctrl[:] = 1.0
    d.act[:] = 1.0
    mujoco.mj_forward(m, d)
    lr = m.actuator_lengthrange
    r0, r1 = m.actuator_gainprm[:, 0], m.actuator_gainprm[:, 1]
    l_opt = (lr[:, 1] - lr[:, 0]) / (r1 - r0)
    # mju_muscleGain: l~ = range[0] + (L - lengthrange[0]) / L0.
    l_norm_mujoco = r0 + (d.actuator_length - lr[:, 0]) / l_opt
    length = sim1.torch("length")[0].numpy().astype(np.float64)
    l_mt0 = sim1.msm.muscles.muscle_l_mt0.numpy()[0].astype(np.float64)
    l_norm_ours = (length / l_mt0 - spec.muscle_lt) / spec.muscle_lm
    np.testing.assert_allclose(l_norm_mujoco, l_norm_ours, atol=_TOLERANCE)
    np.testing.assert_allclose(l_opt, spec.muscle_lm * l_mt0, rtol=_TOLERANCE)
    assert l_norm_ours.max() <= 1.0 + _TOLERANCE

    f0 = spec.muscle_f0 * np.cos(spec.muscle_pennation)
    gainprm = m.actuator_gainprm[:, :9]
    np.testing.assert_allclose(gainprm[:, 2], f0)
    for i in range(m.nu):
        # At l~ = 1 and zero velocity MuJoCo's active force is the peak, -f0.
        at_optimum = lr[i, 0] + (1.0 - r0[i]) * l_opt[i]
        gain = mujoco.mju_muscleGain(at_optimum, 0.0, lr[i], m.actuator_acc0[i], gainprm[i])
        np.testing.assert_allclose(gain, -f0[i], rtol=1e-12, err_msg=spec.muscle_name[i])
    lmin, lmax = gainprm[:, 4], gainprm[:, 5]
    expected = -f0 * _mujoco_force_length(l_norm_ours, lmin, lmax)
    np.testing.assert_allclose(d.actuator_force, expected, rtol=1e-6, atol=1e-6 * f0.max())
    # MuJoCo's curve differs in shape from our Gaussian; report by how much at these lengths.
    ours = hill.hill_curves_numpy(l_norm_ours, np.zeros_like(l_norm_ours))["f_active"]
    shape_gap = np.abs(-d.actuator_force / f0 - ours)
    print(f"zero pose, full activation: |F_mujoco - F_ours| / f0 <= {shape_gap.max():.3f} "
          f"(l~ in [{l_norm_ours.min():.2f}, {l_norm_ours.max():.2f}])")
    # Activation time constants and velocity scale are ours.
    np.testing.assert_allclose(m.actuator_dynprm[:, :2], [[hill.TAU_ACT, hill.TAU_DEACT]] * m.nu)
    np.testing.assert_allclose(gainprm[:, 6], hill.MAX_CONTRACTION_VELOCITY)


def test_joint_limits_follow_newton(spec, mj_model, sim1):
    """Hinge ranges, armature, damping and the limit solref are what SolverMuJoCo gives our Newton joints."""
    newton_model = sim1.solver.mjw_model
    # The root's range is unused (free joint); compare the hinges.
    np.testing.assert_allclose(mj_model.jnt_range[1:], newton_model.jnt_range.numpy()[0][1:], atol=1e-6)
    np.testing.assert_allclose(mj_model.jnt_solref[1:], newton_model.jnt_solref.numpy()[0][1:], rtol=1e-4)
    np.testing.assert_allclose(mj_model.dof_armature[6:], newton_model.dof_armature.numpy()[0][6:], rtol=1e-6)
    np.testing.assert_allclose(mj_model.dof_damping, newton_model.dof_damping.numpy()[0], rtol=1e-6)


def test_standing_for_half_a_second_with_zero_control(spec, mj_model):
    """mj_step, limp (zero control): finite, the feet keep touching the ground and nothing sinks into it.

    The limp body collapses (the pelvis drops by half a metre), so only the feet's contact is checked: every
    foot box's lowest corner stays between -5 mm (less than half the thinnest foot box, 11.9 mm: nothing
    falls through) and +2 cm (no foot lifts off) of the plane.
    """
    m, d = mj_model, mujoco.MjData(mj_model)
    mujoco.mj_forward(m, d)
    feet = [g for g in range(m.ngeom) if m.geom_conaffinity[g] == 1]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)

    def lowest_corners():
        return np.array([(d.geom_xpos[g] + (signs * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T)[:, 1].min()
                         for g in feet])

    np.testing.assert_allclose(lowest_corners().min(), 0.0, atol=1e-9)
    feet_bodies = 1 + np.flatnonzero(spec.body_contact)
    start = d.xpos[feet_bodies].copy()
    low, high = np.inf, -np.inf
    for _ in range(int(round(0.5 / m.opt.timestep))):
        mujoco.mj_step(m, d)
        corners = lowest_corners()
        low, high = min(low, corners.min()), max(high, corners.max())
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    assert low > -5e-3, low
    assert high < 2e-2, high
    # The feet stay where they stood (no sliding or tipping over).
    assert np.abs(d.xpos[feet_bodies] - start)[:, [0, 2]].max() < 2e-2
    assert d.xpos[1, 1] > 0.2  # the pelvis is above the feet
