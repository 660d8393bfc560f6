"""The BVH reader on the shared walk cycle: structure, raw values, rotation convention, FK, and bad files."""

import math
from pathlib import Path

import numpy as np
import pytest

from gaitwarp.sim.bvh import BvhError, axis_rotation, read_bvh

WALK = Path(__file__).resolve().parents[1].parent / "shared" / "model" / "walk.bvh"

_TOLERANCE = 1e-9
"""Float64 FK against hand-composed matrices: rounding only."""


@pytest.fixture(scope="module")
def walk():
    return read_bvh(WALK)


def test_structure(walk):
    text = WALK.read_text()
    # 36 JOINT lines + 1 ROOT; End Sites are not joints.
    assert text.count("JOINT ") == 36 and text.count("ROOT ") == 1
    assert walk.joint_count == 37
    assert walk.joint_name[0] == "Character1_Hips" and walk.joint_parent[0] == -1
    assert walk.frame_count == 132
    assert walk.frame_time == pytest.approx(1.0 / 120.0, abs=1e-12)
    assert walk.duration == pytest.approx(131 / 120.0, abs=1e-9)
    # ROOT: 6 channels, every JOINT 3: 6 + 36 x 3 = 114 columns.
    assert walk.channel_count == 114
    assert walk.joint_channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert all(c == ("Zrotation", "Xrotation", "Yrotation") for c in walk.joint_channels[1:])
    assert len(walk.end_site_joint) == text.count("End Site")
    # Parents come before children (one-pass FK) and the knee hangs from the hip.
    assert all(p < j for j, p in enumerate(walk.joint_parent))
    assert walk.joint_parent[walk.joint_index("Character1_LeftLeg")] == walk.joint_index("Character1_LeftUpLeg")
    np.testing.assert_array_equal(walk.joint_offset[walk.joint_index("Character1_LeftLeg")], [0.919521, -40.345, 1.155])
    with pytest.raises(KeyError, match="unknown BVH joint"):
        walk.joint_index("Character1_Tail")


def test_first_frame_raw_values_match_the_file_text(walk):
    # The first frame line starts "-30.5073 104.521 -237.413 3.43058 -2.8926 -8.40971 ...".
    np.testing.assert_array_equal(walk.frames[0, :6], [-30.5073, 104.521, -237.413, 3.43058, -2.8926, -8.40971])
    assert walk.channel("Character1_LeftLeg", "Zrotation")[0] == 1.80469
    assert walk.channel("Character1_LeftLeg", "Xrotation")[0] == 4.35113
    assert walk.channel("Character1_LeftLeg", "Yrotation")[0] == -0.0671706
    assert walk.channel("Character1_RightLeg", "Xrotation")[0] == 54.8234
    # Exponent forms such as "-2.20695e-032" parse.
    assert walk.channel("Character1_Spine", "Zrotation")[0] == -2.20695e-32
    first_line = WALK.read_text().splitlines()[273].split()
    np.testing.assert_array_equal(walk.frames[0], np.array(first_line, dtype=float))
    with pytest.raises(KeyError, match="not 'Xposition'"):
        walk.channel("Character1_LeftLeg", "Xposition")


def test_knee_flexion_over_the_cycle(walk):
    # Knee flexion is +Xrotation of Character1_*Leg (the shank swings back); values from the file.
    left = walk.channel("Character1_LeftLeg", "Xrotation")
    right = walk.channel("Character1_RightLeg", "Xrotation")
    assert left.max() == 58.4577 and int(left.argmax()) == 69    # swing
    assert left.min() == -5.197 and int(left.argmin()) == 101     # nearly straight (slightly hyperextended)
    assert right.max() == 55.3082 and int(right.argmax()) == 1
    assert right.min() == -6.96322
    # The knee is almost a hinge: the other two angles stay within 2 degrees.
    for side in ("Left", "Right"):
        for c in ("Zrotation", "Yrotation"):
            assert np.abs(walk.channel(f"Character1_{side}Leg", c)).max() < 2.0


