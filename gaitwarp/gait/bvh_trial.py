"""Real gait in from BVH: a motion-capture walk in the skeleton's BVH naming (the ``bvh=`` joint names of the
skeleton file, as :data:`gaitwarp.sim.reference_motion.DEFAULT_BVH` uses them) as the gait M, stride, cadence
and skeleton scales, like :func:`gaitwarp.gait.import_trial` does for C3D markers.

* Joint coordinates per frame: the retargeting of the reference cycle
  (:func:`gaitwarp.sim.reference_motion.retarget_frames`: BVH-relative joint rotations, the walk turned
  along +z, root height scaled to the model), the root height then scaled by the subject's length ratio L, so
  the coordinates belong to the measured skeleton as the C3D import's IK coordinates do.
* Skeleton scales: each long bone's BVH rest length over the model's (femur hip -> knee, tibia knee ->
  ankle, upper arm shoulder -> elbow, forearm elbow -> wrist), with ``global`` 1 (the bones are measured
  one by one), clipped to the condition ranges; L = mean(femur, tibia scales).
* Gait events (Zeni et al. 2008, as for markers): a heel strike is a maximum of the ankle joint's forward
  position relative to the pelvis, a toe-off a minimum of the big toe's.
* A file that holds exactly one cycle whose last frame runs on into its first (``cyclic=True``, as the
  shipped walk; at most one heel strike per foot and :data:`CYCLIC_SEAM_DEG` at the seam) is repeated
  ``cycle_count + 2`` times, each copy one stride further on, so that its cycles can be cut from heel
  strike to heel strike; a cycle then lasts the file's frame count x frame time, and the joint coordinates,
  frame times and events of the result are those of the repeated walk.
"""

from __future__ import annotations

import os
import time

import numpy as np

from ..sim.bvh import BvhMotion, read_bvh
from ..sim.reference_motion import (ROOT_COORDS, ReferenceMotion, body_bvh_names, body_transforms, bone_direction_check,
                                   retarget_frames)
from ..sim.spec import MusculoskeletonSpec
from .markers import _length_ratio, _scale_ranges
from .representation import SIDES, GaitEvents, ImportedGait, _peaks, check_cut_options, represent_gait

SEGMENTS = {"FemurL": "TibiaL", "FemurR": "TibiaR", "TibiaL": "TalusL", "TibiaR": "TalusR",
            "ArmL": "ForeArmL", "ArmR": "ForeArmR", "ForeArmL": "HandL", "ForeArmR": "HandR"}
"""Skeleton scale name -> the body whose joint ends that segment (the segment starts at the named body's joint)."""

CYCLIC_SEAM_DEG = 30.0
"""Largest jump of a joint angle [deg] from the last frame of a cyclic file (extrapolated one frame) to its
first: the shipped walk jumps 14.6 deg at an ankle (the reference cycle blends it out; the import keeps it)."""

MIN_FRAMES = 4
"""Fewest frames of a walk: the retargeting extrapolates one frame past the last from the last two."""


def bvh_skeleton_scales(spec: MusculoskeletonSpec, bvh: BvhMotion) -> tuple[dict[str, float], dict[str, float]]:
    """Measured skeleton scales (all 9 names, ``global`` 1) and the BVH segment lengths [m] of a BVH rest
    pose: length ratio of each segment (:data:`SEGMENTS`) to the model's."""
    checks = {(c.body, c.parent): c for c in bone_direction_check(spec, bvh)}
    scales, lengths = {"global": 1.0}, {}
    for name, child in SEGMENTS.items():
        check = checks.get((child, name))
        if check is None:
            raise ValueError(f"{bvh.path}: no BVH joints for both ends of the {name} segment ({name} -> {child})")
        lengths[name] = float(np.linalg.norm(check.bvh_vector))
        scales[name] = lengths[name] / float(np.linalg.norm(check.model_vector))
    return scales, lengths


def detect_bvh_gait_events(spec: MusculoskeletonSpec, joint_q: np.ndarray, frame_rate: float, *,
                           min_interval: float = 0.5, min_prominence: float = 0.1) -> GaitEvents:
    """Heel strikes and toe-offs [s] of joint coordinates walking along +z, [F, C] (Zeni et al. 2008 on the
    ankle joint and big-toe body origins relative to the pelvis).

    Args:
        spec: The skeleton.
        joint_q: Joint coordinates per frame, [F, C].
        frame_rate: Frames per second [Hz].
        min_interval: Least time between two events of one kind and foot [s].
        min_prominence: Least rise of a peak above its surroundings [m].
    """
    _, origin = body_transforms(spec, joint_q)
    pelvis = origin[:, 0, 2]
    strikes, offs = {}, {}
    for side, s in SIDES.items():
        heel = origin[:, spec.body_index("Talus" + s), 2] - pelvis
        toe = origin[:, spec.body_index("FootThumb" + s), 2] - pelvis
        strikes[side] = _peaks(heel, frame_rate, min_interval=min_interval, min_prominence=min_prominence)
        offs[side] = _peaks(-toe, frame_rate, min_interval=min_interval, min_prominence=min_prominence)
    return GaitEvents(heel_strike=strikes, toe_off=offs)


