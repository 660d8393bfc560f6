"""Verification of the Hill-type musculotendon curves in :mod:`gaitwarp.kernels.hill`.

References are independent of the kernel code where possible: the closed forms of the model README
(NumPy, float64), OpenSim 4.6 (``Thelen2003Muscle`` force-length curves and pennation,
``DeGrooteFregly2016Muscle`` force-velocity), fibre geometry written as triangle sides rather than
angles, and a fine-step RK4 integration of the activation ODE.
"""

import numpy as np
import opensim
import pytest
import warp as wp

from gaitwarp.kernels import hill

wp.config.quiet = True

_DEVICE = "cpu"

_EPS32 = float(np.finfo(np.float32).eps)
"""float32 machine epsilon, 1.19e-7."""

_CURVE_ATOL = 1e-6
"""Absolute tolerance on a unit-scale curve value: a few float32 ulps of values <= 1."""

_CURVE_RTOL = 1e-5
"""Relative tolerance on curve values: float32 ``exp`` of an argument up to 12.8 (passive curve at
l~ = 1.7) is off by ~|arg| eps = 1.5e-6, plus an ulp or two."""

_FORCE_RTOL = 2e-5
"""Relative tolerance on forces computed from path lengths.

``l~ = (l_mt / l_mt0 - lt) / lm`` carries ~2 eps relative error where the passive force matters
(l~ >= 1, where cancellation against lt costs < 2x), and the passive curve's log-slope
``kPE l~ / e0 <= 31`` amplifies it: worst case ~60 eps = 7e-6 (measured 1.1e-6).
"""

# Thelen 2003 parameters the README curves use (OpenSim's defaults are KshapePassive 5, e0 0.6).
_KSHAPE_ACTIVE = 0.45
_KSHAPE_PASSIVE = 5.5
_FMAX_MUSCLE_STRAIN = 0.3


# ---------------------------------------------------------------------------------------------
# Test kernels: one thread per sample.
# ---------------------------------------------------------------------------------------------


@wp.kernel
def _eval_pennation_cos(
    l_norm_in: wp.array[float],
    pennation_opt_in: wp.array[float],
    # outputs
    cos_out: wp.array[float],
):
    i = wp.tid()
    cos_out[i] = hill.pennation_cos(l_norm_in[i], pennation_opt_in[i])


@wp.kernel
def _eval_musculotendon(
    activation_in: wp.array[float],
    l_mt_in: wp.array[float],
    v_mt_in: wp.array[float],
    l_mt0_in: wp.array[float],
    lm_in: wp.array[float],
    lt_in: wp.array[float],
    f0_in: wp.array[float],
    pennation_opt_in: wp.array[float],
    use_force_velocity_in: wp.array[wp.int32],
    # outputs
    force_out: wp.array[float],
    active_passive_out: wp.array[wp.vec2],
):
    i = wp.tid()
    force_out[i] = hill.musculotendon_force(
        activation_in[i],
        l_mt_in[i],
        v_mt_in[i],
        l_mt0_in[i],
        lm_in[i],
        lt_in[i],
        f0_in[i],
        pennation_opt_in[i],
        use_force_velocity_in[i],
    )
    active_passive_out[i] = hill.musculotendon_active_passive(
        l_mt_in[i],
        v_mt_in[i],
        l_mt0_in[i],
        lm_in[i],
        lt_in[i],
        f0_in[i],
        pennation_opt_in[i],
        use_force_velocity_in[i],
    )


@wp.kernel
def _integrate_activation(
    activation_start_in: wp.array[float],
    excitation_in: wp.array[float],
    dt: float,
    step_count: int,
    # outputs
    activation_out: wp.array2d[float],
):
    i = wp.tid()
    a = activation_start_in[i]
    activation_out[i, 0] = a
    for k in range(step_count):
        a = hill.activation_step(a, excitation_in[i], dt)
        activation_out[i, k + 1] = a


@wp.kernel
def _eval_activation_step(
    activation_in: wp.array[float],
    excitation_in: wp.array[float],
    dt_in: wp.array[float],
    # outputs
    activation_out: wp.array[float],
):
    i = wp.tid()
    activation_out[i] = hill.activation_step(activation_in[i], excitation_in[i], dt_in[i])


