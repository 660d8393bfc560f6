"""How far the muscle network's activations fall short of the torque the PD asks, against the bounded optimum.

    python scripts/muscle_network_gap.py --policy assets/policy/policy.pt --device cpu --agents 8 --seconds 5

Healthy agents walk with the policy (its own options, stride = cadence = 1) from random phases; the network input
of every control step's last substep is kept (J^T A and tau_des - J^T P, as the muscle regression keeps them). On
those rows, for the network's activations and for them after K steps of
:class:`~gaitwarp.sim.muscle_control.ActivationRefinement` (``--steps``), it reports the torque error RMS [N m]
at each sagittal hip, knee and ankle against the asked torque clipped to what activations in [0, 1] can give at
that DoF (the regression's own clipping: an unreachable demand is no fault of the network), its mean (sign: the
realised minus the asked torque, in the joint's coordinate), the mean |asked| torque there, the error RMS over all
DoFs, and the mean activation; and for each K the DoFs whose mean realised torque the refinement moves most
(``largest_mean_torque_changes_Nm``: where a policy trained on the network's torques meets torques it has not
learnt to expect). The same figures for the network averaged with its mirror image
(``network_mirror_averaged``, ``GaitEnvConfig.muscle_network_mirror_average``, with the DoFs whose mean torque
it moves most), and
``activation_mirror_difference``: the mean |f(x) - P f(M x)| over rows and muscles, 0 for a network that gives
mirror states mirror activations. Prints one JSON object, and writes it to ``--out`` if given. With many
``--steps`` the refinement approaches the bounded least-squares optimum of the unclipped ask (what it aims at), so
its error is an upper bound on the best any activations can do against the clipped one. ``--leg-weights`` repeats
each K with those weights on the legs' sagittal DoFs (``GaitEnvConfig.muscle_refinement_leg_weight``; keys
``refined_K_steps_leg_weight_W``, plain ``refined_K_steps`` for a weight of 1).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys

import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.gait.angles import SAGITTAL, sagittal_coordinates  # noqa: E402
from gaitwarp.learn.muscle_net import NETWORK_INPUT_SCALE  # noqa: E402
from gaitwarp.learn.muscle_training import muscle_torque_error, reachable_target  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler  # noqa: E402
from gaitwarp.sim.conditions import ConditionLayout, Conditions  # noqa: E402
from gaitwarp.sim.gait_env import (env_options_from, policy_environment, refinement_dof_weight,  # noqa: E402
                                   steps_to_first_fall)
from gaitwarp.sim.muscle_control import ActivationRefinement, network_mirror_map  # noqa: E402
from gaitwarp.sim.reference_motion import ReferenceMotion  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402


def walk_rows(env, policy, steps: int) -> torch.Tensor:
    """The network input of each control step's last substep while the policy walks, [steps x A, N + D - 6]."""
    rows = []
    env.muscle_tuple_sink = lambda x: rows.append(x.clone())
    steps_to_first_fall(env, env.reset(), policy.act_inference, steps)
    env.muscle_tuple_sink = None
    return torch.cat(rows)


def torque_gap(rows: torch.Tensor, activation: torch.Tensor, entry_muscle: torch.Tensor, entry_dof: torch.Tensor,
               dofs: dict[str, int]) -> dict:
    """Torque error figures [N m] of ``activation`` [R, M] on ``rows`` [R, N + D - 6] against the reachable ask;
    ``dofs``: name -> rotational DoF index."""
    rotational = rows.shape[1] - entry_muscle.shape[0]
    error = muscle_torque_error(rows, activation, entry_muscle, entry_dof, rotational)
    reachable = reachable_target(rows, entry_dof, rotational)
    error = NETWORK_INPUT_SCALE * (error + rows[:, entry_muscle.shape[0]:] - reachable)  # realised minus reachable ask
    out = {"all_dofs_rms_Nm": round(float(error.pow(2).mean().sqrt()), 2),
           "mean_activation": round(float(activation.mean()), 4)}
    for name, d in dofs.items():
        out[name] = {"rms_Nm": round(float(error[:, d].pow(2).mean().sqrt()), 2),
                     "mean_Nm": round(float(error[:, d].mean()), 2),
                     "mean_abs_asked_Nm": round(float(NETWORK_INPUT_SCALE * reachable[:, d].abs().mean()), 2)}
    return out


