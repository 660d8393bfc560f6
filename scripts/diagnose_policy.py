"""How much of a policy's time upright its residuals earn: the policy against zero residuals (its own muscle
network either way), and the size of its actions.

    python scripts/diagnose_policy.py --policy assets/policy/policy.pt --device cpu --agents 24 --seconds 2

Healthy agents start from random phases of the reference cycle; each runs until its first fall or
``--seconds``. A policy that has learned to balance keeps agents up much longer than zero residuals (the PD
targets then follow the reference cycle exactly); one that has not yet uses small actions (|action| x
residual_scale is the residual in rad). The policy also runs, from the same starts, on anatomies drawn as the
training drew them, up to the export's curriculum level (``trained_anatomies``, still at stride = cadence =
1): it keeps those up but not the healthy ones when the training never drew a body near healthy (Session 22 of
reports/policy_training.md). It also replays the training's own episodes (conditions drawn as the training
drew them, all strides and cadences, sampled actions, re-conditioning rounds; 2 x ``--agents`` agents for 2 x
``--seconds``) and reports their falls per agent and second, the ``episode/falls_per_agent_s`` of the training
log. As a yardstick for the muscles it also tracks the policy's reference cycle with ideal joint torques (Newton's
implicit PD actuators at the skeleton file's kp, no muscles, no policy) from the same kind of start. And it
tells which way the agents fall: forward, backward or sideways, by where the head lies from the midpoint of
the ankles (heading frame) at each agent's last control step upright. Where the full anatomy range stops it:
the policy also runs on bodies drawn over the full range (``full_range``, stride = cadence = 1) and on healthy
bodies with one anatomy field drawn over its full range, the rest healthy (``full_range_<field>_only``: the
skeleton's length scales, femoral torsion, contracture, weakness), and reports for each set of bodies the passive
muscle torque J^T P in the start poses (``<name>_start_passive_torque``: its largest magnitude over the joints,
and the DoFs where it is largest) and, where the policy runs, the share of its residual actions at the env's
``action_clip`` while upright (``<name>_residuals_at_clip_share``: whether their reach binds; the three DoFs
where it binds most, ``<name>_residuals_at_clip_top_dofs``). ``--env KEY=VALUE`` runs the policy and the zero
residuals with that :class:`GaitEnvConfig` option instead of the policy's own (e.g.
``--env balance_feedback=1``, ``--env stance_ankle_feedback=0``; ``--env reference_sagittal=bvh`` runs the ideal
PD tracking on that cycle too); the replay of the training's episodes keeps the policy's own. For the healthy
bodies it splits the right hip's, knee's and ankle's PD targets into the reference cycle's angle, its lead by
``reference_velocity_damping``, the policy's residual and the balance feedback, with the joint's own angle, by
twentieths of the cycle from the right heel strike on the reference's phase (``right_leg_deg_by_cycle_twentieth``,
clinical degrees: whether a joint lags its target or the target itself is late; ``right_leg_lag_percent_of_cycle``,
by circular cross-correlation of those bins: how far the target runs ahead of the reference, the angle behind its
target and behind the reference), and the torque the PD asks of each of those joints against the one its muscles
give, with the least and the most they could give there at full activation (``right_leg_torque_Nm_by_cycle_twentieth``,
in the same clinical sense: whether the muscles deliver, and whether they could). It
also counts, per hidden layer of the policy's and the value's MLP, the share of units live on the healthy bodies'
start observations (``policy_live_units``, :meth:`ActorCritic.live_units`): a layer at 0 leaves actions that do
not depend on the state (Session 36 of reports/policy_training.md). Prints one JSON object, and writes it to
``--out`` if given.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import torch
import warp as wp
from tqdm import tqdm

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.gait.angles import SAGITTAL, sagittal_coordinates  # noqa: E402
from gaitwarp.learn.checkpoint import load_checkpoint  # noqa: E402
from gaitwarp.learn.samplers import ANATOMY_FIELDS, ConditionSampler  # noqa: E402
from gaitwarp.sim.conditions import FIELDS, ConditionLayout, Conditions  # noqa: E402
from gaitwarp.sim.gait_env import (FOOT_BODIES, HEAD_BODY, env_options_from, ideal_pd_steps_to_first_fall,  # noqa: E402
                                   policy_environment, steps_to_first_fall, trained_conditions)
from gaitwarp.sim.passive_load import torque_reach  # noqa: E402
from gaitwarp.sim.reference_motion import ReferenceMotion  # noqa: E402
from gaitwarp.sim.rotations import torch_heading, torch_to_heading_frame  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402


def head_offset_from_ankles(body_q: torch.Tensor, head: int, ankles: list[int]) -> torch.Tensor:
    """Head minus the midpoint of the ankles (body indices), in each agent's heading frame (x lateral, z forward)
    [m], [A, 3], from body poses [A, B, 7]."""
    midpoint = body_q[:, ankles, :3].mean(1)
    return torch_to_heading_frame(body_q[:, head, :3] - midpoint, *torch_heading(body_q[:, 0, 3:7]))


def fall_directions(offset: torch.Tensor, fell: torch.Tensor) -> dict[str, int]:
    """Counts of agents that fell ``forward``, ``backward`` or ``sideways`` (the larger horizontal component of
    their head's offset [A, 3] from the ankles, heading frame) and of agents that did not (``upright``)."""
    forward = offset[:, 2].abs() >= offset[:, 0].abs()
    return {"forward": int((fell & forward & (offset[:, 2] > 0)).sum()),
            "backward": int((fell & forward & (offset[:, 2] <= 0)).sum()),
            "sideways": int((fell & ~forward).sum()), "upright": int((~fell).sum())}


LEG_PARTS = ("reference", "lead", "residual", "feedback", "actual")
"""A joint's PD target is reference + lead + residual + feedback (``lead``: ``reference_velocity_damping``'s, 0
without); ``actual`` is its angle (all clinical deg)."""

TARGET_PARTS = LEG_PARTS[:-1]
"""The parts that add up to the PD target."""


def right_leg_parts(env, actions: torch.Tensor) -> torch.Tensor:
    """The right hip's, knee's and ankle's (:data:`SAGITTAL`'s order) target parts (``GaitEnv.pd_target_parts``)
    and angles (:data:`LEG_PARTS`, clinical [deg]) before the control step that takes ``actions`` [A, actions],
    [A, 3, 5]."""
    columns = sagittal_coordinates(env.spec, "R")
    reference_q, lead, residual, feedback = env.pd_target_parts(env.clip_actions(actions))
    q = env.sim.torch("joint_q")
    rows = []
    for joint, (_, sign, _) in SAGITTAL.items():
        c = columns[joint]
        rows.append(sign * torch.rad2deg(torch.stack([reference_q[:, c], lead[:, c - 7], residual[:, c - 7],
                                                      feedback[:, c - 7], q[:, c]], 1)))
    return torch.stack(rows, 1)


def percent_of_cycle_behind(lagging: list[float], leading: list[float], upsample: int = 100) -> float:
    """How far the cyclic curve ``lagging`` trails ``leading`` [% of the cycle], both sampled at the same evenly
    spaced phases [bins]: the shift d maximising the circular cross-correlation of the mean-free curves, linearly
    interpolated ``upsample`` times finer (the bins alone resolve only 5 % for twentieths), so that lagging(t) ~
    leading(t - d); negative when ``lagging`` leads, in (-50, 50]."""
    bins = len(leading)
    fine = torch.arange(bins * upsample, dtype=torch.float64) / upsample

    def resampled(curve):
        closed = torch.tensor(list(curve) + [curve[0]], dtype=torch.float64)
        below = fine.floor().long()
        x = closed[below] + (fine - below) * (closed[below + 1] - closed[below])
        return x - x.mean()

    a, b = torch.fft.rfft(resampled(lagging)), torch.fft.rfft(resampled(leading))
    correlation = torch.fft.irfft(a * b.conj(), n=bins * upsample)  # [k] = sum_t lagging(t + k) leading(t)
    shift = int(correlation.argmax())
    if shift > bins * upsample // 2:
        shift -= bins * upsample
    return 100.0 * shift / (bins * upsample)


LEG_TORQUES = ("desired", "muscles", "muscles_least", "muscles_most")
"""tau_des, the torque the PD asks for, J^T tension, the one the muscles give, at a joint [N m], and the least and
the most the muscles could give it (:func:`gaitwarp.sim.passive_load.torque_reach` at the step's muscle lengths
and velocities: each joint taken alone, so optimistic)."""


def right_leg_torques(env) -> torch.Tensor:
    """The right hip's, knee's and ankle's :data:`LEG_TORQUES` at the last substep [N m], signed as their clinical
    angles (flexion, knee flexion, dorsiflexion positive), [A, 3, 4]. The reach is read from the muscles' J^T A
    and J^T P after the step, which its restart of fallen agents re-evaluates: one substep newer than the rest."""
    columns = sagittal_coordinates(env.spec, "R")
    desired, muscles = wp.to_torch(env.controller.desired_torque), env.sim.torch("joint_f")
    lowest, highest = torque_reach(env.sim)
    # desired_torque and the reach skip the root's 6 DoFs, joint_f has them; coordinate c is rotational DoF c - 7.
    rows = []
    for joint, (_, sign, _) in SAGITTAL.items():
        c = columns[joint]
        # A negative clinical sign swaps which end of the reach is the least.
        ends = sign * torch.stack([lowest[:, c - 7], highest[:, c - 7]], 1)
        rows.append(torch.cat([sign * torch.stack([desired[:, c - 7], muscles[:, c - 1]], 1),
                               ends.amin(1, keepdim=True), ends.amax(1, keepdim=True)], 1))
    return torch.stack(rows, 1)


def passive_torque_summary(torque: torch.Tensor, names: list[str]) -> dict:
    """Passive muscle torque J^T P [N m] of agents [A, D] in a pose: the mean over agents of its largest
    magnitude over the joints' DoFs (``names``, ``MusculoskeletonSpec.joint_dof_names``), and the three DoFs of
    the largest mean magnitude. The free root's six rows are left out: the muscles pull the body on itself, and
    the root is no joint a muscle turns."""
    magnitude = torque[:, 6:].abs()
    mean = magnitude.mean(0)
    top = mean.argsort(descending=True)[:3]
    return {"mean_largest_Nm": round(float(magnitude.max(1).values.mean()), 1),
            "largest_dofs_Nm": {names[int(d)]: round(float(mean[d]), 1) for d in top}}


def upright_steps(env, act, steps: int, leg_bins: int = 0
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, int], dict | None, torch.Tensor]:
    """Control steps each agent stays up before its first fall [A], the mean |action| per action dimension
    over the agents still up after the step [actions], the share of those actions at ``action_clip`` or beyond
    (the env clips them there) [actions], :func:`fall_directions` of the first falls, with
    ``leg_bins`` > 0 the right leg's :func:`right_leg_parts` before each step and :func:`right_leg_torques` of
    the step, averaged over those agents in that many bins of the cycle from the right heel strike ({joint:
    {part or torque: [bins]}}, NaN where no sample fell; else None), and the
    passive muscle torque J^T P at the start pose [N m], [A, D]."""
    magnitude = torch.zeros(env.num_actions, device=env.device)
    at_clip = torch.zeros(env.num_actions, device=env.device)
    samples = torch.zeros((), device=env.device)
    if leg_bins:
        leg_sum = torch.zeros((leg_bins, len(SAGITTAL), len(LEG_PARTS) + len(LEG_TORQUES)), device=env.device)
        leg_count = torch.zeros(leg_bins, device=env.device)
        heel_strike = env.reference.heel_strike_phase(env.spec, "R")
    obs = env.reset()
    start_passive = env.sim.torch("jtp").clone()  # the reset evaluated J^T P in the start poses
    body_q = env.sim.torch("body_q")  # a view: it follows the simulation
    head, ankles = env.spec.body_index(HEAD_BODY), [env.spec.body_index(b) for b in FOOT_BODIES]
    last = {"offset": head_offset_from_ankles(body_q, head, ankles)}

    def act_and_keep(obs):
        last["actions"] = act(obs)
        if leg_bins:
            last["leg"] = right_leg_parts(env, last["actions"])
            last["bin"] = (((env.phase - heel_strike) % 1.0) * leg_bins).long().clamp(max=leg_bins - 1)
        return last["actions"]

    def accumulate(up: torch.Tensor) -> None:
        magnitude.add_((last["actions"].abs() * up[:, None]).sum(0))
        at_clip.add_(((last["actions"].abs() >= env.config.action_clip) & up[:, None]).sum(0))
        samples.add_(up.sum())
        if leg_bins:
            leg = torch.cat([last["leg"], right_leg_torques(env)], 2)
            leg_sum.index_add_(0, last["bin"], leg * up[:, None, None])
            leg_count.index_add_(0, last["bin"], up.float())
        # A fallen agent has restarted by now: keep the offset of its last step upright.
        last["offset"] = torch.where(up[:, None], head_offset_from_ankles(body_q, head, ankles), last["offset"])

    count = steps_to_first_fall(env, obs, act_and_keep, steps, accumulate)
    leg = None
    if leg_bins:
        mean = leg_sum / leg_count[:, None, None]  # 0 / 0: NaN, a bin no upright agent reached
        leg = {joint: {part: [round(float(x), 2) for x in mean[:, j, k]]
                       for k, part in enumerate(LEG_PARTS + LEG_TORQUES)} for j, joint in enumerate(SAGITTAL)}
    upright = samples.clamp(min=1)
    return (count, magnitude / upright, at_clip / upright, fall_directions(last["offset"], count < steps), leg,
            start_passive)


