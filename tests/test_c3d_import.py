"""Real gait in: C3D reading, the marker set and static calibration, marker IK, gait events and the gait
representation M, on the shared openOFM sample trials (../shared/data/gait, 100 Hz, one overground walk and
its static trial)."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from gaitwarp.gait import (POSE_SIZE, C3DFileError, MarkerIK, SkeletonKinematics, calibrate_skeleton, cut_cycles,
                          detect_gait_events, encode_gait, harrington_hjc, import_trial, interpolate_joint_q,
                          plug_in_gait_marker_set, pose_layout, read_c3d, sacrum_trajectory)
from gaitwarp.gait.angles import pelvis_zero_pose_tilt, sagittal_angles
from gaitwarp.gait.markers import model_pelvis_geometry, pelvis_frame
from gaitwarp.sim.reference_motion import ReferenceMotion, body_transforms, coordinate_layout
from gaitwarp.sim.rotations import matrix_to_quat
from gaitwarp.sim.spec import JointType

GAIT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gait"
DYNAMIC = GAIT / "walk_markers_dynamic.c3d"
STATIC = GAIT / "walk_markers_static.c3d"

_FK_TOLERANCE = 1e-6
"""[m] torch float64 FK vs Newton's float32 eval_fk."""
_IK_RECOVERY_TOLERANCE = 1e-5
"""[rad], [m]: IK of markers made by the model itself."""


@pytest.fixture(scope="module")
def dynamic():
    return read_c3d(DYNAMIC)


@pytest.fixture(scope="module")
def static():
    return read_c3d(STATIC)


@pytest.fixture(scope="module")
def calibration(static, spec):
    return calibrate_skeleton(static, spec)


@pytest.fixture(scope="module")
def imported(dynamic, static, spec):
    with pytest.warns(UserWarning, match="repeats it"):
        return import_trial(dynamic, static, spec)


def _coord(spec, body, k=0):
    return int(coordinate_layout(spec)[0][spec.body_index(body)]) + k


# --- reading ----------------------------------------------------------------------------------------------

def test_read_dynamic(dynamic):
    assert dynamic.marker_count == 37 and dynamic.frame_count == 205 and dynamic.frame_rate == 100.0
    assert dynamic.position.shape == (205, 37, 3)
    assert dynamic.units == "mm" and dynamic.vertical_axis == "+Z" and dynamic.vertical_source == "markers"
    assert dynamic.forward_source == "progression"
    np.testing.assert_allclose(dynamic.lab_to_world @ dynamic.lab_to_world.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(dynamic.lab_to_world) == pytest.approx(1.0)
    # Metres: inter-ASIS distance of an adult.
    asis = np.linalg.norm(dynamic.marker("LASI") - dynamic.marker("RASI"), axis=-1)
    assert 0.2 < np.nanmedian(asis) < 0.3
    # Y up: pelvis ~1 m, heels down to the floor; left side at +x (the model's convention).
    assert 0.9 < np.nanmean(dynamic.marker("LASI")[:, 1]) < 1.15
    assert -0.01 < np.nanmin(dynamic.marker("LHEE")[:, 1]) < 0.05
    assert np.nanmean(dynamic.marker("LASI")[:, 0] - dynamic.marker("RASI")[:, 0]) > 0.2
    # Walks along +z about 2.5 m in about 2 s.
    sacrum = sacrum_trajectory(dynamic)
    travel = sacrum[-1] - sacrum[0]
    assert 2.2 < travel[2] < 2.8 and abs(travel[0]) < 0.15
    assert dynamic.duration == pytest.approx(2.04)
    # The unlabelled point '*36' is invalid (C3D residual -1) in all frames but one: NaN there, not zeros.
    assert np.isnan(dynamic.marker("*36")).all(-1).sum() == 204
    assert np.isfinite(dynamic.marker("LHEE")).all()
    assert dynamic.parameters["InterAsisDistance"] == pytest.approx(268.359, abs=1e-3)


def test_read_static(static, dynamic):
    assert static.marker_count == 45 and static.frame_rate == 100.0
    assert static.forward_source == "facing" and static.vertical_axis == "+Z"
    mid_asis = static.mean_position(["LASI", "RASI"])
    mid_psis = static.mean_position(["LPSI", "RPSI"])
    assert np.nanmean(mid_asis[:, 2] - mid_psis[:, 2]) > 0.1  # facing +z
    drift = np.nanmax(np.linalg.norm(mid_asis - mid_asis[0], axis=-1))
    assert drift < 0.1  # standing
    # The same lab: both trials turned by a rotation about the vertical only.
    np.testing.assert_allclose(static.lab_to_world[1], dynamic.lab_to_world[1], atol=1e-12)


def test_bad_input(tmp_path, spec, static):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_c3d(tmp_path / "missing.c3d")
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"this is not a c3d file" * 10)
    with pytest.raises(C3DFileError, match="bad.c3d"):
        read_c3d(bad)
    with pytest.raises(ValueError, match="vertical"):
        read_c3d(STATIC, vertical="up")
    with pytest.raises(FileNotFoundError):
        import_trial(DYNAMIC, tmp_path / "missing_static.c3d", spec)
    # A static trial without the pelvis markers cannot be calibrated.
    keep = [i for i, n in enumerate(static.marker_name) if n not in ("LASI", "RASI")]
    stripped = dataclasses.replace(static, marker_name=[static.marker_name[i] for i in keep],
                                   position=static.position[:, keep])
    with pytest.raises(ValueError, match="missing.*LASI"):
        calibrate_skeleton(stripped, spec)
    with pytest.raises(ValueError, match="start_foot"):
        import_trial(DYNAMIC, STATIC, spec, start_foot="middle")


