"""The muscle-network controller inside the substep, and the seeded CPU reference rollout."""

import pathlib

import numpy as np
import pytest
import torch
import warp as wp

from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
from gaitwarp.sim.builder import build_model, pd_damping
from gaitwarp.sim.muscle_control import NETWORK_INPUT_SCALE, MuscleNetworkController, network_input_size
from gaitwarp.sim.reference_rollout import compare_rollouts, reference_rollout
from gaitwarp.sim.simulator import Simulator

REFERENCE = pathlib.Path(__file__).resolve().parents[1] / "bench" / "reference_rollout_cpu.npz"


def test_forward_into_equals_forward_and_bounds():
    torch.manual_seed(0)
    net = MuscleCoordinationNetwork(40, 7, hidden=(16, 16))
    x = 5.0 * torch.randn(9, 40)
    out = net.forward_into(x, net.buffers_for(9, torch.device("cpu")))
    torch.testing.assert_close(out, net(x), rtol=0, atol=0)
    assert float(out.min()) >= 0.0 and float(out.max()) < 1.0
    assert float((out == 0).float().mean()) > 0.05  # relu(tanh) really clips negative pre-activations


def test_controller_input_and_excitations(spec):
    sim = Simulator(build_model(spec, 2, device="cpu"))
    torch.manual_seed(1)
    net = MuscleCoordinationNetwork(network_input_size(sim.msm.moment_arm_layout), spec.muscle_count)
    ctl = MuscleNetworkController(sim, net)
    D = sim.msm.dof_count
    gen = torch.Generator().manual_seed(2)
    target = 0.2 * torch.rand((2, D - 6), generator=gen)
    wp.to_torch(ctl.target_q).copy_(target)
    sim.torch("joint_q")[:, 7:] = 0.1 * torch.rand((2, D - 6), generator=gen)
    sim.torch("joint_qd")[:, 6:] = torch.rand((2, D - 6), generator=gen)
    import newton

    newton.eval_fk(sim.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    sim.eval_jacobians()
    ctl(sim)
    # Hand-built tau_des from the skeleton file's kp (kd = sqrt(2 kp)); DoF order = body order.
    kp = np.concatenate([spec.joint_kp[b, :spec.joint_dof_count[b]] for b in range(1, spec.body_count)])
    kd = np.array([pd_damping(k) for k in kp])
    q = sim.torch("joint_q")[:, 7:].numpy()
    qd = sim.torch("joint_qd")[:, 6:].numpy()
    tau = kp * (target.numpy() - q) - kd * qd
    np.testing.assert_allclose(wp.to_torch(ctl.desired_torque).numpy(), tau, rtol=1e-5, atol=1e-4)
    x = wp.to_torch(ctl.network_input).numpy()
    N = sim.torch("jta").shape[1]
    np.testing.assert_allclose(x[:, :N], sim.torch("jta").numpy() / NETWORK_INPUT_SCALE, rtol=1e-6)
    np.testing.assert_allclose(x[:, N:], (tau - sim.torch("jtp")[:, 6:].numpy()) / NETWORK_INPUT_SCALE,
                               rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sim.torch("muscle_excitation"), net(torch.as_tensor(x)), rtol=1e-6, atol=1e-6)


def test_cpu_reproduces_the_reference_rollout(spec):
    """The seeded rollout the GPU benchmark compares against (regenerate with --write-reference when physics
    changes on purpose: python scripts/bench_sim.py --device cpu --agents 1 --write-reference)."""
    rollout = reference_rollout(spec, "cpu")
    assert rollout["diverged"].sum() == 0
    assert np.isfinite(rollout["body_q"]).all()
    # The network really drives the muscles.
    assert rollout["activation"].mean() > 0.01
    reference = dict(np.load(REFERENCE))
    diff = compare_rollouts(rollout, reference)
    assert diff["root_trajectory"] < 1e-4, diff
    assert diff["body_q"] < 1e-4, diff
    # float32 tensions up to 1.4 kN after 48 substeps: other torch/NumPy builds move them by about 1e-5 of
    # that (0.018 N seen), a change of physics by far more.
    assert diff["tension"] < 1e-4 * np.abs(reference["tension"]).max(), diff


def test_muscle_regression_realises_the_desired_torque(spec):
    """Trained on rollout tuples, the network's activations produce the desired torque far better than at start."""
    from gaitwarp.learn.muscle_training import MuscleNetworkTrainer, MuscleTrainingConfig, muscle_torque_error

    sim = Simulator(build_model(spec, 4, device="cpu"))
    torch.manual_seed(3)
    net = MuscleCoordinationNetwork(network_input_size(sim.msm.moment_arm_layout), spec.muscle_count, hidden=(64, 64))
    ctl = MuscleNetworkController(sim, net)
    lay = sim.msm.moment_arm_layout
    trainer = MuscleNetworkTrainer(net, lay.entry_muscle, lay.entry_dof, sim.msm.dof_count,
                                   MuscleTrainingConfig(lr=1e-3, batch_size=32, epochs=100, regularization=1e-4))
    gen = torch.Generator().manual_seed(4)
    for _ in range(24):  # varied poses and small PD targets
        wp.to_torch(ctl.target_q).copy_(0.05 * (2 * torch.rand(tuple(ctl.target_q.shape), generator=gen) - 1))
        sim.step(controller=ctl)
        trainer.add(wp.to_torch(ctl.network_input))
    x = trainer.buffer[:trainer.size]
    # The torque error by hand for one row: J^T A a - (tau_des - J^T P), DoF by DoF.
    a = net(x[:1]).detach()
    err = muscle_torque_error(x[:1], a, trainer.entry_muscle, trainer.entry_dof, 50)
    N = lay.entry_dof.shape[0]
    by_hand = np.zeros(50)
    for e in range(N):
        by_hand[lay.entry_dof[e] - 6] += float(x[0, e]) * float(a[0, lay.entry_muscle[e]])
    np.testing.assert_allclose(err[0].detach().numpy(), by_hand - x[0, N:].numpy(), rtol=1e-5, atol=1e-6)
    # Desired torques that muscles can produce: those of random activations a* in [0, 0.3]. (PD torques of a
    # falling body can exceed what the muscles can give, which would only measure saturation.)
    a_star = 0.3 * torch.rand((x.shape[0], spec.muscle_count), generator=gen)
    x[:, N:] = 0.0
    x[:, N:] = muscle_torque_error(x, a_star, trainer.entry_muscle, trainer.entry_dof, 50)
    before = float(trainer.loss(x)[1].detach())
    stats = trainer.train(torch.Generator().manual_seed(5))
    after = float(trainer.loss(x)[1].detach())
    assert after < 0.5 * before, (before, after, stats)


def test_reachable_bounds_are_attained_and_the_buffer_clips_to_them(spec):
    """Per DoF the bounds equal J^T A a / s for the activation pattern that attains them (brute force per
    DoF); rows enter the buffer with targets clipped to them, targets inside are kept as they are."""
    from gaitwarp.learn.muscle_training import (MuscleNetworkTrainer, MuscleTrainingConfig, muscle_torque_error,
                                                reachable_torque_bounds)

    sim = Simulator(build_model(spec, 2, device="cpu"))
    lay = sim.msm.moment_arm_layout
    net = MuscleCoordinationNetwork(network_input_size(lay), spec.muscle_count, hidden=(8,))
    ctl = MuscleNetworkController(sim, net)
    sim.step(controller=ctl)
    x = wp.to_torch(ctl.network_input).clone()
    N = lay.entry_dof.shape[0]
    entry_muscle, entry_dof = torch.as_tensor(lay.entry_muscle).long(), torch.as_tensor(lay.entry_dof).long()
    low, high = reachable_torque_bounds(x, entry_dof, 50)
    target_free = x.clone()
    target_free[:, N:] = 0.0
    for d in (6, 9, 10, 24):  # right hip, knee and ankle flexion, spine
        on_d = entry_dof == d
        for bound, sign in ((high, 1.0), (low, -1.0)):
            a = torch.zeros((2, spec.muscle_count))
            for row in range(2):
                pulling = entry_muscle[on_d & (sign * x[row, :N] > 0)]
                a[row, pulling] = 1.0
            torque = muscle_torque_error(target_free, a, entry_muscle, entry_dof, 50)[:, d - 6]
            torch.testing.assert_close(torque, bound[:, d - 6])
    assert (high[:, 10 - 6] > 0).all() and (low[:, 10 - 6] < 0).all()  # the ankle has muscles both ways
    trainer = MuscleNetworkTrainer(net, lay.entry_muscle, lay.entry_dof, spec.dof_count, MuscleTrainingConfig(capacity=4))
    rows = x.clone()
    rows[0, N:] = 10.0 * high[0]  # far beyond reach (where high > 0)
    rows[1, N:] = 0.5 * (low[1] + high[1])  # inside
    trainer.add(rows)
    stored = trainer.buffer[:2]
    positive = high[0] > 0
    torch.testing.assert_close(stored[0, N:][positive], high[0][positive])
    torch.testing.assert_close(stored[1, N:], rows[1, N:])
    torch.testing.assert_close(stored[:, :N], rows[:, :N])


def _real_rows(spec, agents: int, seed: int):
    """Network input rows of a real model in varied poses, with PD targets the muscles can and cannot meet."""
    sim = Simulator(build_model(spec, agents, device="cpu"))
    torch.manual_seed(seed)
    net = MuscleCoordinationNetwork(network_input_size(sim.msm.moment_arm_layout), spec.muscle_count, hidden=(32,))
    ctl = MuscleNetworkController(sim, net)
    gen = torch.Generator().manual_seed(seed)
    sim.torch("joint_q")[:, 7:] = 0.3 * (2 * torch.rand(sim.torch("joint_q")[:, 7:].shape, generator=gen) - 1)
    import newton

    newton.eval_fk(sim.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()
    sim.eval_jacobians()
    wp.to_torch(ctl.target_q).copy_(0.3 * (2 * torch.rand(tuple(ctl.target_q.shape), generator=gen) - 1))
    ctl.eval_network_input(sim)
    return sim, net, wp.to_torch(ctl.network_input).clone()


def test_activation_refinement_reaches_the_bounded_least_squares_optimum(spec):
    """FISTA on ||J^T A a - (tau_des - J^T P)||^2 over a in [0, 1]: 30 steps from the network's activations lower
    the torque error, and many steps meet the optimum's KKT conditions (the gradient >= 0 where a = 0, <= 0 where
    a = 1, 0 between), checked with the gradient rebuilt from a dense J^T A."""
    from gaitwarp.learn.muscle_training import muscle_torque_error
    from gaitwarp.sim.muscle_control import ActivationRefinement

    sim, net, x = _real_rows(spec, 3, seed=6)
    lay = sim.msm.moment_arm_layout
    muscle, dof = torch.as_tensor(lay.entry_muscle).long(), torch.as_tensor(lay.entry_dof).long()
    start = net(x).detach()

    def error(a):
        return float(muscle_torque_error(x, a, muscle, dof, 50).pow(2).sum())

    refined = {}
    for steps in (30, 3000):
        a = start.clone()
        ActivationRefinement(lay, 3, steps, torch.device("cpu"))(x, a)
        refined[steps] = a
    assert error(refined[30]) < 0.5 * error(start)
    assert error(refined[3000]) <= error(refined[30])
    a = refined[3000]
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    entries = muscle.shape[0]
    dense = torch.zeros(3, 50, spec.muscle_count)
    for e in range(entries):
        dense[:, dof[e] - 6, muscle[e]] += x[:, e]
    gradient = torch.einsum("adm,ad->am", dense, torch.einsum("adm,am->ad", dense, a) - x[:, entries:])
    scale = float(gradient.abs().max())
    tol = 1e-3 * scale
    assert scale > 0.0
    assert float(gradient[a <= 0.0].min()) >= -tol  # at the lower bound the loss would rise going up
    assert float(gradient[a >= 1.0].max()) <= tol
    inside = (a > 1e-4) & (a < 1.0 - 1e-4)
    assert int(inside.sum()) > 0 and float(gradient[inside].abs().max()) <= 20 * tol


@pytest.mark.parametrize("weighted", [False, True])
def test_activation_refinement_follows_dense_fista_step_by_step(spec, weighted):
    """The kernels' iterates against FISTA written densely in float64 with numpy on W J^T A and W t (J^T A rebuilt
    entry by entry, W the per-DoF weights or the identity, the step 1 / (largest row sum x largest column sum of
    |W J^T A|)): equal after 1, 5 and 30 steps; more rows than it was made for, an entry on the root's DoFs, or
    weights of the wrong length or not > 0, are named."""
    import dataclasses

    from gaitwarp.sim.muscle_control import ActivationRefinement

    sim, net, x = _real_rows(spec, 3, seed=9)
    lay = sim.msm.moment_arm_layout
    start = net(x).detach()
    entries = lay.entry_muscle.shape[0]
    xd = x.double().numpy()
    weight = np.random.default_rng(2).uniform(0.3, 4.0, 50) if weighted else None
    w = np.ones(50) if weight is None else weight
    dense = np.zeros((3, 50, spec.muscle_count))
    for e in range(entries):
        dense[:, lay.entry_dof[e] - 6, lay.entry_muscle[e]] += xd[:, e]
    dense *= w[None, :, None]
    target = xd[:, entries:] * w
    step = 1.0 / (np.abs(dense).sum(2).max(1) * np.abs(dense).sum(1).max(1))
    for steps in (1, 5, 30):
        a = start.clone()
        ActivationRefinement(lay, 3, steps, torch.device("cpu"), dof_weight=weight)(x, a)
        ref = start.double().numpy()
        y, t = ref.copy(), 1.0
        for _ in range(steps):
            gradient = np.einsum("adm,ad->am", dense, np.einsum("adm,am->ad", dense, y) - target)
            new = np.clip(y - step[:, None] * gradient, 0.0, 1.0)
            t_next = (1.0 + np.sqrt(1.0 + 4.0 * t * t)) / 2.0
            y, ref, t = new + (t - 1.0) / t_next * (new - ref), new, t_next
        assert np.abs(a.double().numpy() - ref).max() < 1e-4, steps
        assert np.abs(a.double().numpy() - start.double().numpy()).max() > 1e-3  # it moved
    with pytest.raises(ValueError, match="3 rows of network input, made for at most 2"):
        ActivationRefinement(lay, 2, 1, torch.device("cpu"))(x, start.clone())
    rooted = dataclasses.replace(lay, entry_dof=np.where(np.arange(entries) == 0, 3, lay.entry_dof).astype(np.int32))
    with pytest.raises(ValueError, match="free root"):
        ActivationRefinement(rooted, 3, 1, torch.device("cpu"))
    with pytest.raises(ValueError, match=r"dof_weight of shape \(49,\), expected \(50,\)"):
        ActivationRefinement(lay, 3, 1, torch.device("cpu"), dof_weight=np.ones(49))
    with pytest.raises(ValueError, match="dof_weight must be finite and > 0, got min 0.0"):
        ActivationRefinement(lay, 3, 1, torch.device("cpu"), dof_weight=np.r_[0.0, np.ones(49)])


def test_controller_refinement_realises_more_of_the_desired_torque(spec):
    """With refinement steps the controller's excitations give a torque closer to tau_des than the network's
    own, from the same state and PD targets."""
    from gaitwarp.learn.muscle_training import muscle_torque_error

    sim, net, _ = _real_rows(spec, 2, seed=7)
    lay = sim.msm.moment_arm_layout
    muscle, dof = torch.as_tensor(lay.entry_muscle).long(), torch.as_tensor(lay.entry_dof).long()
    target = 0.3 * (2 * torch.rand((2, sim.msm.dof_count - 6), generator=torch.Generator().manual_seed(8)) - 1)
    errors = {}
    for steps in (0, 30):
        ctl = MuscleNetworkController(sim, net, refinement_steps=steps)
        wp.to_torch(ctl.target_q).copy_(target)
        ctl(sim)
        x = wp.to_torch(ctl.network_input)
        errors[steps] = float(muscle_torque_error(x, sim.torch("muscle_excitation"), muscle, dof, 50).pow(2).mean())
    assert errors[30] < 0.5 * errors[0], errors
