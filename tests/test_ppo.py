"""PPO pieces against hand-computed targets, an end-to-end toy task, and bit-exact checkpoint resume (CPU)."""

import copy
import csv
import dataclasses
import math
import os
import random

import numpy as np
import pytest
import torch
from torch import nn

from gaitwarp.learn.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, save_checkpoint
from gaitwarp.learn.ppo import (
    PPO,
    ActorCritic,
    ActorCriticConfig,
    DeadNetworkError,
    EmpiricalNormalization,
    PPOConfig,
    RolloutStorage,
    SignedPermutation,
    Trainer,
    TrainerConfig,
    VecEnv,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    live_unit_shares,
    recycle_dead_units,
)

from .conftest import load_script

_TOLERANCE = 1e-6


class PointEnv(VecEnv):
    """1-D points that must reach a target: obs (x, target), action = velocity, reward -|x - target|.

    x and target start uniform in [-1, 1]; x += 0.2 * clip(a, -1, 1). An episode terminates when |x| > 1.5
    and times out after ``episode_length`` steps. All randomness comes from a torch Generator, saved in
    :meth:`state_dict` with the positions and step counters so a restored env continues identically.
    Standing still earns -E|U - V| = -2/3 per step (U, V ~ U(-1, 1)).
    """

    def __init__(self, num_envs=64, *, episode_length=20, seed=0):
        self.num_envs, self.num_obs, self.num_actions, self.device = num_envs, 2, 1, torch.device("cpu")
        self.episode_length = episode_length
        self.generator = torch.Generator().manual_seed(seed)
        self.x = torch.zeros(num_envs)
        self.target = torch.zeros(num_envs)
        self.t = torch.zeros(num_envs, dtype=torch.long)

    def _uniform(self):
        return torch.rand(self.num_envs, generator=self.generator) * 2.0 - 1.0

    def _obs(self):
        return torch.stack([self.x, self.target], -1)

    def reset(self):
        self.x, self.target = self._uniform(), self._uniform()
        self.t.zero_()
        return self._obs()

    def step(self, actions):
        self.x = self.x + 0.2 * actions[:, 0].clamp(-1.0, 1.0)
        self.t += 1
        distance = (self.x - self.target).abs()
        terminated = self.x.abs() > 1.5
        time_outs = (self.t >= self.episode_length) & ~terminated
        dones = terminated | time_outs
        new_x, new_target = self._uniform(), self._uniform()
        self.x = torch.where(dones, new_x, self.x)
        self.target = torch.where(dones, new_target, self.target)
        self.t = torch.where(dones, 0, self.t)
        return self._obs(), -distance, dones, {"time_outs": time_outs, "episode": {"distance": distance}}

    def state_dict(self):
        return {"generator": self.generator.get_state(), "x": self.x.clone(), "target": self.target.clone(),
                "t": self.t.clone()}

    def load_state_dict(self, state):
        self.generator.set_state(state["generator"])
        self.x, self.target, self.t = state["x"].clone(), state["target"].clone(), state["t"].clone()


# Small nets and a high learning rate: the toy task learns in ~1 s of CPU.
TOY_CONFIG = {
    "steps_per_env": 16,
    "policy": {"actor_hidden": [32, 32], "critic_hidden": [32, 32], "init_log_std": -0.5},
    "algorithm": {"learning_rate": 1e-3, "num_epochs": 4, "num_minibatches": 4, "lam": 0.95},
}


