"""The vitrector's flow against published bench measurements (``data/vitrector_flow.toml``): the gauges' flows in the
ratios Lee & Choi (2023) measured, within +-20 %, for the gel the simulated cutter actually removes; the trends the
bench studies state for cut rate, duty cycle and vacuum; no formed gel removed with the cutter off.

What the tests compare is the volume the lattice loses to cuts (emergent from suction drawing elements in and cuts
removing them), not the fluidics formula alone. Where only a direction is published, the direction is tested. (The
27 G ratio was 24 % high while the suction drew at most one element into the port a tick: at this lattice's 0.25 mm
and 1 kHz that capped every gauge near 15.6 mm³/s, the smallest port least. Then, while the drawn volume was counted
as a column that the nearest element moved towards the port, the suction refilled only 0.48-0.72 of the bite between
cuts, a share that grew as the bite shrank, so biased open the gel removed did not fall with the cut rate: 27.7 and
27.7 mm³/s at 1,000 and 7,500 cpm. The suction now counts the elements that enter the bite.)"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from biomech.errors import ModelError
from biomech.vitreous import Lattice, VitrectorSettings, Vitreous, VitreousParams, flow_mm3_per_s, open_share
from tests.biomech.vitreous.conftest import vitrector

DATA = tomllib.loads((Path(__file__).parent / "data" / "vitrector_flow.toml").read_text())


def removed_flow(settings: VitrectorSettings, seconds=0.3, settle=0.1, n=20, h=0.25, fluidity=0.0, tick_hz=1000.0,
                 suction=None) -> float:
    """mm³/s the simulated cutter removes from a block of gel after about ``settle`` s: formed (``fluidity`` 0) or
    liquefied (1: the lacunae of a lattice whose liquefied share is the whole block). The window starts half a cut
    cycle after a cut (``settle`` is moved to it; where a tick holds several cycles, at a tick), so over ``seconds``
    holding a whole number of cycles the count of cuts in it is exact, never one more or less where a cut falls on
    its edge. ``suction``: the pedal's (None: the console's vacuum over 650 mmHg)."""
    dt = 1.0 / tick_hz
    if settings.cut_rate_cpm > 0:
        period = 60.0 / settings.cut_rate_cpm
        settle = (math.floor(settle / period) + 0.5) * period if period > dt else settle
    lat = Lattice.box(n, h, min_ratio=0.75, max_ratio=1.25, shear_ratio=0.25, origin_mm=(-(n - 1) * h / 2,) * 3)
    lat.fluidity[:] = fluidity
    vit = Vitreous(lat.finalize("cpu"), VitreousParams(tick_hz=tick_hz))
    vit.set_vitrector(settings)
    tools = {"tool": vitrector([0.05, 0.03, 0.3],
                               suction=settings.vacuum_mmhg / 650.0 if suction is None else suction)}
    at = [0.0]
    for _ in range(int(round((seconds + settle) / dt))):
        vit._instruments.set(tools)
        at.append(vit.step(dt).removed_volume_mm3)
    return (at[-1] - at[int(round(settle / dt))]) / seconds


@pytest.fixture(scope="module")
def gauge_flows():
    return {g: removed_flow(VitrectorSettings(g, 5000.0, 650.0, "biased_open")) for g in (23, 25, 27)}


@pytest.mark.parametrize("gauge", [23, 27])
def test_the_gauges_flows_are_in_the_ratios_measured_within_20_percent(gauge_flows, gauge):
    d = DATA["lee_choi_2023"]
    measured = {g: gain / share for g, gain, share in zip(d["gauges"], d["gain_ml_min"], d["gain_share"], strict=True)}
    ratio_sim = gauge_flows[gauge] / gauge_flows[25]
    ratio_bench = measured[gauge] / measured[25]
    assert ratio_sim == pytest.approx(ratio_bench, rel=0.2), (gauge, ratio_sim, ratio_bench)


def test_flow_rises_with_vacuum():
    assert DATA["lee_choi_2023"]["flow_vs_vacuum"] == "rises"
    low = removed_flow(VitrectorSettings(25, 5000.0, 250.0, "biased_open"))
    high = removed_flow(VitrectorSettings(25, 5000.0, 650.0, "biased_open"))
    assert high > 1.2 * low > 0


def test_biased_closed_flow_rises_with_the_cut_rate_and_biased_open_falls():
    assert DATA["abulon_2015"]["biased_closed_flow_vs_cut_rate"] == "rises"
    assert DATA["abulon_buboltz_2016"]["biased_open_flow_vs_cut_rate"] == "falls"
    slow = removed_flow(VitrectorSettings(25, 1000.0, 650.0, "biased_closed"))
    fast = removed_flow(VitrectorSettings(25, 7500.0, 650.0, "biased_closed"))
    assert fast > 1.2 * slow > 0
    # biased open: the port's open share, which the drawn flow follows, falls with the rate
    shares = [open_share(f, "biased_open") for f in (500.0, 2500.0, 5000.0, 7500.0)]
    assert all(a > b for a, b in zip(shares[:-1], shares[1:], strict=True))


@pytest.fixture(scope="module")
def biased_open_flows():
    """25 G, 650 mmHg, biased open: (the gel removed, the formula's flow) at each rate, over 0.36 s (3 to 45 whole
    cycles)."""
    out = {}
    for cpm in (500.0, 1000.0, 2500.0, 7500.0):
        v = VitrectorSettings(25, cpm, 650.0, "biased_open")
        out[cpm] = removed_flow(v, seconds=0.36, settle=0.12), flow_mm3_per_s(v)
    return out


def test_biased_open_the_removed_gel_falls_with_the_cut_rate(biased_open_flows):
    # The formula falls by 22 % from 1000 to 7500 cpm; the gel removed over the same span must fall by at least half
    # that, beyond the sampling of whole cuts.
    (slow, slow_formula), (fast, fast_formula) = biased_open_flows[1000.0], biased_open_flows[7500.0]
    assert fast_formula < 0.8 * slow_formula
    assert 0 < fast < 0.9 * slow, (slow, fast)


def test_each_cut_takes_the_cycle_s_flow_whatever_the_bite_s_size(biased_open_flows):
    # Free formed gel follows the suction, so a cut takes what a cycle drew in: a bite of 1.45 mm (500 cpm) as a bite of
    # 0.7 mm (7,500 cpm), counted in whole elements of 0.0156 mm³. (The suction once refilled 0.48-0.72 of the bite,
    # the share growing as the bite shrank.)
    for cpm, (removed, formula) in biased_open_flows.items():
        assert removed == pytest.approx(formula, rel=0.1), (cpm, removed, formula)


def test_at_low_cut_rates_biased_open_draws_most_and_biased_closed_least():
    order = DATA["abulon_2015"]["low_rate_order"]
    assert sorted(order) == sorted(["biased_open", "50_50", "biased_closed"])
    settings = [VitrectorSettings(25, 500.0, 450.0, mode) for mode in order]
    formula = [flow_mm3_per_s(v) for v in settings]
    assert formula[0] > formula[1] > formula[2] > 0
    # The gel removed, over 0.36 s (3 whole cycles at 500 cpm, so each mode is measured over the same 3 cuts).
    flows = [removed_flow(v, seconds=0.36, settle=0.12) for v in settings]
    assert flows[0] > flows[1] > flows[2] > 0, dict(zip(order, flows, strict=True))


def test_no_formed_gel_is_removed_with_the_cutter_off():
    assert DATA["magalhaes_2008"]["flow_at_zero_cut_rate_ml_s"] == 0.0
    assert removed_flow(VitrectorSettings(25, 0.0, 650.0, "50_50"), seconds=0.1, settle=0.05) == 0.0


def test_liquefied_gel_flows_faster_than_formed():
    v = VitrectorSettings(25, 5000.0, 400.0, "50_50")
    assert flow_mm3_per_s(v, 1.0) > flow_mm3_per_s(v, 0.0) > 0
    assert np.isfinite(flow_mm3_per_s(v, 0.5))
    # The gel removed from a liquefied block against a formed one, the same lattice otherwise (0.3 s: 25 cycles).
    liquid, formed = removed_flow(v, fluidity=1.0), removed_flow(v, fluidity=0.0)
    assert liquid > formed > 0, (liquid, formed)


@pytest.mark.parametrize("tick_hz", [1000.0, 100.0])
def test_a_tick_that_holds_several_cuts_removes_them_all(tick_hz):
    # 20,000 cpm at 100 Hz: 3.3 cuts a tick, which once removed one cycle's bite a tick (40 % of the flow)
    v = VitrectorSettings(25, 20000.0, 650.0, "50_50")
    assert removed_flow(v, tick_hz=tick_hz, seconds=0.3, settle=0.1) == pytest.approx(flow_mm3_per_s(v), rel=0.1)


def test_without_vacuum_a_cut_removes_nothing():
    # the cutter running in gel with no aspiration: what it severs is not carried away (the port's reach, half an
    # element about the shaft, once lost its gel at every cut)
    v = VitrectorSettings(25, 5000.0, 0.0, "50_50")
    assert removed_flow(v, seconds=0.1, settle=0.0) == 0.0


def test_the_pedal_draws_up_to_the_console_s_vacuum():
    # the vacuum is the pedal's (the instrument's suction, of 650 mmHg), never past the console's setting
    console = VitrectorSettings(25, 5000.0, 325.0, "50_50")
    at_console = removed_flow(console, suction=0.5)
    assert removed_flow(console, suction=1.0) == pytest.approx(at_console, rel=0.1)
    assert removed_flow(console, suction=0.0) == 0.0
    assert removed_flow(VitrectorSettings(25, 5000.0, 0.0, "50_50"), suction=1.0) == 0.0
    assert at_console == pytest.approx(flow_mm3_per_s(console), rel=0.1)


def test_numpy_numbers_are_settings_and_an_impossible_fluidity_is_refused():
    v = VitrectorSettings(np.int64(25), np.int64(5000), np.float32(325.0), "50_50")
    assert flow_mm3_per_s(v) == pytest.approx(flow_mm3_per_s(VitrectorSettings(25, 5000.0, 325.0, "50_50")))
    with pytest.raises(ModelError, match="cut_rate_cpm"):
        VitrectorSettings(25, np.bool_(True), 325.0, "50_50")
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ModelError, match="fluidity"):
            flow_mm3_per_s(v, bad)
