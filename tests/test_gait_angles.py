"""Clinical sagittal angles: the Plug-in-Gait tilt of the model's pelvis at the zero pose, from its muscle
landmarks, and the hip flexion it offsets; the reference cycle with normative sagittal angles."""

import dataclasses
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from gaitwarp.gait.angles import PELVIS_LANDMARK_MUSCLES, normative_reference, pelvis_zero_pose_tilt, sagittal_angles
from gaitwarp.sim.reference_motion import (ReferenceMotion, body_transforms, coordinate_layout, foot_corners,
                                           mirror_joint_q)

from .conftest import REPO, SHARED_MODEL

SHARED_NORMATIVE = REPO.parent / "shared" / "data" / "gait" / "normative_schwartz2008.json"

_ASSET_TOLERANCE = 1e-6
"""[rad] the asset's waypoints vs the source XML's (the asset stores them as written, to float precision)."""


def _xml_origin(muscle: str) -> np.ndarray:
    """First waypoint of a muscle in the source muscle file [m]."""
    unit = ET.parse(SHARED_MODEL / "muscle_v6.xml").getroot().find(f".//Unit[@name='{muscle}']")
    return np.array([float(v) for v in unit.find("Waypoint").get("p").split()])


def test_pelvis_tilt_from_the_muscle_file(spec):
    """The tilt recomputed from the source XML's sartorius (ASIS) and top gluteus maximus (PSIS) origins."""
    tilts = []
    for asis_muscle, psis_muscle in zip(PELVIS_LANDMARK_MUSCLES["ASIS"], PELVIS_LANDMARK_MUSCLES["PSIS"]):
        asis, psis = _xml_origin(asis_muscle), _xml_origin(psis_muscle)
        tilts.append(math.atan2(psis[1] - asis[1], asis[2] - psis[2]))
    assert pelvis_zero_pose_tilt(spec) == pytest.approx(np.mean(tilts), abs=_ASSET_TOLERANCE)
    # By hand from the file: PSIS 1.0358 - ASIS 1.0098 = 2.60 cm up over 0.0314 + 0.0962 = 12.76 cm of depth.
    assert pelvis_zero_pose_tilt(spec) == pytest.approx(math.atan2(0.0260, 0.1276), abs=_ASSET_TOLERANCE)
    assert math.degrees(pelvis_zero_pose_tilt(spec)) == pytest.approx(11.52, abs=0.01)


def test_pelvis_tilt_needs_its_landmarks(spec):
    names = [("L_Sartorius_renamed" if n == "L_Sartorius" else n) for n in spec.muscle_name]
    with pytest.raises(ValueError, match="no muscle 'L_Sartorius'.*ASIS"):
        pelvis_zero_pose_tilt(dataclasses.replace(spec, muscle_name=names))
    body = spec.waypoint_body.copy()
    body[spec.muscle_waypoint_start[spec.muscle_index("R_Gluteus_Maximus")]] = spec.body_index("FemurR")
    with pytest.raises(ValueError, match="'R_Gluteus_Maximus'.*PSIS.*'FemurR'"):
        pelvis_zero_pose_tilt(dataclasses.replace(spec, waypoint_body=body))


def test_hip_flexion_is_against_the_tilted_pelvis(spec):
    """At the zero pose the thigh is vertical and the Plug-in-Gait pelvis tilted T forward: hip flexion T;
    a hip x-angle a adds -a (the x-angle is the first of the hip's Euler angles)."""
    tilt_deg = math.degrees(pelvis_zero_pose_tilt(spec))
    q = np.zeros((2, spec.dof_count + 1))
    q[:, 6] = 1.0  # identity root quaternion (x, y, z, w)
    hip = int(coordinate_layout(spec)[0][spec.body_index("FemurL")])
    q[1, hip] = math.radians(20.0)  # +Rx swings the thigh back
    angles = sagittal_angles(spec, q, "L")
    np.testing.assert_allclose(angles["hip"], [tilt_deg, tilt_deg - 20.0], atol=1e-12)
    np.testing.assert_allclose(angles["knee"], 0.0, atol=1e-12)
    np.testing.assert_allclose(angles["ankle"], 0.0, atol=1e-12)


@pytest.fixture(scope="module")
def walk(spec):
    return ReferenceMotion.from_bvh(spec)


