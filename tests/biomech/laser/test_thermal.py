"""The thermal kernels against an independent solution: a thin disc source in water, whose temperature on the axis
is a one-dimensional integral of the point source's kernel (quadrature here, no table, no transform); and the
Arrhenius integral's threshold temperatures against the isothermal formula."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from biomech.errors import ModelError
from biomech.laser.thermal import (
    ARRHENIUS_A_PER_S,
    ARRHENIUS_EA_J_PER_MOL,
    GAS_R,
    HEIGHTS_UM,
    Arrhenius,
    Beam,
    Exposure,
    ThermalModel,
    TissueOptics,
)

KAPPA = 0.6 / 4.18e6  # m^2/s, water
RHO_C = 4.18e6  # J/(m^3 K)

# All the light absorbed in a 1 um RPE: a thin disc source (the model spreads a cell's heat evenly over it).
THIN = TissueOptics(media_transmission=1.0, rpe_um=1.0, rpe_mu_per_um=40.0, choroid_um=5.0, choroid_mu_per_um=0.0)


def disc_on_axis(power_w: float, radius_m: float, z_m: float, t_s: float, thick_m: float = 1e-6) -> float:
    """Temperature rise (K) at height z above a disc slab (radius a, thickness h below z = 0) in an unbounded
    medium, on its axis, when it has given off power P evenly since t = 0: the time integral of the point kernel over
    the slab, P / (pi a^2 rho c) * int_0^t (1 - exp(-a^2 / 4 kappa s)) (Phi((z + h) / sd) - Phi(z / sd)) / h ds,
    sd = sqrt(2 kappa s)."""
    def f(s):
        sd = math.sqrt(2 * KAPPA * s)
        axial = 0.5 * (math.erf((z_m + thick_m) / (math.sqrt(2) * sd)) - math.erf(z_m / (math.sqrt(2) * sd)))
        return axial / thick_m * (1 - math.exp(-radius_m**2 / (4 * KAPPA * s)))
    if t_s <= 0:
        return 0.0
    val, _ = quad(f, 0.0, t_s, limit=400, points=[min(t_s, 1e-6), min(t_s, 1e-4)])
    return power_w / (math.pi * radius_m**2 * RHO_C) * val


@pytest.mark.parametrize(("diameter_um", "duration_ms"), [(50.0, 10.0), (200.0, 100.0), (500.0, 20.0),
                                                          (100.0, 1000.0), (400.0, 3000.0)])
@pytest.mark.parametrize("height_um", [0.0, 50.0, 130.0])
def test_the_rise_on_the_axis_matches_the_disc_source(diameter_um, duration_ms, height_um):
    model = ThermalModel(THIN)
    res = model.solve(Exposure(100.0, duration_ms, Beam(diameter_um, 0.0, 0.0)))
    absorbed = res.absorbed_mw * 1e-3
    assert absorbed == pytest.approx(0.1, rel=1e-6)
    # Above the source the heat arrives after the exposure: the largest rise is that of the source switched on at 0
    # minus the same switched on at tau, at its worst time.
    z, a, tau = height_um * 1e-6, diameter_um / 2 * 1e-6, duration_ms * 1e-3
    times = tau + np.concatenate([[0.0], np.geomspace(1e-4, 3 * tau + 0.02, 24)])
    expected = max(disc_on_axis(absorbed, a, z, t) - disc_on_axis(absorbed, a, z, t - tau) for t in times)
    j = int(np.flatnonzero(HEIGHTS_UM == height_um)[0])
    assert res.rise_k[0, j] == pytest.approx(expected, rel=0.02)


def test_a_blurred_beam_spreads_its_heat_as_its_second_moment_says():
    # Long after the exposure started, far beyond the spot, only the power counts; near the centre the blurred
    # spot is cooler.
    model = ThermalModel(THIN)
    sharp = model.solve(Exposure(100.0, 50.0, Beam(200.0, 0.0, 0.0)))
    blurred = model.solve(Exposure(100.0, 50.0, Beam(200.0, 300.0, 0.0)))
    assert blurred.rise_k[0, 1] < 0.75 * sharp.rise_k[0, 1]
    far = sharp.radii_um > 600.0
    far_b = np.interp(sharp.radii_um[far], blurred.radii_um, blurred.rise_k[:, 1])
    np.testing.assert_allclose(far_b, sharp.rise_k[far, 1], rtol=0.15)


# The RPE's kinetics (Sramek 2009, the model's) and the visible lesion's (Schlott 2012, measured in rabbits: 273 kJ/mol,
# 3e44 /s; tests/biomech/laser/data/literature.toml).
KINETICS = {"rpe": Arrhenius(), "visible_lesion": Arrhenius(273e3, 3e44)}


@pytest.mark.parametrize("kinetics", ["rpe", "visible_lesion"])
@pytest.mark.parametrize("duration_ms", [10.0, 100.0, 1000.0])
def test_damage_integral_matches_the_isothermal_threshold(duration_ms, kinetics):
    # Omega = A exp(-Ea / R T) tau = 1 at the threshold temperature of an isothermal exposure, for
    # 10 ms to 1 s with either kinetics (48-63 C). Ours, where Omega crosses 1 at the beam's centre, sees a peak rise no
    # lower than that (the tissue is at its peak only for part of the exposure), and not far above it.
    k = KINETICS[kinetics]
    t_threshold = k.ea_j_per_mol / (GAS_R * math.log(k.a_per_s * duration_ms * 1e-3)) - 273.15
    assert k.threshold_c(duration_ms * 1e-3) == pytest.approx(t_threshold, abs=1e-9)
    model = ThermalModel(kinetics=k)
    lo, hi = 1.0, 5000.0
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        if model.solve(Exposure(mid, duration_ms, Beam(300.0))).omega[0, 1] < 1.0:
            lo = mid
        else:
            hi = mid
    res = model.solve(Exposure(hi, duration_ms, Beam(300.0)))
    peak_c = 37.0 + res.rise_k[0, 1]
    assert t_threshold < peak_c < t_threshold + 6.0
    assert 45.0 < t_threshold < 64.0


def test_the_default_kinetics_are_the_rpes():
    k = ThermalModel().kinetics
    assert (k.ea_j_per_mol, k.a_per_s) == (ARRHENIUS_EA_J_PER_MOL, ARRHENIUS_A_PER_S) == (340e3, 1.6e55)


@pytest.mark.parametrize("bad", [dict(ea_j_per_mol=0.0), dict(ea_j_per_mol=float("inf")), dict(a_per_s=-1.0),
                                 dict(a_per_s=float("nan"))])
def test_bad_kinetics_are_refused(bad):
    with pytest.raises(ModelError, match=next(iter(bad))):
        ThermalModel(kinetics=Arrhenius(**bad))


@pytest.mark.parametrize("duration_s", [0.0, -1.0, float("nan"), 1e-60])
def test_a_threshold_needs_a_duration_longer_than_one_over_a(duration_s):
    with pytest.raises(ModelError, match="duration_s"):
        Arrhenius().threshold_c(duration_s)


def test_pigment_scales_the_absorption():
    model = ThermalModel()
    w1, a1 = model.absorption(1.0)
    w2, a2 = model.absorption(2.0)
    o = model.optics
    rpe = 1 - math.exp(-o.rpe_um * o.rpe_mu_per_um)
    assert w1[-10:].sum() == pytest.approx(rpe)  # the last ten cells are the RPE's
    assert a1 == pytest.approx(1 - math.exp(-o.rpe_um * o.rpe_mu_per_um - o.choroid_um * o.choroid_mu_per_um))
    assert a2 > a1 and w2[-10:].sum() > w1[-10:].sum()


@pytest.mark.parametrize("bad", [dict(power_mw=0.0), dict(power_mw=float("nan")), dict(duration_ms=-1.0),
                                 dict(pigment=0.0), dict(duration_ms=4000.0)])
def test_bad_exposures_are_refused(bad):
    e = dict(power_mw=100.0, duration_ms=100.0, pigment=1.0) | bad
    with pytest.raises(ModelError, match=next(iter(bad))):
        ThermalModel().solve(Exposure(e["power_mw"], e["duration_ms"], Beam(200.0), e["pigment"]))
    with pytest.raises(ModelError, match="blur_um"):
        ThermalModel().solve(Exposure(100.0, 100.0, Beam(200.0, -1.0)))
