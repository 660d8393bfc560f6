"""scripts/eval_policy.py's reading of the healthy walk's muscle torque by phase."""

import numpy as np
import torch

from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
from gaitwarp.learn.samplers import ConditionSampler
from gaitwarp.sim.conditions import ConditionLayout, Conditions
from gaitwarp.sim.gait_env import GaitEnv
from gaitwarp.sim.reference_motion import ReferenceMotion

from .conftest import load_script
from .test_gait_env import network_input_size_for


def test_healthy_muscle_demand_is_the_mean_upright_torque_of_the_chosen_agents_per_phase():
    module = load_script("eval_policy")
    bins = module.DEMAND_PHASES
    rng = np.random.default_rng(0)
    steps, agents, dofs = 3 * bins, 3, 2
    # Phases within a quarter bin of each of the bins' centres, three times round the cycle (bin 0's samples
    # also just below 1, where they wrap round to it).
    centre = np.arange(steps) % bins / bins
    phases = [(centre[s] + rng.uniform(-0.24, 0.24, agents) / bins) % 1.0 for s in range(steps)]
    torque = [rng.normal(size=(agents, dofs)) for _ in range(steps)]
    upright = [np.array([True, s % 3 != 0, True]) for s in range(steps)]  # agent 1 down a third of the steps
    chosen = np.array([True, True, False])  # agent 2 not of the healthy walk
    demand = module.healthy_muscle_demand(phases, upright, torque, chosen)
    expected = np.zeros((bins, dofs))
    for k in range(bins):
        rows = [torque[s][a] for s in range(steps) for a in (0, 1) if s % bins == k and upright[s][a]]
        expected[k] = np.mean(rows, axis=0)
    np.testing.assert_allclose(demand, expected, rtol=1e-12)
    # A phase no upright sample reached: no demand to read.
    down = [np.array([s % bins != 5, False, True]) for s in range(steps)]
    assert module.healthy_muscle_demand(phases, down, torque, chosen) is None


def test_demand_scales_with_each_bodys_weight_and_leg_length(spec):
    # Healthy: 1. Global scale 0.9: every body but the head (not globally scaled) 0.9^3 the mass, lever arms 0.9.
    # Femurs 0.9 long: their mass 0.9 times, the leg scale the mean of femurs and tibias, 0.95.
    layout = ConditionLayout.from_spec(spec)
    conditions = Conditions.healthy(layout, 3, "cpu")
    names = layout.skeleton_names
    conditions.skeleton[1, names.index("global")] = 0.9
    conditions.skeleton[2, [names.index("FemurL"), names.index("FemurR")]] = 0.9
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(8,))
    env = GaitEnv(spec, 3, ReferenceMotion.from_bvh(spec), net, ConditionSampler(layout), device="cpu",
                  conditions=conditions)
    mass = spec.body_mass.astype(float)
    head = spec.body_name.index("Head")
    femurs = [spec.body_name.index("FemurL"), spec.body_name.index("FemurR")]
    total = mass.sum()
    expected = [1.0, (0.9**3 * (total - mass[head]) + mass[head]) / total * 0.9,
                (total - 0.1 * mass[femurs].sum()) / total * 0.95]
    np.testing.assert_allclose(load_script("eval_policy").demand_scale(env).numpy(), expected, rtol=1e-5)


def test_fall_rate_by_gait_splits_the_grid_by_stride_and_by_cadence():
    module = load_script("eval_policy")
    grid = np.array([(s, c) for s in module.GRID for c in module.GRID]).repeat(2, 0)  # 2 agents a cell
    # Every agent asked for the shortest stride falls, and one of each pair at the fastest cadence.
    fallen = (grid[:, 0] == 0.75) | ((grid[:, 1] == 1.25) & (np.arange(len(grid)) % 2 == 0))
    split = module.fall_rate_by_gait(fallen, grid)
    assert list(split["stride"]) == ["0.75", "1", "1.25"] and list(split["cadence"]) == ["0.75", "1", "1.25"]
    np.testing.assert_allclose(list(split["stride"].values()), [1.0, 1 / 6, 1 / 6])
    np.testing.assert_allclose(list(split["cadence"].values()), [2 / 6, 2 / 6, 4 / 6])