def _f32(x):
    return wp.array(np.ascontiguousarray(x, dtype=np.float32), dtype=float, device=_DEVICE)


def _pennation_cos(l_norm, pennation_opt):
    l_norm = np.asarray(l_norm, dtype=np.float32)
    pen = np.broadcast_to(np.asarray(pennation_opt, dtype=np.float32), l_norm.shape)
    out = wp.empty(l_norm.size, dtype=float, device=_DEVICE)
    wp.launch(_eval_pennation_cos, dim=l_norm.size, inputs=[_f32(l_norm), _f32(pen)], outputs=[out], device=_DEVICE)
    return out.numpy()


def _musculotendon(activation, l_mt, v_mt, l_mt0, lm, lt, f0, pennation_opt, use_force_velocity):
    """Evaluate force and (active, passive) split on broadcast float32 inputs."""
    args = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float32) for x in (activation, l_mt, v_mt, l_mt0, lm, lt, f0, pennation_opt))
    )
    n = args[0].size
    use_fv = np.broadcast_to(np.asarray(use_force_velocity, dtype=np.int32), args[0].shape)
    force = wp.empty(n, dtype=float, device=_DEVICE)
    active_passive = wp.empty(n, dtype=wp.vec2, device=_DEVICE)
    wp.launch(
        _eval_musculotendon,
        dim=n,
        inputs=[*(_f32(x.ravel()) for x in args), wp.array(np.ascontiguousarray(use_fv.ravel()), dtype=wp.int32)],
        outputs=[force, active_passive],
        device=_DEVICE,
    )
    ap = active_passive.numpy()
    return force.numpy(), ap[:, 0], ap[:, 1]


# ---------------------------------------------------------------------------------------------
# References.
# ---------------------------------------------------------------------------------------------


def _readme_active(l_norm):
    # f_A(l~) = exp(-(l~ - 1)^2 / 0.45)
    return np.exp(-((l_norm - 1.0) ** 2) / 0.45)


def _readme_passive(l_norm):
    # f_P(l~) = (exp(5.5 (l~ - 1) / 0.3) - 1) / (e^5.5 - 1) for l~ >= 1, else 0
    return np.where(l_norm >= 1.0, (np.exp(5.5 * (l_norm - 1.0) / 0.3) - 1.0) / (np.exp(5.5) - 1.0), 0.0)


def _opensim_force_velocity(v_norm):
    # Static in C++ and in the Python binding: no model or state needed.
    return np.array([opensim.DeGrooteFregly2016Muscle.calcForceVelocityMultiplier(float(v)) for v in v_norm])


def _opensim_thelen(l_norm, pennation_opt):
    """Thelen2003Muscle multipliers and pennation at the given normalised fibre lengths.

    OpenSim 4.6's Thelen2003Muscle rejects ``ignore_tendon_compliance`` ("not currently implemented"),
    so the tendon stays compliant and the fibre length state is set directly; the force-length
    multipliers and the pennation angle depend on the fibre length alone.
    """
    optimal_fiber_length = 0.1
    model = opensim.Model()
    model.setGravity(opensim.Vec3(0.0, 0.0, 0.0))
    body = opensim.Body("body", 1.0, opensim.Vec3(0.0), opensim.Inertia(1.0))
    model.addBody(body)
    slider = opensim.SliderJoint(
        "slider", model.getGround(), opensim.Vec3(0.0), opensim.Vec3(0.0), body, opensim.Vec3(0.0), opensim.Vec3(0.0)
    )
    model.addJoint(slider)
    muscle = opensim.Thelen2003Muscle("muscle", 1000.0, optimal_fiber_length, 0.2, float(pennation_opt))
    muscle.set_KshapeActive(_KSHAPE_ACTIVE)
    muscle.set_KshapePassive(_KSHAPE_PASSIVE)
    muscle.set_FmaxMuscleStrain(_FMAX_MUSCLE_STRAIN)
    muscle.addNewPathPoint("origin", model.getGround(), opensim.Vec3(0.0))
    muscle.addNewPathPoint("insertion", body, opensim.Vec3(0.0))
    model.addForce(muscle)
    state = model.initSystem()
    slider.getCoordinate().setValue(state, 0.3)
    out = {"f_active": [], "f_passive": [], "cos_pennation": [], "l_norm": []}
    for l in l_norm:
        muscle.setFiberLength(state, float(l) * optimal_fiber_length)
        model.realizePosition(state)
        out["l_norm"].append(muscle.getNormalizedFiberLength(state))
        out["f_active"].append(muscle.getActiveForceLengthMultiplier(state))
        out["f_passive"].append(muscle.getPassiveForceMultiplier(state))
        out["cos_pennation"].append(muscle.getCosPennationAngle(state))
    return {key: np.array(val) for key, val in out.items()}