@pytest.fixture(scope="module")
def normative(spec, walk):
    return normative_reference(spec, walk)


def test_normative_reference_has_the_band_middle_from_each_heel_strike(spec, walk, normative):
    """Read at the normative data's own 2 % points from each leg's heel strike (the right's half a cycle after
    the left's), the cycle's clinical angles are the middle of the band of the source file in ../shared (the
    lookup interpolates linearly between the 132 samples: within 0.4 deg)."""
    with open(SHARED_NORMATIVE) as f:
        free = json.load(f)["Schwartz2008"]["Free"]
    left = walk.heel_strike_phase(spec, "L")
    for side, heel_strike in (("L", left), ("R", left + 0.5)):
        pct = np.array(free["KneeAngles"]["X"])[:, 0] / 100.0
        q, _ = normative.pose(torch.tensor((heel_strike + pct) % 1.0))
        angles = sagittal_angles(spec, q.double().numpy(), side)
        for joint, key in (("hip", "HipAngles"), ("knee", "KneeAngles"), ("ankle", "AnkleAngles")):
            rows = np.array(free[key]["X"])
            np.testing.assert_allclose(angles[joint], (rows[:, 1] + rows[:, 2]) / 2.0, atol=0.4, err_msg=side + joint)
    # The walk's own knee leaves the band (it hyperextends in stance): the change is not a no-op.
    q, _ = walk.pose(torch.tensor((left + pct) % 1.0))
    rows = np.array(free["KneeAngles"]["X"])
    walk_knee = sagittal_angles(spec, q.double().numpy(), "L")["knee"]
    assert np.mean((walk_knee >= rows[:, 1]) & (walk_knee <= rows[:, 2])) < 0.5


def test_normative_reference_stands_on_the_ground_and_keeps_the_rest_of_the_walk(spec, walk, normative):
    lowest = foot_corners(spec, *body_transforms(spec, normative.joint_q))[..., 1].min(axis=(-2, -1))
    np.testing.assert_allclose(lowest, 0.0, atol=1e-12)
    np.testing.assert_allclose(normative.report.foot_clearance, lowest, atol=1e-12)
    # Only the root height and the hip x-, knee and ankle x-angles of both legs change.
    changed = np.flatnonzero(np.abs(normative.joint_q - walk.joint_q).max(0) > 1e-12)
    sagittal = [int(coordinate_layout(spec)[0][spec.body_index(stem + side)])
                for side in ("R", "L") for stem in ("Femur", "Tibia", "Talus")]
    assert changed.tolist() == sorted([1] + sagittal)
    assert normative.stride_length == walk.stride_length
    assert normative.cycle_duration_ref == walk.cycle_duration_ref
    # Still symmetric: half a cycle on, the pose is its mirror image.
    half = np.roll(normative.joint_q, -normative.phase_count // 2, axis=0)
    np.testing.assert_allclose(half[:, 7:], mirror_joint_q(spec, normative.joint_q)[:, 7:], atol=1e-12)
    np.testing.assert_allclose(half[:, 1], normative.joint_q[:, 1], atol=1e-12)


def test_normative_reference_velocities_are_recomputed_from_its_pose(walk, normative):
    """Joint rates and root linear velocity: periodic central differences of the new samples (the root's forward
    position unwrapped by the stride); the walk's velocities no longer fit the changed angles."""
    q, dt = normative.joint_q, normative.cycle_duration_ref / normative.phase_count
    nxt, prv = np.roll(q, -1, axis=0), np.roll(q, 1, axis=0)
    nxt[-1, 2] += normative.stride_length
    prv[0, 2] -= normative.stride_length
    np.testing.assert_allclose(normative.joint_qd[:, 6:], (nxt[:, 7:] - prv[:, 7:]) / (2 * dt), atol=1e-9)
    np.testing.assert_allclose(normative.joint_qd[:, 0:3], (nxt[:, 0:3] - prv[:, 0:3]) / (2 * dt), atol=1e-9)
    np.testing.assert_allclose(normative.joint_qd[:, 3:6], walk.joint_qd[:, 3:6], atol=1e-12)  # root rotation kept
    assert np.abs(normative.joint_qd[:, 6:] - walk.joint_qd[:, 6:]).max() > 1.0  # [rad/s]
