"""Builds one Newton model holding N agents (one world each) of the musculoskeletal model, and conditions it.

Every agent starts as the reference anatomy; :meth:`MusculoskeletalModel.write_conditions` then writes
each agent's anatomy into the model arrays in place (Newton's body/joint/shape arrays and the muscle
arrays), so re-conditioning at a reset never rebuilds the model. The solver must be told what changed:
:data:`CONDITION_MODEL_FLAGS`.
"""

from __future__ import annotations

import dataclasses

import newton
import numpy as np
import torch
import warp as wp

from ..kernels import conditioning as kc
from ..kernels import muscle_path as kp
from .conditions import ConditionLayout, Conditions
from .muscle_layout import MomentArmLayout, MuscleAnchors, body_ancestor_masks, compute_anchors, compute_moment_arm_layout
from .rotations import quat_to_matrix
from .spec import JointType, MusculoskeletonSpec

CONDITION_MODEL_FLAGS = (newton.ModelFlags.BODY_INERTIAL_PROPERTIES | newton.ModelFlags.JOINT_PROPERTIES
                         | newton.ModelFlags.SHAPE_PROPERTIES)
"""What :meth:`MusculoskeletalModel.write_conditions` changes, for ``solver.notify_model_changed``."""

JOINT_ARMATURE = 0.01
"""Armature added to every rotational DoF [kg m^2]. The toes (0.1 kg) and hands have so little inertia
that stiff joint limits and PD gains would need a much smaller step than 1/480 s without it."""

GROUND_CLEARANCE = 0.0
"""Height [m] of the lowest foot-box corner above the ground in each agent's standing zero pose. (The
source file's feet float 1.5 cm above y = 0; every agent is lowered onto the ground instead.)"""

FOOT_FRICTION = 1.0
"""Coulomb friction coefficient of the foot boxes on the ground."""

def pd_damping(kp: float) -> float:
    """Joint PD damping [N m s/rad] for stiffness kp: sqrt(2 kp), the rule of the Generative GaitNet code."""
    return float(np.sqrt(2.0 * kp))


@dataclasses.dataclass
class MuscleModel:
    """Static muscle arrays of all agents (Warp, on the model's device). A = agents, M = muscles,
    W = waypoints, N = non-zeros of J^T (see :class:`~gaitwarp.sim.muscle_layout.MomentArmLayout`)."""

    muscle_waypoint_start: wp.array
    """First waypoint of each muscle, [M + 1], int32."""
    anchor_body: wp.array
    """Agent-local anchor bodies of each waypoint (-1 unused), [W, 2], int32."""
    anchor_weight: wp.array
    """Anchor weights, [W, 2], float32."""
    anchor_local: wp.array
    """Anchor positions in their body frames for the reference anatomy [m], [W, 2], vec3."""
    body_scale: wp.array
    """Per-axis scale of each body of each agent (its anchors scale with it), [A, B], vec3."""
    muscle_f0: wp.array
    """Maximum isometric force [N], [A, M], float32."""
    muscle_l_mt0: wp.array
    """Musculotendon rest length (zero-pose path length x contracture) [m], [A, M], float32."""
    muscle_lm: wp.array
    """Optimal fibre length / l_mt0, [M], float32."""
    muscle_lt: wp.array
    """Tendon slack length / l_mt0, [M], float32."""
    muscle_pennation: wp.array
    """Pennation angle at optimal fibre length [rad], [M], float32."""
    body_ancestor_mask: wp.array
    """Bit b' set when body b' is body b or one of its ancestors, [B], int64."""
    entry_muscle: wp.array
    """Muscle of each J^T non-zero, [N], int32."""
    entry_dof: wp.array
    """Agent-local DoF of each J^T non-zero, [N], int32."""
    dof_body: wp.array
    """Child body of each DoF's joint, [D], int32."""
    dof_entry_start: wp.array
    """J^T non-zeros of DoF d are dof_entry[dof_entry_start[d]:dof_entry_start[d+1]], [D + 1], int32."""
    dof_entry: wp.array
    """J^T non-zero indices grouped by DoF, [N], int32."""


