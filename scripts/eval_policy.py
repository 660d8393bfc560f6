"""Evaluates a trained walking policy: falls, speed against the request, joint angles against normative data.

    python scripts/eval_policy.py --policy runs/gait/policy.pt --device cuda:0
    python scripts/eval_policy.py --policy runs/gait/policy.pt --device cpu --agents 4 --seconds 2   # quick

Rolls out the deterministic policy for
  healthy   all ratios 1, stride and cadence on a 3 x 3 grid over [0.75, 1.25] (``--agents`` per cell)
  full      anatomies sampled uniformly over the full condition range, stride and cadence too
  trained   anatomies drawn as the policy's training drew them at the curriculum level it reached, on the
            healthy grid of stride and cadence (``trained_range``: the bodies it has seen)
  levels    for each of ``--levels``, anatomies drawn for every agent at that one curriculum level (the blend
            from healthy, 0, to the full range, 1), on the healthy grid (``level_sweep``: where walking stops
            between the healthy body and the full range, comparable between policies whatever they trained at;
            every level draws with one seed, 13: each agent's body moves along one line from healthy to its
            own level-1 draw as the level grows, so the levels differ by the level alone; with the fall rate
            at each requested stride and cadence, ``fall_rate_by_gait``, as for ``trained_range``)
for ``--seconds`` of simulated time each, and writes ``reports/policy_eval.json`` (fall rates, mean time
to the first fall with agents that never fall counted at ``--seconds``, relative speed error of the agents
that did not fall, relative stride-length and cycle-duration (cadence) errors of the strides the healthy
agents completed before their first fall (:mod:`gaitwarp.gait.strides`), per grid cell and overall, how far
the healthy agents turned before their first fall (``healthy_heading_change_deg``, signed mean and mean of the
magnitudes: a body that turns misses the speed along +z at its strides' lengths), fraction
of the healthy gait cycle (each stride from one simulated right heel strike to the next) inside the normative
band of Schwartz et al. 2008 for the sagittal hip, knee and ankle angles while upright (and on the reference's
phase, ``normative_band_fraction_reference_phase``, and from each stride's initial contact, the right foot
reaching the ground, ``normative_band_fraction_initial_contact``, with the median time from Zeni's heel strike
to that contact, ``heel_strike_to_initial_contact_s``, and the median share of those strides the foot stays on
the ground, ``stance_share``, about 0.6 in typical walkers); torch's CPU thread count, as the falls of marginal
agents move with it) and
``reports/policy_joint_angles.png``. For the full range and every level it also tells which bodies cannot hold
the reference cycle still, their contracted muscles' passive torque beyond what all their muscles pull against
it (``reference_passive_load``, :mod:`gaitwarp.sim.passive_load`), and which cannot give, even at full activation,
the joint torques the healthy walk's muscles gave (stride = cadence = 1; scaled by each body's weight and leg
length), held still in that cycle's poses (``reference_muscle_demand``: weakness as well as contracture), with
the fall rates of those and the others.
``--env KEY=VALUE`` runs the policy with that :class:`GaitEnvConfig`
option in place of its own (every rollout; the report's ``env_options``), e.g. the shipped weights with
``--env stance_ankle_feedback=0``: what a training run with that option would start from.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

import numpy as np
import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.gait.angles import SAGITTAL, band_fraction, phase_binned_angles, plot_sagittal  # noqa: E402
from gaitwarp.gait.strides import (Strides, foot_heights, foot_offs, initial_contacts,  # noqa: E402
                                   measure_strides, stance_shares, stride_cycle_angles)
from gaitwarp.learn.checkpoint import load_checkpoint  # noqa: E402
from gaitwarp.learn.ppo import ActorCritic  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler  # noqa: E402
from gaitwarp.sim.conditions import ConditionLayout, Conditions  # noqa: E402
from gaitwarp.sim.gait_env import (GaitEnv, env_options_from, heel_bodies, policy_environment,  # noqa: E402
                                   steps_to_first_fall, trained_conditions)
from gaitwarp.sim.passive_load import reference_demand_ratio, reference_passive_ratio  # noqa: E402
from gaitwarp.sim.reference_motion import ReferenceMotion  # noqa: E402
from gaitwarp.sim.rotations import torch_heading  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402

GRID = (0.75, 1.0, 1.25)
DEMAND_PHASES = 20
"""Phases of the cycle at which the healthy walk's muscle torque is measured and other bodies' reach read."""
STOP_CHECK_STEPS = 30
"""Control steps between the rollout's checks whether every agent has fallen (each check waits for the device)."""