# ---------------------------------------------------------------------------------------------
# 1-3. Force-length and force-velocity curves.
# ---------------------------------------------------------------------------------------------


def test_force_length_matches_readme_closed_form():
    l_norm = np.linspace(0.3, 1.7, 1401, dtype=np.float32)
    curves = hill.hill_curves_numpy(l_norm, 0.0, device=_DEVICE)
    l64 = l_norm.astype(np.float64)
    np.testing.assert_allclose(
        curves["f_active"], _readme_active(l64), rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="f_active"
    )
    np.testing.assert_allclose(
        curves["f_passive"], _readme_passive(l64), rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="f_passive"
    )


def test_force_length_matches_opensim_thelen2003():
    # OpenSim 4.6 Thelen2003Muscle::calcfpe is the same exponential as the README (0 for l~ <= 1, no
    # linear extension), so both curves are compared over the whole range.
    l_norm = np.linspace(0.3, 1.7, 141, dtype=np.float32)
    ref = _opensim_thelen(l_norm.astype(np.float64), 0.0)
    np.testing.assert_allclose(ref["l_norm"], l_norm, rtol=1e-12, err_msg="OpenSim l_norm")
    curves = hill.hill_curves_numpy(l_norm, 0.0, device=_DEVICE)
    np.testing.assert_allclose(
        curves["f_active"], ref["f_active"], rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="f_active"
    )
    np.testing.assert_allclose(
        curves["f_passive"], ref["f_passive"], rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="f_passive"
    )


def test_force_velocity_matches_opensim_degroote():
    v_norm = np.linspace(-1.0, 1.0, 401, dtype=np.float32)
    f_v = hill.hill_curves_numpy(1.0, v_norm, device=_DEVICE)["f_velocity"]
    ref = _opensim_force_velocity(v_norm.astype(np.float64))
    # OpenSim's d4 makes f_V(-1) = 0 exactly; the kernel clamps float32 rounding below 0 to 0.
    np.testing.assert_allclose(f_v, np.maximum(ref, 0.0), rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="f_velocity")
    # Outside [-1, 1] the kernel holds the end values.
    f_v_out = hill.hill_curves_numpy(1.0, np.array([-3.0, -1.5, 1.5, 3.0]), device=_DEVICE)["f_velocity"]
    ref_out = np.maximum(_opensim_force_velocity([-1.0, -1.0, 1.0, 1.0]), 0.0)
    np.testing.assert_allclose(f_v_out, ref_out, atol=_CURVE_ATOL, err_msg="f_velocity clamped")


def test_max_contraction_velocity_matches_opensim_default():
    assert hill.MAX_CONTRACTION_VELOCITY == opensim.DeGrooteFregly2016Muscle().get_max_contraction_velocity()


def test_force_velocity_shape():
    v_norm = np.linspace(-1.0, 1.0, 2001, dtype=np.float32)
    f_v = hill.hill_curves_numpy(1.0, v_norm, device=_DEVICE)["f_velocity"]
    assert np.all(np.isfinite(f_v))
    assert np.all(f_v >= 0.0)
    # Strictly increasing: f_V'(v) = d1 d2 / sqrt((d2 v + d3)^2 + 1) > 0, at least 0.3 per unit v, so
    # 1e-3 apart in v the values differ by >= 3e-4, far above float32 rounding.
    assert np.all(np.diff(f_v) > 0.0)
    at = dict(zip((-1.0, 0.0, 1.0), hill.hill_curves_numpy(1.0, [-1.0, 0.0, 1.0], device=_DEVICE)["f_velocity"]))
    assert at[-1.0] == pytest.approx(0.0, abs=_CURVE_ATOL)
    assert at[0.0] == pytest.approx(1.0, abs=_CURVE_ATOL)
    # De Groote 2016: eccentric plateau ~1.8 f0 at v = 1 (1.7943 with these constants).
    assert at[1.0] == pytest.approx(1.7943429635553223, abs=_CURVE_ATOL)


