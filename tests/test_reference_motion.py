"""The reference gait cycle: retargeting checks against the BVH, cyclicity, symmetry, velocities, condition
scaling, the batched torch lookup, and the pose in a Newton model (feet on the ground)."""

import math
from pathlib import Path

import newton
import numpy as np
import pytest
import torch

from gaitwarp.sim.builder import build_model
from gaitwarp.sim.bvh import axis_rotation, read_bvh
from gaitwarp.sim.conditions import ConditionLayout, Conditions
from gaitwarp.sim.rotations import quat_to_matrix
from gaitwarp.sim.reference_motion import (TOE_BVH, ReferenceMotion, body_transforms, coordinate_layout,
                                           euler_xyz_to_matrix, foot_corners, leg_scale, matrix_to_euler_xyz,
                                           matrix_to_quat, matrix_to_rotvec, mirror_body_map, mirror_joint_q,
                                           retarget_frames, rotation_angle, rotvec_to_matrix, standing_root_height)
from gaitwarp.sim.simulator import Simulator

WALK = Path(__file__).resolve().parents[1].parent / "shared" / "model" / "walk.bvh"
FRAMES = 132
HALF = FRAMES // 2
BLEND = 12
"""from_bvh's default blend_frames: the last 12 frames are blended into the first."""

_TOLERANCE = 1e-5
"""float32 lookup against the float64 samples."""


@pytest.fixture(scope="module")
def bvh():
    return read_bvh(WALK, scale=0.01)


@pytest.fixture(scope="module")
def ref(spec):
    return ReferenceMotion.from_bvh(spec, WALK)


@pytest.fixture(scope="module")
def raw(spec, bvh):
    return retarget_frames(spec, bvh)


def _coord(spec, body, k=0):
    return int(coordinate_layout(spec)[0][spec.body_index(body)]) + k


def _dof(spec, body, k=0):
    return int(coordinate_layout(spec)[1][spec.body_index(body)]) + k


def _unblended(n):
    """Frames whose value and half-cycle partner both lie outside the blended end of the file."""
    return n < FRAMES - BLEND and (n + HALF) % FRAMES < FRAMES - BLEND


# --- rotations ------------------------------------------------------------------------------------------

def test_euler_xyz_round_trip_and_gimbal():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-1.5, 1.5, (200, 3))
    np.testing.assert_allclose(matrix_to_euler_xyz(euler_xyz_to_matrix(angles)), angles, atol=1e-10)
    # Rx Ry Rz written out from the three axis rotations.
    a = angles[7]
    np.testing.assert_allclose(euler_xyz_to_matrix(a), axis_rotation(0, a[0]) @ axis_rotation(1, a[1]) @ axis_rotation(2, a[2]))
    # Gimbal lock (a1 = +-90 deg): the decomposition still rebuilds the rotation.
    for a1 in (math.pi / 2, -math.pi / 2):
        r = euler_xyz_to_matrix(np.array([0.3, a1, -0.4]))
        e = matrix_to_euler_xyz(r)
        assert np.all(np.isfinite(e)) and e[2] == 0.0
        np.testing.assert_allclose(euler_xyz_to_matrix(e), r, atol=1e-7)


def test_quaternion_and_rotation_vector_round_trips():
    rng = np.random.default_rng(1)
    quat = rng.normal(size=(500, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    quat[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # every branch of Shepperd's method
    rot = quat_to_matrix(quat)
    back = matrix_to_quat(rot)
    assert np.all(back[:, 3] >= 0.0)
    np.testing.assert_allclose(quat_to_matrix(back), rot, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(back * quat, 1)), 1.0, atol=1e-12)
    small = rot[np.abs(rotation_angle(rot)) < 3.0]
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(small)), small, atol=1e-9)
    np.testing.assert_allclose(rotation_angle(euler_xyz_to_matrix(np.array([0.0, 0.0, 1e-9]))), 1e-9, rtol=1e-6)


# --- retargeting ----------------------------------------------------------------------------------------

