"""Real gait in: C3D marker trials, a Plug-in-Gait marker set on the model with static calibration, batched
marker IK, gait events and the gait representation M.

Entry point: :func:`import_trial` (dynamic + static C3D -> :class:`ImportedGait`: M [60, 101], stride and
cadence ratios, skeleton scales, joint coordinates per frame, events, marker residuals).
"""

from .c3d_trial import C3DFileError, MarkerTrial, read_c3d
from .marker_ik import IKResult, MarkerIK, SkeletonKinematics, body_scale_vectors
from .markers import MarkerSet, SkeletonCalibration, calibrate_skeleton, harrington_hjc, plug_in_gait_marker_set
from .representation import (POSE_SIZE, GaitEvents, ImportedGait, cut_cycles, detect_gait_events, encode_gait,
                             import_trial, interpolate_joint_q, pose_layout, sacrum_trajectory)

__all__ = [
    "C3DFileError", "MarkerTrial", "read_c3d",
    "IKResult", "MarkerIK", "SkeletonKinematics", "body_scale_vectors",
    "MarkerSet", "SkeletonCalibration", "calibrate_skeleton", "harrington_hjc", "plug_in_gait_marker_set",
    "POSE_SIZE", "GaitEvents", "ImportedGait", "cut_cycles", "detect_gait_events", "encode_gait", "import_trial",
    "interpolate_joint_q", "pose_layout", "sacrum_trajectory",
]