def reference_passive_load(env: GaitEnv, fallen: np.ndarray) -> dict:
    """Which of the env's bodies [A] cannot hold the cycle the policy tracks (``env.reference``, bent by
    ``env.reference_offset``) still: somewhere on it (20 phases) the passive muscle torque at some DoF exceeds
    what all the muscles at full activation give against it
    (:func:`gaitwarp.sim.passive_load.reference_passive_ratio`); and how often those and the others fell
    (``fallen`` [A]; None for an empty group), the poses held in ``env.pose_holder``. A policy walks those only
    off the reference."""
    ratio = reference_passive_ratio(env.pose_holder, env.reference, offset_at=env.reference_offset)
    worst = ratio.amax(dim=(0, 2)).cpu().numpy()
    unholdable = worst > 1.0
    return {"unholdable_share": float(unholdable.mean()),
            "median_worst_passive_to_active": float(np.median(worst)),
            "fall_rate_holdable": float(fallen[~unholdable].mean()) if (~unholdable).any() else None,
            "fall_rate_unholdable": float(fallen[unholdable].mean()) if unholdable.any() else None}


def healthy_muscle_demand(phases: list[np.ndarray], upright: list[np.ndarray], muscle_torque: list[np.ndarray],
                          agents: np.ndarray) -> np.ndarray | None:
    """The joint torque [N m] the muscles gave the healthy walk, [DEMAND_PHASES, D - 6]: the mean over the
    ``agents`` [A] bool mask's upright control steps of each step's generalized muscle forces (``muscle_torque``
    [A, D - 6] per step, :func:`rollout`), binned to the nearest of ``DEMAND_PHASES`` evenly spaced phases of
    the reference (``phases`` [A] per step). None when some phase has no upright sample."""
    mask = np.concatenate([agents & up for up in upright])
    phase = np.concatenate(phases)[mask]
    torque = np.concatenate(muscle_torque)[mask]
    bins = np.rint(phase * DEMAND_PHASES).astype(int) % DEMAND_PHASES
    counts = np.bincount(bins, minlength=DEMAND_PHASES)
    if (counts == 0).any():
        return None
    sums = np.zeros((DEMAND_PHASES, torque.shape[1]))
    np.add.at(sums, bins, torque)
    return sums / counts[:, None]


def demand_scale(env: GaitEnv) -> torch.Tensor:
    """What the healthy model's joint torques scale by on each of the env's bodies, [A]: its mass over the
    model's times its leg length ratio (global times leg scale, as the env's requested speed), weight times
    lever arm."""
    mass = env.body_mass.sum(1)
    return mass / env.spec.total_mass * env.length_scale().to(mass.device)


def reference_muscle_demand(env: GaitEnv, demand: np.ndarray | None, fallen: np.ndarray) -> dict:
    """Which of the env's bodies [A] cannot give, even at full activation, the joint torques the healthy walk's
    muscles gave (``demand``, :func:`healthy_muscle_demand`, at stride = cadence = 1) somewhere on the cycle the
    policy tracks (``env.reference`` bent by ``env.reference_offset``, on each body's own skeleton, stride and
    cadence, held still at each phase in ``env.pose_holder``;
    :func:`gaitwarp.sim.passive_load.reference_demand_ratio`), the demand scaled to each body
    (:func:`demand_scale`); and how often those and the others fell (``fallen`` [A]; None for an empty group). Weakness
    breaks this bound where the passive holding bound does not look. The median worst ratio is None where it is
    infinite (the median body's muscles cannot turn some DoF the asked way at all)."""
    if demand is None:
        return {"too_weak_share": None, "median_worst_demand_to_reach": None, "fall_rate_strong_enough": None,
                "fall_rate_too_weak": None, "worst_dofs": None}
    scale = demand_scale(env)
    demand = torch.as_tensor(demand, dtype=torch.float32, device=scale.device)
    ratio = reference_demand_ratio(env.pose_holder, env.reference, demand, scale=scale,
                                   offset_at=env.reference_offset)
    worst_per_dof = ratio.amax(dim=0)  # [A, D - 6]
    worst = worst_per_dof.amax(dim=1).cpu().numpy()
    too_weak = worst > 1.0
    median = float(np.median(worst))
    # Where the bodies fall short most often: the DoFs beyond reach in most bodies.
    short = (worst_per_dof > 1.0).float().mean(0).cpu().numpy()
    names = env.spec.joint_dof_names
    return {"too_weak_share": float(too_weak.mean()),
            "median_worst_demand_to_reach": median if np.isfinite(median) else None,
            "fall_rate_strong_enough": float(fallen[~too_weak].mean()) if (~too_weak).any() else None,
            "fall_rate_too_weak": float(fallen[too_weak].mean()) if too_weak.any() else None,
            "worst_dofs": {names[d]: float(short[d]) for d in np.argsort(-short, kind="stable")[:3] if short[d] > 0}}


