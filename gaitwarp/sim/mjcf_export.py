"""Export of the reference musculoskeletal model as MJCF, the same model for MuJoCo (C and Warp) as our Newton one.

The exported model is what the peer timings (``scripts/peer_mujoco.py``) run natively in MuJoCo: the bodies,
joints, contacts and options of :func:`gaitwarp.sim.builder.build_agent` plus the muscles as MuJoCo
``<spatial>`` tendons driven by ``<muscle>`` actuators.

Skeleton (exact, checked against ``newton.eval_fk`` in ``tests/test_mjcf_export.py``):

* Y up (``gravity="0 -9.81 0"``); the ground plane's normal (its local z) is turned to +y.
* Bodies nest along ``body_parent``; each body's ``pos``/``quat`` is its zero-pose frame relative to its parent.
  The skeleton is lowered so the lowest foot-box corner is at ``ground_clearance`` (the builder does the same
  through the root coordinate: the source file's feet float 1.5 cm above y = 0).
* A ball joint is three ``hinge`` joints about the joint frame's x, y, z axes in that order. MuJoCo applies a
  body's joints in order, each about its axis in the frame the previous ones carried, i.e. the rotation is
  ``R(x, q0) R(y, q1) R(z, q2)`` intrinsically, as Newton's D6 joint. The joint frame is world-aligned at the
  zero pose, so its axis ``e_k`` is ``R_body^T e_k`` in the child body frame. ``qpos`` is then our
  ``joint_q`` except for the free joint's quaternion, which MuJoCo stores (w, x, y, z) and Newton (x, y, z, w).
* Armature :data:`~gaitwarp.sim.builder.JOINT_ARMATURE` and the spec's damping on every rotational DoF.
  Joint limits: ``SolverMuJoCo`` does not keep MuJoCo's default ``solreflimit``; at start-up it turns Newton's
  force-space limit gains (:data:`JOINT_LIMIT_KE`, :data:`JOINT_LIMIT_KD`) into a per-joint solref scaled by
  the DoF's ``dof_invweight0`` (soft: time constants 0.04-1.1 s, damping ratios 0.02-0.11). Its saved MJCF
  (``save_to_mjcf``) omits this, the live model has it; we write the same values (:func:`_newton_limit_solref`,
  checked against ``solver.mjw_model.jnt_solref``). For the reference anatomy only: Newton recomputes them
  per world after re-conditioning.
* Options as ``SolverMuJoCo``'s: ``implicitfast``, Newton solver, MuJoCo's default iterations/tolerances,
  multi-CCD disabled.
* Only foot boxes collide, and only with the plane: feet ``contype=0 conaffinity=1``, plane
  ``contype=1 conaffinity=0`` (a pair collides if ``contype_a & conaffinity_b or contype_b & conaffinity_a``,
  so foot-foot pairs never do); other boxes ``contype=conaffinity=0``. Friction
  :data:`~gaitwarp.sim.builder.FOOT_FRICTION` with Newton's torsional/rolling defaults (unused at condim 3).
  The boxes carry no mass (``inertiafromgeom="false"``); each body has its explicit diagonal inertia.
  (``SolverMuJoCo`` also gives geoms Newton's contact ``gap`` of 0.1 m: MuJoCo keeps contacts within it as
  inactive ones, no force; we leave it at 0.)

Muscles (rigid tendon): one site per waypoint and one ``<spatial>`` tendon through a muscle's sites, so the
tendon length is our path length ``L``. MuJoCo sites are fixed on one body and cannot blend two bodies as
our joint-blended intermediate anchors do (:func:`~gaitwarp.sim.muscle_layout.compute_anchors`): such a
waypoint's site is put on its anchor body with the largest weight. Path lengths then agree exactly at the zero
pose (both anchors coincide there) and for muscles with single-body anchors only, and approximately (mm)
elsewhere.

Muscle parameter mapping. MuJoCo's muscle (``mju_muscleGain``/``mju_muscleBias``) normalises the actuator
length as ``l~_mj = range[0] + (L - lengthrange[0]) / L0`` with ``L0 = (lengthrange[1] - lengthrange[0]) /
(range[1] - range[0])`` (its optimal fibre length) and the velocity as ``V = dL/dt / (L0 vmax)``. Ours is
``l~ = (L / l_mt0 - lt) / lm`` (fibre along a rigid tendon, ``l_mt0`` = zero-pose path length). Both are
affine in ``L``, so they agree everywhere if ``L0 = lm l_mt0`` and ``l~_mj(lt l_mt0) = 0``, i.e.::

    lengthrange = l_mt0 (lt + lm range[0], lt + lm range[1])

for any ``range``; we keep MuJoCo's default ``range = (0.75, 1.05)`` (see :data:`MUSCLE_RANGE`). The other
parameters match our curves (:mod:`gaitwarp.kernels.hill`) as closely as MuJoCo's curve shapes allow:

* ``force = f0 cos(pennation)``: peak active force (exact for zero pennation, as in the packaged model;
  MuJoCo has no pennation, so a pennated muscle's angle is frozen at its optimal-length value).
  ``scale`` is unused when ``force > 0``.
* ``vmax = MAX_CONTRACTION_VELOCITY`` (10 optimal lengths/s), as our ``v~ = v / (10 l_opt)``.
* ``fvmax = 1.8``: ours reaches 1.794 at ``v~ = 1`` (MuJoCo's plateau starts at ``V = fvmax - 1``).
* ``lmin = 0``, ``lmax = 2``: MuJoCo's piecewise-quadratic force-length curve is 1/2 at ``(1 + lmin)/2`` and
  ``(1 + lmax)/2`` and zero outside ``[lmin, lmax]``; symmetric about 1 like our Gaussian
  ``exp(-(l~-1)^2/0.45)``, within 0.08 of it on ``l~`` in [0.5, 1.5] (0.5 vs 0.57 at 0.5 and 1.5).
  A least-squares fit would ask for ``lmin < 0``.
* ``fpmax``: MuJoCo's passive force is half-quadratic from ``l~ = 1`` to ``b = (1 + lmax)/2`` then linear, tied
  to ``lmax``; ``fpmax = 1 / (0.5 ((e0)/(b - 1))^2)`` makes it ``f0`` at ``l~ = 1 + e0 = 1.3``, where ours
  (Thelen's exponential) is ``f0`` by definition. MuJoCo's is softer beyond and stiffer below.
* ``timeconst = (TAU_ACT, TAU_DEACT) = (0.01, 0.04)`` s: MuJoCo's muscle activation uses the same Millard/Thelen
  scaling ``tau_act (0.5 + 1.5 a)``, ``tau_deact / (0.5 + 1.5 a)`` as ours (we integrate it exactly, MuJoCo with
  its integrator); ``activation_dynamics=False`` in our simulator has no MuJoCo ``<muscle>`` counterpart.
* Lengthranges are given explicitly and ``<lengthrange mode="none"/>`` stops the compiler from computing them.

References: MuJoCo documentation, "Muscles" (Modeling) and ``actuator/muscle`` (XML reference);
``engine_util_misc.c`` (``mju_muscleGain``, ``mju_muscleBias``, ``mju_muscleDynamics``).
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET

import mujoco
import newton
import numpy as np

from ..kernels import hill
from .builder import FOOT_FRICTION, GROUND_CLEARANCE, JOINT_ARMATURE
from .muscle_layout import compute_anchors
from .rotations import quat_mul, quat_to_matrix
from .spec import JointType, MusculoskeletonSpec

TIMESTEP = 1.0 / 480.0
"""Default MuJoCo timestep [s]: the simulator's substep (``SimulatorConfig.dt``)."""

