"""Clinical sagittal joint angles from the model's joint coordinates, the normative band, and their plot.

The model faces +z with +y up and +x to its left; the hip (D6), knee (revolute) and ankle (D6) joints'
first axis is the lateral x axis of a world-aligned joint frame, for both legs. In clinical terms:
hip flexion = -hip x-angle + the pelvis's zero-pose tilt, knee flexion = +knee angle, ankle dorsiflexion =
-ankle x-angle [deg].

Plug-in-Gait measures the thigh against its pelvis frame, whose sagittal axis is the ASIS -> PSIS line, not
against the hip's joint frame, which is world-aligned at the zero pose. The model's own anatomy puts the
PSIS above the ASIS at the zero pose: the pelvis is tilted anteriorly there by :func:`pelvis_zero_pose_tilt`
(11.5 deg), so a vertical thigh at the zero pose is 11.5 deg of Plug-in-Gait hip flexion. The hip's x-angle
comes first in its Euler sequence, so the tilt adds to it exactly. The model's ASIS / PSIS markers
(:mod:`gaitwarp.gait.markers`) carry the same tilt (turned with it about the hip axis), so the hip angle of
a C3D trial does not depend on it: the IK turns the pelvis back by the tilt and the hip x-angle grows by as
much. It does set the hip angle of motions given in joint coordinates (the BVH reference walk, simulations).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..sim.reference_motion import ReferenceMotion, lowest_foot_height, side_foot_heights
from ..sim.spec import MusculoskeletonSpec

NORMATIVE_PATH = Path(__file__).resolve().parents[2] / "assets" / "data" / "normative_schwartz2008.json"
"""Schwartz et al. 2008 normative kinematics (shipped under assets/data)."""

SAGITTAL = {"hip": ("Femur", -1.0, "HipAngles"), "knee": ("Tibia", 1.0, "KneeAngles"),
            "ankle": ("Talus", -1.0, "AnkleAngles")}
"""Joint -> (body name stem, sign from the joint's x-angle, normative data key)."""

CYCLE_POINTS = 51
"""Samples per gait cycle (every 2 %, as the normative data)."""

PELVIS_LANDMARK_MUSCLES = {"ASIS": ("L_Sartorius", "R_Sartorius"),
                           "PSIS": ("L_Gluteus_Maximus", "R_Gluteus_Maximus")}
"""Landmark -> (left, right) muscle whose origin (first waypoint, on the pelvis) marks it: the sartorius
arises from the anterior superior iliac spine; the uppermost gluteus maximus band from the posterior iliac
crest at the posterior superior iliac spine."""


def _pelvis_origin(spec: MusculoskeletonSpec, muscle: str, landmark: str) -> np.ndarray:
    """World position at the zero pose [m], [3], of a muscle's origin that marks a pelvis landmark."""
    if muscle not in spec.muscle_name:
        raise ValueError(f"pelvis tilt: the model has no muscle {muscle!r}, whose origin marks the {landmark}; "
                         f"its muscles include {spec.muscle_name[:3]}")
    w = int(spec.muscle_waypoint_start[spec.muscle_index(muscle)])
    if int(spec.waypoint_body[w]) != spec.body_index("Pelvis"):
        raise ValueError(f"pelvis tilt: the origin of {muscle!r} (the {landmark}) is on body "
                         f"{spec.body_name[spec.waypoint_body[w]]!r}, not on the Pelvis")
    return spec.waypoint_position[w]


def pelvis_zero_pose_tilt(spec: MusculoskeletonSpec) -> float:
    """Plug-in-Gait pelvic tilt of the model's pelvis at the zero pose [rad], anterior positive.

    The tilt of the ASIS -> PSIS line from the horizontal, atan2(PSIS height - ASIS height, ASIS depth - PSIS
    depth), from the muscle origins of :data:`PELVIS_LANDMARK_MUSCLES`, mean of the left and right sides. The
    model's landmarks give 11.5 deg (the PSIS 2.6 cm above the ASIS over 12.8 cm of depth), about the
    normative walking tilt (Schwartz 2008: 11.6 deg, band mid). It is sensitive to the point taken for the
    ASIS: one 1 cm higher gives 6.8 deg (reports/policy_training.md, session 8).

    Raises:
        ValueError: if the model lacks one of the muscles, or its origin is not on the pelvis.
    """
    tilts = []
    for asis_muscle, psis_muscle in zip(PELVIS_LANDMARK_MUSCLES["ASIS"], PELVIS_LANDMARK_MUSCLES["PSIS"]):
        asis = _pelvis_origin(spec, asis_muscle, "ASIS")
        psis = _pelvis_origin(spec, psis_muscle, "PSIS")
        # The PSIS above the ASIS: the pelvis is turned front-down, an anterior (positive) tilt.
        tilts.append(np.arctan2(psis[1] - asis[1], asis[2] - psis[2]))
    return float(np.mean(tilts))


def sagittal_coordinates(spec: MusculoskeletonSpec, side: str) -> dict[str, int]:
    """Index into joint_q [.., 57] of each sagittal angle of one leg (``side`` "L" or "R")."""
    if side not in ("L", "R"):
        raise ValueError(f"side must be 'L' or 'R', got {side!r}")
    coords, c = {}, 7
    for b in range(1, spec.body_count):
        for joint, (stem, _, _) in SAGITTAL.items():
            if spec.body_name[b] == stem + side:
                coords[joint] = c
        c += int(spec.joint_dof_count[b])
    return coords


def sagittal_angles(spec: MusculoskeletonSpec, joint_q: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """Clinical sagittal angles [deg] of one leg for each frame of joint_q [F, 57] (hip flexion against the
    Plug-in-Gait pelvis, see the module docstring)."""
    angles = {j: np.degrees(SAGITTAL[j][1] * np.asarray(joint_q)[:, c])
              for j, c in sagittal_coordinates(spec, side).items()}
    angles["hip"] += np.degrees(pelvis_zero_pose_tilt(spec))
    return angles


def cycle_curve(values: np.ndarray, times: np.ndarray, start: float, end: float) -> np.ndarray:
    """A signal over one gait cycle [start, end] [s], resampled at :data:`CYCLE_POINTS` points."""
    t = start + (end - start) * np.linspace(0.0, 1.0, CYCLE_POINTS)
    return np.interp(t, times, values)


def phase_binned_angles(spec: MusculoskeletonSpec, joint_q: np.ndarray, cycle_phase: np.ndarray, side: str
                        ) -> dict[str, np.ndarray]:
    """Sagittal angles [deg] of one leg over the gait cycle, [51] each: the mean of the samples joint_q [T, 57]
    whose ``cycle_phase`` [T] (cycles from the leg's heel strike, in [0, 1)) rounds to each 2 % point; NaN
    where none does."""
    bins = np.clip(np.round(np.asarray(cycle_phase) * (CYCLE_POINTS - 1)).astype(int), 0, CYCLE_POINTS - 1)
    if len(bins) == 0:
        return {joint: np.full(CYCLE_POINTS, np.nan) for joint in SAGITTAL}
    return {joint: np.array([values[bins == i].mean() if np.any(bins == i) else np.nan for i in range(CYCLE_POINTS)])
            for joint, values in sagittal_angles(spec, joint_q, side).items()}


def normative_band(joint: str, speed: str = "Free", path: str | os.PathLike = NORMATIVE_PATH):
    """(percent of cycle, lower, upper) of the normative sagittal angle [deg], each [51]."""
    with open(path) as f:
        rows = np.array(json.load(f)["Schwartz2008"][speed][SAGITTAL[joint][2]]["X"])
    return rows[:, 0], rows[:, 1], rows[:, 2]


def band_fraction(curve: np.ndarray, joint: str) -> float:
    """Fraction of the cycle where a [51] curve lies inside the normative band."""
    _, lo, hi = normative_band(joint)
    return float(np.mean((curve >= lo) & (curve <= hi)))


def normative_reference(spec: MusculoskeletonSpec, reference: ReferenceMotion, speed: str = "Free"
                        ) -> ReferenceMotion:
    """The reference cycle with the sagittal hip, knee and ankle angles of both legs set to the middle of the
    normative band (Schwartz 2008, ``speed``), the rest of the pose the walk's.

    Each leg's normative cycle starts at that leg's heel strike in ``reference`` (Zeni's rule,
    :meth:`ReferenceMotion.heel_strike_phase`); the right leg's is half a cycle from the left's, so a
    symmetric cycle stays symmetric. The changed legs would float or sink, so the root height is moved, phase
    by phase, to put the lowest foot-box corner on the ground. The walk's own knee and ankle lie in the band
    for only 20 and 22 % of the cycle (its hip 86 %), short of the 80 % a policy imitating it is asked for
    (``gaitwarp demo``'s ``normative_band_fraction.reference``; reports/policy_training.md, Sessions 8 and 25).
    """
    q = reference.joint_q.copy()
    phase = np.arange(reference.phase_count) / reference.phase_count
    heel_strike_left = reference.heel_strike_phase(spec, "L")
    tilt = np.degrees(pelvis_zero_pose_tilt(spec))
    for side, heel_strike in (("L", heel_strike_left), ("R", (heel_strike_left + 0.5) % 1.0)):
        cycle = (phase - heel_strike) % 1.0
        for joint, c in sagittal_coordinates(spec, side).items():
            pct, lo, hi = normative_band(joint, speed)
            clinical = np.interp(cycle, pct / 100.0, (lo + hi) / 2.0, period=1.0)
            # Inverse of sagittal_angles: the sign is +-1, and the hip's clinical angle includes the pelvis tilt.
            q[:, c] = np.radians(SAGITTAL[joint][1] * (clinical - (tilt if joint == "hip" else 0.0)))
    q[:, 1] -= lowest_foot_height(spec, q)
    return reference.with_coordinates(spec, q)


LANDING_WINDOW = (0.64, 0.985)
"""Part of each leg's cycle (from its heel strike) in which :func:`landing_normative_reference` holds its foot
above the other: from just after toe-off (62 % in the normative band) to 1.5 % before its next initial contact."""


def landing_normative_reference(spec: MusculoskeletonSpec, reference: ReferenceMotion, speed: str = "Free", *,
                                clearance: float = 0.015, band_margin_deg: float = 1.0, iterations: int = 400
                                ) -> ReferenceMotion:
    """:func:`normative_reference` with its sagittal angles moved inside the band so that each foot lands at
    its own heel strike.

    On this skeleton the band's middle puts the swing foot level with the stance foot 11 % of the cycle before
    the heel strike it is anchored at (its lowest corner reaches the ground at 14 % instead of 25 % of the
    walk's cycle): a body that tracked it would land early, and its curves, read from that contact, would lag
    the band. Here the hip, knee and ankle angles of the right leg get offsets [deg] per phase, the left leg
    the same half a cycle later (the cycle stays symmetric), that keep the swing foot's lowest corner
    ``clearance`` [m] above the stance foot's over :data:`LANDING_WINDOW` of its cycle (1.5 cm: about a
    healthy walker's least toe clearance in swing, 1.3 cm on average in Winter 1992), each offset within the
    band less ``band_margin_deg``; among those, the offsets with the least sum of squares (relative to the
    band's half-width) and of second differences over the phase. Found by ``iterations`` of Adam on a
    quadratic penalty of the clearance (the foot heights' derivatives by finite differences: each foot's
    height at a phase depends only on that phase's angles). The root height is then set, as there, to put
    the lowest foot corner on the ground.

    Raises:
        ValueError: if the reference has an odd number of phases (no half-cycle shift on its grid).
    """
    base = normative_reference(spec, reference, speed)
    n = base.phase_count
    if n % 2:
        raise ValueError(f"landing_normative_reference: the reference has {n} phases; the left leg's offsets are "
                         f"the right's half a cycle later, which needs an even number")
    joints = list(SAGITTAL)
    coords = {side: [sagittal_coordinates(spec, side)[j] for j in joints] for side in ("R", "L")}
    radians_per_deg = np.radians([SAGITTAL[j][1] for j in joints])[:, None]  # clinical deg -> coordinate
    heel_strike = {"L": reference.heel_strike_phase(spec, "L")}
    heel_strike["R"] = (heel_strike["L"] + 0.5) % 1.0
    cycle = {side: (np.arange(n) / n - heel_strike[side]) % 1.0 for side in ("R", "L")}  # each leg's cycle
    bands = [normative_band(j, speed) for j in joints]  # (percent, lower, upper) each
    half_width = np.stack([np.interp(cycle["R"], pct / 100.0, (hi - lo) / 2.0, period=1.0)
                           for pct, lo, hi in bands])  # [3, n] on the right leg's phases
    bound = half_width - band_margin_deg
    window = {side: (cycle[side] >= LANDING_WINDOW[0]) & (cycle[side] <= LANDING_WINDOW[1]) for side in ("R", "L")}
    eps = 0.01  # [deg]

    def angles(offset):
        """Joint coordinates [7, n, C]: the offset cycle, then each leg's angle j moved by eps in turn."""
        q = np.repeat(base.joint_q[None], 7, axis=0)
        for side, o in (("R", offset), ("L", np.roll(offset, n // 2, axis=1))):
            q[:, :, coords[side]] += (radians_per_deg * o).T
        for k in range(3):
            q[1 + k, :, coords["R"][k]] += radians_per_deg[k, 0] * eps
            q[4 + k, :, coords["L"][k]] += radians_per_deg[k, 0] * eps
        return q

    def second_difference(x):
        return np.roll(x, -1, axis=1) - 2.0 * x + np.roll(x, 1, axis=1)

    offset = np.zeros((3, n))
    moment, square = np.zeros_like(offset), np.zeros_like(offset)
    stiffness = 1.0e5  # of the penalty [1/m^2]: a 1 mm shortfall at one phase costs 0.1, offsets of a third of
    # the half-widths at every phase as much
    for step in range(1, iterations + 1):
        z = side_foot_heights(spec, angles(offset))
        dz_right = (z["R"][1:4] - z["R"][0]) / eps  # [3, n]: right foot height per deg of the right leg's angle
        dz_left = (z["L"][4:7] - z["L"][0]) / eps
        short_right = np.maximum(0.0, clearance - (z["R"][0] - z["L"][0])) * window["R"]
        short_left = np.maximum(0.0, clearance - (z["L"][0] - z["R"][0])) * window["L"]
        # The right leg's offset at phase i moves the right foot at i and the left foot at i + n/2.
        grad = 2.0 * stiffness * ((short_left - short_right) * dz_right
                                  + np.roll((short_right - short_left) * dz_left, -(n // 2), axis=1))
        grad += 2.0 * offset / half_width ** 2 / offset.size
        grad += 2.0 * second_difference(second_difference(offset) / half_width ** 2) / offset.size
        moment = 0.9 * moment + 0.1 * grad
        # A short memory of the squared gradient: the penalty's, large while the feet are short, would
        # otherwise shrink the regulariser's steps long after the clearance is met.
        square = 0.9 * square + 0.1 * grad ** 2
        rate = 0.15 * 0.99 ** (step / 4)  # [deg]
        offset -= rate * (moment / (1 - 0.9 ** step)) / (np.sqrt(square / (1 - 0.9 ** step)) + 1e-12)
        offset = np.clip(offset, -bound, bound)
    q = angles(offset)[0]
    q[:, 1] -= lowest_foot_height(spec, q)
    return base.with_coordinates(spec, q)


def plot_sagittal(curves: dict[str, dict[str, np.ndarray]], path: str | os.PathLike, title: str = "") -> None:
    """PNG of hip, knee and ankle curves ({label: {joint: [51]}}) over the normative band (atomic write)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, joint in zip(axes, SAGITTAL):
        pct, lo, hi = normative_band(joint)
        ax.fill_between(pct, lo, hi, color="0.85", label="normative band (Schwartz 2008)")
        for i, (label, by_joint) in enumerate(curves.items()):
            if joint in by_joint:
                ax.plot(pct, by_joint[joint], color=f"C{i}", label=label)
        ax.set_title(f"{joint} {'dorsiflexion' if joint == 'ankle' else 'flexion'} [deg]")
        ax.set_xlabel("gait cycle [%]")
    axes[0].legend(fontsize=7, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = str(path)
    fig.savefig(path + ".tmp.png", dpi=100)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)
