"""Muscle path stage: anchor and waypoint world positions, then path length, lengthening velocity, the pull
direction at every waypoint and the Hill tension per unit activation.

Launch dimensions are (agents, waypoints) and (agents, muscles). Body arrays of all agents are flat
(Newton's layout): agent a's body b is ``a * body_count + b``.
"""

import warp as wp

from .hill import musculotendon_active_passive


@wp.func
def body_point_velocity(body_q: wp.transform, body_qd: wp.spatial_vector, body_com: wp.vec3, p: wp.vec3):
    """World velocity of world point p fixed on a body; body_qd = (COM velocity, angular velocity), world."""
    com_world = wp.transform_point(body_q, body_com)
    return wp.spatial_top(body_qd) + wp.cross(wp.spatial_bottom(body_qd), p - com_world)


@wp.kernel
def eval_waypoints(
    # Model:
    body_count: int,
    body_com: wp.array[wp.vec3],
    body_scale: wp.array2d[wp.vec3],
    anchor_body: wp.array2d[int],
    anchor_weight: wp.array2d[float],
    anchor_local: wp.array2d[wp.vec3],
    # State in:
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    # outputs
    anchor_world_out: wp.array3d[wp.vec3],
    waypoint_world_out: wp.array2d[wp.vec3],
    waypoint_velocity_out: wp.array2d[wp.vec3],
):
    """Anchor points [A, W, 2] and waypoints (their weighted sum) [A, W] in world [m], waypoint velocity [m/s].

    Anchors are stored once for the reference anatomy and scaled per agent with their body
    (``body_scale`` [A, B]), which keeps per-agent memory and bandwidth small.
    """
    agent, w = wp.tid()
    p = wp.vec3(0.0)
    v = wp.vec3(0.0)
    for k in range(2):
        b = anchor_body[w, k]
        if b >= 0:
            gb = agent * body_count + b
            x = wp.transform_point(body_q[gb], wp.cw_mul(anchor_local[w, k], body_scale[agent, b]))
            anchor_world_out[agent, w, k] = x
            p += anchor_weight[w, k] * x
            v += anchor_weight[w, k] * body_point_velocity(body_q[gb], body_qd[gb], body_com[gb], x)
    waypoint_world_out[agent, w] = p
    waypoint_velocity_out[agent, w] = v


@wp.kernel
def eval_muscle_paths(
    # Model:
    muscle_waypoint_start: wp.array[int],
    muscle_l_mt0: wp.array2d[float],
    muscle_f0: wp.array2d[float],
    muscle_lm: wp.array[float],
    muscle_lt: wp.array[float],
    muscle_pennation: wp.array[float],
    use_force_velocity: int,
    # Data in:
    waypoint_world: wp.array2d[wp.vec3],
    waypoint_velocity: wp.array2d[wp.vec3],
    # outputs
    muscle_length_out: wp.array2d[float],
    muscle_velocity_out: wp.array2d[float],
    waypoint_pull_out: wp.array2d[wp.vec3],
    muscle_active_tension_out: wp.array2d[float],
    muscle_passive_tension_out: wp.array2d[float],
):
    """Polyline length L [m], dL/dt [m/s] (> 0 lengthening), the pull per unit tension at each waypoint
    (sum of unit vectors to its neighbours, = -dL/dp), and the tension per unit activation / passive [N]."""
    agent, m = wp.tid()
    length = float(0.0)
    rate = float(0.0)
    first = muscle_waypoint_start[m]
    last = muscle_waypoint_start[m + 1] - 1
    # Segment s pulls waypoint s towards s + 1 and waypoint s + 1 towards s.
    pull = wp.vec3(0.0)
    for w in range(first, last):
        d = waypoint_world[agent, w + 1] - waypoint_world[agent, w]
        seg = wp.length(d)
        u = wp.vec3(0.0)
        if seg > 0.0:
            u = d / seg
        length += seg
        rate += wp.dot(u, waypoint_velocity[agent, w + 1] - waypoint_velocity[agent, w])
        waypoint_pull_out[agent, w] = pull + u
        pull = -u
    waypoint_pull_out[agent, last] = pull
    muscle_length_out[agent, m] = length
    muscle_velocity_out[agent, m] = rate
    ap = musculotendon_active_passive(length, rate, muscle_l_mt0[agent, m], muscle_lm[m], muscle_lt[m],
                                      muscle_f0[agent, m], muscle_pennation[m], use_force_velocity)
    muscle_active_tension_out[agent, m] = ap[0]
    muscle_passive_tension_out[agent, m] = ap[1]