def largest_mean_changes(rows: torch.Tensor, network: torch.Tensor, refined: torch.Tensor, entry_muscle: torch.Tensor,
                         entry_dof: torch.Tensor, dof_names: list[str], count: int = 6) -> dict[str, float]:
    """The ``count`` DoFs where the mean over ``rows`` of the realised torque J^T A a [N m] moves most from the
    ``network``'s activations to the ``refined`` ones (both [R, M]): name -> mean change, largest |change| first."""
    rotational = rows.shape[1] - entry_muscle.shape[0]
    change = NETWORK_INPUT_SCALE * (muscle_torque_error(rows, refined, entry_muscle, entry_dof, rotational)
                                    - muscle_torque_error(rows, network, entry_muscle, entry_dof, rotational)).mean(0)
    return {dof_names[d]: round(float(change[d]), 2) for d in change.abs().argsort(descending=True)[:count].tolist()}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", required=True, help="policy.pt written by scripts/train_policy.py")
    parser.add_argument("--device", default=None)
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 30, 100],
                        help="ActivationRefinement steps to compare with the network alone")
    parser.add_argument("--leg-weights", type=float, nargs="+", default=None,
                        help="refinement weights of the legs' sagittal DoFs to compare (GaitEnvConfig."
                             "muscle_refinement_leg_weight; default: the walk's)")
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="GaitEnvConfig option for the walk instead of the policy's own (repeatable)")
    parser.add_argument("--out", default=None, help="also write the JSON report here")
    args = parser.parse_args(argv)
    if any(k <= 0 for k in args.steps):
        parser.error(f"--steps must be positive, got {args.steps}")
    if args.leg_weights is not None and not all(math.isfinite(w) and w > 0 for w in args.leg_weights):
        parser.error(f"--leg-weights must be finite and positive, got {args.leg_weights}")
    spec = load_usd_asset()
    layout = ConditionLayout.from_spec(spec)
    torch_device = wp.device_to_torch(wp.get_device(args.device))
    env, policy = policy_environment(args.policy, spec, ReferenceMotion.from_bvh(spec),
                                     Conditions.healthy(layout, args.agents, torch_device),
                                     ConditionSampler(layout, device=torch_device), device=args.device,
                                     env_options=env_options_from(args.env))
    rows = walk_rows(env, policy, int(round(args.seconds / env.control_dt)))
    moment_arms = env.msm.moment_arm_layout
    entry_muscle = torch.as_tensor(moment_arms.entry_muscle, dtype=torch.long, device=rows.device)
    entry_dof = torch.as_tensor(moment_arms.entry_dof, dtype=torch.long, device=rows.device)
    dofs = {f"{joint}_{side}": sagittal_coordinates(spec, side)[joint] - 7 for side in ("R", "L") for joint in SAGITTAL}
    source, sign, muscle = (torch.as_tensor(x, device=rows.device) for x in network_mirror_map(spec, moment_arms))
    with torch.no_grad():
        network = env.network(rows)
        mirror_image = env.network(rows[:, source] * sign.to(rows.dtype))[:, muscle]
    averaged = 0.5 * (network + mirror_image)
    report = {"policy": args.policy, "agents": args.agents, "seconds": args.seconds, "rows": int(rows.shape[0]),
              "network": torque_gap(rows, network, entry_muscle, entry_dof, dofs),
              "activation_mirror_difference": round(float((network - mirror_image).abs().mean()), 4),
              "network_mirror_averaged": {
                  **torque_gap(rows, averaged, entry_muscle, entry_dof, dofs),
                  "largest_mean_torque_changes_Nm": largest_mean_changes(rows, network, averaged, entry_muscle,
                                                                         entry_dof, spec.joint_dof_names)}}
    for w, k in itertools.product(args.leg_weights or [env.config.muscle_refinement_leg_weight], args.steps):
        refined = network.clone()
        ActivationRefinement(moment_arms, rows.shape[0], k, rows.device,
                             dof_weight=refinement_dof_weight(spec, w))(rows, refined)
        report[f"refined_{k}_steps" + ("" if w == 1.0 else f"_leg_weight_{w:g}")] = {
            **torque_gap(rows, refined, entry_muscle, entry_dof, dofs),
            "largest_mean_torque_changes_Nm": largest_mean_changes(rows, network, refined, entry_muscle, entry_dof,
                                                                   spec.joint_dof_names)}
    print(json.dumps(report, indent=1))
    if args.out:
        save_json(args.out, report, indent=1)
    return report


if __name__ == "__main__":
    main()