def test_retarget_reproduces_bvh_orientations(spec, bvh, raw):
    """Every body following a BVH joint gets its world orientation (the world turned by the heading yaw):
    exactly for ball joints, up to the hinge residuals of revolute joints on the way."""
    q, info = raw
    rot_g, pos_g = bvh.global_transforms()
    world = axis_rotation(1, info["heading"])
    body_rot, _ = body_transforms(spec, q)
    chain = body_rot @ np.swapaxes(quat_to_matrix(spec.body_xform[:, 3:]), -1, -2)[None]
    for b, name in enumerate(spec.body_name):
        if not spec.joint_bvh[b]:
            continue
        target = world @ rot_g[:, bvh.joint_index(spec.joint_bvh[b])]
        err = np.degrees(rotation_angle(np.swapaxes(chain[:, b], -1, -2) @ target))
        # Allowed: the hinge residuals of the revolute joints on the path to the root (knee for the talus).
        allowed = np.zeros(bvh.frame_count)
        a = b
        while a > 0:
            allowed += info["residual"].get(spec.body_name[a], 0.0)
            a = int(spec.body_parent[a])
        assert np.all(err <= allowed + 1e-6), (name, err.max(), allowed.max())
    # Root path: starts at x = z = 0 and walks along +z; height = BVH hip height x the height scale.
    np.testing.assert_allclose(q[0, [0, 2]], 0.0, atol=1e-12)
    assert q[-1, 2] > 1.3 and abs(q[-1, 0]) < 0.05
    hips = pos_g[:, bvh.joint_index("Character1_Hips")]
    np.testing.assert_allclose(q[:, 1], hips[:, 1] * info["height_scale"], atol=1e-12)
    np.testing.assert_allclose(info["height_scale"], standing_root_height(spec) / 1.02068, atol=1e-12)


def test_knee_angle_equals_the_bvh_knee_flexion(spec, bvh, raw):
    q, info = raw
    for side, body in (("Left", "TibiaL"), ("Right", "TibiaR")):
        knee = np.degrees(q[:, _coord(spec, body)])
        x = bvh.channel(f"Character1_{side}Leg", "Xrotation")
        # R = Rz(z) Rx(x) Ry(y) with |z|, |y| < 2 deg: the twist about x is x up to second-order terms.
        np.testing.assert_allclose(knee, x, atol=0.05, err_msg=body)


def test_revolute_residuals_are_the_off_hinge_angles(spec, bvh, raw):
    """The knee residual is the rotation left after the x twist: for Rz(z) Rx(x) Ry(y) that is the rotation
    vector z e_z + y Rx(x) e_y, of length sqrt(z^2 + y^2 + 2 z y sin x) to second order."""
    _, info = raw
    for side, body in (("Left", "TibiaL"), ("Right", "TibiaR")):
        z, x, y = (np.radians(bvh.channel(f"Character1_{side}Leg", c)) for c in ("Zrotation", "Xrotation", "Yrotation"))
        expected = np.degrees(np.sqrt(z**2 + y**2 + 2 * z * y * np.sin(x)))
        np.testing.assert_allclose(info["residual"][body], expected, atol=0.01, err_msg=body)
    # Knees and elbows are nearly planar in this capture.
    for body in ("TibiaL", "TibiaR", "ForeArmL", "ForeArmR"):
        assert info["residual"][body].max() < 2.0, body


def test_bone_directions_agree_with_the_bvh_rest_pose(ref, spec, bvh):
    bones = {c.body: c for c in ref.report.bones}
    # Independently: FemurL -> TibiaL is the BVH LeftLeg offset vs the skeleton's hip-to-knee vector.
    c = bones["TibiaL"]
    np.testing.assert_allclose(c.bvh_vector, bvh.joint_offset[bvh.joint_index("Character1_LeftLeg")] * 0.01)
    np.testing.assert_allclose(c.model_vector, spec.joint_position[spec.body_index("TibiaL")]
                               - spec.joint_position[spec.body_index("FemurL")])
    # Long bones (thigh, shank, upper arm, forearm): within 3 deg and 3 % of the BVH's.
    for body in ("TibiaL", "TibiaR", "TalusL", "TalusR", "ForeArmL", "ForeArmR", "HandL", "HandR"):
        assert bones[body].angle_deg < 3.0 and abs(bones[body].length_ratio - 1.0) < 0.03, body
    # The short pelvis-to-hip offsets differ most (the BVH hips sit 1.8 cm further forward).
    assert 5.0 < bones["FemurL"].angle_deg < 15.0


