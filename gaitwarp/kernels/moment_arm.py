"""Moment-arm stage: world DoF axes, then the sparse J^T of every muscle and the matrices J^T A and J^T P.

J^T maps a muscle's tension to generalized forces: entry (m, d) = torque on DoF d per newton of
tension = -dL_m/dq_d (the moment arm [m]). The non-zeros are listed by
:class:`gaitwarp.sim.muscle_layout.MomentArmLayout`; launch dimension (agents, entries), and
(agents, DoF) for the per-DoF sums, which read the entries of their DoF (CSR by DoF, no atomics).
"""

import warp as wp
from newton import JointType

JOINT_FREE = wp.constant(int(JointType.FREE))
JOINT_REVOLUTE = wp.constant(int(JointType.REVOLUTE))
JOINT_D6 = wp.constant(int(JointType.D6))


@wp.kernel
def eval_dof_axes(
    # Model:
    joint_count: int,
    dof_count: int,
    joint_type: wp.array[int],
    joint_parent: wp.array[int],
    joint_X_p: wp.array[wp.transform],
    joint_axis: wp.array[wp.vec3],
    joint_q_start: wp.array[int],
    joint_qd_start: wp.array[int],
    # State in:
    body_q: wp.array[wp.transform],
    joint_q: wp.array[float],
    # outputs
    dof_axis_out: wp.array2d[wp.vec3],
    dof_origin_out: wp.array2d[wp.vec3],
):
    """World axis and a point on it [m] of each rotational DoF, [agents, dofs]; zero for the free root.

    D6 angular DoF compose intrinsically (Newton's eval_fk): axis k is carried by the rotations of the
    DoF before it.
    """
    agent, j = wp.tid()
    gj = agent * joint_count + j
    parent = joint_parent[gj]
    X_wp = joint_X_p[gj]
    if parent >= 0:
        X_wp = body_q[parent] * X_wp
    origin = wp.transform_get_translation(X_wp)
    rot = wp.transform_get_rotation(X_wp)
    # Flat Newton arrays hold absolute DoF/coordinate indices; the outputs are agent-local.
    qd0 = joint_qd_start[gj]
    q0 = joint_q_start[gj]
    local_dof = qd0 - agent * dof_count
    jt = joint_type[gj]
    if jt == JOINT_REVOLUTE:
        dof_axis_out[agent, local_dof] = wp.quat_rotate(rot, joint_axis[qd0])
        dof_origin_out[agent, local_dof] = origin
    elif jt == JOINT_D6:
        r0 = wp.quat_from_axis_angle(joint_axis[qd0], joint_q[q0])
        a1 = wp.quat_rotate(r0, joint_axis[qd0 + 1])
        r1 = wp.quat_from_axis_angle(a1, joint_q[q0 + 1])
        dof_axis_out[agent, local_dof] = wp.quat_rotate(rot, joint_axis[qd0])
        dof_axis_out[agent, local_dof + 1] = wp.quat_rotate(rot, a1)
        dof_axis_out[agent, local_dof + 2] = wp.quat_rotate(rot, wp.quat_rotate(r1 * r0, joint_axis[qd0 + 2]))
        for k in range(3):
            dof_origin_out[agent, local_dof + k] = origin
    elif jt == JOINT_FREE:
        for k in range(6):
            dof_axis_out[agent, local_dof + k] = wp.vec3(0.0)
            dof_origin_out[agent, local_dof + k] = origin


@wp.kernel
def eval_muscle_jacobians(
    # Model:
    muscle_waypoint_start: wp.array[int],
    anchor_body: wp.array2d[int],
    anchor_weight: wp.array2d[float],
    body_ancestor_mask: wp.array[wp.int64],
    entry_muscle: wp.array[int],
    entry_dof: wp.array[int],
    dof_body: wp.array[int],
    # Data in:
    anchor_world: wp.array3d[wp.vec3],
    waypoint_pull: wp.array2d[wp.vec3],
    dof_axis: wp.array2d[wp.vec3],
    dof_origin: wp.array2d[wp.vec3],
    muscle_active_tension: wp.array2d[float],
    # outputs
    moment_arm_out: wp.array2d[float],
    jta_out: wp.array2d[float],
):
    """Moment arm [m] and J^T A [N m per unit activation] of each non-zero, [agents, entries]."""
    agent, e = wp.tid()
    m = entry_muscle[e]
    d = entry_dof[e]
    joint_bit = wp.int64(1) << wp.int64(dof_body[d])
    axis = dof_axis[agent, d]
    origin = dof_origin[agent, d]
    arm = float(0.0)
    for w in range(muscle_waypoint_start[m], muscle_waypoint_start[m + 1]):
        pull = waypoint_pull[agent, w]
        for k in range(2):
            b = anchor_body[w, k]
            if b >= 0:
                if (body_ancestor_mask[b] & joint_bit) != wp.int64(0):
                    # The DoF moves anchor x_k by axis x (x_k - o) per radian; the pull at x_k does work
                    # (axis x (x_k - o)) . f = axis . ((x_k - o) x f), its torque about the axis.
                    x = anchor_world[agent, w, k]
                    arm += anchor_weight[w, k] * wp.dot(wp.cross(axis, x - origin), pull)
    moment_arm_out[agent, e] = arm
    jta_out[agent, e] = arm * muscle_active_tension[agent, m]


@wp.kernel
def eval_dof_torque(
    # Model:
    dof_entry_start: wp.array[int],
    dof_entry: wp.array[int],
    entry_muscle: wp.array[int],
    # Data in:
    moment_arm: wp.array2d[float],
    muscle_tension: wp.array2d[float],
    # outputs
    torque_out: wp.array2d[float],
):
    """Generalized force of the muscles' tensions on each DoF, J^T tension [N m], [agents, dofs]; 0 on the root.

    With the passive tensions this is J^T P; with the total tensions, the force the step applies.
    """
    agent, d = wp.tid()
    tau = float(0.0)
    for i in range(dof_entry_start[d], dof_entry_start[d + 1]):
        e = dof_entry[i]
        tau += moment_arm[agent, e] * muscle_tension[agent, entry_muscle[e]]
    torque_out[agent, d] = tau
