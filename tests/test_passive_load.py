"""Passive muscle load against the active capacity (gaitwarp.sim.passive_load)."""

import numpy as np
import pytest
import torch

from gaitwarp.gait.angles import normative_reference, sagittal_coordinates
from gaitwarp.sim.builder import build_model
from gaitwarp.sim.conditions import ConditionLayout, Conditions
from gaitwarp.sim.passive_load import (demand_to_reach_ratio, passive_to_active_ratio, reference_demand_ratio,
                                       reference_passive_ratio, torque_reach)
from gaitwarp.sim.reference_motion import ReferenceMotion
from gaitwarp.sim.simulator import Simulator

PLANTARFLEXORS = ("Gastrocnemius_Lateral_Head", "Gastrocnemius_Medial_Head", "Soleus", "Soleus1")
"""Muscles of each leg that plantarflex the ankle and have a contracture range."""


@pytest.fixture(scope="module")
def layout(spec):
    return ConditionLayout.from_spec(spec)


def _muscle_by_muscle(sim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per agent and joint DoF [A, D - 6], from the moment arms and tensions per unit activation (not J^T A):
    tau_p = sum over the DoF's muscles of r_m * F_p,m, and the sums of r_m * F_a,m over the muscles turning it
    the negative and the positive way."""
    arm = sim.torch("moment_arm").numpy()
    active, passive = sim.torch("active_tension").numpy(), sim.torch("passive_tension").numpy()
    entry_dof, entry_muscle = sim.msm.muscles.entry_dof.numpy(), sim.msm.muscles.entry_muscle.numpy()
    A, D = sim.msm.agent_count, sim.msm.dof_count
    tau_p, negative, positive = (np.zeros((A, D - 6)) for _ in range(3))
    for a in range(A):
        for d in range(6, D):
            entries = np.flatnonzero(entry_dof == d)
            r, m = arm[a, entries], entry_muscle[entries]
            torques = r * active[a, m]
            tau_p[a, d - 6] = np.sum(r * passive[a, m])
            negative[a, d - 6], positive[a, d - 6] = np.sum(torques[torques < 0]), np.sum(torques[torques > 0])
    return tau_p, negative, positive


def test_ratio_is_the_passive_torque_over_the_muscles_summed_one_by_one(spec, layout):
    # A contracted body in a stepping pose, against the ratio recomputed muscle by muscle: tau_p over the active
    # torque on the side opposing it.
    conditions = Conditions.healthy(layout, 2, "cpu")
    conditions.muscle_length[1] = torch.as_tensor(layout.lower["muscle_length"], dtype=torch.float32)
    sim = Simulator(build_model(spec, 2, device="cpu", conditions=conditions))
    reference = ReferenceMotion.from_bvh(spec)
    q, _ = reference.pose(torch.tensor([0.2, 0.6]))
    sim.reset(joint_q=q)
    sim.eval_jacobians()
    ratio = passive_to_active_ratio(sim).numpy()
    tau_p, negative, positive = _muscle_by_muscle(sim)
    opposing = np.where(tau_p > 0, -negative, positive)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = np.where(tau_p == 0, 0.0, np.abs(tau_p) / opposing)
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
    assert ratio.shape == (4, 2, sim.msm.dof_count - 6)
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


def test_reach_is_the_passive_torque_plus_each_sides_muscles_summed_one_by_one(spec, layout):
    # A contracted and weakened body in a stepping pose: the least and most torque at each DoF recomputed muscle
    # by muscle, tau_p + the sum of r_m * F_a,m over the muscles turning it the one way or the other.
    conditions = Conditions.healthy(layout, 2, "cpu")
    conditions.muscle_length[1] = torch.as_tensor(layout.lower["muscle_length"], dtype=torch.float32)
    conditions.muscle_force[1] = torch.as_tensor(layout.lower["muscle_force"], dtype=torch.float32)
    sim = Simulator(build_model(spec, 2, device="cpu", conditions=conditions))
    q, _ = ReferenceMotion.from_bvh(spec).pose(torch.tensor([0.3, 0.8]))
    sim.reset(joint_q=q)
    sim.eval_jacobians()
    lowest, highest = (t.numpy() for t in torque_reach(sim))
    tau_p, negative, positive = _muscle_by_muscle(sim)
    expected = np.stack([tau_p + negative, tau_p + positive])
    scale = np.abs(expected).max()
    np.testing.assert_allclose(lowest, expected[0], rtol=2e-4, atol=1e-5 * scale)
    np.testing.assert_allclose(highest, expected[1], rtol=2e-4, atol=1e-5 * scale)
    assert np.all(lowest <= highest)
    assert np.abs(highest[1]).sum() < np.abs(highest[0]).sum()  # 5 % of the force at most: less reach


def test_demand_to_reach_ratio_on_each_side():
    demand = torch.tensor([10.0, -10.0, 10.0, -10.0, 0.0, 1.0, -1.0, 0.0, 0.0, 5.0])
    lowest = torch.tensor([-30.0, -5.0, 4.0, 2.0, 0.0, 4.0, -8.0, 1.0, -1.0, -2.0])
    highest = torch.tensor([20.0, 40.0, 8.0, 9.0, 0.0, 8.0, -4.0, 3.0, 2.0, 0.0])
    # 10 of 20 up; 10 of 5 down; 10 of 8 up; down where even full activation leaves +2: out of reach; no demand
    # of a DoF with no reach; 1 up where relaxed it already gives 4; -1 where it gives -4 at the least; no
    # demand where it gives 1 at the least; none where it can give 0; up where it cannot turn it up at all.
    np.testing.assert_allclose(demand_to_reach_ratio(demand, lowest, highest).numpy(),
                               [0.5, 2.0, 1.25, np.inf, 0.0, 4.0, 4.0, np.inf, 0.0, np.inf])
    # Within reach exactly where lowest <= demand <= highest.
    grid = torch.arange(-48, 49) / 4.0  # quarters, exact at the ends of the reach
    low, high = torch.full_like(grid, -3.0), torch.full_like(grid, 7.0)
    inside = (grid >= -3.0) & (grid <= 7.0)
    assert torch.equal(demand_to_reach_ratio(grid, low, high) <= 1.0, inside)
    assert torch.equal(demand_to_reach_ratio(grid, low + 5.0, high) <= 1.0, (grid >= 2.0) & (grid <= 7.0))


def test_weak_calf_cannot_give_push_off_torque_and_the_other_leg_can(spec, layout):
    # The right calf muscles at 5 % of their force: an ankle push-off torque of 1.5 N m/kg (the healthy adult's
    # peak plantarflexor moment, Winter 1991) lies within the healthy ankles' reach over the normative cycle and
    # beyond the weak right one's, the left leg unchanged. Plantar flexion is the soleus's side of the DoF.
    reference = normative_reference(spec, ReferenceMotion.from_bvh(spec))
    conditions = Conditions.healthy(layout, 2, "cpu")
    for name in PLANTARFLEXORS:
        m = spec.muscle_index(f"R_{name}")
        conditions.muscle_force[1, m] = float(layout.lower["muscle_force"][m])
    sim = Simulator(build_model(spec, 2, device="cpu", conditions=conditions))
    right, left = sagittal_coordinates(spec, "R")["ankle"] - 7, sagittal_coordinates(spec, "L")["ankle"] - 7
    sim.reset(joint_q=reference.pose(torch.zeros(2))[0])
    sim.eval_jacobians()
    soleus = (sim.msm.muscles.entry_dof.numpy() == right + 6) & (
        sim.msm.muscles.entry_muscle.numpy() == spec.muscle_index("R_Soleus"))
    plantar = np.sign(sim.torch("moment_arm").numpy()[0, soleus][0])
    demand = torch.zeros((4, sim.msm.dof_count - 6))
    demand[:, [right, left]] = float(plantar * 1.5 * spec.total_mass)
    ratio = reference_demand_ratio(sim, reference, demand).numpy()
    assert ratio.shape == (4, 2, sim.msm.dof_count - 6)
    healthy, weak = ratio[:, 0], ratio[:, 1]
    assert healthy[:, [right, left]].max() < 1.0
    assert np.all(weak[:, right] > 1.0)
    np.testing.assert_allclose(weak[:, left], healthy[:, left], rtol=1e-5)
    # Per body, in proportion: twice the demand reads twice the ratio.
    doubled = reference_demand_ratio(sim, reference, demand, scale=torch.tensor([2.0, 1.0])).numpy()
    np.testing.assert_allclose(doubled[:, 0], 2.0 * healthy, rtol=1e-5)
    np.testing.assert_allclose(doubled[:, 1], weak, rtol=1e-5)
