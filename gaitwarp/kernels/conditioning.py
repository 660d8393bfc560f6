"""Conditioning stage: write one agent's anatomy (scales, torsion, weakness, contracture) into the model.

Launch dimensions are (updated agents, bodies | waypoints | muscles); ``agent_ids`` lists the agents
to write, so a reset touches only the agents it re-conditions. Scaling follows the published rule:
the global scale multiplies every body but the head uniformly, a bone scale multiplies its body's long
axis; body-frame lengths (box, joint offsets, waypoints) scale per axis, mass with the volume. The muscle
anchors are not rewritten: the path kernels scale the reference anchors by ``body_scale``.
"""

import warp as wp


@wp.func
def body_scale(skeleton: wp.array2d[float], agent: int, global_scaled: int, bone_column: int, long_axis: int):
    """Per-axis scale of a body in its own frame."""
    g = float(1.0)
    if global_scaled != 0:
        g = skeleton[agent, 0]
    s = wp.vec3(g, g, g)
    if bone_column >= 0:
        s[long_axis] = s[long_axis] * skeleton[agent, bone_column]
    return s


@wp.func
def scaled_inertia(inertia: wp.mat33, mass_ratio: float, s: wp.vec3):
    """Inertia of a solid scaled by diag(s) in its frame: second moment S' = mass_ratio * D S D, I = tr(S) 1 - S."""
    second = 0.5 * wp.trace(inertia) * wp.identity(3, float) - inertia
    d = wp.diag(s)
    second = mass_ratio * (d * second * d)
    return wp.trace(second) * wp.identity(3, float) - second


@wp.kernel
def condition_bodies(
    agent_ids: wp.array[int],
    skeleton: wp.array2d[float],
    torsion: wp.array2d[float],
    # Model (reference, one agent):
    body_count: int,
    shapes_per_agent: int,
    ref_mass: wp.array[float],
    ref_inertia: wp.array[wp.mat33],
    ref_half_extent: wp.array[wp.vec3],
    ref_joint_X_p: wp.array[wp.transform],
    ref_joint_X_c: wp.array[wp.transform],
    body_parent: wp.array[int],
    body_shape: wp.array[int],
    body_global_scaled: wp.array[int],
    body_bone_column: wp.array[int],
    body_long_axis: wp.array[int],
    body_torsion_column: wp.array[int],
    body_torsion_child: wp.array[int],
    body_torsion_sign: wp.array[float],
    # outputs (Newton model, all agents)
    body_mass_out: wp.array[float],
    body_inv_mass_out: wp.array[float],
    body_inertia_out: wp.array[wp.mat33],
    body_inv_inertia_out: wp.array[wp.mat33],
    shape_scale_out: wp.array[wp.vec3],
    joint_X_p_out: wp.array[wp.transform],
    joint_X_c_out: wp.array[wp.transform],
    body_scale_out: wp.array2d[wp.vec3],
):
    """Mass [kg], inertia [kg m^2], box half extents [m], joint frames and per-axis scale of each body."""
    i, b = wp.tid()
    agent = agent_ids[i]
    s = body_scale(skeleton, agent, body_global_scaled[b], body_bone_column[b], body_long_axis[b])
    ratio = s[0] * s[1] * s[2]
    gb = agent * body_count + b
    body_scale_out[agent, b] = s
    mass = ref_mass[b] * ratio
    inertia = scaled_inertia(ref_inertia[b], ratio, s)
    body_mass_out[gb] = mass
    body_inv_mass_out[gb] = 1.0 / mass
    body_inertia_out[gb] = inertia
    body_inv_inertia_out[gb] = wp.inverse(inertia)
    shape_scale_out[agent * shapes_per_agent + body_shape[b]] = wp.cw_mul(ref_half_extent[b], s)
    # Joint b connects body b to its parent; the root keeps its world frame (it is the free joint).
    parent = body_parent[b]
    if parent >= 0:
        sp = body_scale(skeleton, agent, body_global_scaled[parent], body_bone_column[parent], body_long_axis[parent])
        xp = ref_joint_X_p[b]
        joint_X_p_out[gb] = wp.transform(wp.cw_mul(wp.transform_get_translation(xp), sp), wp.transform_get_rotation(xp))
        xc = ref_joint_X_c[b]
        rot_c = wp.transform_get_rotation(xc)
        t_c = wp.cw_mul(wp.transform_get_translation(xc), s)
        column = body_torsion_column[b]
        if column >= 0:
            # Long axis: the scaled knee -> hip line, from the body frame into the joint frame.
            t_knee = wp.cw_mul(wp.transform_get_translation(ref_joint_X_p[body_torsion_child[b]]), s)
            axis = body_torsion_sign[b] * wp.normalize(wp.quat_rotate_inv(rot_c, t_c - t_knee))
            # Turning the body by +angle about the axis (joint frame) at the joint origin: X_c' = X_c * R(-angle).
            rot_c = rot_c * wp.quat_from_axis_angle(axis, -torsion[agent, column])
        joint_X_c_out[gb] = wp.transform(t_c, rot_c)