def rollout(env: GaitEnv, policy: ActorCritic, seconds: float, progress: str | None = None):
    """Runs every agent for ``seconds`` (with a progress bar over the control steps labelled ``progress``, none
    if None); returns fallen [A], time to the first fall [s] (``seconds`` if none)
    [A], forward speed [A] until then, the mean muscle activation over the agents' upright steps, and per
    control step the phases [A], joint_q [A, 57] (its first 7, the root's, are the pelvis pose), which agents
    have not fallen yet [A], the heel positions ``left`` / ``right`` [A, 3] and the muscles' generalized forces
    of the step's last substep [A, D - 6] (N m)."""
    steps = int(round(seconds / env.control_dt))
    obs = env.reset()
    start = env.sim.torch("body_q")[:, 0, 2].clone()
    forward = start.clone()
    # Kept on the device and copied to the host once at the end: no transfer inside the control loop.
    phases, joint_q, upright, muscle_torque, heels = [], [], [], [], {"left": [], "right": []}
    heel_body = heel_bodies(env.spec)
    activation_sum = torch.zeros((), device=env.device)
    upright_steps = torch.zeros((), device=env.device)

    def record(up: torch.Tensor) -> bool:
        forward.copy_(torch.where(up, env.sim.torch("body_q")[:, 0, 2], forward))  # frozen at the first fall
        phases.append(env.phase % 1.0)
        # Clones: the mask and the simulator's buffers change in place at the next step.
        upright.append(up.clone())
        joint_q.append(env.sim.torch("joint_q").clone())
        muscle_torque.append(env.sim.torch("joint_f")[:, 6:].clone())
        for side, body in heel_body.items():
            heels[side].append(env.sim.torch("body_q")[:, body, :3].clone())
        activation_sum.add_((env.sim.torch("activation").mean(1) * up).sum())
        upright_steps.add_(up.sum())
        # Once every agent has fallen, later steps change nothing reported; asked every STOP_CHECK_STEPS steps
        # (a host sync each time).
        return len(upright) % STOP_CHECK_STEPS == 0 and not bool(up.any())

    count = steps_to_first_fall(env, obs, policy.act_inference, steps, record, progress)
    fallen = (count < steps).cpu().numpy()
    time_to_fall = np.where(fallen, (count.cpu().numpy() + 1) * env.control_dt, seconds)
    mean_activation = float(activation_sum / upright_steps.clamp(min=1))

    def host(per_step: list[torch.Tensor]) -> list[np.ndarray]:
        return list(torch.stack(per_step).cpu().numpy())

    return (fallen, time_to_fall, ((forward - start) / seconds).cpu().numpy(), mean_activation, host(phases),
            host(joint_q), host(upright), {side: np.stack(host(v), 1) for side, v in heels.items()},
            host(muscle_torque))


def fall_rate_by_gait(fallen: np.ndarray, grid: np.ndarray) -> dict:
    """Fall rate of the agents [A] at each requested stride and at each requested cadence of the grid
    (``grid`` [A, 2]: stride, cadence ratios), keyed by the value: where on the gait range the bodies fall."""
    return {name: {f"{value:g}": float(fallen[grid[:, column] == value].mean()) for value in GRID}
            for column, name in enumerate(("stride", "cadence"))}


def _speed_rel_error(speed: np.ndarray, target: np.ndarray, fallen: np.ndarray) -> float | None:
    """Mean relative error of the forward speed [m/s] of the agents that did not fall [A] (None if all fell)."""
    ok = ~fallen
    return float(np.mean(np.abs(speed[ok] - target[ok]) / target[ok])) if ok.any() else None


def walk_strides(env: GaitEnv, joint_q: list[np.ndarray], upright: list[np.ndarray],
                 heels: dict[str, np.ndarray]) -> list[Strides]:
    """Each agent's strides before its first fall (:func:`measure_strides` on the recorded pelvis and heels)."""
    pelvis = np.stack(joint_q, 1)[:, :, :7]  # [A, steps, 7]
    upright_steps = np.stack(upright, 1).sum(1)  # a prefix of each agent's steps: up until its first fall
    return [measure_strides(pelvis[a, :n], {s: h[a, :n] for s, h in heels.items()}, 1.0 / env.control_dt)
            for a, n in enumerate(upright_steps)]