MUSCLE_RANGE = (0.75, 1.05)
"""MuJoCo ``range`` of every muscle (its default): the normalised fibre lengths at the ends of ``lengthrange``.
Any range gives the same forces, since ``lengthrange`` is derived from it (module docstring)."""

MUSCLE_LMIN = 0.0
"""MuJoCo ``lmin``: the force-length curve is 0 below it [optimal lengths]."""

MUSCLE_LMAX = 2.0
"""MuJoCo ``lmax``: the force-length curve is 0 above it [optimal lengths]; also sets the passive curve."""

MUSCLE_FVMAX = 1.8
"""MuJoCo ``fvmax``: lengthening force plateau [f0] (ours: 1.794 at the maximum lengthening velocity)."""

MUSCLE_FPMAX = 1.0 / (0.5 * (float(hill.FMAX_MUSCLE_STRAIN) / (0.5 * (1.0 + MUSCLE_LMAX) - 1.0)) ** 2)
"""MuJoCo ``fpmax`` [f0]: its passive force is ``f0`` at ``l~ = 1 + e0`` (1.3), as ours (5.56 for lmax = 2)."""

FOOT_TORSIONAL_FRICTION = 0.005
"""Torsional friction of the contacts (Newton's ShapeConfig default; only used with condim >= 4)."""

