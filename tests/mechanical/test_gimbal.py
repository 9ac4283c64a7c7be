"""The gimbal eye against the analytic response of a damped torsional oscillator."""

from __future__ import annotations

import tomllib
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from mechanical.gimbal import GimbalError, GimbalEye, GimbalState, rotation_xyz
from mechanical.rig import default_rig_path


def _axis_constants(axis: int) -> tuple[float, float, float]:
    """k (N·mm/rad), c (N·mm·s/rad), I (kg·mm²) read straight from the shipped rig.toml."""
    doc = tomllib.loads(default_rig_path().read_text())["gimbal"]
    return doc["stiffness_nmm_per_rad"][axis], doc["damping_nmms_per_rad"][axis], doc["inertia_kgmm2"][axis]


def _free_response(theta0: float, k: float, c: float, inertia: float, t: np.ndarray) -> np.ndarray:
    """Analytic release from rest at theta0: I θ'' + c θ' + k θ = 0 in SI (I, k, c converted from mm units)."""
    I_si, k_si, c_si = inertia * 1e-6, k * 1e-3, c * 1e-3
    w0 = np.sqrt(k_si / I_si)
    zeta = c_si / (2 * np.sqrt(k_si * I_si))
    assert zeta < 1, "the shipped gimbal is underdamped"
    wd = w0 * np.sqrt(1 - zeta**2)
    return theta0 * np.exp(-zeta * w0 * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_release_follows_analytic_response(rig, axis):
    eye = GimbalEye(rig.gimbal, rig.eye_center_mm)
    k, c, inertia = _axis_constants(axis)
    theta0 = 0.2
    angles = np.zeros(3)
    angles[axis] = theta0
    from mechanical.gimbal import GimbalState

    state = GimbalState(angles, np.zeros(3))
    dt = 1e-3
    t = np.arange(1, 401) * dt
    got = []
    for _ in t:
        state = eye.step(state, dt)
        got.append(state.angles_rad[axis])
    expected = _free_response(theta0, k, c, inertia, t)
    np.testing.assert_allclose(got, expected, atol=1e-6 * theta0)
    # The decay's time constant τ = 2 I / c: the motion stays inside the envelope θ0 / sqrt(1 - ζ²) · exp(-t / τ).
    tau = 2 * inertia * 1e-6 / (c * 1e-3)
    zeta = c * 1e-3 / (2 * np.sqrt(k * 1e-3 * inertia * 1e-6))
    envelope = theta0 / np.sqrt(1 - zeta**2) * np.exp(-t / tau)
    assert np.all(np.abs(got) <= envelope + 1e-12)
    assert np.all(state.angles_rad[[i for i in range(3) if i != axis]] == 0)


def test_constant_torque_settles_at_spring_deflection(rig):
    eye = GimbalEye(rig.gimbal, rig.eye_center_mm)
    torque = np.array([1.5, -0.9, 0.5])  # N·mm
    state = eye.rest()
    for _ in range(3000):
        state = eye.step(state, 1e-3, torque_nmm=torque)
    np.testing.assert_allclose(state.angles_rad, torque / rig.gimbal.stiffness_nmm_per_rad, rtol=1e-6)


def test_target_is_followed_and_stops_hold(rig):
    eye = GimbalEye(rig.gimbal, rig.eye_center_mm)
    target = np.array([0.1, -0.05, 0.2])
    state = eye.rest()
    for _ in range(200):
        state = eye.step(state, 1e-3, target_rad=target)
    np.testing.assert_allclose(state.angles_rad, target, atol=1e-6)
    with pytest.raises(GimbalError, match="beyond the gimbal stops"):
        eye.step(state, 1e-3, target_rad=np.array([1.0, 0.0, 0.0]))
    with pytest.raises(GimbalError, match="not finite"):
        eye.step(state, 1e-3, torque_nmm=np.array([np.nan, 0.0, 0.0]))


def test_rotation_is_about_the_eye_centre(rig):
    eye = GimbalEye(rig.gimbal, np.array([0.5, -0.2, 0.3]))
    T = eye.T_rig_eye(np.array([0.2, 0.1, -0.3]))
    np.testing.assert_allclose(T[:3, :3] @ np.array([0.5, -0.2, 0.3]) + T[:3, 3], [0.5, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)


@pytest.mark.parametrize("k", [1e-6, 1e6])
@pytest.mark.parametrize("c", [0.0, 1e6])
@pytest.mark.parametrize("inertia", [1e-3, 1e6])
def test_the_step_stays_finite_at_the_corners_of_the_rig_file_ranges(k, c, inertia):
    """mechanical.rig refuses springs and dampers above 1e6 and an inertia outside [1e-3, 1e6] kg·mm²; inside, the
    exact step is finite, within the stops and warning-free (numpy's errors raised) from dt = 10 µs to 1 s."""
    from mechanical.gimbal import GimbalState
    from mechanical.rig import INERTIA_RANGE_KGMM2, MAX_GIMBAL, GimbalSpec

    assert (max(k, c), inertia) <= (MAX_GIMBAL, INERTIA_RANGE_KGMM2[1]) and inertia >= INERTIA_RANGE_KGMM2[0]
    limits = np.array([0.35, 0.35, 0.5])
    eye = GimbalEye(GimbalSpec(np.full(3, k), np.full(3, c), np.full(3, inertia), limits), np.zeros(3))
    with np.errstate(all="raise"):
        for dt in (1e-5, 1e-3, 1.0):
            s = GimbalState(np.zeros(3), np.zeros(3))
            for _ in range(50):
                s = eye.step(s, dt, target_rad=np.array([0.34, -0.34, 0.45]), target_rate_rad_s=np.zeros(3))
                assert np.all(np.isfinite(s.angles_rad)) and np.all(np.isfinite(s.rates_rad_s))
                assert np.all(np.abs(s.angles_rad) <= limits)


# ------------------------------------------- the twin's fast paths: the same numbers as scipy's and the plain step

_ANGLE = st.one_of(st.floats(-4.0, 4.0, allow_nan=False), st.sampled_from([0.0, -0.0, np.pi, -np.pi, 1e-300, 0.5]))


@settings(max_examples=400, deadline=None)
@given(a=_ANGLE, b=_ANGLE, c=_ANGLE)
def test_rotation_is_scipy_s_to_the_bit(a, b, c):
    assert np.array_equal(np.array(rotation_xyz(a, b, c)), Rotation.from_euler("XYZ", [a, b, c]).as_matrix())


def test_T_rig_eye_is_scipy_s_to_the_bit_over_many_angles_and_not_finite_ones(rig):
    eye = GimbalEye(rig.gimbal, rig.eye_center_mm)
    c = np.asarray(rig.eye_center_mm, float)
    rng = np.random.default_rng(3)
    for angles in [*rng.uniform(-0.6, 0.6, (2000, 3)), *rng.normal(0.0, 1e-4, (200, 3)), np.zeros(3)]:
        R = Rotation.from_euler("XYZ", angles).as_matrix()
        assert np.array_equal(eye.T_rig_eye(angles), np.block([[R, (c - R @ c)[:, None]], [np.zeros((1, 3)), 1.0]]))
    for bad in ([np.nan, 0.0, 0.0], [0.0, np.inf, 0.0]):
        assert np.isnan(eye.T_rig_eye(np.array(bad))[:3, :3]).any()


def _plain_step(eye: GimbalEye, state: GimbalState, dt: float, target, rate) -> GimbalState:
    """The driven step written out from the module's text: the hands' spring and damper over the return ones, the
    feed-forward torque, each axis's exact discrete map, the stops."""
    s = eye.spec
    k, c = s.stiffness_nmm_per_rad + eye.k_hand, s.damping_nmms_per_rad + eye.c_hand
    torque = np.zeros(3) + k * target + c * rate
    angles, rates = np.empty(3), np.empty(3)
    for i in range(3):
        a = 1000.0 / s.inertia_kgmm2[i]
        phi = expm(np.array([[0.0, 1.0, 0.0], [-a * k[i], -a * c[i], a], [0.0, 0.0, 0.0]]) * dt)
        x = phi @ np.array([state.angles_rad[i], state.rates_rad_s[i], torque[i]])
        angles[i], rates[i] = x[0], x[1]
    over = np.abs(angles) > s.limits_rad
    angles[over] = np.sign(angles[over]) * s.limits_rad[over]
    rates[over] = 0.0
    return GimbalState(angles, rates)


@lru_cache(maxsize=1)
def _driven_constants() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """SI inertia (kg·m²), driven stiffness (N·m/rad) and damping (N·m·s/rad), and the stops (rad), per axis."""
    consts = [_axis_constants(i) for i in range(3)]
    inertia = np.array([x[2] for x in consts]) * 1e-6
    k_tot = 51.0 * np.array([x[0] for x in consts]) * 1e-3
    c_tot = np.maximum(2.0 * np.sqrt(k_tot * inertia), np.array([x[1] for x in consts]) * 1e-3)
    limits = np.array(tomllib.loads(default_rig_path().read_text())["gimbal"]["limits_rad"], dtype=float)
    return inertia, k_tot, c_tot, limits


def _driven_ode_step(y: np.ndarray, dt: float, target, rate) -> np.ndarray:
    """The driven eye over ``dt`` by scipy's DOP853, from the rig file's constants and the module's text alone: each
    axis ``I θ'' = (k + k_h)(θ_t - θ) + (c + c_h)(ω_t - θ')`` in SI units, the hands' spring ``k_h = 50 k`` and
    their damper making the axis critically damped (``c + c_h = 2 sqrt((k + k_h) I)``, never below the return
    damper alone), the target and its rate held over the step; then the stops (a ring past one halts there).
    ``y``: (3, 2) angles (rad) and rates (rad/s)."""
    from scipy.integrate import solve_ivp

    inertia, k_tot, c_tot, limits = _driven_constants()

    def f(_t, x):
        th, om = x[:3], x[3:]
        return np.concatenate([om, (k_tot * (target - th) + c_tot * (rate - om)) / inertia])

    sol = solve_ivp(f, (0.0, dt), np.concatenate([y[:, 0], y[:, 1]]), method="DOP853", rtol=ODE_RTOL, atol=1e-14)
    assert sol.success
    out = np.column_stack([sol.y[:3, -1], sol.y[3:, -1]])
    over = np.abs(out[:, 0]) > limits
    out[over] = np.column_stack([np.sign(out[over, 0]) * limits[over], np.zeros(over.sum())])
    return out


ODE_RTOL = 1e-12


def test_the_driven_step_is_the_plain_step_to_the_bit_at_two_dts_in_turn(rig):
    """The step's constants and discrete maps kept from call to call give the numbers the plain step computes, also
    when dt changes and comes back, and when a target drives the eye into a stop.

    Besides, both are the driven dynamics integrated by scipy (:func:`_driven_ode_step`): the step advances the
    linear system exactly with the input held over dt, so the two differ by the integrator's error alone: under
    ``ODE_RTOL`` of the state's scale a step, and no growth across steps (the driven axes are critically damped),
    so at most the steps' count times that."""
    eye = GimbalEye(rig.gimbal, rig.eye_center_mm)
    rng = np.random.default_rng(5)
    state = ref = eye.rest()
    ode = np.zeros((3, 2))
    limits = rig.gimbal.limits_rad
    n_steps, stops = 330, 0
    scale = np.array([1.0, 1000.0])  # rad, rad/s: above every angle and rate the run reaches
    for n in range(n_steps):
        dt = (1e-3, 4e-3, 1e-3 / 3)[n % 3] if n > 100 else 1e-3
        if n < 300:
            target = np.clip(rng.normal(0.0, 0.2, 3), -limits, limits)
            rate = rng.normal(0.0, 2.0, 3)
        else:  # at the stops, with a feed-forward rate through them: the eye overshoots into them
            sign = 1.0 if n < 315 else -1.0
            target, rate = sign * limits, np.full(3, sign * 30.0)
        state, ref = eye.step(state, dt, target_rad=target, target_rate_rad_s=rate), _plain_step(eye, ref, dt,
                                                                                                    target, rate)
        assert np.array_equal(state.angles_rad, ref.angles_rad) and np.array_equal(state.rates_rad_s, ref.rates_rad_s)
        ode = _driven_ode_step(ode, dt, target, rate)
        tol = (n + 1) * ODE_RTOL * scale
        assert np.all(np.abs(state.angles_rad - ode[:, 0]) <= tol[0]), (n, state.angles_rad - ode[:, 0])
        assert np.all(np.abs(state.rates_rad_s - ode[:, 1]) <= tol[1]), (n, state.rates_rad_s - ode[:, 1])
        assert np.all(np.abs(state.rates_rad_s) < scale[1])
        stops += int(np.sum(np.abs(state.angles_rad) == limits))
    assert stops > 0  # the stops were met
    # free (no target) after driven: the return springs' own maps, not the hands': the analytic release from rest
    dt = 1e-3
    free = eye.step(GimbalState(np.full(3, 0.1), np.zeros(3)), dt)
    for i in range(3):
        k, c, inertia = _axis_constants(i)
        w0, zeta = np.sqrt(k * 1e-3 / (inertia * 1e-6)), c * 1e-3 / (2 * np.sqrt(k * 1e-3 * inertia * 1e-6))
        wd = w0 * np.sqrt(1 - zeta**2)
        assert free.angles_rad[i] == pytest.approx(_free_response(0.1, k, c, inertia, np.array([dt]))[0], rel=1e-9)
        rate = -0.1 * w0**2 / wd * np.exp(-zeta * w0 * dt) * np.sin(wd * dt)  # the release's derivative
        assert free.rates_rad_s[i] == pytest.approx(rate, rel=1e-9) and rate < 0
