"""Real gait in from BVH: the shared walk cycle (one cycle, 132 frames at 120 Hz) imported as a gait, checked
against the file's own channels and offsets, a three-cycle recording made from it, and the shape of gait."""

from pathlib import Path

import numpy as np
import pytest

from gaitwarp.gait import POSE_SIZE, import_bvh, pose_layout
from gaitwarp.gait.angles import sagittal_angles
from gaitwarp.sim.bvh import read_bvh
from gaitwarp.sim.reference_motion import ReferenceMotion, coordinate_layout

WALK = Path(__file__).resolve().parents[1].parent / "shared" / "model" / "walk.bvh"
FRAMES, FRAME_TIME = 132, 1.0 / 120.0


@pytest.fixture(scope="module")
def reference(spec):
    return ReferenceMotion.from_bvh(spec, WALK)


@pytest.fixture(scope="module")
def imported(spec, reference):
    return import_bvh(WALK, spec, reference=reference, cyclic=True)


def _three_cycle_file(tmp_path) -> Path:
    """walk.bvh recorded over three cycles: the frame lines twice more, the root's X / Z position channels
    moved on by one cycle's travel (extrapolated one frame past the last) per copy."""
    walk = read_bvh(WALK)
    root = walk.frames[:, :3]
    travel = root[-1] + (root[-1] - root[-2]) - root[0]
    travel[1] = 0.0
    frames = np.concatenate([walk.frames + np.concatenate([k * travel, np.zeros(walk.channel_count - 3)])
                             for k in range(3)])
    lines = WALK.read_text().splitlines()
    head = lines[:lines.index("MOTION") + 1]
    body = [f"Frames: {len(frames)}", f"Frame Time: {walk.frame_time}"] + [" ".join(f"{v:.6f}" for v in f) for f in frames]
    path = tmp_path / "walk3.bvh"
    path.write_text("\n".join(head + body) + "\n")
    return path


def test_cycle_timing_and_stride_from_the_file(imported, reference, spec):
    # One cycle is the file: 132 frames at 120 Hz, so the cadence ratio against the same file is 1.
    assert imported.cycle_duration == pytest.approx(FRAMES * FRAME_TIME, abs=1e-9)
    assert imported.cadence == pytest.approx(1.0, abs=1e-9)
    strikes = imported.heel_strike_time["left"]
    assert len(strikes) >= 3 and np.diff(strikes) == pytest.approx([FRAMES * FRAME_TIME] * (len(strikes) - 1), abs=1e-9)
    assert imported.measured_cycle_count == 1  # one cycle in the file, however many copies M is cut from
    # Stride length: the hips' horizontal travel over the cycle, straight from the position channels [cm].
    walk = read_bvh(WALK)
    root = walk.frames[:, [0, 2]]
    travel = np.linalg.norm(root[-1] + (root[-1] - root[-2]) - root[0]) * 0.01
    assert imported.stride_length == pytest.approx(travel, abs=1e-6)
    # Stride ratio against the reference at the subject's leg length L (mean femur and tibia scale).
    L = np.mean([imported.skeleton_scales_measured[n] for n in ("FemurL", "FemurR", "TibiaL", "TibiaR")])
    assert imported.stride == pytest.approx(travel / (reference.stride_length * L), rel=1e-9)
    assert imported.M.shape == (60, POSE_SIZE)
    assert imported.marker_rms_mm == {} and imported.calibration is None


def test_segment_lengths_from_the_offsets(imported, spec):
    # The knee's OFFSET from the hip in the file: (0.919521, -40.345, 1.155) cm.
    femur = np.linalg.norm([0.919521, -40.345, 1.155]) * 0.01
    assert imported.segment_length["FemurL"] == pytest.approx(femur, abs=1e-9)
    model = np.linalg.norm(spec.joint_position[spec.body_index("TibiaL")] - spec.joint_position[spec.body_index("FemurL")])
    assert imported.skeleton_scales_measured["FemurL"] == pytest.approx(femur / model, abs=1e-9)
    # The model was built for this walk: every long bone within 3 % of it, left and right alike.
    for name, scale in imported.skeleton_scales_measured.items():
        assert abs(scale - 1.0) < 0.03, name
        if name.endswith("L"):
            assert scale == pytest.approx(imported.skeleton_scales_measured[name[:-1] + "R"], abs=1e-4), name
    # The condition scales are the measured ones clipped to the ranges (the femur's upper bound is 1).
    ranges = {r.name: (r.lower, r.upper) for r in spec.condition_ranges if r.kind == "skeleton"}
    for name, scale in imported.skeleton_scales.items():
        lo, hi = ranges.get(name, (-np.inf, np.inf))
        assert scale == pytest.approx(np.clip(imported.skeleton_scales_measured[name], lo, hi))
    assert any("FemurL" in n and "clipped" in n for n in imported.notes)


