"""The endolaser retinopexy exercise: available now that the endolaser stage is built, its configuration (the probe,
the stage, its case), the break-surround metric against rings whose covered angle is known, and a scripted run
through the vitrectomy mode scored from the session's own events, the same as the file re-scored."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ocusim.events import Event
from training.curriculum import CURRICULUM_DIR, check_available, find_exercise
from training.metrics import MetricContext, SessionData, break_surround_share, compute_metrics

R = 12.0


def _on_sphere(polar_deg: float, azimuth_deg: float) -> np.ndarray:
    t, p = math.radians(polar_deg), math.radians(azimuth_deg)
    return R * np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), -math.cos(t)])


def _ring(centre: np.ndarray, r_mm: float, angles_deg) -> list[np.ndarray]:
    """Retina points ``r_mm`` along the sphere from ``centre`` at the given angles about it."""
    q = centre / R
    a = np.cross(q, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(q, a)
    g = r_mm / R
    return [R * (math.cos(g) * q + math.sin(g) * (math.cos(math.radians(f)) * a + math.sin(math.radians(f)) * b))
            for f in angles_deg]


def _shot(p: np.ndarray, diameter_um: float, brk: np.ndarray, size_mm: float) -> Event:
    arc = R * math.acos(float(np.clip(p @ brk / (R * R), -1.0, 1.0)))
    return Event(1.0, "endolaser_shot", {"position_mm": p.tolist(), "grade": "moderate", "diameter_um": diameter_um,
                                         "zone": "target", "break_distance_mm": arc - size_mm / 2,
                                         "break_size_mm": size_mm, "break_mm": brk.tolist()})


def test_the_exercise_is_available_with_the_probe_and_its_case():
    ex = find_exercise("endolaser_retinopexy")
    check_available(ex)
    assert ex.mode == "vitrectomy" and ex.instrument == "endolaser" and ex.requires == ("endolaser",)
    case = CURRICULUM_DIR / "laser" / "endolaser_retinopexy.toml"
    assert ex.config["endolaser"] == {"enabled": True, "exercise": str(case.resolve())}
    assert ex.config["controls"]["tool"] == "endolaser"
    from training.exercise_run import start_exercise

    plan = start_exercise("endolaser_retinopexy")
    assert plan.config.endolaser.enabled and plan.config.endolaser.exercise == str(case.resolve())
    assert plan.config.controls.tool == "endolaser"


@pytest.mark.parametrize(("n", "diameter_um", "r_mm", "expected"), [
    # n burns, none overlapping: each spans 2 asin(D / 2r) seen from the break's centre
    (4, 1000.0, 1.0, 4 * 2 * math.asin(0.5) / (2 * math.pi)),  # 4 x 60 degrees: two thirds
    (6, 400.0, 1.2, 6 * 2 * math.asin(0.2 / 1.2) / (2 * math.pi)),
    (12, 600.0, 1.0, 1.0),  # 34.9 degrees each, 30 apart: confluent, all the way round
    (1, 300.0, 0.9, 2 * math.asin(0.15 / 0.9) / (2 * math.pi)),
])
def test_break_surround_share_is_the_angle_the_burns_cover(n, diameter_um, r_mm, expected):
    brk = _on_sphere(30.0, 40.0)
    size = 0.8
    events = [_shot(p, diameter_um, brk, size) for p in _ring(brk, r_mm, np.arange(n) * 360.0 / n + 7.0)]
    got = break_surround_share(SessionData(events), MetricContext())
    # sampled every 2 degrees: each burn's span is off by at most a sample at either edge
    assert got == pytest.approx(expected, abs=n * 2 * 2.0 / 360.0 + 1e-9)


def test_burns_far_from_the_break_or_inside_it_do_not_surround_it():
    brk = _on_sphere(30.0, 40.0)
    far = [_shot(p, 500.0, brk, 0.8) for p in _ring(brk, 3.0, (0.0, 90.0, 180.0, 270.0))]  # 2.6 mm from its edge
    inside = [_shot(p, 500.0, brk, 0.8) for p in _ring(brk, 0.2, (0.0, 180.0))]
    slit_lamp = [Event(1.0, "laser_shot", {**e.data, "zone": "target"}) for e in _ring_events(brk)]
    assert break_surround_share(SessionData(far + inside + slit_lamp), MetricContext()) == 0.0
    m = compute_metrics(SessionData(far + inside), MetricContext(), ["laser_shots", "laser_burns"])
    assert m == {"laser_shots": 6.0, "laser_burns": 6.0}  # the endolaser's shots count as the slit lamp's do


def _ring_events(brk):
    return [_shot(p, 500.0, brk, 0.8) for p in _ring(brk, 1.0, (0.0, 120.0, 240.0))]


def test_a_scripted_retinopexy_scores_from_its_events(tmp_path):
    from mechanical.maneuvers import load_maneuver
    from training import read_session, score_session
    from training.exercise_run import run_exercise, start_exercise

    plan = start_exercise("endolaser_retinopexy")
    maneuver = load_maneuver("retinopexy", R)
    run = run_exercise(plan, maneuver, tmp_path / "s.mcap", camera_hz=100.0, physics_hz=500)
    m = run.result.metrics
    assert m["laser_burns"] == 8 and m["target_zone_share"] == 1.0 and m["fovea_hits"] == 0
    assert m["grade_on_target_share"] == 1.0 and m["intense_burn_share"] == 0.0
    read = read_session(run.path)
    shots = [e.data for e in read.data.events if e.kind == "endolaser_shot"]
    assert len(shots) == 8 and len({tuple(d["break_mm"]) for d in shots}) == 1
    # 8 burns about 0.39 mm wide on a ring of 1 mm: 8 x 2 asin(0.195) of the way round (0.4997), under half. From
    # the recorded positions and diameters: each burn spans 2 asin(D / 2r) seen from the break's centre (r in the
    # plane across the eye's radius there); the union of those arcs, exactly
    ctx = plan.exercise.context
    q = np.asarray(shots[0]["break_mm"], float)
    n = (q - np.asarray(ctx.eye_center_mm, float)) / np.linalg.norm(q - np.asarray(ctx.eye_center_mm, float))
    basis = np.linalg.svd(n[None, :])[2][1:]  # two unit vectors across n
    arcs = []
    for d in shots:
        arc = R * math.acos(float(np.clip(np.dot(d["position_mm"], q) / (np.linalg.norm(d["position_mm"]) * R),
                                          -1.0, 1.0)))
        assert arc - d["break_size_mm"] / 2 == pytest.approx(d["break_distance_mm"], abs=0.02)  # within reach
        x, y = basis @ (np.asarray(d["position_mm"], float) - q)
        half = math.asin(min(1.0, 0.5e-3 * d["diameter_um"] / math.hypot(x, y)))
        arcs.append((math.atan2(y, x) - half, math.atan2(y, x) + half))
    cuts = sorted({a % (2 * math.pi) for arc in arcs for a in arc} | {0.0, 2 * math.pi})
    covered = sum(hi - lo for lo, hi in zip(cuts, cuts[1:], strict=False)
                  if any((0.5 * (lo + hi) - a) % (2 * math.pi) <= b - a for a, b in arcs))
    expected = covered / (2 * math.pi)
    assert 0.45 < expected < 0.55
    # sampled every 2 degrees: an arc's sampled length is off by less than one sample; the arcs are disjoint or merge
    assert m["break_surround_share"] == pytest.approx(expected, abs=len(arcs) * 2.0 / 360.0 + 1e-9)
    # spacing: each burn's nearest burn (scipy's k-d tree) and the edge-to-edge gap over the mean diameter, scored
    # by its distance outside the exercise's wanted range
    from scipy.spatial import cKDTree

    p = np.array([d["position_mm"] for d in shots])
    w = np.array([d["diameter_um"] for d in shots]) * 1e-3
    dist, idx = cKDTree(p).query(p, k=2)
    mean_w = 0.5 * (w + w[idx[:, 1]])
    gaps = (dist[:, 1] - mean_w) / mean_w
    lo, hi = ctx.spacing_widths
    assert (lo, hi) == (0.5, 1.0)
    expected_spacing = float(np.mean(np.clip(lo - gaps, 0, None) + np.clip(gaps - hi, 0, None)))
    assert m["spacing_error_widths"] == pytest.approx(expected_spacing, abs=1e-12)
    assert 0.5 < np.median(gaps) < 1.0  # about 0.8 widths apart
    again = score_session(plan.exercise, read.data)
    assert again.score == pytest.approx(run.result.score, abs=1e-9) and 0 < run.result.score < 100


def test_ocusim_lists_shows_and_runs_the_exercise(user_env, cli):
    import json

    from training import read_session, score_session

    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("user", "add", "sam", "--role", "student", "--password-stdin", stdin="sampass12\n")[0] == 0
    assert cli("login", "sam", "--password-stdin", stdin="sampass12\n")[0] == 0
    code, out, _ = cli("exercise", "list")
    assert code == 0 and "endolaser_retinopexy\tvitrectomy\tavailable" in out
    code, out, _ = cli("exercise", "show", "endolaser_retinopexy")
    assert code == 0 and "break_surround_share" in out
    session = user_env / "endo.mcap"
    code, out, err = cli("run", "--exercise", "endolaser_retinopexy", "--maneuver", "retinopexy", "--duration", "1.2",
                         "--no-render", "--inline-tracking", "--session", session, "--json", "--quiet")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["events"]["endolaser_shot"] == 1 and summary["exercise"]["recorded"] is True
    read = read_session(session)
    shots = [e for e in read.data.events if e.kind == "endolaser_shot"]
    assert len(shots) == 1 and shots[0].data["zone"] == "target" and shots[0].data["grade"] != "none"
    rescored = score_session(find_exercise("endolaser_retinopexy"), read.data)
    assert rescored.score == pytest.approx(summary["exercise"]["score"], abs=1e-9)
    assert rescored.metrics["laser_burns"] == 1.0
