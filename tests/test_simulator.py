"""The batched step: torch views, determinism, standing under gravity, divergence handling, bad input."""

import numpy as np
import pytest
import torch
import warp as wp

from gaitwarp.kernels import health
from gaitwarp.sim.builder import build_model
from gaitwarp.sim.conditions import Conditions
from gaitwarp.sim.simulator import Simulator

FEET = ("TalusR", "TalusL", "FootThumbR", "FootThumbL", "FootPinkyR", "FootPinkyL")


@pytest.fixture(scope="module")
def sim4(spec):
    return Simulator(build_model(spec, 4, device="cpu"))


def test_torch_views_share_memory(sim4):
    for name in ("joint_q", "body_q", "activation", "muscle_excitation", "jta", "diverged"):
        view = sim4.torch(name)
        array = {"joint_q": sim4.state.joint_q, "body_q": sim4.state.body_q, "activation": sim4.muscle_state.activation,
                 "muscle_excitation": sim4.muscle_excitation, "jta": sim4.muscle_state.jta,
                 "diverged": sim4.diverged}[name]
        assert view.data_ptr() == array.ptr, name
    q = sim4.torch("joint_q")
    old = float(q[2, 9])
    q[2, 9] = 0.125
    assert sim4.state.joint_q.numpy()[2 * sim4.msm.coord_count + 9] == np.float32(0.125)
    q[2, 9] = old
    with pytest.raises(KeyError, match="unknown array"):
        sim4.torch("no_such_array")


def test_views_stay_valid_across_steps(sim4):
    body_q = sim4.torch("body_q")
    ptr = body_q.data_ptr()
    sim4.step()
    assert sim4.torch("body_q").data_ptr() == ptr
    np.testing.assert_array_equal(body_q.numpy(), sim4.state.body_q.numpy().reshape(body_q.shape))
    sim4.reset()


def _rollout(spec, seed, steps=30):
    sim = Simulator(build_model(spec, 2, device="cpu"))
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        sim.torch("muscle_excitation")[:] = torch.rand(sim.torch("muscle_excitation").shape, generator=gen)
        sim.step()
    return sim.torch("body_q").clone(), sim.torch("tension").clone()


def test_two_runs_with_one_seed_agree(spec):
    q1, t1 = _rollout(spec, seed=5)
    q2, t2 = _rollout(spec, seed=5)
    q3, _ = _rollout(spec, seed=6)
    torch.testing.assert_close(q1, q2, rtol=0, atol=0)
    torch.testing.assert_close(t1, t2, rtol=0, atol=0)
    assert (q1 - q3).abs().max() > 1e-4  # the excitations do move the bodies


def test_passive_forces_small_at_rest(sim4, spec):
    """With no activation the standing zero pose has no passive muscle tension worth a joint torque."""
    sim4.reset()
    sim4.eval_muscles()
    sim4.eval_jacobians()
    passive = sim4.torch("passive_tension")
    f0 = torch.as_tensor(spec.muscle_f0, dtype=torch.float32)
    assert float((passive / f0).max()) < 0.01
    assert float(sim4.torch("jtp").abs().max()) < 1.0  # N m
    assert float(sim4.torch("tension").sum()) == pytest.approx(float(passive.sum()))


