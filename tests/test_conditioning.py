"""Conditioning (weakness, contracture, skeleton scale, femoral torsion) against hand-derived references.

Every expectation is computed here in NumPy float64 from the reference model (the packaged asset
``spec``, or the source XML ``source_spec``) and the published rules (``/work/shared/model/README.md``):

* weakness multiplies f0; contracture multiplies the rest length l_mt0 (the zero-pose path length);
* a skeleton scale multiplies body-frame lengths (global: every axis of every body but the head; per
  bone: the body-frame axis of its largest box size), the mass with the volume;
* torsion turns the femur about its hip->knee line at the hip; > 0 turns the distal femur internally
  (``Conditions.torsion``, ``builder.py``);
* each agent stands on the ground (``builder.GROUND_CLEARANCE`` = 0).

Layout: agent a's body b is flat index a * 23 + b (shapes a * shape_count + s); joint j's child is body j.
"""

from __future__ import annotations

import re

import newton
import numpy as np
import pytest
import torch

from gaitwarp.sim.builder import build_model
from gaitwarp.sim.conditions import FIELDS, Conditions
from gaitwarp.sim.simulator import Simulator, SimulatorConfig

_POS_TOL = 1e-6
"""World / body-frame positions [m] of order 1 m held in float32 (ulp 1.2e-7) after a few transforms."""
_ROT_TOL = 1e-6
"""Rotation-matrix entries held as float32 unit quaternions."""
_F32_RTOL = 1e-6
"""Relative float32 rounding of a value produced by a few float32 operations (ulp 6e-8 each)."""
_L_NORM_TOL = 1e-6
"""Absolute error of the kernels' float32 normalised fibre length l~ = (L / l_mt0 - lt) / lm, l~ ~ 1
(L and l_mt0 come from the same float32 path, so L / l_mt0 = 1 / c to a few ulps)."""
_GROUND_TOL = 1e-5
"""Height [m] of the lowest foot-box corner above y = 0 (the brief's bound)."""
_TRAJECTORY_TOL = 1e-5
"""body_q of two simulators that should be the same after 20 substeps [m, quaternion]."""

_KSHAPE_ACTIVE = 0.45
_KPE, _E0 = 5.5, 0.3
AGENTS = 4


# --- independent references -----------------------------------------------------------------------------
def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions stored (x, y, z, w) (Newton/Warp order), [..., 4] -> [..., 3, 3]."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: R = I + sin(a) K + (1 - cos(a)) K^2 for the unit axis's cross-product matrix K."""
    x, y, z = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def _box_inertia(mass: float, size: np.ndarray) -> np.ndarray:
    """Solid box about its centre: I_xx = m (y^2 + z^2) / 12, I_yy = m (x^2 + z^2) / 12, I_zz = m (x^2 + y^2) / 12."""
    x, y, z = size
    return np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) * mass / 12.0


def _readme_active(l_norm):
    """f_A(l~) = exp(-(l~ - 1)^2 / 0.45) (model README)."""
    return np.exp(-((l_norm - 1.0) ** 2) / _KSHAPE_ACTIVE)


def _readme_passive(l_norm):
    """f_P(l~) = (exp(5.5 (l~ - 1) / 0.3) - 1) / (e^5.5 - 1) for l~ >= 1, else 0 (model README)."""
    return np.where(l_norm >= 1.0, np.expm1(_KPE * (l_norm - 1.0) / _E0) / np.expm1(_KPE), 0.0)


def _readme_slopes(l_norm):
    """|d f_A / d l~| and |d f_P / d l~|, to turn the l~ rounding bound into a force bound."""
    d_active = np.abs(2.0 * (l_norm - 1.0) / _KSHAPE_ACTIVE) * _readme_active(l_norm)
    d_passive = np.where(l_norm >= 1.0, _KPE / _E0 * np.exp(_KPE * (l_norm - 1.0) / _E0) / np.expm1(_KPE), 0.0)
    return d_active, d_passive


def _local(spec, b: int, world_point: np.ndarray) -> np.ndarray:
    """A zero-pose world point in body b's frame: R_b^T (p - x_b), from the model's body frames."""
    return _quat_matrix(spec.body_xform[b, 3:]).T @ (np.asarray(world_point) - spec.body_xform[b, :3])


def _zero_pose_path_length(spec) -> np.ndarray:
    """Polyline length of every muscle through its zero-pose world waypoints (README: l_mt0), [M], float64."""
    start, p = spec.muscle_waypoint_start, spec.waypoint_position
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.array([seg[start[m]:start[m + 1] - 1].sum() for m in range(spec.muscle_count)])


def _body_scale(spec, layout, skeleton_row: np.ndarray) -> np.ndarray:
    """Per-axis body-frame scale of every body for one agent (README rule), [B, 3]."""
    scale = np.ones((spec.body_count, 3))
    g = float(skeleton_row[layout.skeleton_names.index("global")])
    for b, name in enumerate(spec.body_name):
        if name != "Head":
            scale[b] *= g
        if name in layout.skeleton_names:
            scale[b, int(np.argmax(spec.body_box_size[b]))] *= float(skeleton_row[layout.skeleton_names.index(name)])
    return scale


def _random_conditions(layout, count: int, seed: int) -> Conditions:
    """Every column uniform in its [lower, upper] (fixed [1, 1] columns stay 1), float32."""
    rng = np.random.default_rng(seed)
    fields = [torch.as_tensor(rng.uniform(layout.lower[f], layout.upper[f], (count, layout.lower[f].shape[0])),
                              dtype=torch.float32) for f in FIELDS]
    return Conditions(*fields)


# --- model views --------------------------------------------------------------------------------------
def _bodies(msm, name: str) -> np.ndarray:
    """A per-body Newton model array as [agents, bodies, ...]."""
    a = getattr(msm.model, name).numpy()
    return a.reshape(msm.agent_count, msm.body_count, *a.shape[1:])


