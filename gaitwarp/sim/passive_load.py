"""Passive muscle load against the muscles' active capacity: whether a body can hold a pose at all.

A contracture shortens a musculotendon's rest length, so in a given pose its fibres are stretched further and
its passive force J^T P rises. Holding the pose takes active muscle torque against it at every DoF; the most
the muscles can give there is their torque at full activation on the side that opposes it (each muscle
at its isometric force-length point in that pose: no fibre velocity). Where the passive torque is larger,
no activation pattern holds the pose, before gravity, ground contact or the dynamics of the gait ask for more:
a necessary condition on the pose, per DoF, each DoF taken alone (a muscle that helps at one DoF may hinder at
another, so the bound is optimistic).

What the gait asks for on top is torque: weakness scales a muscle's force down, and a body whose muscles
cannot give, even at full activation, the joint torques a healthy body's muscles gave walking the cycle
(:func:`reference_demand_ratio`) cannot walk it that way either, whatever its passive load.
"""

from __future__ import annotations

from typing import Callable

import torch
import warp as wp

from .reference_motion import ReferenceMotion
from .simulator import Simulator


def _split_active(sim: Simulator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """J^T P and each DoF's active torque at full activation split by sign (what its muscles can turn it either
    way), [A, D] each, in ``sim``'s current state."""
    jta, jtp = sim.torch("jta"), sim.torch("jtp")
    entry_dof = wp.to_torch(sim.msm.muscles.entry_dof)
    positive = torch.zeros_like(jtp).index_add_(1, entry_dof, jta.clamp(min=0.0))
    negative = torch.zeros_like(jtp).index_add_(1, entry_dof, jta.clamp(max=0.0))
    return jtp, positive, negative


def passive_to_active_ratio(sim: Simulator) -> torch.Tensor:
    """|J^T P| over the active torque at full activation that opposes it, per agent and joint DoF, [A, D - 6],
    for ``sim``'s current state (after :meth:`Simulator.eval_jacobians`; its muscles' tensions per unit
    activation as :meth:`Simulator.eval_muscles` left them). Above 1 no activation pattern holds the pose
    at that DoF. The free root's six rows are left out: the muscles pull the body on itself there."""
    jtp, positive, negative = _split_active(sim)
    opposing = torch.where(jtp > 0.0, -negative, positive)
    ratio = jtp.abs() / opposing.clamp(min=torch.finfo(jtp.dtype).tiny)
    # A DoF no muscle crosses carries no passive torque either: 0, not 0 / 0.
    return torch.where(jtp == 0.0, torch.zeros_like(ratio), ratio)[:, 6:]


def torque_reach(sim: Simulator) -> tuple[torch.Tensor, torch.Tensor]:
    """The least and the most joint torque [N m] the muscles give at each DoF in ``sim``'s current state, [A, D - 6]
    each (after :meth:`Simulator.eval_jacobians`): J^T P plus the active torque at full activation of all the
    muscles that turn the DoF the one way, or the other (activations in [0, 1], each muscle at its isometric
    force-length point, each DoF taken alone: optimistic, as :func:`passive_to_active_ratio`)."""
    jtp, positive, negative = _split_active(sim)
    return (jtp + negative)[:, 6:], (jtp + positive)[:, 6:]


def demand_to_reach_ratio(demand: torch.Tensor, lowest: torch.Tensor, highest: torch.Tensor) -> torch.Tensor:
    """How far a joint torque ``demand`` [N m] lies beyond the muscles' reach [``lowest``, ``highest``]
    (:func:`torque_reach`), any shape they broadcast to: at most 1 within it, above 1 outside. Beyond the far end
    (weakness), the demand over the reach on its side; short of the near end (a contracture whose passive torque,
    even with every muscle against it, stays above a demand of its own sign), that torque over the demand;
    infinite where even full activation leaves the torque on the other side of 0; 0 where no torque is asked
    of a DoF that can give none (one no muscle crosses)."""
    # Mirrored so that the demand is positive: its reach on its side ``far``, the torque left relaxed ``near``.
    positive = demand >= 0.0
    far = torch.where(positive, highest, -lowest)
    near = torch.where(positive, lowest, -highest)
    asked = demand.abs()
    tiny = torch.finfo(demand.dtype).tiny  # the divisions' zeros fall in the branches torch.where discards
    beyond = torch.where(far > 0.0, asked / far.clamp(min=tiny), torch.full_like(asked, torch.inf))
    short = torch.where(near > 0.0, near / asked.clamp(min=tiny), torch.zeros_like(asked))
    ratio = torch.maximum(beyond, short)
    zero = torch.where((lowest <= 0.0) & (highest >= 0.0), torch.zeros_like(ratio), torch.full_like(ratio, torch.inf))
    return torch.where(demand == 0.0, zero, ratio)


def _hold(sim: Simulator, q: torch.Tensor) -> None:
    """Puts ``sim``'s bodies in poses ``q`` [A, coords] at rest (the muscles at their isometric force-length
    points), with their Jacobians current; overwrites ``sim``'s state."""
    sim.reset(joint_q=q)
    sim.eval_jacobians()


def _held_still(sim: Simulator, q: torch.Tensor) -> torch.Tensor:
    """:func:`passive_to_active_ratio` of ``sim``'s bodies held still in poses ``q`` [A, coords], [A, D - 6];
    overwrites ``sim``'s state."""
    _hold(sim, q)
    return passive_to_active_ratio(sim)


def _cycle(sim: Simulator, reference: ReferenceMotion, phases: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``phases`` evenly spaced phases of the cycle for each of ``sim``'s agents, [phases, A], and the reference
    poses there on each agent's own skeleton, stride and cadence (its model's conditions), [phases, A, coords]."""
    if phases < 1:
        raise ValueError(f"phases must be >= 1, got {phases}")
    msm = sim.msm
    phase = (torch.arange(phases, device=wp.device_to_torch(sim.device)) / phases)[:, None].expand(-1, msm.agent_count)
    poses = torch.stack([reference.pose_for_conditions(p, msm.conditions, msm.condition_layout.skeleton_names)[0]
                         for p in phase])
    return phase, poses


def reference_passive_ratio(sim: Simulator, reference: ReferenceMotion, *, phases: int = 20,
                            offset_at: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
    """:func:`passive_to_active_ratio` of each of ``sim``'s bodies (its model's conditions) held still in the
    poses of ``reference`` at ``phases`` evenly spaced phases of the cycle, on its own skeleton, stride and
    cadence, bent by ``offset_at(phase [A])`` [A, coords] (rad; :meth:`GaitEnv.reference_offset`) if given,
    [phases, A, D - 6]. Overwrites ``sim``'s state."""
    phase, poses = _cycle(sim, reference, phases)
    return torch.stack([_held_still(sim, q if offset_at is None else q + offset_at(p)) for p, q in zip(phase, poses)])


