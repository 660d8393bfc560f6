"""Regression of the muscle-coordination network on tuples collected during rollouts (Generative GaitNet).

A tuple is one row of the network input x = [J^T A non-zeros, tau_des - J^T P] / s (s = 200 N m,
:mod:`gaitwarp.kernels.pd`). The network's activations a should realise the desired torque:

    loss = mean_d ( sum_{e in d} x_e a_{m(e)} - x_{N + d} )^2 + reg * mean(a^2)

i.e. ||J^T A a + J^T P - tau_des||^2 / s^2, with a small L2 on the activations (the metabolic prior).

Rows enter the buffer with their target torque clipped per DoF to what activations in [0, 1] can reach
(:func:`reachable_torque_bounds`): a falling body's PD torques can ask for several times that, and being
quadratic such rows would dominate the fit without any activation able to meet them. The reported error
then measures what the network can still improve. Measured on the CPU (48 healthy agents, zero residuals,
network warm-started, one regression on each 2 s rollout's tuples): the next rollout's mean time upright
went from 14.4 to 18.9 control steps with clipping and from 14.7 to 18.8 without, so the clipping is no
loss there; the unclipped rows' error was 101 N m RMS, the clipped 50.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from tqdm import tqdm

from .muscle_net import NETWORK_INPUT_SCALE, MuscleCoordinationNetwork


def muscle_torque_error(x: torch.Tensor, activation: torch.Tensor, entry_muscle: torch.Tensor,
                        entry_dof: torch.Tensor, rotational_dof_count: int) -> torch.Tensor:
    """(J^T A a - (tau_des - J^T P)) / s on each rotational DoF, [batch, D - 6], from input rows x [batch, N + D - 6]."""
    entries = entry_muscle.shape[0]
    # Non-zero e contributes x_e * a_{m(e)} to DoF d(e); DoF indices are shifted past the 6 root DoF.
    per_entry = x[:, :entries] * activation[:, entry_muscle]
    torque = torch.zeros((x.shape[0], rotational_dof_count), dtype=x.dtype, device=x.device)
    torque.index_add_(1, entry_dof - 6, per_entry)
    return torque - x[:, entries:]


def reachable_torque_bounds(x: torch.Tensor, entry_dof: torch.Tensor, rotational_dof_count: int
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Lowest and highest J^T A a / s over activations a in [0, 1] on each rotational DoF, [batch, D - 6] each:
    the sums of the negative and of the positive non-zeros of the DoF's row."""
    entries = entry_dof.shape[0]
    jta = x[:, :entries]
    low = torch.zeros((x.shape[0], rotational_dof_count), dtype=x.dtype, device=x.device)
    high = torch.zeros_like(low)
    low.index_add_(1, entry_dof - 6, jta.clamp(max=0.0))
    high.index_add_(1, entry_dof - 6, jta.clamp(min=0.0))
    return low, high


def reachable_target(x: torch.Tensor, entry_dof: torch.Tensor, rotational_dof_count: int) -> torch.Tensor:
    """The target torques (tau_des - J^T P) / s of input rows x [batch, N + D - 6], each clipped to what
    activations in [0, 1] can give at its DoF (:func:`reachable_torque_bounds`), [batch, D - 6]."""
    low, high = reachable_torque_bounds(x, entry_dof, rotational_dof_count)
    return torch.minimum(torch.maximum(x[:, entry_dof.shape[0]:], low), high)


@dataclasses.dataclass
class MuscleTrainingConfig:
    """Options of :class:`MuscleNetworkTrainer`."""

    lr: float = 1e-4
    """Adam learning rate."""
    regularization: float = 0.01
    """Weight of mean(a^2) in the loss."""
    batch_size: int = 4096
    """Tuples per gradient step."""
    epochs: int = 3
    """Passes over the buffer per :meth:`MuscleNetworkTrainer.train`."""
    capacity: int = 200_000
    """Tuples kept (a ring buffer: the newest replace the oldest)."""