def test_passive_clamp_keeps_float32_finite():
    l_norm = np.array([2.0, 3.0, 10.0, 1e6], dtype=np.float32)
    f_p = hill.hill_curves_numpy(l_norm, 0.0, device=_DEVICE)["f_passive"]
    assert np.all(np.isfinite(f_p))
    clamp_length = 1.0 + hill.PASSIVE_STRAIN_CLAMP
    np.testing.assert_allclose(f_p, _readme_passive(np.float64(clamp_length)), rtol=_CURVE_RTOL)


def test_hill_curves_numpy_broadcasts_and_handles_empty():
    out = hill.hill_curves_numpy(np.ones((2, 3)), np.zeros(3), device=_DEVICE)
    assert set(out) == {"f_active", "f_passive", "f_velocity"}
    for value in out.values():
        assert value.shape == (2, 3) and value.dtype == np.float32
    empty = hill.hill_curves_numpy(np.zeros(0), np.zeros(0), device=_DEVICE)
    assert all(value.shape == (0,) for value in empty.values())


# ---------------------------------------------------------------------------------------------
# 4. Pennation.
# ---------------------------------------------------------------------------------------------


def test_pennation_cos_zero_angle_is_exactly_one():
    l_norm = np.array([0.0, 1e-8, 0.01, 0.3, 1.0, 1.7, 100.0], dtype=np.float32)
    np.testing.assert_array_equal(_pennation_cos(l_norm, 0.0), np.ones_like(l_norm))


def test_pennation_cos_matches_closed_form_and_opensim():
    pennation_opt = 0.3
    # sin(alpha) = sin(0.3) / l~ <= 0.74 here: away from the 0.99 clamp and OpenSim's maximum angle.
    l_norm = np.linspace(0.4, 1.7, 131, dtype=np.float32)
    cos_pen = _pennation_cos(l_norm, pennation_opt)
    l64 = l_norm.astype(np.float64)
    closed_form = np.cos(np.arcsin(np.sin(np.float64(np.float32(pennation_opt))) / l64))
    np.testing.assert_allclose(cos_pen, closed_form, rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="closed form")
    ref = _opensim_thelen(l64, pennation_opt)
    np.testing.assert_allclose(cos_pen, ref["cos_pennation"], rtol=_CURVE_RTOL, atol=_CURVE_ATOL, err_msg="OpenSim")


def test_pennation_sin_is_clamped():
    pennation_opt = 0.3
    # Fibres shorter than sin(alpha0) / 0.99 optimal lengths would pennate past 81.9 deg.
    l_norm = np.array([0.0, 0.1, np.sin(pennation_opt) / 0.995], dtype=np.float32)
    expected = np.sqrt(1.0 - hill.PENNATION_SIN_MAX**2)
    np.testing.assert_allclose(_pennation_cos(l_norm, pennation_opt), expected, rtol=_CURVE_RTOL)


# ---------------------------------------------------------------------------------------------
# 6 (and 4). Musculotendon force.
# ---------------------------------------------------------------------------------------------

# A unit with the model's typical fractions: optimal fibre 0.5 l_mt0, tendon slack 0.5 l_mt0.
_L_MT0, _LM, _LT, _F0 = 0.25, 0.5, 0.5, 800.0


def _lengths_for(l_norm_along):
    """Path lengths whose rigid-tendon fibre length along the tendon is ``l_norm_along`` l_opt."""
    return (np.asarray(l_norm_along) * _LM + _LT) * _L_MT0