@dataclasses.dataclass
class MuscleState:
    """Time-varying muscle quantities of all agents: A = agents, M = muscles, W = waypoints, D = DoF,
    N = non-zeros of J^T."""

    activation: wp.array
    """Muscle activation in [0, 1], [A, M]."""
    anchor_world: wp.array
    """Anchor points in world [m] (unused second anchors are not written), [A, W, 2], vec3."""
    waypoint_world: wp.array
    """Waypoint positions in world [m], [A, W], vec3."""
    waypoint_velocity: wp.array
    """Waypoint velocities in world [m/s], [A, W], vec3."""
    waypoint_pull: wp.array
    """Force on each waypoint per newton of tension (= -dL/dp), [A, W], vec3."""
    length: wp.array
    """Musculotendon path length [m], [A, M]."""
    velocity: wp.array
    """Path lengthening velocity [m/s], [A, M]."""
    active_tension: wp.array
    """Tension per unit activation [N], [A, M]."""
    passive_tension: wp.array
    """Passive tension [N], [A, M]."""
    tension: wp.array
    """Total tendon tension [N], [A, M]."""
    dof_axis: wp.array
    """World axis of each rotational DoF (zero for the root), [A, D], vec3."""
    dof_origin: wp.array
    """A world point on each DoF axis [m], [A, D], vec3."""
    moment_arm: wp.array
    """J^T non-zeros: torque per newton of tension [m], [A, N]."""
    jta: wp.array
    """J^T A non-zeros: torque per unit activation [N m], [A, N]."""
    jtp: wp.array
    """J^T P: passive muscle torque per DoF [N m], [A, D]."""


@dataclasses.dataclass
class _Reference:
    """Reference (unconditioned) per-body arrays the conditioning kernels read, one agent."""

    mass: wp.array
    inertia: wp.array
    half_extent: wp.array
    joint_X_p: wp.array
    joint_X_c: wp.array
    body_parent: wp.array
    body_shape: wp.array
    global_scaled: wp.array
    bone_column: wp.array
    long_axis: wp.array
    torsion_column: wp.array
    torsion_child: wp.array
    torsion_sign: wp.array
    f0: wp.array
    contact_bodies: wp.array
    root_position: wp.vec3
    ground_clearance: float


