"""Hill-type musculotendon curves with a rigid tendon, as pointwise ``@wp.func`` physics.

Everything here is float32 and dimensionless unless a unit is given; lengths are in metres,
velocities in metres per second, forces in newtons, times in seconds, angles in radians.

Curves:

* active force-length: Thelen (2003) Gaussian, ``exp(-(l~-1)^2 / KSHAPE_ACTIVE)``;
* passive force-length: Thelen (2003) exponential, ``(exp(kPE (l~-1)/e0) - 1) / (exp(kPE) - 1)``
  for ``l~ >= 1``, else 0 (OpenSim 4.6 ``Thelen2003Muscle::calcfpe`` has the same shape);
* force-velocity: De Groote et al. (2016), as OpenSim's
  ``DeGrooteFregly2016Muscle::calcForceVelocityMultiplier``;
* pennation: constant thickness (OpenSim ``MuscleFixedWidthPennationModel``);
* activation: first-order dynamics with activation-dependent time constants (Thelen 2003,
  OpenSim ``MuscleFirstOrderActivationDynamicModel``).

The force is ``F = f0 (a f_A(l~) f_V(v~) + f_P(l~)) cos(alpha)`` along the tendon; with no pennation
and no force-velocity term this is the reference model's ``F = f0 (a f_A cos(pen) + f_P)``
(``/work/shared/model/README.md``).

References:
    Thelen, D. G. (2003). Adjustment of muscle mechanics model parameters to simulate dynamic
    contractions in older adults. J. Biomech. Eng. 125(1), 70-77.
    De Groote, F., Kinney, A. L., Rao, A. V., Fregly, B. J. (2016). Evaluation of direct collocation
    optimal control problem formulations for solving the muscle redundancy problem. Ann. Biomed.
    Eng. 44(10), 2922-2936.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

KSHAPE_ACTIVE = wp.constant(0.45)
"""Width of the Gaussian active force-length curve, Thelen's ``KshapeActive`` [dimensionless]."""

KSHAPE_PASSIVE = wp.constant(5.5)
"""Exponential shape factor of the passive force-length curve, Thelen's ``kPE`` [dimensionless]."""

FMAX_MUSCLE_STRAIN = wp.constant(0.3)
"""Passive fibre strain at which the passive force equals f0, Thelen's ``e0`` [dimensionless]."""

PASSIVE_FORCE_SCALE = wp.constant(math.expm1(5.5))
"""``exp(KSHAPE_PASSIVE) - 1``, normalises the passive curve to 1 at ``l~ = 1 + e0`` [dimensionless]."""

PASSIVE_STRAIN_CLAMP = wp.constant(1.0)
"""Largest fibre strain ``l~ - 1`` fed to the passive exponential [dimensionless].

An absurdly stretched path (a bad pose, a broken wrap) would otherwise overflow float32: the
exponent ``kPE (l~-1)/e0`` passes 88.7 at ``l~ = 5.8``. At the clamp (``l~ = 2``) the passive force
is already about 3.8e5 f0, far beyond any physiological state, so the clamp never changes a
meaningful force; it only keeps forces, their sums and ``J^T`` products finite.
"""

FV_D1 = wp.constant(-0.3211346127989808)
"""De Groote 2016 force-velocity coefficient d1 [dimensionless] (same value as OpenSim 4.6)."""

FV_D2 = wp.constant(-8.149)
"""De Groote 2016 force-velocity coefficient d2 [dimensionless] (same value as OpenSim 4.6)."""

FV_D3 = wp.constant(-0.374)
"""De Groote 2016 force-velocity coefficient d3 [dimensionless] (same value as OpenSim 4.6)."""

FV_D4 = wp.constant(0.8825327733249912)
"""De Groote 2016 force-velocity coefficient d4 [dimensionless]; makes ``f_V(-1) = 0`` in float64."""

MAX_CONTRACTION_VELOCITY = wp.constant(10.0)
"""Maximum fibre shortening velocity [optimal fibre lengths / s] (OpenSim's default)."""