def heading_change_deg(joint_q: list[np.ndarray], upright: list[np.ndarray]) -> np.ndarray:
    """Each agent's turn [deg] from its first control step to its last one upright (per step ``joint_q`` [A,
    57], whose 3:7 are the pelvis quaternion (x, y, z, w), and ``upright`` [A]): the change of the pelvis
    heading (the yaw about +y of its +z from world +z, positive toward +x, the body's left), unwrapped over
    the steps. The velocity reward asks for +z: a body that turns walks its strides but not the speed."""
    cos, sin = torch_heading(torch.from_numpy(np.stack(joint_q, 1)[:, :, 3:7]))  # the observation's heading
    yaw = np.unwrap(torch.atan2(sin, cos).numpy(), axis=1)
    last = np.maximum(np.stack(upright, 1).sum(1) - 1, 0)  # a prefix of each agent's steps is upright
    return np.degrees(yaw[np.arange(len(last)), last] - yaw[:, 0])


def stride_errors(env: GaitEnv, reference: ReferenceMotion, strides: list[Strides], grid: np.ndarray):
    """Each agent's ``strides`` (:func:`walk_strides`) against its request: the relative errors of stride
    length and cycle duration (mean over an agent's strides, then over the agents with one), and per grid
    cell (stride, cadence) the achieved ratios (length / requested, requested duration / duration)."""
    stride, cadence = env.msm.conditions.gait.T.cpu().numpy()
    length_wanted = reference.stride_length * stride * env.length_scale().cpu().numpy()
    duration_wanted = reference.cycle_duration(cadence)
    length_ratio = [s.length / length_wanted[a] for a, s in enumerate(strides)]
    cadence_ratio = [duration_wanted[a] / s.duration for a, s in enumerate(strides)]
    measured = [a for a in range(env.num_envs) if len(length_ratio[a])]

    def mean_error(ratios):
        return float(np.mean([np.mean(np.abs(ratios[a] - 1.0)) for a in measured])) if measured else None

    def cell_mean(ratios, members):
        return float(np.mean(np.concatenate([ratios[a] for a in members]))) if members else None

    cells = []
    for s, c in ((s, c) for s in GRID for c in GRID):
        members = [a for a in measured if tuple(grid[a]) == (s, c)]
        cells.append({"stride": s, "cadence": c, "strides": int(sum(len(length_ratio[a]) for a in members)),
                      "stride_ratio": cell_mean(length_ratio, members),
                      "cadence_ratio": cell_mean(cadence_ratio, members)})
    return {"stride_rel_error": mean_error(length_ratio), "cadence_rel_error": mean_error(cadence_ratio),
            "agents_with_strides": len(measured), "strides": int(sum(len(r) for r in length_ratio)), "grid": cells}


