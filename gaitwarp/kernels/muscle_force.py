"""Muscle force stage: activation dynamics, Hill tension, and the tension applied to the bodies.

Launch dimensions are (agents, muscles). Forces go into Newton's ``body_f`` (world wrench at the COM,
force first), accumulated with atomics because several muscles pull on one body.
"""

import warp as wp

from .hill import activation_step, musculotendon_active_passive
from .muscle_path import waypoint_pull_direction


@wp.kernel
def advance_activation(
    # Control in:
    muscle_excitation: wp.array2d[float],
    # State in:
    muscle_activation_in: wp.array2d[float],
    dt: float,
    use_dynamics: int,
    # outputs
    muscle_activation_out: wp.array2d[float],
):
    """First-order activation dynamics over dt [s], or activation = excitation when ``use_dynamics`` is 0."""
    agent, m = wp.tid()
    u = wp.clamp(muscle_excitation[agent, m], 0.0, 1.0)
    if use_dynamics != 0:
        muscle_activation_out[agent, m] = activation_step(muscle_activation_in[agent, m], u, dt)
    else:
        muscle_activation_out[agent, m] = u


@wp.kernel
def eval_muscle_tension(
    # Model:
    muscle_l_mt0: wp.array2d[float],
    muscle_f0: wp.array2d[float],
    muscle_lm: wp.array[float],
    muscle_lt: wp.array[float],
    muscle_pennation: wp.array[float],
    use_force_velocity: int,
    # State in:
    muscle_activation: wp.array2d[float],
    muscle_length: wp.array2d[float],
    muscle_velocity: wp.array2d[float],
    # outputs
    muscle_active_tension_out: wp.array2d[float],
    muscle_passive_tension_out: wp.array2d[float],
    muscle_tension_out: wp.array2d[float],
):
    """Tendon tension [N] = activation * active tension per unit activation + passive tension, [agents, muscles]."""
    agent, m = wp.tid()
    ap = musculotendon_active_passive(
        muscle_length[agent, m], muscle_velocity[agent, m], muscle_l_mt0[agent, m],
        muscle_lm[m], muscle_lt[m], muscle_f0[agent, m], muscle_pennation[m], use_force_velocity,
    )
    muscle_active_tension_out[agent, m] = ap[0]
    muscle_passive_tension_out[agent, m] = ap[1]
    muscle_tension_out[agent, m] = muscle_activation[agent, m] * ap[0] + ap[1]


@wp.kernel
def apply_muscle_tension(
    # Model:
    body_count: int,
    body_com: wp.array[wp.vec3],
    muscle_waypoint_start: wp.array[int],
    anchor_body: wp.array2d[int],
    anchor_weight: wp.array2d[float],
    anchor_local: wp.array3d[wp.vec3],
    # Data in:
    body_q: wp.array[wp.transform],
    waypoint_world: wp.array2d[wp.vec3],
    muscle_tension: wp.array2d[float],
    # outputs
    body_f_out: wp.array[wp.spatial_vector],
):
    """Adds each waypoint's pull (tension x sum of unit vectors to its neighbours) to its anchor bodies.

    A blended waypoint p = sum_k w_k x_k moves its anchor points x_k, so by virtual work anchor body k
    takes w_k x the pull at its own point x_k (which differs from p away from the zero pose).
    """
    agent, m = wp.tid()
    tension = muscle_tension[agent, m]
    first = muscle_waypoint_start[m]
    last = muscle_waypoint_start[m + 1] - 1
    for w in range(first, last + 1):
        f = tension * waypoint_pull_direction(waypoint_world, agent, w, first, last)
        for k in range(2):
            b = anchor_body[w, k]
            if b >= 0:
                gb = agent * body_count + b
                fk = anchor_weight[w, k] * f
                x = wp.transform_point(body_q[gb], anchor_local[agent, w, k])
                r = x - wp.transform_point(body_q[gb], body_com[gb])
                wp.atomic_add(body_f_out, gb, wp.spatial_vector(fk, wp.cross(r, fk)))
