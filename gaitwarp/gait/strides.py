"""Stride length and cycle duration of a simulated walk, from its body poses: what the policy evaluation
measures against the stride and cadence it asked for.

Heel strikes follow Zeni et al. (2008) as for real trials (:func:`gaitwarp.gait.detect_gait_events`): a
maximum of the heel's (the talus body origin's) forward position relative to the pelvis. "Forward" is the
pelvis's heading at each frame, not a world axis, so a body that turns is still measured. A stride is the
pelvis's horizontal travel between two successive strikes of one foot, its duration their interval; the
strides of both feet are pooled.

A simulated walk also has its feet's true initial contacts (:func:`initial_contacts` on
:func:`foot_heights`): the instant clinical gait curves, the normative band's among them, start from. On the
simulated talus Zeni's rule fires before the foot reaches the ground: a median 11 to 20 ms on the healthy
walks of the runs evaluated so far (``heel_strike_to_initial_contact_s`` in reports/policy_eval*.json).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..sim.reference_motion import side_foot_heights
from ..sim.rotations import quat_rotate
from ..sim.spec import MusculoskeletonSpec
from .angles import phase_binned_angles
from .representation import SIDES, _peaks


@dataclasses.dataclass
class Strides:
    """The strides of one walk, both feet pooled (the left foot's, then the right's)."""

    heel_strike: dict[str, np.ndarray]
    """``left`` / ``right`` -> heel strike times [s from the first frame], ascending."""
    length: np.ndarray
    """Horizontal pelvis travel of each stride [m], [K]."""
    duration: np.ndarray
    """Duration of each stride (a gait cycle) [s], [K]."""


def measure_strides(pelvis_q: np.ndarray, heel_position: dict[str, np.ndarray], frame_rate: float, *,
                    min_interval: float = 0.5, min_prominence: float = 0.1) -> Strides:
    """Heel strikes and strides of a walk (module docstring).

    Args:
        pelvis_q: Pelvis pose per frame, position [m] and quaternion (x, y, z, w), world (+y up), [F, 7].
        heel_position: ``left`` / ``right`` -> that heel's world position per frame [m], [F, 3].
        frame_rate: Frames per second [Hz].
        min_interval: Least time between two strikes of one foot [s].
        min_prominence: Least forward swing of a heel around its strike [m].
    """
    pelvis_q = np.asarray(pelvis_q, dtype=np.float64)
    if pelvis_q.ndim != 2 or pelvis_q.shape[1] != 7:
        raise ValueError(f"pelvis_q must be [frames, 7] (position, quaternion x y z w), got {pelvis_q.shape}")
    forward = quat_rotate(pelvis_q[:, 3:7], np.array([0.0, 0.0, 1.0]))
    forward[:, 1] = 0.0
    forward /= np.maximum(np.linalg.norm(forward, axis=1, keepdims=True), 1e-9)
    times = np.arange(pelvis_q.shape[0]) / frame_rate
    strikes, lengths, durations = {}, [], []
    for side in SIDES:
        heel = np.asarray(heel_position[side], dtype=np.float64)
        if heel.shape != (pelvis_q.shape[0], 3):
            raise ValueError(f"heel_position[{side!r}] must be [{pelvis_q.shape[0]}, 3], got {heel.shape}")
        ahead = ((heel - pelvis_q[:, :3]) * forward).sum(1)
        strikes[side] = _peaks(ahead, frame_rate, min_interval=min_interval, min_prominence=min_prominence)
        at = np.zeros((0, 2))  # pelvis (x, z) at each strike; np.interp cannot read a walk of no frames
        if len(strikes[side]):
            at = np.stack([np.interp(strikes[side], times, pelvis_q[:, k]) for k in (0, 2)], axis=1)
        lengths.append(np.linalg.norm(np.diff(at, axis=0), axis=1))
        durations.append(np.diff(strikes[side]))
    return Strides(heel_strike=strikes, length=np.concatenate(lengths), duration=np.concatenate(durations))


def foot_heights(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> dict[str, np.ndarray]:
    """``left`` / ``right`` -> height [m] of that foot's lowest box corner (talus and toe boxes, the contact
    bodies) per frame, [F], for joint coordinates [F, C] on ``spec``'s own skeleton (bone scales 1: a healthy
    body; ground at y = 0, +y up)."""
    joint_q = np.asarray(joint_q, dtype=np.float64)
    if joint_q.ndim != 2:
        raise ValueError(f"joint_q must be [frames, coordinates], got shape {joint_q.shape}")
    heights = side_foot_heights(spec, joint_q)
    return {"left": heights["L"], "right": heights["R"]}


def _checked_foot_height(foot_height: np.ndarray, frame_rate: float, contact_height: float,
                         clearance: float) -> np.ndarray:
    """``foot_height`` [F] as float64, after the checks :func:`initial_contacts` and :func:`foot_offs` share."""
    h = np.asarray(foot_height, dtype=np.float64)
    if h.ndim != 1:
        raise ValueError(f"foot_height must be [frames], got shape {h.shape}")
    if frame_rate <= 0.0:
        raise ValueError(f"frame_rate must be > 0 [Hz], got {frame_rate}")
    if not 0.0 <= contact_height < clearance:
        raise ValueError(f"need 0 <= contact_height < clearance [m], got {contact_height} and {clearance}")
    return h


def initial_contacts(foot_height: np.ndarray, frame_rate: float, *, contact_height: float = 0.002,
                     clearance: float = 0.01) -> np.ndarray:
    """Initial contacts [s from the first frame] of one foot, ascending, from the height [m] of its lowest
    point per frame [F] (:func:`foot_heights`): each descent to ``contact_height`` after the foot has been
    above ``clearance`` (a swing; hysteresis, so a stance foot rocking on the ground adds none), interpolated
    between the two frames around the crossing; [K]. None before the first swing: a walk that starts in stance
    has no contact to time there. A swing that scuffs the ground (down to ``contact_height`` after clearing
    ``clearance``) lands there; a NaN frame crosses nothing."""
    h = _checked_foot_height(foot_height, frame_rate, contact_height, clearance)
    contacts, swinging = [], False
    for i in range(1, h.size):
        swinging |= h[i - 1] > clearance
        if swinging and h[i - 1] > contact_height >= h[i]:
            contacts.append((i - 1 + (h[i - 1] - contact_height) / (h[i - 1] - h[i])) / frame_rate)
            swinging = False
    return np.array(contacts)


def foot_offs(foot_height: np.ndarray, frame_rate: float, *, contact_height: float = 0.002,
              clearance: float = 0.01) -> np.ndarray:
    """Foot-offs [s from the first frame] of one foot, ascending, from the height [m] of its lowest point per
    frame [F] (:func:`foot_heights`): each last rise through ``contact_height`` before the foot clears
    ``clearance`` (the swing it starts), interpolated between the two frames around the crossing; [K]. A stance
    foot that rocks above ``contact_height`` and comes back down without clearing adds none, as in
    :func:`initial_contacts`, whose thresholds these are; a walk that starts in the air has none before it first
    stands."""
    h = _checked_foot_height(foot_height, frame_rate, contact_height, clearance)
    offs, rise = [], None
    for i in range(1, h.size):
        if h[i - 1] <= contact_height < h[i]:
            rise = (i - 1 + (contact_height - h[i - 1]) / (h[i] - h[i - 1])) / frame_rate
        elif h[i] <= contact_height:
            rise = None  # down again before clearing: the stance goes on
        if rise is not None and h[i] > clearance:
            offs.append(rise)
            rise = None
    return np.array(offs)


STRIDE_DURATION_TOLERANCE = 0.25
"""A stride whose duration is off its walk's median stride duration by more than this share is not one gait
cycle: :func:`cycle_phase` and :func:`stance_shares` leave it out. A body started mid-cycle with its foot in the
air lands a frame in, and that contact's "stride" to the next lasts 0.43 to 0.49 s of a 1.03 s cycle (two of four
healthy bodies walked by run hRH3WKA in a probe; reports/policy_training.md, Session 56)."""


def _whole_strides(strikes: np.ndarray) -> np.ndarray:
    """Which strides between successive ``strikes`` [s] (ascending) are one gait cycle, [strikes - 1] bool: in a
    walk of three strides or more, those within :data:`STRIDE_DURATION_TOLERANCE` of the median duration; of two,
    neither tells which is the cycle, so both."""
    duration = np.diff(strikes)
    if duration.size < 3:
        return np.ones(duration.size, bool)
    typical = np.median(duration)
    return np.abs(duration - typical) <= STRIDE_DURATION_TOLERANCE * typical


def stance_shares(contacts: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """Share of each gait cycle one foot spends on the ground, from its :func:`initial_contacts` and
    :func:`foot_offs` [s]: for each two successive contacts that are one cycle apart (:func:`cycle_phase`'s
    rule) with exactly one foot-off between them, (off - contact) / (next contact - contact); [K] (about 0.6 in
    typically developing walkers at free speed, the normative band's toe-off at 62 %)."""
    contacts, offs = np.asarray(contacts, dtype=np.float64), np.asarray(offs, dtype=np.float64)
    shares = []
    for start, end, whole in zip(contacts[:-1], contacts[1:], _whole_strides(contacts)):
        between = offs[(offs > start) & (offs < end)]
        if whole and len(between) == 1:
            shares.append((between[0] - start) / (end - start))
    return np.array(shares)


def cycle_phase(heel_strike: np.ndarray, frames: int, frame_rate: float) -> np.ndarray:
    """Each frame's place in its gait cycle, [F] in [0, 1): the time since the foot's last heel strike over
    the time to its next (``heel_strike`` [s from the first frame], ascending, as :class:`Strides` has them),
    each cycle normalised on its own as clinical gait curves are; NaN before the first strike and from the
    last on, where no cycle closes, and, in a walk of three strides or more, over a stride off the walk's median
    stride duration by more than :data:`STRIDE_DURATION_TOLERANCE` (a walk's start in mid-cycle, a scuff counted
    as a contact). Raises ``ValueError`` for a strike that is not finite."""
    strikes = np.asarray(heel_strike, dtype=np.float64)
    if not np.all(np.isfinite(strikes)):
        raise ValueError(f"heel_strike must be finite [s], got {strikes[~np.isfinite(strikes)][:3]}")
    times = np.arange(frames) / frame_rate
    cycle = np.searchsorted(strikes, times, side="right") - 1  # the last strike at or before each frame
    inside = (cycle >= 0) & (cycle < len(strikes) - 1)
    inside[inside] = _whole_strides(strikes)[cycle[inside]]
    phase = np.full(frames, np.nan)
    start, end = strikes[cycle[inside]], strikes[cycle[inside] + 1]
    phase[inside] = (times[inside] - start) / (end - start)
    return phase


def stride_cycle_angles(spec: MusculoskeletonSpec, walks: list[tuple[np.ndarray, np.ndarray]], frame_rate: float,
                        side: str) -> dict[str, np.ndarray]:
    """Sagittal angles [deg] of one leg ("L" or "R") over the gait cycle, [51] each, from ``walks``: pairs of
    joint coordinates per frame [F, 57] at ``frame_rate`` [Hz] and that leg's heel strikes in them [s from the
    first frame] (:attr:`Strides.heel_strike`). Every stride from one strike to the next is normalised on its
    own (:func:`cycle_phase`, which leaves out strides that are not one cycle), as the normative band's are,
    pooled over the walks
    (:func:`gaitwarp.gait.angles.phase_binned_angles`); NaN at points no stride reaches."""
    if not walks:
        raise ValueError("stride_cycle_angles needs at least one walk")
    samples, phases = [], []
    for joint_q, heel_strike in walks:
        phase = cycle_phase(heel_strike, len(joint_q), frame_rate)
        inside = ~np.isnan(phase)
        samples.append(joint_q[inside])
        phases.append(phase[inside])
    return phase_binned_angles(spec, np.concatenate(samples), np.concatenate(phases), side)
