"""The endolaser retinopexy exercise scores whether its break is surrounded, as the slit-lamp barrage does: its
target achievement is ``ring_coverage`` of the ring round the break (the laser exercise file's barrage target, in
``MetricContext.rings``), its efficiency counts only as far as that ring was walled. One burn on the ring, or twelve
burns off the band, fail; a walled ring passes on score. Built from ``endolaser_shot`` events (the stage's fields)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ocusim.events import Event
from training.curriculum import find_exercise
from training.metrics import SessionData
from training.scoring import score_session

R = 12.0  # the default rig's eye: radius 12 mm about the rig's origin
WIDTH_UM = 390.0  # the retinopexy maneuver's light burns (350 mW, 150 ms, 1.5 mm from the retina)


def _on_ring(centre: np.ndarray, arc_mm: float, phi_deg: float) -> list[float]:
    """The retina point ``arc_mm`` of arc from ``centre``, ``phi_deg`` round it."""
    n = centre / np.linalg.norm(centre)
    t1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    g, f = arc_mm / R, math.radians(phi_deg)
    return (R * (math.cos(g) * n + math.sin(g) * (math.cos(f) * t1 + math.sin(f) * t2))).tolist()


def _shot(k: int, t: float, pos: list[float], brk: np.ndarray, size_mm: float, zone: str | None) -> Event:
    arc = R * math.acos(float(np.clip(np.dot(pos, brk) / (R * R), -1.0, 1.0)))
    return Event(t, "endolaser_shot", {
        "shot": k, "tip_mm": pos, "axis": [0.0, 0.0, -1.0], "aim_mm": pos, "distance_mm": 1.5, "position_mm": pos,
        "power_mw": 350.0, "duration_ms": 150.0, "spot_um": 700.0, "beam_um": 600.0, "peak_rise_k": 60.0,
        "grade": "light", "diameter_um": WIDTH_UM, "zone": zone, "break_distance_mm": arc - size_mm / 2,
        "break_size_mm": size_mm, "break_mm": brk.tolist(), "reason": None})


def _score(arc_mm: float, angles_deg, zone: str | None = "target"):
    ex = find_exercise("endolaser_retinopexy")
    [ring] = ex.context.rings  # the case's break, from its laser exercise file
    brk = np.asarray(ring.center_mm, float)
    size = 2 * (ring.ring_radius_mm - ring.band_mm)
    shots = [_shot(k + 1, 2.0 + 2.0 * k, _on_ring(brk, arc_mm, a), brk, size, zone) for k, a in enumerate(angles_deg)]
    events = [Event(0.0, "exercise_start", {"exercise": ex.name, "targets": 0}), *shots,
              Event(ex.duration_s, "exercise_end", {"exercise": ex.name, "peeled_fraction": 0.0,
                                                    "targets_reached": 0})]
    return ex, score_session(ex, SessionData(events))


def test_the_context_holds_the_case_break_ring():
    from ocusim.laser_exercise import load_exercise

    ex = find_exercise("endolaser_retinopexy")
    [target] = load_exercise(ex.laser_exercise, R, np.zeros(3)).targets
    [ring] = ex.context.rings
    assert np.allclose(ring.center_mm, target.center_mm) and ring.ring_radius_mm == target.ring_radius_mm == 1.0
    assert ring.band_mm == target.band_mm == 0.5


def test_one_burn_or_burns_off_the_band_fail_and_a_walled_ring_passes():
    ex, one = _score(1.0, [0.0])
    assert one.score < ex.pass_score / 2, one.score  # well short of the mark: the break is not surrounded
    assert one.metrics["ring_coverage"] < 0.2
    # twelve burns round the break, 2 mm from its centre: outside the band (0.75-1.25 mm), none on target
    ex, off = _score(2.0, np.arange(12) * 30.0, zone=None)
    assert off.score < ex.pass_score / 2, off.score
    assert off.metrics["ring_coverage"] == 0.0
    assert off.categories["efficiency"]["points"] == 0.0  # scaled by a ring walled not at all
    # nine burns 40 degrees apart on the ring (0.75 widths apart): walled all the way round
    ex, walled = _score(1.0, np.arange(9) * 40.0)
    assert walled.metrics["ring_coverage"] == pytest.approx(1.0)
    assert walled.categories["target achievement"]["points"] == walled.categories["target achievement"]["max_points"]
    assert walled.score >= ex.pass_score, walled.score
    assert walled.score > one.score + 20.0 and walled.score > off.score + 20.0
