"""The two solvers against analytic results: spring-mass frequency, energy conservation, static sag of a string."""

from __future__ import annotations

import math

import numpy as np
import pytest

from biomech.membrane import energy, make_solver
from tests.biomech.conftest import chain, zero_crossings


def run(model, integrator: str, dt: float, steps: int, record=None, **options):
    solver = make_solver(model, integrator, **(options if integrator == "implicit" else {}))
    a, b, control = model.state(), model.state(), model.control()
    out = []
    for _ in range(steps):
        solver.step(a, b, control, dt)
        a, b = b, a
        if record is not None:
            out.append(record(a))
    return a, out


@pytest.mark.parametrize("integrator, rtol", [("euler", 2e-3), ("implicit", 1e-2)])
def test_spring_mass_oscillates_at_sqrt_k_over_m(integrator, rtol):
    k, m = 4.0, 1e-4  # mN/mm, kg: omega = 200 rad/s, period 31.4 ms
    b = chain(2, k, m)
    b._q[1] = np.array([0.0, 0.0, -1.05])  # 0.05 mm stretch; the rest length was set at 1 mm
    model = b.finalize()
    dt = 2e-5
    _, z = run(model, integrator, dt, 8000, record=lambda s: s.particle_q.numpy()[1, 2] + 1.0,
               iterations=50, tolerance=1e-6)
    t = dt * np.arange(1, 8001)
    crossings = zero_crossings(t, np.array(z))
    period = float(np.mean(np.diff(crossings)))
    assert len(crossings) >= 4
    assert period == pytest.approx(2 * math.pi / math.sqrt(k / m), rel=rtol)


def test_energy_conserved_without_damping_at_small_dt():
    b = chain(6, 10.0, 1e-5)
    rng = np.random.default_rng(3)
    for i in range(1, 6):
        b._q[i] = b._q[i] + rng.normal(0.0, 0.05, 3)
    model = b.finalize()
    e0 = energy(model, model.state())
    solver = make_solver(model, "euler")
    a, c, control = model.state(), model.state(), model.control()
    es = []
    for i in range(20000):  # 0.2 s, about 20 periods of the fastest mode
        solver.step(a, c, control, 1e-5)
        a, c = c, a
        if i % 500 == 0:
            es.append(energy(model, a))
    es = np.array(es)
    assert e0 > 0
    assert np.max(np.abs(es - e0)) < 5e-3 * e0  # symplectic Euler: bounded oscillation of O(dt) around E0


def test_implicit_energy_never_grows():
    b = chain(6, 10.0, 1e-5)
    for i in range(1, 6):
        b._q[i] = b._q[i] + np.array([0.1 * (-1) ** i, 0.05, 0.0])
    model = b.finalize()
    solver = make_solver(model, "implicit", iterations=40, tolerance=1e-6)
    a, c, control = model.state(), model.state(), model.control()
    es = [energy(model, a)]
    for _ in range(300):
        solver.step(a, c, control, 1e-3)  # far above the explicit limit (2/omega_max is about 1e-3 s)
        a, c = c, a
        es.append(energy(model, a))
    assert np.all(np.diff(es) <= 1e-9 + 1e-6 * es[0])
    assert es[-1] < 0.5 * es[0]


@pytest.mark.parametrize("integrator, dt, steps", [("euler", 2e-4, 4000), ("implicit", 2e-3, 400)])
def test_static_sag_of_a_hanging_string(integrator, dt, steps):
    n, k, m, g = 8, 5.0, 1e-5, 9810.0  # mN/mm, kg, mm/s²: each spring stretches by the weight below it over k
    b = chain(n, k, m, damping=2e-3, gravity=(0.0, 0.0, -g))
    model = b.finalize()
    state, _ = run(model, integrator, dt, steps, iterations=60, tolerance=1e-7)
    z = state.particle_q.numpy()[:, 2].astype(float)
    below = m * g * np.arange(n - 1, 0, -1)  # weight (mN) hanging from spring i (between nodes i and i+1)
    expected = -np.concatenate([[0.0], np.cumsum(1.0 + below / k)])
    np.testing.assert_allclose(z, expected, atol=2e-4 * np.abs(expected).max())
    sag = expected[-1] + (n - 1)  # total extra length, mm
    assert abs(sag) > 0.05  # the load is not negligible


def test_unknown_integrator_refused():
    from biomech import BiomechError, ModelError

    model = chain(2, 1.0, 1e-5).finalize()
    with pytest.raises(ModelError, match="integrator = 'rk4': must be one of euler, implicit") as e:
        make_solver(model, "rk4")
    assert isinstance(e.value, BiomechError) and isinstance(e.value, ValueError)
