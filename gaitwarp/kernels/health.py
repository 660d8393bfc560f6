"""Divergence detection: flag agents whose state is not finite or moves impossibly fast (no host sync)."""

import warp as wp

DIVERGED_NAN = wp.constant(1)
"""Flag bit: a body pose or velocity is NaN or infinite."""
DIVERGED_SPEED = wp.constant(2)
"""Flag bit: a body's linear or angular speed exceeds its limit."""
DIVERGED_POSITION = wp.constant(4)
"""Flag bit: a body is farther from its world origin than the position limit."""


@wp.kernel
def check_divergence(
    body_count: int,
    max_linear_speed: float,
    max_angular_speed: float,
    max_distance: float,
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    # outputs
    diverged_out: wp.array[int],
):
    """ORs DIVERGED_* bits into each agent's flag, [agents]; flags stay set until the agent is reset."""
    agent = wp.tid()
    flags = int(0)
    for b in range(body_count):
        gb = agent * body_count + b
        p = wp.transform_get_translation(body_q[gb])
        v = wp.spatial_top(body_qd[gb])
        w = wp.spatial_bottom(body_qd[gb])
        q = wp.transform_get_rotation(body_q[gb])
        finite = wp.isfinite(p) and wp.isfinite(v) and wp.isfinite(w) and wp.isfinite(q)
        if not finite:
            flags = flags | DIVERGED_NAN
        else:
            if wp.length(v) > max_linear_speed or wp.length(w) > max_angular_speed:
                flags = flags | DIVERGED_SPEED
            if wp.length(p) > max_distance:
                flags = flags | DIVERGED_POSITION
    diverged_out[agent] = diverged_out[agent] | flags
