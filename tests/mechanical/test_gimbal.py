"""The gimbal eye against the analytic response of a damped torsional oscillator."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from mechanical.gimbal import GimbalError, GimbalEye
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
