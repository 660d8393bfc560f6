"""What a fresh policy's first PPO update does to its networks under several learning-rate schedules.

    python scripts/probe_first_update.py --device cpu --envs 1024 --out reports/first_update_cpu_1024.json

Builds the env as ``train_policy.py`` does for a fresh policy started from ``--init-from``'s muscle network
(its env options, then ``--env``), collects one rollout (``--steps-per-env`` control steps of every agent),
and runs the first update on it from the same initial weights once per schedule: rsl_rl's adaptive one
(KL target 0.01, x1.5 per minibatch below half of it) capped at 1e-2 and at 1e-3, and fixed rates of 3e-4 and
1e-2. For each it reports the learning rate the update ended at, the mean KL before its steps, and per hidden
layer the share of the policy's and the value's ReLU units still live on the rollout's observations
(:meth:`ActorCritic.live_units`): as the update saw them (the first update's normalizer holds no statistics
yet) and, ``*_normalized``, once the normalizer has taken in the rollout, as the next iteration sees them. The
KL does not see units die: the policy's last layer starts at 0.01 of its usual scale and the actions' std at 1,
so the mean action hardly moves while the hidden layers change (reports/policy_training.md, Session 36). Prints
and writes one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.learn.checkpoint import load_checkpoint  # noqa: E402
from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork  # noqa: E402
from gaitwarp.learn.policy_io import load_muscle_network  # noqa: E402
from gaitwarp.learn.ppo import PPO, Trainer, TrainerConfig  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler  # noqa: E402
from gaitwarp.sim.conditions import ConditionLayout  # noqa: E402
from gaitwarp.sim.gait_env import GaitEnv, GaitEnvConfig, env_options_from, fresh_policy_env_options  # noqa: E402
from gaitwarp.sim.muscle_control import network_input_size  # noqa: E402
from gaitwarp.sim.muscle_layout import compute_anchors, compute_moment_arm_layout  # noqa: E402
from gaitwarp.sim.reference_motion import ReferenceMotion  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402

SCHEDULES = {
    "adaptive, cap 1e-2": {"desired_kl": 0.01, "learning_rate_max": 1e-2},
    "adaptive, cap 1e-3": {"desired_kl": 0.01, "learning_rate_max": 1e-3},
    "fixed 3e-4": {"desired_kl": None},
    "fixed 1e-2": {"desired_kl": None, "learning_rate": 1e-2},
}
"""PPO options of each schedule, on top of ``train_policy.py``'s (initial rate 3e-4, 4 epochs x 4 minibatches)."""


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--steps-per-env", type=int, default=32)
    parser.add_argument("--init-from", default=os.path.join(REPO, "assets", "policy", "policy.pt"),
                        help="policy file whose muscle network and env options the fresh policy starts with")
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="GaitEnvConfig option on top of the file's (repeatable)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", default=None, help="JSON file to write")
    args = parser.parse_args(argv)

    spec = load_usd_asset()
    layout = ConditionLayout.from_spec(spec)
    torch_device = wp.device_to_torch(wp.get_device(args.device))
    init = load_checkpoint(args.init_from, map_location="cpu")
    network = MuscleCoordinationNetwork(network_input_size(compute_moment_arm_layout(spec, compute_anchors(spec))),
                                        spec.muscle_count)
    network.load_state_dict(load_muscle_network(init, torch_device).state_dict())
    network.to(torch_device)
    options = {**fresh_policy_env_options(init["env_config"]), **env_options_from(args.env)}  # as train_policy.py
    env = GaitEnv(spec, args.envs, ReferenceMotion.from_bvh(spec), network,
                  ConditionSampler(layout, device=torch_device), device=args.device, config=GaitEnvConfig(**options),
                  seed=args.seed, curriculum_level=0.0)
    base = TrainerConfig.from_dict({"steps_per_env": args.steps_per_env, "policy": {"init_log_std": 0.0},
                                    "algorithm": {"learning_rate": 3e-4, "desired_kl": 0.01}})
    trainer = Trainer(env, base, seed=args.seed)
    trainer.collect()
    observations = trainer.storage.observations.flatten(0, 1)
    initial = {k: v.clone() for k, v in trainer.actor_critic.state_dict().items()}

    def live(suffix: str = "") -> dict[str, list[float]]:
        actor, critic = trainer.actor_critic.live_units(observations)
        return {f"actor_live_units{suffix}": [round(x, 3) for x in actor.tolist()],
                f"critic_live_units{suffix}": [round(x, 3) for x in critic.tolist()]}

    report = {"envs": args.envs, "samples": len(observations), "device": str(torch_device),
              "env_options": options, "before": live(), "schedules": {}}
    for name, algorithm in SCHEDULES.items():
        trainer.actor_critic.load_state_dict(initial)
        losses = PPO(trainer.actor_critic, dataclasses.replace(base.algorithm, **algorithm)).update(trainer.storage)
        after = {"learning_rate_at_end": losses["learning_rate"], "kl": losses["kl"], **live()}
        # As the next iteration sees them: the normalizer takes in the rollout after the update.
        trainer.actor_critic.update_normalization(observations)
        report["schedules"][name] = {**after, **live("_normalized")}
    print(json.dumps(report, indent=1))
    if args.out:
        save_json(args.out, report, indent=1)


if __name__ == "__main__":
    main()
