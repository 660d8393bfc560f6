"""Passive muscle load against the active capacity (gaitwarp.sim.passive_load)."""

import numpy as np
import pytest
import torch

from gaitwarp.gait.angles import normative_reference, sagittal_coordinates
from gaitwarp.sim.builder import build_model
from gaitwarp.sim.conditions import ConditionLayout, Conditions
from gaitwarp.sim.passive_load import passive_to_active_ratio, reference_passive_ratio
from gaitwarp.sim.reference_motion import ReferenceMotion
from gaitwarp.sim.simulator import Simulator

PLANTARFLEXORS = ("Gastrocnemius_Lateral_Head", "Gastrocnemius_Medial_Head", "Soleus", "Soleus1")
"""Muscles of each leg that plantarflex the ankle and have a contracture range."""


@pytest.fixture(scope="module")
def layout(spec):
    return ConditionLayout.from_spec(spec)


def test_ratio_is_the_passive_torque_over_the_muscles_summed_one_by_one(spec, layout):
    # A contracted body in a stepping pose, against the ratio recomputed muscle by muscle from the moment arms
    # and tensions per unit activation (not J^T A): tau_a = sum over the DoF's muscles of r_m * F_a,m on the
    # side opposing tau_p = sum r_m * F_p,m.
    conditions = Conditions.healthy(layout, 2, "cpu")
    conditions.muscle_length[1] = torch.as_tensor(layout.lower["muscle_length"], dtype=torch.float32)
    sim = Simulator(build_model(spec, 2, device="cpu", conditions=conditions))
    reference = ReferenceMotion.from_bvh(spec)
    q, _ = reference.pose(torch.tensor([0.2, 0.6]))
    sim.reset(joint_q=q)
    sim.eval_jacobians()
    ratio = passive_to_active_ratio(sim).numpy()
    arm = sim.torch("moment_arm").numpy()
    active, passive = sim.torch("active_tension").numpy(), sim.torch("passive_tension").numpy()
    entry_dof, entry_muscle = sim.msm.muscles.entry_dof.numpy(), sim.msm.muscles.entry_muscle.numpy()
    D = sim.msm.dof_count
    expected = np.zeros((2, D - 6))
    for a in range(2):
        for d in range(6, D):
            entries = np.flatnonzero(entry_dof == d)
            r, m = arm[a, entries], entry_muscle[entries]
            tau_p = float(np.sum(r * passive[a, m]))
            torques = r * active[a, m]
            opposing = -np.sum(torques[torques < 0]) if tau_p > 0 else np.sum(torques[torques > 0])
            expected[a, d - 6] = 0.0 if tau_p == 0 else abs(tau_p) / opposing
    np.testing.assert_allclose(ratio, expected, rtol=2e-4, atol=1e-6)
    assert ratio[1].max() > 1.0 > ratio[0].max()  # the full contracture somewhere beyond holding


def test_one_legs_plantarflexor_contracture_leaves_its_ankle_unholdable_and_the_other_leg_as_healthy(spec, layout):
    # Equinus: the right calf muscles at their shortest rest lengths pull the right ankle into plantar flexion
    # harder than every muscle crossing it can dorsiflex it, in every pose of the normative cycle; the left
    # leg, whose muscles are untouched, carries the healthy body's load.
    reference = normative_reference(spec, ReferenceMotion.from_bvh(spec))
    conditions = Conditions.healthy(layout, 2, "cpu")
    for name in PLANTARFLEXORS:
        m = spec.muscle_index(f"R_{name}")
        conditions.muscle_length[1, m] = float(layout.lower["muscle_length"][m])
    sim = Simulator(build_model(spec, 2, device="cpu", conditions=conditions))
    ratio = reference_passive_ratio(sim, reference, phases=4).numpy()
    assert ratio.shape == (4, 2, 50)
    healthy, contracted = ratio[:, 0], ratio[:, 1]
    assert healthy.max() < 1.0  # the healthy body can hold its own reference cycle
    right, left = sagittal_coordinates(spec, "R"), sagittal_coordinates(spec, "L")
    assert np.all(contracted[:, right["ankle"] - 7] > 1.0)  # coordinates count the root's 7, DoFs here none
    np.testing.assert_allclose(contracted[:, [c - 7 for c in left.values()]],
                               healthy[:, [c - 7 for c in left.values()]], rtol=1e-5, atol=1e-7)
    # The two-joint gastrocnemius loads the right knee too (flexing it: where the healthy knee's own passive
    # torque extends it, the two partly cancel), within what its muscles hold.
    knee = right["knee"] - 7
    assert healthy[:, knee].max() < contracted[:, knee].max() < 1.0


def test_phases_must_be_positive(spec):
    with pytest.raises(ValueError, match="phases must be >= 1, got 0"):
        reference_passive_ratio(Simulator(build_model(spec, 1, device="cpu")), ReferenceMotion.from_bvh(spec), phases=0)


def test_a_dof_without_passive_torque_reads_zero(spec, layout):
    sim = Simulator(build_model(spec, 1, device="cpu"))
    sim.eval_jacobians()  # the standing zero pose: rest lengths are its path lengths, no passive tension
    jtp = sim.torch("jtp")[:, 6:]
    ratio = passive_to_active_ratio(sim)
    assert torch.isfinite(ratio).all()
    assert torch.all(ratio[jtp == 0] == 0)
