"""The balance feedback: the stance leg, each gain on its own quantity, mirror symmetry, heading invariance."""

import math

import pytest
import torch

from gaitwarp.sim.balance import GAIN_NAMES, MAX_OFFSET, BalanceFeedback
from gaitwarp.sim.reference_motion import ReferenceMotion, coordinate_layout

from .conftest import load_script


@pytest.fixture(scope="module")
def reference(spec):
    return ReferenceMotion.from_bvh(spec)


@pytest.fixture(scope="module")
def feedback(spec, reference):
    return BalanceFeedback(spec, reference, torch.device("cpu"))


def _columns(spec):
    q_start, _ = coordinate_layout(spec)
    return {name: int(q_start[spec.body_index(name)]) - 7 for name in ("FemurR", "FemurL", "TalusR", "TalusL")}


def _state(spec, pelvis_quat=(0.0, 0.0, 0.0, 1.0), com_shift=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
           spin=(0.0, 0.0, 0.0)):
    """One agent: bodies at their rest positions shifted by com_shift, all moving with velocity."""
    body_q = torch.zeros(1, spec.body_count, 7)
    body_q[0, :, :3] = torch.as_tensor(spec.body_xform[:, :3], dtype=torch.float32) + torch.tensor(com_shift)
    body_q[0, :, 3:7] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    body_q[0, 0, 3:7] = torch.tensor(pelvis_quat)
    body_qd = torch.zeros(1, spec.body_count, 6)
    body_qd[0, :, :3] = torch.tensor(velocity)
    body_qd[0, 0, 3:6] = torch.tensor(spin)
    return body_q, body_qd, torch.as_tensor(spec.body_mass, dtype=torch.float32)[None]


def _only(name, value=1.0):
    gains = torch.zeros(len(GAIN_NAMES))
    gains[GAIN_NAMES.index(name)] = value
    return gains


def test_stance_leg_is_the_one_that_struck_last(spec, reference, feedback):
    right, left = reference.heel_strike_phase(spec, "R"), reference.heel_strike_phase(spec, "L")
    phase = torch.tensor([right + 0.01, left + 0.01, right + 0.01 + 3.0, left - 0.01])
    assert feedback.right_stance(phase).tolist() == [True, False, True, True]


def test_each_gain_acts_on_its_quantity_in_its_column(spec, reference, feedback):
    cols = _columns(spec)
    stance_phase = torch.tensor([reference.heel_strike_phase(spec, "R") + 0.05])  # right stance, left swing
    speed = torch.tensor([1.2])
    theta = 0.1
    # Pelvis pitched forward by theta: a rotation about +x takes +y towards +z.
    pitched = (math.sin(theta / 2), 0.0, 0.0, math.cos(theta / 2))
    q, qd, mass = _state(spec, pelvis_quat=pitched)
    out = feedback.offsets(q, qd, mass, stance_phase, speed, _only("stance_hip_flexion_per_pitch", 2.0))
    assert out[0, cols["FemurR"]] == pytest.approx(2.0 * theta, abs=1e-5)
    assert torch.count_nonzero(out) == 1
    # COM velocity 0.3 m/s above the requested speed: the swing (left) hip flexion column.
    q, qd, mass = _state(spec, velocity=(0.0, 0.0, 1.5))
    out = feedback.offsets(q, qd, mass, stance_phase, speed, _only("swing_hip_flexion_per_velocity", -1.0))
    assert out[0, cols["FemurL"]] == pytest.approx(-0.3, abs=1e-5) and torch.count_nonzero(out) == 1
    # Lateral COM velocity: the swing hip's third (z) axis.
    q, qd, mass = _state(spec, velocity=(0.2, 0.0, 1.2))
    out = feedback.offsets(q, qd, mass, stance_phase, speed, _only("swing_hip_abduction_per_velocity", 1.0))
    assert out[0, cols["FemurL"] + 2] == pytest.approx(0.2, abs=1e-5) and torch.count_nonzero(out) == 1
    # The COM's forward offset from the stance ankle drives the stance ankle.
    q, qd, mass = _state(spec)
    weight = mass / mass.sum()
    forward_offset = float((q[0, :, 2] * weight[0]).sum() - q[0, spec.body_index("TalusR"), 2])
    out = feedback.offsets(q, qd, mass, stance_phase, torch.tensor([0.0]), _only("stance_ankle_flexion_per_offset", 1.0))
    assert out[0, cols["TalusR"]] == pytest.approx(forward_offset, abs=1e-5) and torch.count_nonzero(out) <= 1
    # Given the reference pose, the stance ankle reads the offset's deviation from the reference's: none on the
    # reference itself, the COM's forward shift when the body but the stance talus moved 0.05 m.
    out = feedback.offsets(q, qd, mass, stance_phase, torch.tensor([0.0]), _only("stance_ankle_flexion_per_offset", 1.0),
                           reference_body_q=q)
    assert torch.count_nonzero(out) == 0 and abs(forward_offset) > 0.005
    shifted, _, _ = _state(spec, com_shift=(0.0, 0.0, 0.05))
    shifted[0, spec.body_index("TalusR"), 2] -= 0.05  # the stance ankle stays: only the rest of the body moved
    out = feedback.offsets(shifted, qd, mass, stance_phase, torch.tensor([0.0]),
                           _only("stance_ankle_flexion_per_offset", 1.0), reference_body_q=q)
    com_shift = 0.05 * (1.0 - float(weight[0, spec.body_index("TalusR")]))  # the talus's own mass stayed
    assert out[0, cols["TalusR"]] == pytest.approx(com_shift, abs=1e-6) and torch.count_nonzero(out) == 1
    # Offsets are clamped.
    out = feedback.offsets(q, qd, mass, stance_phase, speed, _only("swing_hip_flexion_per_velocity", 100.0))
    assert out[0, cols["FemurL"]] == pytest.approx(-MAX_OFFSET)