@wp.kernel
def condition_muscle_force(
    agent_ids: wp.array[int],
    muscle_force_ratio: wp.array2d[float],
    ref_f0: wp.array[float],
    # outputs
    muscle_f0_out: wp.array2d[float],
):
    """Weakness: f0 [N] = reference f0 x ratio, [agents, muscles]."""
    i, m = wp.tid()
    agent = agent_ids[i]
    muscle_f0_out[agent, m] = ref_f0[m] * muscle_force_ratio[agent, m]


@wp.func
def anchored_point(body_q: wp.array[wp.transform], body_scale: wp.array2d[wp.vec3], anchor_body: wp.array2d[int],
                   anchor_weight: wp.array2d[float], anchor_local: wp.array2d[wp.vec3], body_count: int, agent: int,
                   w: int):
    """World position of waypoint w of an agent: the weighted sum of its scaled anchors."""
    p = wp.vec3(0.0)
    for k in range(2):
        b = anchor_body[w, k]
        if b >= 0:
            x = wp.transform_point(body_q[agent * body_count + b], wp.cw_mul(anchor_local[w, k], body_scale[agent, b]))
            p += anchor_weight[w, k] * x
    return p


@wp.kernel
def condition_rest_length(
    agent_ids: wp.array[int],
    muscle_length_ratio: wp.array2d[float],
    body_count: int,
    muscle_waypoint_start: wp.array[int],
    anchor_body: wp.array2d[int],
    anchor_weight: wp.array2d[float],
    anchor_local: wp.array2d[wp.vec3],
    body_scale: wp.array2d[wp.vec3],
    zero_pose_body_q: wp.array[wp.transform],
    # outputs
    muscle_l_mt0_out: wp.array2d[float],
):
    """Contracture: rest length l_mt0 [m] = the agent's own zero-pose path length x ratio, [agents, muscles]."""
    i, m = wp.tid()
    agent = agent_ids[i]
    length = float(0.0)
    first = muscle_waypoint_start[m]
    p = anchored_point(zero_pose_body_q, body_scale, anchor_body, anchor_weight, anchor_local, body_count, agent, first)
    for w in range(first + 1, muscle_waypoint_start[m + 1]):
        q = anchored_point(zero_pose_body_q, body_scale, anchor_body, anchor_weight, anchor_local, body_count, agent, w)
        length += wp.length(q - p)
        p = q
    muscle_l_mt0_out[agent, m] = length * muscle_length_ratio[agent, m]


@wp.kernel
def reset_zero_pose(
    agent_ids: wp.array[int],
    coord_count: int,
    dof_count: int,
    root_position: wp.vec3,
    # outputs
    joint_q_out: wp.array[float],
    joint_qd_out: wp.array[float],
):
    """Zero pose (all joint angles 0, root upright at root_position [m]) and zero velocity."""
    i = wp.tid()
    agent = agent_ids[i]
    q0 = agent * coord_count
    for k in range(coord_count):
        joint_q_out[q0 + k] = 0.0
    joint_q_out[q0 + 0] = root_position[0]
    joint_q_out[q0 + 1] = root_position[1]
    joint_q_out[q0 + 2] = root_position[2]
    joint_q_out[q0 + 6] = 1.0
    for k in range(dof_count):
        joint_qd_out[agent * dof_count + k] = 0.0


@wp.kernel
def lift_to_ground(
    agent_ids: wp.array[int],
    body_count: int,
    shapes_per_agent: int,
    coord_count: int,
    ground_clearance: float,
    contact_bodies: wp.array[int],
    body_shape: wp.array[int],
    body_q: wp.array[wp.transform],
    shape_scale: wp.array[wp.vec3],
    # outputs
    joint_q_out: wp.array[float],
):
    """Moves the root vertically so the lowest foot-box corner is ground_clearance [m] above the ground (y = 0)."""
    i = wp.tid()
    agent = agent_ids[i]
    lowest = float(1.0e9)
    for c in range(contact_bodies.shape[0]):
        b = contact_bodies[c]
        X = body_q[agent * body_count + b]
        h = shape_scale[agent * shapes_per_agent + body_shape[b]]
        for corner in range(8):
            local = wp.vec3(h[0], h[1], h[2])
            if corner & 1:
                local[0] = -h[0]
            if corner & 2:
                local[1] = -h[1]
            if corner & 4:
                local[2] = -h[2]
            lowest = wp.min(lowest, wp.transform_point(X, local)[1])
    joint_q_out[agent * coord_count + 1] = joint_q_out[agent * coord_count + 1] + ground_clearance - lowest