def test_gait_events_have_the_shape_of_walking(imported):
    T = imported.cycle_duration
    left, right = imported.heel_strike_time["left"], imported.heel_strike_time["right"]
    # Left and right heel strikes alternate half a cycle apart (within 5 % of the cycle).
    offset = (left[0] - right[0]) % T
    assert abs(offset / T - 0.5) < 0.05
    # Stance (heel strike to the same foot's toe-off) is about 60 % of the cycle in adult walking.
    for side in ("left", "right"):
        strike = imported.heel_strike_time[side][0]
        toe_off = min(t for t in imported.toe_off_time[side] if t > strike)
        assert 0.55 < (toe_off - strike) / T < 0.70, side


def test_knee_angles_are_the_files_own(imported, spec):
    # Knee flexion is +Xrotation of Character1_LeftLeg: 58.46 deg at frame 69 (swing), -5.20 at frame 101
    # (tests/test_bvh.py); the retargeted knee is its twist about the hinge axis (off-axis rest < 2 deg).
    knee = sagittal_angles(spec, imported.joint_q, "L")["knee"]
    for copy in range(3):
        assert knee[69 + copy * FRAMES] == pytest.approx(58.4577, abs=2.0)
        assert knee[101 + copy * FRAMES] == pytest.approx(-5.197, abs=2.0)
    # M's left-knee entry at each phase sample is the knee angle at that time (linear between frames).
    layout = pose_layout(spec)
    q_start, _ = coordinate_layout(spec)
    t = imported.cycle_time[0] + np.arange(60) * imported.cycle_duration / 30
    expected = np.interp(t, imported.frame_time, imported.joint_q[:, q_start[spec.body_index("TibiaL")]])
    np.testing.assert_allclose(imported.M[:, layout["TibiaL"]][:, 0], expected, atol=1e-9)


def test_a_three_cycle_recording_imports_as_the_cyclic_file_does(tmp_path, spec, reference, imported):
    three = _three_cycle_file(tmp_path)
    recorded = import_bvh(three, spec, reference=reference)
    assert recorded.measured_cycle_count == 2
    assert recorded.cadence == pytest.approx(imported.cadence, abs=1e-6)
    assert recorded.stride == pytest.approx(imported.stride, abs=1e-6)
    left = recorded.heel_strike_time["left"]
    np.testing.assert_allclose(left, imported.heel_strike_time["left"][:len(left)], atol=1e-6)
    np.testing.assert_allclose(recorded.M, imported.M, atol=1e-5)
    # Three cycles are not one.
    with pytest.raises(ValueError, match="holds more: heel strikes at"):
        import_bvh(three, spec, reference=reference, cyclic=True)


def test_bad_input(tmp_path, spec, reference):
    with pytest.raises(ValueError, match="1 left heel strike.*cyclic=True"):
        import_bvh(WALK, spec, reference=reference)
    renamed = tmp_path / "renamed.bvh"
    renamed.write_text(WALK.read_text().replace("Character1_LeftLeg", "Knee_L"))
    with pytest.raises(ValueError, match="lacks the BVH joints.*Character1_LeftLeg"):
        import_bvh(renamed, spec, reference=reference, cyclic=True)
    # Part of a cycle (its first 80 frames) does not run on into its start: a joint angle jumps 58 deg.
    lines = WALK.read_text().splitlines()
    motion = lines.index("MOTION")
    part = tmp_path / "part.bvh"
    part.write_text("\n".join(lines[:motion + 1] + ["Frames: 80"] + lines[motion + 2:motion + 3 + 80]) + "\n")
    with pytest.raises(ValueError, match=r"does not run on into its first: a joint angle jumps \d+\.\d deg"):
        import_bvh(part, spec, reference=reference, cyclic=True)
    with pytest.raises(FileNotFoundError, match="nope.bvh"):
        import_bvh(tmp_path / "nope.bvh", spec, reference=reference)
    with pytest.raises(ValueError, match="start_foot"):
        import_bvh(WALK, spec, reference=reference, start_foot="middle")
