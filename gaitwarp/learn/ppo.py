"""Proximal Policy Optimization for batched environments, after rsl_rl (Rudin et al. 2022).

PPO (Schulman et al. 2017, https://arxiv.org/abs/1707.06347) with generalized advantage estimation
(GAE, Schulman et al. 2016, https://arxiv.org/abs/1506.02438), a Gaussian policy with a learnable
state-independent standard deviation, a separate value network, a running observation normalizer, an
optional KL-adaptive learning rate (rsl_rl's ``schedule="adaptive"``) and a clipped value loss.

The pieces, each usable on its own:

- :class:`VecEnv`: the environment interface (torch tensors on one device, auto-reset inside the env).
- :class:`ActorCritic`: policy mean MLP, value MLP, log-std, :class:`EmpiricalNormalization`.
- :class:`RolloutStorage`: preallocated ``[steps, num_envs, ...]`` buffers, GAE, minibatches.
- :class:`PPO`: the update (clipped surrogate + value loss - entropy bonus, optionally a mirror-symmetry
  loss, Adam, gradient clipping).
- :class:`SignedPermutation`: a left/right mirror of observation or action vectors, for the symmetry loss.
- :class:`Trainer`: the on-policy loop (collect, update, log to CSV, checkpoint, resume bit-exactly).

Defaults follow the Generative GaitNet predictive simulator (DESIGN.md): gamma 0.99, lambda 0.99, clip 0.2,
lr 1e-4, policy/value MLPs 512 x 3 ReLU, large batches (``num_envs * steps_per_env`` of 65k-262k samples).

Configuration is a tree of dataclasses (:class:`TrainerConfig` holding :class:`ActorCriticConfig` and
:class:`PPOConfig`) with a nested-dict round trip (:meth:`TrainerConfig.from_dict` /
:meth:`TrainerConfig.to_dict`) for YAML files, command lines and checkpoints. Observations are one tensor
``[num_envs, num_obs]`` rather than rsl_rl's TensorDict groups: the policy and the value see the same
observation here.
"""

from __future__ import annotations

import abc
import csv
import dataclasses
import math
import os
import pathlib
import random
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from .checkpoint import load_checkpoint, save_checkpoint

__all__ = [
    "ActorCritic",
    "ActorCriticConfig",
    "CsvLogger",
    "DeadNetworkError",
    "EmpiricalNormalization",
    "Minibatch",
    "PPO",
    "PPOConfig",
    "RolloutStorage",
    "SignedPermutation",
    "Stateful",
    "Trainer",
    "TrainerConfig",
    "VecEnv",
    "gaussian_entropy",
    "gaussian_kl",
    "gaussian_log_prob",
    "get_rng_state",
    "live_unit_shares",
    "recycle_dead_units",
    "seed_everything",
    "set_rng_state",
]

_LOG_2PI = math.log(2.0 * math.pi)

LIVE_UNIT_SAMPLES = 8192
"""Rollout samples (evenly spaced) on which :meth:`PPO.update` counts the networks' live units."""


class DeadNetworkError(RuntimeError):
    """A hidden layer of the policy or value MLP has no live unit (:func:`live_unit_shares`): its output no longer
    depends on the observation and no gradient can revive it, so further training only moves the output bias."""


# ----------------------------------------------------------------------------------------------------------
# Environment interface
# ----------------------------------------------------------------------------------------------------------


class VecEnv(abc.ABC):
    """A batch of ``num_envs`` environments stepped together, with torch tensors on :attr:`device`.

    Contract (rsl_rl's ``VecEnv``, reduced to what :class:`Trainer` uses):

    - :meth:`reset` resets every env and returns the observations.
    - :meth:`step` applies one action per env and advances one control step. Envs whose episode ended
      (termination or time-out) are reset inside :meth:`step`; the returned observation of such an env is
      the first observation of its new episode.
    - ``extras["time_outs"]`` (bool ``[num_envs]``) marks episodes cut by the time limit (truncation, not
      failure); each must also be set in ``dones``. Their value is bootstrapped; terminations get 0.
    - ``extras["episode"]`` (optional) maps names to tensors or numbers (e.g. mean reward terms of the
      episodes that ended this step); :class:`Trainer` logs the rollout mean of each as ``episode/<name>``.
    - Returned tensors may be reused (overwritten) by the env on the next call: the trainer copies them.
      The env must not write into the ``actions`` tensor it is given.
    """

    num_envs: int
    """Number of environments in the batch."""
    num_obs: int
    """Observation size per env."""
    num_actions: int
    """Action size per env."""
    device: torch.device | str
    """Device of every tensor the env takes and returns."""

    @abc.abstractmethod
    def reset(self) -> torch.Tensor:
        """Reset all envs.

        Returns:
            Observations. Shape: (num_envs, num_obs), float.
        """

    @abc.abstractmethod
    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Advance every env by one control step, auto-resetting those whose episode ended.

        Args:
            actions: Shape: (num_envs, num_actions), float; raw Gaussian samples (the env scales/clips).

        Returns:
            ``(obs, rewards, dones, extras)``: obs (num_envs, num_obs) float (post-reset for done envs),
            rewards (num_envs,) float, dones (num_envs,) bool (terminated or timed out), extras a dict with
            ``"time_outs"`` (num_envs,) bool and optionally ``"episode"``.
        """

    def mirror_maps(self) -> tuple[SignedPermutation, SignedPermutation]:
        """The left/right mirror of observations and of actions, for ``PPOConfig.mirror_loss_coef``.

        An env whose task is mirror symmetric (the mirror image of a state is a state of the same task, and
        the mirrored action is right there) returns ``(observation_mirror, action_mirror)``, their tensors on
        :attr:`device`. Envs without one need not implement it.
        """
        raise NotImplementedError(f"{type(self).__name__} has no mirror_maps(): it cannot train with a mirror loss")


@dataclasses.dataclass(frozen=True, eq=False)
class SignedPermutation:
    """``y = x[..., index] * sign``: each entry of ``y`` is one entry of ``x``, possibly negated (a mirror
    image of a vector whose left and right parts swap and whose lateral components flip)."""

    index: torch.Tensor
    """Source entry of each output entry. Shape: (n,), long."""
    sign: torch.Tensor
    """+1 or -1 per output entry. Shape: (n,), float."""

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The mirrored vectors. Shape: (..., n) -> (..., n)."""
        return x[..., self.index] * self.sign

    def to(self, device: torch.device | str) -> SignedPermutation:
        """The same map with its tensors on ``device``."""
        return SignedPermutation(self.index.to(device), self.sign.to(device))


@runtime_checkable
class Stateful(Protocol):
    """Anything with ``state_dict()`` / ``load_state_dict()`` (modules, optimizers, envs, generators' owners)."""

    def state_dict(self) -> dict[str, Any]:
        """The object's state as a dict of tensors / numbers / containers."""
        ...

    def load_state_dict(self, state_dict: dict[str, Any]) -> Any:
        """Restore the state returned by :meth:`state_dict`."""
        ...


# ----------------------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ActorCriticConfig:
    """Options of :class:`ActorCritic`; every field has a documented default."""

    actor_hidden: tuple[int, ...] = (512, 512, 512)
    """Hidden layer widths of the policy-mean MLP (Generative GaitNet: 512 x 3)."""
    critic_hidden: tuple[int, ...] = (512, 512, 512)
    """Hidden layer widths of the value MLP (Generative GaitNet: 512 x 3)."""
    activation: str = "relu"
    """Hidden activation, one of ``"relu"``, ``"elu"``, ``"tanh"``, ``"leaky_relu"``, ``"silu"``."""
    init_log_std: float = -1.0
    """Initial log standard deviation of every action dimension (std = e^-1 = 0.37 in action units)."""
    actor_output_gain: float = 0.01
    """Scale of the policy's last-layer initial weights (bias 0): initial actions are ~0 (reference pose)."""
    obs_normalization: bool = True
    """Normalize observations by their running mean/std (:class:`EmpiricalNormalization`)."""
    normalizer_eps: float = 1e-2
    """Added to the running std before dividing (rsl_rl's value): constant features map to ~0, not inf."""


