"""Clinical sagittal angles: the Plug-in-Gait tilt of the model's pelvis at the zero pose, from its muscle
landmarks, and the hip flexion it offsets."""

import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from gaitwarp.gait.angles import PELVIS_LANDMARK_MUSCLES, pelvis_zero_pose_tilt, sagittal_angles
from gaitwarp.sim.reference_motion import coordinate_layout

from .conftest import SHARED_MODEL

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
