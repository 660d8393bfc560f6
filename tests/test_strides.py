"""Stride length and cycle duration of a walk from its body poses (gaitwarp.gait.strides), checked on the
reference cycle played back kinematically, whose strides and cycle durations are known by construction."""

import math

import numpy as np
import pytest
import torch

from gaitwarp.gait.angles import (landing_normative_reference, normative_band, normative_reference,
                                 phase_binned_angles, sagittal_angles, sagittal_coordinates)
from gaitwarp.gait.strides import (cycle_phase, foot_heights, foot_offs, initial_contacts, measure_strides,
                                   stance_shares, stride_cycle_angles)
from gaitwarp.sim.gait_env import heel_bodies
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


def test_cycle_phase_from_the_strikes_is_the_reference_phase_from_its_heel_strike(spec, reference):
    """Played back, each frame's phase is known by construction: its place since the right heel strike of the
    reference cycle (Zeni's, on the cycle itself); the strikes measured on the walk must give it back."""
    cadence = 1.25
    pelvis, heels = _played_back(spec, reference, 1.0, cadence)
    right = measure_strides(pelvis, heels, RATE).heel_strike["right"]
    phase = cycle_phase(right, len(pelvis), RATE)
    t = np.arange(len(pelvis)) / RATE
    known = (0.3 + t * cadence / reference.cycle_duration_ref - reference.heel_strike_phase(spec, "R")) % 1.0
    inside = ~np.isnan(phase)
    # Frames before the first strike and after the last are in no closed cycle.
    assert inside.sum() >= (len(right) - 1) * int(RATE * reference.cycle_duration_ref / cadence)
    assert np.all(np.isnan(phase[t < right[0]])) and np.all(np.isnan(phase[t >= right[-1]]))
    # The same phase but near 0 / 1 (a frame just before a strike is at 1 - epsilon), within the strike's
    # 200-sample location on the reference cycle.
    gap = np.abs(phase[inside] - known[inside])
    np.testing.assert_array_less(np.minimum(gap, 1.0 - gap), 0.01)


def test_cycle_phase_leaves_out_a_stride_that_is_not_one_cycle():
    """Strides of 1.03 s with a walk's start in mid-cycle (a contact 0.03 s in, 0.42 s before the first whole
    cycle's) and a scuff counted as a contact inside one stride: those frames are in no cycle, every other frame
    has the phase it has without the extra contacts."""
    strikes = np.array([0.45, 1.48, 2.51, 3.54, 4.57])
    frames = int(5.0 * RATE)
    t = np.arange(frames) / RATE
    clean = cycle_phase(strikes, frames, RATE)
    started = cycle_phase(np.concatenate([[0.03], strikes]), frames, RATE)
    np.testing.assert_array_equal(started, clean)  # the frames before 0.45 s have no phase either way
    scuffed = cycle_phase(np.sort(np.concatenate([strikes, [2.0]])), frames, RATE)
    in_split = (t >= 1.48) & (t < 2.51)
    assert np.all(np.isnan(scuffed[in_split])) and np.isfinite(clean[in_split]).all()
    np.testing.assert_array_equal(scuffed[~in_split], clean[~in_split])
    # A stride 24 % longer than the others is still one cycle (a slower step), 30 % is not.
    for longer, kept in ((0.24, True), (0.3, False)):
        uneven = np.array([0.0, 1.0, 2.0, 3.0 + longer, 4.0 + longer])
        phase = cycle_phase(uneven, int(6.0 * RATE), RATE)
        assert np.isfinite(phase[int(2.5 * RATE)]) == kept and np.isfinite(phase[int(0.5 * RATE)])
    # Of two strides, one short, neither is known to be the cycle: both keep their phases.
    assert np.isfinite(cycle_phase(np.array([0.03, 0.45, 1.48]), frames, RATE)[[3, 30]]).all()
    with pytest.raises(ValueError, match="heel_strike must be finite"):
        cycle_phase(np.array([0.45, np.nan, 1.48]), frames, RATE)


def test_stance_shares_leave_out_a_stride_that_is_not_one_cycle():
    """cycle_phase's rule on the contacts: a landing 0.03 s into the walk, 0.42 s before the first whole cycle's,
    with a lift between, gives no share; the whole cycles give theirs."""
    contacts = np.array([0.45, 1.48, 2.51, 3.54])
    offs = contacts + 0.6
    whole = stance_shares(contacts, offs)
    np.testing.assert_allclose(whole, np.full(3, 0.6 / 1.03))
    np.testing.assert_array_equal(stance_shares(np.concatenate([[0.03], contacts]), np.concatenate([[0.2], offs])),
                                  whole)