@dataclasses.dataclass
class PPOConfig:
    """Options of :class:`PPO`; every field has a documented default."""

    gamma: float = 0.99
    """Discount factor (DESIGN.md)."""
    lam: float = 0.99
    """GAE lambda (DESIGN.md; rsl_rl uses 0.95, Generative GaitNet 0.99)."""
    clip: float = 0.2
    """PPO ratio clip epsilon: the surrogate ignores ratio changes beyond [1 - clip, 1 + clip]."""
    learning_rate: float = 1e-4
    """Adam learning rate (DESIGN.md); the initial one if ``desired_kl`` enables the adaptive schedule."""
    num_epochs: int = 4
    """Passes over the rollout per update. With the large batches of the gait task (65k-262k samples),
    4 epochs x 4 minibatches = 16 Adam steps per iteration on 16k-65k-sample minibatches; more epochs
    mostly add clipped (wasted) samples at clip 0.2."""
    num_minibatches: int = 4
    """Minibatches per epoch; the rollout's ``steps * num_envs`` samples are shuffled and split evenly
    (a remainder of ``samples % num_minibatches`` is left out of that epoch)."""
    value_loss_coef: float = 1.0
    """Weight of the value loss in the total loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus (subtracted from the loss); 0: exploration is the learned std alone."""
    max_grad_norm: float | None = 0.5
    """Clip the global gradient norm of all parameters to this (Schulman's PPO2 baselines value; rsl_rl
    uses 1.0). None disables clipping."""
    use_clipped_value_loss: bool = True
    """Clip the value change to +-``clip`` around the rollout's value (PPO2), taking the larger loss."""
    desired_kl: float | None = None
    """Target KL(old || new) per minibatch for rsl_rl's adaptive learning rate: lr / 1.5 when the KL
    exceeds 2 x desired_kl, lr x 1.5 when it is below desired_kl / 2. None: fixed learning rate.
    0.01 is rsl_rl's usual value."""
    learning_rate_min: float = 1e-5
    """Lower bound of the adaptive learning rate."""
    learning_rate_max: float = 1e-2
    """Upper bound of the adaptive learning rate."""
    advantage_normalization: str = "batch"
    """Advantage standardization to zero mean / unit std: ``"batch"`` over the whole rollout (rsl_rl's
    default), ``"minibatch"`` within each minibatch, or ``"none"``."""
    mirror_loss_coef: float = 0.0
    """Weight of the mirror-symmetry loss (Yu, Turk & Liu 2018, https://arxiv.org/abs/1801.08093): the
    mean over samples and action entries of (mu(o) - M_a mu(M_o o))^2 [action units^2], with M_o and M_a
    the env's :meth:`VecEnv.mirror_maps`. It asks the policy to act on a mirrored state as on the state,
    mirrored: a walk whose left and right steps are alike, learned from both sides' samples at once.
    0: off (the paper uses 4; rsl_rl's examples 0.1 to 1). Its gradient shares ``max_grad_norm`` with the
    others, so a large weight can take most of the clipped step; the state-independent log-std is left free."""


@dataclasses.dataclass
class TrainerConfig:
    """Options of :class:`Trainer`: rollout length plus the nested policy and algorithm options."""

    steps_per_env: int = 32
    """Control steps each env takes per iteration; batch = ``steps_per_env * num_envs`` (4096 envs x 32 =
    131k samples, inside DESIGN.md's 65k-262k)."""
    policy: ActorCriticConfig = dataclasses.field(default_factory=ActorCriticConfig)
    """Policy/value network options."""
    algorithm: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO options."""
    recycle_dead_units_every: int = 0
    """Iterations between recyclings of the networks' dead units (:func:`recycle_dead_units`, after the update, on
    the rollout's observations); 0: never, and a network with a dead layer stops the training
    (:class:`DeadNetworkError`) instead."""
    check_nan: bool = False
    """Check every env step for non-finite observations/rewards and raise naming the envs (syncs the
    device each step: for debugging)."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainerConfig:
        """Build from a nested dict, e.g. ``{"steps_per_env": 24, "algorithm": {"desired_kl": 0.01}}``.

        Missing keys take the defaults; unknown keys raise ``ValueError`` listing the allowed ones.
        """
        d = dict(d)
        policy = _dataclass_from_dict(ActorCriticConfig, d.pop("policy", {}), "policy")
        algorithm = _dataclass_from_dict(PPOConfig, d.pop("algorithm", {}), "algorithm")
        top = _dataclass_from_dict(cls, d, "trainer", skip=("policy", "algorithm"))
        return dataclasses.replace(top, policy=policy, algorithm=algorithm)

    def to_dict(self) -> dict[str, Any]:
        """The nested dict :meth:`from_dict` accepts (plain types only, safe for ``weights_only`` loads)."""
        return dataclasses.asdict(self)


def _dataclass_from_dict(cls: type, d: Mapping[str, Any], where: str, skip: Sequence[str] = ()):
    """Instantiate dataclass ``cls`` from ``d``, rejecting unknown keys; tuple fields accept lists."""
    if isinstance(d, cls):
        return d
    names = [f.name for f in dataclasses.fields(cls) if f.name not in skip]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"unknown {where} option(s) {unknown}; allowed: {names}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return cls(**kwargs)


# ----------------------------------------------------------------------------------------------------------
# Gaussian helpers (diagonal, state-independent std)
# ----------------------------------------------------------------------------------------------------------