def test_clamping_counts(ref, spec):
    counts = ref.report.clamp_count
    # The shoulder girdle's y/z limits are +-2.9 deg; the capture's shoulders turn 2.3-11.7 deg about y.
    assert counts["ShoulderL"][1] == FRAMES and counts["ShoulderR"][1] == FRAMES
    # The knees hyperextend past -5.7 deg briefly; hips, ankles, elbows and spine are never clamped.
    assert 0 < counts["TibiaL"][0] <= 5
    for body in ("FemurL", "FemurR", "TalusL", "TalusR", "ForeArmL", "ForeArmR", "Spine", "Torso", "ArmL", "ArmR"):
        assert not counts[body].any(), body
    # Every sample is within the limits.
    q = ref.joint_q
    for b in range(1, spec.body_count):
        n = spec.joint_dof_count[b]
        s = _coord(spec, spec.body_name[b])
        assert np.all(q[:, s:s + n] >= spec.joint_lower[b, :n] - 1e-12)
        assert np.all(q[:, s:s + n] <= spec.joint_upper[b, :n] + 1e-12)


def test_symmetric_knee_is_the_mean_of_the_left_and_right_captures(ref, spec, bvh):
    """Away from the blended frames, the left knee at frame n is the mean of the captured left knee at n and
    the right knee half a cycle later (the knee's hinge angle is unchanged by the mirror)."""
    assert ref.phase_count == FRAMES  # one sample per frame
    left = bvh.channel("Character1_LeftLeg", "Xrotation")
    right = bvh.channel("Character1_RightLeg", "Xrotation")
    knee = np.degrees(ref.joint_q[:, _coord(spec, "TibiaL")])
    lo = np.degrees(spec.joint_lower[spec.body_index("TibiaL"), 0])
    for n in filter(_unblended, range(FRAMES)):
        expected = max(0.5 * (left[n] + right[(n + HALF) % FRAMES]), lo)
        assert abs(knee[n] - expected) < 0.1, n
    # Swing peak in the physiological range; nearly straight in stance.
    assert 55.0 < knee.max() < 60.0
    assert knee.min() < 0.0


def test_hip_flexion_range(ref, spec):
    # Hip flexion is -q0 of the femur's ball joint (+q0 swings the knee back).
    for body in ("FemurL", "FemurR"):
        flexion = -np.degrees(ref.joint_q[:, _coord(spec, body)])
        assert 20.0 < flexion.max() < 40.0, body
        assert -20.0 < flexion.min() < 0.0, body


def test_reference_speed_stride_and_duration(ref, bvh):
    root = bvh.root_translation()
    # One cycle: 132 frames, the frame after the last one stride ahead of the first.
    after = root[-1] + (root[-1] - root[-2])
    stride = math.hypot(after[0] - root[0, 0], after[2] - root[0, 2])
    assert ref.stride_length == pytest.approx(stride, abs=1e-12)
    assert ref.cycle_duration_ref == pytest.approx(FRAMES / 120.0, abs=1e-9)
    assert ref.reference_speed == pytest.approx(stride / 1.1, rel=1e-9)
    assert 1.36 < ref.stride_length < 1.38 and 1.23 < ref.reference_speed < 1.26
    assert ref.cycle_duration(1.25) == pytest.approx(0.88, abs=1e-9)
    assert ref.speed(1.2, 0.8, 0.9) == pytest.approx(ref.reference_speed * 1.2 * 0.8 * 0.9)


# --- mirror ----------------------------------------------------------------------------------------------