@pytest.fixture(autouse=True)
def _few_threads():
    """Fix the intra-op thread count so timings and float reductions do not depend on the host."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


# ----------------------------------------------------------------------------------------------------------
# GAE
# ----------------------------------------------------------------------------------------------------------


def test_gae_hand_worked_with_termination_and_time_out():
    # 3 steps, 2 envs, gamma = lambda = 0.5 (gamma * lambda = 0.25).
    #   env 0: terminates after step 1.  env 1: times out after step 0.
    #   rewards  r[t]  = [[1, 1], [2, 0], [0, 1]]
    #   values   V[t]  = [[1, 2], [2, 4], [4, 2]],   V(s_3) = last_values = [2, 4]
    rewards = torch.tensor([[1.0, 1.0], [2.0, 0.0], [0.0, 1.0]])
    values = torch.tensor([[1.0, 2.0], [2.0, 4.0], [4.0, 2.0]])
    dones = torch.tensor([[False, True], [True, False], [False, False]])
    time_outs = torch.tensor([[False, True], [False, False], [False, False]])
    last_values = torch.tensor([2.0, 4.0])
    st = RolloutStorage(3, 2, 1, 1, "cpu")
    for t in range(3):
        st.add(observations=torch.zeros(2, 1), actions=torch.zeros(2, 1), rewards=rewards[t], dones=dones[t],
               time_outs=time_outs[t], values=values[t], log_probs=torch.zeros(2), means=torch.zeros(2, 1),
               stds=torch.ones(2, 1))
    st.compute_returns(last_values, gamma=0.5, lam=0.5)
    # env 0:
    #   t=2: delta = 0 + 0.5 * V(s_3)=2 - 4 = -3;          A = -3
    #   t=1: done (terminated): delta = 2 + 0 - 2 = 0;     A = 0        (recursion cut)
    #   t=0: delta = 1 + 0.5 * 2 - 1 = 1;                  A = 1 + 0.25 * 0 = 1
    #   returns = A + V = [2, 2, 1]
    # env 1:
    #   t=2: delta = 1 + 0.5 * 4 - 2 = 1;                  A = 1
    #   t=1: delta = 0 + 0.5 * 2 - 4 = -3;                 A = -3 + 0.25 * 1 = -2.75
    #   t=0: time-out: r = 1 + 0.5 * V(s_0)=2 = 2; done: delta = 2 - 2 = 0;  A = 0
    #   returns = [2, 1.25, 3]
    expected_adv = torch.tensor([[1.0, 0.0], [0.0, -2.75], [-3.0, 1.0]])
    expected_ret = torch.tensor([[2.0, 2.0], [2.0, 1.25], [1.0, 3.0]])
    torch.testing.assert_close(st.advantages, expected_adv, atol=_TOLERANCE, rtol=0)
    torch.testing.assert_close(st.returns, expected_ret, atol=_TOLERANCE, rtol=0)
    # The bootstrap is not written into the stored rewards: a second call gives the same numbers
    st.compute_returns(last_values, gamma=0.5, lam=0.5)
    torch.testing.assert_close(st.advantages, expected_adv, atol=_TOLERANCE, rtol=0)
    torch.testing.assert_close(st.rewards, rewards)


def test_minibatches_cover_every_sample_once_per_epoch():
    st = RolloutStorage(4, 3, 1, 1, "cpu")
    for t in range(4):
        ids = torch.arange(3, dtype=torch.float32) + 3 * t  # sample id in the observation
        st.add(observations=ids[:, None], actions=torch.zeros(3, 1), rewards=torch.zeros(3),
               dones=torch.zeros(3, dtype=torch.bool), time_outs=torch.zeros(3, dtype=torch.bool),
               values=ids, log_probs=torch.zeros(3), means=torch.zeros(3, 1), stds=torch.ones(3, 1))
    batches = list(st.minibatches(num_minibatches=3, num_epochs=2))
    assert len(batches) == 6 and all(b.observations.shape == (4, 1) for b in batches)
    for epoch in range(2):
        seen = torch.cat([b.observations[:, 0] for b in batches[3 * epoch : 3 * epoch + 3]])
        assert sorted(seen.tolist()) == list(range(12))
    # Fields stay aligned through the shuffle
    for b in batches:
        torch.testing.assert_close(b.observations[:, 0], b.values)
    with pytest.raises(ValueError, match="num_minibatches"):
        next(st.minibatches(num_minibatches=13, num_epochs=1))


# ----------------------------------------------------------------------------------------------------------
# Losses and the Gaussian
# ----------------------------------------------------------------------------------------------------------


def test_clipped_surrogate_hand_computed():
    # clip = 0.2: ratios are clamped to [0.8, 1.2]; loss per sample = max(-A r, -A clip(r)).
    #   r=0.5, A= 1: max(-0.5, -0.8) = -0.5   (ratio fell: the unclipped, worse objective is kept)
    #   r=1.0, A=-1: max( 1.0,  1.0) =  1.0
    #   r=1.5, A= 2: max(-3.0, -2.4) = -2.4   (gain capped at 1.2 A)
    #   r=1.1, A=-2: max( 2.2,  2.2) =  2.2   (inside the clip range)
    #   r=0.7, A=-1: max( 0.7,  0.8) =  0.8   (lowering a bad action's probability capped at 0.8)
    #   mean = (-0.5 + 1.0 - 2.4 + 2.2 + 0.8) / 5 = 0.22
    ratio = torch.tensor([0.5, 1.0, 1.5, 1.1, 0.7])
    advantages = torch.tensor([1.0, -1.0, 2.0, -2.0, -1.0])
    old_log_probs = torch.tensor([-1.0, 0.3, -2.0, 0.0, 5.0])
    loss = PPO.surrogate_loss(old_log_probs + ratio.log(), old_log_probs, advantages, clip=0.2)
    assert loss.item() == pytest.approx(0.22, abs=_TOLERANCE)


def test_clipped_value_loss_hand_computed():
    # clip = 0.2: V_clipped = V_old + clip(V - V_old, -0.2, 0.2); loss = max((V - R)^2, (V_clipped - R)^2)
    #   V=1.5, V_old=1, R=2: V_clipped=1.2: max(0.25, 0.64) = 0.64
    #   V=0.9, V_old=1, R=0: V_clipped=0.9: max(0.81, 0.81) = 0.81
    #   V=0.0, V_old=1, R=0: V_clipped=0.8: max(0.00, 0.64) = 0.64
    #   mean = (0.64 + 0.81 + 0.64) / 3 = 0.69666...;  unclipped: (0.25 + 0.81 + 0) / 3 = 0.35333...
    values, old, returns = torch.tensor([1.5, 0.9, 0.0]), torch.ones(3), torch.tensor([2.0, 0.0, 0.0])
    assert PPO.value_loss(values, old, returns, 0.2).item() == pytest.approx(2.09 / 3, abs=_TOLERANCE)
    assert PPO.value_loss(values, old, returns, None).item() == pytest.approx(1.06 / 3, abs=_TOLERANCE)


def test_gaussian_matches_torch_distributions_and_closed_form():
    gen = torch.Generator().manual_seed(0)
    mean = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    std = torch.rand(5, 3, generator=gen, dtype=torch.float64) + 0.1
    actions = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    dist = torch.distributions.Normal(mean, std)
    torch.testing.assert_close(gaussian_log_prob(mean, std, actions), dist.log_prob(actions).sum(-1))
    # H = sum_i (1/2) log(2 pi e sigma_i^2)
    torch.testing.assert_close(gaussian_entropy(std), (0.5 * torch.log(2 * math.pi * math.e * std**2)).sum(-1))
    torch.testing.assert_close(gaussian_entropy(std), dist.entropy().sum(-1))
    mean2, std2 = mean + 0.3, std * 1.5
    kl = torch.distributions.kl_divergence(dist, torch.distributions.Normal(mean2, std2)).sum(-1)
    torch.testing.assert_close(gaussian_kl(mean, std, mean2, std2), kl)
    # 1-D closed form at a point: a = mu + sigma -> log p = -1/2 - log sigma - log(2 pi) / 2
    lp = gaussian_log_prob(torch.tensor([[0.0]]), torch.tensor([[2.0]]), torch.tensor([[2.0]]))
    assert lp.item() == pytest.approx(-0.5 - math.log(2.0) - 0.5 * math.log(2 * math.pi), abs=_TOLERANCE)


def test_actor_critic_act_evaluate_inference():
    torch.manual_seed(0)
    cfg = ActorCriticConfig(actor_hidden=(8, 8), critic_hidden=(8,), init_log_std=-1.0)
    ac = ActorCritic(4, 3, cfg)
    assert [m.out_features for m in ac.actor if isinstance(m, nn.Linear)] == [8, 8, 3]
    assert [m.out_features for m in ac.critic if isinstance(m, nn.Linear)] == [8, 1]
    torch.testing.assert_close(ac.std, torch.full((3,), math.exp(-1.0)))
    assert ac.actor[-1].bias.abs().max() == 0 and ac.actor[-1].weight.abs().max() < 0.01  # 0.01 x default init
    obs = torch.randn(6, 4)
    actions, log_prob, value, mean = ac.act(obs)
    assert actions.shape == (6, 3) and log_prob.shape == (6,) and value.shape == (6,) and mean.shape == (6, 3)
    lp, ent, v = ac.evaluate(obs, actions)
    torch.testing.assert_close(lp, log_prob)
    torch.testing.assert_close(v, value)
    torch.testing.assert_close(ent, gaussian_entropy(ac.std.expand(6, 3)))
    torch.testing.assert_close(ac.act_inference(obs), mean)
    torch.testing.assert_close(ac.inference_module()(obs), mean)
    with pytest.raises(ValueError, match="activation"):
        ActorCritic(4, 3, ActorCriticConfig(activation="swish"))


# ----------------------------------------------------------------------------------------------------------
# Observation normalizer
# ----------------------------------------------------------------------------------------------------------


def test_normalizer_matches_numpy_over_all_data_seen():
    rng = np.random.default_rng(0)
    batches = [rng.normal(loc=[3.0, -1.0], scale=[2.0, 0.1], size=(n, 2)) for n in (1, 7, 50, 13)]
    norm = EmpiricalNormalization(2)
    for b in batches:
        norm.update(torch.tensor(b, dtype=torch.float32))
    data = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), atol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-5)  # population variance, ddof=0
    assert norm.count.item() == len(data)
    x = torch.tensor(data[:3], dtype=torch.float32)
    torch.testing.assert_close(norm(x), (x - norm.mean) / (norm.var.sqrt() + 1e-2))


def test_normalizer_only_changes_on_update_and_is_saved():
    ac = ActorCritic(2, 1, ActorCriticConfig(actor_hidden=(4,), critic_hidden=(4,)))
    ac.update_normalization(torch.tensor([[1.0, 2.0], [3.0, 6.0]]))
    before = {k: v.clone() for k, v in ac.state_dict().items() if k.startswith("obs_normalizer")}
    assert set(before) == {"obs_normalizer.mean", "obs_normalizer.var", "obs_normalizer.count"}
    torch.testing.assert_close(before["obs_normalizer.mean"], torch.tensor([2.0, 4.0]))
    torch.testing.assert_close(before["obs_normalizer.var"], torch.tensor([1.0, 4.0]))
    obs = torch.randn(5, 2) * 10
    ac.act(obs), ac.evaluate(obs, torch.zeros(5, 1)), ac.act_inference(obs), ac.value(obs)
    for k, v in before.items():
        torch.testing.assert_close(ac.state_dict()[k], v)


# ----------------------------------------------------------------------------------------------------------
# PPO update
# ----------------------------------------------------------------------------------------------------------


def test_update_sees_rollout_normalization_and_adaptive_lr():
    cfg = TrainerConfig.from_dict({**TOY_CONFIG, "algorithm": {"learning_rate": 1e-3, "num_epochs": 5,
                                                              "desired_kl": 1e-12, "learning_rate_min": 1e-6}})
    tr = Trainer(PointEnv(), cfg, seed=0)
    tr.collect()
    tr.update()  # first iteration: the normalizer goes from identity to the rollout statistics
    tr.collect()
    # The update re-evaluates the rollout with the same normalizer the rollout used: ratio 1 at the start
    st = tr.storage
    lp, _, v = tr.actor_critic.evaluate(st.observations, st.actions)
    torch.testing.assert_close(lp, st.log_probs, atol=1e-5, rtol=0)
    torch.testing.assert_close(v, st.values, atol=1e-5, rtol=0)
    # Adaptive schedule, KL always above 2 x desired_kl: lr / 1.5 per minibatch down to the floor
    # (1e-3 -> 1e-6 takes 17 of the 20 minibatches)
    losses = tr.ppo.update(st)
    assert losses["learning_rate"] == tr.ppo.learning_rate == 1e-6
    assert tr.ppo.optimizer.param_groups[0]["lr"] == 1e-6
    # KL always below desired_kl / 2: lr x 1.5 up to the ceiling (1e-3 -> 1e-2 takes 6 minibatches)
    tr.ppo.cfg.desired_kl, tr.ppo.cfg.learning_rate_max, tr.ppo.learning_rate = 1e3, 1e-2, 1e-3
    assert tr.ppo.update(st)["learning_rate"] == 1e-2
    st.clear()
    with pytest.raises(RuntimeError, match="compute_returns"):
        tr.ppo.update(st)
    with pytest.raises(ValueError, match="advantage_normalization"):
        PPO(tr.actor_critic, PPOConfig(advantage_normalization="per_env"))


class MirroredPointEnv(PointEnv):
    """PointEnv is its own mirror image through 0: (x, target) -> (-x, -target), action -> -action."""

    def mirror_maps(self):
        return (SignedPermutation(torch.tensor([0, 1]), torch.tensor([-1.0, -1.0])),
                SignedPermutation(torch.tensor([0]), torch.tensor([-1.0])))


def test_mirror_loss_hand_computed_and_makes_the_policy_symmetric():
    def asymmetry(trainer):  # RMS of mu(o) + mu(-o) over the last rollout's observations: 0 for a mirroring policy
        obs = trainer.storage.observations.flatten(0, 1)
        with torch.no_grad():
            mean = trainer.actor_critic.act_inference
            return (mean(obs) + mean(-obs)).pow(2).mean().sqrt()

    config = {**TOY_CONFIG, "algorithm": {**TOY_CONFIG["algorithm"], "mirror_loss_coef": 1.0}}
    with pytest.raises(NotImplementedError, match="mirror_maps"):
        Trainer(PointEnv(), config)
    mirrored = Trainer(MirroredPointEnv(seed=0), config, seed=0)
    ac = mirrored.actor_critic
    obs = torch.rand(256, 2) * 2.0 - 1.0
    # An off-centre normalizer: the mirror must act on raw observations, before the normalization.
    normalizer = EmpiricalNormalization(2)
    normalizer.update(torch.tensor([[0.5, -0.3], [1.5, 0.9], [0.1, 0.4]]))
    snapshot = copy.deepcopy(ac.obs_normalizer.state_dict())
    ac.obs_normalizer.load_state_dict(normalizer.state_dict())
    mean = ac.act_inference(obs)
    expected = (mean - (-ac.act_inference(-obs))).square().mean()
    loss = mirrored.ppo.mirror_loss(obs, mean)
    torch.testing.assert_close(loss, expected, atol=_TOLERANCE, rtol=0)
    # The same gradient as the hand-written loss, whose mirrored branch is live too (Yu et al. 2018).
    params = list(ac.actor.parameters())
    for got, want in zip(torch.autograd.grad(loss, params, retain_graph=True), torch.autograd.grad(expected, params)):
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    ac.obs_normalizer.load_state_dict(snapshot)
    # The same seed without the loss: equal initial policies, trained ones that differ in symmetry.
    plain = Trainer(MirroredPointEnv(seed=0), TOY_CONFIG, seed=0)
    logs = {name: t.learn(20, progress=False) for name, t in (("plain", plain), ("mirrored", mirrored))}
    assert "loss/mirror" in logs["mirrored"][-1] and "loss/mirror" not in logs["plain"][-1]
    # Asymmetry after 20 iterations of seed 0 in this order: 0.14 without the loss, 0.03 with it (the bounds
    # are fitted to seed 0; seeds 1-4 give ratios of 0.1-0.5 here, since plain training is sometimes symmetric).
    assert asymmetry(mirrored) < 0.5 * asymmetry(plain), (asymmetry(mirrored), asymmetry(plain))
    assert logs["mirrored"][-1]["mean_reward"] > -0.3  # and it still learns the task (-0.14; standing still: -2/3)
    with pytest.raises(ValueError, match="mirror_loss_coef"):
        PPO(ac, PPOConfig(mirror_loss_coef=-1.0))


def test_explained_variance_hand_computed_and_logged():
    tr = Trainer(PointEnv(seed=2), TOY_CONFIG, seed=2)
    tr.collect()
    st = tr.storage
    returns = st.returns.clone()
    r = returns.flatten().double()
    v = st.values.flatten().double()
    expected = 1.0 - ((r - v) - (r - v).mean()).pow(2).sum() / (r - r.mean()).pow(2).sum()
    torch.testing.assert_close(PPO.explained_variance(st).double(), expected, atol=1e-5, rtol=0)
    st.values.copy_(returns)  # a critic that predicts the returns: 1
    assert abs(float(PPO.explained_variance(st)) - 1.0) < 1e-6
    st.values.fill_(0.37)  # one no better than a constant: 0
    assert abs(float(PPO.explained_variance(st))) < 1e-5
    log = tr.learn(1, progress=False)[0]
    assert -5.0 < log["value/explained_variance"] <= 1.0


def test_ppo_improves_point_env():
    # Standing still earns -2/3 per step; the initial policy (mean ~0, std 0.6) about that. After 40
    # iterations (40 x 64 x 16 = 41k steps, ~1.5 s) seeds 0-2 reach about -0.15 (DESIGN: gaitnet PPO
    # settings, but small nets and lr 1e-3 for the toy). Require better than -0.3, and a gain of 0.3.
    tr = Trainer(PointEnv(seed=1), TOY_CONFIG, seed=1)
    logs = tr.learn(40, progress=False)
    first = logs[0]["mean_reward"]
    last = np.mean([log["mean_reward"] for log in logs[-5:]])
    assert first < -0.55, first
    assert last > -0.3 and last - first > 0.3, (first, last)
    assert logs[-1]["iteration"] == 40 and logs[-1]["env_steps"] == 40 * 64 * 16
    assert logs[-1]["episode_length"] <= 20 and logs[-1]["episodes"] > 0
    assert "episode/distance" in logs[-1]


def test_live_unit_shares_are_the_relu_units_that_pass_a_gradient():
    first = nn.Linear(2, 4)
    second = nn.Linear(4, 2)
    with torch.no_grad():
        # On the inputs below: units 0 and 1 of the first layer are positive on some row, 2 and 3 on none;
        # unit 0 of the second layer on both rows, unit 1 on none.
        first.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, 0.0]]))
        first.bias.copy_(torch.tensor([0.0, 0.0, 0.0, -1.0]))
        second.weight.copy_(torch.tensor([[1.0, 1.0, 0.0, 0.0], [-1.0, -1.0, 0.0, 0.0]]))
        second.bias.zero_()
    x = torch.tensor([[1.0, 1.0], [2.0, 0.0]])
    mlp = nn.Sequential(first, nn.ReLU(), second, nn.ReLU(), nn.Linear(2, 1))
    torch.testing.assert_close(live_unit_shares(mlp, x), torch.tensor([0.5, 0.5]))
    # Against autograd: a unit counted dead gets no gradient into its weights from any row.
    mlp(x).sum().backward()
    assert (first.weight.grad[2:] == 0).all() and (second.weight.grad[1] == 0).all()
    assert (first.weight.grad[:2] != 0).any() and (second.weight.grad[0] != 0).any()
    # A whole layer dead: the output is the same for every input and nothing below it learns.
    with torch.no_grad():
        second.bias.fill_(-100.0)
    first.weight.grad = None
    out = mlp(torch.randn(64, 2))
    out.sum().backward()
    torch.testing.assert_close(live_unit_shares(mlp, x), torch.tensor([0.5, 0.0]))
    assert torch.allclose(out, out[0]) and (first.weight.grad == 0).all()
    # Activations without a flat side never die.
    smooth = nn.Sequential(first, nn.ELU(), second, nn.Tanh(), nn.Linear(2, 1))
    torch.testing.assert_close(live_unit_shares(smooth, x), torch.ones(2))


def test_recycled_units_leave_the_output_unchanged_and_learn_again():
    torch.manual_seed(0)
    ac = ActorCritic(6, 2, ActorCriticConfig(actor_hidden=(16, 16), critic_hidden=(16, 16)))
    obs = torch.randn(256, 6)
    optimizer = torch.optim.Adam(ac.parameters(), lr=1e-3)
    ac.act_inference(obs).square().sum().backward()
    optimizer.step()
    with torch.no_grad():
        ac.actor[2].bias[:12] = -1e3  # 12 of the second layer's 16 units dead on every input
        ac.critic[0].bias[:] = -1e3  # the value's whole first layer: its output a constant
    before_mean, before_value = ac.act_inference(obs), ac.value(obs)
    untouched = optimizer.state[ac.actor[2].weight]["exp_avg"][12:].clone()
    recycled = ac.recycle_dead_units(obs, optimizer)
    assert recycled["actor"][1] == 12 and recycled["critic"][0] == 16
    torch.testing.assert_close(ac.act_inference(obs), before_mean, rtol=0, atol=1e-6)
    torch.testing.assert_close(ac.value(obs), before_value, rtol=0, atol=1e-6)
    actor_live, critic_live = ac.live_units(obs)
    assert actor_live[1] >= 0.9 and critic_live[0] >= 0.9
    # Their moments start afresh (the others keep theirs), and gradients reach them again: first their outgoing
    # weights (their incoming ones follow once those are no longer 0).
    state = optimizer.state[ac.actor[2].weight]
    assert (state["exp_avg"][:12] == 0).all() and (state["exp_avg_sq"][:12] == 0).all()
    torch.testing.assert_close(state["exp_avg"][12:], untouched)
    optimizer.zero_grad()
    (ac.act_inference(obs).square().sum() + ac.value(obs).square().sum()).backward()
    assert (ac.actor[4].weight.grad[:, :12] != 0).any() and (ac.critic[2].weight.grad != 0).any()
    # A network without dead units is left as it is.
    assert recycle_dead_units(ac.actor, ac.obs_normalizer(obs)) == [0, 0]


def test_training_recycles_a_dead_policy_instead_of_stopping(tmp_path):
    config = {**TOY_CONFIG, "recycle_dead_units_every": 1}
    trainer = Trainer(PointEnv(), config)
    trainer.learn(1, progress=False)
    with torch.no_grad():
        trainer.actor_critic.actor[-3].bias.fill_(-1e3)
    logs = trainer.learn(2, progress=False)
    assert logs[0]["actor/live_units"] == 0.0 and logs[0]["actor/recycled_units"] == 32
    assert logs[1]["actor/live_units"] > 0.5 and logs[1]["actor/recycled_units"] < 32


def test_training_stops_at_a_dead_policy_before_its_checkpoint(tmp_path):
    trainer = Trainer(PointEnv(), TOY_CONFIG)
    log_path, ckpt = tmp_path / "log.csv", tmp_path / "model_{iteration:04d}.pt"
    (log,) = trainer.learn(1, log_path=log_path, checkpoint_path=ckpt, checkpoint_every=1, progress=False)
    assert 0.0 < log["actor/live_units"] <= 1.0 and 0.0 < log["critic/live_units"] <= 1.0
    # Every unit of the policy's last hidden layer below zero on every state: the kind of state a too large
    # step leaves. The next iteration is logged, then training stops without writing its checkpoint.
    with torch.no_grad():
        trainer.actor_critic.actor[-3].bias.fill_(-1e3)
    with pytest.raises(DeadNetworkError, match="iteration 2: .* the actor MLP has no live unit"):
        trainer.learn(3, log_path=log_path, checkpoint_path=ckpt, checkpoint_every=1, progress=False)
    with log_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2] and float(rows[1]["actor/live_units"]) == 0.0
    assert sorted(p.name for p in tmp_path.glob("model_*.pt")) == ["model_0001.pt"]


# ----------------------------------------------------------------------------------------------------------
# Checkpoints, logging, config
# ----------------------------------------------------------------------------------------------------------


class MuscleNetStub:
    """Stands in for the gait trainer's muscle network: trained in a callback with numbers from every global RNG."""

    def __init__(self):
        self.net = nn.Linear(2, 2)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=1e-2)

    def __call__(self, trainer, log):
        x = torch.randn(8, 2)
        loss = (self.net(x) - x * (np.random.rand() + random.random())).square().mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        log["muscle_loss"] = loss.item()


