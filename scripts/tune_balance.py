"""Searches the gains of the balance feedback (gaitwarp.sim.balance) by an evolution strategy on the CPU.

    python scripts/tune_balance.py --controller muscles --generations 40 --out reports/balance_feedback.json
    python scripts/tune_balance.py --controller ideal-pd --init tuned --generations 0 --out /tmp/check.json

Each generation draws ``--population`` gain rows around the mean (the mean itself is the first), runs every
row on healthy agents started at ``--phases`` fixed phases of the reference cycle (the same phases every
generation, so the fitness is deterministic), and scores a row by the agents' mean time upright [s] (the
environment's fall test, at most ``--seconds``). The mean moves to the weighted mean of the best half; the
step size grows when a row beats the mean and shrinks otherwise. ``ideal-pd`` tracks the targets with
Newton's implicit joint actuators (no muscles); ``muscles`` runs the walking environment with the muscle
network of ``--policy`` and zero policy residuals. Writes the best gains, the history, and the best and zero
gains' time upright from ``--check-agents`` random phases (held out from the search) as JSON; with
``--generations 0`` only that check of ``--init``'s gains. The first command (about 11 minutes on 2 cores)
found :data:`gaitwarp.sim.balance.TUNED_GAINS`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler  # noqa: E402
from gaitwarp.sim.balance import GAIN_NAMES, TUNED_GAINS  # noqa: E402
from gaitwarp.sim.conditions import ConditionLayout, Conditions  # noqa: E402
from gaitwarp.sim.gait_env import (GaitEnvConfig, ideal_pd_steps_to_first_fall, policy_environment,  # noqa: E402
                                   steps_to_first_fall)
from gaitwarp.sim.reference_motion import ReferenceMotion  # noqa: E402
from gaitwarp.sim.simulator import SimulatorConfig  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402


def upright_muscles(policy_path, spec, reference, layout, gains: torch.Tensor, phase: torch.Tensor,
                    seconds: float) -> torch.Tensor:
    """Time upright [s] of healthy agents in the walking environment (muscle network of ``policy_path``,
    zero residuals, balance feedback with ``gains`` [A, 10]) tracking the walk's own cycle, [A]."""
    agents = gains.shape[0]
    # The walk's cycle whatever the policy tracks: the gains were searched on it (reports/balance_feedback.json).
    # On the normative cycle they keep tests/test_balance.py's 4 start phases up 0.86 s of 1.5 s (0.63 s
    # without feedback); on the walk's, all 1.5 s (0.67 s): reports/policy_training.md, Session 25.
    env, _ = policy_environment(policy_path, spec, reference, Conditions.healthy(layout, agents),
                                ConditionSampler(layout), device="cpu",
                                env_options={"balance_feedback": 1.0, "reference_sagittal": "bvh"})
    env.balance_gains = gains.clone()
    env.reset()
    env.phase = phase.clone()
    q, qd = env._reference_pose()
    env.sim.reset(joint_q=q, joint_qd=qd)
    env.sim.eval_jacobians()
    zero = torch.zeros((agents, env.num_actions))
    count = steps_to_first_fall(env, None, lambda obs: zero, int(round(seconds / env.control_dt)),
                                lambda upright: not upright.any())
    return count * env.control_dt


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--controller", choices=("ideal-pd", "muscles"), default="muscles")
    parser.add_argument("--policy", default=os.path.join(REPO, "assets", "policy", "policy.pt"),
                        help="policy.pt whose muscle network the muscles controller runs")
    parser.add_argument("--init", choices=("zero", "tuned"), default="zero",
                        help="start the search from zero gains or from gaitwarp.sim.balance.TUNED_GAINS")
    parser.add_argument("--generations", type=int, default=30)
    parser.add_argument("--population", type=int, default=8)
    parser.add_argument("--phases", type=int, default=4, help="fixed start phases each row is run from")
    parser.add_argument("--sigma", type=float, default=0.3, help="initial step size of the gains")
    parser.add_argument("--seconds", type=float, default=3.0, help="longest rollout [s]")
    parser.add_argument("--check-agents", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON report")
    args = parser.parse_args(argv)
    if args.controller == "muscles" and not os.path.isfile(args.policy):
        parser.error(f"--policy {args.policy!r}: file not found")
    wp.config.quiet = True
    spec = load_usd_asset()
    reference = ReferenceMotion.from_bvh(spec)
    layout = ConditionLayout.from_spec(spec)

    def upright(gains, phase):
        if args.controller == "ideal-pd":
            control_dt = GaitEnvConfig().substeps * SimulatorConfig().dt
            return ideal_pd_steps_to_first_fall(spec, reference, phase, int(round(args.seconds / control_dt)),
                                                device="cpu", balance_gains=gains) * control_dt
        return upright_muscles(args.policy, spec, reference, layout, gains, phase, args.seconds)

    rng = np.random.default_rng(args.seed)
    lam, mu, K = args.population, args.population // 2, args.phases
    phases = (torch.arange(K, dtype=torch.float32) + 0.2) / K
    weights = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    weights /= weights.sum()
    mean = np.array(TUNED_GAINS if args.init == "tuned" else np.zeros(len(GAIN_NAMES)), dtype=np.float64)
    sigma, best, history, start = args.sigma, (-1.0, mean.copy()), [], time.time()
    for generation in range(args.generations):
        z = rng.standard_normal((lam, len(GAIN_NAMES)))
        z[0] = 0.0  # the mean itself, so that a step is judged against it
        rows = mean + sigma * z
        gains = torch.tensor(np.repeat(rows, K, axis=0), dtype=torch.float32)
        fitness = upright(gains, phases.repeat(lam)).view(lam, K).mean(1).numpy()
        order = np.argsort(-fitness)
        sigma *= 1.15 if fitness[order[0]] > fitness[0] else 0.85
        mean = (weights[:, None] * rows[order[:mu]]).sum(0)
        if fitness[order[0]] > best[0]:
            best = (float(fitness[order[0]]), rows[order[0]].copy())
        history.append({"generation": generation, "mean_row_s": float(fitness[0]), "best_row_s": float(fitness[order[0]]),
                        "sigma": sigma})
        print(f"generation {generation} ({time.time() - start:.0f} s): mean {fitness[0]:.3f} s, best "
              f"{fitness[order[0]]:.3f} s, best so far {best[0]:.3f} s", flush=True)
    # The gains as the report (and TUNED_GAINS) keep them: the rollouts are sensitive to their last digits.
    best_gains = np.round(best[1], 3)
    check = torch.rand(args.check_agents, generator=torch.Generator().manual_seed(args.seed + 1))
    held_out = {name: float(upright(torch.tensor(g, dtype=torch.float32).repeat(args.check_agents, 1), check).mean())
                for name, g in (("zero_gains", np.zeros(len(GAIN_NAMES))), ("best_gains", best_gains))}
    report = {"controller": args.controller, "policy": os.path.relpath(args.policy, REPO) if args.controller == "muscles"
              else None, "init": args.init, "seconds": args.seconds, "phases": phases.tolist(),
              "best_fitness_s": best[0], "gains": dict(zip(GAIN_NAMES, best_gains.tolist())),
              "held_out_mean_upright_s": held_out, "check_agents": args.check_agents, "history": history,
              "command": "python scripts/tune_balance.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    save_json(args.out, report, indent=1)
    print(json.dumps({k: report[k] for k in ("best_fitness_s", "gains", "held_out_mean_upright_s")}, indent=1))


if __name__ == "__main__":
    main()