# --- kinematics -------------------------------------------------------------------------------------------

def test_fk_matches_spec_and_newton(spec):
    """The torch FK equals the NumPy FK at unit scales and Newton's FK of the conditioned model."""
    import newton

    from gaitwarp.sim.builder import build_model
    from gaitwarp.sim.conditions import ConditionLayout, Conditions

    rng = np.random.default_rng(3)
    q = np.zeros((4, spec.dof_count + 1))
    q[:, 0:3] = rng.normal(size=(4, 3))
    quat = rng.normal(size=(4, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 7:] = rng.uniform(-0.6, 0.6, size=(4, spec.dof_count - 6))
    rot, pos = body_transforms(spec, q)
    rot_t, pos_t = SkeletonKinematics(spec).joint_q_transforms(q)
    np.testing.assert_allclose(rot_t.numpy(), rot, atol=1e-12)
    np.testing.assert_allclose(pos_t.numpy(), pos, atol=1e-12)

    layout = ConditionLayout.from_spec(spec)
    scales = dict(zip(layout.skeleton_names, (0.9, 0.93, 0.97, 0.91, 0.99, 0.95, 1.0, 0.92, 0.96)))
    conditions = Conditions.healthy(layout, 1)
    conditions.skeleton[0] = conditions.skeleton.new_tensor([scales[n] for n in layout.skeleton_names])
    msm = build_model(spec, 1, device="cpu", conditions=conditions)
    state = msm.model.state()
    newton.eval_fk(msm.model, wp.array(q[0].astype(np.float32), dtype=float, device="cpu"), msm.model.joint_qd, state)
    body_q = state.body_q.numpy()
    rot_s, pos_s = SkeletonKinematics(spec, scales).joint_q_transforms(q[0])
    np.testing.assert_allclose(pos_s.numpy(), body_q[:, :3], atol=_FK_TOLERANCE)
    dots = np.abs(np.sum(matrix_to_quat(rot_s.numpy()) * body_q[:, 3:7], -1))
    np.testing.assert_allclose(dots, 1.0, atol=_FK_TOLERANCE)


def test_ik_recovers_model_pose(spec, calibration, imported):
    """IK of markers placed by the model itself returns the pose that made them (from a distant start)."""
    ms = calibration.marker_set
    kin = SkeletonKinematics(spec, calibration.scales_measured)
    truth = imported.joint_q[::40]
    markers = kin.marker_positions(truth, ms)
    markers[1, ms.index("LTHI")] = np.nan  # a missing marker is ignored
    ik = MarkerIK(spec, ms, calibration.scales_measured)
    result = ik.solve(ms.marker_name, markers)
    assert result.total_rms_mm < 1e-3
    np.testing.assert_array_equal(ik.solve(ms.marker_name, markers).joint_q, result.joint_q)  # deterministic
    np.testing.assert_allclose(result.joint_q[:, 7:], truth[:, 7:], atol=_IK_RECOVERY_TOLERANCE)
    np.testing.assert_allclose(result.joint_q[:, 0:3], truth[:, 0:3], atol=_IK_RECOVERY_TOLERANCE)
    dots = np.abs(np.sum(result.joint_q[:, 3:7] * truth[:, 3:7], -1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)


# --- calibration ------------------------------------------------------------------------------------------

def test_marker_set_anatomy(spec):
    ms = plug_in_gait_marker_set(spec)
    world = ms.world_positions(spec)
    for name in ("LASI", "RASI", "LPSI", "RPSI", "LTHI", "RTHI", "LKNE", "RKNE", "LTIB", "RTIB", "LANK", "RANK",
                 "LHEE", "RHEE", "LTOE", "RTOE"):
        assert name in ms.marker_name
    # Left markers at +x, mirror images of the right ones.
    for k, name in enumerate(ms.marker_name):
        if name.startswith("L"):
            np.testing.assert_allclose(world[ms.index("R" + name[1:])], world[k] * [-1.0, 1.0, 1.0], atol=1e-3,
                                       err_msg=name)
    # Harrington's regression on the model's own ASIS/PSIS returns the model's hip joint centres.
    pelvis = [world[ms.index(n)] for n in ("LASI", "RASI", "LPSI", "RPSI")]
    hjc = harrington_hjc(*pelvis)
    np.testing.assert_allclose(hjc["LHJC"], spec.joint_position[spec.body_index("FemurL")], atol=1e-9)
    np.testing.assert_allclose(hjc["RHJC"], spec.joint_position[spec.body_index("FemurR")], atol=1e-9)
    # Their Plug-in-Gait pelvic tilt at the zero pose (the forward axis's drop) is the one of the model's muscle
    # landmarks, the PSIS PD sin(tilt) above the ASIS, and the sacrum at mid-PSIS.
    _, axes = pelvis_frame(*pelvis)
    tilt = pelvis_zero_pose_tilt(spec)
    assert math.atan2(-axes[1, 2], axes[2, 2]) == pytest.approx(tilt, abs=1e-12)
    depth = model_pelvis_geometry(spec)["depth"]
    assert world[ms.index("LPSI"), 1] - world[ms.index("LASI"), 1] == pytest.approx(depth * math.sin(tilt), abs=1e-12)
    np.testing.assert_allclose(world[ms.index("SACR")], 0.5 * (pelvis[2] + pelvis[3]), atol=1e-12)
    # Knee / ankle markers on the joint axis height, the heel behind the ankle, the toe in front.
    assert world[ms.index("LKNE"), 1] == pytest.approx(spec.joint_position[spec.body_index("TibiaL"), 1])
    assert world[ms.index("LHEE"), 2] < spec.joint_position[spec.body_index("TalusL"), 2] < world[ms.index("LTOE"), 2]


def test_calibration(calibration, spec):
    lengths = calibration.segment_length
    for side in "LR":
        assert 0.35 < lengths[f"Femur{side}"] < 0.50
        assert 0.33 < lengths[f"Tibia{side}"] < 0.48
    assert 0.2 < lengths["pelvis_width"] < 0.3
    # Medial knee markers of the static trial are its unlabelled points next to the knees.
    assert sorted(calibration.relabelled.values()) == ["LKNM", "RKNM"]
    assert set(calibration.joint_centre_source.values()) == {"medial marker"}
    ranges = {r.name: (r.lower, r.upper) for r in spec.condition_ranges if r.kind == "skeleton"}
    assert set(calibration.scales) == set(ranges)
    for name, value in calibration.scales.items():
        lo, hi = ranges[name]
        assert lo <= value <= hi, name
    # The subject (1.83 m) is larger than the model: global and femur scales are clipped, and reported.
    assert {"global", "FemurL", "FemurR"} <= set(calibration.clipped)
    for name, (measured, clipped) in calibration.clipped.items():
        assert clipped == calibration.scales[name] and measured > clipped
    assert calibration.scales["global"] == 1.0
    for name in ("ArmL", "ArmR", "ForeArmL", "ForeArmR"):
        assert calibration.scales[name] == 1.0 and calibration.scales_measured[name] == 1.0
    # The measured skeleton reproduces the measured lengths.
    kin = SkeletonKinematics(spec, calibration.scales_measured)
    _, pos = kin.joint_q_transforms(calibration.static_joint_q)
    joint = {}
    rot_all, pos_all = kin.joint_q_transforms(calibration.static_joint_q)
    for b in ("FemurL", "TibiaL", "TalusL"):
        i = spec.body_index(b)
        p = spec.body_parent[i]
        off = kin.offset_parent[i].numpy()
        joint[b] = pos_all[p].numpy() + rot_all[p].numpy() @ off
    assert np.linalg.norm(joint["FemurL"] - joint["TibiaL"]) == pytest.approx(lengths["FemurL"], abs=1e-9)
    assert np.linalg.norm(joint["TibiaL"] - joint["TalusL"]) == pytest.approx(lengths["TibiaL"], abs=1e-9)
    # Refinement: anatomical markers stay within a few prior sigmas of their nominal place, and the static
    # residuals drop.
    ms = calibration.marker_set
    for k, name in enumerate(ms.marker_name):
        if ms.marker_anatomical[k] and name in calibration.offset_change_mm:
            assert calibration.offset_change_mm[name] < 40.0, name
    assert np.mean(list(calibration.static_rms_mm.values())) < 0.25 * np.mean(
        list(calibration.static_rms_nominal_mm.values()))
    # Standing: near-neutral knees, feet flat.
    q = calibration.static_joint_q
    for side in "LR":
        assert abs(math.degrees(q[_coord(spec, f"Tibia{side}")])) < 10.0


# --- IK of the walk ---------------------------------------------------------------------------------------

def test_ik_residuals(imported):
    rms = imported.marker_rms_mm
    assert len(rms) == 36  # every labelled marker of the walk is on the model
    assert np.mean(list(rms.values())) < 10.0
    assert max(rms.values()) < 20.0
    assert np.nanmax(imported.ik.frame_rms_mm) < 15.0
    assert imported.seconds["ik"] < 20.0


def test_joint_angles(imported, spec):
    q = imported.joint_q
    t = imported.frame_time
    for side, s in (("left", "L"), ("right", "R")):
        knee = np.degrees(q[:, _coord(spec, f"Tibia{s}")])
        hip_flexion = sagittal_angles(spec, q, s)["hip"]  # against the Plug-in-Gait pelvis
        assert knee.min() > -10.0
        assert -25.0 <= hip_flexion.min() and hip_flexion.max() <= 50.0
        assert hip_flexion.max() - hip_flexion.min() > 30.0
        # Peak knee flexion in each swing (toe-off -> next heel strike) is 50-75 deg.
        for off in imported.toe_off_time[side]:
            later = imported.heel_strike_time[side][imported.heel_strike_time[side] > off]
            if later.size == 0:
                continue
            swing = (t >= off) & (t <= later[0])
            assert 50.0 <= knee[swing].max() <= 75.0, side
            assert knee[swing].max() == pytest.approx(knee.max(), abs=1.0)


def test_events_stride_cadence(imported, dynamic, spec):
    hs = imported.heel_strike_time
    assert len(hs["left"]) == 2 and len(hs["right"]) == 2
    # Strikes alternate between the feet.
    order = sorted([(x, "L") for x in hs["left"]] + [(x, "R") for x in hs["right"]])
    assert all(a[1] != b[1] for a, b in zip(order, order[1:]))
    assert imported.start_foot == "left" and imported.measured_cycle_count == 1
    t_a, t_b = imported.cycle_time
    assert imported.cycle_duration == pytest.approx(t_b - t_a)
    # Stride from the heel marker's forward position at consecutive strikes of the start foot.
    heel_z = dynamic.marker("LHEE")[:, 2]
    heel_stride = np.interp(t_b, dynamic.frame_time, heel_z) - np.interp(t_a, dynamic.frame_time, heel_z)
    assert imported.stride_length == pytest.approx(heel_stride, abs=0.03)
    # The other foot's cycle agrees on both.
    r_a, r_b = hs["right"]
    heel_r = dynamic.marker("RHEE")[:, 2]
    assert imported.stride_length == pytest.approx(
        np.interp(r_b, dynamic.frame_time, heel_r) - np.interp(r_a, dynamic.frame_time, heel_r), abs=0.05)
    assert imported.cycle_duration == pytest.approx(r_b - r_a, abs=0.03)
    # Ratios against the reference cycle and the measured skeleton.
    ref = ReferenceMotion.from_bvh(spec)
    length = imported.calibration.length_ratio
    assert imported.stride == pytest.approx(imported.stride_length / (ref.stride_length * length))
    assert imported.cadence == pytest.approx(ref.cycle_duration_ref / (t_b - t_a))
    assert 0.6 < imported.stride < 1.4 and 0.6 < imported.cadence < 1.4
    # Speed = stride / cycle time matches the sacrum's mean forward speed.
    sacrum = sacrum_trajectory(dynamic)[:, 2]
    speed = (sacrum[-1] - sacrum[0]) / dynamic.duration
    assert imported.stride_length / imported.cycle_duration == pytest.approx(speed, rel=0.05)


def test_representation(imported, spec):
    M = imported.M
    assert M.shape == (60, POSE_SIZE) and np.isfinite(M).all()
    layout = pose_layout(spec)
    assert layout["size"].stop == POSE_SIZE
    balls = [spec.body_name[b] for b in range(1, spec.body_count) if spec.joint_type[b] == JointType.BALL]
    assert len(balls) == 14
    for name in ["root_rotation"] + balls:
        six = M[:, layout[name]]
        c0, c1 = six[:, 0:3], six[:, 3:6]
        np.testing.assert_allclose(np.linalg.norm(c0, axis=1), 1.0, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(np.linalg.norm(c1, axis=1), 1.0, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(np.sum(c0 * c1, axis=1), 0.0, atol=1e-9, err_msg=name)
    # Root: [dx, y, dz] on the clipped skeleton; the displacements add up to the (scaled) strides.
    root = M[:, layout["root_translation"]]
    assert np.all((root[:, 1] > 0.8) & (root[:, 1] < 1.05))
    travel = np.hypot(root[:30, 0].sum(), root[:30, 2].sum())
    assert travel == pytest.approx(imported.stride_length * imported.root_scale, rel=1e-9)
    assert imported.root_scale == pytest.approx(
        imported.calibration.length_ratio_clipped / imported.calibration.length_ratio)
    # Phase 0 is the left heel strike: the knee entry equals the IK knee angle interpolated there.
    q0 = interpolate_joint_q(imported.joint_q, imported.frame_time, imported.cycle_time[:1])[0]
    assert M[0, layout["TibiaL"]][0] == pytest.approx(q0[_coord(spec, "TibiaL")], abs=1e-12)
    # One measured cycle: the second is its copy.
    np.testing.assert_allclose(M[30:], M[:30], atol=1e-12)


def test_cut_cycles_and_encoding(spec):
    """Two measured cycles are used as they are; the encoding of the reference cycle has the layout."""
    ref = ReferenceMotion.from_bvh(spec, phase_count=30)
    q = np.concatenate([ref.joint_q, ref.joint_q, ref.joint_q[:1]])
    q[30:60, 2] += ref.stride_length
    q[60, 2] += 2 * ref.stride_length
    t = np.arange(61) / 30.0
    samples, measured = cut_cycles(q, t, np.array([0.0, 1.0, 2.0]), cycle_count=2, samples_per_cycle=30)
    assert measured == 2
    np.testing.assert_allclose(samples[:, 7:], q[:, 7:], atol=1e-12)
    M = encode_gait(spec, samples)
    assert M.shape == (60, POSE_SIZE)
    assert M[:, 8].sum() == pytest.approx(2 * ref.stride_length)
    with pytest.raises(ValueError, match="two heel strikes"):
        cut_cycles(q, t, np.array([0.5]))
    with pytest.raises(ValueError, match="leave the trial"):
        cut_cycles(q, t, np.array([0.0, 3.0]))


def test_events_need_markers(dynamic):
    keep = [i for i, n in enumerate(dynamic.marker_name) if n != "LHEE"]
    stripped = dataclasses.replace(dynamic, marker_name=[dynamic.marker_name[i] for i in keep],
                                   position=dynamic.position[:, keep])
    with pytest.raises(KeyError, match="LHEE"):
        detect_gait_events(stripped)