def test_stride_cycle_angles_are_the_cycle_binned_at_its_known_phase(spec, reference):
    """The reference walked for 4 s: its curves from the strikes measured on it against the same frames binned
    at their phase known by construction (from the cycle's right heel strike). At 120 Hz, so that a cycle's
    frames reach every 2 % point (at 30 Hz a cycle of 33 frames reaches two in three)."""
    rate = 120.0
    t = np.arange(0.0, 4.0, 1.0 / rate)
    phase = 0.3 + t / reference.cycle_duration_ref
    q = reference.pose(torch.tensor(phase, dtype=torch.float32))[0].numpy().astype(np.float64)
    origin = body_transforms(spec, q)[1]
    heels = {side: origin[:, body] for side, body in heel_bodies(spec).items()}
    walks = [(q[k], measure_strides(q[k, :7], {s: h[k] for s, h in heels.items()}, rate).heel_strike["right"])
             for k in (slice(0, 160), slice(160, None))]
    measured = stride_cycle_angles(spec, walks, rate, "R")  # two walks, pooled
    known = phase_binned_angles(spec, q, (phase - reference.heel_strike_phase(spec, "R")) % 1.0, "R")
    for joint in ("hip", "knee", "ankle"):
        covered = np.isfinite(measured[joint])
        assert covered.all()  # the first 160 frames hold at most one stride, the other 320 two
        # A sample 0.01 of a cycle off its known phase moves the curve by < 2 deg where it is steepest.
        np.testing.assert_allclose(measured[joint][covered], known[joint][covered], atol=2.0)
    with pytest.raises(ValueError, match="at least one walk"):
        stride_cycle_angles(spec, [], rate, "R")


def test_initial_contacts_time_each_landing_after_a_swing():
    """A foot that swings 0.06 m high over phases 0.6-1 of 1 s cycles (a half sine) and stands 3 mm into the
    ground between, rocking up 6 mm once mid stance (under the 1 cm clearance): one contact per swing, where
    the sine falls through 2 mm, known in closed form; none for the walk's first stance."""
    rate = 30.0
    t = np.arange(0.3, 4.3, 1.0 / rate)  # starts in stance
    p = t % 1.0
    swing = (p >= 0.6)
    height = np.where(swing, 0.06 * np.sin(np.pi * (p - 0.6) / 0.4), -0.003)
    height[np.abs(p - 0.3) < 0.05] = 0.006
    contacts = initial_contacts(height, rate) + t[0]
    landing = 0.6 + 0.4 * (1.0 - math.asin(0.002 / 0.06) / math.pi)  # the descent through 2 mm
    np.testing.assert_allclose(contacts, np.arange(4) + landing, atol=2e-3)
    assert len(initial_contacts(np.full(100, -0.003), rate)) == 0  # never lifted: no contact to time
    with pytest.raises(ValueError, match="contact_height < clearance"):
        initial_contacts(height, rate, contact_height=0.02)
    with pytest.raises(ValueError, match=r"\[frames\]"):
        initial_contacts(height[None], rate)


def test_foot_offs_and_stance_shares_time_each_lift_into_a_swing():
    """The walk of the contacts' test: the foot lifts where the sine rises through 2 mm, known in closed form,
    once per swing (not at the mid-stance rock to 6 mm, under the 1 cm clearance); each cycle from one landing to
    the next spends 1 - (landing - lift) of its 1 s on the ground (at 300 frames a second, where the linear
    interpolation between frames finds the sine's crossing of 2 mm to within 2 ms)."""
    rate = 300.0
    t = np.arange(0.3, 4.3, 1.0 / rate)  # starts in stance
    p = t % 1.0
    height = np.where(p >= 0.6, 0.06 * np.sin(np.pi * (p - 0.6) / 0.4), -0.003)
    height[np.abs(p - 0.3) < 0.05] = 0.006
    lift = 0.6 + 0.4 * math.asin(0.002 / 0.06) / math.pi  # the rise through 2 mm
    landing = 0.6 + 0.4 * (1.0 - math.asin(0.002 / 0.06) / math.pi)
    offs = foot_offs(height, rate) + t[0]
    np.testing.assert_allclose(offs, np.arange(4) + lift, atol=2e-3)
    shares = stance_shares(initial_contacts(height, rate) + t[0], offs)
    np.testing.assert_allclose(shares, np.full(3, 1.0 - (landing - lift)), atol=3e-3)
    # A cycle with no lift between its landings gives no share, one with two lifts neither: only the first counts.
    np.testing.assert_allclose(stance_shares(np.array([0.0, 1.0, 2.0, 3.0]), np.array([1.4, 1.5, 2.6])), [0.6])
    assert len(foot_offs(np.full(100, 0.05), rate)) == 0  # never stood: no lift to time
    with pytest.raises(ValueError, match="contact_height < clearance"):
        foot_offs(height, rate, contact_height=0.02)
    with pytest.raises(ValueError, match="frame_rate must be > 0"):
        foot_offs(height, 0.0)