def full_range_anatomy(full: Conditions, healthy: Conditions, field: str | None) -> Conditions:
    """``healthy`` [A] with the anatomy field ``field`` (all of them if None) taken from ``full`` [A], drawn over
    the full range; the gait conditions stay ``healthy``'s."""
    drawn = ANATOMY_FIELDS if field is None else (field,)
    return Conditions(*(getattr(full if f in drawn else healthy, f) for f in FIELDS))


def training_falls_per_agent_s(policy_path: str, spec, reference, layout, agents: int, seconds: float,
                               device: str | None) -> float:
    """Falls per agent and second in the training's episodes of the policy (sampled actions, seeded)."""
    torch_device = wp.device_to_torch(wp.get_device(device))
    sampler = ConditionSampler(layout, device=torch_device)
    conditions = trained_conditions(load_checkpoint(policy_path, map_location="cpu"), sampler, agents,
                                    torch.Generator(device=torch_device).manual_seed(3))
    env, policy = policy_environment(policy_path, spec, reference, conditions, sampler, device=device, as_trained=True)
    torch.manual_seed(0)
    obs, falls = env.reset(), []
    with torch.no_grad():
        for _ in range(int(round(seconds / env.control_dt))):
            obs, _, _, extras = env.step(policy.act(obs)[0])
            falls.append(extras["episode"]["falls_per_agent_s"])
    return float(torch.stack(falls).mean())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="policy.pt written by scripts/train_policy.py")
    parser.add_argument("--device", default=None)
    parser.add_argument("--agents", type=int, default=24)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="GaitEnvConfig option to run with instead of the policy's own (repeatable)")
    parser.add_argument("--out", default=None, help="also write the JSON report here (atomically)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if not os.path.isfile(args.policy):
        parser.error(f"--policy {args.policy!r}: file not found")
    try:
        options = env_options_from(args.env)
    except ValueError as error:
        parser.error(str(error))
    spec = load_usd_asset()
    reference = ReferenceMotion.from_bvh(spec)
    layout = ConditionLayout.from_spec(spec)
    torch_device = wp.device_to_torch(wp.get_device(args.device))
    names = spec.joint_dof_names
    report = {"policy": os.path.relpath(os.path.abspath(args.policy), REPO), "agents": args.agents,
              "env_options": options}
    sampler = ConditionSampler(layout, device=torch_device)
    healthy = Conditions.healthy(layout, args.agents, torch_device)
    payload = load_checkpoint(args.policy, map_location="cpu")
    # Anatomies as the training drew them, up to the export's level, walking at stride = cadence = 1 as the
    # healthy ones: a policy that keeps these up but not the healthy ones has not seen healthy bodies.
    trained = trained_conditions(payload, sampler, args.agents, torch.Generator(device=torch_device).manual_seed(5))
    trained.gait[:] = healthy.gait
    # One draw over the full range: every set of bodies takes its fields from the same anatomies.
    full = sampler.sample(args.agents, torch.Generator(device=torch_device).manual_seed(7), level=1.0)
    full_range = [(f"full_range_{field}_only" if field else "full_range", full_range_anatomy(full, healthy, field))
                  for field in (None, *ANATOMY_FIELDS)]
    sets = [("policy", healthy), ("zero_residuals", healthy), ("trained_anatomies", trained), *full_range]
    for name, conditions in tqdm(sets, desc="diagnose", unit="set", disable=args.no_progress):
        # The same seed: all start from the same phases.
        env, policy = policy_environment(args.policy, spec, reference, conditions, sampler, device=args.device,
                                         env_options=options)
        steps = int(round(args.seconds / env.control_dt))
        act = policy.act_inference if name != "zero_residuals" else (lambda obs: torch.zeros(
            (obs.shape[0], env.num_actions), device=obs.device))
        # The leg's split of the policy's own rollout only: it costs a feedback evaluation per step.
        count, magnitude, clipped, directions, leg, passive = upright_steps(
            env, act, steps, leg_bins=20 if name == "policy" else 0)
        # The joints' residuals: the last action speeds up the phase instead.
        magnitude, clipped = magnitude[:-1], clipped[:-1]
        report[f"{name}_mean_upright_s"] = float(count.float().mean()) * env.control_dt
        report[f"{name}_falls"] = directions
        report[f"{name}_start_passive_torque"] = passive_torque_summary(passive, names)
        if name != "zero_residuals":  # whether the residuals' reach (action_clip x residual_scale) binds
            report[f"{name}_residuals_at_clip_share"] = float(clipped.mean())
            top = clipped.argsort(descending=True)[:3]
            report[f"{name}_residuals_at_clip_top_dofs"] = {names[int(d)]: round(float(clipped[d]), 3) for d in top}
        if name == "policy":
            report["mean_abs_action"] = float(magnitude.mean())
            report["max_mean_abs_action"] = float(magnitude.max())
            report["mean_abs_residual_rad"] = float(magnitude.mean()) * env.config.residual_scale
            report["right_leg_deg_by_cycle_twentieth"] = {
                joint: {part: parts[part] for part in LEG_PARTS} for joint, parts in leg.items()}
            report["right_leg_lag_percent_of_cycle"] = {}
            for joint, parts in leg.items():
                target = [sum(parts[part][b] for part in TARGET_PARTS)
                          for b in range(len(parts["reference"]))]
                report["right_leg_lag_percent_of_cycle"][joint] = {
                    "target_ahead_of_reference": percent_of_cycle_behind(parts["reference"], target),
                    "angle_behind_target": percent_of_cycle_behind(parts["actual"], target),
                    "angle_behind_reference": percent_of_cycle_behind(parts["actual"], parts["reference"])}
            report["right_leg_torque_Nm_by_cycle_twentieth"] = {
                joint: {torque: parts[torque] for torque in LEG_TORQUES} for joint, parts in leg.items()}
            actor, critic = policy.live_units(env.reset())
            report["policy_live_units"] = {"actor": [round(x, 3) for x in actor.tolist()],
                                           "critic": [round(x, 3) for x in critic.tolist()]}
    report["balance_feedback"] = env.config.balance_feedback
    report["stance_ankle_feedback"] = env.config.stance_ankle_feedback
    report["reference_sagittal"] = env.config.reference_sagittal
    phase = torch.rand(args.agents, generator=torch.Generator(device=torch_device).manual_seed(0), device=torch_device)
    report["ideal_pd_mean_upright_s"] = float(ideal_pd_steps_to_first_fall(
        spec, env.reference, phase, steps, device=args.device).float().mean()) * env.control_dt
    report["training_episodes_falls_per_agent_s"] = training_falls_per_agent_s(
        args.policy, spec, reference, layout, 2 * args.agents, 2 * args.seconds, args.device)
    print(json.dumps(report, indent=1))
    if args.out:
        save_json(args.out, report, indent=1)


if __name__ == "__main__":
    main()
