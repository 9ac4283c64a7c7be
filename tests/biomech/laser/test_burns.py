"""Burns against the clinical and laboratory literature (``data/literature.toml``: Jain et al. 2008, Palanker et
al. 2011, the Novus Spectra manual): size with power, duration and spot; more power for the same grade at shorter
durations; 20-ms lesions against 100-ms ones of the same grade; defocus; pigmentation; the texels a burn paints
and its whitening; the candidates tried for why 20-ms moderate burns come out too wide (issue 14), and the
visible-lesion threshold's temperatures against Schlott et al. 2012's measurements."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from biomech.errors import ModelError
from biomech.laser import (
    GRADE_HEIGHTS_UM,
    GRADES,
    HEIGHTS_UM,
    PIGMENT_REFERENCE_GREEN,
    WHITE_RGB,
    Arrhenius,
    Beam,
    Exposure,
    ThermalModel,
    TissueOptics,
    advance_whitening,
    burn,
    endolaser_beam,
    paint,
    pattern_offsets_mm,
    pigment_from_rgb,
    slit_lamp_beam,
    whitening,
)
from biomech.laser.thermal import BODY_C, GAS_R

LIT = tomllib.loads((Path(__file__).parent / "data" / "literature.toml").read_text())
# The middle of each grade's range of coagulation height (um): what "a burn of that grade" is taken to be here.
MID = {"barely_visible": 35.0, "light": 80.0, "moderate": 150.0}


@pytest.fixture(scope="module")
def model() -> ThermalModel:
    return ThermalModel()


def power_for(model, height_um: float, duration_ms: float, beam: Beam) -> float:
    """The power (mW) at which coagulation reaches ``height_um`` at the centre (bisection)."""
    lo, hi = 1.0, 50000.0
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        if burn(model, Exposure(mid, duration_ms, beam)).height_um < height_um:
            lo = mid
        else:
            hi = mid
    return hi


def test_the_clinical_anchor_makes_a_moderate_burn(model):
    # The one fitted constant: the middle of the manual's barrage settings makes a burn in the middle of "moderate".
    bar = LIT["novus_spectra"]["barrage"]
    assert bar["spot_um"][0] <= 300 <= bar["spot_um"][1] and bar["power_mw"][0] <= 350 <= bar["power_mw"][1]
    b = burn(model, Exposure(350.0, 200.0, slit_lamp_beam(300.0 / 1.08, 0.0)))
    assert b.grade == "moderate"
    assert b.height_um == pytest.approx(MID["moderate"], abs=3.0)
    # and its low and high ends make lighter and heavier burns
    grades = [burn(model, Exposure(p, 100.0, slit_lamp_beam(200.0 / 1.08, 0.0))).grade for p in (150.0, 450.0)]
    assert grades[0] in ("barely_visible", "light") and grades[1] in ("moderate", "intense")


def test_size_grows_linearly_with_power(model):
    # Jain 2008: "retinal lesion size increased linearly with laser power".
    assert any("linearly with laser power" in t for t in LIT["jain_2008"]["trends"])
    powers = np.linspace(250.0, 900.0, 8)
    d = np.array([burn(model, Exposure(p, 100.0, Beam(200.0))).diameter_um for p in powers])
    assert np.all(np.diff(d) > 0)
    fit = np.polyfit(powers, d, 1)
    r2 = 1 - np.sum((d - np.polyval(fit, powers)) ** 2) / np.sum((d - d.mean()) ** 2)
    assert fit[0] > 0 and r2 > 0.97


def test_size_grows_logarithmically_with_duration(model):
    # Jain 2008 and Sramek 2009: lesion width grows logarithmically with the pulse duration.
    assert any("logarithmically with pulse duration" in t for t in LIT["jain_2008"]["trends"])
    durations = np.array([10.0, 20.0, 30.0, 50.0, 70.0, 100.0])  # Jain's range: 1-100 ms
    d = np.array([burn(model, Exposure(500.0, t, Beam(200.0))).diameter_um for t in durations])
    assert np.all(np.diff(d) > 0)
    x = np.log(durations)
    fit = np.polyfit(x, d, 1)
    r2 = 1 - np.sum((d - np.polyval(fit, x)) ** 2) / np.sum((d - d.mean()) ** 2)
    assert r2 > 0.97
    # and not linearly: equal steps in duration give shrinking steps in size
    assert (d[5] - d[4]) / 30.0 < (d[1] - d[0]) / 10.0


def test_size_grows_with_the_spot(model):
    d = [burn(model, Exposure(500.0, 100.0, Beam(s))).diameter_um for s in (100.0, 200.0, 400.0)]
    assert d[0] < d[1] < d[2]


def test_shorter_exposures_need_more_power_for_the_same_grade(model):
    for grade in ("barely_visible", "light"):
        p = [power_for(model, MID[grade], t, Beam(200.0)) for t in (10.0, 20.0, 50.0, 100.0, 200.0)]
        assert all(a > b for a, b in zip(p, p[1:], strict=False))
        # between the adiabatic limit (power ~ 1 / duration) and the steady state (power independent of it)
        n = -np.polyfit(np.log([10.0, 20.0, 50.0, 100.0, 200.0]), np.log(p), 1)[0]
        assert 0.1 < n < 1.0


@pytest.mark.parametrize("grade", ["barely_visible", "light"])
def test_20ms_lesions_are_smaller_than_100ms_ones_more_so_with_a_small_beam(model, grade):
    # Palanker 2011: the area of 1,000 standard burns (100 ms, moderate) takes more 20-ms lesions of a grade, more
    # so with a 200-um beam than a 400-um one; the width ratio is sqrt(1000 / count).
    counts = LIT["palanker_2011"]["lesions_per_1000_standard"]
    ratio = {}
    for beam in ("400", "200"):
        b = Beam(float(beam))
        ref = burn(model, Exposure(power_for(model, MID["moderate"], 100.0, b), 100.0, b)).diameter_um
        short = burn(model, Exposure(power_for(model, MID[grade], 20.0, b), 20.0, b)).diameter_um
        ratio[beam] = short / ref
        published = math.sqrt(1000.0 / counts[beam][grade])
        assert ratio[beam] < 1.0
        assert ratio[beam] == pytest.approx(published, rel=0.4)
    assert ratio["200"] < ratio["400"]


def test_the_therapeutic_window_narrows_with_shorter_pulses_and_smaller_beams(model):
    # Jain 2008: the threshold power for a rupture over that of a mild coagulation fell from 3.9 to 3.0 (132-um beam)
    # and 5.4 to 3.7 (330 um) from 100 to 20 ms. Rupture: the RPE vaporises, at 180-190 C (Sramek 2009's fit to the
    # same group's rabbit thresholds); mild coagulation: the first visible grade. Nothing here was fitted to them.
    jain, vap = LIT["jain_2008"], LIT["sramek_2009"]["vaporization_c"]
    durations = jain["therapeutic_window_durations_ms"]
    window = {}
    for beam, published in jain["therapeutic_window"].items():
        for t, tw_published in zip(durations, published, strict=True):
            b = Beam(float(beam))
            mild = power_for(model, GRADE_HEIGHTS_UM["barely_visible"], t, b)
            rise = burn(model, Exposure(mild, t, b)).peak_rise_k
            # the rise is linear in power (conduction, no phase change below vaporisation)
            assert burn(model, Exposure(2 * mild, t, b)).peak_rise_k == pytest.approx(2 * rise, rel=1e-9)
            tw = [(v - BODY_C) / rise for v in vap]
            window[beam, t] = float(np.mean(tw))
            assert min(tw) == pytest.approx(tw_published, rel=0.35)  # a human retina's model, a rabbit's thresholds
        # the narrowing itself, as published
        shrink = window[beam, durations[1]] / window[beam, durations[0]]
        assert shrink == pytest.approx(published[1] / published[0], rel=0.15)
    for t in durations:
        assert window["330", t] > window["132", t]


def test_a_20ms_burn_as_deep_as_a_100ms_moderate_one_would_rupture(model):
    # Graded by how far coagulation reaches, a 20-ms "moderate" burn is as deep as a 100-ms one (150 um into the
    # retina): with a 400-um beam that heats the RPE past where it vaporises (180-190 C: Sramek 2009), i.e. it
    # ruptures Bruch's membrane, while the 100-ms burn stays far below. Palanker's moderate 20-ms burns were not
    # ruptures: they were shallower than 100-ms ones of the same grade (Jain 2008: "the width and axial extent of
    # the lesions are smaller"). The test below shows that no grading by the burn's appearance makes them so.
    b = Beam(400.0)
    vap = LIT["sramek_2009"]["vaporization_c"]
    short = burn(model, Exposure(power_for(model, MID["moderate"], 20.0, b), 20.0, b))
    long = burn(model, Exposure(power_for(model, MID["moderate"], 100.0, b), 100.0, b))
    assert BODY_C + short.peak_rise_k > max(vap)
    assert BODY_C + long.peak_rise_k < min(vap) - 30.0
    assert any("axial extent of the lesions are smaller" in t for t in LIT["jain_2008"]["trends"])


@pytest.mark.parametrize("beam", [400.0, 200.0])
def test_at_the_same_depth_a_20ms_burn_is_at_least_as_wide_as_a_100ms_one(model, beam):
    # What grading by depth implies: whatever depth a grade is given, its 20-ms burns are no narrower than its
    # 100-ms ones (heat conducted for 20 ms stays over the spot, so reaching a depth takes an RPE hot out to the
    # spot's edge), the more so the shallower the grade; Palanker 2011's same-grade lesions are narrower at 20 ms.
    b = Beam(beam)
    ratios = []
    for h in (20.0, 35.0, 50.0, 80.0, 115.0, 150.0, 185.0):
        d = [burn(model, Exposure(power_for(model, h, t, b), t, b)).diameter_um for t in (20.0, 100.0)]
        ratios.append(d[0] / d[1])
    assert min(ratios) > 0.99  # no narrower, to the grid's 1 %
    assert ratios[0] == max(ratios)


def _on_radii(radii_um: np.ndarray, res, values: np.ndarray) -> np.ndarray:
    """``values`` (R', Z) of the result ``res`` at ``radii_um`` (R,), linear in the radius: (R, Z)."""
    return np.stack([np.interp(radii_um, res.radii_um, values[:, j]) for j in range(values.shape[1])], axis=1)


def palanker_width_pair(model, b: Beam, count: int):
    """The 100-ms moderate burn of ``b`` and the 20-ms burn ``sqrt(1000 / count)`` as wide (Palanker 2011's width
    for ``count`` 20-ms lesions a 1,000 standard burns): (power, solve, burn) of each, 20 ms first."""
    p100 = power_for(model, MID["moderate"], 100.0, b)
    ref = burn(model, Exposure(p100, 100.0, b))
    width = math.sqrt(1000.0 / count) * ref.diameter_um
    lo, hi = 1.0, 50000.0
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        if burn(model, Exposure(mid, 20.0, b)).diameter_um < width:
            lo = mid
        else:
            hi = mid
    short = burn(model, Exposure(hi, 20.0, b))
    assert short.diameter_um == pytest.approx(width, rel=0.01)
    return ((hi, model.solve(Exposure(hi, 20.0, b)), short), (p100, model.solve(Exposure(p100, 100.0, b)), ref))


def less_coagulated_everywhere(s, r) -> float:
    """The largest ``log Omega`` of the result ``s`` over that of ``r`` on ``s``'s grid, where ``s`` damaged at all
    (``Omega > 1e-3``); negative: ``s`` is less coagulated at every such point."""
    assert s.radii_um[-1] < r.radii_um[-1]  # r's grid reaches past s's
    log_s = np.log(np.maximum(s.omega, 1e-300))
    log_r = _on_radii(s.radii_um, r, np.log(np.maximum(r.omega, 1e-300)))
    damaged = log_s > math.log(1e-3)
    assert damaged[0, 1]
    return float(np.max((log_s - log_r)[damaged]))


@pytest.mark.parametrize("beam", ["400", "200"])
def test_a_20ms_burn_as_wide_as_a_moderate_one_is_less_coagulated_everywhere_than_a_100ms_moderate_one(model, beam):
    # Why no grading by appearance can pass the xfail below. Palanker 2011 measured moderate 20-ms lesions
    # sqrt(1000 / count) as wide as 100-ms moderate ones (0.83 with a 400-um beam, 0.72 with 200 um). The 20-ms burn
    # that wide is less coagulated at every point of the fundus (Omega lower everywhere, by a factor e^1.5 or more),
    # and with the 400-um beam cooler everywhere too. Whatever whiteness coagulated retina shows (the reflectance of
    # its thickness times its scattering, seen through the inner retina against any fundus; its denatured share
    # 1 - exp(-Omega); any increasing function of the damage at each point), that burn shows less of it at every
    # radius than the 100-ms moderate burn, so a grading by appearance ranks it below, as grading by depth does.
    # What it is: coagulation into the outer nuclear layer (60-95 um), a visible burn short of rupture with the
    # 400-um beam; with 200 um its RPE reaches the vaporisation range.
    count = LIT["palanker_2011"]["lesions_per_1000_standard"][beam]["moderate"]
    (_, s, short), (_, r, _) = palanker_width_pair(model, Beam(float(beam)), count)
    assert less_coagulated_everywhere(s, r) < -1.0
    if beam == "400":
        assert np.all(s.rise_k < _on_radii(s.radii_um, r, r.rise_k))
        assert BODY_C + short.peak_rise_k < min(LIT["sramek_2009"]["vaporization_c"])
    assert 0.3 * MID["moderate"] < short.height_um < 0.7 * MID["moderate"]
    assert GRADE_HEIGHTS_UM["light"] < short.height_um < GRADE_HEIGHTS_UM["moderate"]


# Issue 14's candidates for the physics the xfail below lacks, each tried against the literature. Graded by depth, a
# 20-ms moderate burn with a 400-um beam is 1.05 as wide as a 100-ms one (Palanker 2011: 0.83); none of these brings
# it below 1.


def depth_graded_ratio(model, b: Beam, depth_um: float = MID["moderate"]) -> float:
    """The width of the 20-ms burn that coagulates ``depth_um`` into the retina over that of the 100-ms one."""
    d = [burn(model, Exposure(power_for(model, depth_um, t, b), t, b)).diameter_um for t in (20.0, 100.0)]
    return d[0] / d[1]


def rpe_mean_peak_c(model, b: Beam, depth_um: float, duration_ms: float) -> float:
    """The RPE's peak temperature (C, its middle) averaged over the beam's disc, at the power that coagulates
    ``depth_um`` into the retina: what optoacoustics, which hears the RPE's melanin heated under the beam, reads."""
    res = model.solve(Exposure(power_for(model, depth_um, duration_ms, b), duration_ms, b))
    r = res.radii_um
    inside = r <= b.diameter_um / 2
    rise = res.rise_k[inside, 0]
    return BODY_C + float(np.trapezoid(rise * r[inside], r[inside]) / np.trapezoid(r[inside], r[inside]))


@pytest.mark.parametrize("beam", [133.0, 200.0])
def test_the_visible_lesion_threshold_temperature_falls_with_duration_as_measured(model, beam):
    # Schlott 2012 (rabbits, optoacoustic temperatures): half the burns were ophthalmoscopically visible at 63 C
    # with 20 ms and 49 C with 400 ms. The barely-visible grade's threshold here (coagulation 20 um into the retina)
    # falls by as much (13-16 C, against 14), 4-9 C warmer (a human fundus's model, the rabbit's optoacoustics);
    # taken where the RPE itself coagulates (Omega = 1 at its face) it would fall half as much. The beams: 133 um
    # (Schlott 2016's) and 200 um.
    lit = LIT["schlott_2012"]
    b = Beam(beam)
    t_short, t_long = lit["ed50_durations_ms"]
    seen = [rpe_mean_peak_c(model, b, GRADE_HEIGHTS_UM["barely_visible"], t) for t in (t_short, t_long)]
    assert seen[0] - seen[1] == pytest.approx(lit["ed50_c"][0] - lit["ed50_c"][1], rel=0.25)
    for got, published in zip(seen, lit["ed50_c"], strict=True):
        assert 0.0 < got - published < 10.0
    at_rpe = [rpe_mean_peak_c(model, b, 0.5, t) for t in (t_short, t_long)]
    assert at_rpe[0] - at_rpe[1] < 0.6 * (lit["ed50_c"][0] - lit["ed50_c"][1])


def test_no_damage_kinetics_makes_a_20ms_moderate_burn_narrower():
    # Candidate (1): the retina whitens with kinetics of its own. Schlott 2012 measured the kinetics of the visible
    # lesion itself (273 kJ/mol, 3e44 /s); the steep limit (1000 kJ/mol, its frequency factor set to give the RPE's
    # 100-ms threshold) is a damage that is nearly a temperature threshold, whatever the retina's true Ea. Graded by
    # depth with any of them the 20-ms moderate burn stays as wide as the 100-ms one.
    lit = LIT["schlott_2012"]
    rpe = Arrhenius()
    visible = Arrhenius(lit["visible_lesion_activation_energy_kj_per_mol"] * 1e3,
                        lit["visible_lesion_frequency_factor_per_s"])
    steep_ea = 1000e3
    steep = Arrhenius(steep_ea, math.exp(steep_ea / (GAS_R * (rpe.threshold_c(0.1) + 273.15))) / 0.1)
    assert steep.threshold_c(0.1) == pytest.approx(rpe.threshold_c(0.1), abs=1e-6)
    # the visible lesion's kinetics: thresholds within 2 C of the RPE's from 20 to 400 ms
    for t in (0.02, 0.1, 0.4):
        assert visible.threshold_c(t) == pytest.approx(rpe.threshold_c(t), abs=2.0)
    for kinetics in (rpe, visible, steep):
        assert 1.0 < depth_graded_ratio(ThermalModel(kinetics=kinetics), Beam(400.0)) < 1.1


def test_a_soft_edged_beam_makes_a_20ms_moderate_burn_wider_not_narrower(model):
    # Candidate (2): a beam whose hot centre alone coagulates at short durations. Palanker 2011's patients were
    # treated with PASCAL, whose beam on the retina is a flat top (Sramek 2011); a softer edge all the same (a
    # Gaussian edge of 40-140 um on the 400-um spot) widens the depth-graded 20-ms burn more than the 100-ms one:
    # reaching the depth in 20 ms takes a hotter centre, and a soft edge lets that heat out further.
    assert "flat-top" in LIT["sramek_2011"]["beam"]
    ratios = [depth_graded_ratio(model, Beam(400.0, 0.0, edge)) for edge in (5.0, 40.0, 80.0, 140.0)]
    assert min(ratios) > 1.0
    assert ratios[-1] > ratios[0] + 0.03


@pytest.mark.parametrize("where", ["half_in_the_rpe", "all_in_the_rpe", "a_paler_choroid"])
def test_the_absorption_split_does_not_make_a_20ms_moderate_burn_narrower(where):
    # Candidate (3): choroidal absorption and the pigment's distribution. Half the light absorbed in the RPE
    # (Schlott 2016), all of it, or a choroid absorbing a quarter as much: graded by depth the 20-ms moderate burn
    # stays as wide, and the 20-ms burn as narrow as Palanker's stays cooler everywhere than the 100-ms moderate one.
    share = LIT["schlott_2016"]["rpe_absorbed_share"]
    base = TissueOptics()
    optics = {"half_in_the_rpe": TissueOptics(rpe_mu_per_um=-math.log(1.0 - share) / base.rpe_um),
              "all_in_the_rpe": TissueOptics(rpe_mu_per_um=0.5, choroid_mu_per_um=1e-6),
              "a_paler_choroid": TissueOptics(choroid_mu_per_um=base.choroid_mu_per_um / 4)}[where]
    m = ThermalModel(optics)
    rpe_share = m.absorption(1.0)[0][-10:].sum()  # the last ten cells are the RPE's
    assert {"half_in_the_rpe": share, "all_in_the_rpe": 0.993, "a_paler_choroid": 0.70}[where] == pytest.approx(
        rpe_share, abs=0.01)
    b = Beam(400.0)
    assert 1.0 < depth_graded_ratio(m, b) < 1.1
    count = LIT["palanker_2011"]["lesions_per_1000_standard"]["400"]["moderate"]
    (_, s, _), (_, r, _) = palanker_width_pair(m, b, count)
    assert np.all(s.rise_k < _on_radii(s.radii_um, r, r.rise_k))
    assert less_coagulated_everywhere(s, r) < -1.0


def _widths_um(res) -> np.ndarray:
    """The coagulated zone's diameter (um) at each of the result's heights (log Omega linear between radii)."""
    lo = np.log(np.maximum(res.omega, 1e-300))
    r = res.radii_um
    out = np.zeros(lo.shape[1])
    for j in range(lo.shape[1]):
        c = lo[:, j]
        if c[0] >= 0 and np.any(c < 0):
            k = int(np.flatnonzero(c < 0)[0]) - 1
            out[j] = 2.0 * (r[k] + (r[k + 1] - r[k]) * c[k] / (c[k] - c[k + 1]))
    return out


@pytest.mark.parametrize("beam", [400.0, 200.0])
def test_measured_higher_in_the_retina_a_20ms_moderate_burn_is_wider_still(model, beam):
    # Candidate (4): the lesion's width seen where the photoreceptors, the outer nuclear layer or the inner layers
    # are coagulated, rather than at the outer segments (Palanker 2011 measured "the width of the coagulated zone"
    # by OCT). The 20-ms burn's coagulated zone is a flat disc and the 100-ms one's a dome: the higher the width is
    # taken, the wider the 20-ms burn against the 100-ms one.
    assert "optical coherence tomography" in LIT["palanker_2011_abstract"]["methods"]
    b = Beam(beam)
    w = [_widths_um(model.solve(Exposure(power_for(model, MID["moderate"], t, b), t, b))) for t in (20.0, 100.0)]
    h = HEIGHTS_UM
    rows = (h >= 0.0) & (h <= GRADE_HEIGHTS_UM["moderate"])
    ratio = w[0][rows] / w[1][rows]
    assert np.all(ratio > 1.0)
    assert ratio[-1] >= ratio[np.flatnonzero(h[rows] == 10.0)[0]]


def test_grades_follow_duration_at_one_power_as_paulus_saw(model):
    # Paulus 2008 fired one power (175 mW in rabbits, a 330-um beam) for 5 to 100 ms: invisible at 5 ms, barely
    # visible at 7 ms, light or more from 10 ms. Graded by depth, there are powers (a rabbit's transmission is not
    # ours, so the power is sought) at which the burns follow that order.
    lit = LIT["paulus_2008"]
    b = Beam(lit["beam_um"])
    order = list(GRADES)
    seen = []
    for p in np.geomspace(600.0, 3000.0, 60):
        grades = {t: burn(model, Exposure(float(p), float(t), b)).grade for t in (5, 7, 10, 20, 50, 100)}
        ranks = [order.index(g) for g in grades.values()]
        assert ranks == sorted(ranks)  # longer at one power: never a lighter grade
        if (grades[5], grades[7]) == ("none", "barely_visible") and order.index(grades[10]) >= order.index("light"):
            seen.append(float(p))
    assert lit["grade_by_duration_ms"] == {"5": "none", "7": "barely_visible", "10": "light or more"}
    assert seen  # (1360-1436 mW on this grid)


@pytest.mark.parametrize("beam", ["400", "200"])
def test_at_the_rpes_peak_temperature_of_a_100ms_grade_20ms_burns_have_palankers_widths(model, beam):
    # What the thermal field does say about Palanker 2011's widths: a 20-ms burn that heats the RPE as hot as the
    # 100-ms burn of a grade (light, moderate) is as wide as Palanker's 20-ms lesions of that grade (0.71 against
    # 0.71 and 0.87 against 0.83 with 400 um; 0.52 against 0.60 and 0.72 against 0.72 with 200 um), and coagulates
    # less deep, as Jain 2008 saw ("the width and axial extent of the retinal lesions are smaller"). A grading by
    # the RPE's peak temperature would pass the xfail below, but it contradicts Paulus 2008: the first visible
    # 7-ms burn is hotter than a 100-ms "light" one, so no 7-ms burn could be barely visible.
    counts = LIT["palanker_2011"]["lesions_per_1000_standard"][beam]
    b = Beam(float(beam))
    ref = {g: burn(model, Exposure(power_for(model, MID[g], 100.0, b), 100.0, b)) for g in ("light", "moderate")}
    for g, r in ref.items():
        lo, hi = 1.0, 50000.0
        for _ in range(40):
            mid = math.sqrt(lo * hi)
            if burn(model, Exposure(mid, 20.0, b)).peak_rise_k < r.peak_rise_k:
                lo = mid
            else:
                hi = mid
        short = burn(model, Exposure(hi, 20.0, b))
        assert short.peak_rise_k == pytest.approx(r.peak_rise_k, rel=1e-6)
        ratio = short.diameter_um / ref["moderate"].diameter_um
        assert ratio == pytest.approx(math.sqrt(1000.0 / counts[g]), rel=0.15)
        assert short.height_um < 0.7 * r.height_um
    paulus = Beam(LIT["paulus_2008"]["beam_um"])
    light_100ms = burn(model, Exposure(power_for(model, GRADE_HEIGHTS_UM["light"], 100.0, paulus), 100.0, paulus))
    first_7ms = burn(model, Exposure(power_for(model, GRADE_HEIGHTS_UM["barely_visible"], 7.0, paulus), 7.0, paulus))
    assert light_100ms.grade == "light" and first_7ms.grade == "barely_visible"
    assert first_7ms.peak_rise_k > light_100ms.peak_rise_k


@pytest.mark.xfail(strict=True, reason="graded by how deep coagulation reaches, a 20-ms 'moderate' burn is as wide "
                                       "as a 100-ms one (ratio 1.05) where Palanker 2011 found 0.83, and it "
                                       "ruptures; a 20-ms burn as narrow as Palanker's is less coagulated everywhere "
                                       "than the 100-ms one (the test above), so no grading by appearance gives it "
                                       "either: the thermal field would have to change, and neither the visible "
                                       "lesion's kinetics, a softer beam, another absorption split nor another layer "
                                       "changes it enough (the candidate tests above)")
def test_20ms_moderate_lesions_are_smaller_than_100ms_ones(model):
    b = Beam(400.0)
    ref = burn(model, Exposure(power_for(model, MID["moderate"], 100.0, b), 100.0, b)).diameter_um
    short = burn(model, Exposure(power_for(model, MID["moderate"], 20.0, b), 20.0, b)).diameter_um
    assert short / ref == pytest.approx(math.sqrt(1000.0 / 1464.0), rel=0.15)


def test_defocus_spreads_and_dims_the_spot(model):
    beams = [slit_lamp_beam(200.0, d) for d in (0.0, 0.5, 1.0, 2.0, 4.0)]
    assert beams[0].effective_diameter_um == pytest.approx(math.sqrt((216.0 / 2) ** 2 + 10.0**2 / 2) * 2, rel=1e-6)
    sizes = [b.effective_diameter_um for b in beams]
    assert all(a < b for a, b in zip(sizes, sizes[1:], strict=False))
    burns = [burn(model, Exposure(400.0, 100.0, b)) for b in beams]
    peaks = [b.peak_rise_k for b in burns]
    assert all(a > b for a, b in zip(peaks, peaks[1:], strict=False))
    # The same power spread wider: the burn's grade falls until, far out of focus, nothing is seen.
    order = ["none", "barely_visible", "light", "moderate", "intense"]
    ranks = [order.index(b.grade) for b in burns]
    assert ranks == sorted(ranks, reverse=True) and ranks[0] > ranks[-1]
    assert burn(model, Exposure(400.0, 100.0, slit_lamp_beam(200.0, 8.0))).grade == "none"


def test_the_endolaser_spot_grows_with_distance(model):
    near, far = endolaser_beam(0.5), endolaser_beam(3.0)
    assert near.effective_diameter_um < far.effective_diameter_um
    half = math.asin(0.22 / 1.336)
    assert far.blur_um == pytest.approx(2 * 3000.0 * math.tan(half))
    assert burn(model, Exposure(300.0, 100.0, near)).diameter_um > burn(model, Exposure(300.0, 100.0, far)).diameter_um
    with pytest.raises(ModelError, match="distance_mm"):
        endolaser_beam(-1.0)


def test_pigment_reference_is_the_photographs_median_green():
    from skimage import data

    photo = data.retina()
    s = photo.shape[0]
    yy, xx = np.mgrid[0:s, 0:s]
    rr = np.hypot(xx - s / 2 + 0.5, yy - s / 2 + 0.5) / (s / 2)
    assert float(np.median(photo[..., 1][rr < 0.85])) == PIGMENT_REFERENCE_GREEN
    assert pigment_from_rgb(np.array([[120, 83, 40]], np.uint8)) == pytest.approx(1.0)


def test_a_darker_fundus_burns_more(model):
    dark, light = pigment_from_rgb(np.full((4, 4, 3), 40, np.uint8)), pigment_from_rgb(np.full((4, 4, 3), 160,
                                                                                                  np.uint8))
    assert dark > 1.0 > light
    d = [burn(model, Exposure(300.0, 100.0, Beam(200.0), p)).diameter_um for p in (light, 1.0, dark)]
    assert d[0] < d[1] < d[2]
    with pytest.raises(ModelError, match="pigment"):
        pigment_from_rgb(np.zeros((0, 3), np.uint8))


def test_grades_follow_the_coagulation_depth(model):
    seen = {}
    for p in np.geomspace(80.0, 2000.0, 30):
        b = burn(model, Exposure(float(p), 100.0, Beam(200.0)))
        seen.setdefault(b.grade, []).append(b.height_um)
        if b.grade == "none":
            assert b.diameter_um == 0.0 and b.alpha.max() == 0.0
        else:
            assert b.height_um >= GRADE_HEIGHTS_UM[b.grade] and b.diameter_um > 0
    assert list(seen) == ["none", "barely_visible", "light", "moderate", "intense"]


def test_paint_puts_the_burn_at_its_centre_and_whitens_over_the_first_second(model):
    b = burn(model, Exposure(400.0, 100.0, Beam(300.0)))
    h = w = 41
    yy, xx = np.mgrid[0:h, 0:w]
    radius_mm = np.hypot(xx - 20, yy - 20) * 0.02  # 20 um texels
    bg = np.full((h, w, 3), (150, 70, 40), np.uint8)
    patch = paint(bg, radius_mm, b, 1.0, (100, 200, w, h))
    assert patch.region == (100, 200, w, h) and patch.rgba.shape == (h, w, 4)
    a = patch.rgba[..., 3].astype(float) / 255
    assert a[20, 20] == pytest.approx(b.alpha[0], abs=0.01)
    assert a[20, 20] == a.max()
    # Whitened inside the burn's radius, untouched beyond it.
    inside = radius_mm < 0.9 * b.diameter_um / 2e3
    outside = radius_mm > 1.1 * b.radii_um[np.flatnonzero(b.alpha > 0)[-1]] / 1e3 + 0.02
    assert np.all(a[inside] > 0) and np.all(a[outside] == 0)
    assert np.all(patch.rgba[outside][:, :3] == bg[outside])
    centre = patch.rgba[20, 20, :3].astype(float)
    np.testing.assert_allclose(centre, bg[20, 20] * (1 - b.alpha[0]) + WHITE_RGB * b.alpha[0], atol=1.0)
    assert whitening(0.0) == 0.0 and whitening(0.25) == pytest.approx(1 - math.exp(-1))
    assert whitening(1.0) > 0.98


def test_overlapping_burns_whiten_to_the_same_texels_in_any_order(model):
    b1 = burn(model, Exposure(400.0, 100.0, Beam(300.0)))
    b2 = burn(model, Exposure(500.0, 100.0, Beam(250.0)))
    yy, xx = np.mgrid[0:40, 0:60]
    r1, r2 = np.hypot(xx - 20, yy - 20) * 0.02, np.hypot(xx - 32, yy - 20) * 0.02
    bg = np.random.default_rng(0).integers(30, 200, (40, 60, 3)).astype(np.uint8)
    one = advance_whitening(advance_whitening(bg, r1, b1, 0.0, 1.0), r2, b2, 0.0, 1.0)
    other = advance_whitening(advance_whitening(bg, r2, b2, 0.0, 0.4), r1, b1, 0.0, 1.0)
    other = advance_whitening(other, r2, b2, 0.4, 1.0)
    assert np.abs(one.astype(int) - other.astype(int)).max() <= 1


def test_patterns():
    off = pattern_offsets_mm(3, 2, 1.0, 200.0)
    assert off.shape == (6, 2)
    np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(off[:2, 0]), 0.4)  # centre to centre: spot (1 + spacing)
    for bad in ((6, 2, 1.0), (0, 2, 1.0), (2, 2, -0.5)):
        with pytest.raises(ModelError):
            pattern_offsets_mm(*bad, 200.0)