def test_local_rotation_convention(walk):
    # "Zrotation Xrotation Yrotation" composes left to right: R = Rz(z) Rx(x) Ry(y), written out by hand.
    f, name = 57, "Character1_LeftUpLeg"
    z, x, y = (math.radians(walk.channel(name, c)[f]) for c in ("Zrotation", "Xrotation", "Yrotation"))
    rz = np.array([[math.cos(z), -math.sin(z), 0], [math.sin(z), math.cos(z), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(x), -math.sin(x)], [0, math.sin(x), math.cos(x)]])
    ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    local = walk.local_rotations()
    np.testing.assert_allclose(local[f, walk.joint_index(name)], rz @ rx @ ry, atol=_TOLERANCE)
    np.testing.assert_allclose(axis_rotation(0, x), rx, atol=_TOLERANCE)
    # Right-handed: +90 deg about z turns x into y.
    np.testing.assert_allclose(axis_rotation(2, math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=_TOLERANCE)
    assert np.allclose(np.linalg.det(local), 1.0)


def test_forward_kinematics_by_hand(walk):
    # Hips -> LeftUpLeg -> LeftLeg -> LeftFoot chained by hand from the raw channels and offsets.
    f = 40

    def rot(name):
        z, x, y = (math.radians(walk.channel(name, c)[f]) for c in ("Zrotation", "Xrotation", "Yrotation"))
        return axis_rotation(2, z) @ axis_rotation(0, x) @ axis_rotation(1, y)

    def offset(name):
        return walk.joint_offset[walk.joint_index(name)]

    hips_pos = np.array([walk.channel("Character1_Hips", c)[f] for c in ("Xposition", "Yposition", "Zposition")])
    g_hips = rot("Character1_Hips")
    g_hip = g_hips @ rot("Character1_LeftUpLeg")
    g_knee = g_hip @ rot("Character1_LeftLeg")
    p_hip = hips_pos + g_hips @ offset("Character1_LeftUpLeg")
    p_knee = p_hip + g_hip @ offset("Character1_LeftLeg")
    p_ankle = p_knee + g_knee @ offset("Character1_LeftFoot")
    g_rot, g_pos = walk.global_transforms()
    j = walk.joint_index("Character1_LeftFoot")
    np.testing.assert_allclose(g_pos[f, j], p_ankle, atol=1e-9)
    np.testing.assert_allclose(g_rot[f, j], g_knee @ rot("Character1_LeftFoot"), atol=_TOLERANCE)
    # The root's OFFSET is its rest position; the channels replace it (they do not add to it).
    np.testing.assert_allclose(walk.root_translation()[f], hips_pos, atol=0)
    # 4x4 form agrees; bone lengths are preserved by FK.
    mats = walk.global_matrices()
    np.testing.assert_allclose(mats[f, j, :3, 3], p_ankle, atol=1e-9)
    np.testing.assert_allclose(mats[f, j, 3], [0, 0, 0, 1])
    knee = walk.joint_index("Character1_LeftLeg")
    np.testing.assert_allclose(np.linalg.norm(g_pos[:, j] - g_pos[:, knee], axis=1), np.linalg.norm(offset("Character1_LeftFoot")))


def test_unit_scale():
    m = read_bvh(WALK, scale=0.01)
    cm = read_bvh(WALK)
    np.testing.assert_allclose(m.global_transforms()[1], 0.01 * cm.global_transforms()[1], atol=1e-12)
    np.testing.assert_allclose(m.root_translation()[0], [-0.305073, 1.04521, -2.37413], atol=1e-12)
    # Offsets and frames stay in file units.
    np.testing.assert_array_equal(m.frames, cm.frames)
    np.testing.assert_array_equal(m.joint_offset, cm.joint_offset)
    with pytest.raises(ValueError, match="scale"):
        read_bvh(WALK, scale=0.0)


_SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 100 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Leg
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 0 90 0
1 2 3 0 0 90 0 0 0
"""


def _write(tmp_path, text):
    path = tmp_path / "m.bvh"
    path.write_text(text)
    return path


def test_small_file_by_hand(tmp_path):
    m = read_bvh(_write(tmp_path, _SMALL))
    assert m.joint_name == ["Hips", "Leg"] and m.frame_count == 2 and m.frame_time == 0.5
    np.testing.assert_array_equal(m.end_site_offset, [[0, -40, 0]])
    rot, pos = m.global_transforms()
    np.testing.assert_allclose(pos[:, 1], [[1, -38, 3], [1, -38, 3]], atol=1e-12)
    # Frame 0: the leg turns +90 deg about x: its -y axis goes to -z.
    np.testing.assert_allclose(rot[0, 1] @ [0, -1, 0], [0, 0, -1], atol=1e-12)
    # Frame 1: the hips turn +90 deg about y: the leg's offset stays vertical, rotations compose.
    np.testing.assert_allclose(rot[1, 1] @ [1, 0, 0], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("old, new, message", [
    ("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Wrotation", "unknown channel 'Wrotation'"),
    ("1 2 3 0 0 90 0 0 0", "1 2 3 0 0 90 0 0", "frame 1 has 8 values, the hierarchy has 9 channels"),
    ("1 2 3 0 0 90 0 0 0", "1 2 3 0 0 90 0 0 x", "expected a number, got 'x'"),
    ("Frames: 2", "Frames: 3", "only 2 frame lines follow"),
    ("Frames: 2", "Frames: 1", "extra line after the 1 frames"),
    ("    OFFSET 0 -40 0\n    CHANNELS", "    OFFSET 0 -40\n    CHANNELS", "expected a number, got 'CHANNELS'"),
    ("  }\n}\nMOTION", "  }\nMOTION", "hierarchy ends early"),
    ("MOTION", "MOTON", "no MOTION section"),
    ("Frame Time: 0.5", "Frame Time: 0", "frame time must be positive"),
    ("ROOT Hips", "ROOT", "joint has no name"),
    ("    End Site", "    End Sight", "expected 'Site', got 'Sight'"),
    ("CHANNELS 3 Zrotation", "CHANNELS three Zrotation", "CHANNELS count must be an integer"),
])
def test_bad_files(tmp_path, old, new, message):
    assert old in _SMALL
    path = _write(tmp_path, _SMALL.replace(old, new, 1))
    with pytest.raises(BvhError, match=message) as info:
        read_bvh(path)
    # The message names the file; BvhError is a ValueError.
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_error_names_the_line(tmp_path):
    # Line 9 is the Leg's CHANNELS line, line 20 the second frame.
    path = _write(tmp_path, _SMALL.replace("Zrotation Xrotation Yrotation\n    End", "Zrotation Xrotation Qrotation\n    End"))
    with pytest.raises(BvhError) as info:
        read_bvh(path)
    assert info.value.line == 9 and f"{path}:9:" in str(info.value)
    path = _write(tmp_path, _SMALL.replace("1 2 3 0 0 90 0 0 0", "1 2 3 0 0 90 0 0"))
    with pytest.raises(BvhError) as info:
        read_bvh(path)
    assert info.value.line == 20


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="BVH file not found"):
        read_bvh(tmp_path / "nope.bvh")


def test_shipped_reference_motion_is_the_source_file():
    """assets/motion/walk.bvh is the model's walking cycle, unchanged (the package reads the shipped copy)."""
    import pathlib

    repo = pathlib.Path(__file__).resolve().parents[1]
    assert (repo / "assets" / "motion" / "walk.bvh").read_bytes() == (repo.parent / "shared" / "model" / "walk.bvh").read_bytes()