def _mirror(q, qd, spec):
    """The state mirrored in the sagittal plane (x -> -x), left and right bodies swapped."""
    from gaitwarp.sim.reference_motion import mirror_body_map

    swap = torch.as_tensor(mirror_body_map(spec))
    q, qd = q[:, swap].clone(), qd[:, swap].clone()
    q[..., 0] *= -1.0
    q[..., 4:6] *= -1.0  # a reflection in x keeps the quaternion's x part and negates y and z
    qd[..., 0] *= -1.0
    qd[..., 4:6] *= -1.0  # angular velocity is a pseudo-vector: its y and z flip
    return q, qd


def test_mirrored_state_gives_mirrored_offsets(spec, reference, feedback):
    cols = _columns(spec)
    gains = torch.linspace(-1.0, 1.0, len(GAIN_NAMES))
    tilt = (0.05, 0.02, 0.03)
    norm = math.sqrt(1.0 + sum(t * t for t in tilt))
    q, qd, mass = _state(spec, pelvis_quat=tuple(t / norm for t in tilt) + (1.0 / norm,), com_shift=(0.04, 0.0, 0.1),
                         velocity=(0.1, -0.05, 1.0), spin=(0.3, -0.2, 0.4))
    q[0, spec.body_index("TalusR"), 0] += 0.05  # the stance foot a little outward
    right = torch.tensor([reference.heel_strike_phase(spec, "R") + 0.1])
    mq, mqd = _mirror(q, qd, spec)
    out = feedback.offsets(q, qd, mass, right, torch.tensor([1.2]), gains)
    mirrored = feedback.offsets(mq, mqd, mass, right + 0.5, torch.tensor([1.2]), gains)
    assert out.abs().max() > 0.01
    for a, b in (("FemurR", "FemurL"), ("FemurL", "FemurR"), ("TalusR", "TalusL")):
        assert mirrored[0, cols[b]] == pytest.approx(float(out[0, cols[a]]), abs=1e-5)  # flexion: the same
        assert mirrored[0, cols[b] + 2] == pytest.approx(-float(out[0, cols[a] + 2]), abs=1e-5)  # abduction: negated


def test_offsets_do_not_depend_on_the_heading(spec, reference, feedback):
    gains = torch.linspace(-1.0, 1.0, len(GAIN_NAMES))
    q, qd, mass = _state(spec, pelvis_quat=(0.05, 0.0, 0.03, math.sqrt(1 - 0.05 ** 2 - 0.03 ** 2)),
                         com_shift=(0.02, 0.0, 0.05), velocity=(0.1, 0.0, 1.1), spin=(0.2, 0.1, -0.3))
    phase = torch.tensor([0.4])
    yaw = 0.7
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    turn = torch.tensor([0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)])

    def qmul(a, b):
        av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
        return torch.cat([aw * bv + bw * av + torch.cross(av, bv, dim=-1), aw * bw - (av * bv).sum(-1, keepdim=True)], -1)

    tq, tqd = q.clone(), qd.clone()
    tq[..., :3] = q[..., :3] @ rot.T
    tq[..., 3:7] = qmul(turn.expand_as(q[..., 3:7]), q[..., 3:7])
    tqd[..., :3] = qd[..., :3] @ rot.T
    tqd[..., 3:6] = qd[..., 3:6] @ rot.T
    torch.testing.assert_close(feedback.offsets(tq, tqd, mass, phase, torch.tensor([1.2]), gains),
                               feedback.offsets(q, qd, mass, phase, torch.tensor([1.2]), gains), atol=1e-5, rtol=0)


def test_tuned_gains_keep_the_muscle_driven_model_up_longer(spec, reference):
    """With the shipped muscle network and zero residuals, from phases the search did not use."""
    from gaitwarp.sim.balance import TUNED_GAINS
    from gaitwarp.sim.conditions import ConditionLayout

    script = load_script("tune_balance")
    phase = torch.tensor([0.1, 0.35, 0.6, 0.85]).repeat(2)
    gains = torch.cat([torch.zeros(4, len(GAIN_NAMES)), torch.tensor(TUNED_GAINS).repeat(4, 1)])
    upright = script.upright_muscles(script.os.path.join(script.REPO, "assets", "policy", "policy.pt"), spec, reference,
                                     ConditionLayout.from_spec(spec), gains, phase, 1.5)
    without, with_feedback = upright[:4], upright[4:]
    assert torch.all(with_feedback > without)
    assert with_feedback.mean() > without.mean() + 0.4  # measured: 1.5 s (every agent to the end) against 0.67 s


def test_tune_balance_writes_its_report(tmp_path):
    import json

    out = tmp_path / "balance.json"
    load_script("tune_balance").main(["--controller", "ideal-pd", "--generations", "1", "--population", "2", "--phases", "1",
                                 "--seconds", "0.2", "--check-agents", "2", "--out", str(out)])
    report = json.loads(out.read_text())
    assert list(report["gains"]) == list(GAIN_NAMES) and len(report["history"]) == 1
    assert 0.0 < report["held_out_mean_upright_s"]["zero_gains"] <= 0.2 + 1e-6
    assert not (tmp_path / "balance.json.tmp").exists()
