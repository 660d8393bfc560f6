"""Trains the condition-aware walking policy and the muscle-coordination network, in resumable chunks.

    python scripts/train_policy.py --device cuda:0 --envs 4096 --minutes 20 --run runs/gait
    python scripts/train_policy.py --device cuda:0 --envs 4096 --minutes 20 --run runs/gait   # resumes

PPO updates alternate with regression of the muscle network on the (J^T A, tau_des - J^T P) tuples of
the same rollouts (Generative GaitNet); a fresh run first fits the muscle network to perturbed states of
the reference cycle (``--muscle-warmup``, :meth:`GaitEnv.reference_tuples`). Anatomies start healthy and
widen to the full condition range over ``--curriculum-iterations`` (with ``--curriculum-gate``, only while
the rollouts fall less than that). Every chunk ends with an atomic
checkpoint ``<run>/checkpoint.pt`` (everything needed to resume; a resumed run keeps its env and PPO
options) and a small ``<run>/policy.pt`` (policy, value, normaliser, muscle network: what the demo and
the data generation load, and what ``--init-from`` starts a new run from when the full checkpoint is not
at hand); metrics go to ``<run>/log.csv``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.learn.checkpoint import load_checkpoint  # noqa: E402
from gaitwarp.learn.policy_io import (actor_critic_from_config, insert_observation_inputs,  # noqa: E402
                                     load_muscle_network, load_policy, save_policy)
from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork  # noqa: E402
from gaitwarp.learn.muscle_training import MuscleNetworkTrainer, MuscleTrainingConfig  # noqa: E402
from gaitwarp.learn.ppo import PPOConfig, Trainer, TrainerConfig  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler, SamplingMode  # noqa: E402
from gaitwarp.sim.conditions import ConditionLayout  # noqa: E402
from gaitwarp.sim.gait_env import (GaitEnv, GaitEnvConfig, env_options_from, fresh_policy_env_options,  # noqa: E402
                                   trained_env_options)
from gaitwarp.sim.muscle_control import network_input_size  # noqa: E402
from gaitwarp.sim.muscle_layout import compute_anchors, compute_moment_arm_layout  # noqa: E402
from gaitwarp.sim.reference_motion import ReferenceMotion  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402


class _Curriculum:
    """Checkpointable curriculum state. While the virtual assistance is on (``GaitEnv.assistance_level`` > 0) it
    drops by 1 / ``assistance_iterations`` per PPO iteration and the anatomies stay as they are; then the
    anatomy level grows by 1 / ``iterations`` per iteration. With a ``gate`` > 0 either moves only in
    iterations whose rollouts fell less than ``gate`` times per agent and second (while assisted, the
    assisted agents' falls), so the help goes and the anatomies widen once the policy keeps the bodies it has
    up (a checkpointed choice, like the env options)."""

    def __init__(self, env: GaitEnv, iterations: int, gate: float, assistance_iterations: int):
        self.env, self.iterations, self.gate = env, iterations, gate
        self.assistance_iterations = assistance_iterations

    def __call__(self, trainer: Trainer, log: dict) -> None:
        assisted = self.env.assistance_level > 0.0
        falls = "episode/assisted_falls_per_agent_s" if assisted else "episode/falls_per_agent_s"
        if self.gate > 0.0 and falls not in log:
            raise KeyError(f"a gated curriculum needs the env's {falls} in the training log")
        if self.gate == 0.0 or log[falls] < self.gate:
            if assisted:
                self.env.assistance_level = max(0.0, self.env.assistance_level - 1.0 / max(1, self.assistance_iterations))
            else:
                self.env.curriculum_level = min(1.0, self.env.curriculum_level + 1.0 / max(1, self.iterations))
        log["curriculum_level"] = self.env.curriculum_level
        log["assistance_level"] = self.env.assistance_level

    def state_dict(self) -> dict:
        return {"level": self.env.curriculum_level, "gate": self.gate, "assistance": self.env.assistance_level}

    def load_state_dict(self, state: dict) -> None:
        # Checkpoints from before --curriculum-gate had no gate, from before --assistance no assistance.
        _check_same("curriculum gate", {"gate": state.get("gate", 0.0)}, {"gate": self.gate},
                    "pass the same --curriculum-gate")
        self.env.curriculum_level = float(state["level"])
        self.env.assistance_level = float(state.get("assistance", 0.0))


def _check_same(what: str, saved: dict, now: dict, hint: str) -> None:
    """Raises, naming each difference, unless ``saved`` and ``now`` agree on every key of either."""
    differ = {k: (saved.get(k), now.get(k)) for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)}
    if differ:
        raise SystemExit(f"the checkpoint was trained with other {what} (checkpoint, now): {differ}; {hint} to resume")


class _EnvOptions:
    """The env options in the checkpoint: resuming with other ones would train a policy for another task."""

    def __init__(self, config: GaitEnvConfig):
        self.config = config

    def state_dict(self) -> dict:
        return dataclasses.asdict(self.config)

    def load_state_dict(self, state: dict) -> None:
        saved = dataclasses.asdict(GaitEnvConfig(**trained_env_options(state)))
        _check_same("env options", saved, dataclasses.asdict(self.config), "pass the same --env options")


def options_note(config: GaitEnvConfig, source: str) -> str:
    """One line naming the options of ``config`` other than the defaults and where they came from, so that a
    run's log shows, say, an option a new run took from its ``--init-from`` file."""
    defaults = dataclasses.asdict(GaitEnvConfig())
    changed = [f"{k}={v}" for k, v in dataclasses.asdict(config).items() if v != defaults[k]]
    return f"env options other than the defaults ({source}): {', '.join(changed) if changed else 'none'}"


def env_config_from(options: list[str], base: dict | None = None) -> GaitEnvConfig:
    """GaitEnvConfig from ``base`` (a saved config, or the defaults) and KEY=VALUE overrides."""
    try:
        overrides = env_options_from(options)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    return GaitEnvConfig(**{**(base or {}), **overrides})


class _MuscleUpdate:
    """After each PPO update, fit the muscle network on the tuples gathered during the rollout, unless the
    run keeps it frozen (a checkpointed choice: resuming with the other one would change the method)."""

    def __init__(self, muscle_trainer: MuscleNetworkTrainer, generator: torch.Generator, frozen: bool):
        self.muscle_trainer, self.generator, self.frozen = muscle_trainer, generator, frozen

    def __call__(self, trainer: Trainer, log: dict) -> None:
        # A frozen network's error on the same tuples is still logged: how well it serves this policy.
        log.update(self.muscle_trainer.evaluate() if self.frozen else self.muscle_trainer.train(self.generator))

    def state_dict(self) -> dict:
        return {"frozen": self.frozen}

    def load_state_dict(self, state: dict) -> None:
        _check_same("muscle-network option", state, self.state_dict(), "pass --freeze-muscles as it was")


def export_policy(checkpoint_path: str, policy_path: str) -> None:
    """Writes the small ``policy.pt`` (:func:`save_policy`) from a training checkpoint."""
    state = load_checkpoint(checkpoint_path, map_location="cpu")
    policy_config = state["config"]["policy"]
    actor_critic_state = state["actor_critic"]
    num_obs, num_actions = state["obs"].shape[1], actor_critic_state["log_std"].shape[0]
    actor_critic = actor_critic_from_config(policy_config, num_obs, num_actions)
    actor_critic.load_state_dict(actor_critic_state)
    network_state = state["extra"]["muscle_trainer"]["network"]
    network = load_muscle_network({"muscle_network": network_state}, "cpu")
    save_policy(policy_path, actor_critic, policy_config, network, num_obs, num_actions,
                iteration=state["iteration"], curriculum_level=state["extra"]["curriculum"]["level"],
                assistance_level=state["extra"]["curriculum"].get("assistance", 0.0),
                env_config=state["extra"]["env_config"])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="Warp device (cuda:0, cpu)")
    parser.add_argument("--envs", type=int, default=4096, help="agents simulated in parallel")
    parser.add_argument("--minutes", type=float, default=20.0, help="time budget of this chunk")
    parser.add_argument("--run", default=os.path.join(REPO, "runs", "gait"), help="folder of checkpoints and logs")
    parser.add_argument("--steps-per-env", type=int, default=32, help="control steps per rollout and agent")
    parser.add_argument("--curriculum-iterations", type=int, default=2000, help="iterations from healthy to full range")
    parser.add_argument("--curriculum-gate", type=float, default=0.0,
                        help="widen the anatomies only in iterations with fewer falls per agent and second than "
                             "this (0: every iteration)")
    parser.add_argument("--assistance", type=float, default=0.0,
                        help="a new run's starting level in [0, 1] of the virtual assistance on the pelvis "
                             "(gaitwarp.kernels.assistance; 0: none), lowered to 0 before the anatomies widen")
    parser.add_argument("--assistance-iterations", type=int, default=300,
                        help="iterations from --assistance 1 to none (gated like the anatomies)")
    parser.add_argument("--sampling", choices=[m.value for m in SamplingMode], default="uniform")
    parser.add_argument("--muscle-buffer", type=int, default=200_000, help="muscle-network tuples kept")
    parser.add_argument("--muscle-warmup", type=int, default=20,
                        help="rounds of muscle-network regression on reference-cycle tuples before a fresh run")
    parser.add_argument("--learning-rate", type=float, default=3e-4, help="PPO's initial Adam learning rate")
    parser.add_argument("--desired-kl", type=float, default=0.01,
                        help="KL target of the adaptive learning rate (rsl_rl's schedule); 0 keeps it fixed")
    parser.add_argument("--learning-rate-max", type=float, default=1e-3,
                        help="cap of the adaptive learning rate (rsl_rl's is 1e-2: a fresh policy's rate reached "
                             "it within its first iteration at 4,096 agents, and runs f and g ended with no live "
                             "unit in the policy's last hidden layer; reports/policy_training.md, Session 36)")
    parser.add_argument("--recycle-dead-units-every", type=int, default=0, metavar="K",
                        help="every K iterations give the networks' dead ReLU units fresh weights (ReDo; "
                             "TrainerConfig.recycle_dead_units_every); 0: never, and a network with a dead layer "
                             "stops the run")
    parser.add_argument("--mirror-loss", type=float, default=0.0,
                        help="weight of PPO's mirror-symmetry loss (PPOConfig.mirror_loss_coef; 0: off, Yu et al. 4)")
    parser.add_argument("--init-log-std", type=float, default=0.0,
                        help="initial log std of the actions (0: std 1 = 0.04 rad of residual, as Generative GaitNet)")
    parser.add_argument("--init-from", default=None,
                        help="a policy.pt export to start a new run from (e.g. assets/policy/policy.pt), when "
                             "<run> has no checkpoint yet; with --env heading_observation=true, a file trained "
                             "without the heading gets zero weights on the two heading inputs")
    parser.add_argument("--init-muscles-only", action="store_true",
                        help="with --init-from: take only its muscle network; the policy and value start afresh at "
                             "iteration 0 (e.g. for env options its residuals were not trained with)")
    parser.add_argument("--freeze-muscles", action="store_true",
                        help="keep the muscle network as it starts (no regression on rollout tuples)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="GaitEnvConfig option, e.g. --env pd_stiffness_scale=2 (repeatable)")
    parser.add_argument("--export-only", action="store_true", help="only write <run>/policy.pt from its checkpoint")
    args = parser.parse_args(argv)
    if args.curriculum_gate < 0.0:
        parser.error(f"--curriculum-gate must be >= 0 (falls per agent and second; 0: ungated), got {args.curriculum_gate}")
    if not 0.0 <= args.assistance <= 1.0:
        parser.error(f"--assistance must be in [0, 1], got {args.assistance}")
    if args.desired_kl and not 0.0 < args.learning_rate <= args.learning_rate_max:
        parser.error(f"--learning-rate {args.learning_rate:g} must be in (0, --learning-rate-max "
                     f"{args.learning_rate_max:g}] (the adaptive schedule's range)")
    if args.recycle_dead_units_every < 0:
        parser.error(f"--recycle-dead-units-every must be >= 0 (0: never), got {args.recycle_dead_units_every}")
    if args.init_muscles_only and not args.init_from:
        parser.error("--init-muscles-only needs --init-from")
    os.makedirs(args.run, exist_ok=True)
    checkpoint = os.path.join(args.run, "checkpoint.pt")
    if args.export_only:
        export_policy(checkpoint, os.path.join(args.run, "policy.pt"))
        print(f"wrote {os.path.join(args.run, 'policy.pt')} from {checkpoint}")
        return

    spec = load_usd_asset()
    reference = ReferenceMotion.from_bvh(spec)
    layout = ConditionLayout.from_spec(spec)
    torch.manual_seed(args.seed)
    # Sizes are fixed by the model: J^T non-zeros + rotational DoF in, muscles out.
    arm_layout = compute_moment_arm_layout(spec, compute_anchors(spec))
    network = MuscleCoordinationNetwork(network_input_size(arm_layout), spec.muscle_count)
    torch_device = wp.device_to_torch(wp.get_device(args.device))
    network.to(torch_device)
    sampler = ConditionSampler(layout, SamplingMode(args.sampling), device=torch_device)
    fresh = not os.path.exists(checkpoint)
    # A resumed run keeps its checkpoint's options (--env may only repeat them); a new one starts from the
    # defaults or from --init-from's.
    resumed = None if fresh else load_checkpoint(checkpoint, map_location="cpu")
    init = load_checkpoint(args.init_from, map_location="cpu") if fresh and args.init_from else None
    # A resumed run keeps what it did; a new run from a policy file takes its options as that run had them (an
    # option added since reads as what the run did), a fresh policy with the observation new ones have.
    if resumed:
        base = trained_env_options(resumed["extra"]["env_config"])
    elif init:
        base = (fresh_policy_env_options if args.init_muscles_only else trained_env_options)(init["env_config"])
    else:
        base = None
    env_config = env_config_from(args.env, base)
    print(options_note(env_config, f"the checkpoint {checkpoint}" if resumed else
                       f"{args.init_from}, then --env" if init else "--env"), flush=True)
    env = GaitEnv(spec, args.envs, reference, network, sampler, device=args.device, config=env_config,
                  seed=args.seed, curriculum_level=0.0, assistance_level=args.assistance)
    muscle_trainer = MuscleNetworkTrainer(network, arm_layout.entry_muscle, arm_layout.entry_dof, spec.dof_count,
                                          MuscleTrainingConfig(capacity=args.muscle_buffer))
    env.muscle_tuple_sink = muscle_trainer.add
    curriculum = _Curriculum(env, args.curriculum_iterations, args.curriculum_gate, args.assistance_iterations)
    generator = torch.Generator().manual_seed(args.seed)
    if fresh and init is None and args.muscle_warmup:
        log = muscle_trainer.warm_start(env.reference_tuples, args.muscle_warmup, generator=generator,
                                        progress=not args.no_progress)
        print(f"muscle network warm start: torque error {log['muscle_torque_rms_Nm']:.1f} N m RMS", flush=True)
    config = TrainerConfig.from_dict({
        "steps_per_env": args.steps_per_env, "recycle_dead_units_every": args.recycle_dead_units_every,
        "policy": {"init_log_std": args.init_log_std},
        "algorithm": {"learning_rate": args.learning_rate, "desired_kl": args.desired_kl or None,
                      "learning_rate_max": args.learning_rate_max, "mirror_loss_coef": args.mirror_loss}})
    if resumed is not None:
        # Checkpoints from before an option existed ran with its default.
        saved = {**dataclasses.asdict(PPOConfig()), **resumed["config"]["algorithm"]}
        _check_same("PPO options", saved, config.to_dict()["algorithm"],
                    "pass the same --learning-rate / --desired-kl / --learning-rate-max / --mirror-loss")
        _check_same("rollout length", {"steps_per_env": resumed["config"]["steps_per_env"]},
                    {"steps_per_env": args.steps_per_env}, "pass the same --steps-per-env")
    muscle_update = _MuscleUpdate(muscle_trainer, generator, args.freeze_muscles)
    trainer = Trainer(env, config, seed=args.seed, callbacks=[muscle_update, curriculum],
                      extra_state={"muscle_trainer": muscle_trainer, "curriculum": curriculum,
                                   "env_config": _EnvOptions(env_config), "muscle_update": muscle_update})
    if resumed is not None:
        # Checkpoints from before --freeze-muscles existed always trained the muscle network.
        resumed["extra"].setdefault("muscle_update", {"frozen": False})
        trainer.load_state_dict(resumed, reset_env=True)
        print(f"resumed from {checkpoint} at iteration {trainer.iteration}", flush=True)
    elif init is not None:
        # Weights only: the optimisers' moments, the RNG streams and the muscle tuples start afresh.
        network.load_state_dict(load_muscle_network(init, torch_device).state_dict())
        if args.init_muscles_only:
            print(f"started from the muscle network of {args.init_from}, a fresh policy", flush=True)
        else:
            heading = env.heading_columns
            if heading is not None and not base["heading_observation"]:
                # A policy trained without the heading continues with it: zero weights on the new inputs.
                count = heading.stop - heading.start
                init = insert_observation_inputs(init, args.init_from, heading.start, count)
                print(f"{args.init_from} was trained without the heading observed: its first layers take the "
                      f"{count} heading inputs with zero weights", flush=True)
            trainer.actor_critic.load_state_dict(load_policy(init, args.init_from, env.num_obs, env.num_actions,
                                                             torch_device).state_dict())
            trainer.iteration = int(init["iteration"])
            env.curriculum_level = float(init["curriculum_level"])  # the anatomy level it was trained to
            print(f"started from the weights of {args.init_from} (iteration {trainer.iteration})", flush=True)
    trainer.learn(10 ** 9, time_budget_s=60.0 * args.minutes, log_path=os.path.join(args.run, "log.csv"),
                  checkpoint_path=checkpoint, checkpoint_every=25, progress=not args.no_progress)
    export_policy(checkpoint, os.path.join(args.run, "policy.pt"))
    print(f"iteration {trainer.iteration}, {trainer.env_steps} env steps; wrote {checkpoint} and policy.pt", flush=True)

if __name__ == "__main__":
    main()
