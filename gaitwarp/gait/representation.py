"""Gait events, the gait representation M and the import of a real trial: :func:`import_trial`.

Gait events (:func:`detect_gait_events`) follow Zeni, Richards and Higginson (2008), "Two simple methods for
determining gait events during treadmill and overground walking using kinematic data", Gait & Posture 27:
710-714: a heel strike is a maximum of the heel marker's forward position relative to the sacrum (mid-PSIS),
a toe-off a minimum of the toe marker's. Peaks are refined to sub-frame times by a parabola through the
three samples around them.

Representation (:func:`encode_gait`, DESIGN.md "Gait representation"): pose Q (101 numbers) =
root rotation in world as 6D (its matrix's first two columns, column 0 then column 1; 6), root displacement
over the next phase sample and root height ``[dx, y, dz]`` (3; world x / z, +z the walking direction), the
14 ball joints' rotations as 6D in body order (84), the 8 revolute angles in body order [rad] (8). A gait
M is ``cycle_count`` (2) cycles x ``samples_per_cycle`` (30) phase samples, from a heel strike of the start
foot (left by default, as the paper's cycle): M [60, 101], phase phi_k = 2 pi k / 30 in [0, 4 pi).

Import (:func:`import_trial`): read both trials, calibrate the skeleton on the static one
(:func:`gaitwarp.gait.markers.calibrate_skeleton`), IK of the dynamic one on the measured skeleton
(:class:`gaitwarp.gait.marker_ik.MarkerIK`), events, cut and resample the cycles, and the condition ratios:

* stride = stride length / (reference stride x L), L = global x mean(femur, tibia scales) of the measured
  skeleton (the length ratio :meth:`ReferenceMotion.pose` scales the stride by), the stride length being the
  root's horizontal travel over each cut cycle;
* cadence = reference cycle duration / measured cycle duration (the cycle frequency ratio).

The skeleton conditions are clipped to the model's ranges (the measured skeleton may be larger), so M's root
translation (height and displacements) is multiplied by ``root_scale`` = L(clipped) / L(measured): M is the
subject's gait as the clipped model would walk it at the same stride ratio. A trial shorter than
``cycle_count`` full cycles of the start foot (the shared 2 s sample holds one) repeats its measured cycles to
fill M, each copy starting where the previous ended; :attr:`ImportedGait.measured_cycle_count` says so.
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings

import numpy as np

from ..sim.rotations import quat_to_matrix
from ..sim.reference_motion import ReferenceMotion, coordinate_layout, joint_rotations
from ..sim.spec import JointType, MusculoskeletonSpec
from .c3d_trial import MarkerTrial, read_c3d
from .marker_ik import IKResult, MarkerIK
from .markers import SkeletonCalibration, calibrate_skeleton

POSE_SIZE = 101
"""Numbers per pose Q for the 23-body model (6 + 3 + 14 x 6 + 8)."""

SIDES = {"left": "L", "right": "R"}


# --- gait events --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class GaitEvents:
    """Heel strikes and toe-offs per foot [s from the trial's first frame] (Zeni et al. 2008)."""

    heel_strike: dict[str, np.ndarray]
    """``left`` / ``right`` -> heel strike times, ascending, [n], float64."""
    toe_off: dict[str, np.ndarray]
    """``left`` / ``right`` -> toe-off times, ascending, [n], float64."""


def _fill_gaps(x: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaN samples of a 1-D signal (ends stay NaN)."""
    x = np.asarray(x, dtype=np.float64).copy()
    ok = np.isfinite(x)
    if ok.sum() >= 2:
        idx = np.arange(x.size)
        inside = (idx > np.flatnonzero(ok)[0]) & (idx < np.flatnonzero(ok)[-1]) & ~ok
        x[inside] = np.interp(idx[inside], idx[ok], x[ok])
    return x


def _peaks(signal: np.ndarray, rate: float, *, min_interval: float, min_prominence: float) -> np.ndarray:
    """Times [s] of interior local maxima at least ``min_interval`` apart (the higher wins) that rise
    ``min_prominence`` above the lowest sample within ``min_interval`` on both sides; parabolic sub-frame
    refinement."""
    s = signal
    F = s.size
    cand = [i for i in range(1, F - 1) if np.isfinite(s[i - 1:i + 2]).all() and s[i] >= s[i - 1] and s[i] > s[i + 1]]
    w = max(int(round(min_interval * rate)), 1)
    keep = []
    for i in sorted(cand, key=lambda i: -s[i]):
        if any(abs(i - j) < w for j in keep):
            continue
        left = s[max(0, i - w):i]
        right = s[i + 1:i + 1 + w]
        lo_l = np.nanmin(left) if np.isfinite(left).any() else np.nan
        lo_r = np.nanmin(right) if np.isfinite(right).any() else np.nan
        if not (s[i] - lo_l >= min_prominence and s[i] - lo_r >= min_prominence):
            continue
        keep.append(i)
    times = []
    for i in sorted(keep):
        a, b, c = s[i - 1], s[i], s[i + 1]
        den = a - 2.0 * b + c
        delta = 0.5 * (a - c) / den if den < 0.0 else 0.0
        times.append((i + float(np.clip(delta, -0.5, 0.5))) / rate)
    return np.array(times)


def sacrum_trajectory(trial: MarkerTrial) -> np.ndarray:
    """The sacrum per frame [m], [F, 3]: ``SACR`` where present, else mid-PSIS, else the pelvis markers' mean."""
    for group in (("SACR",), ("LPSI", "RPSI"), ("LASI", "RASI", "LPSI", "RPSI")):
        x = trial.mean_position(group)
        if np.isfinite(x).all(-1).any():
            return x
    raise ValueError(f"{trial.path or 'trial'}: no SACR / PSIS / ASIS markers to locate the sacrum")


def detect_gait_events(trial: MarkerTrial, *, min_interval: float = 0.5, min_prominence: float = 0.1
                       ) -> GaitEvents:
    """Heel strikes and toe-offs from the ``L/RHEE`` and ``L/RTOE`` markers (Zeni et al. 2008).

    Args:
        trial: A walking trial, walking along +z (:func:`read_c3d` aligns it).
        min_interval: Least time between two events of one kind and foot [s].
        min_prominence: Least rise of a peak above its surroundings [m].
    """
    sacrum = _fill_gaps(sacrum_trajectory(trial)[:, 2])
    strikes, offs = {}, {}
    for side, s in SIDES.items():
        for marker, out, sign in ((f"{s}HEE", strikes, 1.0), (f"{s}TOE", offs, -1.0)):
            if marker not in trial.marker_name:
                raise KeyError(f"{trial.path or 'trial'} has no {marker} marker for the gait events; it has "
                               f"{trial.marker_name}")
            rel = sign * (_fill_gaps(trial.marker(marker)[:, 2]) - sacrum)
            out[side] = _peaks(rel, trial.frame_rate, min_interval=min_interval, min_prominence=min_prominence)
    return GaitEvents(heel_strike=strikes, toe_off=offs)


# --- the representation -------------------------------------------------------------------------------------

def pose_layout(spec: MusculoskeletonSpec) -> dict[str, slice]:
    """Where each part of a pose Q lives: ``root_rotation`` (6), ``root_translation`` ([dx, y, dz]), and one
    slice per non-root body (6 for a ball joint, 1 for a revolute one)."""
    out = {"root_rotation": slice(0, 6), "root_translation": slice(6, 9)}
    k = 9
    for b in range(1, spec.body_count):
        if spec.joint_type[b] == JointType.BALL:
            out[spec.body_name[b]] = slice(k, k + 6)
            k += 6
    for b in range(1, spec.body_count):
        if spec.joint_type[b] == JointType.REVOLUTE:
            out[spec.body_name[b]] = slice(k, k + 1)
            k += 1
    out["size"] = slice(0, k)
    return out


def six_d(rot: np.ndarray) -> np.ndarray:
    """First two columns of rotation matrices, column 0 then column 1, [..., 3, 3] -> [..., 6]."""
    return np.concatenate([rot[..., :, 0], rot[..., :, 1]], -1)


def encode_gait(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> np.ndarray:
    """Poses Q of consecutive phase samples, [N + 1, C] joint coordinates -> [N, 101].

    The last sample only supplies the displacement of sample N - 1 (d_k = p_{k+1} - p_k, world x and z).
    """
    joint_q = np.asarray(joint_q, dtype=np.float64)
    if joint_q.ndim != 2 or joint_q.shape[0] < 2 or joint_q.shape[1] != spec.dof_count + 1:
        raise ValueError(f"joint_q must be [N + 1, {spec.dof_count + 1}] with N >= 1, got {joint_q.shape}")
    q_start, _ = coordinate_layout(spec)
    layout = pose_layout(spec)
    n = joint_q.shape[0] - 1
    out = np.zeros((n, layout["size"].stop))
    out[:, layout["root_rotation"]] = six_d(quat_to_matrix(joint_q[:n, 3:7]))
    disp = joint_q[1:, 0:3] - joint_q[:-1, 0:3]
    out[:, 6] = disp[:, 0]
    out[:, 7] = joint_q[:n, 1]
    out[:, 8] = disp[:, 2]
    rel = joint_rotations(spec, joint_q[:n])
    for b in range(1, spec.body_count):
        sl = layout[spec.body_name[b]]
        if spec.joint_type[b] == JointType.BALL:
            out[:, sl] = six_d(rel[:, b])
        else:
            out[:, sl] = joint_q[:n, q_start[b]:q_start[b] + 1]
    return out


def interpolate_joint_q(joint_q: np.ndarray, frame_time: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Joint coordinates at arbitrary times [s] within the trial: linear, root quaternion by normalised lerp
    (signs made continuous first), [T, C]."""
    q = np.asarray(joint_q, dtype=np.float64).copy()
    for i in range(1, q.shape[0]):
        if np.dot(q[i, 3:7], q[i - 1, 3:7]) < 0.0:
            q[i, 3:7] *= -1.0
    times = np.asarray(times, dtype=np.float64)
    if times.min() < frame_time[0] - 1e-9 or times.max() > frame_time[-1] + 1e-9:
        raise ValueError(f"times [{times.min():.3f}, {times.max():.3f}] s leave the trial [{frame_time[0]:.3f}, "
                         f"{frame_time[-1]:.3f}] s")
    out = np.stack([np.interp(times, frame_time, q[:, c]) for c in range(q.shape[1])], -1)
    out[:, 3:7] /= np.linalg.norm(out[:, 3:7], axis=-1, keepdims=True)
    return out


def cut_cycles(joint_q: np.ndarray, frame_time: np.ndarray, heel_strikes: np.ndarray, *, cycle_count: int = 2,
               samples_per_cycle: int = 30) -> tuple[np.ndarray, int]:
    """Phase samples of ``cycle_count`` cycles from the first heel strike, [cycle_count x S + 1, C] (the last
    row is the end of the last cycle), and the number of measured cycles used.

    Cycle j spans heel strikes j -> j + 1 (S even phase samples). Without enough strikes, the measured
    cycles are repeated in order, each copy shifted horizontally to start where the previous cycle ended.
    """
    hs = np.sort(np.asarray(heel_strikes, dtype=np.float64))
    measured = min(len(hs) - 1, cycle_count)
    if measured < 1:
        raise ValueError(f"a gait cycle needs two heel strikes of the same foot; got {len(hs)}")
    S = samples_per_cycle
    cycles = []
    for j in range(measured):
        t = hs[j] + (hs[j + 1] - hs[j]) * np.arange(S + 1) / S
        cycles.append(interpolate_joint_q(joint_q, frame_time, t))
    rows = []
    end = None
    for j in range(cycle_count):
        c = cycles[j % measured].copy()
        if end is not None:
            c[:, [0, 2]] += end[[0, 2]] - c[0, [0, 2]]
        rows.append(c[:-1])
        end = c[-1]
    rows.append(end[None])
    return np.concatenate(rows, 0), measured


# --- import -------------------------------------------------------------------------------------------------

@dataclasses.dataclass
class ImportedGait:
    """A real walking trial turned into the gait representation and the model's conditions."""

    M: np.ndarray
    """Gait representation, [cycle_count x samples_per_cycle, 101] (60 x 101): see :func:`encode_gait`; root
    translation on the clipped skeleton (x ``root_scale``)."""
    stride: float
    """Stride condition ratio: stride length / (reference stride x measured length ratio L)."""
    cadence: float
    """Cadence condition ratio: reference cycle duration / measured cycle duration."""
    stride_length: float
    """Measured stride length [m]: the root's horizontal travel per cut cycle (mean over measured cycles)."""
    cycle_duration: float
    """Measured gait cycle duration [s] (mean over measured cycles)."""
    skeleton_scales: dict[str, float]
    """Skeleton condition scales, clipped to the model's ranges (all 9)."""
    skeleton_scales_measured: dict[str, float]
    """The scales that fit the subject (the IK's skeleton)."""
    segment_length: dict[str, float]
    """Subject segment lengths from the static trial [m] (see :class:`SkeletonCalibration`)."""
    root_scale: float
    """L(clipped) / L(measured): applied to M's root translation."""
    joint_q: np.ndarray
    """IK joint coordinates per frame of the dynamic trial on the measured skeleton, [F, 57]."""
    frame_time: np.ndarray
    """Time of each dynamic frame [s] from its first frame, [F]."""
    heel_strike_time: dict[str, np.ndarray]
    """``left`` / ``right`` -> heel strike times [s]."""
    toe_off_time: dict[str, np.ndarray]
    """``left`` / ``right`` -> toe-off times [s]."""
    start_foot: str
    """Foot whose heel strikes bound the cut cycles (``left`` or ``right``)."""
    cycle_time: np.ndarray
    """Heel strike times bounding the measured cut cycles [s], [measured_cycle_count + 1]."""
    measured_cycle_count: int
    """Measured cycles in M (the rest repeat them)."""
    marker_rms_mm: dict[str, float]
    """Dynamic IK residual RMS per marker [mm] (empty for a BVH import)."""
    calibration: SkeletonCalibration | None = dataclasses.field(repr=False)
    """The static calibration (None for a BVH import)."""
    ik: IKResult | None = dataclasses.field(repr=False)
    """The dynamic IK (None for a BVH import)."""
    notes: list[str] = dataclasses.field(default_factory=list)
    """What the import had to approximate (clipped scales, repeated cycles, ratios outside the ranges)."""
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    """Wall time per stage [s]."""
    source: str = ""
    """The file it was imported from."""

    @property
    def conditions(self) -> dict[str, float]:
        """Gait and skeleton condition values by name (gait ratios as measured, skeleton clipped)."""
        return {"stride": self.stride, "cadence": self.cadence, **self.skeleton_scales}

    def summary(self) -> str:
        """A readable digest of the import."""
        lines = [f"stride {self.stride:.3f} ({self.stride_length:.3f} m), cadence {self.cadence:.3f} "
                 f"({self.cycle_duration:.3f} s cycle), {self.measured_cycle_count} measured cycle(s) from "
                 f"{self.start_foot} heel strike(s) at {np.round(self.cycle_time, 3).tolist()} s",
                 "heel strikes [s]: " + ", ".join(f"{k} {np.round(v, 3).tolist()}"
                                                  for k, v in self.heel_strike_time.items()),
                 ]
        if self.marker_rms_mm:
            lines.append(f"IK marker RMS mean {np.mean(list(self.marker_rms_mm.values())):.1f} mm, max "
                         f"{max(self.marker_rms_mm.values()):.1f} mm "
                         f"({max(self.marker_rms_mm, key=self.marker_rms_mm.get)})")
        if self.calibration is not None:
            lines.append(self.calibration.summary())
        else:
            lines.append("segment lengths [m]: " + ", ".join(f"{k} {v:.4f}" for k, v in self.segment_length.items()))
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _as_trial(x: str | os.PathLike | MarkerTrial) -> MarkerTrial:
    return x if isinstance(x, MarkerTrial) else read_c3d(x)


def check_cut_options(start_foot: str, cycle_count: int, samples_per_cycle: int) -> None:
    """Raises ``ValueError`` for options :func:`represent_gait` cannot cut a gait with."""
    if start_foot not in ("left", "right", "auto"):
        raise ValueError(f"start_foot must be one of 'left', 'right', 'auto', got {start_foot!r}")
    if cycle_count < 1 or samples_per_cycle < 2:
        raise ValueError(f"cycle_count must be >= 1 and samples_per_cycle >= 2, got {cycle_count}, {samples_per_cycle}")


def represent_gait(spec: MusculoskeletonSpec, joint_q: np.ndarray, frame_time: np.ndarray, events: GaitEvents,
                   length_ratio: float, length_ratio_clipped: float, clipped_scales: dict[str, tuple[float, float]],
                   reference: ReferenceMotion | None, *, start_foot: str, cycle_count: int, samples_per_cycle: int,
                   source: str) -> dict:
    """Cuts the cycles of a walk on the measured skeleton and derives M and the gait ratios (module docstring).

    Args:
        spec: The skeleton.
        joint_q: Joint coordinates per frame on the measured skeleton, walking along +z, [F, C].
        frame_time: Time of each frame [s], [F].
        events: Its gait events.
        length_ratio: L of the measured skeleton.
        length_ratio_clipped: L of the clipped (condition) skeleton.
        clipped_scales: The skeleton scales the ranges clipped: name -> (value needed, clipped value).
        reference: The reference cycle the ratios refer to; ``ReferenceMotion.from_bvh(spec)`` if None.
        start_foot, cycle_count, samples_per_cycle: As :func:`import_trial` takes them.
        source: The trial's name in messages.

    Returns:
        The :class:`ImportedGait` fields ``M``, ``stride``, ``cadence``, ``stride_length``, ``cycle_duration``,
        ``root_scale``, ``start_foot``, ``cycle_time``, ``measured_cycle_count`` and ``notes`` (clipped scales,
        repeated cycles, ratios outside the condition ranges).
    """
    if start_foot == "auto":
        start_foot = max(("left", "right"), key=lambda s: (len(events.heel_strike[s]), s == "left"))
    strikes = events.heel_strike[start_foot]
    if len(strikes) < 2:
        other = events.heel_strike["right" if start_foot == "left" else "left"]
        raise ValueError(f"{source}: {len(strikes)} {start_foot} heel strike(s) found "
                         f"(at {np.round(strikes, 3).tolist()} s); a gait cycle needs two "
                         f"(other foot: {np.round(other, 3).tolist()} s)")
    samples, measured = cut_cycles(joint_q, frame_time, strikes, cycle_count=cycle_count,
                                   samples_per_cycle=samples_per_cycle)
    cycle_time = strikes[:measured + 1]
    S = samples_per_cycle
    travel = [np.linalg.norm(samples[(j + 1) * S, [0, 2]] - samples[j * S, [0, 2]]) for j in range(measured)]
    stride_length = float(np.mean(travel))
    cycle_duration = float(np.mean(np.diff(cycle_time)))
    reference = reference if reference is not None else ReferenceMotion.from_bvh(spec)
    root_scale = length_ratio_clipped / length_ratio
    stride = stride_length / (reference.stride_length * length_ratio)
    cadence = reference.cycle_duration_ref / cycle_duration
    samples[:, 0:3] *= root_scale
    notes = [f"skeleton scale {name} {value:.3f} clipped to {clipped:.3f} (condition range)"
             for name, (value, clipped) in clipped_scales.items()]
    if measured < cycle_count:
        notes.append(f"the trial holds {measured} full {start_foot} cycle(s); M repeats it to fill {cycle_count}")
        warnings.warn(f"{source}: {measured} full {start_foot} gait cycle(s) measured; M repeats it to fill "
                      f"{cycle_count} cycles", UserWarning, stacklevel=3)
    ranges = {r.name: (r.lower, r.upper) for r in spec.condition_ranges if r.kind == "gait"}
    for name, value in (("stride", stride), ("cadence", cadence)):
        lo, hi = ranges.get(name, (-np.inf, np.inf))
        if not lo <= value <= hi:
            notes.append(f"{name} ratio {value:.3f} is outside the condition range [{lo}, {hi}]")
    return dict(M=encode_gait(spec, samples), stride=float(stride), cadence=float(cadence),
                stride_length=stride_length, cycle_duration=cycle_duration, root_scale=float(root_scale),
                start_foot=start_foot, cycle_time=cycle_time, measured_cycle_count=measured, notes=notes)


def import_trial(dynamic_c3d: str | os.PathLike | MarkerTrial, static_c3d: str | os.PathLike | MarkerTrial,
                 spec: MusculoskeletonSpec, *, reference: ReferenceMotion | None = None, start_foot: str = "left",
                 cycle_count: int = 2, samples_per_cycle: int = 30) -> ImportedGait:
    """Imports a walking trial: calibration, IK, events, the gait M and the gait / skeleton conditions.

    Args:
        dynamic_c3d: The walking trial (a C3D path or a :class:`MarkerTrial`).
        static_c3d: The static standing trial of the same subject and marker placement.
        spec: The skeleton (:func:`gaitwarp.sim.usd_asset.load_usd_asset`).
        reference: The reference cycle the ratios refer to; ``ReferenceMotion.from_bvh(spec)`` if None.
        start_foot: ``left``, ``right`` or ``auto`` (the foot with more full cycles, left on a tie).
        cycle_count: Cycles in M.
        samples_per_cycle: Phase samples per cycle.
    """
    check_cut_options(start_foot, cycle_count, samples_per_cycle)
    seconds = {}
    t0 = time.perf_counter()
    dynamic, static = _as_trial(dynamic_c3d), _as_trial(static_c3d)
    seconds["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    calibration = calibrate_skeleton(static, spec)
    seconds["calibrate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ik = MarkerIK(spec, calibration.marker_set, calibration.scales_measured).solve(dynamic.marker_name,
                                                                                   dynamic.position)
    seconds["ik"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    events = detect_gait_events(dynamic)
    cut = represent_gait(spec, ik.joint_q, dynamic.frame_time, events, calibration.length_ratio,
                         calibration.length_ratio_clipped, calibration.clipped, reference, start_foot=start_foot,
                         cycle_count=cycle_count, samples_per_cycle=samples_per_cycle, source=dynamic.path or "trial")
    seconds["represent"] = time.perf_counter() - t0
    return ImportedGait(**cut, skeleton_scales=dict(calibration.scales),
                        skeleton_scales_measured=dict(calibration.scales_measured),
                        segment_length=dict(calibration.segment_length), joint_q=ik.joint_q,
                        frame_time=dynamic.frame_time, heel_strike_time=events.heel_strike,
                        toe_off_time=events.toe_off, marker_rms_mm=dict(ik.marker_rms_mm), calibration=calibration,
                        ik=ik, seconds=seconds, source=dynamic.path or "")
