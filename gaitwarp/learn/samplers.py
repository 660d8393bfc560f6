"""Condition samplers for data generation and training resets: uniform and grid (corner) sampling.

Bidirectional GaitNet samples anatomies either uniformly in their ranges or on the "grid": each
condition at its minimum or maximum plus a little noise, which covers severe pathologies better
(paper, Table 1). A curriculum ``level`` in [0, 1] blends the anatomy from healthy (0) to the sampled
value (1), for every agent alike or, with ``level_per_agent``, at each agent's own level drawn uniformly in
[0, ``level``] (with ``top_share``, that share of the agents at ``level`` itself); the gait conditions (stride,
cadence) are always sampled over their whole range.
"""

from __future__ import annotations

import enum

import torch

from ..sim.conditions import FIELDS, ConditionLayout, Conditions

ANATOMY_FIELDS = ("skeleton", "torsion", "muscle_length", "muscle_force")


class SamplingMode(enum.Enum):
    """How anatomy conditions are drawn."""

    UNIFORM = "uniform"
    """Anywhere in the valid range."""
    GRID = "grid"
    """At the minimum or maximum (each with probability 1/2), plus uniform noise of ``grid_noise`` x range."""


class ConditionSampler:
    """Draws :class:`~gaitwarp.sim.conditions.Conditions` on one device.

    Args:
        layout: Condition names and ranges (``MusculoskeletalModel.condition_layout``).
        mode: Uniform or grid sampling of the anatomy.
        device: Torch device of the sampled tensors.
        grid_noise: Noise of grid samples as a fraction of each range.
    """

    def __init__(self, layout: ConditionLayout, mode: SamplingMode = SamplingMode.UNIFORM, *,
                 device: str | torch.device = "cpu", grid_noise: float = 0.05):
        self.layout, self.mode, self.device, self.grid_noise = layout, SamplingMode(mode), torch.device(device), grid_noise
        self._lower = {f: torch.as_tensor(layout.lower[f], dtype=torch.float32, device=self.device) for f in FIELDS}
        self._upper = {f: torch.as_tensor(layout.upper[f], dtype=torch.float32, device=self.device) for f in FIELDS}
        healthy = Conditions.healthy(layout, 1, self.device)
        self._healthy = {f: getattr(healthy, f)[0] for f in FIELDS}

    def sample(self, count: int, generator: torch.Generator | None = None, *, level: float = 1.0,
               level_per_agent: bool = False, top_share: float = 0.0) -> Conditions:
        """``count`` conditions; the anatomy at curriculum ``level`` (0 healthy, 1 the full range), or with
        ``level_per_agent`` at each agent's own level, uniform in [0, ``level``], but for a ``top_share`` of the
        agents (each with that probability), drawn at ``level`` itself.

        Per agent, every batch drawn includes bodies near healthy. At one level for all, the hundreds of anatomy
        conditions of each agent average out near the same blend, so once the level is above 0 a healthy
        body (every condition at its healthy value at once) lies far from every body drawn, though each of
        its conditions alone lies within the drawn spread (reports/policy_training.md, Session 22). The uniform
        levels, in turn, put few agents near ``level``: a share at ``level`` keeps the bodies the evaluation
        draws at level 1 in a batch of the full range (Session 28)."""
        if not 0.0 <= level <= 1.0:
            raise ValueError(f"curriculum level must be in [0, 1], got {level}")
        if not 0.0 <= top_share <= 1.0:
            raise ValueError(f"top_share must be in [0, 1], got {top_share}")
        blend = level * torch.rand((count, 1), generator=generator, device=self.device) if level_per_agent else level
        if level_per_agent and top_share > 0.0:
            # Drawn after the levels, so that without a share the generator's stream is what it was before.
            top = torch.rand((count, 1), generator=generator, device=self.device) < top_share
            blend = torch.where(top, level, blend)
        out = {}
        for f in FIELDS:
            lo, hi = self._lower[f], self._upper[f]
            u = torch.rand((count, lo.shape[0]), generator=generator, device=self.device)
            if f in ANATOMY_FIELDS and self.mode == SamplingMode.GRID:
                corner = torch.rand((count, lo.shape[0]), generator=generator, device=self.device) < 0.5
                noise = self.grid_noise * u
                u = torch.where(corner, noise, 1.0 - noise)
            value = lo + u * (hi - lo)
            if f in ANATOMY_FIELDS and (level_per_agent or level != 1.0):
                value = self._healthy[f] + blend * (value - self._healthy[f])
            out[f] = value
        return Conditions(**out)