PENNATION_SIN_MAX = wp.constant(0.99)
"""Upper bound on ``sin(alpha)`` [dimensionless] (alpha <= 81.9 deg).

Constant thickness drives ``alpha`` to 90 deg as the fibre shortens to its height; there
``cos(alpha) -> 0`` and the force along the tendon, and ``d cos / d l``, become singular. OpenSim
caps the angle for the same reason (``maximum_pennation_angle``, default acos(0.1) = 84.3 deg).
"""

FIBER_LENGTH_MIN = wp.constant(1.0e-6)
"""Smallest normalised fibre length used as a divisor in :func:`pennation_cos` [dimensionless]."""

TAU_ACT = wp.constant(0.010)
"""Activation time constant [s] (Thelen 2003)."""

TAU_DEACT = wp.constant(0.040)
"""Deactivation time constant [s] (Thelen 2003)."""


@wp.func
def active_force_length(l_norm: float) -> float:
    """Active force-length multiplier, Thelen 2003.

    Args:
        l_norm: Fibre length over optimal fibre length.

    Returns:
        ``f_A = exp(-(l~ - 1)^2 / KSHAPE_ACTIVE)``, 1 at the optimal length.
    """
    x = l_norm - 1.0
    return wp.exp(-x * x / KSHAPE_ACTIVE)


@wp.func
def passive_force_length(l_norm: float) -> float:
    """Passive force-length multiplier, Thelen 2003.

    Args:
        l_norm: Fibre length over optimal fibre length.

    Returns:
        ``f_P = (exp(kPE (l~-1)/e0) - 1) / (exp(kPE) - 1)`` for ``l~ >= 1``, else 0; the strain is
        clamped at ``PASSIVE_STRAIN_CLAMP`` to keep float32 finite.
    """
    if l_norm < 1.0:
        # A slack fibre bears no passive load.
        return 0.0
    strain = wp.min(l_norm - 1.0, PASSIVE_STRAIN_CLAMP)
    return (wp.exp(KSHAPE_PASSIVE * strain / FMAX_MUSCLE_STRAIN) - 1.0) / PASSIVE_FORCE_SCALE


@wp.func
def force_velocity(v_norm: float) -> float:
    """Force-velocity multiplier, De Groote et al. 2016 (OpenSim ``DeGrooteFregly2016Muscle``).

    Args:
        v_norm: Fibre lengthening velocity over ``MAX_CONTRACTION_VELOCITY * l_opt``; positive means
            lengthening (eccentric). Clamped to [-1, 1]: -1 is the fastest shortening by
            definition, and below it the curve turns negative.

    Returns:
        ``f_V = d1 log((d2 v + d3) + sqrt((d2 v + d3)^2 + 1)) + d4``: 0 at ``v = -1``, 1 at
        ``v = 0``, about 1.794 at ``v = 1``.
    """
    v = wp.clamp(v_norm, -1.0, 1.0)
    # log(x + sqrt(x^2 + 1)) = asinh(x), an odd function. It is evaluated on |x| because for
    # lengthening (x down to -8.5 at v = 1) the direct sum cancels and loses about 7 bits of float32.
    x = FV_D2 * v + FV_D3
    ax = wp.abs(x)
    asinh_x = wp.sign(x) * wp.log(ax + wp.sqrt(ax * ax + 1.0))
    f_v = FV_D1 * asinh_x + FV_D4
    # At v = -1 the exact value is 0; float32 rounding may leave -1e-7, and a muscle only pulls.
    return wp.max(f_v, 0.0)


@wp.func
def pennation_cos(l_fiber_norm: float, pennation_opt: float) -> float:
    """Cosine of the pennation angle of a constant-thickness muscle.

    The fibre's height ``l_opt sin(alpha0)`` is constant, so ``sin(alpha) = sin(alpha0) / l~``.

    Args:
        l_fiber_norm: Fibre length over optimal fibre length.
        pennation_opt: Pennation angle at the optimal fibre length [rad].

    Returns:
        ``cos(alpha)``, with ``sin(alpha)`` clamped to ``PENNATION_SIN_MAX``; exactly 1 when
        ``pennation_opt`` is 0.
    """
    sin_pen = wp.min(wp.sin(pennation_opt) / wp.max(l_fiber_norm, FIBER_LENGTH_MIN), PENNATION_SIN_MAX)
    return wp.sqrt(1.0 - sin_pen * sin_pen)