def _joints(msm, name: str) -> np.ndarray:
    a = getattr(msm.model, name).numpy()
    return a.reshape(msm.agent_count, msm.joint_count, *a.shape[1:])


def _box_half_extent(msm) -> np.ndarray:
    """shape_scale (box half extents [m]) of each agent's body boxes, [agents, bodies, 3]."""
    S = msm.shape_count
    scale = msm.model.shape_scale.numpy()[:msm.agent_count * S].reshape(msm.agent_count, S, 3)
    shape_body = msm.model.shape_body.numpy()[:S]  # agent 0: flat body index == agent-local body index
    out = np.empty((msm.agent_count, msm.body_count, 3), np.float32)
    out[:, shape_body] = scale
    return out


def _written_arrays(msm) -> dict[str, np.ndarray]:
    """Every array write_conditions writes, as host copies."""
    m, mm = msm.model, msm.muscles
    names = ("body_mass", "body_inv_mass", "body_inertia", "body_inv_inertia", "joint_X_p", "joint_X_c",
             "shape_scale", "joint_q", "joint_qd")
    out = {n: getattr(m, n).numpy().copy() for n in names}
    out.update(muscle_f0=mm.muscle_f0.numpy().copy(), muscle_l_mt0=mm.muscle_l_mt0.numpy().copy(),
               anchor_local=msm.anchor_local_scaled())
    return out


_STATE_NAMES = ("joint_q", "joint_qd", "body_q", "body_qd", "activation", "muscle_excitation", "diverged")
"""The simulation state proper. The muscle path/tension fields (waypoint_world, length, tension, ...) are
derived from it: step() evaluates them before the solver moves the bodies, and any reset re-evaluates
them for every agent at the current pose, so after a step they legitimately change for all agents."""


def _state_arrays(sim) -> dict[str, np.ndarray]:
    return {n: sim.torch(n).numpy().copy() for n in _STATE_NAMES}


def _per_agent(msm, name: str, a: np.ndarray) -> np.ndarray:
    """Reshape a written array to [agents, ...] (flat Newton arrays; the ground shape dropped)."""
    A = msm.agent_count
    if name == "shape_scale":
        return a[:A * msm.shape_count].reshape(A, msm.shape_count, -1)
    return a.reshape(A, -1, *a.shape[1:]) if a.shape[0] != A else a


