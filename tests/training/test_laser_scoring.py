"""The photocoagulation exercises score the treatment they ask for: a barrage by how much of its break's ring the
burns wall (the ring is the exercise file's own; the walled share worked out here from the burns' positions), burns
in the band, spacing only where two burns can be spaced, efficiency only as far as the target was achieved; a press
in standby (the aiming beam) is no shot; a shot past the RPE's vaporisation is a rupture, never a wanted grade.

One barrage runs through the photocoagulation mode's real loop (``training.exercise_run.run_laser_exercise``: the
slit lamp aimed through the three-mirror lens, the patient's eye, the thermal burns); the other cases are built from
its own events (their grades, widths and heat kept, their positions moved as each case needs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ocusim.events import Event
from training import metrics
from training.curriculum import CurriculumError, find_exercise, parse_exercise
from training.metrics import MetricContext, SessionData, compute_metrics
from training.scoring import score_session

R = 12.0  # the default rig's eye: radius 12 mm about the rig's origin


def _laser_target(name: str):
    """The exercise's own target, read from its laser exercise file (``ocusim.laser_exercise``), and the exercise."""
    from ocusim.laser_exercise import load_exercise

    ex = find_exercise(name)
    return ex, load_exercise(ex.laser_exercise, R, np.zeros(3)).targets[0]