@wp.func
def activation_step(activation: float, excitation: float, dt: float) -> float:
    """Advance first-order activation dynamics by one step.

    ``da/dt = (u - a) / tau(a, u)`` with ``tau = TAU_ACT (0.5 + 1.5 a)`` when ``u > a`` and
    ``tau = TAU_DEACT / (0.5 + 1.5 a)`` otherwise (Thelen 2003; OpenSim
    ``MuscleFirstOrderActivationDynamicModel``). Freezing ``tau`` over the step makes the ODE linear,
    and its exact solution ``a + (u - a)(1 - exp(-dt/tau))`` is a convex combination of ``a`` and
    ``u``: unconditionally stable and never overshooting, even at dt = 1/480 s where ``dt/tau`` is
    up to 0.42. The error comes only from freezing ``tau`` and is first order in ``dt``.

    Args:
        activation: Activation at the start of the step, in [0, 1].
        excitation: Neural excitation, clamped to [0, 1].
        dt: Time step [s].

    Returns:
        Activation at the end of the step, in [0, 1].
    """
    u = wp.clamp(excitation, 0.0, 1.0)
    a = wp.clamp(activation, 0.0, 1.0)
    tau = TAU_DEACT / (0.5 + 1.5 * a)
    if u > a:
        tau = TAU_ACT * (0.5 + 1.5 * a)
    a_next = a + (u - a) * (1.0 - wp.exp(-dt / tau))
    # The convex combination can round a few ulps outside [0, 1].
    return wp.clamp(a_next, 0.0, 1.0)


@wp.func
def musculotendon_active_passive(
    l_mt: float,
    v_mt: float,
    l_mt0: float,
    lm: float,
    lt: float,
    f0: float,
    pennation_opt: float,
    use_force_velocity: int,
) -> wp.vec2:
    """Tension along a rigid tendon, split into its activation-linear and passive parts.

    ``musculotendon_force = activation * x + y``; the split gives the ``J^T A`` and ``J^T P``
    matrices.

    Args:
        l_mt: Musculotendon path length [m].
        v_mt: Musculotendon lengthening velocity [m/s].
        l_mt0: Rest path length at the zero pose [m].
        lm: Optimal fibre length as a fraction of ``l_mt0``.
        lt: Tendon slack length as a fraction of ``l_mt0``.
        f0: Maximum isometric force [N], >= 0 (weakness scales it).
        pennation_opt: Pennation angle at the optimal fibre length [rad].
        use_force_velocity: 0 replaces ``f_V`` by 1; otherwise the De Groote curve is used.

    Returns:
        ``(x, y)``: ``x = f0 f_A f_V cos(alpha)`` [N per unit activation] and
        ``y = f0 f_P cos(alpha)`` [N], both >= 0.
    """
    # Fibre length projected on the tendon line, (l_mt - l_slack) / l_opt: the model's
    # l~ = (l_mt / l_mt0 - lt) / lm when there is no pennation.
    l_along = (l_mt / l_mt0 - lt) / lm
    if l_along <= 0.0:
        # The path is shorter than the tendon slack length: the inextensible tendon goes slack.
        return wp.vec2(0.0, 0.0)
    # Constant thickness: l_f^2 = l_along^2 + (l_opt sin(alpha0))^2, here in units of l_opt.
    # sin(0) = 0 and sqrt(x * x) = x in IEEE arithmetic, so alpha0 = 0 keeps the model's l~ exactly.
    height = wp.sin(pennation_opt)
    l_norm = wp.sqrt(l_along * l_along + height * height)
    cos_pen = pennation_cos(l_norm, pennation_opt)
    f_v = float(1.0)
    if use_force_velocity != 0:
        # Rigid tendon + constant thickness: fibre velocity = v_mt cos(alpha).
        v_norm = v_mt * cos_pen / (MAX_CONTRACTION_VELOCITY * lm * l_mt0)
        f_v = force_velocity(v_norm)
    scale = f0 * cos_pen
    return wp.vec2(scale * active_force_length(l_norm) * f_v, scale * passive_force_length(l_norm))