def test_standing_with_pd_holding_the_rest_pose(spec):
    """Under gravity, PD on the rest pose (plus passive muscles): feet stay on the ground, 2 s, no divergence."""
    msm = build_model(spec, 2, device="cpu", pd_gain_scale=10.0)
    sim = Simulator(msm)
    feet = [spec.body_index(n) for n in FEET]
    steps = int(round(2.0 / sim.config.dt))
    heights = []
    for i in range(steps):
        sim.step()
        if i % 24 == 0:
            heights.append(sim.torch("body_q")[:, feet, 1].clone())
    heights = torch.stack(heights)
    assert int(sim.torch("diverged").abs().sum()) == 0
    # Foot bodies neither lift off nor sink: their heights stay within 5 mm of the settled stance.
    settled = heights[len(heights) // 4]
    assert float((heights[len(heights) // 4:] - settled).abs().max()) < 5e-3
    body_q = sim.torch("body_q")
    # The pelvis stays upright and close to its standing height.
    assert float(body_q[:, 0, 1].min()) > 0.9
    assert float(body_q[:, 0, 3:6].abs().max()) < 0.05
    assert torch.isfinite(body_q).all()


def test_diverged_agent_is_flagged_and_reset_without_touching_others(spec):
    sim = Simulator(build_model(spec, 3, device="cpu"))
    sim.torch("muscle_excitation")[:] = 0.2
    for _ in range(3):
        sim.step()
    qd = sim.torch("joint_qd")
    qd[1, 10] = float("nan")
    reference = Simulator(build_model(spec, 3, device="cpu"))
    reference.torch("muscle_excitation")[:] = 0.2
    for _ in range(3):
        reference.step()
    for _ in range(5):
        sim.step()
        reference.step()
    flags = sim.torch("diverged")
    assert int(flags[1]) & int(health.DIVERGED_NAN)
    assert int(flags[0]) == 0 and int(flags[2]) == 0
    healthy = [0, 2]
    torch.testing.assert_close(sim.torch("body_q")[healthy], reference.torch("body_q")[healthy], rtol=0, atol=1e-6)
    assert torch.isfinite(sim.torch("body_q")[healthy]).all()
    reset = sim.reset_diverged()
    assert reset.tolist() == [1]
    assert int(sim.torch("diverged").abs().sum()) == 0
    for _ in range(5):
        sim.step()
    assert torch.isfinite(sim.torch("body_q")).all()
    assert int(sim.torch("diverged").abs().sum()) == 0


def test_explosion_is_flagged(spec):
    sim = Simulator(build_model(spec, 2, device="cpu"))
    sim.torch("joint_qd")[0, 0] = 200.0  # root moving at 200 m/s
    sim.step()
    assert int(sim.torch("diverged")[0]) & int(health.DIVERGED_SPEED)
    assert int(sim.torch("diverged")[1]) == 0


def test_bad_conditions_are_rejected_with_their_range(sim4):
    layout = sim4.msm.condition_layout
    c = Conditions.healthy(layout, 1)
    c.gait[0, 0] = 1.4
    with pytest.raises(ValueError, match=r"conditions\.gait\[0, 0\] \('stride'\) = 1\.4 is outside its valid range \[0\.75, 1\.25\]"):
        sim4.set_conditions(c, [3])
    c = Conditions.healthy(layout, 1)
    c.muscle_force[0, 5] = float("nan")
    with pytest.raises(ValueError, match=r"muscle_force\[0, 5\].*nan.*valid range"):
        sim4.set_conditions(c, [0])
    with pytest.raises(ValueError, match=r"agent ids must be in \[0, 3\]"):
        sim4.set_conditions(Conditions.healthy(layout, 1), [4])
    with pytest.raises(KeyError, match="unknown muscle 'L_Nonexistent'"):
        sim4.msm.spec.muscle_index("L_Nonexistent")


def test_runs_on_the_device_it_was_built_for(sim4):
    assert str(sim4.device) == "cpu"
    assert sim4.torch("body_q").device.type == "cpu"
    assert wp.get_device(sim4.state.body_q.device).is_cpu


def test_reset_accepts_numpy_bool_masks(spec):
    import numpy as np

    sim = Simulator(build_model(spec, 3, device="cpu"))
    sim.torch("joint_qd")[:] = 0.5
    sim.reset(np.array([False, True, False]))
    qd = sim.torch("joint_qd")
    assert float(qd[1].abs().max()) == 0.0 and float(qd[0].min()) == 0.5 and float(qd[2].min()) == 0.5
    with pytest.raises(ValueError, match=r"agent mask has shape \(2,\), expected \(3,\)"):
        sim.reset(torch.tensor([True, False]))