def test_mirror_is_the_sagittal_reflection(spec):
    """FK of the mirrored pose = the reflected FK: positions x -> -x with left/right bodies swapped, joint
    chain rotations C -> S C S."""
    rng = np.random.default_rng(3)
    q = np.zeros((5, spec.dof_count + 1))
    q[:, 7:] = rng.uniform(-0.4, 0.4, (5, spec.dof_count - 6))
    q[:, 0:3] = rng.uniform(-0.2, 0.2, (5, 3)) + [0.0, 1.0, 0.0]
    quat = rng.normal(size=(5, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    s = np.diag([-1.0, 1.0, 1.0])
    m = mirror_body_map(spec)
    assert spec.body_name[m[spec.body_index("FemurL")]] == "FemurR" and m[0] == 0
    rest = quat_to_matrix(spec.body_xform[:, 3:])
    rot, pos = body_transforms(spec, q)
    rot_m, pos_m = body_transforms(spec, mirror_joint_q(spec, q))
    joint_pos = pos - np.einsum("fbij,bj->fbi", rot @ np.swapaxes(rest, -1, -2), spec.body_xform[:, :3] - spec.joint_position)
    joint_pos_m = pos_m - np.einsum("fbij,bj->fbi", rot_m @ np.swapaxes(rest, -1, -2), spec.body_xform[:, :3] - spec.joint_position)
    np.testing.assert_allclose(joint_pos_m[:, m], joint_pos @ s, atol=1e-12)
    chain = rot @ np.swapaxes(rest, -1, -2)
    chain_m = rot_m @ np.swapaxes(rest, -1, -2)
    np.testing.assert_allclose(chain_m[:, m], s @ chain @ s, atol=1e-12)
    np.testing.assert_allclose(mirror_joint_q(spec, mirror_joint_q(spec, q)), q, atol=0)


# --- the batched lookup ----------------------------------------------------------------------------------

def test_pose_at_the_samples(ref):
    phase = torch.arange(ref.phase_count, dtype=torch.float32) / ref.phase_count
    q, qd = ref.pose(phase)
    np.testing.assert_allclose(q.numpy(), ref.joint_q, atol=_TOLERANCE)
    np.testing.assert_allclose(qd.numpy(), ref.joint_qd, rtol=1e-5, atol=1e-4)
    assert q.dtype == torch.float32 and q.shape == (ref.phase_count, 57) and qd.shape == (ref.phase_count, 56)


def test_cyclic(ref):
    q0, qd0 = ref.pose(torch.tensor([0.0]))
    q1, qd1 = ref.pose(torch.tensor([1.0 - 1e-5]))
    # All but the root's forward position return to the start (|dq/dphase| < 15 per cycle -> < 2e-4).
    others = [i for i in range(57) if i != 2]
    torch.testing.assert_close(q1[:, others], q0[:, others], atol=5e-4, rtol=0)
    torch.testing.assert_close(qd1, qd0, atol=0.05, rtol=0)
    assert float(q1[0, 2]) == pytest.approx(ref.stride_length, abs=1e-3)
    # A whole cycle later: the same pose one stride ahead.
    q2, _ = ref.pose(torch.tensor([1.0]))
    torch.testing.assert_close(q2[:, others], q0[:, others], atol=_TOLERANCE, rtol=0)
    assert float(q2[0, 2] - q0[0, 2]) == pytest.approx(ref.stride_length, abs=1e-5)
    # Continuous rates across the wrap: the second difference there is no larger than elsewhere.
    q = np.concatenate([ref.joint_q[-2:], ref.joint_q[:2]])
    q[:2, 2] -= ref.stride_length
    wrap = np.abs(np.diff(q[:, 7:], 2, axis=0)).max()
    inner = np.abs(np.diff(ref.joint_q[:, 7:], 2, axis=0)).max()
    assert wrap <= inner


def test_symmetric_half_cycle(ref, spec):
    """Half a cycle later the pose is the mirror image: left hip now = right hip half a cycle on."""
    phase = torch.linspace(0.0, 0.49, 50)
    q, _ = ref.pose(phase)
    q_half, _ = ref.pose(phase + 0.5)
    l, r = _coord(spec, "FemurL"), _coord(spec, "FemurR")
    flip = torch.tensor([1.0, -1.0, -1.0])
    torch.testing.assert_close(q_half[:, r:r + 3], q[:, l:l + 3] * flip, atol=2e-5, rtol=0)
    mirrored = torch.as_tensor(mirror_joint_q(spec, q.double().numpy()), dtype=torch.float32)
    torch.testing.assert_close(q_half[:, 7:], mirrored[:, 7:], atol=2e-5, rtol=0)
    # Root: same height, mirrored orientation; the lateral sway is mirrored about the mean path.
    torch.testing.assert_close(q_half[:, 1], q[:, 1], atol=2e-5, rtol=0)
    quat = q_half[:, 3:7] * torch.sign(q_half[:, 6:7])
    torch.testing.assert_close(quat, mirrored[:, 3:7] * torch.sign(mirrored[:, 6:7]), atol=2e-5, rtol=0)
    mid = float(ref.joint_q[:, 0].mean())
    torch.testing.assert_close(q_half[:, 0] - mid, -(q[:, 0] - mid), atol=2e-5, rtol=0)


def _quat_mul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], -1)