def _lowest_foot_corner(spec, msm, body_q: np.ndarray) -> np.ndarray:
    """Height [m] of the lowest corner of any foot box of each agent, from body_q [A, B, 7] and shape_scale."""
    half = _box_half_extent(msm).astype(np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    lowest = np.full(msm.agent_count, np.inf)
    for b in np.flatnonzero(spec.body_contact):
        R = _quat_matrix(body_q[:, b, 3:])  # [A, 3, 3]
        corners = np.einsum("aij,caj->aci", R, signs[:, None, :] * half[None, :, b]) + body_q[:, b, None, :3]
        lowest = np.minimum(lowest, corners[..., 1].min(axis=1))
    return lowest


# --- fixtures -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim4(spec):
    """One model of 4 agents reused by the tests below; each test writes the conditions it needs."""
    msm = build_model(spec, AGENTS, device="cpu")
    return Simulator(msm)


@pytest.fixture(scope="module")
def layout(sim4):
    return sim4.msm.condition_layout


def _set_pose(sim, pose: np.ndarray) -> None:
    """Same joint angles (not the root) for every agent, at rest, and the muscle state for them."""
    q = sim.torch("joint_q")
    q[:, 7:] = torch.as_tensor(pose, dtype=torch.float32)
    sim.torch("joint_qd")[:] = 0.0
    newton.eval_fk(sim.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
    sim.eval_muscles()


def _moderate_pose(spec, rng, amplitude=0.6) -> np.ndarray:
    lo, hi = [], []
    for b in range(1, spec.body_count):
        n = spec.joint_dof_count[b]
        lo += list(np.maximum(spec.joint_lower[b, :n], -amplitude))
        hi += list(np.minimum(spec.joint_upper[b, :n], amplitude))
    return rng.uniform(lo, hi)


# --- 1. weakness ----------------------------------------------------------------------------------------
def test_weakness_scales_isometric_force_exactly(spec, sim4, layout):
    msm, sim = sim4.msm, sim4
    weak = np.flatnonzero(layout.muscle_force_conditioned)
    assert weak.size > 0 and np.all(layout.lower["muscle_force"][weak] <= 0.05)
    half, tiny = weak[::3], weak[1::3]  # r = 0.5 and r = 0.05; weak[2::3] keep r = 1
    sim.set_conditions(Conditions.healthy(layout, AGENTS))
    sub = Conditions.healthy(layout, 2)
    sub.muscle_force[0, half] = 0.5
    sub.muscle_force[0, tiny] = 0.05
    sub.muscle_force[1, tiny] = 0.5
    sim.set_conditions(sub, agents=[1, 3])
    ratio = np.ones((AGENTS, msm.muscle_count), np.float32)
    ratio[1, half], ratio[1, tiny], ratio[3, tiny] = 0.5, 0.05, 0.5

    # f0 = reference f0 x r: one float32 product of the float32 reference and the float32 ratio.
    f0 = msm.muscles.muscle_f0.numpy()
    ref_f0 = spec.muscle_f0.astype(np.float32)
    np.testing.assert_allclose(f0, ref_f0[None] * ratio, rtol=1e-7, atol=0)
    np.testing.assert_array_equal(f0[[0, 2]], np.broadcast_to(ref_f0, (2, msm.muscle_count)))  # unlisted agents
    np.testing.assert_allclose(f0.astype(np.float64), spec.muscle_f0[None] * ratio, rtol=2e-7)

    # Identical pose and rest for every agent (weakness changes no geometry), activation 1.
    _set_pose(sim, _moderate_pose(spec, np.random.default_rng(0), amplitude=0.8))
    sim.torch("muscle_excitation")[:] = 1.0
    sim.advance_activation()
    sim.eval_muscles()
    length = sim.torch("length").numpy()
    for a in range(1, AGENTS):
        np.testing.assert_array_equal(length[a], length[0], err_msg=f"agent {a} is not at the same pose")
    active, passive = sim.torch("active_tension").numpy(), sim.torch("passive_tension").numpy()
    tension = sim.torch("tension").numpy()
    # The pose must stretch some weakened muscles so that the passive check is not 0 == 0.
    assert np.count_nonzero(passive[0, np.concatenate([half, tiny])] > 1.0) >= 5
    assert np.count_nonzero(active[0] > 1.0) > 100
    for a in range(AGENTS):
        np.testing.assert_allclose(active[a], active[0] * ratio[a], rtol=_F32_RTOL, err_msg=f"active, agent {a}")
        np.testing.assert_allclose(passive[a], passive[0] * ratio[a], rtol=_F32_RTOL, err_msg=f"passive, agent {a}")
        np.testing.assert_allclose(tension[a], (active[0] + passive[0]) * ratio[a], rtol=_F32_RTOL,
                                   err_msg=f"tension, agent {a}")
    # Nothing else about the agents changed.
    np.testing.assert_array_equal(msm.muscles.muscle_l_mt0.numpy()[1:], np.broadcast_to(
        msm.muscles.muscle_l_mt0.numpy()[0], (AGENTS - 1, msm.muscle_count)))


# --- 2. contracture -------------------------------------------------------------------------------------
def test_contracture_shifts_force_length_curve(spec, sim4, layout):
    msm, sim = sim4.msm, sim4
    short = np.flatnonzero(layout.muscle_length_conditioned)
    assert short.size > 0
    rng = np.random.default_rng(5)
    c = Conditions.healthy(layout, AGENTS)
    c.muscle_length[1, short] = torch.as_tensor(rng.uniform(layout.lower["muscle_length"][short], 1.0),
                                                dtype=torch.float32)
    c.muscle_length[2, short] = torch.as_tensor(layout.lower["muscle_length"][short], dtype=torch.float32)
    c.muscle_length[3, short[::2]] = 0.9
    sim.set_conditions(c)
    ratio = c.muscle_length.numpy().astype(np.float64)

    # l_mt0 = c x the zero-pose polyline length of the source waypoints (translation onto the ground
    # does not change lengths); float32 waypoints of order 1 m: a few 1e-7 m per segment.
    healthy = _zero_pose_path_length(spec)
    l_mt0 = msm.muscles.muscle_l_mt0.numpy()
    np.testing.assert_allclose(l_mt0, ratio * healthy[None], rtol=_F32_RTOL, atol=2e-6)

    # Zero pose, at rest (v = 0 so f_V = 1), activation 1; no pennation in this model (cos = 1).
    assert np.all(spec.muscle_pennation == 0.0)
    sim.torch("muscle_excitation")[:] = 1.0
    sim.advance_activation()
    sim.eval_muscles()
    np.testing.assert_array_equal(sim.torch("velocity").numpy(), 0.0)
    active, passive = sim.torch("active_tension").numpy(), sim.torch("passive_tension").numpy()
    f0 = spec.muscle_f0[None]
    # L / l_mt0 = 1 / c at the zero pose: l~ = (1/c - lt) / lm.
    l_norm = (1.0 / ratio - spec.muscle_lt[None]) / spec.muscle_lm[None]
    d_active, d_passive = _readme_slopes(l_norm)
    exp_active, exp_passive = f0 * _readme_active(l_norm), f0 * _readme_passive(l_norm)
    # Bound: f0 |f'(l~)| x (l~ rounding) + float32 rounding of the product.
    assert np.all(np.abs(active - exp_active) <= f0 * d_active * _L_NORM_TOL + _F32_RTOL * exp_active + 1e-6)
    assert np.all(np.abs(passive - exp_passive) <= f0 * d_passive * _L_NORM_TOL + _F32_RTOL * exp_passive + 1e-6)
    # A contracture that stretches the fibre past its optimal length gives passive tension.
    stretched = l_norm > 1.0 + 1e-4
    assert np.count_nonzero(stretched) > 20
    assert np.all(passive[stretched] > 0.0)
    assert np.all(passive[0] == 0.0)  # the healthy zero pose is slack everywhere (lm + lt >= 1)
    np.testing.assert_allclose(sim.torch("tension").numpy(), active + passive, rtol=_F32_RTOL)


# --- 3. skeleton scale ------------------------------------------------------------------------------------
def test_bone_scale_stretches_femur_long_axis(spec, source_spec, sim4, layout):
    msm, sim = sim4.msm, sim4
    femur, tibia, pelvis = spec.body_index("FemurL"), spec.body_index("TibiaL"), spec.body_index("Pelvis")
    col = layout.skeleton_names.index("FemurL")
    scales = {1: float(layout.lower["skeleton"][col]), 2: 0.95}
    c = Conditions.healthy(layout, AGENTS)
    for a, s in scales.items():
        c.skeleton[a, col] = s
    sim.set_conditions(c)

    np.testing.assert_array_equal(msm.model.joint_child.numpy()[:msm.joint_count], np.arange(msm.joint_count))
    axis = int(np.argmax(source_spec.body_box_size[femur]))  # the femur's long axis in its own frame
    assert axis == 1
    hip_local = _local(source_spec, femur, source_spec.joint_position[femur])
    knee_local = _local(source_spec, femur, source_spec.joint_position[tibia])
    X_p, X_c = _joints(msm, "joint_X_p"), _joints(msm, "joint_X_c")
    mass, inertia, half = _bodies(msm, "body_mass"), _bodies(msm, "body_inertia"), _box_half_extent(msm)
    inv_mass, inv_inertia = _bodies(msm, "body_inv_mass"), _bodies(msm, "body_inv_inertia")
    anchor_body, anchor_local = msm.muscles.anchor_body.numpy(), msm.anchor_local_scaled()
    on_femur = anchor_body == femur
    assert np.count_nonzero(on_femur) > 50
    ref_anchor = np.array([_local(source_spec, femur, p) for p in source_spec.waypoint_position])  # [W, 3]
    body_q = sim.torch("body_q").numpy().astype(np.float64)

    for a, s in [(0, 1.0), (3, 1.0), *scales.items()]:
        e = np.ones(3)
        e[axis] = s
        msg = f"agent {a}, FemurL scale {s}"
        np.testing.assert_allclose(X_p[a, tibia, :3], e * knee_local, atol=_POS_TOL, err_msg=msg)
        np.testing.assert_allclose(X_c[a, femur, :3], e * hip_local, atol=_POS_TOL, err_msg=msg)
        expected_anchor = np.broadcast_to(ref_anchor[:, None, :] * e, anchor_local[a].shape)
        np.testing.assert_allclose(anchor_local[a][on_femur], expected_anchor[on_femur], atol=_POS_TOL, err_msg=msg)
        np.testing.assert_allclose(mass[a, femur], source_spec.body_mass[femur] * s, rtol=_F32_RTOL, err_msg=msg)
        np.testing.assert_allclose(inv_mass[a, femur], 1.0 / (source_spec.body_mass[femur] * s), rtol=_F32_RTOL)
        size = source_spec.body_box_size[femur] * e
        np.testing.assert_allclose(half[a, femur], size / 2.0, rtol=_F32_RTOL, err_msg=msg)
        box = _box_inertia(source_spec.body_mass[femur] * s, size)
        np.testing.assert_allclose(inertia[a, femur], box, rtol=_F32_RTOL, atol=1e-9, err_msg=msg)
        np.testing.assert_allclose(inv_inertia[a, femur], np.linalg.inv(box), rtol=1e-5, err_msg=msg)
        # Zero pose: the hip centre seen from the pelvis, the knee centre seen from the tibia (both unscaled).
        hip_w = body_q[a, pelvis, :3] + _quat_matrix(body_q[a, pelvis, 3:]) @ _local(
            source_spec, pelvis, source_spec.joint_position[femur])
        knee_w = body_q[a, tibia, :3] + _quat_matrix(body_q[a, tibia, 3:]) @ _local(
            source_spec, tibia, source_spec.joint_position[tibia])
        expected = np.linalg.norm(e * (knee_local - hip_local))
        np.testing.assert_allclose(np.linalg.norm(knee_w - hip_w), expected, atol=2 * _POS_TOL, err_msg=msg)
    # The scaled femur really is shorter: 0.9 of the healthy hip->knee span along the long axis.
    assert abs(np.linalg.norm(knee_local - hip_local) - 0.395) < 0.01

    # Every other body, joint frame and anchor is bit-identical to the healthy agent 0.
    others = np.array([b for b in range(spec.body_count) if b != femur])
    for a in scales:
        for name, arr in [("mass", mass), ("inertia", inertia), ("half extent", half)]:
            np.testing.assert_array_equal(arr[a, others], arr[0, others], err_msg=name)
        np.testing.assert_array_equal(np.delete(X_p[a], tibia, 0), np.delete(X_p[0], tibia, 0))
        np.testing.assert_array_equal(np.delete(X_c[a], femur, 0), np.delete(X_c[0], femur, 0))
        np.testing.assert_array_equal(X_p[a, tibia, 3:], X_p[0, tibia, 3:])  # rotations untouched
        np.testing.assert_array_equal(X_c[a, femur, 3:], X_c[0, femur, 3:])
        np.testing.assert_array_equal(anchor_local[a][~on_femur], anchor_local[0][~on_femur])
    # Healthy agent 0 is the reference anatomy.
    np.testing.assert_allclose(mass[0], spec.body_mass, rtol=_F32_RTOL)
    np.testing.assert_allclose(half[0], spec.body_box_size / 2.0, rtol=_F32_RTOL)


def test_global_scale_scales_all_but_head_and_stands_on_ground(spec, sim4, layout):
    msm, sim = sim4.msm, sim4
    head = spec.body_index("Head")
    assert spec.body_mass[head] == 5.5 and abs(spec.total_mass - 72.9) < 1e-9
    c = Conditions.healthy(layout, AGENTS)
    g_values = np.array([1.0, 0.85, 0.9, 0.93])
    c.skeleton[:, 0] = torch.as_tensor(g_values, dtype=torch.float32)
    # Agent 3 also has shorter bones on one side and twisted femurs: it must stand on the ground too.
    for name in ("FemurL", "TibiaR", "ArmL"):
        c.skeleton[3, layout.skeleton_names.index(name)] = 0.9
    c.torsion[3] = torch.tensor([0.55, -0.55])
    sim.set_conditions(c)
    g = c.skeleton[:, 0].numpy().astype(np.float64)  # the float32 values actually written

    mass, half = _bodies(msm, "body_mass"), _box_half_extent(msm)
    X_p, X_c = _joints(msm, "joint_X_p"), _joints(msm, "joint_X_c")
    not_head = np.array([b for b in range(spec.body_count) if b != head])
    for a in range(3):
        np.testing.assert_allclose(mass[a, not_head], spec.body_mass[not_head] * g[a] ** 3, rtol=_F32_RTOL)
        np.testing.assert_allclose(half[a, not_head], spec.body_box_size[not_head] / 2 * g[a], rtol=_F32_RTOL)
        np.testing.assert_array_equal(mass[a, head], np.float32(5.5))
        np.testing.assert_allclose(half[a, head], spec.body_box_size[head] / 2, rtol=_F32_RTOL)
        # Total mass: everything but the 5.5 kg head scales with the volume.
        np.testing.assert_allclose(mass[a].astype(np.float64).sum(), (72.9 - 5.5) * g[a] ** 3 + 5.5, rtol=1e-6)
        # Joint offsets are body-frame lengths of the parent (X_p) and child (X_c): head child frame unscaled.
        np.testing.assert_allclose(X_p[a, 1:, :3], X_p[0, 1:, :3] * g[a], atol=_POS_TOL, err_msg=f"agent {a}")
        child_scale = np.where(np.arange(spec.body_count) == head, 1.0, g[a])[1:, None]
        np.testing.assert_allclose(X_c[a, 1:, :3], X_c[0, 1:, :3] * child_scale, atol=_POS_TOL)

    # Every agent stands on the ground: the lowest foot-box corner is at y = 0.
    lowest = _lowest_foot_corner(spec, msm, sim.torch("body_q").numpy().astype(np.float64))
    np.testing.assert_allclose(lowest, 0.0, atol=_GROUND_TOL)
    # ... also in the model's own zero pose (model.joint_q), the pose every reset returns to.
    state = msm.model.state()
    newton.eval_fk(msm.model, msm.model.joint_q, msm.model.joint_qd, state)
    np.testing.assert_allclose(_lowest_foot_corner(spec, msm, state.body_q.numpy().reshape(AGENTS, -1, 7)),
                               0.0, atol=_GROUND_TOL)


def test_random_conditions_stand_on_ground_and_place_waypoints(spec, sim4, layout):
    """(c): a single-body anchor on body b is at body_q(b) * (diag(s_b) local_ref) at the zero pose."""
    msm, sim = sim4.msm, sim4
    c = _random_conditions(layout, AGENTS, seed=3)
    c.skeleton[0] = torch.as_tensor(layout.lower["skeleton"], dtype=torch.float32)  # all bones shortest
    c.torsion[0] = torch.as_tensor(layout.upper["torsion"], dtype=torch.float32)
    sim.set_conditions(c)
    body_q = sim.torch("body_q").numpy().astype(np.float64)
    np.testing.assert_allclose(_lowest_foot_corner(spec, msm, body_q), 0.0, atol=_GROUND_TOL)

    anchor_body = msm.muscles.anchor_body.numpy()
    single = np.flatnonzero(anchor_body[:, 1] < 0)
    assert single.size > 500
    b = anchor_body[single, 0]
    ref_local = np.array([_local(spec, int(bb), spec.waypoint_position[w]) for w, bb in zip(single, b)])
    world = sim.torch("waypoint_world").numpy()
    for a in range(AGENTS):
        s = _body_scale(spec, layout, c.skeleton[a].numpy().astype(np.float64))
        R = _quat_matrix(body_q[a, b, 3:])
        expected = np.einsum("wij,wj->wi", R, s[b] * ref_local) + body_q[a, b, :3]
        np.testing.assert_allclose(world[a, single], expected, atol=_POS_TOL, err_msg=f"agent {a}")
        # The stored anchors are the scaled reference anchors.
        np.testing.assert_allclose(msm.anchor_local_scaled()[a, single, 0], s[b] * ref_local, atol=_POS_TOL)


def test_random_conditions_give_box_inertias_and_own_rest_lengths(spec, sim4, layout):
    """Global x bone scales and torsion together: mass ~ volume, solid-box inertia of the scaled box, and
    l_mt0 = contracture x the agent's own zero-pose path (blended waypoints included)."""
    msm, sim = sim4.msm, sim4
    c = _random_conditions(layout, AGENTS, seed=17)
    sim.set_conditions(c)
    mass, inertia, half = _bodies(msm, "body_mass"), _bodies(msm, "body_inertia"), _box_half_extent(msm)
    body_q = sim.torch("body_q").numpy().astype(np.float64)
    anchor_body, anchor_weight = msm.muscles.anchor_body.numpy(), msm.muscles.anchor_weight.numpy()
    W = spec.waypoint_count
    ref_local = np.zeros((W, 2, 3))
    for w in range(W):
        for k in range(2):
            if anchor_body[w, k] >= 0:
                ref_local[w, k] = _local(spec, int(anchor_body[w, k]), spec.waypoint_position[w])
    start = spec.muscle_waypoint_start
    for a in range(AGENTS):
        s = _body_scale(spec, layout, c.skeleton[a].numpy().astype(np.float64))
        m = spec.body_mass * s.prod(axis=1)
        np.testing.assert_allclose(mass[a], m, rtol=_F32_RTOL, err_msg=f"agent {a}")
        np.testing.assert_allclose(half[a], spec.body_box_size * s / 2.0, rtol=_F32_RTOL, err_msg=f"agent {a}")
        box = np.array([_box_inertia(m[b], spec.body_box_size[b] * s[b]) for b in range(spec.body_count)])
        np.testing.assert_allclose(inertia[a], box, rtol=2 * _F32_RTOL, atol=1e-9, err_msg=f"agent {a}")
        # Waypoint p = sum_k w_k (R_bk diag(s_bk) local_k + x_bk), then the polyline length.
        world = np.zeros((W, 3))
        for k in range(2):
            used = anchor_body[:, k] >= 0
            bk = anchor_body[used, k]
            x = np.einsum("wij,wj->wi", _quat_matrix(body_q[a, bk, 3:]), s[bk] * ref_local[used, k]) + body_q[a, bk, :3]
            world[used] += anchor_weight[used, k, None] * x
        seg = np.linalg.norm(np.diff(world, axis=0), axis=1)
        path = np.array([seg[start[i]:start[i + 1] - 1].sum() for i in range(spec.muscle_count)])
        ratio = c.muscle_length[a].numpy().astype(np.float64)
        np.testing.assert_allclose(msm.muscles.muscle_l_mt0.numpy()[a], ratio * path, rtol=_F32_RTOL, atol=2e-6,
                                   err_msg=f"agent {a}")


# --- 4. torsion -----------------------------------------------------------------------------------------
def test_torsion_rotates_femur_about_hip_knee_line(spec, sim4, layout):
    sim = sim4
    legs = {}
    for side in "RL":
        names = [f"{n}{side}" for n in ("Femur", "Tibia", "Talus", "FootPinky", "FootThumb")]
        legs[side] = [spec.body_index(n) for n in names]
    pelvis = spec.body_index("Pelvis")
    col = {side: layout.torsion_names.index(f"Femur{side}") for side in "RL"}
    tau = 0.5
    c = Conditions.healthy(layout, AGENTS)
    c.torsion[1, col["R"]] = tau
    c.torsion[2, col["L"]] = tau
    c.torsion[3, :] = tau
    sim.set_conditions(c)
    tau32 = float(np.float32(tau))
    body_q = sim.torch("body_q").numpy().astype(np.float64)
    # Positions relative to the pelvis: lowering/raising the whole agent onto the ground is not torsion.
    assert np.all(body_q[:, pelvis, 3:6] == 0.0)
    rel = body_q[:, :, :3] - body_q[:, pelvis, None, :3]
    rot = _quat_matrix(body_q[:, :, 3:])

    def twist(side):
        fem, tib = legs[side][0], legs[side][1]
        hip, knee = spec.joint_position[fem], spec.joint_position[tib]
        up = (hip - knee) / np.linalg.norm(hip - knee)  # the hip->knee line, pointing up
        # Internal rotation of the distal femur: +tau about "up" on the right (x < 0), -tau on the left.
        sign = 1.0 if hip[0] < 0.0 else -1.0
        return _axis_angle(up, sign * tau32), hip - spec.body_xform[pelvis, :3], knee - spec.body_xform[pelvis, :3]

    for a, twisted in [(1, "R"), (2, "L"), (3, "RL")]:
        for side in "RL":
            fem, tib = legs[side][0], legs[side][1]
            R_t, hip, knee = twist(side) if side in twisted else (np.eye(3), *twist(side)[1:])
            for b in legs[side]:
                msg = f"agent {a}, {spec.body_name[b]}"
                np.testing.assert_allclose(rot[a, b], R_t @ rot[0, b], atol=_ROT_TOL, err_msg=msg)
                np.testing.assert_allclose(rel[a, b] - hip, R_t @ (rel[0, b] - hip), atol=_POS_TOL, err_msg=msg)
            # Hip and knee centres, carried by the twisted femur, stay where they were.
            for name, centre in (("hip", hip), ("knee", knee)):
                on_femur = rot[a, fem] @ _local(spec, fem, centre + spec.body_xform[pelvis, :3]) + rel[a, fem]
                np.testing.assert_allclose(on_femur, centre, atol=_POS_TOL, err_msg=f"agent {a} {side} {name}")
            knee_on_tibia = rot[a, tib] @ _local(spec, tib, knee + spec.body_xform[pelvis, :3]) + rel[a, tib]
            np.testing.assert_allclose(knee_on_tibia, knee, atol=_POS_TOL)
        # The rest of the body did not move relative to the pelvis.
        rest = [b for b in range(spec.body_count) if b not in legs["R"] + legs["L"]]
        np.testing.assert_allclose(rel[a, rest], rel[0, rest], atol=_POS_TOL)
        np.testing.assert_allclose(rot[a, rest], rot[0, rest], atol=_ROT_TOL)

    # Sign: the knee's forward direction (+z at the reference) turns towards the midline.
    def forward(a, b):
        return rot[a, b] @ rot[0, b].T @ np.array([0.0, 0.0, 1.0])

    for b in legs["R"][:2]:
        assert forward(1, b)[0] > 0.9 * np.sin(tau)  # right leg: towards +x
    for b in legs["L"][:2]:
        assert forward(2, b)[0] < -0.9 * np.sin(tau)  # left leg: towards -x
    # Mirror symmetry (the reference is x-mirrored): equal torsions give mirrored legs.
    M = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(spec.joint_position[legs["L"]], spec.joint_position[legs["R"]] @ M, atol=1e-12)
    for bR, bL in zip(legs["R"], legs["L"]):
        np.testing.assert_allclose(rel[3, bL], M @ rel[3, bR], atol=_POS_TOL)
        dR, dL = rot[3, bR] @ rot[0, bR].T, rot[3, bL] @ rot[0, bL].T
        np.testing.assert_allclose(dL, M @ dR @ M, atol=_ROT_TOL)
        np.testing.assert_allclose(rot[1, bR] @ rot[0, bR].T, dR, atol=_ROT_TOL)  # one-sided == two-sided
    # Negative torsion (retroversion) turns the other way.
    c.torsion[1, col["R"]] = -tau
    sim.set_conditions(c.select([1]), agents=[1])
    rot1 = _quat_matrix(sim.torch("body_q").numpy()[1, legs["R"][0], 3:].astype(np.float64))
    assert (rot1 @ rot[0, legs["R"][0]].T @ [0.0, 0.0, 1.0])[0] < -0.9 * np.sin(tau)


def test_torsion_keeps_knee_centre_of_scaled_femur(spec, sim4, layout):
    sim = sim4
    tibia, pelvis = spec.body_index("TibiaR"), spec.body_index("Pelvis")
    c = Conditions.healthy(layout, AGENTS)
    scale_col, torsion_col = layout.skeleton_names.index("FemurR"), layout.torsion_names.index("FemurR")
    c.skeleton[:, scale_col] = float(layout.lower["skeleton"][scale_col])  # 0.9 for both agents
    c.torsion[1, torsion_col] = float(layout.upper["torsion"][torsion_col])  # 0.55 for agent 1 only
    sim.set_conditions(c)
    body_q = sim.torch("body_q").numpy().astype(np.float64)
    knee_local = _local(spec, tibia, spec.joint_position[tibia])  # the tibia is not scaled
    knee = [body_q[a, tibia, :3] - body_q[a, pelvis, :3] + _quat_matrix(body_q[a, tibia, 3:]) @ knee_local
            for a in (0, 1)]
    np.testing.assert_allclose(knee[1], knee[0], atol=_POS_TOL)


# --- 5. in-place re-conditioning --------------------------------------------------------------------------
@pytest.fixture
def fresh_and_reconditioned(spec):
    """Model A built with random conditions C; model B built healthy and re-conditioned to C in place.

    Function-scoped (a build is ~0.2 s) so that the tests that step or re-condition B stay independent."""
    layout = build_model(spec, 1, device="cpu").condition_layout
    C = _random_conditions(layout, 3, seed=2024)
    msm_a = build_model(spec, 3, device="cpu", conditions=C)
    msm_b = build_model(spec, 3, device="cpu")
    sim_b = Simulator(msm_b)
    sim_b.set_conditions(C)
    return C, msm_a, Simulator(msm_a), msm_b, sim_b


def _excitations(count: int, agents: int, muscles: int, seed: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand((agents, muscles), generator=gen) for _ in range(count)]


def test_reconditioning_in_place_equals_fresh_build(fresh_and_reconditioned):
    C, msm_a, sim_a, msm_b, sim_b = fresh_and_reconditioned
    arrays_a, arrays_b = _written_arrays(msm_a), _written_arrays(msm_b)
    for name in arrays_a:
        np.testing.assert_allclose(arrays_b[name], arrays_a[name], rtol=_F32_RTOL, atol=1e-7, err_msg=name)
    # The conditions really differ between agents (a trivial C would prove nothing).
    assert not np.allclose(arrays_a["body_mass"][:23], arrays_a["body_mass"][23:46])
    np.testing.assert_allclose(sim_b.torch("body_q").numpy(), sim_a.torch("body_q").numpy(), atol=1e-6)
    for u in _excitations(20, 3, msm_a.muscle_count, seed=7):
        for sim in (sim_a, sim_b):
            sim.torch("muscle_excitation")[:] = u
            sim.step()
    q_a, q_b = sim_a.torch("body_q").numpy(), sim_b.torch("body_q").numpy()
    assert np.all(np.isfinite(q_a))
    moved = np.abs(q_a - sim_a.msm.model.body_q.numpy().reshape(q_a.shape)).max()
    assert moved > 1e-4  # the agents did move in 20 substeps
    np.testing.assert_allclose(q_b, q_a, atol=_TRAJECTORY_TOL)


def test_reconditioning_some_agents_leaves_others_bit_identical(spec, fresh_and_reconditioned):
    C, msm_a, sim_a, msm_b, sim_b = fresh_and_reconditioned
    layout = msm_b.condition_layout
    for u in _excitations(5, 3, msm_b.muscle_count, seed=8):
        sim_b.torch("muscle_excitation")[:] = u
        sim_b.step()
    before_arrays, before_state = _written_arrays(msm_b), _state_arrays(sim_b)
    new = _random_conditions(layout, 1, seed=99)
    sim_b.set_conditions(new, agents=[1])
    after_arrays, after_state = _written_arrays(msm_b), _state_arrays(sim_b)
    for name in before_arrays:
        before, after = _per_agent(msm_b, name, before_arrays[name]), _per_agent(msm_b, name, after_arrays[name])
        np.testing.assert_array_equal(after[[0, 2]], before[[0, 2]], err_msg=name)
    assert not np.array_equal(_per_agent(msm_b, "body_mass", after_arrays["body_mass"])[1],
                              _per_agent(msm_b, "body_mass", before_arrays["body_mass"])[1])
    for name in before_state:
        np.testing.assert_array_equal(after_state[name][[0, 2]], before_state[name][[0, 2]], err_msg=name)
    # Agent 1 was reset to its new standing zero pose, at rest.
    np.testing.assert_array_equal(after_state["joint_qd"][1], 0.0)
    np.testing.assert_allclose(_lowest_foot_corner(spec, msm_b, after_state["body_q"].astype(np.float64))[1], 0.0,
                               atol=_GROUND_TOL)
    f0_expected = spec.muscle_f0.astype(np.float32) * new.muscle_force[0].numpy()
    np.testing.assert_allclose(msm_b.muscles.muscle_f0.numpy()[1], f0_expected, rtol=1e-7)


def test_agent_list_maps_rows_in_order(spec, fresh_and_reconditioned):
    C, msm_a, sim_a, msm_b, sim_b = fresh_and_reconditioned
    # Row 0 (agent 0's conditions) goes to agent 2 and row 1 (agent 2's) to agent 0: a swap.
    sim_b.set_conditions(C.select([0, 2]), agents=[2, 0])
    arrays_a, arrays_b = _written_arrays(msm_a), _written_arrays(msm_b)
    for name in ("body_mass", "body_inertia", "joint_X_p", "joint_X_c", "shape_scale", "joint_q",
                 "muscle_f0", "muscle_l_mt0", "anchor_local"):
        pa, pb = _per_agent(msm_a, name, arrays_a[name]), _per_agent(msm_b, name, arrays_b[name])
        np.testing.assert_allclose(pb[2], pa[0], rtol=_F32_RTOL, atol=1e-7, err_msg=name)
        np.testing.assert_allclose(pb[0], pa[2], rtol=_F32_RTOL, atol=1e-7, err_msg=name)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(msm_b.conditions, f)[[2, 0]].numpy(), getattr(C, f)[[0, 2]].numpy())
    # Hand check of one mapped value: agent 2's FemurL mass is 7.5 g^3 s with agent 0's C row.
    col = msm_b.condition_layout.skeleton_names.index("FemurL")
    g, s = float(C.skeleton[0, 0]), float(C.skeleton[0, col])
    np.testing.assert_allclose(_bodies(msm_b, "body_mass")[2, spec.body_index("FemurL")], 7.5 * g ** 3 * s,
                               rtol=_F32_RTOL)


def test_reconditioning_some_agents_keeps_others_activation_with_dynamics(spec):
    msm = build_model(spec, 2, device="cpu")
    sim = Simulator(msm, SimulatorConfig(activation_dynamics=True))
    sim.torch("muscle_excitation")[:] = 1.0
    for _ in range(3):
        sim.step()
    before = sim.torch("activation").numpy().copy()
    assert 0.0 < before[0].max() < 1.0  # activation is still rising
    sim.set_conditions(_random_conditions(msm.condition_layout, 1, seed=1), agents=[1])
    np.testing.assert_array_equal(sim.torch("activation").numpy()[0], before[0])


# --- 6. validation --------------------------------------------------------------------------------------
def _condition_error(sim, layout, field, agent, column, value):
    c = Conditions.healthy(layout, AGENTS)
    getattr(c, field)[agent, column] = value
    with pytest.raises(ValueError) as info:
        sim.set_conditions(c)
    return str(info.value)


def _fmt(x: float) -> str:
    return re.escape(str(x))


@pytest.mark.parametrize("field, name, value", [
    ("gait", "stride", 1.3),
    ("skeleton", "global", 0.8),
    ("torsion", "FemurR", 0.6),
    ("muscle_length", "<min 0.72>", 0.5),
    ("muscle_force", "<fixed [1, 1]>", 0.9),
    ("muscle_length", "<min 0.72>", float("nan")),
    ("gait", "cadence", float("nan")),
])
def test_out_of_range_conditions_are_rejected_with_field_name_and_range(sim4, layout, field, name, value):
    msm, sim = sim4.msm, sim4
    sim.set_conditions(Conditions.healthy(layout, AGENTS))
    before = _written_arrays(msm)
    names = layout.column_names[field]
    if name == "<min 0.72>":
        column = int(np.flatnonzero(layout.lower[field] == 0.72)[0])
    elif name == "<fixed [1, 1]>":
        column = int(np.flatnonzero(~layout.muscle_force_conditioned)[0])
        assert layout.lower[field][column] == layout.upper[field][column] == 1.0
    else:
        column = names.index(name)
    agent = 2
    message = _condition_error(sim, layout, field, agent, column, value)
    lo, hi = layout.lower[field][column], layout.upper[field][column]
    pattern = (rf"conditions\.{field}\[{agent}, {column}\] \({re.escape(repr(names[column]))}\) = "
               rf"{'nan' if np.isnan(value) else '[0-9.]+'} is outside its valid range \[{_fmt(lo)}, {_fmt(hi)}\]")
    assert re.search(pattern, message), message
    # Validation happens before anything is written.
    after = _written_arrays(msm)
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)