def _frame(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The break's axis and two unit vectors across it (Gram-Schmidt from x: any start does, angles are relative)."""
    n = centre / np.linalg.norm(centre)
    t1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    t1 /= np.linalg.norm(t1)
    return n, t1, np.cross(n, t1)


def _on_ring(centre: np.ndarray, arc_mm: float, phi_deg: float) -> list[float]:
    """The retina point ``arc_mm`` of arc from ``centre``, ``phi_deg`` round it."""
    n, t1, t2 = _frame(centre)
    g, f = arc_mm / R, math.radians(phi_deg)
    return (R * (math.cos(g) * n + math.sin(g) * (math.cos(f) * t1 + math.sin(f) * t2))).tolist()


def _shot(n: int, t: float, pos, diameter_um: float = 340.0, zone: str | None = "target", grade: str = "moderate",
          rise_k: float = 90.0, reason: str | None = None) -> Event:
    return Event(t, "laser_shot", {"shot": n, "pattern": None, "view": "mirror_1", "position_mm": pos,
                                   "power_mw": 300.0, "duration_ms": 150.0, "spot_um": 200.0, "focus_mm": 0.0,
                                   "beam_um": 216.0, "peak_rise_k": rise_k, "grade": grade,
                                   "diameter_um": diameter_um, "zone": zone, "reason": reason})


def _session(name: str, shots: list[Event], end_t: float) -> SessionData:
    return SessionData([Event(0.0, "exercise_start", {"exercise": name, "targets": 0}), *shots,
                        Event(end_t, "exercise_end", {"exercise": name, "peeled_fraction": 0.0,
                                                      "targets_reached": 0})])


def test_the_context_holds_the_exercise_files_ring():
    ex, target = _laser_target("slit_lamp_barrage")
    [ring] = ex.context.rings
    assert np.allclose(ring.center_mm, target.center_mm) and ring.ring_radius_mm == target.ring_radius_mm == 1.2
    assert ring.band_mm == target.band_mm == 0.6
    assert find_exercise("panretinal_laser").context.rings == ()  # a panretinal sector has no ring


def test_ring_coverage_is_the_share_of_the_ring_the_burns_wall():
    ex, target = _laser_target("slit_lamp_barrage")
    c, rho, band = np.asarray(target.center_mm), target.ring_radius_mm, target.band_mm
    ctx = ex.context
    w = 0.34  # mm, the barrage's burns (300 mW, 150 ms, 200 um: 339 um)
    r_ring = R * math.sin(rho / R)  # the ring's radius about the break's axis
    # a burn spans 2 asin(w / 2 / r) of the ring seen from the break, grown by half the widest wanted gap (one
    # width) each side: 2 asin(w / r)
    span = math.degrees(2 * math.asin(w / r_ring))
    assert 30.0 < span < 40.0  # twelve burns round the ring (30 degrees apart) meet; one missing leaves a gap

    def walled(positions, zone="target", context=ctx):
        shots = [_shot(k + 1, 0.5 + 0.1 * k, p, w * 1e3, zone) for k, p in enumerate(positions)]
        return compute_metrics(SessionData(shots), context, ["ring_coverage"])["ring_coverage"]

    ring12 = [_on_ring(c, rho, 30.0 * k) for k in range(12)]
    assert walled(ring12) == pytest.approx(1.0)
    assert walled(ring12[:1]) == pytest.approx(span / 360.0, rel=1e-6)
    assert walled(ring12[:1] * 12) == pytest.approx(span / 360.0, rel=1e-6)  # a heap walls one burn's width
    assert walled([ring12[0], ring12[6]]) == pytest.approx(2 * span / 360.0, rel=1e-6)
    one_missing = ring12[:3] + ring12[4:]
    assert walled(one_missing) == pytest.approx(1.0 - (60.0 - span) / 360.0, rel=1e-6)
    half = ring12[::2]  # every other burn: gaps of 60 degrees
    assert walled(half) == pytest.approx(6 * span / 360.0, rel=1e-6)
    # on a ring of 3 mm about the break: outside the band (1.2 +- 0.3 mm), walls nothing
    assert walled([_on_ring(c, 3.0, 30.0 * k) for k in range(12)], "other") == 0.0
    # the band's edges: inside by 0.01 mm counts, outside by 0.01 mm does not
    assert walled([_on_ring(c, rho + band / 2 - 0.01, 0.0)]) == pytest.approx(span / 360.0, rel=0.02)
    assert walled([_on_ring(c, rho - band / 2 - 0.01, 0.0)]) == 0.0
    # burns in a forbidden zone are the penalty's, not the wall's; without a ring there is nothing to wall
    assert walled(ring12, "vessel") == 0.0
    assert walled(ring12, context=MetricContext()) == 0.0


@pytest.fixture(scope="module")
def barrage_run(tmp_path_factory):
    """The shipped barrage's ring of twelve moderate burns (300 mW, 150 ms, 200 um), aimed through the lens one at a
    time as ``ocusim.laser_script`` plans it, run through the photocoagulation mode's loop."""
    from mechanical.slitlamp import SlitLampSettings
    from ocusim.laser_script import aim, barrage_ring, burn_width_mm
    from ocusim.stages.slitlamp import Keyframe, SlitLampScript
    from training.exercise_run import run_laser_exercise, start_exercise
    from training.session_data import read_session

    base = SlitLampSettings(laser_spot_um=200.0, laser_power_mw=300.0, laser_duration_ms=150.0, slit_width_mm=6.0,
                            slit_height_mm=12.0, lamp=0.9, magnification=8.0)

    def script_for(lx, geometry, zones):
        t = lx.targets[0]
        frames, at = [Keyframe(0.0, base.replace(fire=False))], 0.3
        for p in barrage_ring(t.center_mm, t.ring_radius_mm, burn_width_mm(base), zones.center_mm, zones.radius_mm):
            s = aim(geometry, base, p)
            assert s is not None
            exposure = s.laser_duration_ms * 1e-3 + 0.05
            frames += [Keyframe(at, s), Keyframe(at + 0.225, s.replace(fire=True)),
                       Keyframe(at + 0.225 + exposure, s.replace(fire=False))]
            at += 0.45 + exposure
        return SlitLampScript(frames, "test ring")

    path = tmp_path_factory.mktemp("barrage") / "ring.mcap"
    run = run_laser_exercise(start_exercise("slit_lamp_barrage"), script_for, path)
    return run, read_session(path)


def _arc_from(p, centre) -> float:
    p, centre = np.asarray(p, float), np.asarray(centre, float)
    return R * math.acos(float(np.clip(p @ centre / (np.linalg.norm(p) * np.linalg.norm(centre)), -1.0, 1.0)))


def test_a_barrage_scores_by_the_ring_it_walls(barrage_run):
    run, f = barrage_run
    ex, target = _laser_target("slit_lamp_barrage")
    shots = [e for e in f.data.events if e.kind == "laser_shot"]
    assert len(shots) == 12 and all(e.data["grade"] in ex.context.wanted_grades for e in shots)
    # every burn lies in the band, by its position's arc from the exercise's break
    assert all(abs(_arc_from(e.data["position_mm"], target.center_mm) - target.ring_radius_mm)
               <= target.band_mm / 2 for e in shots)
    good = run.result
    assert good.score == f.scores[-1]["score"]  # the run's /scores is the file's own events scored
    assert good.score >= 90.0
    start = next(e for e in f.data.events if e.kind == "exercise_start")

    def scored(moved: list[Event]) -> object:
        # the exercise run to its end (its duration): a scripted run ends after its last burn, incomplete
        return score_session(ex, _session(ex.name, moved, start.t + ex.duration_s))

    whole = scored(shots)
    assert whole.score == pytest.approx(good.score) and whole.passed
    first = shots[0]

    def moved(e: Event, pos, zone: str) -> Event:
        return Event(e.t, e.kind, {**e.data, "position_mm": pos, "zone": zone})

    # on a ring of 3 mm about the break, at each burn's own angle: entirely outside the band
    n = np.asarray(target.center_mm) / R

    def off_band(e: Event) -> list[float]:
        p = np.asarray(e.data["position_mm"], float) / R
        across = p - (p @ n) * n
        g = 3.0 / R
        return (R * (math.cos(g) * n + math.sin(g) * across / np.linalg.norm(across))).tolist()

    cases = {"one burn": [first], "two, opposite": [shots[0], shots[6]],
             "twelve on one spot": [moved(e, first.data["position_mm"], "target") for e in shots],
             "twelve off the band": [moved(e, off_band(e), "other") for e in shots]}
    results = {what: scored(case) for what, case in cases.items()}
    assert {what: r.score < ex.pass_score and not r.passed for what, r in results.items()} == dict.fromkeys(
        cases, True), {what: r.score for what, r in results.items()}
    assert good.metrics["ring_coverage"] >= 0.97
    for what, r in results.items():
        assert r.categories["target achievement"]["points"] == 0.0, what  # no ring walled
        assert r.categories["efficiency"]["points"] == 0.0, what  # quick, but achieved nothing
        assert r.metrics["ring_coverage"] < 0.25, what
    assert scored(cases["twelve off the band"]).metrics["target_zone_share"] == 0.0


def test_efficiency_counts_as_far_as_the_ring_is_walled(barrage_run):
    _, f = barrage_run
    ex = find_exercise("slit_lamp_barrage")
    shots = [e for e in f.data.events if e.kind == "laser_shot"]
    r = score_session(ex, _session(ex.name, shots[:3] + shots[4:], 600.0))  # one burn left out: an opening
    ta, eff = r.categories["target achievement"], r.categories["efficiency"]
    assert 0.0 < ta["points"] < ta["max_points"]
    [rule] = eff["rules"]
    time_share = min(1.0, max(0.0, (18.0 - r.metrics["treatment_time_s"]) / 9.0))
    assert time_share == 1.0
    assert eff["points"] == pytest.approx(eff["max_points"] * time_share * ta["points"] / ta["max_points"])
    assert eff["scaled_by"] == "target achievement" and rule["scale"] == pytest.approx(ta["points"] / ta["max_points"])
    assert any("scaled by target achievement" in what for what, _ in r.lost_points())


def test_a_press_in_standby_is_no_shot(barrage_run):
    _, f = barrage_run
    ex = find_exercise("slit_lamp_barrage")
    shots = [e for e in f.data.events if e.kind == "laser_shot"]
    start = next(e for e in f.data.events if e.kind == "exercise_start")
    # the laser in standby at 30 s: the pedal shows the aiming beam, nothing fires (as the slit lamp records it)
    aiming = _shot(13, 30.2, None, 0.0, None, "none", 0.0, "aiming_only")
    with_press = score_session(ex, _session(ex.name, [*shots, aiming], 600.0))
    without = score_session(ex, _session(ex.name, shots, 600.0))
    m = with_press.metrics
    assert (m["treatment_time_s"], with_press.score) == (pytest.approx(shots[-1].t - start.t), without.score)
    assert m["treatment_time_s"] < 10.0 and with_press.categories == without.categories
    extra = compute_metrics(_session(ex.name, [*shots, aiming], 600.0), ex.context, ["laser_shots", "aiming_presses"])
    assert extra == {"laser_shots": 12.0, "aiming_presses": 1.0}


def test_spacing_needs_two_burns():
    ex, target = _laser_target("slit_lamp_barrage")
    c = np.asarray(target.center_mm)
    one = score_session(ex, _session(ex.name, [_shot(1, 0.5, _on_ring(c, 1.2, 0.0))], 600.0))
    [rule] = [r for r in one.categories["tissue treatment"]["rules"] if r["metric"] == "spacing_error_widths"]
    # one burn is no spacing, not a perfect one
    assert (rule["points"], rule.get("void")) == (0.0, "no spaced_burns")
    assert one.metrics["spaced_burns"] == 0.0
    two = score_session(ex, _session(ex.name, [_shot(1, 0.5, _on_ring(c, 1.2, 0.0)),
                                               _shot(2, 1.0, _on_ring(c, 1.2, 30.0))], 600.0))
    [rule] = [r for r in two.categories["tissue treatment"]["rules"] if r["metric"] == "spacing_error_widths"]
    assert "void" not in rule and rule["points"] == rule["max_points"]  # 0.63 mm apart: a gap of 0.85 widths
    assert two.metrics["spaced_burns"] == 2.0


def test_the_vaporisation_threshold_is_the_literatures():
    import tomllib
    from pathlib import Path

    from biomech.laser.thermal import BODY_C as MODEL_BODY_C

    lit = tomllib.loads((Path(__file__).parents[1] / "biomech/laser/data/literature.toml").read_text())
    assert metrics.BODY_C == MODEL_BODY_C
    assert metrics.BODY_C + metrics.RPE_VAPORISATION_RISE_K == min(lit["sramek_2009"]["vaporization_c"]) == 180.0


@pytest.mark.parametrize("name", ["slit_lamp_barrage", "panretinal_laser"])
def test_a_shot_past_vaporisation_is_a_rupture(name):
    from biomech.laser import Exposure, ThermalModel, burn, slit_lamp_beam

    model = ThermalModel()
    # 2000 mW, 10 ms, a 50 um spot: graded moderate by its depth, its RPE ~1900 K over body temperature
    hot = burn(model, Exposure(2000.0, 10.0, slit_lamp_beam(50.0, 0.0)))
    fine = burn(model, Exposure(300.0, 150.0, slit_lamp_beam(200.0, 0.0)))
    assert hot.grade == "moderate" and hot.peak_rise_k > 10 * (180.0 - 37.0)
    assert fine.grade == "moderate" and fine.peak_rise_k < 180.0 - 37.0
    ex, target = _laser_target(name)
    if target.kind == "barrage":
        pts = [_on_ring(np.asarray(target.center_mm), target.ring_radius_mm, 30.0 * k) for k in range(12)]
    else:  # the sector's middle, burns 0.6 mm apart
        from ocusim.laser_exercise import sphere_point

        pts = [sphere_point(42.0 + 2.8 * (k // 6), -12.5 + 5.0 * (k % 6), R, np.zeros(3)).tolist()
               for k in range(12)]

    def shot(k, b):
        return _shot(k + 1, 0.5 + 0.65 * k, pts[k], b.diameter_um, "target", b.grade, b.peak_rise_k)

    base = score_session(ex, _session(name, [shot(k, fine) for k in range(12)], 600.0))
    assert not base.penalties
    for n_hot in (1, 2, 4):
        shots = [shot(k, hot if k < n_hot else fine) for k in range(12)]
        r = score_session(ex, _session(name, shots, 600.0))
        # never a wanted grade, whatever it looks like
        assert r.metrics["grade_on_target_share"] == pytest.approx((12 - n_hot) / 12)
        assert [p["complication"] for p in r.penalties] == ["rupture"]
        [penalty] = [p for p in ex.penalties if p.metric == "rupture_shots"]
        assert r.metrics["rupture_shots"] == n_hot
        [p] = r.penalties
        assert p["complication"] == "rupture" and p["points"] == min(penalty.points * n_hot, penalty.max_points)


def _sector_points(rows: int, cols: int, step_deg: float) -> list[list[float]]:
    from ocusim.laser_exercise import sphere_point

    return [sphere_point(40.0 + step_deg * (i + 0.5), -15.0 + step_deg * 1.55 * (j + 0.5), R, np.zeros(3)).tolist()
            for i in range(rows) for j in range(cols)]


def test_a_panretinal_sector_scores_by_its_distinct_burns():
    ex, target = _laser_target("panretinal_laser")
    # 3 rows of 7 burns of 340 um across the sector (polar 40-48, azimuth -15 to 15 degrees): rows 2.6 degrees
    # (0.54 mm) apart, burns 4 degrees of azimuth (0.56-0.61 mm) apart
    pts = _sector_points(3, 7, 2.6)  # 21 burns
    for p in pts:
        q = np.asarray(p) / R
        polar, az = math.degrees(math.acos(-q[2])), math.degrees(math.atan2(q[1], q[0]))
        assert target.polar_deg[0] <= polar <= target.polar_deg[1]
        assert target.azimuth_deg[0] <= az <= target.azimuth_deg[1]
    d = np.linalg.norm(np.asarray(pts)[:, None] - np.asarray(pts)[None], axis=2)
    np.fill_diagonal(d, np.inf)
    gaps = (d.min(axis=1) - 0.34) / 0.34
    assert (gaps >= 0.5).all() and (gaps <= 1.0).all()  # spaced as wanted
    full = score_session(ex, _session(ex.name, [_shot(k + 1, 0.5 + 0.65 * k, p) for k, p in enumerate(pts)], 600.0))
    one = score_session(ex, _session(ex.name, [_shot(1, 0.5, pts[10])], 600.0))
    assert (one.score < ex.pass_score, one.passed) == (True, False), one.score
    assert full.score >= 90.0 and full.passed
    assert full.metrics["distinct_target_burns"] == 21
    assert one.categories["target achievement"]["points"] == 0.0 and one.categories["efficiency"]["points"] == 0.0
    heaped = _session(ex.name, [_shot(k + 1, 0.5 + 0.65 * k, pts[10]) for k in range(21)], 600.0)
    heap = score_session(ex, heaped)
    assert compute_metrics(heaped, ex.context, ["target_burns"]) == {"target_burns": 21.0}
    assert heap.metrics["distinct_target_burns"] == 1
    assert heap.score < ex.pass_score and not heap.passed


SCALED = """
name = "scaled"
mode = "vitrectomy"
duration_s = 10.0
[[scoring.categories]]
name = "target achievement"
weight = 3.0
rules = [{ metric = "peeled_fraction", full = 1.0, zero = 0.0 }]
[[scoring.categories]]
name = "efficiency"
weight = 1.0
scaled_by = "target achievement"
rules = [{ metric = "task_time_s", full = 2.0, zero = 6.0 }]
"""


def test_a_category_scaled_by_another():
    ex = parse_exercise(SCALED, "scaled.toml")
    events = [Event(0.0, "exercise_start", {"exercise": "scaled", "targets": 0}),
              Event(4.0, "exercise_end", {"exercise": "scaled", "peeled_fraction": 0.4, "targets_reached": 0})]
    r = score_session(ex, SessionData(events))
    # target achievement: 75 x 0.4 = 30; efficiency: 25 x (4 s on 2..6: half) x 0.4 = 5
    assert r.categories["target achievement"]["points"] == pytest.approx(30.0)
    assert r.categories["efficiency"]["points"] == pytest.approx(5.0) and r.score == pytest.approx(35.0)
    assert list(r.categories) == ["target achievement", "efficiency"]
    for bad, match in [('scaled_by = "efficiency"', "not another category"),
                       ('scaled_by = "speed"', "not another category"),
                       ('scaled_by = 3', "expected a string")]:
        with pytest.raises(CurriculumError, match=match):
            parse_exercise(SCALED.replace('scaled_by = "target achievement"', bad), "scaled.toml")
    chained = SCALED.replace('rules = [{ metric = "peeled_fraction"',
                             'scaled_by = "efficiency"\nrules = [{ metric = "peeled_fraction"')
    with pytest.raises(CurriculumError, match="scaled itself"):
        parse_exercise(chained, "scaled.toml")
