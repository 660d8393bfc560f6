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