def test_landing_normative_reference_lands_each_foot_at_its_heel_strike_inside_the_band(spec, reference):
    """The band's middle, kinematically, puts the right foot on the ground 11 % of the cycle before the heel
    strike it is anchored at (the stance foot is then the higher one); the landing reference moves the angles
    inside the band, at least its margin of 1 deg from either edge at every phase, until each foot comes down
    (to 2 mm after a swing above 1 cm) within 1 % of the cycle of its own strike, and keeps the cycle
    left/right symmetric."""
    middle = normative_reference(spec, reference)
    landing = landing_normative_reference(spec, reference)
    n = landing.phase_count
    for side, s in (("right", "R"), ("left", "L")):
        strike = reference.heel_strike_phase(spec, s)
        for cycle, early in ((middle, (0.08, 0.14)), (landing, (-0.01, 0.01))):
            contact = initial_contacts(np.tile(foot_heights(spec, cycle.joint_q)[side], 3), n) % 1.0
            assert len(contact) == 3
            lead = (strike - contact + 0.5) % 1.0 - 0.5  # cycles before the strike
            assert np.all((lead > early[0]) & (lead < early[1])), (side, lead)
        own_cycle = (np.arange(n) / n - strike) % 1.0
        for joint, angle in sagittal_angles(spec, landing.joint_q, s).items():
            pct, lo, hi = normative_band(joint)
            inside = np.minimum(angle - np.interp(own_cycle, pct / 100.0, lo, period=1.0),
                                np.interp(own_cycle, pct / 100.0, hi, period=1.0) - angle)
            assert inside.min() > 1.0 - 1e-6, (side, joint, inside.min())
    right, left = sagittal_coordinates(spec, "R"), sagittal_coordinates(spec, "L")
    np.testing.assert_allclose(landing.joint_q[:, list(right.values())],
                               np.roll(landing.joint_q[:, list(left.values())], -n // 2, axis=0), atol=1e-9)
    np.testing.assert_array_equal(np.delete(landing.joint_q, [1, *right.values(), *left.values()], axis=1),
                                  np.delete(middle.joint_q, [1, *right.values(), *left.values()], axis=1))
    with pytest.raises(ValueError, match="131 phases"):
        landing_normative_reference(spec, ReferenceMotion.from_bvh(spec, phase_count=131))


def test_foot_heights_stand_the_normative_cycle_on_one_foot_and_mirror_the_legs(spec, reference):
    """The normative cycle has its root lowered so its lowest foot-box corner is on the ground at every phase
    (angles.normative_reference): the lower of the two feet is at 0. The cycle is left/right symmetric, so the
    right foot's height is the left's half a cycle later, and each foot lands once a cycle, nearer its own
    heel strike than the other foot's (a swap of the sides would put it half a cycle off). The kinematic
    cycle's heel comes down before Zeni's strike: its root is lowered onto the lowest corner at every phase."""
    normative = normative_reference(spec, reference)
    heights = foot_heights(spec, normative.joint_q)
    n = normative.phase_count
    np.testing.assert_allclose(np.minimum(heights["left"], heights["right"]), 0.0, atol=1e-6)
    np.testing.assert_allclose(heights["right"], np.roll(heights["left"], -n // 2), atol=2e-3)
    assert heights["right"].max() > 0.05  # its swing clears the ground
    for side, s in (("right", "R"), ("left", "L")):
        landing = initial_contacts(np.tile(heights[side], 3), n) % 1.0  # three cycles of 1 s
        assert len(landing) == 3
        own, other = normative.heel_strike_phase(spec, s), normative.heel_strike_phase(spec, "L" if s == "R" else "R")
        for phase in landing:
            def gap(x):
                return min(abs(phase - x), 1.0 - abs(phase - x))
            assert gap(own) < gap(other)
    with pytest.raises(ValueError, match=r"\[frames, coordinates\]"):
        foot_heights(spec, normative.joint_q[0])
    with pytest.raises(ValueError, match="frame_rate must be > 0"):
        initial_contacts(heights["right"], 0.0)