@wp.func
def musculotendon_force(
    activation: float,
    l_mt: float,
    v_mt: float,
    l_mt0: float,
    lm: float,
    lt: float,
    f0: float,
    pennation_opt: float,
    use_force_velocity: int,
) -> float:
    """Tension along a rigid tendon, ``f0 (a f_A f_V + f_P) cos(alpha)``.

    Args:
        activation: Muscle activation, clamped to [0, 1] so the tension is never negative.
        l_mt: Musculotendon path length [m].
        v_mt: Musculotendon lengthening velocity [m/s].
        l_mt0: Rest path length at the zero pose [m].
        lm: Optimal fibre length as a fraction of ``l_mt0``.
        lt: Tendon slack length as a fraction of ``l_mt0``.
        f0: Maximum isometric force [N], >= 0.
        pennation_opt: Pennation angle at the optimal fibre length [rad].
        use_force_velocity: 0 replaces ``f_V`` by 1; otherwise the De Groote curve is used.

    Returns:
        Tendon tension [N], >= 0.
    """
    ap = musculotendon_active_passive(l_mt, v_mt, l_mt0, lm, lt, f0, pennation_opt, use_force_velocity)
    return wp.clamp(activation, 0.0, 1.0) * ap[0] + ap[1]


@wp.kernel
def eval_hill_curves(
    l_norm_in: wp.array[float],
    v_norm_in: wp.array[float],
    # outputs
    f_active_out: wp.array[float],
    f_passive_out: wp.array[float],
    f_velocity_out: wp.array[float],
):
    """Evaluate the three Hill curves pointwise, one thread per sample.

    Args:
        l_norm_in: Normalised fibre lengths, [n].
        v_norm_in: Normalised fibre velocities, [n].
        f_active_out: Active force-length multipliers, [n].
        f_passive_out: Passive force-length multipliers, [n].
        f_velocity_out: Force-velocity multipliers, [n].
    """
    i = wp.tid()
    f_active_out[i] = active_force_length(l_norm_in[i])
    f_passive_out[i] = passive_force_length(l_norm_in[i])
    f_velocity_out[i] = force_velocity(v_norm_in[i])


def hill_curves_numpy(l_norm, v_norm, *, device="cpu") -> dict[str, np.ndarray]:
    """Evaluate the Hill curves on host arrays (for tests and plots, not the step loop).

    Args:
        l_norm: Normalised fibre lengths, any shape.
        v_norm: Normalised fibre velocities, broadcastable against ``l_norm``.
        device: Warp device to run on.

    Returns:
        ``f_active``, ``f_passive`` and ``f_velocity``, float32 arrays of the broadcast shape.
    """
    l_b, v_b = np.broadcast_arrays(np.asarray(l_norm, dtype=np.float32), np.asarray(v_norm, dtype=np.float32))
    keys = ("f_active", "f_passive", "f_velocity")
    if l_b.size == 0:
        return {key: np.zeros(l_b.shape, dtype=np.float32) for key in keys}
    n = l_b.size
    l_wp = wp.array(np.ascontiguousarray(l_b).ravel(), dtype=float, device=device)
    v_wp = wp.array(np.ascontiguousarray(v_b).ravel(), dtype=float, device=device)
    outs = [wp.empty(n, dtype=float, device=device) for _ in keys]
    wp.launch(eval_hill_curves, dim=n, inputs=[l_wp, v_wp], outputs=outs, device=device)
    return {key: out.numpy().reshape(l_b.shape) for key, out in zip(keys, outs)}
