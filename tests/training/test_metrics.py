"""Each metric on scripted sessions with answers known by construction (geometry worked out by hand), read back from
the session file as well as from memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from training.metrics import IDLE_MOVE_MM, METRICS, MetricContext, PoseTrack, SessionData, compute_metrics
from training.session_data import read_session


def _events(items):
    from ocusim.events import EventLog

    log = EventLog()
    for t, kind, data in items:
        log.add(t, kind, **data)
    return log.events


def _square(t_end=4.0, side=2.0, hz=100):
    """The tool tip around a square of ``side`` mm at constant speed: path 4 * side."""
    t = np.arange(0, int(t_end * hz) + 1) / hz
    u = (t / t_end) * 4.0
    corners = np.array([[0, 0], [side, 0], [side, side], [0, side], [0, 0]], float)
    k = np.minimum(u.astype(int), 3)
    f = (u - k)[:, None]
    xy = corners[k] * (1 - f) + corners[k + 1] * f
    tool = np.column_stack([xy, np.full(len(t), -11.0)])
    return t, tool


def test_every_metric_is_documented_with_a_unit():
    for name, m in METRICS.items():
        assert m.unit and m.doc and m.name == name, name


def test_path_length_is_the_perimeter_and_gaps_do_not_travel():
    t, tool = _square()
    s = SessionData([], PoseTrack(t, tool, np.full_like(tool, np.nan)))
    m = compute_metrics(s)
    assert m["path_length_mm"] == pytest.approx(8.0, abs=1e-9)
    assert m["light_path_length_mm"] == 0.0
    # the tip lost for the second side: that side's travel is not counted (nor the jump back)
    lost = tool.copy()
    lost[(t > 1.0) & (t < 2.0)] = np.nan
    m = compute_metrics(SessionData([], PoseTrack(t, lost, lost)))
    assert m["path_length_mm"] == pytest.approx(6.0, abs=0.03)


def test_task_time_and_idle_time():
    # still for 1 s (tremor-sized jitter), then 2 mm/s for 2 s, then still for 1 s
    rng = np.random.default_rng(1)
    t = np.arange(0, 401) / 100
    x = np.clip(t - 1.0, 0, 2.0) * 2.0
    tool = np.column_stack([x, np.zeros_like(t), np.full_like(t, -11.0)]) + rng.normal(0, 0.01, (len(t), 3))
    ev = _events([(0.0, "exercise_start", {"exercise": "x", "targets": 0}),
                  (4.0, "exercise_end", {"exercise": "x", "peeled_fraction": 0.0, "targets_reached": 0})])
    m = compute_metrics(SessionData(ev, PoseTrack(t, tool, tool)))
    assert m["task_time_s"] == pytest.approx(4.0)
    # windows of 0.25 s, each compared with the one before: the first has none; the next 3 of the first second are
    # still; while moving, a window's centre moves 2 mm/s * 0.25 s = 0.5 mm > IDLE_MOVE_MM; the first window after
    # the stop (3.0-3.25 s) is 0.25 mm from the last moving one's centre (also > IDLE_MOVE_MM); the last 3 are still
    assert 2.0 * 0.25 > IDLE_MOVE_MM and 0.25 > IDLE_MOVE_MM
    assert m["idle_time_s"] == pytest.approx(0.75 + 0.75, abs=1e-9)


def test_contacts_force_time_and_injured_area():
    r = 0.32
    t = np.arange(0, 301) / 100
    x = np.where(t < 1.0, 0.0, np.where(t < 2.0, (t - 1.0) * 1.5, 1.5))  # 1.5 mm while in contact (1 s to 2 s)
    tool = np.column_stack([x, np.zeros_like(t), np.full_like(t, -11.7)])
    ev = _events([
        (0.5, "retina_contact_start", {"trocar": "light", "force_n": 0.002}),
        (0.7, "retina_contact_end", {"trocar": "light", "peak_force_n": 0.004, "duration_s": 0.2}),
        (1.0, "retina_contact_start", {"trocar": "tool", "force_n": 0.003}),
        (2.0, "retina_contact_end", {"trocar": "tool", "peak_force_n": 0.009, "duration_s": 1.0}),
        (2.5, "retina_contact_start", {"trocar": "tool", "force_n": 0.001}),  # still open at the end (3 s)
        (3.0, "run_end", {"stopped_by": None, "simulated_s": 3.0}),
    ])
    m = compute_metrics(SessionData(ev, PoseTrack(t, tool, tool)), MetricContext(tip_radius_mm=r))
    assert m["retinal_contacts"] == 3
    assert m["retinal_contact_time_s"] == pytest.approx(0.2 + 1.0 + 0.5)
    assert m["max_contact_force_n"] == pytest.approx(0.009)
    # the tool's two contacts: a disc each, and the 1.5 mm slide times the tip's diameter; the light's not at all
    assert m["injured_retina_area_mm2"] == pytest.approx(2 * math.pi * r * r + 1.5 * 2 * r, rel=1e-9)


def test_tissue_events():
    ev = _events([
        (0.0, "exercise_start", {"exercise": "x", "targets": 4}),
        (0.5, "target_reached", {"target": 2, "distance_mm": 0.1}),
        (0.6, "target_reached", {"target": 0, "distance_mm": 0.2}),
        (0.7, "target_reached", {"target": 2, "distance_mm": 0.1}),  # the same target again: counted once
        (1.0, "grasp", {"trocar": "tool", "nodes": 5}),
        (1.1, "tear", {"springs": 3, "length_mm": 0.3, "total_springs": 3}),
        (1.2, "tear", {"springs": 2, "length_mm": 0.25, "total_springs": 5}),
        (1.3, "peel_progress", {"peeled_fraction": 0.02}),
        (1.4, "cut", {"elements": 3, "volume_mm3": 1.5, "total_volume_mm3": 1.5}),
        (1.5, "cut", {"elements": 5, "volume_mm3": 2.5, "total_volume_mm3": 4.0}),
        (1.6, "traction", {"region": "base", "force_mn": 1.0}),
        (1.7, "cut_attached_gel", {"region": "base", "elements": 2}),
        (1.8, "retinal_break", {"region": "base", "position_mm": [0, 11, -3], "size_mm": 0.4, "traction_mn": 2.5}),
        (1.9, "retinal_break", {"region": "base", "position_mm": [0, -11, -3], "size_mm": 0.6, "traction_mn": 2.1}),
        (2.0, "tracking_recovered", {"what": "tool_tip", "lost_s": 0.3}),
    ])
    m = compute_metrics(SessionData(ev))
    assert m["targets_reached_share"] == 0.5
    assert (m["grasps"], m["tears"], m["tear_length_mm"]) == (1, 2, pytest.approx(0.55))
    assert m["peeled_fraction"] == 0.02
    assert m["vitreous_removed_mm3"] == 4.0
    assert (m["traction_events"], m["attached_gel_cuts"]) == (1, 1)
    assert (m["retinal_breaks"], m["retinal_break_size_mm"]) == (2, pytest.approx(1.0))
    assert m["tracking_lost_s"] == pytest.approx(0.3)
    # exercise_end's share wins over the last progress
    ev2 = ev + _events([(3.0, "exercise_end", {"exercise": "x", "peeled_fraction": 0.04, "targets_reached": 2})])
    assert compute_metrics(SessionData(ev2))["peeled_fraction"] == 0.04


def _shot(n, pos, grade="moderate", zone="target", diameter_um=200.0):
    return {"shot": n, "pattern": None, "view": "central", "position_mm": pos, "power_mw": 200.0,
            "duration_ms": 100.0, "spot_um": 200.0, "focus_mm": 0.0, "beam_um": 200.0, "peak_rise_k": 25.0,
            "grade": grade, "diameter_um": diameter_um if grade != "none" else 0.0, "zone": zone, "reason": None}


def test_laser_metrics_on_a_grid():
    # burns 200 um across on a square grid: centres 0.3 mm apart -> edge gap 0.1 mm = 0.5 widths (in range: no error)
    pts = [[0.3 * i, 0.3 * j, -12.0] for i in range(4) for j in range(4)]
    items = [(0.1 * k, "laser_shot", _shot(k + 1, p, "light" if k % 4 else "intense")) for k, p in enumerate(pts)]
    items.append((2.0, "laser_shot", _shot(17, None, "none", None) | {"reason": "iris"}))
    items.append((2.1, "laser_shot", _shot(18, [0.0, 0.0, -12.0 + 3.0], "moderate", "fovea")))
    items.append((2.2, "laser_shot", _shot(19, [5.0, 5.0, -9.0], "light", "vessel")))
    items.append((2.3, "laser_shot", _shot(20, [-5.0, 5.0, -9.0], "light", "other")))
    m = compute_metrics(SessionData(_events(items)), MetricContext(wanted_grades=("light", "moderate")))
    assert m["laser_shots"] == 20
    assert m["laser_burns"] == 17  # the iris shot burned nothing; the fovea and vessel burns are not treatment
    assert (m["fovea_hits"], m["vessel_hits"], m["disc_hits"], m["forbidden_zone_hits"]) == (1, 1, 0, 2)
    assert m["intense_burn_share"] == pytest.approx(4 / 17)
    assert m["grade_on_target_share"] == pytest.approx(13 / 17)
    assert m["target_zone_share"] == pytest.approx(16 / 17)
    # the grid's burns: no error; the lone 'other' burn: nearest is the grid's (0, 0.9) corner... by hand:
    lone = np.array([-5.0, 5.0, -9.0])
    grid = np.array(pts)
    d = np.linalg.norm(grid - lone, axis=1).min()
    gap = (d - 0.2) / 0.2
    assert m["spacing_error_widths"] == pytest.approx((gap - 1.0) / 17)


def test_spacing_too_close_and_too_far():
    def err(step_mm):
        items = [(0.1 * k, "laser_shot", _shot(k + 1, [step_mm * k, 0.0, -12.0])) for k in range(5)]
        return compute_metrics(SessionData(_events(items)), MetricContext())["spacing_error_widths"]

    assert err(0.3) == pytest.approx(0.0)  # gap 0.5 widths
    assert err(0.4) == pytest.approx(0.0)  # gap 1.0 widths
    assert err(0.2) == pytest.approx(0.5)  # touching: gap 0, half a width short
    assert err(0.8) == pytest.approx(2.0)  # gap 3 widths: 2 too far


def test_metrics_from_the_session_file_equal_those_in_memory(tmp_path, write_session):
    t, tool = _square()
    items = [(0.0, "exercise_start", {"exercise": "navigation", "targets": 2}),
             (1.0, "retina_contact_start", {"trocar": "tool", "force_n": 0.003}),
             (1.5, "target_reached", {"target": 1, "distance_mm": 0.2}),
             (2.0, "retina_contact_end", {"trocar": "tool", "peak_force_n": 0.006, "duration_s": 1.0}),
             (4.0, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0, "targets_reached": 1})]
    path = write_session(tmp_path / "s.mcap", items, t, tool)
    f = read_session(path)
    assert f.exercise == "navigation" and f.skipped == {}
    assert len(f.data.poses.t) == len(t)
    mem = compute_metrics(SessionData(_events(items), PoseTrack(t, tool, np.full_like(tool, np.nan))))
    assert compute_metrics(f.data) == mem
    assert mem["injured_retina_area_mm2"] == pytest.approx(math.pi * 0.32**2 + 2 * 0.32 * 2.0, rel=1e-6)


def test_metrics_of_a_demo_recording_match_its_summary(tmp_path, capsys):
    """The demo's own session file (no exercise): contacts, grasps and tears counted as the demo's ``--json`` summary
    (written by the run, not read back from the file) counted them, and the task time its simulated time."""
    import json
    from collections import Counter

    from ocusim.cli import main

    out = tmp_path / "demo"
    capsys.readouterr()
    assert main(["demo", "--duration", "3", "--no-render", "--images-every", "0", "--out", str(out), "--quiet",
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    counts = summary["events"]
    assert summary["simulated_s"] == pytest.approx(3.0) and summary["stream"] == str(out / "stream.mcap")
    f = read_session(out / "stream.mcap")
    assert Counter(e.kind for e in f.data.events) == counts  # the file holds the events the run reported
    m = compute_metrics(f.data)
    assert m["retinal_contacts"] == counts.get("retina_contact_start", 0) >= 1
    assert m["grasps"] == counts.get("grasp", 0) >= 1
    assert m["tears"] == counts.get("tear", 0) >= 1
    assert m["retinal_breaks"] == counts.get("retinal_break", 0)
    assert m["task_time_s"] == pytest.approx(summary["simulated_s"])


def test_malformed_events_are_skipped_not_scored(tmp_path):
    """An event whose data does not fit its kind's schema (a hand-edited file) is skipped and counted, never read by
    a metric."""
    from mechanical.rig import default_rig
    from ocusim.recording import EVENTS_TOPIC, open_recording

    path = tmp_path / "bad.mcap"
    w = open_recording(path, default_rig(), {"command": "test"})
    w.message(EVENTS_TOPIC, 0.0, {"t": 0.0, "kind": "exercise_start", "data": {"exercise": "x", "targets": 2}})
    w.message(EVENTS_TOPIC, 0.5, {"t": 0.5, "kind": "retina_contact_start", "data": {"trocar": "tool"}})
    w.message(EVENTS_TOPIC, 0.6, {"t": 0.6, "kind": "retinal_break", "data": {
        "region": "base", "position_mm": [0, 1], "size_mm": 0.2, "traction_mn": 1.0}})
    w.message(EVENTS_TOPIC, 0.7, {"t": 0.7, "kind": "tear", "data": {"springs": 1, "length_mm": "long",
                                                                     "total_springs": 1}})
    w.message(EVENTS_TOPIC, 0.8, {"t": 0.8, "kind": "grasp", "data": {"trocar": "tool", "nodes": 3, "extra": 1}})
    w.message(EVENTS_TOPIC, 0.9, {"t": 0.9, "kind": "grasp", "data": {"trocar": "tool", "nodes": 3}})
    w.close()
    f = read_session(path)
    assert f.skipped == {"/events": 4}
    m = compute_metrics(f.data)
    assert (m["retinal_contacts"], m["retinal_breaks"], m["tears"], m["grasps"]) == (0, 0, 0, 1)
