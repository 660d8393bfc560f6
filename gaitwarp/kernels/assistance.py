"""Virtual assistance on the pelvis: a training aid that holds a learning body up (no host sync).

Per substep each agent's pelvis gets a world wrench (force at its COM, then torque) that supports the
pelvis height, turns the pelvis's up axis toward a target up axis and pushes the whole body's horizontal
COM velocity toward a target velocity, all in proportion to the agent's mass and to its assistance level.
The body-weight support of treadmill gait rehabilitation, and the virtual assistance of Yu, Turk and Liu
(2018, "Learning symmetric and low-energy locomotion"), which a curriculum removes as the policy learns.
"""

import warp as wp


@wp.kernel
def apply_pelvis_assistance(
    body_count: int,
    height_stiffness: float,
    height_damping: float,
    tilt_stiffness: float,
    tilt_damping: float,
    velocity_gain: float,
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    body_mass: wp.array[float],
    target_up: wp.array[wp.vec3],
    target_height: wp.array[float],
    target_velocity: wp.array[wp.vec3],
    level: wp.array[float],
    # outputs
    body_f: wp.array[wp.spatial_vector],
):
    """Adds the assistance wrench to each agent's pelvis (its first body), [agents].

    Gains are per kg of the agent: height [1/s^2] and [1/s], tilt [N m/(rad kg)] and [N m s/(rad kg)],
    velocity [1/s]. Targets per agent: up axis (world unit vector), pelvis height [m], horizontal COM
    velocity [m/s] (its vertical component is ignored); ``level`` in [0, 1] scales the whole wrench.
    """
    agent = wp.tid()
    s = level[agent]
    if s == 0.0:
        return
    pelvis = agent * body_count
    mass = float(0.0)
    momentum = wp.vec3(0.0)
    for b in range(body_count):
        m = body_mass[pelvis + b]
        mass += m
        momentum += m * wp.spatial_top(body_qd[pelvis + b])
    com_velocity = momentum / mass
    p = wp.transform_get_translation(body_q[pelvis])
    up = wp.quat_rotate(wp.transform_get_rotation(body_q[pelvis]), wp.vec3(0.0, 1.0, 0.0))
    spin = wp.spatial_bottom(body_qd[pelvis])
    lift = height_stiffness * (target_height[agent] - p[1]) - height_damping * wp.spatial_top(body_qd[pelvis])[1]
    push = velocity_gain * (target_velocity[agent] - com_velocity)
    force = mass * wp.vec3(push[0], lift, push[2])
    # The spin about the vertical is left free: the heading is the policy's.
    torque = mass * (tilt_stiffness * wp.cross(up, target_up[agent]) - tilt_damping * wp.vec3(spin[0], 0.0, spin[2]))
    body_f[pelvis] = body_f[pelvis] + s * wp.spatial_vector(force, torque)
