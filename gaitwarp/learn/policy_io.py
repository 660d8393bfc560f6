"""Loading the small inference file that ``scripts/train_policy.py`` exports (policy + muscle network)."""

from __future__ import annotations

from .checkpoint import save_checkpoint
from .muscle_net import MuscleCoordinationNetwork
from .ppo import ActorCritic, ActorCriticConfig


def load_muscle_network(payload: dict, device) -> MuscleCoordinationNetwork:
    """The muscle network of a ``train_policy.py`` export."""
    state = payload["muscle_network"]
    sizes = [state[f"layers.{i}.weight"].shape for i in range(len(state) // 2)]
    network = MuscleCoordinationNetwork(sizes[0][1], sizes[-1][0], hidden=tuple(s[0] for s in sizes[:-1]))
    network.load_state_dict(state)
    return network.to(device).eval()


def load_policy(payload: dict, path: str, num_obs: int, num_actions: int, device) -> ActorCritic:
    """The policy (with its observation normaliser) of a ``train_policy.py`` export, checked against the env."""
    if payload["num_obs"] != num_obs or payload["num_actions"] != num_actions:
        raise ValueError(f"{path}: policy for {payload['num_obs']} observations / {payload['num_actions']} actions, "
                         f"the environment has {num_obs} / {num_actions}")
    actor_critic = ActorCritic(num_obs, num_actions, ActorCriticConfig(**{
        k: tuple(v) if isinstance(v, list) else v for k, v in payload["policy_config"].items()}))
    actor_critic.load_state_dict(payload["policy"], strict=False)
    return actor_critic.to(device).eval()


def save_policy(path: str, actor_critic: ActorCritic, policy_config: dict, network: MuscleCoordinationNetwork,
                num_obs: int, num_actions: int, *, iteration: int = 0, env_config: dict | None = None) -> None:
    """Writes the small inference file: the policy (with its observation normaliser, without the critic) and
    the muscle network, atomically."""
    policy = {k: v.detach().cpu() for k, v in actor_critic.state_dict().items() if not k.startswith("critic")}
    save_checkpoint(path, {
        "policy": policy, "policy_config": policy_config,
        "muscle_network": {k: v.detach().cpu() for k, v in network.state_dict().items()},
        "num_obs": num_obs, "num_actions": num_actions, "iteration": iteration, "env_config": env_config or {},
    })