def gaussian_log_prob(mean: torch.Tensor, std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Log density of ``actions`` under the diagonal Gaussian N(mean, std^2), summed over action dims.

    Shapes: mean, actions (..., num_actions); std broadcastable to them. Returns (...).
    """
    # log N(a; mu, sigma) = -(a - mu)^2 / (2 sigma^2) - log sigma - log(2 pi) / 2, per dimension
    z = (actions - mean) / std
    return (-0.5 * z.square() - torch.log(std) - 0.5 * _LOG_2PI).sum(-1)


def gaussian_entropy(std: torch.Tensor) -> torch.Tensor:
    """Entropy of the diagonal Gaussian with standard deviations ``std`` (..., num_actions) -> (...)."""
    # H = sum_i (1/2) log(2 pi e sigma_i^2) = sum_i (1/2 + log(2 pi)/2 + log sigma_i)
    return (0.5 + 0.5 * _LOG_2PI + torch.log(std)).sum(-1)


def gaussian_kl(mean_old: torch.Tensor, std_old: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N_old || N_new) of diagonal Gaussians, summed over action dims: (..., num_actions) -> (...)."""
    # KL = sum_i log(s_i / s_old_i) + (s_old_i^2 + (mu_old_i - mu_i)^2) / (2 s_i^2) - 1/2
    return (
        torch.log(std / std_old) + (std_old.square() + (mean_old - mean).square()) / (2.0 * std.square()) - 0.5
    ).sum(-1)


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------


class EmpiricalNormalization(nn.Module):
    """Running mean / variance of the observations seen so far; ``forward`` standardizes with them.

    The statistics are buffers (saved in the ``state_dict``) and change only through :meth:`update`, which
    :class:`Trainer` calls with each rollout's observations; evaluation and inference never change them.
    The variance is the population variance (``ddof=0``) of all samples seen.

    Args:
        num_features: Observation size.
        eps: Added to the std before dividing.
    """

    def __init__(self, num_features: int, *, eps: float = 1e-2):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(num_features))
        """Running mean. Shape: (num_features,), float."""
        self.register_buffer("var", torch.ones(num_features))
        """Running population variance (1 before the first update). Shape: (num_features,), float."""
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        """Samples seen so far (float64: exact well past 2^24 samples). Shape: (), float64."""

    @property
    def std(self) -> torch.Tensor:
        """Running standard deviation. Shape: (num_features,)."""
        return self.var.sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Standardize ``x`` (..., num_features) with the current statistics."""
        return (x - self.mean) / (self.var.sqrt() + self.eps)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the samples ``x`` (..., num_features) into the statistics (no host synchronization).

        Parallel-variance formula (Chan, Golub & LeVeque 1979) for n old samples (mean_a, var_a) and m new
        ones (mean_b, var_b), with w = m / (n + m) and delta = mean_b - mean_a:
        mean = mean_a + w delta, var = (1 - w) var_a + w var_b + w (1 - w) delta^2.
        """
        x = x.reshape(-1, self.mean.shape[0])
        m = x.shape[0]
        if m == 0:
            return
        batch_mean = x.mean(0)
        batch_var = x.var(0, unbiased=False)
        total = self.count + m
        # w = m / (n + m): the weight of the new samples (1 on the first update, so var_a = 1 drops out)
        w = (m / total).to(self.mean.dtype)
        delta = batch_mean - self.mean
        # var = (1 - w) var_a + w var_b + w (1 - w) delta^2  (M2 / (n + m) of the merged sets)
        self.var.copy_((1.0 - w) * self.var + w * batch_var + w * (1.0 - w) * delta.square())
        # mean = mean_a + w delta
        self.mean.add_(w * delta)
        self.count.copy_(total)


_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "tanh": nn.Tanh,
    "leaky_relu": nn.LeakyReLU,
    "silu": nn.SiLU,
}