def _make_trainer(seed):
    env = PointEnv(seed=seed)
    stub = MuscleNetStub()
    trainer = Trainer(env, TOY_CONFIG, seed=seed, callbacks=[stub],
                      extra_state={"env": env, "muscle_net": stub.net, "muscle_opt": stub.opt})
    return trainer, stub


def test_resume_gives_identical_next_actions_and_updates(tmp_path):
    path = tmp_path / "ckpt.pt"
    a, stub_a = _make_trainer(seed=0)
    a.learn(2, progress=False, checkpoint_path=path)
    assert path.is_file()
    log_a = a.learn(1, progress=False)[0]
    actions_a = a.storage.actions.clone()

    b, stub_b = _make_trainer(seed=123)  # different seed and initialization: everything must come from the file
    b.load(path)
    assert b.iteration == 2 and b.env_steps == 2 * 64 * 16
    log_b = b.learn(1, progress=False)[0]
    assert torch.equal(actions_a, b.storage.actions)
    assert torch.equal(a.storage.observations, b.storage.observations)
    for (k, va), (_, vb) in zip(a.actor_critic.state_dict().items(), b.actor_critic.state_dict().items()):
        assert torch.equal(va, vb), k
    for pa, pb in zip(stub_a.net.parameters(), stub_b.net.parameters()):
        assert torch.equal(pa, pb)
    timing = {"time_s", "fps", "collect_s", "update_s"}
    assert {k: v for k, v in log_a.items() if k not in timing} == {k: v for k, v in log_b.items() if k not in timing}
    # Extra-state names must match unless strict=False
    c = Trainer(PointEnv(), TOY_CONFIG)
    with pytest.raises(ValueError, match="extra state"):
        c.load(path)
    c.load(path, strict=False, reset_env=True)
    assert c.iteration == 2


