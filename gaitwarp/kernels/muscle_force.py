"""Muscle force stage: activation dynamics and tension, and the tension's action on the skeleton.

Launch dimension (agents, muscles). The simulator applies muscles as generalized forces J^T tension
(``control.joint_f``, :func:`gaitwarp.kernels.moment_arm.eval_dof_torque`): the same forces as pulling on
every anchor body, which :func:`apply_muscle_tension` does as a reference and for inspection.
"""

import warp as wp

from .hill import activation_step


@wp.kernel
def advance_activation(
    # Control in:
    muscle_excitation: wp.array2d[float],
    # State in:
    muscle_activation_in: wp.array2d[float],
    muscle_active_tension: wp.array2d[float],
    muscle_passive_tension: wp.array2d[float],
    dt: float,
    use_dynamics: int,
    # outputs
    muscle_activation_out: wp.array2d[float],
    muscle_tension_out: wp.array2d[float],
):
    """Activation after dt [s] (first-order dynamics, or = excitation when ``use_dynamics`` is 0) and the
    tendon tension [N] = activation x tension per unit activation + passive tension, [agents, muscles]."""
    agent, m = wp.tid()
    u = wp.clamp(muscle_excitation[agent, m], 0.0, 1.0)
    a = u
    if use_dynamics != 0:
        a = activation_step(muscle_activation_in[agent, m], u, dt)
    muscle_activation_out[agent, m] = a
    muscle_tension_out[agent, m] = a * muscle_active_tension[agent, m] + muscle_passive_tension[agent, m]


@wp.kernel
def apply_muscle_tension(
    # Model:
    body_count: int,
    body_com: wp.array[wp.vec3],
    muscle_waypoint_start: wp.array[int],
    anchor_body: wp.array2d[int],
    anchor_weight: wp.array2d[float],
    # Data in:
    body_q: wp.array[wp.transform],
    anchor_world: wp.array3d[wp.vec3],
    waypoint_pull: wp.array2d[wp.vec3],
    muscle_tension: wp.array2d[float],
    # outputs
    body_f_out: wp.array[wp.spatial_vector],
):
    """Adds each waypoint's pull x tension to its anchor bodies as world wrenches at their COMs.

    A blended waypoint p = sum_k w_k x_k moves its anchor points x_k, so by virtual work anchor body k
    takes w_k x the pull at its own point x_k (which differs from p away from the zero pose).
    """
    agent, m = wp.tid()
    tension = muscle_tension[agent, m]
    for w in range(muscle_waypoint_start[m], muscle_waypoint_start[m + 1]):
        f = tension * waypoint_pull[agent, w]
        for k in range(2):
            b = anchor_body[w, k]
            if b >= 0:
                gb = agent * body_count + b
                fk = anchor_weight[w, k] * f
                r = anchor_world[agent, w, k] - wp.transform_point(body_q[gb], body_com[gb])
                wp.atomic_add(body_f_out, gb, wp.spatial_vector(fk, wp.cross(r, fk)))