def reference_demand_ratio(sim: Simulator, reference: ReferenceMotion, demand: torch.Tensor, *,
                           scale: torch.Tensor | None = None,
                           offset_at: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
    """:func:`demand_to_reach_ratio` of joint torques ``demand`` [phases, D - 6] (N m, at evenly spaced phases of
    the cycle, e.g. what the muscles gave a healthy body walking it), times ``scale`` [A] per body if given, for
    each of ``sim``'s bodies held still in the poses of ``reference`` at those phases (on its own skeleton,
    stride and cadence, bent by ``offset_at(phase [A])`` [A, coords] if given), [phases, A, D - 6]. Above 1 the
    body's muscles cannot give that torque there even at full activation: a necessary condition for walking the
    cycle as that gait did (isometric, each DoF alone), which weakness, not only contracture, breaks.
    Overwrites ``sim``'s state."""
    phase, poses = _cycle(sim, reference, demand.shape[0])
    ratios = []
    for p, q, torque in zip(phase, poses, demand):
        _hold(sim, q if offset_at is None else q + offset_at(p))
        wanted = torque[None, :] if scale is None else scale[:, None] * torque[None, :]
        ratios.append(demand_to_reach_ratio(wanted, *torque_reach(sim)))
    return torch.stack(ratios)


def holding_offsets(sim: Simulator, reference: ReferenceMotion, coordinate_groups: list[list[int]], *,
                    threshold: float, candidates: torch.Tensor, phases: int) -> torch.Tensor:
    """Offsets [rad] of the reference's coordinates that let each of ``sim``'s bodies (its model's conditions)
    hold the cycle, at ``phases`` evenly spaced phases of it, [phases, A, coords] (0 but at the grouped
    coordinates).

    For each group of coordinates in turn (both ankles, then both knees, then both hips: distal first, as each
    two-joint muscle couples a joint to the next one up), with the offsets found so far applied, each
    coordinate takes at each phase the candidate offset of the smallest magnitude (``candidates`` [K], rad) at
    which the :func:`passive_to_active_ratio` of its DoF is at most ``threshold`` (of two, the one listed
    first); where none is, the candidate of the smallest load. Per phase, so that a contracted calf bends the
    ankle where the cycle dorsiflexes it and leaves the swing's plantar flexion alone. Overwrites ``sim``'s
    state."""
    candidates = candidates[candidates.abs().argsort(stable=True)]  # the first that holds is the smallest
    _, poses = _cycle(sim, reference, phases)
    offset = torch.zeros_like(poses)
    for group in coordinate_groups:
        dofs = [c - 7 for c in group]  # coordinates count the root's 7, the ratio's DoFs none of its 6
        load = torch.empty((candidates.shape[0], *poses.shape[:2], len(group)), device=poses.device)
        for c, candidate in enumerate(candidates):  # [K, phases, A, group]
            bent = poses + offset
            bent[:, :, group] += candidate
            for k in range(phases):
                load[c, k] = _held_still(sim, bent[k])[:, dofs]
        holds = load <= threshold
        # The first candidate that holds (argmax of a bool picks the first True); with none, the least loaded.
        pick = torch.where(holds.any(0), holds.int().argmax(0), load.argmin(0))
        offset[:, :, group] = candidates[pick]
    return offset