def test_musculotendon_force_matches_readme_without_pennation():
    rng = np.random.default_rng(0)
    l_mt = _lengths_for(np.linspace(0.3, 1.7, 281)).astype(np.float32)
    activation = rng.uniform(0.0, 1.0, l_mt.shape).astype(np.float32)
    v_mt = rng.uniform(-2.0, 2.0, l_mt.shape).astype(np.float32)
    force, _, _ = _musculotendon(activation, l_mt, v_mt, _L_MT0, _LM, _LT, _F0, 0.0, 0)
    # README: l~ = (L / l_mt0 - lt) / lm, F = f0 (a f_A cos(pen) + f_P), pen = 0.
    f32 = lambda x: np.float64(np.float32(x))  # noqa: E731 - the kernel sees float32 parameters
    l_norm = (l_mt.astype(np.float64) / f32(_L_MT0) - f32(_LT)) / f32(_LM)
    expected = f32(_F0) * (activation * _readme_active(l_norm) * np.cos(0.0) + _readme_passive(l_norm))
    np.testing.assert_allclose(force, expected, rtol=_FORCE_RTOL, atol=_FORCE_RTOL * _F0 * 1e-2, err_msg="force")


def test_musculotendon_force_with_pennation_matches_geometry():
    # Constant thickness as triangle sides: height h = l_opt sin(alpha0), fibre length
    # l_f = hypot(l_mt - l_slack, h), cos(alpha) = (l_mt - l_slack) / l_f, fibre velocity
    # v_f = v_mt cos(alpha); F = f0 (a f_A(l_f / l_opt) f_V(v_f / (10 l_opt)) + f_P(l_f / l_opt)) cos(alpha),
    # with f_V from OpenSim.
    rng = np.random.default_rng(1)
    pennation_opt = np.float32(0.3)
    n = 300
    l_mt = _lengths_for(rng.uniform(0.45, 1.6, n)).astype(np.float32)
    activation = rng.uniform(0.0, 1.0, n).astype(np.float32)
    v_mt = rng.uniform(-3.0, 3.0, n).astype(np.float32)
    force, _, _ = _musculotendon(activation, l_mt, v_mt, _L_MT0, _LM, _LT, _F0, pennation_opt, 1)

    l_mt0, lm, lt, f0 = (np.float64(np.float32(x)) for x in (_L_MT0, _LM, _LT, _F0))
    l_opt = lm * l_mt0
    l_along = l_mt.astype(np.float64) - lt * l_mt0
    height = l_opt * np.sin(np.float64(pennation_opt))
    l_fiber = np.hypot(l_along, height)
    cos_pen = l_along / l_fiber
    v_norm = np.clip(v_mt * cos_pen / (10.0 * l_opt), -1.0, 1.0)
    l_norm = l_fiber / l_opt
    f_v = np.maximum(_opensim_force_velocity(v_norm), 0.0)
    expected = f0 * (activation * _readme_active(l_norm) * f_v + _readme_passive(l_norm)) * cos_pen
    np.testing.assert_allclose(force, expected, rtol=_FORCE_RTOL, atol=_FORCE_RTOL * _F0 * 1e-2, err_msg="force")


def _random_units(rng, n):
    """Random units and states, including slack paths, absurd stretch and out-of-range inputs."""
    return dict(
        activation=rng.uniform(-0.5, 1.5, n),
        l_mt=_lengths_for(rng.uniform(-1.0, 4.0, n)),
        v_mt=rng.uniform(-20.0, 20.0, n),
        l_mt0=_L_MT0,
        lm=rng.uniform(0.4, 1.2, n),
        lt=rng.uniform(0.1, 0.9, n),
        f0=rng.uniform(10.0, 5000.0, n),
        pennation_opt=rng.choice([0.0, 0.1, 0.3, 0.5], n),
        use_force_velocity=rng.integers(0, 2, n),
    )


def test_force_is_activation_linear_split():
    rng = np.random.default_rng(2)
    units = _random_units(rng, 500)
    units["activation"] = rng.uniform(0.0, 1.0, 500)
    force, active, passive = _musculotendon(**units)
    activation = units["activation"].astype(np.float32)
    # Same float32 operations, up to one rounding of the final multiply-add (FMA contraction).
    np.testing.assert_allclose(force, activation * active + passive, rtol=2 * _EPS32, atol=0.0)


