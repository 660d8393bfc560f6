"""scripts/eval_policy.py's reading of the healthy walk's muscle torque by phase."""

import numpy as np

from .conftest import load_script


def test_healthy_muscle_demand_is_the_mean_upright_torque_of_the_chosen_agents_per_phase():
    module = load_script("eval_policy")
    bins = module.DEMAND_PHASES
    rng = np.random.default_rng(0)
    steps, agents, dofs = 3 * bins, 3, 2
    # Phases within a quarter bin of each of the bins' centres, three times round the cycle (the last bin's
    # samples also just below 1, which is phase 0's bin).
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
