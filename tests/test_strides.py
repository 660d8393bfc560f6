"""Stride length and cycle duration of a walk from its body poses (gaitwarp.gait.strides), checked on the
reference cycle played back kinematically, whose strides and cycle durations are known by construction."""

import math

import numpy as np
import pytest
import torch

from gaitwarp.gait.strides import measure_strides
from gaitwarp.sim.reference_motion import ReferenceMotion, body_transforms
from gaitwarp.sim.rotations import quat_mul, quat_rotate

RATE = 30.0
"""[Hz] the control rate the policy evaluation records at."""


@pytest.fixture(scope="module")
def reference(spec):
    return ReferenceMotion.from_bvh(spec)


def _played_back(spec, reference, stride, cadence, seconds=4.0, yaw=0.0):
    """Pelvis poses [F, 7] and heel positions of the reference walked at (stride, cadence), turned by ``yaw``."""
    t = torch.arange(0.0, seconds, 1.0 / RATE)
    q, _ = reference.pose(0.3 + t * cadence / reference.cycle_duration_ref, torch.full_like(t, stride),
                          torch.full_like(t, cadence))
    q = q.numpy().astype(np.float64)
    _, origin = body_transforms(spec, q)
    turn = np.array([0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)])
    pelvis = np.concatenate([quat_rotate(turn, q[:, :3]), quat_mul(np.broadcast_to(turn, (len(q), 4)), q[:, 3:7])], 1)
    heels = {side: quat_rotate(turn, origin[:, spec.body_index("Talus" + s)])
             for side, s in (("left", "L"), ("right", "R"))}
    return pelvis, heels


@pytest.mark.parametrize("stride, cadence", [(1.0, 1.0), (0.75, 1.25), (1.25, 0.75)])
def test_reference_strides_are_its_stride_and_cycle(spec, reference, stride, cadence):
    strides = measure_strides(*_played_back(spec, reference, stride, cadence), RATE)
    cycle = reference.cycle_duration_ref / cadence
    # 4 s hold 3 to 5 cycles: every full cycle of each foot is a stride.
    assert len(strides.length) == sum(len(v) - 1 for v in strides.heel_strike.values()) >= 2 * int(4.0 / cycle) - 2
    # 30 Hz frames, strikes refined to sub-frame times: within 0.5 % of the known stride and cycle.
    np.testing.assert_allclose(strides.length, reference.stride_length * stride, rtol=5e-3)
    np.testing.assert_allclose(strides.duration, cycle, rtol=5e-3)
    # One strike per foot and cycle, the feet half a cycle apart.
    left, right = strides.heel_strike["left"], strides.heel_strike["right"]
    gap = (right[0] - left[0]) % cycle
    assert gap == pytest.approx(cycle / 2, abs=0.1 * cycle)


def test_a_turned_walk_measures_the_same(spec, reference):
    straight = measure_strides(*_played_back(spec, reference, 1.0, 1.0), RATE)
    turned = measure_strides(*_played_back(spec, reference, 1.0, 1.0, yaw=math.radians(75.0)), RATE)
    for side in straight.heel_strike:
        np.testing.assert_allclose(turned.heel_strike[side], straight.heel_strike[side], atol=1e-6)
    np.testing.assert_allclose(turned.length, straight.length, rtol=1e-6)


@pytest.mark.parametrize("frames", [0, 1, 120])
def test_standing_still_or_falling_at_once_has_no_strides(spec, reference, frames):
    """A body that stands (120 frames of one pose) or falls within its first control step (0 or 1 frames)."""
    pelvis, heels = _played_back(spec, reference, 1.0, 1.0)
    still = measure_strides(np.repeat(pelvis[:1], frames, 0),
                            {k: np.repeat(v[:1], frames, 0) for k, v in heels.items()}, RATE)
    assert still.length.shape == still.duration.shape == (0,)
    assert all(len(v) == 0 for v in still.heel_strike.values())


def test_bad_shapes_name_the_argument(spec, reference):
    pelvis, heels = _played_back(spec, reference, 1.0, 1.0)
    with pytest.raises(ValueError, match="pelvis_q must be"):
        measure_strides(pelvis[:, :3], heels, RATE)
    with pytest.raises(ValueError, match=r"heel_position\['left'\]"):
        measure_strides(pelvis, {"left": heels["left"][:-1], "right": heels["right"]}, RATE)