def _mlp(num_in: int, hidden: Sequence[int], num_out: int, activation: str) -> nn.Sequential:
    """Linear layers ``num_in -> hidden... -> num_out`` with ``activation`` between them (none after the last)."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation {activation!r} is not one of {sorted(_ACTIVATIONS)}")
    sizes = (num_in, *hidden, num_out)
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def _dead_units(mlp: nn.Sequential, x: torch.Tensor) -> list[torch.Tensor]:
    """Per hidden layer of ``mlp`` (an :func:`_mlp`), which units pass no gradient on any row of its input ``x``
    (N, in), [units] bool each: ReLU units whose input is <= 0 on every row (the other activations pass one
    everywhere)."""
    dead = []
    with torch.no_grad():
        for layer in mlp:
            x = layer(x)
            if not isinstance(layer, nn.Linear):
                dead.append(~(x > 0).any(0) if isinstance(layer, nn.ReLU) else torch.zeros_like(x[0], dtype=torch.bool))
    return dead


def live_unit_shares(mlp: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """Per hidden layer of ``mlp`` (an :func:`_mlp`), the share of its units that pass a gradient on at least
    one row of its input ``x`` (N, in). A ReLU unit whose input is <= 0 on every row passes none: it is dead,
    and once every unit of a layer is, the output no longer depends on ``x`` and no gradient reaches the
    layers below it (they stay as they are). The other activations pass one everywhere (share 1).
    Shape: (hidden layers,)."""
    dead = _dead_units(mlp, x)
    return torch.stack([1.0 - mask.float().mean() for mask in dead]) if dead else torch.ones(0, device=x.device)


def recycle_dead_units(mlp: nn.Sequential, x: torch.Tensor,
                       optimizer: torch.optim.Optimizer | None = None) -> list[int]:
    """ReDo (Sokar et al. 2023, https://arxiv.org/abs/2302.12902) for ReLU units: every hidden unit of ``mlp`` (an
    :func:`_mlp`) dead on its input ``x`` (N, in) (:func:`live_unit_shares`) gets fresh incoming weights and bias
    (``nn.Linear``'s initialization) and zero outgoing weights, and ``optimizer``'s Adam moments of those entries
    are zeroed. The output on ``x`` stays as it was (a dead unit gave 0 there, and a recycled one is multiplied by
    0), while gradients reach the recycled units again through their outgoing weights. Returns how many units
    were recycled per hidden layer."""
    linears = [layer for layer in mlp if isinstance(layer, nn.Linear)]
    dead = _dead_units(mlp, x)
    with torch.no_grad():
        for mask, incoming, outgoing in zip(dead, linears[:-1], linears[1:]):
            fresh = nn.Linear(incoming.in_features, incoming.out_features, device=incoming.weight.device)
            incoming.weight[mask] = fresh.weight[mask].to(incoming.weight.dtype)
            incoming.bias[mask] = fresh.bias[mask].to(incoming.bias.dtype)
            outgoing.weight[:, mask] = 0.0
            entries = ((incoming.weight, mask), (incoming.bias, mask), (outgoing.weight, (slice(None), mask)))
            for param, index in entries:
                state = optimizer.state.get(param, {}) if optimizer is not None else {}
                for moment in ("exp_avg", "exp_avg_sq"):
                    if moment in state:
                        state[moment][index] = 0.0
    return torch.stack([mask.sum() for mask in dead]).tolist() if dead else []


def live_unit_sample(storage: RolloutStorage) -> torch.Tensor:
    """The rollout's observations the live units are counted on: :data:`LIVE_UNIT_SAMPLES` of them, evenly
    spaced, [samples, num_obs]."""
    observations = storage.observations.flatten(0, 1)
    return observations[::max(1, len(observations) // LIVE_UNIT_SAMPLES)]


class ActorCritic(nn.Module):
    """Gaussian policy N(mu(o), diag(sigma^2)) and value V(o), two separate MLPs on normalized observations.

    ``sigma = exp(log_std)`` is a learnable vector, the same for every state. Every method takes raw
    observations; the normalizer is applied inside.

    Args:
        num_obs: Observation size.
        num_actions: Action size.
        cfg: Options; defaults (512 x 3 ReLU, log-std -1, output gain 0.01, normalization on) if None.
    """

    def __init__(self, num_obs: int, num_actions: int, cfg: ActorCriticConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ActorCriticConfig()
        self.num_obs = num_obs
        self.num_actions = num_actions
        self.actor = _mlp(num_obs, cfg.actor_hidden, num_actions, cfg.activation)
        """Policy mean MLP on normalized observations."""
        self.critic = _mlp(num_obs, cfg.critic_hidden, 1, cfg.activation)
        """Value MLP on normalized observations."""
        self.log_std = nn.Parameter(torch.full((num_actions,), float(cfg.init_log_std)))
        """Log standard deviation of each action dimension. Shape: (num_actions,)."""
        self.obs_normalizer: nn.Module = (
            EmpiricalNormalization(num_obs, eps=cfg.normalizer_eps) if cfg.obs_normalization else nn.Identity()
        )
        """:class:`EmpiricalNormalization` or identity."""
        with torch.no_grad():
            # Small last layer: the initial policy mean is ~0 whatever the observation (PPO2 / rsl_rl init)
            last = self.actor[-1]
            last.weight.mul_(cfg.actor_output_gain)
            last.bias.zero_()

    @property
    def std(self) -> torch.Tensor:
        """Action standard deviations. Shape: (num_actions,)."""
        return self.log_std.exp()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Policy mean, std (expanded to the mean's shape) and value for raw observations (..., num_obs)."""
        x = self.obs_normalizer(obs)
        mean = self.actor(x)
        return mean, self.log_std.exp().expand_as(mean), self.critic(x).squeeze(-1)

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions (uses torch's global RNG on the obs device).

        Returns:
            ``(actions, log_prob, value, mean)``: shapes (N, A), (N,), (N,), (N, A).
        """
        mean, std, value = self(obs)
        # a = mu + sigma * eps, eps ~ N(0, I)
        actions = mean + std * torch.randn_like(mean)
        return actions, gaussian_log_prob(mean, std, actions), value, mean

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probability and entropy of given actions, and the value, under the current parameters.

        Returns:
            ``(log_prob, entropy, value)``, each of shape (N,).
        """
        mean, std, value = self(obs)
        return gaussian_log_prob(mean, std, actions), gaussian_entropy(std), value

    def act_inference(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action (the policy mean). Shape: (N, num_actions)."""
        return self.actor(self.obs_normalizer(obs))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """State value V(obs). Shape: (N,)."""
        return self.critic(self.obs_normalizer(obs)).squeeze(-1)

    def live_units(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`live_unit_shares` of the policy-mean and the value MLP on raw observations (N, num_obs):
        per hidden layer, the share of units that pass a gradient on some row. Shapes: (hidden layers,) each."""
        x = self.obs_normalizer(obs)
        return live_unit_shares(self.actor, x), live_unit_shares(self.critic, x)

    def recycle_dead_units(self, obs: torch.Tensor,
                           optimizer: torch.optim.Optimizer | None = None) -> dict[str, list[int]]:
        """:func:`recycle_dead_units` of both MLPs on raw observations (N, num_obs); the units recycled per hidden
        layer, under ``actor`` and ``critic``. Their outputs on ``obs`` do not change."""
        x = self.obs_normalizer(obs)
        return {name: recycle_dead_units(getattr(self, name), x, optimizer) for name in ("actor", "critic")}

    def update_normalization(self, obs: torch.Tensor) -> None:
        """Merge raw observations (..., num_obs) into the running statistics (no-op without normalization)."""
        if isinstance(self.obs_normalizer, EmpiricalNormalization):
            self.obs_normalizer.update(obs)

    def inference_module(self) -> nn.Sequential:
        """``normalizer -> actor`` as one module (shares parameters) for export (TorchScript / ONNX)."""
        return nn.Sequential(self.obs_normalizer, self.actor)


# ----------------------------------------------------------------------------------------------------------
# Rollout storage
# ----------------------------------------------------------------------------------------------------------


class Minibatch(NamedTuple):
    """One shuffled minibatch of flattened rollout samples (leading dim: minibatch size)."""

    observations: torch.Tensor
    """Raw observations. Shape: (B, num_obs)."""
    actions: torch.Tensor
    """Sampled actions. Shape: (B, num_actions)."""
    log_probs: torch.Tensor
    """Log-probabilities of the actions when sampled. Shape: (B,)."""
    values: torch.Tensor
    """Values when sampled. Shape: (B,)."""
    means: torch.Tensor
    """Policy means when sampled. Shape: (B, num_actions)."""
    stds: torch.Tensor
    """Policy stds when sampled. Shape: (B, num_actions)."""
    advantages: torch.Tensor
    """GAE advantages (normalized if the caller passed normalized ones). Shape: (B,)."""
    returns: torch.Tensor
    """Value targets, advantages + values. Shape: (B,)."""


class RolloutStorage:
    """Preallocated ``[num_steps, num_envs, ...]`` buffers for one rollout, on one device.

    Args:
        num_steps: Steps per env per rollout.
        num_envs: Number of envs.
        num_obs: Observation size.
        num_actions: Action size.
        device: Device of every buffer.
    """

    def __init__(self, num_steps: int, num_envs: int, num_obs: int, num_actions: int, device: torch.device | str):
        self.num_steps = num_steps
        self.num_envs = num_envs
        self.device = torch.device(device)
        T, N = num_steps, num_envs

        def zeros(*shape, dtype=torch.float32):
            """A zero buffer of shape (T, N, *shape) on the storage device."""
            return torch.zeros((T, N, *shape), dtype=dtype, device=self.device)

        self.observations = zeros(num_obs)
        """Raw observations the actions were taken in. Shape: (T, N, num_obs)."""
        self.actions = zeros(num_actions)
        """Sampled actions. Shape: (T, N, num_actions)."""
        self.rewards = zeros()
        """Rewards as returned by the env (without the time-out bootstrap). Shape: (T, N)."""
        self.dones = zeros(dtype=torch.bool)
        """Episode ended after this step (termination or time-out). Shape: (T, N), bool."""
        self.time_outs = zeros(dtype=torch.bool)
        """Episode was truncated by the time limit after this step. Shape: (T, N), bool."""
        self.values = zeros()
        """V(s_t) when sampled. Shape: (T, N)."""
        self.log_probs = zeros()
        """log pi(a_t | s_t) when sampled. Shape: (T, N)."""
        self.means = zeros(num_actions)
        """Policy mean when sampled. Shape: (T, N, num_actions)."""
        self.stds = zeros(num_actions)
        """Policy std when sampled. Shape: (T, N, num_actions)."""
        self.returns = zeros()
        """Value targets from :meth:`compute_returns`. Shape: (T, N)."""
        self.advantages = zeros()
        """GAE advantages from :meth:`compute_returns` (not normalized). Shape: (T, N)."""
        self.step = 0
        """Number of steps added since :meth:`clear`."""
        self.returns_ready = False
        """True once :meth:`compute_returns` ran on the current full rollout."""

    @property
    def num_samples(self) -> int:
        """Samples in a full rollout, ``num_steps * num_envs``."""
        return self.num_steps * self.num_envs

    def clear(self) -> None:
        """Start a new rollout (buffers are overwritten, not zeroed)."""
        self.step = 0
        self.returns_ready = False

    def add(
        self,
        *,
        observations: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        dones: torch.Tensor,
        time_outs: torch.Tensor,
        values: torch.Tensor,
        log_probs: torch.Tensor,
        means: torch.Tensor,
        stds: torch.Tensor,
    ) -> None:
        """Copy one step of every env into slot :attr:`step` and advance it (shapes as the buffers' [t])."""
        if self.step >= self.num_steps:
            raise RuntimeError(f"rollout storage is full ({self.num_steps} steps); call clear() first")
        t = self.step
        self.observations[t].copy_(observations)
        self.actions[t].copy_(actions)
        self.rewards[t].copy_(rewards)
        self.dones[t].copy_(dones)
        self.time_outs[t].copy_(time_outs)
        self.values[t].copy_(values)
        self.log_probs[t].copy_(log_probs)
        self.means[t].copy_(means)
        self.stds[t].copy_(stds)
        self.step += 1
        self.returns_ready = False

    @torch.no_grad()
    def compute_returns(self, last_values: torch.Tensor, gamma: float, lam: float) -> None:
        """GAE advantages and returns of the full rollout, bootstrapping time-outs (rsl_rl style).

        A time-out at step t cut the episode, so its missing future is estimated by the value: the reward
        becomes r_t + gamma * V(s_t) * timeout_t (V(s_t) stands in for V(s_{t+1}), which the auto-reset
        discarded). Every done (termination or time-out) then stops the recursion. The stored rewards are
        not modified, so calling this twice gives the same result.

        Args:
            last_values: V of the observation after the last step. Shape: (num_envs,).
            gamma: Discount factor.
            lam: GAE lambda.
        """
        if self.step != self.num_steps:
            raise RuntimeError(f"rollout has {self.step} of {self.num_steps} steps; collect a full rollout first")
        # Time-out bootstrap: r_t + gamma * V(s_t) for truncated episodes
        rewards = self.rewards + gamma * self.values * self.time_outs
        # A time-out also ends the episode (they should be in dones already; OR-ing makes that certain)
        not_done = (~(self.dones | self.time_outs)).float()
        advantage = torch.zeros_like(last_values)
        for t in reversed(range(self.num_steps)):
            next_values = last_values if t == self.num_steps - 1 else self.values[t + 1]
            # TD error: delta_t = r_t + gamma * V(s_{t+1}) * (1 - done_t) - V(s_t)
            delta = rewards[t] + gamma * next_values * not_done[t] - self.values[t]
            # A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1}
            advantage = delta + gamma * lam * not_done[t] * advantage
            self.advantages[t] = advantage
        # Value targets: R_t = A_t + V(s_t) (the lambda-return)
        self.returns.copy_(self.advantages + self.values)
        self.returns_ready = True

    def minibatches(
        self, num_minibatches: int, num_epochs: int, *, advantages: torch.Tensor | None = None
    ) -> Iterator[Minibatch]:
        """Shuffled minibatches over all ``T * N`` samples, a fresh permutation each epoch.

        Args:
            num_minibatches: Minibatches per epoch, each of ``T * N // num_minibatches`` samples.
            num_epochs: Number of passes.
            advantages: Advantages to hand out instead of :attr:`advantages` (e.g. normalized). Shape: (T, N).

        Yields:
            :class:`Minibatch` views (index copies) of the flattened buffers.
        """
        n = self.num_samples
        if not 1 <= num_minibatches <= n:
            raise ValueError(f"num_minibatches must be in [1, {n}] (the rollout's samples), got {num_minibatches}")
        size = n // num_minibatches
        adv = self.advantages if advantages is None else advantages
        flat = (
            self.observations.flatten(0, 1),
            self.actions.flatten(0, 1),
            self.log_probs.flatten(),
            self.values.flatten(),
            self.means.flatten(0, 1),
            self.stds.flatten(0, 1),
            adv.flatten(),
            self.returns.flatten(),
        )
        for _ in range(num_epochs):
            perm = torch.randperm(n, device=self.device)
            for i in range(num_minibatches):
                idx = perm[i * size : (i + 1) * size]
                yield Minibatch(*(x[idx] for x in flat))


# ----------------------------------------------------------------------------------------------------------
# Algorithm
# ----------------------------------------------------------------------------------------------------------


class PPO:
    """The PPO update of an :class:`ActorCritic` from a :class:`RolloutStorage`.

    Loss per minibatch = clipped surrogate + value_loss_coef * value loss - entropy_coef * mean entropy
    + mirror_loss_coef * mirror loss, minimized by Adam over all of the actor-critic's parameters (both MLPs
    and the log-std).

    Args:
        actor_critic: The model to train (already on its device).
        cfg: Options; :class:`PPOConfig` defaults if None.
        mirror: ``(observation_mirror, action_mirror)`` (:meth:`VecEnv.mirror_maps`); needed when
            ``cfg.mirror_loss_coef`` > 0.
    """

    def __init__(self, actor_critic: ActorCritic, cfg: PPOConfig | None = None, *,
                 mirror: tuple[SignedPermutation, SignedPermutation] | None = None):
        self.cfg = cfg = cfg or PPOConfig()
        if cfg.advantage_normalization not in ("batch", "minibatch", "none"):
            raise ValueError(
                f"advantage_normalization {cfg.advantage_normalization!r} is not one of 'batch', 'minibatch', 'none'"
            )
        if cfg.mirror_loss_coef < 0.0:
            raise ValueError(f"mirror_loss_coef must be >= 0, got {cfg.mirror_loss_coef}")
        if cfg.mirror_loss_coef > 0.0 and mirror is None:
            raise ValueError("mirror_loss_coef > 0 needs the env's mirror maps (PPO(..., mirror=env.mirror_maps()))")
        self.mirror = mirror if cfg.mirror_loss_coef > 0.0 else None
        """``(observation_mirror, action_mirror)`` of the mirror loss, or None when it is off."""
        self.actor_critic = actor_critic
        self.learning_rate = cfg.learning_rate
        """Current learning rate (changes under the adaptive schedule)."""
        self.optimizer = torch.optim.Adam(actor_critic.parameters(), lr=cfg.learning_rate)

    @staticmethod
    def surrogate_loss(
        log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor, clip: float
    ) -> torch.Tensor:
        """Clipped surrogate loss, mean over the batch (to be minimized).

        L = mean(max(-A * r, -A * clip(r, 1 - clip, 1 + clip))), r = exp(log pi - log pi_old).
        """
        # Probability ratio r = pi(a|s) / pi_old(a|s)
        ratio = torch.exp(log_probs - old_log_probs)
        # Unclipped and clipped objectives, negated to be minimized
        surrogate = -advantages * ratio
        surrogate_clipped = -advantages * torch.clamp(ratio, 1.0 - clip, 1.0 + clip)
        # Pessimistic bound: the larger loss (smaller objective)
        return torch.max(surrogate, surrogate_clipped).mean()

    @staticmethod
    def value_loss(
        values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float | None
    ) -> torch.Tensor:
        """Value regression loss, mean over the batch; clipped around the rollout values if ``clip`` is set.

        Clipped (PPO2): mean(max((V - R)^2, (V_old + clip(V - V_old, -clip, clip) - R)^2)).
        """
        if clip is None:
            return (returns - values).square().mean()
        # Limit how far the value may move from the one used in the rollout
        values_clipped = old_values + (values - old_values).clamp(-clip, clip)
        return torch.max((values - returns).square(), (values_clipped - returns).square()).mean()

    def mirror_loss(self, observations: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Mean of (mu(o) - M_a mu(M_o o))^2 over samples and action entries; ``observations`` are raw
        [B, obs] and ``mean`` is mu(o) [B, actions]."""
        if self.mirror is None:
            raise RuntimeError("the mirror loss is off (PPOConfig.mirror_loss_coef = 0): PPO has no mirror maps")
        observation_mirror, action_mirror = self.mirror
        ac = self.actor_critic
        # Both terms carry gradients (Yu et al. 2018): the policy moves toward its own mirror image.
        mirrored_mean = ac.actor(ac.obs_normalizer(observation_mirror(observations)))
        return (mean - action_mirror(mirrored_mean)).square().mean()

    @staticmethod
    def explained_variance(storage: RolloutStorage) -> torch.Tensor:
        """1 - Var(R - V) / Var(R) over the rollout, V the values predicted while collecting it and R its GAE
        returns: 1 for a critic that predicts the returns, 0 for one no better than their mean, < 0 worse
        (e.g. after the rewards changed under it). A 0-d tensor."""
        returns, values = storage.returns.flatten(), storage.values.flatten()
        return 1.0 - (returns - values).var() / returns.var().clamp(min=1e-12)

    def update(self, storage: RolloutStorage) -> dict[str, float]:
        """Run ``num_epochs x num_minibatches`` gradient steps on the rollout in ``storage``.

        ``storage.compute_returns`` must have been called.

        Returns:
            Means over the minibatches of ``loss/surrogate``, ``loss/value``, ``loss/entropy`` (the mean
            entropy), ``kl`` (KL(old || new) before each step), ``clip_fraction`` (share of samples with
            ``|r - 1| > clip``), ``loss/mirror`` when the mirror loss is on, the final ``learning_rate`` and
            ``value/explained_variance`` of the rollout's own value predictions (:meth:`explained_variance`), and
            ``actor/live_units`` / ``critic/live_units``: after the steps, the least share of a hidden layer's
            units live on the rollout's observations (:meth:`ActorCritic.live_units`, on
            :data:`LIVE_UNIT_SAMPLES` of them).
        """
        if not storage.returns_ready:
            raise RuntimeError("PPO.update needs a full rollout with returns: call storage.compute_returns() first")
        cfg = self.cfg
        ac = self.actor_critic
        explained = self.explained_variance(storage)
        advantages = storage.advantages
        if cfg.advantage_normalization == "batch":
            # Standardize over the whole rollout: A <- (A - mean(A)) / (std(A) + 1e-8)
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        sums = torch.zeros(5 if self.mirror is None else 6, device=storage.device)
        count = 0
        for mb in storage.minibatches(cfg.num_minibatches, cfg.num_epochs, advantages=advantages):
            adv = mb.advantages
            if cfg.advantage_normalization == "minibatch":
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            mean, std, value = ac(mb.observations)
            log_probs = gaussian_log_prob(mean, std, mb.actions)
            entropy = gaussian_entropy(std).mean()
            with torch.no_grad():
                kl = gaussian_kl(mb.means, mb.stds, mean, std).mean()
                clip_fraction = ((torch.exp(log_probs - mb.log_probs) - 1.0).abs() > cfg.clip).float().mean()
            if cfg.desired_kl is not None:
                # rsl_rl's adaptive schedule: shrink the step if the policy moved too far, grow it if too little
                kl_value = kl.item()
                if kl_value > 2.0 * cfg.desired_kl:
                    self.learning_rate = max(cfg.learning_rate_min, self.learning_rate / 1.5)
                elif 0.0 < kl_value < 0.5 * cfg.desired_kl:
                    self.learning_rate = min(cfg.learning_rate_max, self.learning_rate * 1.5)
                for group in self.optimizer.param_groups:
                    group["lr"] = self.learning_rate
            surrogate = self.surrogate_loss(log_probs, mb.log_probs, adv, cfg.clip)
            value_loss = self.value_loss(value, mb.values, mb.returns, cfg.clip if cfg.use_clipped_value_loss else None)
            # Total loss: surrogate + c_v * value loss - c_e * entropy
            loss = surrogate + cfg.value_loss_coef * value_loss - cfg.entropy_coef * entropy
            logged = [surrogate.detach(), value_loss.detach(), entropy.detach(), kl, clip_fraction]
            if self.mirror is not None:
                mirror_loss = self.mirror_loss(mb.observations, mean)
                loss = loss + cfg.mirror_loss_coef * mirror_loss
                logged.append(mirror_loss.detach())
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(ac.parameters(), cfg.max_grad_norm)
            self.optimizer.step()
            sums += torch.stack(logged)
            count += 1
        actor_live, critic_live = ac.live_units(live_unit_sample(storage))
        *means, explained, actor_live, critic_live = torch.cat(
            [sums / max(count, 1), explained[None], actor_live.min()[None], critic_live.min()[None]]
        ).tolist()  # one host sync per update
        keys = ("loss/surrogate", "loss/value", "loss/entropy", "kl", "clip_fraction", "loss/mirror")
        return {**dict(zip(keys, means)), "learning_rate": self.learning_rate, "value/explained_variance": explained,
                "actor/live_units": actor_live, "critic/live_units": critic_live}

    def state_dict(self) -> dict[str, Any]:
        """Optimizer state and the current learning rate."""
        return {"optimizer": self.optimizer.state_dict(), "learning_rate": self.learning_rate}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output."""
        self.optimizer.load_state_dict(state_dict["optimizer"])
        self.learning_rate = float(state_dict["learning_rate"])
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate


# ----------------------------------------------------------------------------------------------------------
# Seeding and RNG state
# ----------------------------------------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    """Seed python ``random``, numpy's global RNG and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def get_rng_state() -> dict[str, Any]:
    """The global RNG states of torch (CPU, CUDA), numpy and python, as ``weights_only``-loadable types."""
    name, keys, pos, has_gauss, cached_gaussian = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "python": random.getstate(),
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore :func:`get_rng_state`'s output (CUDA: as many devices as both have, warning on a mismatch)."""
    torch.set_rng_state(state["torch"].cpu())
    cuda = list(state.get("cuda", []))
    if cuda and torch.cuda.is_available():
        count = torch.cuda.device_count()
        if len(cuda) != count:
            warnings.warn(f"checkpoint has RNG states of {len(cuda)} CUDA devices, this machine has {count}: "
                          f"restoring the first {min(len(cuda), count)}", stacklevel=2)
        for i, s in enumerate(cuda[:count]):
            torch.cuda.set_rng_state(s.cpu(), i)
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


# ----------------------------------------------------------------------------------------------------------
# Logging
# ----------------------------------------------------------------------------------------------------------


class CsvLogger:
    """Append-only CSV log: one row per call of :meth:`write`, header from the keys.

    Appends to an existing file (resuming a run). A row with a key the header lacks (e.g. an episode
    statistic that first appears later) rewrites the file once with the widened header, earlier rows
    getting empty cells. None and NaN are written as empty cells.

    Args:
        path: The CSV file; parent folders are created.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fieldnames: list[str] = []
        if self.path.is_file() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                self.fieldnames = next(csv.reader(f), [])

    @staticmethod
    def _format(v: Any) -> str:
        """A cell: empty for None/NaN, ``.8g`` for floats, ``str`` otherwise."""
        if v is None:
            return ""
        if isinstance(v, torch.Tensor):
            v = v.item()
        if isinstance(v, float):
            return "" if math.isnan(v) else format(v, ".8g")
        return str(v)

    def write(self, row: Mapping[str, Any]) -> None:
        """Append ``row`` (keys -> numbers/strings); widen the header first if it has new keys."""
        new = [k for k in row if k not in self.fieldnames]
        if new:
            old_rows: list[dict[str, str]] = []
            if self.fieldnames:
                with self.path.open(newline="") as f:
                    old_rows = list(csv.DictReader(f))
            self.fieldnames = self.fieldnames + new
            tmp = self.path.with_name(f".{self.path.name}.tmp")
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, self.fieldnames)
                writer.writeheader()
                writer.writerows(old_rows)
            os.replace(tmp, self.path)
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.fieldnames).writerow({k: self._format(v) for k, v in row.items()})


# ----------------------------------------------------------------------------------------------------------
# Runner
# ----------------------------------------------------------------------------------------------------------

Callback = Callable[["Trainer", dict[str, Any]], None]
"""Called as ``callback(trainer, log)`` after each update, before the log row is written (may add keys)."""

_CHECKPOINT_FORMAT = "gaitwarp.ppo/1"


class Trainer:
    """On-policy loop (rsl_rl's ``OnPolicyRunner``): collect a rollout, update PPO, log, checkpoint.

    Construction seeds every RNG with ``seed``, builds the :class:`ActorCritic` on ``env.device``, the
    :class:`PPO` optimizer and the :class:`RolloutStorage`, and resets the env. A checkpoint
    (:meth:`save`) holds the networks, normalizer, optimizer, learning rate, iteration and step counters,
    the current observations and episode accumulators, every global RNG state and the state of each
    ``extra_state`` object, so that :meth:`load` into freshly built objects continues bit-identically
    (same device, same deterministic kernels).

    Args:
        env: The batched environment.
        cfg: Options, as a :class:`TrainerConfig` or its nested dict; defaults if None.
        seed: Seed of python ``random``, numpy and torch, set before the networks are initialized.
        callbacks: Per-iteration hooks ``callback(trainer, log)`` (see :data:`Callback`), e.g. training the
            muscle network on the tuples the env collected during the rollout.
        extra_state: Objects with ``state_dict()``/``load_state_dict()`` saved in and restored from the
            checkpoint under their names (e.g. ``{"muscle_net": net, "muscle_opt": opt, "env": env}``).
            They receive CPU tensors on load and must move them to their device.
    """

    def __init__(
        self,
        env: VecEnv,
        cfg: TrainerConfig | Mapping[str, Any] | None = None,
        *,
        seed: int = 0,
        callbacks: Sequence[Callback] = (),
        extra_state: Mapping[str, Stateful] | None = None,
    ):
        if cfg is None:
            cfg = TrainerConfig()
        elif not isinstance(cfg, TrainerConfig):
            cfg = TrainerConfig.from_dict(cfg)
        if cfg.steps_per_env < 1:
            raise ValueError(f"steps_per_env must be >= 1, got {cfg.steps_per_env}")
        if cfg.recycle_dead_units_every < 0:
            raise ValueError(f"recycle_dead_units_every must be >= 0 (0: never), got {cfg.recycle_dead_units_every}")
        self.cfg = cfg
        self.seed = seed
        seed_everything(seed)
        self.env = env
        self.device = torch.device(env.device)
        self.actor_critic = ActorCritic(env.num_obs, env.num_actions, cfg.policy).to(self.device)
        mirror = env.mirror_maps() if cfg.algorithm.mirror_loss_coef > 0.0 else None
        self.ppo = PPO(self.actor_critic, cfg.algorithm, mirror=mirror)
        self.storage = RolloutStorage(cfg.steps_per_env, env.num_envs, env.num_obs, env.num_actions, self.device)
        self.callbacks: list[Callback] = list(callbacks)
        """Per-iteration hooks; append to add more."""
        self.extra_state: dict[str, Stateful] = {}
        """Named objects saved in the checkpoint besides the trainer's own state."""
        for name, obj in (extra_state or {}).items():
            self.add_extra_state(name, obj)
        self.iteration = 0
        """Completed iterations (collect + update), also across resumes."""
        self.env_steps = 0
        """Env transitions collected so far (iterations x steps_per_env x num_envs)."""
        self.train_time_s = 0.0
        """Wall time spent in :meth:`learn` iterations so far, across resumes [s]."""
        N = env.num_envs
        self.obs = torch.zeros((N, env.num_obs), device=self.device)
        """The trainer's copy of the current observations. Shape: (num_envs, num_obs)."""
        self._episode_return = torch.zeros(N, device=self.device)
        self._episode_length = torch.zeros(N, device=self.device)
        self.obs.copy_(self._checked_obs(env.reset(), "reset()"))

    # --- helpers ------------------------------------------------------------------------------------------

    def add_extra_state(self, name: str, obj: Stateful) -> None:
        """Register ``obj`` to be saved/restored under ``name`` (must have state_dict/load_state_dict)."""
        if not (callable(getattr(obj, "state_dict", None)) and callable(getattr(obj, "load_state_dict", None))):
            raise TypeError(f"extra_state[{name!r}] ({type(obj).__name__}) needs state_dict() and load_state_dict()")
        self.extra_state[name] = obj

    def _checked_obs(self, obs: torch.Tensor, where: str) -> torch.Tensor:
        """Raise ValueError unless ``obs`` has shape (num_envs, num_obs); return it."""
        expected = (self.env.num_envs, self.env.num_obs)
        if tuple(obs.shape) != expected:
            raise ValueError(f"env.{where} returned observations of shape {tuple(obs.shape)}, expected {expected}")
        return obs

    def _check_step(self, obs, rewards, dones, time_outs) -> None:
        """Validate the shapes of a step's outputs, and their finiteness if ``cfg.check_nan``."""
        self._checked_obs(obs, "step()")
        n = self.env.num_envs
        for name, x in (("rewards", rewards), ("dones", dones), ("extras['time_outs']", time_outs)):
            if tuple(x.shape) != (n,):
                raise ValueError(f"env.step() returned {name} of shape {tuple(x.shape)}, expected ({n},)")
        if self.cfg.check_nan:
            for name, x in (("observations", obs), ("rewards", rewards.unsqueeze(-1))):
                bad = ~torch.isfinite(x)
                if bad.any():
                    envs = bad.any(-1).nonzero().flatten().tolist()[:10]
                    cols = bad.any(0).nonzero().flatten().tolist()[:10]
                    raise ValueError(
                        f"env.step() returned non-finite {name} in envs {envs} (columns {cols}); the likely "
                        "culprit is a diverged simulation (see Simulator.diverged_agents) or a reward term "
                        "dividing by zero"
                    )

    # --- the loop -----------------------------------------------------------------------------------------

    @torch.no_grad()
    def collect(self) -> dict[str, float]:
        """Run one rollout of ``steps_per_env`` steps into :attr:`storage` and compute its returns.

        Returns:
            Rollout statistics: ``mean_reward`` (per step and env), ``episode_return`` and
            ``episode_length`` (means over the episodes that ended in this rollout; NaN if none),
            ``episodes`` (their number) and ``episode/<name>`` for each ``extras["episode"]`` entry.
        """
        env, ac, st = self.env, self.actor_critic, self.storage
        st.clear()
        # Device-side accumulators: reward sum, finished episodes' return sum, length sum and count
        acc = torch.zeros(4, device=self.device)
        ep_sums: dict[str, torch.Tensor] = {}
        ep_counts: dict[str, int] = {}
        no_time_outs = torch.zeros(env.num_envs, dtype=torch.bool, device=self.device)
        for _ in range(st.num_steps):
            actions, log_probs, values, means = ac.act(self.obs)
            next_obs, rewards, dones, extras = env.step(actions)
            time_outs = extras.get("time_outs", no_time_outs)
            self._check_step(next_obs, rewards, dones, time_outs)
            dones = dones.bool() | time_outs.bool()
            st.add(observations=self.obs, actions=actions, rewards=rewards, dones=dones, time_outs=time_outs,
                   values=values, log_probs=log_probs, means=means, stds=ac.std.expand_as(means))
            # Episode bookkeeping on the device (no host sync inside the loop)
            self._episode_return += rewards
            self._episode_length += 1.0
            done_f = dones.float()
            acc += torch.stack([rewards.sum(), (self._episode_return * done_f).sum(),
                                (self._episode_length * done_f).sum(), done_f.sum()])
            self._episode_return *= 1.0 - done_f
            self._episode_length *= 1.0 - done_f
            for name, value in extras.get("episode", {}).items():
                v = torch.as_tensor(value, device=self.device, dtype=torch.float32).mean()
                ep_sums[name] = ep_sums[name] + v if name in ep_sums else v
                ep_counts[name] = ep_counts.get(name, 0) + 1
            self.obs.copy_(next_obs)
        st.compute_returns(ac.value(self.obs), self.ppo.cfg.gamma, self.ppo.cfg.lam)
        names = list(ep_sums)
        values = torch.cat([acc, torch.stack([ep_sums[k] / ep_counts[k] for k in names])]) if names else acc
        reward_sum, ret_sum, len_sum, n_done, *ep_means = values.tolist()  # one host sync per rollout
        return {
            "mean_reward": reward_sum / st.num_samples,
            "episode_return": ret_sum / n_done if n_done else math.nan,
            "episode_length": len_sum / n_done if n_done else math.nan,
            "episodes": int(n_done),
            **{f"episode/{k}": v for k, v in zip(names, ep_means)},
        }

    def update(self) -> dict[str, float]:
        """PPO update on the collected rollout, then merge its observations into the normalizer.

        The normalizer changes only here, after the update, so the log-probabilities of the rollout and
        their re-evaluation in the update see the same normalization (the first ratio is exactly 1). Every
        ``recycle_dead_units_every`` iterations the dead units are recycled first (``actor/recycled_units``,
        ``critic/recycled_units`` in the losses).
        """
        losses = self.ppo.update(self.storage)
        every = self.cfg.recycle_dead_units_every
        if every and (self.iteration + 1) % every == 0:
            # Before the normalizer moves: the units dead under the normalization this update saw.
            recycled = self.actor_critic.recycle_dead_units(live_unit_sample(self.storage), self.ppo.optimizer)
            losses.update({f"{name}/recycled_units": sum(counts) for name, counts in recycled.items()})
        self.actor_critic.update_normalization(self.storage.observations)
        return losses

    def learn(
        self,
        iterations: int,
        *,
        time_budget_s: float | None = None,
        log_path: str | os.PathLike | None = None,
        checkpoint_path: str | os.PathLike | None = None,
        checkpoint_every: int | None = 50,
        progress: bool = True,
    ) -> list[dict[str, Any]]:
        """Run up to ``iterations`` iterations of collect + update.

        Args:
            iterations: Iterations to run in this call (counted from the current :attr:`iteration`).
            time_budget_s: Stop after the iteration during which this much wall time (since the call) ran
                out; the checkpoint is then written as at a normal end. None: no limit.
            log_path: CSV file to append one row per iteration to (:class:`CsvLogger`); None: no file.
            checkpoint_path: Checkpoint file, written every ``checkpoint_every`` iterations and at the end.
                It may hold ``{iteration}`` (e.g. ``"run/model_{iteration:06d}.pt"``) to keep one file per
                save; otherwise the one file is replaced atomically each time. None: no checkpoints.
            checkpoint_every: Iterations between checkpoints (by the global :attr:`iteration`); None or 0:
                only at the end.
            progress: Show a tqdm progress bar.

        Returns:
            The log rows of this call's iterations. Keys: ``iteration``, ``env_steps``, ``time_s``
            (cumulative training time), ``fps`` (env steps per second of this iteration), ``collect_s``,
            ``update_s``, the :meth:`collect` statistics, the :meth:`PPO.update` losses, ``action_std``
            (mean policy std), plus whatever callbacks add.

        Raises:
            DeadNetworkError: without ``recycle_dead_units_every``, after logging the first iteration whose
                update left a hidden layer of either network with no live unit (``actor/live_units`` or
                ``critic/live_units`` 0), before that iteration's checkpoint: such a network cannot learn
                again, so the time would be lost.
        """
        logger = CsvLogger(log_path) if log_path is not None else None
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=iterations, desc="ppo", unit="it", dynamic_ncols=True)
        start = time.perf_counter()
        logs: list[dict[str, Any]] = []
        saved_at = None
        try:
            for _ in range(iterations):
                t0 = time.perf_counter()
                rollout = self.collect()
                t1 = time.perf_counter()
                losses = self.update()
                t2 = time.perf_counter()
                self.iteration += 1
                self.env_steps += self.storage.num_samples
                self.train_time_s += t2 - t0
                log: dict[str, Any] = {
                    "iteration": self.iteration,
                    "env_steps": self.env_steps,
                    "time_s": self.train_time_s,
                    "fps": self.storage.num_samples / max(t2 - t0, 1e-12),
                    "collect_s": t1 - t0,
                    "update_s": t2 - t1,
                    **rollout,
                    **losses,
                    "action_std": self.actor_critic.std.mean().item(),
                }
                for callback in self.callbacks:
                    callback(self, log)
                if logger is not None:
                    logger.write(log)
                logs.append(log)
                # Before the checkpoint, so the last one written still holds live networks to go back to.
                dead = [name for name in ("actor", "critic") if log[f"{name}/live_units"] == 0.0]
                if dead and not self.cfg.recycle_dead_units_every:
                    raise DeadNetworkError(
                        f"iteration {self.iteration}: a hidden layer of the {' and the '.join(dead)} MLP has no live "
                        f"unit on this rollout's observations ({', '.join(f'{n}/live_units' for n in dead)} = 0 in "
                        f"the log): its output is the same for every state and no gradient reaches the weights "
                        f"below it. A learning-rate step too large kills ReLU units; go back to an earlier "
                        f"checkpoint (the last one was written before this iteration) with a lower learning rate "
                        f"or learning_rate_max, or recycle dead units (TrainerConfig.recycle_dead_units_every)")
                if checkpoint_path is not None and checkpoint_every and self.iteration % checkpoint_every == 0:
                    self.save(self._format_path(checkpoint_path))
                    saved_at = self.iteration
                if bar is not None:
                    bar.set_postfix(reward=f"{log['mean_reward']:.3g}", ep_ret=f"{log['episode_return']:.3g}",
                                    fps=f"{log['fps']:.3g}")
                    bar.update(1)
                if time_budget_s is not None and time.perf_counter() - start >= time_budget_s:
                    break
        finally:
            if bar is not None:
                bar.close()
        if checkpoint_path is not None and saved_at != self.iteration and logs:
            self.save(self._format_path(checkpoint_path))
        return logs

    def _format_path(self, path: str | os.PathLike) -> pathlib.Path:
        """Substitute ``{iteration}`` in a checkpoint path."""
        return pathlib.Path(str(path).format(iteration=self.iteration))

    # --- checkpoints --------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`load_state_dict` needs to continue bit-identically (see the class docstring)."""
        return {
            "format": _CHECKPOINT_FORMAT,
            "config": self.cfg.to_dict(),
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "train_time_s": self.train_time_s,
            "actor_critic": self.actor_critic.state_dict(),
            "ppo": self.ppo.state_dict(),
            "obs": self.obs,
            "episode_return": self._episode_return,
            "episode_length": self._episode_length,
            "extra": {name: obj.state_dict() for name, obj in self.extra_state.items()},
            "rng": get_rng_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any], *, reset_env: bool = False, strict: bool = True) -> None:
        """Restore :meth:`state_dict`'s output.

        Args:
            state: The saved state.
            reset_env: Reset the env and start from fresh episodes instead of restoring the saved
                observations (for envs whose own state is not in ``extra_state``, e.g. a simulator).
            strict: Require the saved extra-state names to match :attr:`extra_state` exactly.
        """
        if state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(f"not a {_CHECKPOINT_FORMAT} checkpoint (format {state.get('format')!r})")
        extra = state.get("extra", {})
        if strict and set(extra) != set(self.extra_state):
            raise ValueError(
                f"checkpoint extra state {sorted(extra)} does not match the trainer's {sorted(self.extra_state)}"
            )
        self.actor_critic.load_state_dict(state["actor_critic"])
        self.ppo.load_state_dict(state["ppo"])
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
        self.train_time_s = float(state["train_time_s"])
        for name, obj in self.extra_state.items():
            if name in extra:
                obj.load_state_dict(extra[name])
        if reset_env:
            self.obs.copy_(self._checked_obs(self.env.reset(), "reset()"))
            self._episode_return.zero_()
            self._episode_length.zero_()
        else:
            self.obs.copy_(state["obs"])
            self._episode_return.copy_(state["episode_return"])
            self._episode_length.copy_(state["episode_length"])
        # Last, so nothing above (e.g. env.reset) consumes random numbers after the restore
        set_rng_state(state["rng"])

    def save(self, path: str | os.PathLike) -> pathlib.Path:
        """Write a checkpoint atomically (:func:`~gaitwarp.learn.checkpoint.save_checkpoint`); returns the path."""
        return save_checkpoint(path, self.state_dict())

    def load(self, path: str | os.PathLike, *, reset_env: bool = False, strict: bool = True) -> None:
        """Read a checkpoint written by :meth:`save` and restore it (arguments as :meth:`load_state_dict`)."""
        self.load_state_dict(load_checkpoint(path, map_location="cpu"), reset_env=reset_env, strict=strict)
