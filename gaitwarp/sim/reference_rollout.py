"""A short, fully seeded rollout used to check that the CPU and the GPU compute the same thing.

Agents with random (valid) anatomies stand, driven by a random-weight muscle network toward random PD
targets, for ``substeps`` substeps. ``tests/test_reference_rollout.py`` checks that the CPU reproduces
``bench/reference_rollout_cpu.npz``; ``scripts/bench_sim.py --check`` runs the same rollout on the GPU
and compares with it.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from ..learn.muscle_net import MuscleCoordinationNetwork
from ..learn.samplers import ConditionSampler
from .builder import build_model
from .conditions import ConditionLayout
from .muscle_control import MuscleNetworkController, network_input_size
from .simulator import Simulator
from .spec import MusculoskeletonSpec

ROLLOUT_AGENTS = 4
ROLLOUT_SUBSTEPS = 48
"""0.1 s at 480 Hz: long enough to exercise contacts, muscles and the network, short enough that float32
differences between devices stay at rounding level."""


def reference_rollout(spec: MusculoskeletonSpec, device: str, *, agents: int = ROLLOUT_AGENTS,
                      substeps: int = ROLLOUT_SUBSTEPS, seed: int = 0, root_height_perturbation: float = 0.0
                      ) -> dict[str, np.ndarray]:
    """Runs the seeded rollout on ``device``; returns host arrays (root trajectory, final state and muscles).

    ``root_height_perturbation`` [m] raises every agent's start by that much: a way to measure how fast the
    dynamics amplify a rounding-size difference (the yardstick for comparing devices).
    """
    generator = torch.Generator().manual_seed(seed)
    layout = ConditionLayout.from_spec(spec)
    conditions = ConditionSampler(layout).sample(agents, generator)
    sim = Simulator(build_model(spec, agents, device=device, conditions=conditions))
    torch.manual_seed(seed)
    network = MuscleCoordinationNetwork(network_input_size(sim.msm.moment_arm_layout), spec.muscle_count)
    network.to(wp.device_to_torch(sim.device))
    controller = MuscleNetworkController(sim, network)
    targets = 0.1 * (2.0 * torch.rand(tuple(controller.target_q.shape), generator=generator) - 1.0)
    wp.to_torch(controller.target_q).copy_(targets)
    if root_height_perturbation:
        q = sim.torch("joint_q").clone()
        q[:, 1] += root_height_perturbation
        sim.reset(None, joint_q=q)
    root = []
    for _ in range(substeps):
        sim.step(controller=controller)
        root.append(sim.torch("body_q")[:, 0].cpu().numpy().copy())
    return {
        "root_trajectory": np.stack(root),
        "body_q": sim.torch("body_q").cpu().numpy(),
        "joint_q": sim.torch("joint_q").cpu().numpy(),
        "activation": sim.torch("activation").cpu().numpy(),
        "tension": sim.torch("tension").cpu().numpy(),
        "diverged": sim.torch("diverged").cpu().numpy(),
    }


def compare_rollouts(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """Largest absolute difference of each array (positions in m, activations, tensions in N)."""
    return {k: float(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)).max()) for k in a}