def test_weakness_scales_force_by_ratio():
    rng = np.random.default_rng(3)
    units = _random_units(rng, 500)
    force, active, passive = _musculotendon(**units)
    for ratio in (0.25, 0.6, 1.0):
        weak = dict(units, f0=(units["f0"].astype(np.float32) * np.float32(ratio)))
        weak_force, weak_active, weak_passive = _musculotendon(**weak)
        # Force is linear in f0; a few float32 roundings of f0 r vs r F differ.
        pairs = {"force": (force, weak_force), "active": (active, weak_active), "passive": (passive, weak_passive)}
        for name, (strong, scaled) in pairs.items():
            np.testing.assert_allclose(scaled, ratio * strong, rtol=8 * _EPS32, atol=0.0, err_msg=name)


def test_tension_is_never_negative_and_finite():
    rng = np.random.default_rng(4)
    force, active, passive = _musculotendon(**_random_units(rng, 4000))
    for name, value in (("force", force), ("active", active), ("passive", passive)):
        assert np.all(np.isfinite(value)), name
        assert np.all(value >= 0.0), name


def test_slack_tendon_transmits_nothing():
    l_mt = _lengths_for(np.array([-0.5, -1e-3, 0.0]))
    force, active, passive = _musculotendon(1.0, l_mt, 0.0, _L_MT0, _LM, _LT, _F0, 0.3, 1)
    np.testing.assert_array_equal(force, 0.0)
    np.testing.assert_array_equal(active, 0.0)
    np.testing.assert_array_equal(passive, 0.0)


def test_no_force_velocity_ignores_velocity():
    rng = np.random.default_rng(5)
    units = _random_units(rng, 500)
    units["use_force_velocity"] = 0
    base = _musculotendon(**units)
    for v_mt in (0.0, -5.0, 5.0):
        other = _musculotendon(**dict(units, v_mt=np.full(500, v_mt)))
        for name, a, b in zip(("force", "active", "passive"), base, other):
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_force_velocity_flag_changes_only_active_part():
    l_mt = _lengths_for(np.full(3, 1.2))
    v_opt = 10.0 * _LM * _L_MT0  # one max contraction velocity [m/s]
    v_mt = np.array([-0.5, 0.0, 0.5]) * v_opt
    _, active_fv, passive_fv = _musculotendon(1.0, l_mt, v_mt, _L_MT0, _LM, _LT, _F0, 0.0, 1)
    _, active, passive = _musculotendon(1.0, l_mt, v_mt, _L_MT0, _LM, _LT, _F0, 0.0, 0)
    np.testing.assert_array_equal(passive_fv, passive)
    np.testing.assert_allclose(active_fv / active, _opensim_force_velocity([-0.5, 0.0, 0.5]), rtol=_FORCE_RTOL)


# ---------------------------------------------------------------------------------------------
# 5. Activation dynamics.
# ---------------------------------------------------------------------------------------------

_DT = 1.0 / 480.0
"""The simulator's step [s]."""

_T_END = 0.2
"""Integration horizon [s]: five deactivation time constants."""


def _ode_rhs(a, u):
    # da/dt = (u - a) / tau, tau = TAU_ACT (0.5 + 1.5 a) if u > a else TAU_DEACT / (0.5 + 1.5 a)
    tau = 0.010 * (0.5 + 1.5 * a) if u > a else 0.040 / (0.5 + 1.5 * a)
    return (u - a) / tau


def _rk4_reference(a0, u, h, step_count):
    a = np.empty(step_count + 1)
    a[0] = a0
    for k in range(step_count):
        k1 = _ode_rhs(a[k], u)
        k2 = _ode_rhs(a[k] + 0.5 * h * k1, u)
        k3 = _ode_rhs(a[k] + 0.5 * h * k2, u)
        k4 = _ode_rhs(a[k] + h * k3, u)
        a[k + 1] = a[k] + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return a