FOOT_ROLLING_FRICTION = 0.0001
"""Rolling friction of the contacts (Newton's ShapeConfig default; only used with condim 6)."""

_NEWTON_DOF_DEFAULTS = newton.ModelBuilder.JointDofConfig(axis=(1.0, 0.0, 0.0))

JOINT_LIMIT_KE = float(_NEWTON_DOF_DEFAULTS.limit_ke)
"""Joint-limit stiffness of our Newton joints [N m/rad] (Newton's ``JointDofConfig`` default; the builder keeps it)."""

JOINT_LIMIT_KD = float(_NEWTON_DOF_DEFAULTS.limit_kd)
"""Joint-limit damping of our Newton joints [N m s/rad] (Newton's ``JointDofConfig`` default)."""

_MJ_MINVAL = 1e-15
"""MuJoCo's ``mjMINVAL``."""


def _newton_limit_solref(ke: float, kd: float, invweight0: float, dmax: float) -> tuple[float, float]:
    """The ``solreflimit`` (timeconst, dampratio) that ``SolverMuJoCo`` gives a hinge with Newton limit gains.

    Newton's limit gains are force-space; MuJoCo scales a constraint's stiffness by the DoF's inverse weight,
    ``k_eff = k / (invweight0 (1 - dmax))``, so Newton pre-scales by ``invweight0 (1 - dmax)`` and converts
    the direct pair with ``timeconst = 2 / kd'``, ``dampratio = kd' / 2 sqrt(1 / ke')``
    (``_update_jnt_solref`` and ``kernels.convert_solref`` in ``newton/_src/solvers/mujoco``).
    """
    factor = invweight0 * (1.0 - dmax) if invweight0 > 0.0 and dmax < 1.0 else 1.0
    ke_direct = max(ke * factor, _MJ_MINVAL)
    kd_direct = max(kd * factor, _MJ_MINVAL)
    return 2.0 / kd_direct, kd_direct / 2.0 * float(np.sqrt(1.0 / ke_direct))


def _f(*values) -> str:
    """Space-separated floats with 12 significant digits (relative error < 1e-12, far below float32)."""
    return " ".join(f"{float(v):.12g}" for v in values)


def _wxyz(q: np.ndarray) -> np.ndarray:
    return np.array([q[3], q[0], q[1], q[2]])