def import_bvh(path: str | os.PathLike, spec: MusculoskeletonSpec, *, reference: ReferenceMotion | None = None,
               bvh_scale: float = 0.01, cyclic: bool = False, start_foot: str = "left", cycle_count: int = 2,
               samples_per_cycle: int = 30) -> ImportedGait:
    """Imports a BVH walk (see the module docstring) as an :class:`ImportedGait` without markers
    (``marker_rms_mm`` empty, ``calibration`` and ``ik`` None).

    Args:
        path: The ``.bvh`` file, in the skeleton's BVH joint names.
        spec: The skeleton (:func:`gaitwarp.sim.usd_asset.load_usd_asset`).
        reference: The reference cycle the ratios refer to; ``ReferenceMotion.from_bvh(spec)`` if None.
        bvh_scale: Metres per BVH length unit (0.01: centimetres).
        cyclic: The file holds exactly one gait cycle (its frame count is the period).
        start_foot: ``left``, ``right`` or ``auto`` (the foot with more full cycles, left on a tie).
        cycle_count: Cycles in M.
        samples_per_cycle: Phase samples per cycle.
    """
    check_cut_options(start_foot, cycle_count, samples_per_cycle)
    seconds = {}
    t0 = time.perf_counter()
    bvh = read_bvh(path, scale=bvh_scale)
    if bvh.frame_count < MIN_FRAMES:
        raise ValueError(f"{bvh.path}: a walk needs at least {MIN_FRAMES} frames, got {bvh.frame_count}")
    seconds["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    joint_q, info = retarget_frames(spec, bvh, body_bvh_names(spec))  # first: it names missing BVH joints
    scales_measured, lengths = bvh_skeleton_scales(spec, bvh)
    ranges = _scale_ranges(spec)
    scales = {k: float(np.clip(v, *ranges[k])) if k in ranges else v for k, v in scales_measured.items()}
    # The retargeted root height is the model's; on the measured skeleton it is L times that.
    joint_q[:, 1] *= _length_ratio(scales_measured)
    if cyclic:
        seam = _check_one_cycle(spec, bvh, joint_q)
        # Frame F, one stride on from frame 0, is where the next copy starts.
        step = np.zeros(joint_q.shape[1])
        step[[0, 2]] = info["next_root"][[0, 2]] - joint_q[0, [0, 2]]
        joint_q = np.concatenate([joint_q + k * step for k in range(cycle_count + 2)], 0)
    frame_time = np.arange(joint_q.shape[0]) * bvh.frame_time
    seconds["retarget"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    events = detect_bvh_gait_events(spec, joint_q, bvh.frame_rate)
    clipped = {k: (v, scales[k]) for k, v in scales_measured.items() if scales[k] != v}
    try:
        cut = represent_gait(spec, joint_q, frame_time, events, _length_ratio(scales_measured), _length_ratio(scales),
                             clipped, reference, start_foot=start_foot, cycle_count=cycle_count,
                             samples_per_cycle=samples_per_cycle, source=bvh.path)
    except ValueError as e:
        if cyclic:
            raise
        raise ValueError(f"{e}; a file that holds one cycle imports with cyclic=True (gaitwarp import --cyclic)") from None
    seconds["represent"] = time.perf_counter() - t0
    if cyclic:
        cut["measured_cycle_count"] = 1
        cut["notes"].append(f"one cycle of {bvh.frame_count} frames repeated {cycle_count + 2} times (cyclic file; "
                            f"joint angles jump up to {seam:.1f} deg at the seams; times are on the repeated walk)")
    return ImportedGait(**cut, skeleton_scales=scales, skeleton_scales_measured=scales_measured,
                        segment_length=lengths, joint_q=joint_q, frame_time=frame_time,
                        heel_strike_time=events.heel_strike, toe_off_time=events.toe_off, marker_rms_mm={},
                        calibration=None, ik=None, seconds=seconds, source=bvh.path)


def _check_one_cycle(spec: MusculoskeletonSpec, bvh: BvhMotion, joint_q: np.ndarray) -> float:
    """Raises ``ValueError`` unless retargeted frames [F, C] hold one cycle: at most one heel strike per foot,
    and the last frame, extrapolated one frame, within :data:`CYCLIC_SEAM_DEG` of the first in every joint
    angle. Returns that largest jump [deg]."""
    strikes = detect_bvh_gait_events(spec, joint_q, bvh.frame_rate).heel_strike
    many = {side: np.round(t, 3).tolist() for side, t in strikes.items() if len(t) > 1}
    if many:
        raise ValueError(f"{bvh.path}: given as one cycle (cyclic), but it holds more: heel strikes at {many} s; "
                         "import it without cyclic")
    angles = slice(ROOT_COORDS, None)
    seam = float(np.degrees(np.abs(joint_q[0, angles] - (2.0 * joint_q[-1, angles] - joint_q[-2, angles])).max()))
    if seam > CYCLIC_SEAM_DEG:
        raise ValueError(f"{bvh.path}: given as one cycle (cyclic), but its last frame does not run on into its "
                         f"first: a joint angle jumps {seam:.1f} deg (at most {CYCLIC_SEAM_DEG:g}); import it "
                         "without cyclic")
    return seam
