"""The small file that ``scripts/train_policy.py`` exports (policy, value, normaliser, muscle network): what
the demo, the evaluation and the data generation load, and what a new training run can start from.

Weight matrices are stored in float16 (vectors, biases and the normaliser in float32), which keeps the
file under the repository's 5 MB per file; loading copies them back into float32 modules. The policy's
actions change by about 1e-3 of their scale (``tests/test_ppo.py``)."""

from __future__ import annotations

import torch

from .checkpoint import load_checkpoint, save_checkpoint
from .muscle_net import MuscleCoordinationNetwork
from .ppo import ActorCritic, ActorCriticConfig

POLICY_FORMAT = "gaitwarp.policy/2"
"""Format tag of the export (2: float16 weights, value net, curriculum level)."""


def load_muscle_network(payload: dict, device) -> MuscleCoordinationNetwork:
    """The muscle network of a ``train_policy.py`` export."""
    state = payload["muscle_network"]
    sizes = [state[f"layers.{i}.weight"].shape for i in range(len(state) // 2)]
    network = MuscleCoordinationNetwork(sizes[0][1], sizes[-1][0], hidden=tuple(s[0] for s in sizes[:-1]))
    network.load_state_dict(state)
    return network.to(device).eval()


def actor_critic_from_config(policy_config: dict, num_obs: int, num_actions: int) -> ActorCritic:
    """A fresh :class:`ActorCritic` from the plain-dict options a checkpoint or export stores."""
    return ActorCritic(num_obs, num_actions, ActorCriticConfig(**{
        k: tuple(v) if isinstance(v, list) else v for k, v in policy_config.items()}))


def _check_export(payload: dict, path: str) -> None:
    if payload.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: not a {POLICY_FORMAT} export (format {payload.get('format')!r}); write one from "
                         f"its training checkpoint with scripts/train_policy.py --run <run> --export-only")


def load_policy(payload: dict, path: str, num_obs: int, num_actions: int, device) -> ActorCritic:
    """The policy (with its observation normaliser) of a ``train_policy.py`` export, checked against the env."""
    _check_export(payload, path)
    if payload["num_obs"] != num_obs or payload["num_actions"] != num_actions:
        raise ValueError(f"{path}: policy for {payload['num_obs']} observations / {payload['num_actions']} actions, "
                         f"the environment has {num_obs} / {num_actions}")
    actor_critic = actor_critic_from_config(payload["policy_config"], num_obs, num_actions)
    actor_critic.load_state_dict(payload["policy"])
    return actor_critic.to(device).eval()


def _storage(state: dict) -> dict:
    """float16 weight matrices, everything else as it is, on the CPU."""
    return {k: v.detach().cpu().half() if v.is_floating_point() and v.ndim >= 2 else v.detach().cpu()
            for k, v in state.items()}


def save_policy(path: str, actor_critic: ActorCritic, policy_config: dict, network: MuscleCoordinationNetwork,
                num_obs: int, num_actions: int, *, iteration: int = 0, curriculum_level: float = 0.0,
                assistance_level: float = 0.0, env_config: dict | None = None) -> None:
    """Writes the small file atomically: policy and value with the observation normaliser, the muscle network,
    the PPO iteration, anatomy curriculum level and virtual-assistance level they were trained to."""
    save_checkpoint(path, {
        "format": POLICY_FORMAT, "policy": _storage(actor_critic.state_dict()), "policy_config": policy_config,
        "muscle_network": _storage(network.state_dict()),
        "num_obs": num_obs, "num_actions": num_actions, "iteration": iteration,
        "curriculum_level": curriculum_level, "assistance_level": assistance_level, "env_config": env_config or {},
    })


def replace_muscle_network(policy_path: str, muscles_path: str, out_path: str) -> dict:
    """Writes ``policy_path``'s export with the muscle network of ``muscles_path`` (another export of the
    same model) to ``out_path``, atomically; the payload records where its muscle network came from
    (``muscle_network_source``). Returns the payload written."""
    payload, donor = load_checkpoint(policy_path), load_checkpoint(muscles_path)
    _check_export(payload, policy_path)
    _check_export(donor, muscles_path)
    shapes = {k: tuple(v.shape) for k, v in payload["muscle_network"].items()}
    donor_shapes = {k: tuple(v.shape) for k, v in donor["muscle_network"].items()}
    if shapes != donor_shapes:
        raise ValueError(f"{muscles_path}: its muscle network {donor_shapes} does not fit {policy_path}'s {shapes}")
    payload["muscle_network"] = donor["muscle_network"]
    # A donor that was itself given another export's network passes that origin on.
    payload["muscle_network_source"] = donor.get("muscle_network_source",
                                                 f"{muscles_path} (iteration {donor['iteration']})")
    save_checkpoint(out_path, payload)
    return payload


def insert_observation_inputs(payload: dict, path: str, at: int, count: int) -> dict:
    """A copy of a ``train_policy.py`` export whose policy and value read ``count`` more observations, inserted
    before column ``at``: the first layers' weights on them are 0 and the normaliser takes them as they are
    (mean 0, variance 1, which later updates move), so on the wider observation the copy's actions and values
    are the file's on the narrower one. For continuing a policy trained before an observation term existed
    (``GaitEnvConfig.heading_observation``) with it; training then learns the new weights."""
    _check_export(payload, path)
    if not 0 <= at <= payload["num_obs"] or count < 1:
        raise ValueError(f"{path}: cannot insert {count} observations before column {at} of {payload['num_obs']}")
    state = dict(payload["policy"])
    for net in ("actor", "critic"):
        weight = state[f"{net}.0.weight"]  # [hidden, observations]
        state[f"{net}.0.weight"] = torch.cat([weight[:, :at], weight.new_zeros(weight.shape[0], count),
                                              weight[:, at:]], dim=1)
    for name, fill in (("mean", 0.0), ("var", 1.0)):
        key = f"obs_normalizer.{name}"
        if key in state:
            stat = state[key]
            state[key] = torch.cat([stat[:at], stat.new_full((count,), fill), stat[at:]])
    return {**payload, "policy": state, "num_obs": payload["num_obs"] + count}