def _lowest_foot_corner(spec: MusculoskeletonSpec) -> float:
    """Height [m] of the lowest foot-box corner in the zero pose of the spec's frames."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    lowest = np.inf
    for b in np.flatnonzero(spec.body_contact):
        rot = quat_to_matrix(spec.body_xform[b, 3:])
        corners = spec.body_xform[b, :3] + (signs * (spec.body_box_size[b] / 2.0)) @ rot.T
        lowest = min(lowest, float(corners[:, 1].min()))
    if not np.isfinite(lowest):
        raise ValueError("the spec has no contact bodies (body_contact is all False)")
    return lowest


def _check_depth_first(spec: MusculoskeletonSpec) -> None:
    """MuJoCo numbers nested bodies in depth-first pre-order; ours must already be that order (DoF order)."""
    children = [[c for c in range(spec.body_count) if spec.body_parent[c] == b] for b in range(spec.body_count)]
    roots = [b for b in range(spec.body_count) if spec.body_parent[b] < 0]
    if roots != [0]:
        raise ValueError(f"expected one root body at index 0, got roots {roots}")
    order, stack = [], [0]
    while stack:
        b = stack.pop()
        order.append(b)
        stack.extend(reversed(children[b]))
    if order != list(range(spec.body_count)):
        raise ValueError(f"bodies are not in depth-first pre-order (MuJoCo's body and DoF order): {order}")


def spec_to_mjcf(spec: MusculoskeletonSpec, *, ground_clearance: float = GROUND_CLEARANCE, timestep: float = TIMESTEP,
                 joint_limit_ke: float | None = JOINT_LIMIT_KE, joint_limit_kd: float | None = JOINT_LIMIT_KD,
                 model_name: str = "gaitwarp") -> str:
    """MJCF text of the reference model (see the module docstring for the mapping).

    Args:
        spec: The reference model (e.g. :func:`gaitwarp.sim.usd_asset.load_usd_asset`).
        ground_clearance: Height [m] of the lowest foot-box corner above the plane in the zero pose; the
            default is the builder's standing pose (:data:`gaitwarp.sim.builder.GROUND_CLEARANCE`).
        timestep: MuJoCo ``option/timestep`` [s].
        joint_limit_ke: Joint-limit stiffness [N m/rad] written as each hinge's ``solreflimit`` the way
            ``SolverMuJoCo`` converts Newton's limits (:func:`_newton_limit_solref`); None (or
            ``joint_limit_kd`` None) leaves MuJoCo's default ``solreflimit = (0.02, 1)``.
        joint_limit_kd: Joint-limit damping [N m s/rad].
        model_name: The ``<mujoco model=...>`` name.

    Returns:
        The MJCF document; load it with ``mujoco.MjModel.from_xml_string``.
    """
    _check_depth_first(spec)
    for b in range(spec.body_count):
        if JointType(spec.joint_type[b]) == JointType.FREE and spec.body_parent[b] >= 0:
            raise NotImplementedError(f"free joint on non-root body {spec.body_name[b]!r}")
    B = spec.body_count
    pos = np.asarray(spec.body_xform[:, :3], float)
    quat = np.asarray(spec.body_xform[:, 3:], float)
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    rot = quat_to_matrix(quat)
    drop = ground_clearance - _lowest_foot_corner(spec)

    root = ET.Element("mujoco", model=model_name)
    compiler = ET.SubElement(root, "compiler", angle="radian", autolimits="true", inertiafromgeom="false")
    # Lengthranges are set per actuator below; never let the compiler simulate to find them.
    ET.SubElement(compiler, "lengthrange", mode="none")
    option = ET.SubElement(root, "option", timestep=_f(timestep), gravity="0 -9.81 0", integrator="implicitfast")
    # SolverMuJoCo's default (MuJoCo 3.17 enables multi-CCD unless disabled); box-plane contacts do not use it.
    ET.SubElement(option, "flag", multiccd="disable")
    world = ET.SubElement(root, "worldbody")
    # A plane's normal is its local z: turn it to +y (Y up).
    friction = _f(FOOT_FRICTION, FOOT_TORSIONAL_FRICTION, FOOT_ROLLING_FRICTION)
    ET.SubElement(world, "geom", name="ground", type="plane", size="0 0 1", zaxis="0 1 0", contype="1",
                  conaffinity="0", condim="3", friction=friction)

    # Sites: each waypoint on its (largest-weight) anchor body, at the anchor's body-local position.
    anchors = compute_anchors(spec)
    pick = np.argmax(anchors.weight, axis=1)
    W = spec.waypoint_count
    site_body = anchors.body[np.arange(W), pick]
    site_local = anchors.local[np.arange(W), pick]
    site_name = [""] * W
    starts = spec.muscle_waypoint_start
    for m in range(spec.muscle_count):
        for k, w in enumerate(range(starts[m], starts[m + 1])):
            site_name[w] = f"{spec.muscle_name[m]}_{k}"

    elements: list[ET.Element] = [None] * B  # type: ignore[list-item]
    for b in range(B):
        parent = int(spec.body_parent[b])
        if parent < 0:
            p_rel = pos[b] + np.array([0.0, drop, 0.0])
            q_rel = quat[b]
            parent_el = world
        else:
            p_rel = rot[parent].T @ (pos[b] - pos[parent])
            q_rel = quat_mul(quat[parent] * np.array([-1.0, -1.0, -1.0, 1.0]), quat[b])
            parent_el = elements[parent]
        q_rel = q_rel / np.linalg.norm(q_rel)
        body = ET.SubElement(parent_el, "body", name=spec.body_name[b], pos=_f(*p_rel), quat=_f(*_wxyz(q_rel)))
        elements[b] = body
        inertia = np.asarray(spec.body_inertia[b], float)
        if np.abs(inertia - np.diag(np.diag(inertia))).max() > 1e-12 * max(1.0, np.abs(inertia).max()):
            raise NotImplementedError(f"body {spec.body_name[b]!r} has a non-diagonal inertia in its body frame")
        ET.SubElement(body, "inertial", pos="0 0 0", mass=_f(spec.body_mass[b]), diaginertia=_f(*np.diag(inertia)))
        jt = JointType(spec.joint_type[b])
        name = f"{spec.body_name[b]}_joint"
        if jt == JointType.FREE:
            ET.SubElement(body, "freejoint", name=name)
        else:
            anchor = rot[b].T @ (spec.joint_position[b] - pos[b])
            if jt == JointType.BALL:
                axes = [rot[b].T @ np.eye(3)[k] for k in range(3)]
            else:
                axis = np.asarray(spec.joint_axis[b], float)
                axes = [rot[b].T @ (axis / np.linalg.norm(axis))]
            for k, axis in enumerate(axes):
                attrs = dict(name=f"{name}_{'xyz'[k]}" if jt == JointType.BALL else name, type="hinge",
                             pos=_f(*anchor), axis=_f(*axis),
                             range=_f(spec.joint_lower[b, k], spec.joint_upper[b, k]),
                             armature=_f(JOINT_ARMATURE))
                if spec.joint_damping[b] != 0.0:
                    attrs["damping"] = _f(spec.joint_damping[b])
                ET.SubElement(body, "joint", **attrs)
        contact = bool(spec.body_contact[b])
        ET.SubElement(body, "geom", name=f"{spec.body_name[b]}_box", type="box",
                      size=_f(*(np.asarray(spec.body_box_size[b], float) / 2.0)),
                      contype="0", conaffinity="1" if contact else "0", condim="3", friction=friction)
        for w in np.flatnonzero(site_body == b):
            ET.SubElement(body, "site", name=site_name[w], pos=_f(*site_local[w]))

    # Zero-pose path lengths (site world positions are the waypoints there).
    path = [spec.waypoint_position[starts[m]:starts[m + 1]] for m in range(spec.muscle_count)]
    l_mt0 = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in path])
    tendon = ET.SubElement(root, "tendon")
    actuator = ET.SubElement(root, "actuator")
    r0, r1 = MUSCLE_RANGE
    timeconst = _f(hill.TAU_ACT, hill.TAU_DEACT)
    vmax = float(hill.MAX_CONTRACTION_VELOCITY)
    for m in range(spec.muscle_count):
        name = spec.muscle_name[m]
        spatial = ET.SubElement(tendon, "spatial", name=name)
        for w in range(starts[m], starts[m + 1]):
            ET.SubElement(spatial, "site", site=site_name[w])
        lm, lt = float(spec.muscle_lm[m]), float(spec.muscle_lt[m])
        # l~_mj = range0 + (L - lr0) / L0 with L0 = lm l_mt0 equals ours (L / l_mt0 - lt) / lm.
        lengthrange = l_mt0[m] * np.array([lt + lm * r0, lt + lm * r1])
        ET.SubElement(actuator, "muscle", name=name, tendon=name,
                      force=_f(spec.muscle_f0[m] * np.cos(spec.muscle_pennation[m])),
                      lengthrange=_f(*lengthrange), range=_f(r0, r1), lmin=_f(MUSCLE_LMIN), lmax=_f(MUSCLE_LMAX),
                      vmax=_f(vmax), fpmax=_f(MUSCLE_FPMAX), fvmax=_f(MUSCLE_FVMAX), timeconst=timeconst)
    if joint_limit_ke is not None and joint_limit_kd is not None:
        # dof_invweight0 comes from MuJoCo's compiler (mj_setConst at qpos0): compile once without the limit
        # solref, then write each hinge's (it does not change invweight0).
        compiled = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
        for joint_el in root.iter("joint"):
            j = compiled.joint(joint_el.get("name")).id
            solref = _newton_limit_solref(joint_limit_ke, joint_limit_kd,
                                          float(compiled.dof_invweight0[compiled.jnt_dofadr[j]]),
                                          float(compiled.jnt_solimp[j, 1]))
            joint_el.set("solreflimit", _f(*solref))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def write_mjcf(spec: MusculoskeletonSpec, path: str | os.PathLike, **kwargs) -> str:
    """Writes :func:`spec_to_mjcf` to ``path`` atomically (temporary file + ``os.replace``); returns the path.

    Args:
        spec: The reference model.
        path: Output file.
        **kwargs: Keyword options of :func:`spec_to_mjcf`.
    """
    text = spec_to_mjcf(spec, **kwargs)
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".mjcf_", suffix=".xml", dir=folder)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path