def _band_fractions(curves: dict[str, np.ndarray]) -> dict[str, float]:
    """Each joint's :func:`band_fraction` and their ``mean``."""
    fractions = {joint: band_fraction(curve, joint) for joint, curve in curves.items()}
    fractions["mean"] = float(np.mean([fractions[j] for j in SAGITTAL]))
    return fractions


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="policy.pt written by scripts/train_policy.py")
    parser.add_argument("--device", default=None)
    parser.add_argument("--agents", type=int, default=64, help="agents per healthy grid cell and / 9 x for full range")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", default=os.path.join(REPO, "reports"))
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="GaitEnvConfig option to run the policy with instead of its own (repeatable)")
    parser.add_argument("--levels", type=float, nargs="*", default=[0.25, 0.5, 0.75], metavar="LEVEL",
                        help="curriculum levels in [0, 1] of the level sweep (none: no sweep)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    bad = [level for level in args.levels if not 0.0 <= level <= 1.0]
    if bad:
        parser.error(f"--levels {bad[0]}: a curriculum level must be in [0, 1]")
    if not os.path.isfile(args.policy):
        parser.error(f"--policy {args.policy!r}: file not found (train one with scripts/train_policy.py)")
    try:
        options = env_options_from(args.env)
    except ValueError as error:
        parser.error(str(error))
    spec = load_usd_asset()
    reference = ReferenceMotion.from_bvh(spec)
    layout = ConditionLayout.from_spec(spec)
    device = wp.get_device(args.device)
    torch_device = wp.device_to_torch(device)
    count = args.agents * len(GRID) ** 2
    # Healthy anatomy on the stride x cadence grid.
    healthy = Conditions.healthy(layout, count, torch_device)
    grid = torch.tensor([(s, c) for s in GRID for c in GRID], device=torch_device).repeat_interleave(args.agents, 0)
    healthy.gait[:] = grid
    sampler = ConditionSampler(layout, device=torch_device)

    env, policy = policy_environment(args.policy, spec, reference, healthy, sampler, device=device.alias,
                                     env_options=options)

    def bar(name: str) -> str | None:
        """The progress bar's label for a rollout, none with --no-progress."""
        return None if args.no_progress else name

    fallen_h, fall_time_h, speed_h, activation_h, phases, joint_q, upright, heels, muscle_torque = rollout(
        env, policy, args.seconds, bar("healthy"))
    # What the muscles gave the healthy body walking at stride = cadence = 1: what the other bodies' muscles
    # must reach to walk the same way.
    centre = ((grid[:, 0] == 1.0) & (grid[:, 1] == 1.0)).cpu().numpy()
    demand = healthy_muscle_demand(phases, upright, muscle_torque, centre)
    healthy_strides = walk_strides(env, joint_q, upright, heels)
    grid_np = grid.cpu().numpy()
    strides = stride_errors(env, reference, healthy_strides, grid_np)
    target_h = env.target_speed().cpu().numpy()
    full = sampler.sample(count, torch.Generator(device=torch_device).manual_seed(7), level=1.0)
    env_full, _ = policy_environment(args.policy, spec, reference, full, sampler, device=device.alias,
                                     env_options=options)
    fallen_f, fall_time_f = rollout(env_full, policy, args.seconds, bar("full range"))[:2]
    # Anatomies as the policy's training drew them at the level it reached, on the same grid: how far it
    # walks the bodies it has seen, against the healthy body and the full range that the targets ask for.
    payload = load_checkpoint(args.policy, map_location="cpu")
    trained = trained_conditions(payload, sampler, count, torch.Generator(device=torch_device).manual_seed(11))
    trained.gait[:] = grid
    env_trained, _ = policy_environment(args.policy, spec, reference, trained, sampler, device=device.alias,
                                        env_options=options)
    fallen_t, fall_time_t, speed_t = rollout(env_trained, policy, args.seconds, bar("trained range"))[:3]
    level_sweep = []
    for level in args.levels:
        drawn = sampler.sample(count, torch.Generator(device=torch_device).manual_seed(13), level=level)
        drawn.gait[:] = grid
        env_level, _ = policy_environment(args.policy, spec, reference, drawn, sampler, device=device.alias,
                                          env_options=options)
        fallen_l, fall_time_l = rollout(env_level, policy, args.seconds, bar(f"level {level:g}"))[:2]
        level_sweep.append({"curriculum_level": level, "fall_rate": float(fallen_l.mean()),
                            "mean_time_to_fall_s": float(fall_time_l.mean()),
                            "fall_rate_by_gait": fall_rate_by_gait(fallen_l, grid_np),
                            "reference_passive_load": reference_passive_load(env_level, fallen_l),
                            "reference_muscle_demand": reference_muscle_demand(env_level, demand, fallen_l)})

    # Joint angles of the healthy gait (stride = cadence = 1) up to each agent's first fall (a fallen agent
    # restarts), each stride from its own right heel strike (gaitwarp.gait.strides.stride_cycle_angles), binned
    # into 51 points of the gait cycle; a point no upright sample reached is NaN: outside the band.
    upright_steps = np.stack(upright, 1).sum(1)
    walks = np.stack(joint_q, 1)  # [A, steps, 57]
    rate = 1.0 / env.control_dt
    centre_walks = {a: walks[a, :upright_steps[a]] for a in np.flatnonzero(centre)}
    curves = stride_cycle_angles(spec, [(walk, healthy_strides[a].heel_strike["right"])
                                        for a, walk in centre_walks.items()], rate, "R")
    report_angles = {joint: curve.tolist() for joint, curve in curves.items()}
    fractions = _band_fractions(curves)
    # The same on the reference's phase from the reference's own heel strike: what Sessions 1-31 reported. While
    # the body strikes where the reference does (run h's within 0.02 of a cycle) the two differ by
    # each stride's own timing only; a body that strikes early or late on the reference is read shifted here.
    mask = np.concatenate([centre & up for up in upright])
    cycle_phase_ref = (np.concatenate(phases)[mask] - env.reference.heel_strike_phase(spec, "R")) % 1.0
    fractions_ref = _band_fractions(phase_binned_angles(spec, np.concatenate(joint_q)[mask], cycle_phase_ref, "R"))
    # The same from each stride's true initial contact, the right foot's reaching the ground (the instant the
    # normative curves' 0 % is), which Zeni's rule on the talus anticipates (gaitwarp.gait.strides).
    contact_walks, contact_lag, stance = [], [], []
    for a, walk in centre_walks.items():
        right_height = foot_heights(spec, walk)["right"]
        contacts = initial_contacts(right_height, rate)
        contact_walks.append((walk, contacts))
        stance.append(stance_shares(contacts, foot_offs(right_height, rate)))
        for strike in healthy_strides[a].heel_strike["right"]:
            near = contacts[np.abs(contacts - strike) < 0.3]
            contact_lag += [near[np.argmin(np.abs(near - strike))] - strike] if len(near) else []
    stance = np.concatenate(stance)  # [strides]: every centre walk's stance shares
    curves_contact = stride_cycle_angles(spec, contact_walks, rate, "R")
    fractions_contact = _band_fractions(curves_contact)
    speed_error = _speed_rel_error(speed_h, target_h, fallen_h)
    turn = heading_change_deg(joint_q, upright)
    report = {
        "date": datetime.date.today().isoformat(),
        "checkpoint": os.path.relpath(os.path.abspath(args.policy), REPO),
        "command": "python scripts/eval_policy.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "device": device.alias, "seconds": args.seconds, "agents": count, "env_options": options,
        # A rerun compares only at the same count (reports/policy_training.md, Session 24).
        "torch_threads": torch.get_num_threads(),
        "healthy_fall_rate": float(fallen_h.mean()), "full_range_fall_rate": float(fallen_f.mean()),
        "healthy_mean_time_to_fall_s": float(fall_time_h.mean()),
        "full_range_mean_time_to_fall_s": float(fall_time_f.mean()),
        "full_range_reference_passive_load": reference_passive_load(env_full, fallen_f),
        "full_range_reference_muscle_demand": reference_muscle_demand(env_full, demand, fallen_f),
        # The yardstick: the bound on the healthy bodies, the centre cell's gave the demand, the other 8 cells'
        # read it in their own strides' and cadences' poses.
        "healthy_reference_muscle_demand": reference_muscle_demand(env, demand, fallen_h),
        "speed_rel_error": speed_error, "stride_rel_error": strides["stride_rel_error"],
        "cadence_rel_error": strides["cadence_rel_error"], "strides_before_first_fall": strides,
        "healthy_heading_change_deg": {"mean": float(turn.mean()), "mean_abs": float(np.abs(turn).mean())},
        "normative_band_fraction": fractions,
        "normative_band_fraction_reference_phase": fractions_ref,
        "normative_band_fraction_initial_contact": fractions_contact,
        "heel_strike_to_initial_contact_s": {"median": float(np.median(contact_lag)) if contact_lag else None,
                                             "strikes": len(contact_lag)},
        "stance_share": {"median": float(np.median(stance)) if stance.size else None, "strides": int(stance.size)},
        "healthy_joint_angles_deg": report_angles,
        "healthy_joint_angles_initial_contact_deg": {joint: curve.tolist() for joint, curve in curves_contact.items()},
        "mean_activation": activation_h,  # healthy agents, over their steps before the first fall
        "trained_range": {"curriculum_level": env_trained.curriculum_level,
                          "level_per_agent": env_trained.config.curriculum_per_agent,
                          "fall_rate": float(fallen_t.mean()), "mean_time_to_fall_s": float(fall_time_t.mean()),
                          "fall_rate_by_gait": fall_rate_by_gait(fallen_t, grid_np),
                          "speed_rel_error": _speed_rel_error(speed_t, env_trained.target_speed().cpu().numpy(),
                                                              fallen_t)},
        "level_sweep": level_sweep,
    }
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "policy_eval.json")
    save_json(path, report)
    label = "simulated (healthy, stride = cadence = 1, from its heel strikes)"
    plot_sagittal({label: curves, "the same from its initial contacts": curves_contact},
                  os.path.join(args.out, "policy_joint_angles.png"), title=os.path.basename(args.policy))
    print(json.dumps({k: v for k, v in report.items() if not k.startswith("healthy_joint_angles")}, indent=1))


if __name__ == "__main__":
    main()
