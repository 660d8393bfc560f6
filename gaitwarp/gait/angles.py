"""Clinical sagittal joint angles from the model's joint coordinates, the normative band, and their plot.

The model faces +z with +y up and +x to its left; the hip (D6), knee (revolute) and ankle (D6) joints'
first axis is the lateral x axis of a world-aligned joint frame, for both legs. In clinical terms:
hip flexion = -hip x-angle, knee flexion = +knee angle, ankle dorsiflexion = -ankle x-angle [deg].
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..sim.spec import MusculoskeletonSpec

NORMATIVE_PATH = Path(__file__).resolve().parents[2] / "assets" / "data" / "normative_schwartz2008.json"
"""Schwartz et al. 2008 normative kinematics (shipped under assets/data)."""

SAGITTAL = {"hip": ("Femur", -1.0, "HipAngles"), "knee": ("Tibia", 1.0, "KneeAngles"),
            "ankle": ("Talus", -1.0, "AnkleAngles")}
"""Joint -> (body name stem, sign from the joint's x-angle, normative data key)."""

CYCLE_POINTS = 51
"""Samples per gait cycle (every 2 %, as the normative data)."""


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
    """Clinical sagittal angles [deg] of one leg for each frame of joint_q [F, 57]."""
    coords = sagittal_coordinates(spec, side)
    return {j: np.degrees(SAGITTAL[j][1] * np.asarray(joint_q)[:, c]) for j, c in coords.items()}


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