def _integrate(a0, u, dt, step_count):
    a0 = np.atleast_1d(np.asarray(a0, dtype=np.float32))
    u = np.broadcast_to(np.asarray(u, dtype=np.float32), a0.shape)
    out = wp.empty((a0.size, step_count + 1), dtype=float, device=_DEVICE)
    wp.launch(
        _integrate_activation, dim=a0.size, inputs=[_f32(a0), _f32(u), dt, step_count], outputs=[out], device=_DEVICE
    )
    return out.numpy()


@pytest.mark.parametrize(
    ("a0", "u", "tau_min"),
    [
        (0.0, 1.0, 0.010 * 0.5),  # full activation: tau = TAU_ACT (0.5 + 1.5 a) from 5 ms to 20 ms
        (0.2, 0.6, 0.010 * 0.8),
        (1.0, 0.0, 0.040 / 2.0),  # full deactivation: tau = TAU_DEACT / (0.5 + 1.5 a) from 20 ms to 80 ms
        (0.9, 0.3, 0.040 / 1.85),
    ],
)
def test_activation_matches_fine_rk4(a0, u, tau_min):
    # RK4 at h = dt / 400 (error ~ h^4, < 1e-9) is the reference; the exponential step with frozen tau
    # is first order, so its error must (i) fall ~2x per halving of dt and (ii) stay below
    # |u - a0| dt / (2 tau_min): freezing tau costs at most ~ (dt / tau) |da| / 2 per step, summed
    # over a transient that moves a by |u - a0| (measured 2.5x to 9x below this bound).
    refine = 400
    step_count = round(_T_END / _DT)
    ref = _rk4_reference(a0, u, _DT / refine, step_count * refine)
    errors = []
    for halvings in range(3):
        k = 2**halvings
        a = _integrate(a0, u, _DT / k, step_count * k)[0]
        errors.append(np.abs(a - ref[:: refine // k]).max())
    assert errors[0] <= abs(u - a0) * _DT / (2.0 * tau_min), errors
    # Pre-asymptotic ratios measured 2.0-2.6 (the activation transient is only ~2 steps long at 1/480 s).
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 1.8) & (ratios < 2.8)), ratios


def test_deactivation_is_slower_than_activation():
    step_count = round(_T_END / _DT)
    rise, fall = _integrate([0.0, 1.0], [1.0, 0.0], _DT, step_count)
    # Time to go half way.
    t_rise = np.argmax(rise >= 0.5) * _DT
    t_fall = np.argmax(fall <= 0.5) * _DT
    assert 0.0 < t_rise < t_fall
    # Rise: from a = 0, tau runs 5 -> 12.5 ms over the first half; fall: tau runs 20 -> 32 ms.
    assert 0.005 * np.log(2.0) <= t_rise + _DT and t_rise <= 0.0125 * np.log(2.0) + _DT
    assert 0.020 * np.log(2.0) <= t_fall + _DT and t_fall <= 0.032 * np.log(2.0) + _DT


def test_activation_stays_in_unit_interval_and_clamps_excitation():
    rng = np.random.default_rng(6)
    n = 5000
    activation = rng.uniform(0.0, 1.0, n)
    excitation = rng.uniform(-1.0, 2.0, n)
    dt = rng.choice([1.0 / 4800.0, _DT, 0.05, 1.0], n)
    out = wp.empty(n, dtype=float, device=_DEVICE)
    inputs = [_f32(activation), _f32(excitation), _f32(dt)]
    wp.launch(_eval_activation_step, dim=n, inputs=inputs, outputs=[out], device=_DEVICE)
    a_next = out.numpy()
    assert np.all((a_next >= 0.0) & (a_next <= 1.0))
    # Excitation outside [0, 1] acts as its clamped value.
    inputs = [_f32(activation), _f32(np.clip(excitation, 0.0, 1.0)), _f32(dt)]
    wp.launch(_eval_activation_step, dim=n, inputs=inputs, outputs=[out], device=_DEVICE)
    np.testing.assert_array_equal(a_next, out.numpy())
    # Never overshoots the excitation: the step moves towards u and stops at it.
    u = np.clip(excitation, 0.0, 1.0).astype(np.float32)
    a = activation.astype(np.float32)
    assert np.all((a_next - a) * (u - a) >= 0.0)
    assert np.all(np.abs(a_next - a) <= np.abs(u - a) + _EPS32)
