"""The source XML reader: what it reads from the real files, and clear errors for bad ones."""

import numpy as np
import pytest

from gaitwarp.sim.muscle_layout import BLEND_RADIUS, compute_anchors
from gaitwarp.sim.rotations import matrix_to_quat, quat_to_matrix
from gaitwarp.sim.source_xml import ModelFileError, orthonormalize, read_source_model

from .conftest import SHARED_MODEL

SKELETON = SHARED_MODEL / "skeleton_v11.xml"
MUSCLES = SHARED_MODEL / "muscle_v6.xml"
RANGES = SHARED_MODEL / "condition_ranges.csv"


def test_reads_the_published_model(source_spec):
    s = source_spec
    assert (s.body_count, s.dof_count, s.muscle_count, s.waypoint_count) == (23, 56, 304, 1250)
    assert s.total_mass == pytest.approx(72.9, abs=1e-9)
    assert s.body_name[0] == "Pelvis" and s.body_parent[0] == -1
    assert np.all(s.body_parent[1:] < np.arange(1, 23))  # parents come first (depth-first order)
    assert sorted(s.body_name[i] for i in np.flatnonzero(s.body_contact)) == sorted(
        ["TalusR", "TalusL", "FootPinkyR", "FootPinkyL", "FootThumbR", "FootThumbL"])
    # Values straight from the file: FemurR's joint, TibiaR's knee limits, L_ab1's first waypoint.
    femur = s.body_index("FemurR")
    np.testing.assert_allclose(s.joint_position[femur], [-0.0903, 0.9337, -0.0116])
    np.testing.assert_allclose(s.joint_kp[femur], [250.0, 50.0, 200.0])
    knee = s.body_index("TibiaR")
    assert (s.joint_lower[knee, 0], s.joint_upper[knee, 0]) == (-0.1, 2.3)
    m = s.muscle_index("L_ab1")
    assert s.muscle_f0[m] == 70.0
    np.testing.assert_allclose(s.waypoint_position[s.muscle_waypoint_start[m]], [0.137741, 1.070061, -0.015766])
    # Conditions: 2 gait, 9 skeleton, 2 torsion, 132 contracture, 134 weakness rows.
    kinds = [r.kind for r in s.condition_ranges]
    assert [kinds.count(k) for k in ("gait", "skeleton", "torsion", "muscle_length", "muscle_force")] == [2, 9, 2, 132, 134]


def test_body_rotations_are_orthonormalized(source_spec):
    r = quat_to_matrix(source_spec.body_xform[:, 3:])
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    # The polar factor is the nearest rotation: FemurR's file matrix has a -0.21 entry that is not orthonormal.
    raw = np.array([0.9998, -0.0174, -0.0024, -0.0175, -0.9997, -0.0172, -0.21, 0.0172, -0.9998]).reshape(3, 3)
    rot = orthonormalize(raw)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(rot)), rot, atol=1e-12)
    for q in np.random.default_rng(0).normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)


def test_anchor_blending_rule(source_spec):
    """End points stay on their body; blended points use the nearest joint's body and its parent, weights ~ 1/sqrt(d)."""
    s, anchors = source_spec, compute_anchors(source_spec)
    starts = s.muscle_waypoint_start
    ends = np.zeros(s.waypoint_count, bool)
    ends[starts[:-1]] = True
    ends[starts[1:] - 1] = True
    assert np.all(anchors.body[ends, 1] == -1)
    assert np.all(anchors.body[ends, 0] == s.waypoint_body[ends])
    blended = np.flatnonzero(anchors.body[:, 1] >= 0)
    assert len(blended) > 100
    np.testing.assert_allclose(anchors.weight.sum(1), 1.0, atol=1e-12)
    for w in blended:
        b0, b1 = anchors.body[w]
        assert s.body_parent[b0] == b1
        d = np.linalg.norm(s.joint_position[[b0, b1]] - s.waypoint_position[w], axis=1)
        assert d[0] < BLEND_RADIUS
        np.testing.assert_allclose(anchors.weight[w], (1 / np.sqrt(d)) / (1 / np.sqrt(d)).sum(), rtol=1e-12)
    # Every anchor reproduces the waypoint at the zero pose.
    rot, pos = quat_to_matrix(s.body_xform[:, 3:]), s.body_xform[:, :3]
    for k in range(2):
        used = anchors.body[:, k] >= 0
        b = anchors.body[used, k]
        world = np.einsum("nij,nj->ni", rot[b], anchors.local[used, k]) + pos[b]
        np.testing.assert_allclose(world, s.waypoint_position[used], atol=1e-12)


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ModelFileError, match=r"nope\.xml: file not found"):
        read_source_model(str(tmp_path / "nope.xml"), str(MUSCLES), str(RANGES))
    bad = _write(tmp_path, "bad.xml", "<Skeleton><Node name='Pelvis'")
    with pytest.raises(ModelFileError, match=r"bad\.xml: malformed XML"):
        read_source_model(bad, str(MUSCLES), str(RANGES))
    with pytest.raises(ModelFileError, match=r"ranges\.csv: file not found"):
        read_source_model(str(SKELETON), str(MUSCLES), str(tmp_path / "ranges.csv"))


def test_bad_values_name_the_field(tmp_path):
    text = SKELETON.read_text()
    broken = _write(tmp_path, "mass.xml", text.replace('mass="7.5"', 'mass="-1"', 1))
    with pytest.raises(ModelFileError, match=r"Node 'FemurR': Body mass -1.0 must be > 0 kg"):
        read_source_model(broken, str(MUSCLES), str(RANGES))
    broken = _write(tmp_path, "size.xml", text.replace('size="0.1271 0.4043 0.1398"', 'size="0.1 nan"', 1))
    with pytest.raises(ModelFileError, match=r"Node 'FemurR' Body size: '0.1 nan' must be 3 finite numbers"):
        read_source_model(broken, str(MUSCLES), str(RANGES))
    broken = _write(tmp_path, "joint.xml", text.replace('type="Revolute"', 'type="Hinge"', 1))
    with pytest.raises(ModelFileError, match=r"Joint type 'Hinge' is not one of \['Ball', 'Free', 'Revolute'\]"):
        read_source_model(broken, str(MUSCLES), str(RANGES))
    muscles = MUSCLES.read_text()
    broken = _write(tmp_path, "muscle.xml", muscles.replace('body="Torso"', 'body="Tail"', 1))
    with pytest.raises(ModelFileError, match=r"Unit 'L_ab1': Waypoint body 'Tail' is not a skeleton body"):
        read_source_model(str(SKELETON), broken, str(RANGES))
    ranges = RANGES.read_text()
    broken = _write(tmp_path, "ranges.csv", ranges.replace("muscle_force,L_Adductor_Brevis,", "muscle_force,L_Nope,", 1))
    with pytest.raises(ModelFileError, match=r"unknown muscle 'L_Nope' in muscle_force"):
        read_source_model(str(SKELETON), str(MUSCLES), broken)
    broken = _write(tmp_path, "ranges2.csv", ranges.replace("gait,stride,0.75,1.25", "gait,stride,1.25,0.75", 1))
    with pytest.raises(ModelFileError, match=r"ranges2\.csv:2: min 1.25 > max 0.75 for 'stride'"):
        read_source_model(str(SKELETON), str(MUSCLES), broken)
