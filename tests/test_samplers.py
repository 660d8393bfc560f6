"""Condition samplers: ranges, grid corners, curriculum."""

import pytest
import torch

from gaitwarp.learn.samplers import ConditionSampler, SamplingMode
from gaitwarp.sim.conditions import ConditionLayout


@pytest.fixture(scope="module")
def layout(spec):
    return ConditionLayout.from_spec(spec)


def test_uniform_samples_are_valid_and_spread(layout):
    c = ConditionSampler(layout).sample(4000, torch.Generator().manual_seed(0))
    c.validate(layout)
    lo = torch.as_tensor(layout.lower["muscle_length"], dtype=torch.float32)
    hi = torch.as_tensor(layout.upper["muscle_length"], dtype=torch.float32)
    conditioned = torch.as_tensor(layout.muscle_length_conditioned)
    mean = c.muscle_length.mean(0)
    torch.testing.assert_close(mean[conditioned], ((lo + hi) / 2)[conditioned], atol=0.01, rtol=0)
    assert torch.all(c.muscle_length[:, ~conditioned] == 1.0)  # muscles without a range stay at 1


def test_grid_samples_sit_near_the_corners(layout):
    s = ConditionSampler(layout, SamplingMode.GRID, grid_noise=0.05)
    c = s.sample(2000, torch.Generator().manual_seed(1))
    c.validate(layout)
    lo = torch.as_tensor(layout.lower["skeleton"], dtype=torch.float32)
    hi = torch.as_tensor(layout.upper["skeleton"], dtype=torch.float32)
    u = (c.skeleton - lo) / (hi - lo)
    assert torch.all((u <= 0.05 + 1e-5) | (u >= 0.95 - 1e-5))
    assert 0.4 < float((u < 0.5).float().mean()) < 0.6
    # Gait conditions are not grid-sampled.
    g = (c.gait - 0.75) / 0.5
    assert float(((g > 0.2) & (g < 0.8)).float().mean()) > 0.5


def test_curriculum_blends_from_healthy(layout):
    s = ConditionSampler(layout)
    healthy = s.sample(100, torch.Generator().manual_seed(2), level=0.0)
    assert torch.all(healthy.skeleton == 1.0) and torch.all(healthy.torsion == 0.0)
    assert torch.all(healthy.muscle_force == 1.0)
    assert float(healthy.gait.std()) > 0.05  # gait still spans its range
    half = s.sample(100, torch.Generator().manual_seed(2), level=0.5)
    full = s.sample(100, torch.Generator().manual_seed(2), level=1.0)
    torch.testing.assert_close(half.torsion, 0.5 * full.torsion)
    with pytest.raises(ValueError, match=r"curriculum level must be in \[0, 1\], got 1.5"):
        s.sample(1, level=1.5)


def _blend_per_agent(c, layout):
    """Each agent's anatomy blend toward its draw, estimated from its conditioned muscle lengths [agents]: their
    mean shortening relative to the range is blend x mean(u) with u uniform, so 2 x it is about the blend."""
    conditioned = torch.as_tensor(layout.muscle_length_conditioned)
    lo = torch.as_tensor(layout.lower["muscle_length"], dtype=torch.float32)[conditioned]
    return 2.0 * ((1.0 - c.muscle_length[:, conditioned]) / (1.0 - lo)).mean(1)


def test_one_level_for_all_leaves_healthy_bodies_out(layout):
    # The fact behind level_per_agent: with over a hundred conditions, every body drawn sits near the level.
    c = ConditionSampler(layout).sample(500, torch.Generator().manual_seed(4), level=0.3)
    blend = _blend_per_agent(c, layout)
    assert float(blend.min()) > 0.22 and float(blend.max()) < 0.38


def test_level_per_agent_spans_healthy_to_the_level(layout):
    s = ConditionSampler(layout)
    c = s.sample(500, torch.Generator().manual_seed(4), level=0.3, level_per_agent=True)
    c.validate(layout)
    blend = _blend_per_agent(c, layout)
    assert float(blend.min()) < 0.01 and 0.26 < float(blend.max()) < 0.36
    assert abs(float(blend.mean()) - 0.15) < 0.02  # uniform in [0, 0.3]
    full = s.sample(500, torch.Generator().manual_seed(4), level=1.0, level_per_agent=True)
    assert float(_blend_per_agent(full, layout).max()) > 0.95
    assert torch.all(s.sample(50, torch.Generator().manual_seed(4), level=0.0, level_per_agent=True).skeleton == 1.0)


def test_top_share_draws_that_share_at_the_level(layout):
    s = ConditionSampler(layout)
    c = s.sample(1000, torch.Generator().manual_seed(4), level=0.6, level_per_agent=True, top_share=0.3)
    c.validate(layout)
    blend = _blend_per_agent(c, layout)
    # The 30 % at 0.6 all read above 0.5 (one level's spread, test_one_level_for_all_leaves_healthy_bodies_out),
    # and 1 / 6 of the 70 % uniform in [0, 0.6]: 0.3 + 0.7 / 6 = 0.42 (without a share 1 / 6 = 0.17).
    assert abs(float((blend > 0.5).float().mean()) - 0.42) < 0.04
    assert float(blend.min()) < 0.01  # the uniform ones still reach healthy
    # Without a share the draw is the one before the option, value for value.
    plain = s.sample(50, torch.Generator().manual_seed(4), level=0.6, level_per_agent=True)
    zero = s.sample(50, torch.Generator().manual_seed(4), level=0.6, level_per_agent=True, top_share=0.0)
    torch.testing.assert_close(plain.muscle_length, zero.muscle_length, rtol=0, atol=0)
    with pytest.raises(ValueError, match="top_share"):
        s.sample(4, level=0.6, level_per_agent=True, top_share=1.5)