def test_wrong_shapes_and_agent_ids_are_rejected(spec, sim4, layout):
    sim = sim4
    c = Conditions.healthy(layout, AGENTS)
    c.skeleton = torch.ones((AGENTS, len(layout.skeleton_names) - 1))
    with pytest.raises(ValueError, match=r"conditions\.skeleton has shape \(4, 8\), expected \[4, 9\]"):
        sim.set_conditions(c)
    c = Conditions.healthy(layout, AGENTS)
    c.muscle_force = torch.ones((AGENTS - 1, len(layout.column_names["muscle_force"])))
    with pytest.raises(ValueError, match=r"conditions\.muscle_force has shape \(3, 304\), expected \[4, 304\]"):
        sim.set_conditions(c)
    with pytest.raises(ValueError, match=r"3 agents listed but conditions has 4 rows"):
        sim.set_conditions(Conditions.healthy(layout, AGENTS), agents=[0, 1, 2])
    for bad in ([AGENTS], [-1], [0, AGENTS + 3]):
        with pytest.raises(ValueError, match=rf"agent ids must be in \[0, {AGENTS - 1}\]"):
            sim.set_conditions(Conditions.healthy(layout, len(bad)), agents=bad)
    # build_model validates its conditions too.
    bad = Conditions.healthy(layout, 1)
    bad.gait[0, 0] = 1.3
    with pytest.raises(ValueError, match=r"conditions\.gait\[0, 0\] \('stride'\)"):
        build_model(spec, 1, device="cpu", conditions=bad)


@pytest.mark.parametrize("bound", ["lower", "upper"])
def test_boundary_values_are_accepted(sim4, layout, bound):
    msm, sim = sim4.msm, sim4
    values = getattr(layout, bound)
    c = Conditions(*(torch.as_tensor(np.broadcast_to(values[f], (AGENTS, values[f].shape[0])).copy(),
                                     dtype=torch.float32) for f in FIELDS))
    sim.set_conditions(c)  # float32 rounding of e.g. 0.55 (> 0.55 in float64) must not be rejected
    assert np.all(np.isfinite(sim.torch("body_q").numpy()))
    np.testing.assert_allclose(msm.muscles.muscle_f0.numpy()[0], msm.spec.muscle_f0 * values["muscle_force"],
                               rtol=_F32_RTOL)