def test_velocity_is_the_rate_of_the_pose(ref):
    """joint_qd against finite differences of pose in time (t = phase x T / cadence), with conditions on.

    Between samples k and k+1 the pose is linear (slope s_k) and the velocity the linear interpolation of
    the central differences (s_{k-1} + s_k) / 2 and (s_k + s_{k+1}) / 2, so it differs from the pose's rate
    s_k by at most max(|s_k - s_{k-1}|, |s_{k+1} - s_k|) / 2 (exact, not a fitted tolerance)."""
    gen = torch.Generator().manual_seed(1)
    A, P = 64, ref.phase_count
    k = torch.randint(0, P, (A,), generator=gen)
    phase = (k + 0.3 + 0.4 * torch.rand(A, generator=gen)) / P  # p +- h stays inside segment k
    stride = 0.75 + 0.5 * torch.rand(A, generator=gen)
    cadence = 0.75 + 0.5 * torch.rand(A, generator=gen)
    g, leg = 0.85 + 0.15 * torch.rand(A, generator=gen), 0.9 + 0.1 * torch.rand(A, generator=gen)
    h = 0.25 / P
    T = ref.cycle_duration(cadence.double()).numpy()[:, None]
    qp, _ = ref.pose(phase + h, stride, cadence, g, leg)
    qm, _ = ref.pose(phase - h, stride, cadence, g, leg)
    _, qd = ref.pose(phase, stride, cadence, g, leg)
    qp, qm, qd = qp.double().numpy(), qm.double().numpy(), qd.double().numpy()
    fd = (qp - qm) / (2 * h * T)
    # Angular velocity from the quaternion rate: omega = 2 (dq/dt) q^-1 (world frame).
    quat = 0.5 * (qp[:, 3:7] + qm[:, 3:7])
    omega = 2.0 * _quat_mul((qp[:, 3:7] - qm[:, 3:7]) / (2 * h * T), quat * [-1, -1, -1, 1])[:, :3]
    rate = np.concatenate([fd[:, 0:3], omega, fd[:, 7:]], 1)
    # Reference segment slopes per DoF (root z unwrapped; root rotation as the rotation-vector increment).
    dt = ref.cycle_duration_ref / P
    q = ref.joint_q
    nxt = np.roll(q, -1, axis=0)
    nxt[-1, 2] += ref.stride_length
    rel = quat_to_matrix(nxt[:, 3:7]) @ np.swapaxes(quat_to_matrix(q[:, 3:7]), -1, -2)
    slope = np.concatenate([nxt[:, 0:3] - q[:, 0:3], matrix_to_rotvec(rel), nxt[:, 7:] - q[:, 7:]], 1) / dt
    jump = 0.5 * np.maximum(np.abs(slope - np.roll(slope, 1, axis=0)), np.abs(np.roll(slope, -1, axis=0) - slope))
    length = (g * leg).double().numpy()
    factor = np.repeat(cadence.double().numpy()[:, None], 56, axis=1)
    factor[:, 0:2] *= length[:, None]
    factor[:, 2] *= length * stride.double().numpy()
    bound = factor * jump[k.numpy()]
    # Slack: float32 poses differenced over h (1e-6 / 2h dt), and the quaternion's normalisation.
    slack = 2e-6 / (2 * h * T) + 1e-3 * factor
    assert np.all(np.abs(qd - rate) <= bound + slack), np.abs(qd - rate).max(0)
    # Mean forward speed over the cycle = stride_length x stride x L / T.
    q0, _ = ref.pose(torch.zeros(A), stride, cadence, g, leg)
    q1, _ = ref.pose(torch.ones(A), stride, cadence, g, leg)
    speed = (q1[:, 2] - q0[:, 2]).double().numpy() / T[:, 0]
    np.testing.assert_allclose(speed, ref.speed(stride.double(), cadence.double(), torch.as_tensor(length)).numpy(), rtol=1e-5)


