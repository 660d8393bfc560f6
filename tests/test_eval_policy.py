"""scripts/eval_policy.py: its rollout's records, the stride errors, the healthy walk's muscle torque by phase."""

import numpy as np
import torch

from gaitwarp.gait.strides import Strides
from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
from gaitwarp.learn.ppo import ActorCritic, ActorCriticConfig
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


def _env(spec, conditions):
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(8,))
    return GaitEnv(spec, conditions.gait.shape[0], ReferenceMotion.from_bvh(spec), net,
                   ConditionSampler(ConditionLayout.from_spec(spec)), device="cpu", conditions=conditions)


def test_rollout_records_every_step_on_the_host_and_ends_in_the_envs_state(spec, capsys):
    module = load_script("eval_policy")
    env = _env(spec, Conditions.healthy(ConditionLayout.from_spec(spec), 2, "cpu"))
    policy = ActorCritic(env.num_obs, env.num_actions, ActorCriticConfig(actor_hidden=(8,), critic_hidden=(8,)))
    seconds = 0.3
    steps = int(round(seconds / env.control_dt))
    fallen, time_to_fall, speed, activation, phases, joint_q, upright, heels, muscle_torque = module.rollout(
        env, policy, seconds, progress="healthy")
    assert len(phases) == len(joint_q) == len(upright) == len(muscle_torque) == steps
    bar = capsys.readouterr().err  # its progress bar, to the last step
    assert "healthy: 100%" in bar and f"{steps}/{steps}" in bar
    assert joint_q[0].shape == (2, env.sim.torch("joint_q").shape[1]) and heels["left"].shape == (2, steps, 3)
    assert all(isinstance(x, np.ndarray) for x in (*phases, *joint_q, *upright, *muscle_torque))
    # Each step its own copy (not one live buffer seen `steps` times), the last one the env's state now.
    assert not np.allclose(joint_q[0], joint_q[-1])
    np.testing.assert_array_equal(joint_q[-1], env.sim.torch("joint_q").numpy())
    np.testing.assert_array_equal(muscle_torque[-1], env.sim.torch("joint_f")[:, 6:].numpy())
    # Upright is a prefix of the steps; time to the fall follows from it.
    up = np.stack(upright, 1)
    assert (np.diff(up.astype(int), axis=1) <= 0).all()
    expected_time = np.where(fallen, (up.sum(1) + 1) * env.control_dt, seconds)
    np.testing.assert_allclose(time_to_fall, expected_time)
    assert 0.0 < activation < 1.0 and np.isfinite(speed).all()


def test_stride_errors_read_each_request_scaled_to_the_body(spec):
    module = load_script("eval_policy")
    layout = ConditionLayout.from_spec(spec)
    conditions = Conditions.healthy(layout, 2, "cpu")
    conditions.gait[1] = torch.tensor([1.25, 0.75])
    conditions.skeleton[1, layout.skeleton_names.index("global")] = 0.9
    env = _env(spec, conditions)
    reference = env.reference
    # Agent 0 healthy: three strides 10 % long, on time. Agent 1: the requested length (x 1.25 x its 0.9 legs)
    # in 4/3 of the reference cycle, as cadence 0.75 asks.
    strides = [Strides({}, np.full(3, 1.1 * reference.stride_length), np.full(3, reference.cycle_duration())),
               Strides({}, np.full(2, 1.25 * 0.9 * reference.stride_length),
                       np.full(2, reference.cycle_duration() / 0.75))]
    grid = np.array([[1.0, 1.0], [1.25, 0.75]])
    errors = module.stride_errors(env, reference, strides, grid)
    np.testing.assert_allclose(errors["stride_rel_error"], 0.05, rtol=1e-5)  # mean of 0.1 and 0
    np.testing.assert_allclose(errors["cadence_rel_error"], 0.0, atol=1e-6)
    assert errors["agents_with_strides"] == 2 and errors["strides"] == 5
    cell = next(c for c in errors["grid"] if (c["stride"], c["cadence"]) == (1.25, 0.75))
    np.testing.assert_allclose([cell["stride_ratio"], cell["cadence_ratio"]], [1.0, 1.0], rtol=1e-5)


def test_heading_change_is_the_unwrapped_turn_up_to_each_agents_last_upright_step():
    from gaitwarp.sim.rotations import quat_mul

    module = load_script("eval_policy")
    steps = 50
    # Agent 0 turns 0.1 rad per step toward +x, past half a revolution; agent 1 turns -0.02 rad per step but
    # falls after 20 steps; agent 2 pitches about its own +x and rolls about its own +z, which leave its heading
    # where it was.
    yaw = np.stack([0.3 + 0.1 * np.arange(steps), -0.02 * np.arange(steps), np.full(steps, 1.0)])
    pitch = np.stack([np.zeros(steps), np.zeros(steps), 0.6 * np.sin(0.2 * np.arange(steps))])
    roll = np.stack([np.zeros(steps), np.zeros(steps), 0.05 * np.arange(steps)])
    zero = np.zeros_like(yaw)
    turn = np.stack([zero, np.sin(yaw / 2), zero, np.cos(yaw / 2)], -1)
    bow = np.stack([np.sin(pitch / 2), zero, zero, np.cos(pitch / 2)], -1)
    tilt = np.stack([zero, zero, np.sin(roll / 2), np.cos(roll / 2)], -1)
    quat = quat_mul(turn, quat_mul(bow, tilt))  # [A, steps, 4]
    joint_q = [np.concatenate([np.zeros((3, 3)), quat[:, i], np.zeros((3, 50))], 1) for i in range(steps)]
    upright = [np.array([True, i < 20, True]) for i in range(steps)]
    np.testing.assert_allclose(module.heading_change_deg(joint_q, upright),
                               np.degrees([0.1 * (steps - 1), -0.02 * 19, 0.0]), atol=1e-9)
