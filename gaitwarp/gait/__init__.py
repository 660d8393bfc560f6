"""Real gait in: C3D marker trials and BVH walks, a Plug-in-Gait marker set on the model with static
calibration, batched marker IK, gait events and the gait representation M.

Entry points: :func:`import_trial` (dynamic + static C3D -> :class:`ImportedGait`: M [60, 101], stride and
cadence ratios, skeleton scales, joint coordinates per frame, events, marker residuals) and
:func:`import_bvh` (a BVH walk in the skeleton's BVH joint names -> the same, without markers).
"""

from .bvh_trial import bvh_skeleton_scales, detect_bvh_gait_events, import_bvh
from .c3d_trial import C3DFileError, MarkerTrial, read_c3d
from .marker_ik import IKResult, MarkerIK, SkeletonKinematics, body_scale_vectors
from .markers import MarkerSet, SkeletonCalibration, calibrate_skeleton, harrington_hjc, plug_in_gait_marker_set
from .representation import (POSE_SIZE, GaitEvents, ImportedGait, check_cut_options, cut_cycles, detect_gait_events,
                             encode_gait, import_trial, interpolate_joint_q, pose_layout, represent_gait,
                             sacrum_trajectory)

__all__ = [
    "bvh_skeleton_scales", "detect_bvh_gait_events", "import_bvh",
    "C3DFileError", "MarkerTrial", "read_c3d",
    "IKResult", "MarkerIK", "SkeletonKinematics", "body_scale_vectors",
    "MarkerSet", "SkeletonCalibration", "calibrate_skeleton", "harrington_hjc", "plug_in_gait_marker_set",
    "POSE_SIZE", "GaitEvents", "ImportedGait", "check_cut_options", "cut_cycles", "detect_gait_events", "encode_gait",
    "import_trial", "interpolate_joint_q", "pose_layout", "represent_gait", "sacrum_trajectory",
]