@dataclasses.dataclass
class MusculoskeletalModel:
    """A Newton model of N agents plus the muscle arrays and what re-conditioning needs."""

    spec: MusculoskeletonSpec
    """The reference model (one agent)."""
    model: newton.Model
    """Newton model: one world per agent, a shared ground plane."""
    muscles: MuscleModel
    """Muscle parameters of every agent."""
    condition_layout: ConditionLayout
    """Condition names and valid ranges."""
    anchors: MuscleAnchors
    """Reference anchors (host copy)."""
    moment_arm_layout: MomentArmLayout
    """Sparse structure of J^T (host copy)."""
    agent_count: int
    body_count: int
    """Bodies per agent."""
    joint_count: int
    """Joints per agent."""
    dof_count: int
    """DoF per agent (joint_qd entries)."""
    coord_count: int
    """Joint coordinates per agent (joint_q entries)."""
    shape_count: int
    """Shapes per agent (the ground plane comes after all agents)."""
    reference: _Reference
    pd_actuated: bool
    """True if the joints have Newton position actuators (kp from the skeleton file), for tests."""
    conditions: Conditions | None = None
    """The conditions last written (on the model's device)."""
    _scratch: tuple | None = None
    """Zero-pose state and agent mask reused by :meth:`write_conditions` (allocated on first use)."""

    @property
    def device(self):
        return self.model.device

    @property
    def muscle_count(self) -> int:
        return self.spec.muscle_count

    @property
    def waypoint_count(self) -> int:
        return self.spec.waypoint_count

    def write_conditions(self, conditions: Conditions, agents: torch.Tensor | np.ndarray | list[int] | None = None):
        """Writes the anatomy of ``agents`` (all if None) in place and puts them in their zero pose.

        ``conditions`` has one row per listed agent. Updates Newton's body mass/inertia, joint frames and
        shape sizes, the muscle anchors, f0 and rest lengths, and ``model.joint_q``/``joint_qd`` (the
        agents' standing zero pose). The caller must call ``solver.notify_model_changed(CONDITION_MODEL_FLAGS)``.
        """
        device = self.device
        torch_device = wp.device_to_torch(device)
        conditions = conditions.to(torch_device)
        conditions.validate(self.condition_layout)
        if agents is None:
            ids = torch.arange(self.agent_count, dtype=torch.int32, device=torch_device)
        else:
            ids = torch.as_tensor(np.asarray(agents) if not torch.is_tensor(agents) else agents, device=torch_device)
            if ids.dtype == torch.bool:
                ids = torch.nonzero(ids).flatten()
            ids = ids.to(torch.int32)
            if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.agent_count):
                raise ValueError(f"agent ids must be in [0, {self.agent_count - 1}]")
        if ids.numel() != conditions.agent_count:
            raise ValueError(f"{ids.numel()} agents listed but conditions has {conditions.agent_count} rows")
        n = ids.numel()
        if n == 0:
            return
        if self.conditions is None:
            self.conditions = Conditions.healthy(self.condition_layout, self.agent_count, torch_device)
        for f in ("gait", "skeleton", "torsion", "muscle_length", "muscle_force"):
            getattr(self.conditions, f)[ids.long()] = getattr(conditions, f)
        c = self.conditions
        wp_ids = wp.from_torch(ids, dtype=wp.int32)
        skeleton, torsion = wp.from_torch(c.skeleton.contiguous()), wp.from_torch(c.torsion.contiguous())
        r, m, mm = self.reference, self.model, self.muscles
        wp.launch(kc.condition_bodies, dim=(n, self.body_count), device=device, inputs=[
            wp_ids, skeleton, torsion, self.body_count, self.shape_count, r.mass, r.inertia, r.half_extent,
            r.joint_X_p, r.joint_X_c, r.body_parent, r.body_shape, r.global_scaled, r.bone_column, r.long_axis,
            r.torsion_column, r.torsion_child, r.torsion_sign,
        ], outputs=[m.body_mass, m.body_inv_mass, m.body_inertia, m.body_inv_inertia, m.shape_scale,
                    m.joint_X_p, m.joint_X_c, mm.body_scale])
        wp.launch(kc.condition_muscle_force, dim=(n, self.muscle_count), device=device, inputs=[
            wp_ids, wp.from_torch(c.muscle_force.contiguous()), r.f0], outputs=[mm.muscle_f0])
        wp.launch(kc.reset_zero_pose, dim=n, device=device, inputs=[
            wp_ids, self.coord_count, self.dof_count, r.root_position], outputs=[m.joint_q, m.joint_qd])
        if self._scratch is None:
            self._scratch = (m.state(), wp.zeros(self.agent_count, dtype=bool, device=device))
        scratch, mask = self._scratch
        mask_t = wp.to_torch(mask)
        mask_t.zero_()
        mask_t[ids.long()] = True
        newton.eval_fk(m, m.joint_q, m.joint_qd, scratch, mask=mask)
        wp.launch(kc.lift_to_ground, dim=n, device=device, inputs=[
            wp_ids, self.body_count, self.shape_count, self.coord_count, r.ground_clearance, r.contact_bodies,
            r.body_shape, scratch.body_q, m.shape_scale], outputs=[m.joint_q])
        newton.eval_fk(m, m.joint_q, m.joint_qd, scratch, mask=mask)
        wp.launch(kc.condition_rest_length, dim=(n, self.muscle_count), device=device, inputs=[
            wp_ids, wp.from_torch(c.muscle_length.contiguous()), self.body_count, mm.muscle_waypoint_start,
            mm.anchor_body, mm.anchor_weight, mm.anchor_local, mm.body_scale, scratch.body_q], outputs=[mm.muscle_l_mt0])

    def muscle_state(self) -> MuscleState:
        """A new, zeroed :class:`MuscleState` for all agents (like ``newton.Model.state()``)."""
        A, M, W, D = self.agent_count, self.muscle_count, self.waypoint_count, self.dof_count
        N = self.moment_arm_layout.entry_dof.shape[0]

        def zeros(shape, dtype=float):
            return wp.zeros(shape, dtype=dtype, device=self.device)

        return MuscleState(
            activation=zeros((A, M)), anchor_world=zeros((A, W, 2), wp.vec3), waypoint_world=zeros((A, W), wp.vec3),
            waypoint_velocity=zeros((A, W), wp.vec3), waypoint_pull=zeros((A, W), wp.vec3), length=zeros((A, M)),
            velocity=zeros((A, M)), active_tension=zeros((A, M)), passive_tension=zeros((A, M)),
            tension=zeros((A, M)), dof_axis=zeros((A, D), wp.vec3), dof_origin=zeros((A, D), wp.vec3),
            moment_arm=zeros((A, N)), jta=zeros((A, N)), jtp=zeros((A, D)),
        )

    def anchor_local_scaled(self) -> np.ndarray:
        """Each agent's anchors in their body frames [m] (reference anchors x body scale), [A, W, 2, 3] (host copy)."""
        body = self.muscles.anchor_body.numpy()
        scale = self.muscles.body_scale.numpy()[:, np.maximum(body, 0)]  # [A, W, 2, 3]
        return self.muscles.anchor_local.numpy()[None] * np.where((body >= 0)[None, :, :, None], scale, 1.0)

    def eval_muscle_paths(self, state: newton.State, muscle_state: MuscleState, *, force_velocity: bool = True):
        """Anchors, waypoints [A, W], path lengths/velocities, pulls and tensions per unit activation [A, M]."""
        mm, ms = self.muscles, muscle_state
        wp.launch(kp.eval_waypoints, dim=(self.agent_count, self.waypoint_count), device=self.device, inputs=[
            self.body_count, self.model.body_com, mm.body_scale, mm.anchor_body, mm.anchor_weight, mm.anchor_local,
            state.body_q, state.body_qd], outputs=[ms.anchor_world, ms.waypoint_world, ms.waypoint_velocity])
        wp.launch(kp.eval_muscle_paths, dim=(self.agent_count, self.muscle_count), device=self.device, inputs=[
            mm.muscle_waypoint_start, mm.muscle_l_mt0, mm.muscle_f0, mm.muscle_lm, mm.muscle_lt, mm.muscle_pennation,
            int(force_velocity), ms.waypoint_world, ms.waypoint_velocity,
        ], outputs=[ms.length, ms.velocity, ms.waypoint_pull, ms.active_tension, ms.passive_tension])


