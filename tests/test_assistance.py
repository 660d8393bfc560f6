"""The virtual assistance on the pelvis: its wrench against a NumPy transcription of the formula, and what it
does for walking agents (they stay up; the unassisted ones get nothing)."""

import pathlib

import numpy as np
import pytest
import torch
import warp as wp

from gaitwarp.kernels import assistance
from gaitwarp.learn.checkpoint import load_checkpoint
from gaitwarp.learn.policy_io import load_muscle_network
from gaitwarp.learn.samplers import ConditionSampler
from gaitwarp.sim.conditions import ConditionLayout
from gaitwarp.sim.gait_env import GaitEnv, GaitEnvConfig, steps_to_first_fall
from gaitwarp.sim.reference_motion import ReferenceMotion
from gaitwarp.sim.rotations import quat_rotate

REPO = pathlib.Path(__file__).resolve().parents[1]
GAINS = dict(height_stiffness=100.0, height_damping=20.0, tilt_stiffness=4.0, tilt_damping=0.4, velocity_gain=2.0)


def _expected_wrench(q, qd, mass, up_target, height, velocity, level):
    """The pelvis wrench of each agent, [A, 6], written out in NumPy from the kernel's docstring."""
    g = GAINS
    agent_mass = mass.sum(1)
    com_velocity = (mass[..., None] * qd[:, :, :3]).sum(1) / agent_mass[:, None]
    up = quat_rotate(q[:, 0, 3:7], np.array([0.0, 1.0, 0.0]))
    lift = g["height_stiffness"] * (height - q[:, 0, 1]) - g["height_damping"] * qd[:, 0, 1]
    push = g["velocity_gain"] * (velocity - com_velocity)
    force = agent_mass[:, None] * np.stack([push[:, 0], lift, push[:, 2]], 1)
    spin = qd[:, 0, 3:6] * np.array([1.0, 0.0, 1.0])
    torque = agent_mass[:, None] * (g["tilt_stiffness"] * np.cross(up, up_target) - g["tilt_damping"] * spin)
    return level[:, None] * np.concatenate([force, torque], 1)


def test_pelvis_wrench_matches_the_formula_and_adds_to_the_other_forces():
    rng = np.random.default_rng(0)
    A, B = 4, 3
    quat = rng.normal(size=(A, B, 4))
    quat /= np.linalg.norm(quat, axis=2, keepdims=True)
    q = np.concatenate([rng.normal(size=(A, B, 3)), quat], 2)
    qd = rng.normal(size=(A, B, 6))
    mass = rng.uniform(1.0, 10.0, size=(A, B))
    up_target = rng.normal(size=(A, 3))
    up_target /= np.linalg.norm(up_target, axis=1, keepdims=True)
    height, velocity = rng.uniform(0.8, 1.0, A), rng.normal(size=(A, 3))
    level = np.array([1.0, 0.5, 0.0, 0.25])
    before = rng.normal(size=(A, B, 6))  # forces already on the bodies (none of the solver's business here)

    def array(x, dtype=float):
        return wp.array(x.astype(np.float32), dtype=dtype, device="cpu")

    body_f = array(before.reshape(A * B, 6), wp.spatial_vector)
    wp.launch(assistance.apply_pelvis_assistance, dim=A, device="cpu", inputs=[
        B, *GAINS.values(), array(q.reshape(A * B, 7), wp.transform), array(qd.reshape(A * B, 6), wp.spatial_vector),
        array(mass.reshape(-1)), array(up_target, wp.vec3), array(height), array(velocity, wp.vec3), array(level),
    ], outputs=[body_f])
    after = body_f.numpy().reshape(A, B, 6)
    expected = _expected_wrench(q, qd, mass, up_target, height, velocity, level)
    np.testing.assert_allclose(after[:, 0] - before[:, 0], expected, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(after[:, 1:], before[:, 1:], rtol=0, atol=1e-6)  # only the pelvis
    assert np.abs(expected[0]).max() > 10.0  # not a vacuous comparison


@pytest.fixture(scope="module")
def reference(spec):
    return ReferenceMotion.from_bvh(spec)


def test_assistance_keeps_walking_agents_up_and_spares_the_unassisted(spec, reference):
    payload = load_checkpoint(str(REPO / "assets" / "policy" / "policy.pt"), map_location="cpu")
    layout = ConditionLayout.from_spec(spec)
    # Agents 0 and 2 unassisted, 1 and 3 assisted; the shipped muscle network, zero residuals, tuned balance
    # feedback: without help such agents stay up 1.6 s on average (reports/policy_training.md, Session 9).
    env = GaitEnv(spec, 4, reference, load_muscle_network(payload, "cpu"), ConditionSampler(layout), device="cpu",
                  config=GaitEnvConfig(balance_feedback=1.0, residual_scale=0.1, action_clip=5.0, unassisted_every=2,
                                       recondition_interval=10 ** 9, horizon=10 ** 9),
                  seed=0, curriculum_level=0.0, assistance_level=1.0)
    assert env.assisted.tolist() == [False, True, False, True]
    obs = env.reset()
    zero = torch.zeros((4, env.num_actions))
    _, _, _, extras = env.step(zero)
    assert wp.to_torch(env._assistance["level"]).tolist() == [0.0, 1.0, 0.0, 1.0]
    assert set(extras["episode"]) >= {"falls_per_agent_s", "assisted_falls_per_agent_s", "unassisted_falls_per_agent_s"}
    steps = 90  # 3 s: the unassisted ones fall before (1.6 s on average), the assisted stay up (6 s at level 1)
    count = steps_to_first_fall(env, obs, lambda o: zero, steps)
    assert count[1] == steps and count[3] == steps, count
    assert count[0] < steps and count[2] < steps, count