def test_stride_and_cadence_scaling(ref, spec):
    phase = torch.linspace(0.0, 0.95, 20)
    ones = torch.ones(20)
    q, qd = ref.pose(phase)
    qc, qdc = ref.pose(phase, ones, 1.2 * ones)
    qs, qds = ref.pose(phase, 0.8 * ones)
    ql, qdl = ref.pose(phase, ones, ones, 0.9 * ones, 0.95 * ones)
    # Cadence: same poses, every rate x 1.2.
    torch.testing.assert_close(qc, q)
    torch.testing.assert_close(qdc, 1.2 * qd)
    # Stride: forward position and speed x 0.8, nothing else.
    torch.testing.assert_close(qs[:, 2], 0.8 * q[:, 2])
    torch.testing.assert_close(qds[:, 2], 0.8 * qd[:, 2])
    others = [i for i in range(57) if i != 2]
    torch.testing.assert_close(qs[:, others], q[:, others])
    # Skeleton scale: root position and linear velocity x L = 0.855, angles unchanged.
    torch.testing.assert_close(ql[:, :3], 0.855 * q[:, :3])
    torch.testing.assert_close(qdl[:, :3], 0.855 * qd[:, :3])
    torch.testing.assert_close(ql[:, 3:], q[:, 3:])
    # Mean forward velocity = the reference speed.
    assert float(ref.joint_qd[:, 2].mean()) == pytest.approx(ref.reference_speed, rel=1e-3)


def test_batch_of_agents_from_conditions(ref, spec):
    layout = ConditionLayout.from_spec(spec)
    gen = torch.Generator().manual_seed(2)
    c = Conditions.healthy(layout, 16)
    for field in ("gait", "skeleton"):
        lo = torch.as_tensor(layout.lower[field], dtype=torch.float32)
        hi = torch.as_tensor(layout.upper[field], dtype=torch.float32)
        setattr(c, field, lo + torch.rand((16, lo.shape[0]), generator=gen) * (hi - lo))
    phase = 3.0 * torch.rand(16, generator=gen)
    q, qd = ref.pose_for_conditions(phase, c, layout.skeleton_names)
    assert q.shape == (16, 57) and qd.shape == (16, 56)
    assert torch.isfinite(q).all() and torch.isfinite(qd).all()
    torch.testing.assert_close(torch.linalg.vector_norm(q[:, 3:7], dim=1), torch.ones(16))
    names = layout.skeleton_names
    legs = c.skeleton[:, [names.index(n) for n in ("FemurL", "FemurR", "TibiaL", "TibiaR")]].mean(1)
    torch.testing.assert_close(leg_scale(c.skeleton, names), legs)
    q2, qd2 = ref.pose(phase, c.gait[:, 0], c.gait[:, 1], c.skeleton[:, names.index("global")], legs)
    torch.testing.assert_close(q, q2)
    torch.testing.assert_close(qd, qd2)
    # Whole cycles add strides: agents past cycle 2 are more than two (scaled) strides ahead.
    length = c.skeleton[:, names.index("global")] * legs
    far = phase >= 2.0
    assert bool((q[far, 2] > 2.0 * ref.stride_length * c.gait[far, 0] * length[far] - 0.05).all())


def test_toe_mapping_option(spec):
    toes = ReferenceMotion.from_bvh(spec, WALK, extra_bvh=TOE_BVH, phase_count=60)
    assert toes.phase_count == 60
    s = _coord(spec, "FootThumbL")
    # The captured toes extend at push-off (-42 deg), clamped at the model's -34.4 deg limit.
    assert toes.joint_q[:, s].min() == pytest.approx(spec.joint_lower[spec.body_index("FootThumbL"), 0])
    assert toes.report.clamp_count["FootThumbL"][0] > 0
    # With bent toes no foot corner goes below the ground over the cycle.
    assert toes.report.foot_clearance.min() > 0.0


def test_with_coordinates_clamps_and_checks_the_shape(ref, spec):
    q = ref.joint_q.copy()
    knee = _coord(spec, "TibiaL")
    q[:, knee] = 10.0  # [rad], past the knee's limit
    other = ref.with_coordinates(spec, q)
    np.testing.assert_allclose(other.joint_q[:, knee], spec.joint_upper[spec.body_index("TibiaL"), 0])
    np.testing.assert_allclose(other.joint_qd[:, knee - 1], 0.0, atol=1e-12)  # a constant angle: no rate
    assert ref.joint_q[0, knee] != other.joint_q[0, knee]  # the original is untouched
    with pytest.raises(ValueError, match=r"joint_q must have the cycle's shape \(132, 57\), got \(131, 57\)"):
        ref.with_coordinates(spec, q[1:])