def _transform(p, q) -> wp.transform:
    return wp.transform(wp.vec3(*map(float, p)), wp.quat(*map(float, q)))


def _inverse_times(body_xform: np.ndarray, point: np.ndarray) -> wp.transform:
    """Frame at world point ``point`` (world-aligned) expressed in the body frame ``body_xform``."""
    rot = quat_to_matrix(body_xform[3:])
    local = rot.T @ (point - body_xform[:3])
    conj = np.array([-body_xform[3], -body_xform[4], -body_xform[5], body_xform[6]])
    return _transform(local, conj)


def build_agent(spec: MusculoskeletonSpec, *, pd_gain_scale: float | None = None) -> newton.ModelBuilder:
    """One agent (reference anatomy) as a Newton builder: links, box shapes, joints, one articulation."""
    builder = newton.ModelBuilder(up_axis=newton.Axis.Y)
    joints = []
    for b in range(spec.body_count):
        link = builder.add_link(xform=_transform(spec.body_xform[b, :3], spec.body_xform[b, 3:]),
                                mass=float(spec.body_mass[b]), inertia=wp.mat33(*spec.body_inertia[b].ravel()),
                                com=wp.vec3(0.0), label=spec.body_name[b], lock_inertia=True)
        cfg = newton.ModelBuilder.ShapeConfig(density=0.0, mu=FOOT_FRICTION, has_shape_collision=bool(spec.body_contact[b]),
                                              has_particle_collision=False)
        half = spec.body_box_size[b] / 2.0
        builder.add_shape_box(link, hx=float(half[0]), hy=float(half[1]), hz=float(half[2]), cfg=cfg,
                              label=f"{spec.body_name[b]}_box")
        jt = JointType(spec.joint_type[b])
        if jt == JointType.FREE:
            joints.append(builder.add_joint_free(link, label=f"{spec.body_name[b]}_joint"))
            continue
        parent = int(spec.body_parent[b])
        parent_xform = _inverse_times(spec.body_xform[parent], spec.joint_position[b])
        child_xform = _inverse_times(spec.body_xform[b], spec.joint_position[b])

        def dof(axis, k):
            kp = float(spec.joint_kp[b, k]) * pd_gain_scale if pd_gain_scale else 0.0
            return newton.ModelBuilder.JointDofConfig(
                axis=axis, limit_lower=float(spec.joint_lower[b, k]), limit_upper=float(spec.joint_upper[b, k]),
                armature=JOINT_ARMATURE, damping=float(spec.joint_damping[b]), target_ke=kp,
                target_kd=pd_damping(kp),
                actuator_mode=newton.JointTargetMode.POSITION if pd_gain_scale else newton.JointTargetMode.NONE)

        label = f"{spec.body_name[b]}_joint"
        if jt == JointType.BALL:
            axes = [dof(tuple(np.eye(3)[k]), k) for k in range(3)]
            joints.append(builder.add_joint_d6(parent, link, angular_axes=axes, parent_xform=parent_xform,
                                               child_xform=child_xform, label=label))
        else:
            joints.append(builder.add_joint_revolute(parent, link, axis=dof(tuple(spec.joint_axis[b]), 0),
                                                     parent_xform=parent_xform, child_xform=child_xform, label=label))
    builder.add_articulation(joints, label="human")
    # Feet of one agent do not collide with each other (only with the ground).
    feet = [s for s in range(builder.shape_count) if spec.body_contact[builder.shape_body[s]]]
    for i, a in enumerate(feet):
        for b in feet[i + 1:]:
            builder.add_shape_collision_filter_pair(a, b)
    return builder