def test_corrupt_or_missing_checkpoint_names_the_file(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(bad)
    good = save_checkpoint(tmp_path / "good.pt", {"w": torch.arange(1000.0)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    trainer = Trainer(PointEnv(), TOY_CONFIG)
    with pytest.raises(CheckpointError, match="bad.pt"):
        trainer.load(bad)


def test_atomic_writer_leaves_no_temp_file(tmp_path):
    path = save_checkpoint(tmp_path / "sub" / "c.pt", {"a": torch.ones(3), "n": 5})
    assert sorted(p.name for p in path.parent.iterdir()) == ["c.pt"]
    # Readable as a file written by open() would be (the temporary file starts 0600).
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert load_checkpoint(path)["n"] == 5
    # A payload that cannot be pickled: the error propagates, the old file survives, no temp file is left
    with pytest.raises(Exception):
        save_checkpoint(path, {"a": torch.zeros(3), "f": lambda: 0})
    assert sorted(p.name for p in path.parent.iterdir()) == ["c.pt"]
    torch.testing.assert_close(load_checkpoint(path)["a"], torch.ones(3))


def test_latest_checkpoint_picks_highest_iteration(tmp_path):
    assert latest_checkpoint(tmp_path / "none") is None
    for it in (5, 120, 40):
        save_checkpoint(tmp_path / f"model_{it:06d}.pt", {"it": it})
    (tmp_path / ".model_000999.pt.abc.tmp").write_bytes(b"")
    assert latest_checkpoint(tmp_path).name == "model_000120.pt"


def test_time_budget_csv_log_and_callbacks(tmp_path):
    seen = []
    trainer = Trainer(PointEnv(), TOY_CONFIG, callbacks=[lambda tr, log: seen.append(tr.iteration)])
    log_path, ckpt = tmp_path / "log.csv", tmp_path / "model_{iteration:04d}.pt"
    # A zero budget: finish the first iteration, stop, checkpoint
    logs = trainer.learn(100, time_budget_s=0.0, log_path=log_path, checkpoint_path=ckpt)
    assert len(logs) == 1 and seen == [1]
    assert (tmp_path / "model_0001.pt").is_file()
    # Resuming appends; periodic checkpoints by the global iteration
    trainer.learn(3, log_path=log_path, checkpoint_path=ckpt, checkpoint_every=2, progress=True)
    assert sorted(p.name for p in tmp_path.glob("model_*.pt")) == ["model_0001.pt", "model_0002.pt", "model_0004.pt"]
    with log_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
    assert [int(r["env_steps"]) for r in rows] == [1024, 2048, 3072, 4096]
    for key in ("time_s", "fps", "mean_reward", "episode_return", "episode_length", "loss/surrogate", "loss/value",
                "loss/entropy", "kl", "clip_fraction", "learning_rate", "action_std", "episode/distance"):
        assert key in rows[0], key
    assert float(rows[0]["learning_rate"]) == 1e-3


def test_csv_logger_widens_header(tmp_path):
    from gaitwarp.learn.ppo import CsvLogger

    log = CsvLogger(tmp_path / "a.csv")
    log.write({"iteration": 1, "x": 0.5, "y": float("nan")})
    log.write({"iteration": 2, "x": 1.5, "z": 3})
    CsvLogger(tmp_path / "a.csv").write({"iteration": 3, "z": 4})
    assert (tmp_path / "a.csv").read_text().splitlines() == ["iteration,x,y,z", "1,0.5,,", "2,1.5,,3", "3,,,4"]


def test_config_nested_dict_round_trip():
    cfg = TrainerConfig.from_dict({"steps_per_env": 24, "policy": {"actor_hidden": [64, 64]},
                                   "algorithm": {"desired_kl": 0.01}})
    assert cfg.policy.actor_hidden == (64, 64) and cfg.policy.critic_hidden == (512, 512, 512)
    assert cfg.algorithm.desired_kl == 0.01 and cfg.algorithm.gamma == 0.99 and cfg.algorithm.lam == 0.99
    assert TrainerConfig.from_dict(cfg.to_dict()) == cfg
    defaults = PPOConfig()
    assert (defaults.clip, defaults.learning_rate, defaults.max_grad_norm) == (0.2, 1e-4, 0.5)
    with pytest.raises(ValueError, match="unknown algorithm option"):
        TrainerConfig.from_dict({"algorithm": {"gama": 0.9}})
    with pytest.raises(ValueError, match="unknown trainer option"):
        TrainerConfig.from_dict({"num_steps": 24})


def test_env_shape_errors_and_nan_guard():
    class BadEnv(PointEnv):
        def step(self, actions):
            obs, rew, done, extras = super().step(actions)
            return obs, rew.unsqueeze(-1), done, extras

    with pytest.raises(ValueError, match="rewards of shape"):
        Trainer(BadEnv(), TOY_CONFIG).collect()

    class NanEnv(PointEnv):
        def step(self, actions):
            obs, rew, done, extras = super().step(actions)
            obs[3, 1] = float("nan")
            return obs, rew, done, extras

    with pytest.raises(ValueError, match=r"non-finite observations in envs \[3\] \(columns \[1\]\)"):
        Trainer(NanEnv(), {**TOY_CONFIG, "check_nan": True}).collect()


def test_policy_export_is_small_and_reloads_policy_value_and_muscles(tmp_path):
    """The export stores weight matrices in float16: the full-size nets fit in 5 MB, the reloaded policy's
    mean actions and values agree with the trained ones to 1e-3 of their scale, the normaliser exactly."""
    from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
    from gaitwarp.learn.policy_io import load_muscle_network, load_policy, save_policy

    torch.manual_seed(0)
    num_obs, num_actions = 676, 51
    ac = ActorCritic(num_obs, num_actions, ActorCriticConfig(actor_output_gain=1.0))
    ac.update_normalization(3.0 + 2.0 * torch.randn(500, num_obs))
    net = MuscleCoordinationNetwork(1280, 304)
    path = tmp_path / "policy.pt"
    save_policy(str(path), ac, dataclasses.asdict(ActorCriticConfig(actor_output_gain=1.0)), net, num_obs,
                num_actions, iteration=7, curriculum_level=0.25)
    assert path.stat().st_size < 5e6
    payload = load_checkpoint(str(path))
    assert payload["iteration"] == 7 and payload["curriculum_level"] == 0.25
    loaded = load_policy(payload, str(path), num_obs, num_actions, "cpu")
    obs = 3.0 + 2.0 * torch.randn(64, num_obs)
    with torch.no_grad():
        mean, value = ac.act_inference(obs), ac.act(obs)[2]
        mean2, value2 = loaded.act_inference(obs), loaded.act(obs)[2]
        x = torch.rand(64, 1280)
        a, a2 = net(x), load_muscle_network(payload, "cpu")(x)
    assert float((mean2 - mean).abs().max()) < 1e-3 * float(mean.abs().max())
    assert float((value2 - value).abs().max()) < 1e-3 * float(value.abs().max())
    assert float((a2 - a).abs().max()) < 1e-3
    torch.testing.assert_close(loaded.obs_normalizer.mean, ac.obs_normalizer.mean, rtol=0, atol=0)
    with pytest.raises(ValueError, match="676 observations .* has 675"):
        load_policy(payload, str(path), 675, num_actions, "cpu")


def test_muscle_network_swap_keeps_the_policy_and_takes_the_donors_network(tmp_path):
    """scripts/swap_muscle_network.py: the policy, value, options and iteration of one export, the muscle
    network of another, bit for bit; a network of another shape is refused by name."""
    from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
    from gaitwarp.learn.policy_io import save_policy

    torch.manual_seed(0)
    num_obs, num_actions = 20, 4
    config = dataclasses.asdict(ActorCriticConfig(actor_hidden=(8,), critic_hidden=(8,)))
    ac = ActorCritic(num_obs, num_actions, ActorCriticConfig(actor_hidden=(8,), critic_hidden=(8,)))
    paths = {name: str(tmp_path / f"{name}.pt") for name in ("policy", "donor", "other", "out")}
    save_policy(paths["policy"], ac, config, MuscleCoordinationNetwork(12, 6, hidden=(8,)), num_obs, num_actions,
                iteration=332, env_config={"balance_feedback": 1.0})
    save_policy(paths["donor"], ac, config, MuscleCoordinationNetwork(12, 6, hidden=(8,)), num_obs, num_actions,
                iteration=388)
    save_policy(paths["other"], ac, config, MuscleCoordinationNetwork(12, 6, hidden=(16,)), num_obs, num_actions)
    script = load_script("swap_muscle_network")
    script.main(["--policy", paths["policy"], "--muscles-from", paths["donor"], "--out", paths["out"]])
    out, policy, donor = (load_checkpoint(paths[n]) for n in ("out", "policy", "donor"))
    for k, v in donor["muscle_network"].items():
        assert torch.equal(out["muscle_network"][k], v)
    assert any(not torch.equal(policy["muscle_network"][k], v) for k, v in donor["muscle_network"].items())
    for k, v in policy["policy"].items():
        assert torch.equal(out["policy"][k], v)
    assert out["iteration"] == 332 and out["env_config"] == {"balance_feedback": 1.0}
    assert out["muscle_network_source"] == f"{paths['donor']} (iteration 388)"
    # Taken again from the swapped export, the network keeps its first origin.
    script.main(["--policy", paths["policy"], "--muscles-from", paths["out"], "--out", str(tmp_path / "again.pt")])
    assert load_checkpoint(str(tmp_path / "again.pt"))["muscle_network_source"] == f"{paths['donor']} (iteration 388)"
    with pytest.raises(SystemExit, match="does not fit"):
        script.main(["--policy", paths["policy"], "--muscles-from", paths["other"], "--out", paths["out"]])
    with pytest.raises(SystemExit, match="nope.pt.*not found"):
        script.main(["--policy", paths["policy"], "--muscles-from", str(tmp_path / "nope.pt"), "--out", paths["out"]])