def test_bad_inputs(spec, tmp_path):
    with pytest.raises(ValueError, match="phase_count"):
        ReferenceMotion.from_bvh(spec, WALK, phase_count=2)
    with pytest.raises(ValueError, match="blend_frames"):
        ReferenceMotion.from_bvh(spec, WALK, blend_frames=0)
    text = WALK.read_text().replace("Character1_LeftLeg", "Character1_LeftKnee")
    path = tmp_path / "renamed.bvh"
    path.write_text(text)
    with pytest.raises(ValueError, match="lacks the BVH joints \\['Character1_LeftLeg'\\]"):
        ReferenceMotion.from_bvh(spec, path)
    with pytest.raises(FileNotFoundError):
        ReferenceMotion.from_bvh(spec, tmp_path / "none.bvh")


# --- in the simulator -----------------------------------------------------------------------------------

def test_pose_in_the_simulator_stands_on_the_ground(ref, spec):
    phases = torch.tensor([0.0, 0.25, 0.5, 0.75])
    sim = Simulator(build_model(spec, 4, device="cpu"))
    q, qd = ref.pose(phases)
    sim.torch("joint_q")[:] = q
    sim.torch("joint_qd")[:] = qd
    newton.eval_fk(sim.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    body_q = sim.torch("body_q").double().numpy()
    # Newton's FK equals ours (the D6 ball joint is Rx Ry Rz about the world-aligned joint frame).
    rot, pos = body_transforms(spec, q.double().numpy())
    np.testing.assert_allclose(body_q[..., :3], pos, atol=2e-6)
    np.testing.assert_allclose(quat_to_matrix(body_q[..., 3:]), rot, atol=2e-6)
    corners = foot_corners(spec, quat_to_matrix(body_q[..., 3:]), body_q[..., :3])
    lowest = corners[..., 1].min(axis=(1, 2))
    # The lowest foot corner is within 3.5 cm of the ground at every phase (-1.3 to +3.1 cm over the cycle).
    assert np.all(np.abs(lowest) < 0.035), lowest
    np.testing.assert_allclose(lowest, np.interp(phases.numpy() * ref.phase_count, np.arange(ref.phase_count),
                                                 ref.report.foot_clearance), atol=1e-5)
    feet = np.flatnonzero(spec.body_contact)
    assert np.all(body_q[:, 0, 1] > body_q[:, feet, 1].max(1) + 0.7)
    assert np.all(np.abs(body_q[:, 0, 1] - standing_root_height(spec)) < 0.04)
    # joint_qd means what Newton means: its body velocities (COM = body origin here) match central
    # differences of our FK one sample either side (phases 0, 1/4, 1/2, 3/4 are samples: P = 132); the
    # difference is the O(dt^2) error of the central difference, 0.2 % of the peak speed when measured.
    body_qd = sim.torch("body_qd").double().numpy()
    np.testing.assert_allclose(body_qd[:, 0], qd[:, :6].double().numpy(), atol=1e-6)
    step = 1.0 / ref.phase_count
    rot_p, pos_p = body_transforms(spec, ref.pose(phases + step)[0].double().numpy())
    rot_m, pos_m = body_transforms(spec, ref.pose(phases - step)[0].double().numpy())
    dt = ref.cycle_duration_ref * step
    v = (pos_p - pos_m) / (2 * dt)
    w = matrix_to_rotvec(rot_p @ np.swapaxes(rot_m, -1, -2)) / (2 * dt)
    assert np.abs(body_qd[..., :3] - v).max() < 0.01 * np.abs(v).max()
    assert np.abs(body_qd[..., 3:] - w).max() < 0.01 * np.abs(w).max()


def test_heel_strikes_are_half_a_cycle_apart(spec):
    """Zeni heel strikes of the symmetric cycle: left and right half a cycle apart."""
    from gaitwarp.sim.reference_motion import ReferenceMotion

    reference = ReferenceMotion.from_bvh(spec)
    left, right = reference.heel_strike_phase(spec, "L"), reference.heel_strike_phase(spec, "R")
    assert abs(((left - right) % 1.0) - 0.5) < 0.02
