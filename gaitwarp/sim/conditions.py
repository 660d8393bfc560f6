"""Per-agent conditions: gait (stride, cadence), skeleton scales, femoral torsion, muscle weakness/contracture.

A :class:`Conditions` holds one row per agent as torch tensors on the simulation's device. Muscle
conditions are stored for every muscle ([agents, muscles]); muscles without a range in
condition_ranges.csv have the fixed range [1, 1]. :meth:`Conditions.validate` checks every value
against the ranges stored in the model asset and names the field, agent, condition and valid range.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .spec import MusculoskeletonSpec

GAIT_NAMES = ("stride", "cadence")
"""Column order of :attr:`Conditions.gait`."""


@dataclasses.dataclass
class ConditionLayout:
    """Names and valid ranges of every condition column, taken from the model's condition ranges."""

    skeleton_names: list[str]
    """Skeleton scale names in column order (``global`` first, then one per bone)."""
    torsion_names: list[str]
    """Femur names of the torsion columns."""
    lower: dict[str, np.ndarray]
    """Per field (gait, skeleton, torsion, muscle_length, muscle_force): lower bound of each column."""
    upper: dict[str, np.ndarray]
    """Per field: upper bound of each column."""
    column_names: dict[str, list[str]]
    """Per field: the name of each column (muscle names for the muscle fields)."""
    muscle_length_conditioned: np.ndarray
    """Muscles that have a contracture range (the C_muscle entries), [muscles], bool."""
    muscle_force_conditioned: np.ndarray
    """Muscles that have a weakness range, [muscles], bool."""

    @staticmethod
    def from_spec(spec: MusculoskeletonSpec) -> ConditionLayout:
        by_kind: dict[str, list] = {}
        for r in spec.condition_ranges:
            by_kind.setdefault(r.kind, []).append(r)
        lower, upper, names = {}, {}, {}
        gait = {r.name: r for r in by_kind.get("gait", [])}
        missing = [n for n in GAIT_NAMES if n not in gait]
        if missing:
            raise ValueError(f"model condition ranges lack gait conditions {missing}")
        lower["gait"] = np.array([gait[n].lower for n in GAIT_NAMES])
        upper["gait"] = np.array([gait[n].upper for n in GAIT_NAMES])
        names["gait"] = list(GAIT_NAMES)
        for kind in ("skeleton", "torsion"):
            rows = by_kind.get(kind, [])
            lower[kind] = np.array([r.lower for r in rows])
            upper[kind] = np.array([r.upper for r in rows])
            names[kind] = [r.name for r in rows]
        conditioned = {}
        for kind in ("muscle_length", "muscle_force"):
            lo, hi = np.ones(spec.muscle_count), np.ones(spec.muscle_count)
            mask = np.zeros(spec.muscle_count, bool)
            for r in by_kind.get(kind, []):
                m = spec.muscle_index(r.name)
                lo[m], hi[m], mask[m] = r.lower, r.upper, True
            lower[kind], upper[kind], names[kind] = lo, hi, list(spec.muscle_name)
            conditioned[kind] = mask
        return ConditionLayout(names["skeleton"], names["torsion"], lower, upper, names,
                               conditioned["muscle_length"], conditioned["muscle_force"])


FIELDS = ("gait", "skeleton", "torsion", "muscle_length", "muscle_force")


@dataclasses.dataclass
class Conditions:
    """Conditions of a batch of agents (torch tensors, float32, on one device).

    Attributes are ``[agents, columns]``; column order follows :class:`ConditionLayout`.
    """

    gait: torch.Tensor
    """Stride and cadence ratios to the reference gait, [agents, 2]."""
    skeleton: torch.Tensor
    """Skeleton length scales (global, then per bone along its long axis), [agents, 9]."""
    torsion: torch.Tensor
    """Femoral torsion [rad], > 0 rotates the distal femur internally (anteversion), [agents, 2]."""
    muscle_length: torch.Tensor
    """Contracture: ratio of each muscle's rest length l_mt0 to the reference, [agents, muscles]."""
    muscle_force: torch.Tensor
    """Weakness: ratio of each muscle's maximum isometric force f0 to the reference, [agents, muscles]."""

    @property
    def agent_count(self) -> int:
        return int(self.gait.shape[0])

    @staticmethod
    def healthy(layout: ConditionLayout, agent_count: int, device: str | torch.device = "cpu") -> Conditions:
        """All ratios 1 and no torsion: the reference anatomy at the reference gait."""
        def ones(n):
            return torch.ones((agent_count, n), dtype=torch.float32, device=device)
        return Conditions(ones(2), ones(len(layout.skeleton_names)),
                          torch.zeros((agent_count, len(layout.torsion_names)), dtype=torch.float32, device=device),
                          ones(len(layout.column_names["muscle_length"])), ones(len(layout.column_names["muscle_force"])))

    def to(self, device: str | torch.device) -> Conditions:
        return Conditions(*(getattr(self, f).to(device) for f in FIELDS))

    def select(self, agents: torch.Tensor | np.ndarray | list[int]) -> Conditions:
        """The conditions of a subset of agents (rows in the given order)."""
        idx = torch.as_tensor(agents, dtype=torch.long, device=self.gait.device)
        return Conditions(*(getattr(self, f)[idx] for f in FIELDS))

    def validate(self, layout: ConditionLayout) -> None:
        """Raises ``ValueError`` naming the first bad value (field, agent, condition) and its valid range.

        The check runs on the tensors' device; only a failing check copies values to the host.
        """
        for field in FIELDS:
            value = getattr(self, field)
            lo, hi = layout.lower[field], layout.upper[field]
            if value.ndim != 2 or value.shape[1] != lo.shape[0] or value.shape[0] != self.agent_count:
                raise ValueError(f"conditions.{field} has shape {tuple(value.shape)}, expected "
                                 f"[{self.agent_count}, {lo.shape[0]}]")
            lo_t = torch.as_tensor(lo, dtype=torch.float32, device=value.device)
            hi_t = torch.as_tensor(hi, dtype=torch.float32, device=value.device)
            # Ranges are float64 in the asset and the values float32: allow float32 rounding at the bounds.
            tol = 1e-6 * torch.clamp(value.abs(), min=1.0)
            bad = ~torch.isfinite(value) | (value < lo_t - tol) | (value > hi_t + tol)
            if bool(bad.any()):
                agent, col = map(int, torch.nonzero(bad)[0])
                name = layout.column_names[field][col]
                v = float(value[agent, col])
                raise ValueError(f"conditions.{field}[{agent}, {col}] ({name!r}) = {v:.6g} is outside "
                                 f"its valid range [{lo[col]}, {hi[col]}]")