def _long_axis(spec: MusculoskeletonSpec, b: int) -> int:
    return int(np.argmax(spec.body_box_size[b]))


def build_model(spec: MusculoskeletonSpec, agent_count: int, *, device: str | None = None,
                pd_gain_scale: float | None = None, conditions: Conditions | None = None) -> MusculoskeletalModel:
    """A Newton model of ``agent_count`` agents, each in its own world, with their conditions written.

    Args:
        spec: The reference model (e.g. :func:`gaitwarp.sim.usd_asset.load_usd_asset`).
        agent_count: Number of agents N >= 1.
        device: Warp device ("cpu", "cuda:0"); Warp's default if None.
        pd_gain_scale: If set, give the joints Newton position actuators with stiffness kp x pd_gain_scale
            (kp from the skeleton file) and damping :func:`pd_damping` (tests, demos); None: no actuators.
        conditions: Per-agent conditions ([N, ...]); healthy (all ratios 1) if None.
    """
    if agent_count < 1:
        raise ValueError(f"agent_count must be >= 1, got {agent_count}")
    device = wp.get_device(device)
    layout = ConditionLayout.from_spec(spec)
    agent = build_agent(spec, pd_gain_scale=pd_gain_scale)
    scene = newton.ModelBuilder(up_axis=newton.Axis.Y)
    scene.replicate(agent, agent_count)
    scene.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=FOOT_FRICTION))
    model = scene.finalize(device=device)
    B, J = agent.body_count, agent.joint_count
    D, C, S = agent.joint_dof_count, agent.joint_coord_count, agent.shape_count
    if model.body_count != B * agent_count or model.joint_dof_count != D * agent_count:
        raise RuntimeError("unexpected Newton replicate layout: bodies/DoF are not contiguous per agent")

    anchors = compute_anchors(spec)
    arm_layout = compute_moment_arm_layout(spec, anchors)
    W, M = spec.waypoint_count, spec.muscle_count

    def arr(x, dtype):
        return wp.array(np.ascontiguousarray(x), dtype=dtype, device=device)

    # Rest lengths before conditioning: the reference zero-pose path lengths (overwritten per agent below).
    segments = np.linalg.norm(np.diff(spec.waypoint_position, axis=0), axis=1)
    inside = np.ones(W - 1, bool)
    inside[spec.muscle_waypoint_start[1:-1] - 1] = False  # no segment between two muscles
    ref_length = np.add.reduceat(np.where(inside, segments, 0.0), spec.muscle_waypoint_start[:-1])
    by_dof = np.argsort(arm_layout.entry_dof, kind="stable").astype(np.int32)
    dof_entry_start = np.searchsorted(arm_layout.entry_dof[by_dof], np.arange(D + 1)).astype(np.int32)
    muscles = MuscleModel(
        muscle_waypoint_start=arr(spec.muscle_waypoint_start, wp.int32),
        anchor_body=arr(anchors.body, wp.int32), anchor_weight=arr(anchors.weight.astype(np.float32), float),
        anchor_local=arr(anchors.local.astype(np.float32), wp.vec3),
        body_scale=arr(np.ones((agent_count, B, 3), np.float32), wp.vec3),
        muscle_f0=arr(np.broadcast_to(spec.muscle_f0, (agent_count, M)).astype(np.float32), float),
        muscle_l_mt0=arr(np.broadcast_to(ref_length, (agent_count, M)).astype(np.float32), float),
        muscle_lm=arr(spec.muscle_lm.astype(np.float32), float), muscle_lt=arr(spec.muscle_lt.astype(np.float32), float),
        muscle_pennation=arr(spec.muscle_pennation.astype(np.float32), float),
        body_ancestor_mask=arr(body_ancestor_masks(spec), wp.int64),
        entry_muscle=arr(arm_layout.entry_muscle, wp.int32), entry_dof=arr(arm_layout.entry_dof, wp.int32),
        dof_body=arr(arm_layout.dof_body, wp.int32), dof_entry_start=arr(dof_entry_start, wp.int32),
        dof_entry=arr(by_dof, wp.int32),
    )

    skeleton_columns = {name: i for i, name in enumerate(layout.skeleton_names)}
    torsion_columns = {name: i for i, name in enumerate(layout.torsion_names)}
    global_scaled = np.array([name != "Head" for name in spec.body_name], np.int32)
    bone_column = np.array([skeleton_columns.get(name, -1) if name != "global" else -1 for name in spec.body_name], np.int32)
    torsion_column = np.array([torsion_columns.get(name, -1) for name in spec.body_name], np.int32)
    torsion_child = np.full(spec.body_count, -1, np.int32)
    torsion_sign = np.zeros(spec.body_count, np.float32)
    for b in np.flatnonzero(torsion_column >= 0):
        child = [c for c in range(spec.body_count) if spec.body_parent[c] == b]
        if len(child) != 1:
            raise ValueError(f"torsion body {spec.body_name[b]!r} needs exactly one child joint to define its long axis")
        torsion_child[b] = child[0]
        # Positive torsion turns the distal femur internally: +angle about the knee->hip axis for the right leg
        # (forward +z turns towards +x, the midline), -angle for the left (the model is x-mirrored).
        torsion_sign[b] = -1.0 if spec.joint_position[b][0] > 0.0 else 1.0
    contact = np.flatnonzero(spec.body_contact).astype(np.int32)
    ref_joint_X_p = model.joint_X_p.numpy()[:J]
    ref_joint_X_c = model.joint_X_c.numpy()[:J]
    reference = _Reference(
        mass=arr(spec.body_mass.astype(np.float32), float), inertia=arr(spec.body_inertia.astype(np.float32), wp.mat33),
        half_extent=arr((spec.body_box_size / 2.0).astype(np.float32), wp.vec3),
        joint_X_p=arr(ref_joint_X_p, wp.transform), joint_X_c=arr(ref_joint_X_c, wp.transform),
        body_parent=arr(spec.body_parent, wp.int32),
        body_shape=arr(np.array([list(agent.shape_body).index(b) for b in range(B)]), wp.int32),
        global_scaled=arr(global_scaled, wp.int32), bone_column=arr(bone_column, wp.int32),
        long_axis=arr(np.array([_long_axis(spec, b) for b in range(B)]), wp.int32),
        torsion_column=arr(torsion_column, wp.int32), torsion_child=arr(torsion_child, wp.int32),
        torsion_sign=arr(torsion_sign, float),
        f0=arr(spec.muscle_f0.astype(np.float32), float),
        contact_bodies=arr(contact, wp.int32), root_position=wp.vec3(*map(float, spec.body_xform[0, :3])),
        ground_clearance=GROUND_CLEARANCE,
    )
    msm = MusculoskeletalModel(spec=spec, model=model, muscles=muscles, condition_layout=layout, anchors=anchors,
                               moment_arm_layout=arm_layout, agent_count=agent_count, body_count=B, joint_count=J,
                               dof_count=D, coord_count=C, shape_count=S, reference=reference,
                               pd_actuated=bool(pd_gain_scale))
    if conditions is None:
        conditions = Conditions.healthy(layout, agent_count)
    msm.write_conditions(conditions)
    return msm