class MuscleNetworkTrainer:
    """Keeps a ring buffer of network inputs and fits the network to them.

    Args:
        network: The network the controller runs (trained in place).
        entry_muscle: Muscle of each J^T non-zero, [N] (``MusculoskeletalModel.moment_arm_layout``).
        entry_dof: Agent-local DoF of each non-zero, [N].
        dof_count: DoF per agent (56).
        config: Options.
    """

    def __init__(self, network: MuscleCoordinationNetwork, entry_muscle, entry_dof, dof_count: int,
                 config: MuscleTrainingConfig | None = None):
        self.network, self.config = network, config or MuscleTrainingConfig()
        device = next(network.parameters()).device
        self.entry_muscle = torch.as_tensor(entry_muscle, dtype=torch.long, device=device)
        self.entry_dof = torch.as_tensor(entry_dof, dtype=torch.long, device=device)
        self.rotational_dof_count = dof_count - 6
        width = self.entry_muscle.shape[0] + self.rotational_dof_count
        self.buffer = torch.zeros((self.config.capacity, width), device=device)
        self.size = 0
        self._next = 0
        self.optimizer = torch.optim.Adam(network.parameters(), lr=self.config.lr)

    def add(self, x: torch.Tensor) -> None:
        """Appends input rows [batch, N + D - 6], their target torques clipped to the reachable range (no host
        synchronisation)."""
        n = min(x.shape[0], self.config.capacity)
        idx = (torch.arange(n, device=x.device) + self._next) % self.config.capacity
        self.buffer[idx] = self.clip_to_reach(x[:n])
        self._next = (self._next + n) % self.config.capacity
        self.size = min(self.size + n, self.config.capacity)

    def clip_to_reach(self, x: torch.Tensor) -> torch.Tensor:
        """A copy of input rows [batch, N + D - 6] with each target torque clipped to its reachable range."""
        rows = x.detach().clone()
        rows[:, self.entry_dof.shape[0]:] = reachable_target(rows, self.entry_dof, self.rotational_dof_count)
        return rows

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(total loss, torque error RMS in units of s) of a batch of input rows."""
        a = self.network(x)
        error = muscle_torque_error(x, a, self.entry_muscle, self.entry_dof, self.rotational_dof_count)
        torque_loss = error.pow(2).mean()
        return torque_loss + self.config.regularization * a.pow(2).mean(), torque_loss.sqrt()

    def train(self, generator: torch.Generator | None = None) -> dict[str, float]:
        """``epochs`` passes of Adam over the buffer; returns the mean loss and torque-error RMS [N m]."""
        if self.size == 0:
            return {}
        total, rms, steps = 0.0, 0.0, 0
        for _ in range(self.config.epochs):
            order = torch.randperm(self.size, generator=generator, device="cpu").to(self.buffer.device)
            for start in range(0, self.size, self.config.batch_size):
                x = self.buffer[order[start:start + self.config.batch_size]]
                loss, error = self.loss(x)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                total, rms, steps = total + loss.detach(), rms + error.detach(), steps + 1
        return _figures(total, rms, steps)

    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """:meth:`train`'s figures over the buffer without training: mean loss and torque-error RMS [N m]."""
        if self.size == 0:
            return {}
        total, rms, steps = 0.0, 0.0, 0
        for start in range(0, self.size, self.config.batch_size):
            loss, error = self.loss(self.buffer[start:min(start + self.config.batch_size, self.size)])
            total, rms, steps = total + loss, rms + error, steps + 1
        return _figures(total, rms, steps)

    def warm_start(self, sample_rows: Callable[[], torch.Tensor], rounds: int, *, lr: float = 1e-3,
                   generator: torch.Generator | None = None, progress: bool = False) -> dict[str, float]:
        """Fits the network before any rollout: ``rounds`` times, refill the whole buffer from
        ``sample_rows()`` (input rows [batch, N + D - 6], e.g. :meth:`GaitEnv.reference_tuples`) and
        :meth:`train` on it at learning rate ``lr``; the configured rate is restored afterwards.
        Returns the last round's log."""
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        log: dict[str, float] = {}
        try:
            for _ in tqdm(range(rounds), desc="muscle warm start", disable=not progress):
                filled = 0
                while filled < self.config.capacity:
                    rows = sample_rows()
                    self.add(rows)
                    filled += rows.shape[0]
                log = self.train(generator)
        finally:
            for group in self.optimizer.param_groups:
                group["lr"] = self.config.lr
        return log

    def state_dict(self) -> dict:
        """Network and optimizer. The tuple buffer (up to a GB) is left out: after a resume it refills from
        the next rollouts."""
        return {"network": self.network.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.network.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])


def _figures(total, rms, steps: int) -> dict[str, float]:
    """The log of :meth:`MuscleNetworkTrainer.train` / ``evaluate`` from sums over ``steps`` batches: mean loss
    and torque-error RMS [N m] (the loss works in units of the network's input scale)."""
    return {"muscle_loss": float(total / steps), "muscle_torque_rms_Nm": float(rms / steps) * NETWORK_INPUT_SCALE}
