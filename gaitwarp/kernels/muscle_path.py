"""Muscle path stage: waypoint world positions/velocities, then path length and lengthening velocity.

Launch dimensions are (agents, waypoints) and (agents, muscles). Body arrays of all agents are flat
(Newton's layout): agent a's body b is ``a * body_count + b``.
"""

import warp as wp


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
    anchor_body: wp.array2d[int],
    anchor_weight: wp.array2d[float],
    anchor_local: wp.array3d[wp.vec3],
    # State in:
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    # outputs
    waypoint_world_out: wp.array2d[wp.vec3],
    waypoint_velocity_out: wp.array2d[wp.vec3],
):
    """Waypoint position [m] and velocity [m/s] in world, [agents, waypoints]: weighted sum of its anchors."""
    agent, w = wp.tid()
    p = wp.vec3(0.0)
    v = wp.vec3(0.0)
    for k in range(2):
        b = anchor_body[w, k]
        if b >= 0:
            gb = agent * body_count + b
            x = wp.transform_point(body_q[gb], anchor_local[agent, w, k])
            p += anchor_weight[w, k] * x
            v += anchor_weight[w, k] * body_point_velocity(body_q[gb], body_qd[gb], body_com[gb], x)
    waypoint_world_out[agent, w] = p
    waypoint_velocity_out[agent, w] = v


@wp.kernel
def eval_path_length(
    # Model:
    muscle_waypoint_start: wp.array[int],
    # Data in:
    waypoint_world: wp.array2d[wp.vec3],
    waypoint_velocity: wp.array2d[wp.vec3],
    # outputs
    muscle_length_out: wp.array2d[float],
    muscle_velocity_out: wp.array2d[float],
):
    """Polyline length L [m] and its rate dL/dt [m/s] (> 0 lengthening), [agents, muscles]."""
    agent, m = wp.tid()
    length = float(0.0)
    rate = float(0.0)
    for w in range(muscle_waypoint_start[m], muscle_waypoint_start[m + 1] - 1):
        d = waypoint_world[agent, w + 1] - waypoint_world[agent, w]
        seg = wp.length(d)
        length += seg
        if seg > 0.0:
            rate += wp.dot(d / seg, waypoint_velocity[agent, w + 1] - waypoint_velocity[agent, w])
    muscle_length_out[agent, m] = length
    muscle_velocity_out[agent, m] = rate


@wp.func
def waypoint_pull_direction(waypoint_world: wp.array2d[wp.vec3], agent: int, w: int, first: int, last: int):
    """Sum of unit vectors from waypoint w to its path neighbours: the force per unit tension at w, = -dL/dp_w."""
    p = waypoint_world[agent, w]
    f = wp.vec3(0.0)
    if w > first:
        f += wp.normalize(waypoint_world[agent, w - 1] - p)
    if w < last:
        f += wp.normalize(waypoint_world[agent, w + 1] - p)
    return f
