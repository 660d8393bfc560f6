"""PD stage: desired joint torques and the muscle-coordination network's input, [agents, DoF].

Generative GaitNet's muscle network maps (J^T A, desired torque - J^T P) to activations; both parts are
scaled by 1 / ``input_scale`` (200 N m in the paper) and written side by side into one float32 row per
agent that torch reads without a copy.
"""

import warp as wp


@wp.kernel
def eval_desired_torque(
    # Model:
    dof_count: int,
    coord_count: int,
    dof_coord: wp.array[int],
    dof_kp: wp.array[float],
    dof_kd: wp.array[float],
    # State in:
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    target_q: wp.array2d[float],
    # outputs
    desired_torque_out: wp.array2d[float],
):
    """tau_des = kp (q_target - q) - kd qd [N m] on each rotational DoF, [agents, rotational DoF]."""
    agent, r = wp.tid()
    d = r + 6  # the free root's 6 DoF have no PD
    q = joint_q[agent * coord_count + dof_coord[d]]
    qd = joint_qd[agent * dof_count + d]
    desired_torque_out[agent, r] = dof_kp[d] * (target_q[agent, r] - q) - dof_kd[d] * qd


@wp.kernel
def assemble_muscle_network_input(
    input_scale: float,
    entry_count: int,
    jta: wp.array2d[float],
    jtp: wp.array2d[float],
    desired_torque: wp.array2d[float],
    # outputs
    network_input_out: wp.array2d[float],
):
    """Row per agent: [J^T A non-zeros, tau_des - J^T P (rotational DoF)] / input_scale, [agents, N + D - 6]."""
    agent, i = wp.tid()
    if i < entry_count:
        network_input_out[agent, i] = jta[agent, i] / input_scale
    else:
        r = i - entry_count
        network_input_out[agent, i] = (desired_torque[agent, r] - jtp[agent, r + 6]) / input_scale
