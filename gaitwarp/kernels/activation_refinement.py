"""Control stage, after the muscle network: projected-gradient (FISTA) steps on the activations, [agents, muscles].

The loss is 0.5 ||W (J^T A a - t)||^2 with t = (tau_des - J^T P) / s, both read from the network's input row (J^T A
non-zeros, then t on each rotational DoF), and W a diagonal of per-DoF weights. One step is two launches: the
weighted residual W^2 (J^T A y - t) per DoF, then per muscle the gradient (J^T A)^T r, the projected step and the
extrapolation. Each thread sums its own row or column of the sparse J^T A, so no atomics and no [agents, non-zeros]
temporaries (with those, torch index_add_ ops took the network stage from 0.19 to 5.36 ms at 4,096 agents and 30
steps on an H100, bench/sim_cuda_2026-12-24_h100_refinement.json).
"""

import warp as wp


@wp.kernel
def eval_refinement_step_size(
    # Model:
    muscle_entry_start: wp.array[int],
    entry_rotational_dof: wp.array[int],
    dof_entry_start: wp.array[int],
    dof_entry: wp.array[int],
    dof_weight: wp.array[float],
    # Input:
    network_input: wp.array2d[float],
    # outputs
    step_size_out: wp.array[float],
):
    """1 / L per agent, [agents]: L = (largest row sum) x (largest column sum) of |W J^T A|, an upper bound on
    ||W J^T A||_2^2, the gradient's Lipschitz constant."""
    agent = wp.tid()
    row_max = float(0.0)
    for d in range(dof_entry_start.shape[0] - 1):
        row = float(0.0)
        for k in range(dof_entry_start[d], dof_entry_start[d + 1]):
            row += wp.abs(network_input[agent, dof_entry[k]])
        row_max = wp.max(row_max, dof_weight[d] * row)
    column_max = float(0.0)
    for m in range(muscle_entry_start.shape[0] - 1):
        column = float(0.0)
        for e in range(muscle_entry_start[m], muscle_entry_start[m + 1]):
            column += dof_weight[entry_rotational_dof[e]] * wp.abs(network_input[agent, e])
        column_max = wp.max(column_max, column)
    step_size_out[agent] = 1.0 / wp.max(row_max * column_max, 1.0e-12)


@wp.kernel
def eval_refinement_residual(
    # Model:
    entry_count: int,
    dof_entry_start: wp.array[int],
    dof_entry: wp.array[int],
    entry_muscle: wp.array[int],
    dof_weight: wp.array[float],
    # Input:
    network_input: wp.array2d[float],
    extrapolated: wp.array2d[float],
    # outputs
    residual_out: wp.array2d[float],
):
    """r = W^2 (J^T A y - t) at the extrapolated activations y, [agents, rotational DoF]."""
    agent, d = wp.tid()
    r = -network_input[agent, entry_count + d]
    for k in range(dof_entry_start[d], dof_entry_start[d + 1]):
        e = dof_entry[k]
        r += network_input[agent, e] * extrapolated[agent, entry_muscle[e]]
    residual_out[agent, d] = dof_weight[d] * dof_weight[d] * r


@wp.kernel
def apply_refinement_step(
    # Model:
    momentum: float,
    muscle_entry_start: wp.array[int],
    entry_rotational_dof: wp.array[int],
    # Input:
    network_input: wp.array2d[float],
    residual: wp.array2d[float],
    step_size: wp.array[float],
    # State in / out:
    activation: wp.array2d[float],
    extrapolated: wp.array2d[float],
):
    """a = clamp(y - step (J^T A)^T r, 0, 1) with the weighted residual r, then y = a + momentum (a - a_previous),
    [agents, muscles]."""
    agent, m = wp.tid()
    gradient = float(0.0)
    for e in range(muscle_entry_start[m], muscle_entry_start[m + 1]):
        gradient += network_input[agent, e] * residual[agent, entry_rotational_dof[e]]
    a = wp.clamp(extrapolated[agent, m] - step_size[agent] * gradient, 0.0, 1.0)
    extrapolated[agent, m] = a + momentum * (a - activation[agent, m])
    activation[agent, m] = a
