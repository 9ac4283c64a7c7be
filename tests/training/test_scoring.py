"""The 0-100 score: its arithmetic worked out by hand, and every penalty of every exercise of the curriculum moving the
score by exactly its documented points (and no more than its cap)."""

from __future__ import annotations

import numpy as np
import pytest

from training.curriculum import load_curriculum, parse_exercise
from training.metrics import PoseTrack, SessionData
from training.scoring import score_session

TINY = """
name = "tiny"
mode = "vitrectomy"
duration_s = 10.0
end_when_targets_reached = true
[[targets]]
polar_deg = 0.0
[[scoring.categories]]
name = "target achievement"
weight = 3.0
rules = [{ metric = "targets_reached_share", full = 1.0, zero = 0.0 }]
[[scoring.categories]]
name = "efficiency"
weight = 1.0
rules = [{ metric = "task_time_s", full = 2.0, zero = 6.0 }, { metric = "path_length_mm", full = 10.0, zero = 30.0 }]
[[scoring.penalties]]
complication = "retinal break"
metric = "retinal_breaks"
points = 30.0
max_points = 45.0
"""


def _events(items):
    from ocusim.events import EventLog

    log = EventLog()
    for t, kind, data in sorted(items, key=lambda e: e[0]):
        log.add(t, kind, **data)
    return log.events


def _break(t):
    return (t, "retinal_break", {"region": "base", "position_mm": [0, 11, -3], "size_mm": 0.3, "traction_mn": 2.2})


def test_the_arithmetic_by_hand():
    ex = parse_exercise(TINY, "tiny.toml")
    t = np.linspace(0, 4.0, 41)
    tool = np.column_stack([np.linspace(0, 20.0, 41), np.zeros(41), np.full(41, -11.0)])  # 20 mm
    base = [(0.0, "exercise_start", {"exercise": "tiny", "targets": 1}),
            (1.0, "target_reached", {"target": 0, "distance_mm": 0.1}),
            (4.0, "exercise_end", {"exercise": "tiny", "peeled_fraction": 0.0, "targets_reached": 1})]
    poses = PoseTrack(t, tool, tool)
    r = score_session(ex, SessionData(_events(base), poses))
    # target achievement: 75 points, all; efficiency: 25 points, two rules of 12.5: time 4 s on 2..6 -> half,
    # path 20 mm on 10..30 -> half
    assert r.categories["target achievement"]["points"] == pytest.approx(75.0)
    assert r.categories["efficiency"]["points"] == pytest.approx(12.5)
    assert r.score == pytest.approx(87.5) and r.passed
    lost = dict(r.lost_points())
    assert lost == {"efficiency: task_time_s = 4 s": pytest.approx(6.25),
                    "efficiency: path_length_mm = 20 mm": pytest.approx(6.25)}
    one = score_session(ex, SessionData(_events(base + [_break(2.0)]), poses))
    assert one.score == pytest.approx(57.5) and not one.passed
    assert one.penalties == [{"complication": "retinal break", "metric": "retinal_breaks", "count": 1.0,
                              "points": 30.0, "source": ""}]
    two = score_session(ex, SessionData(_events(base + [_break(2.0), _break(2.5)]), poses))
    assert two.score == pytest.approx(87.5 - 45.0)  # capped at max_points
    three = score_session(ex, SessionData(_events(base + [_break(2.0 + 0.1 * i) for i in range(3)]), poses))
    assert three.score == pytest.approx(42.5)
    # the /scores message carries it all
    msg = one.to_json()
    assert set(msg) == {"exercise", "score", "categories", "penalties", "metrics", "passed"}


def _shot(n, pos, zone="target", grade="light", rise_k=25.0):
    return (1.0 + 0.01 * n, "laser_shot", {
        "shot": n, "pattern": None, "view": "central", "position_mm": pos, "power_mw": 200.0, "duration_ms": 100.0,
        "spot_um": 200.0, "focus_mm": 0.0, "beam_um": 200.0, "peak_rise_k": rise_k, "grade": grade,
        "diameter_um": 200.0 if grade != "none" else 0.0, "zone": zone, "reason": None})


def _ring_points(ring, eye_center_mm, width_mm: float = 0.2) -> list[list[float]]:
    """Burns round a barrage ring (``training.metrics.Ring``), three quarters of a width apart edge to edge."""
    import math

    c = np.asarray(eye_center_mm, float)
    q = np.asarray(ring.center_mm, float) - c
    radius = float(np.linalg.norm(q))
    n = q / radius
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    g = ring.ring_radius_mm / radius
    k = int(2 * math.pi * radius * math.sin(g) / (1.75 * width_mm))
    return [(c + radius * (math.cos(g) * n + math.sin(g) * (math.cos(f) * a + math.sin(f) * b))).tolist()
            for f in np.linspace(0.0, 2 * math.pi, k, endpoint=False)]


def _good_session(ex) -> SessionData:
    """A session that earns most of the exercise's points: every target, short times and paths, the gel removed,
    the membrane peeled, burns of the wanted grade well spaced in the target zone."""
    rules = {r.metric: r for c in ex.categories for r in c.rules}
    end = rules["task_time_s"].full if "task_time_s" in rules else 1.0
    items = [(0.0, "exercise_start", {"exercise": ex.name, "targets": len(ex.targets)})]
    items += [(0.01 * (k + 1), "target_reached", {"target": k, "distance_mm": 0.1}) for k in range(len(ex.targets))]
    items += [(0.2, "grasp", {"trocar": "tool", "nodes": 4}), (0.3, "release", {"trocar": "tool", "held_s": 0.1}),
              (0.4, "grasp", {"trocar": "tool", "nodes": 4})]
    items += [(0.5, "cut", {"elements": 100, "volume_mm3": 50.0, "total_volume_mm3": 50.0})]
    if ex.laser_exercise:  # a laser exercise (the slit lamp's, or the endolaser's in the vitrectomy mode)
        k = 0
        for i in range(12):
            for j in range(12):
                k += 1
                items.append(_shot(k, [0.35 * i, 0.35 * j, -12.0]))
        for ring in ex.context.rings:  # and a barrage walls its break all the way round
            for p in _ring_points(ring, ex.context.eye_center_mm):
                k += 1
                items.append(_shot(k, p))
    items.append((end, "exercise_end", {"exercise": ex.name, "peeled_fraction": 0.5,
                                        "targets_reached": len(ex.targets)}))
    t = np.linspace(0, end, 20)
    tool = np.column_stack([np.linspace(0, 1.0, 20), np.zeros(20), np.full(20, -11.0)])
    return SessionData(_events(items), PoseTrack(t, tool, tool))


# one unit of each penalty's metric, touching nothing a category scores
UNIT = {
    "retinal_breaks": lambda t: [_break(t)],
    "retinal_contacts": lambda t: [(t, "retina_contact_start", {"trocar": "light", "force_n": 0.0}),
                                   (t, "retina_contact_end", {"trocar": "light", "peak_force_n": 0.0,
                                                              "duration_s": 0.0})],
    "fovea_hits": lambda t: [_shot(900 + int(t * 10), [0.0, 0.0, -12.0 + 6.0], "fovea")],
    "disc_hits": lambda t: [_shot(900 + int(t * 10), [3.0, 0.0, -20.0], "disc")],
    "vessel_hits": lambda t: [_shot(900 + int(t * 10), [-3.0, 0.0, -20.0], "vessel")],
    # a shot past the RPE's vaporisation (143 K over body temperature); graded none here so that it moves nothing
    # but its penalty (a visible one would change the burns' shares and spacing too)
    "rupture_shots": lambda t: [_shot(900 + int(t * 10), [-3.0, 0.0, -20.0], "other", "none", rise_k=400.0)],
}


@pytest.mark.parametrize("name", sorted(load_curriculum()))
def test_each_penalty_moves_the_score_by_its_points(name):
    """One unit costs the penalty's points; the first count whose points pass the cap costs the cap. Where the cap is
    below the session's score that shows in the score itself (the floor at 0 would hide it otherwise); where it is not
    (the fovea's 100 points), the score is 0 and the penalty's recorded points are the cap, not points x count."""
    import math

    from ocusim.events import EventLog

    ex = load_curriculum()[name]
    base = _good_session(ex)
    before = score_session(ex, base)
    assert not before.penalties
    assert ex.penalties, name  # every exercise of the curriculum has a penalty to check
    for p in ex.penalties:
        assert 0 < p.points < before.score, (p.metric, p.points, before.score)  # one unit shows in full
        k_cap = math.floor(p.max_points / p.points) + 1  # the first count past the cap
        assert p.points * k_cap > p.max_points
        for k in (1, k_cap, k_cap + 2):
            extra = [e for i in range(k) for e in UNIT[p.metric](0.05 + 0.001 * i)]
            log = EventLog()
            for te, kind, data in extra:
                log.add(te, kind, **data)
            session = SessionData(base.events[:-1] + log.events + base.events[-1:], base.poses)
            after = score_session(ex, session)
            cost = p.points if k == 1 else p.max_points
            assert after.score == pytest.approx(max(0.0, before.score - cost), abs=1e-9), (p.metric, k)
            assert after.penalties[0]["points"] == pytest.approx(cost) and after.penalties[0]["count"] == k
            assert after.categories == before.categories, p.metric
            if k == 1:
                assert after.score == pytest.approx(before.score - p.points, abs=1e-9) and after.score > 0
            elif p.max_points < before.score:  # the cap shows in the score, unmasked by the floor
                assert after.score > 0 and after.score != pytest.approx(max(0.0, before.score - p.points * k))
            else:  # the cap is the whole score: the floor holds it at 0, and the recorded points are the cap
                assert after.score == 0.0 and after.penalties[0]["points"] < p.points * k


@pytest.mark.parametrize("name", sorted(n for n, e in load_curriculum().items() if e.laser_exercise))
def test_a_laser_exercise_without_burns_earns_nothing(name):
    # A barrage with no burns has done none of the task: no category may credit it, though its spacing error, intense
    # share and treatment time all read 0 ("perfect") with nothing to measure. Shots that burned nothing (grade none)
    # and a burn in a forbidden zone (scored by its penalty) are no treatment either.
    ex = load_curriculum()[name]
    start = (0.0, "exercise_start", {"exercise": ex.name, "targets": len(ex.targets)})
    # at the exercise's end (its duration_s): one stopped early is scored apart (test_incomplete.py)
    end = (ex.duration_s, "exercise_end", {"exercise": ex.name, "peeled_fraction": 0.0, "targets_reached": 0})
    fovea = _shot(2, [0.0, 0.0, -6.0], "fovea")
    for shots in ([], [_shot(1, [0.0, 0.0, -12.0], grade="none")], [fovea]):
        r = score_session(ex, SessionData(_events([start, *shots, end])))
        assert all(c["points"] == 0.0 for c in r.categories.values()), (shots, r.categories)
        assert r.score == 0.0 and not r.passed
        voided = [rule for c in r.categories.values() for rule in c["rules"] if "void" in rule]
        # the spacing needs two burns (spaced_burns), the rest one
        assert voided and all(rule["void"] == ("no spaced_burns" if rule["metric"] == "spacing_error_widths"
                                               else "no laser_burns") for rule in voided)
        assert any("(no laser_burns)" in what for what, _ in r.lost_points())
    # one visible burn on target is a treatment again: its quality is scored from its values, but one burn has no
    # spacing to judge (void), and a category scaled by the target's achievement (efficiency) earns as far as one
    # burn achieved it
    one = score_session(ex, SessionData(_events([start, _shot(1, [0.0, 0.0, -12.0]), end])))
    assert one.categories["tissue treatment"]["points"] > 0
    for c in ex.categories:
        got = one.categories[c.name]
        if c.scaled_by is None:
            continue
        by = one.categories[c.scaled_by]
        assert got["scale"] == pytest.approx(by["points"] / by["max_points"])
        assert got["points"] <= got["max_points"] * got["scale"] + 1e-12
    # every laser exercise's efficiency counts as far as its target was achieved (the retinopexy's too: its ring)
    assert {c.name: c.scaled_by for c in ex.categories}["efficiency"] == "target achievement"
    voided = [rule for c in one.categories.values() for rule in c["rules"] if "void" in rule]
    assert [rule["metric"] for rule in voided] == ["spacing_error_widths"]
    assert voided[0]["void"] == "no spaced_burns" and voided[0]["points"] == 0.0


@pytest.mark.parametrize("name", sorted(n for n, e in load_curriculum().items()
                                        if e.mode == "vitrectomy" and not e.laser_exercise))
def test_a_vitrectomy_exercise_without_progress_earns_nothing(name):
    # A trainee who reached no target, grasped, peeled and cut nothing did none of the task: their short path, quick
    # time and untouched retina are no efficiency or care to credit (navigation scored 50 for it: time 10 of 10, the
    # tracking noise's 0.7 mm of path 10 of 10, tissue treatment 30 of 30), as a barrage without burns scores 0.
    ex = load_curriculum()[name]
    start = (0.0, "exercise_start", {"exercise": ex.name, "targets": len(ex.targets)})
    end = (ex.duration_s, "exercise_end", {"exercise": ex.name, "peeled_fraction": 0.0, "targets_reached": 0})
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, ex.duration_s, 200)
    still = np.array([0.0, 0.0, -6.0]) + rng.normal(0.0, 0.002, (200, 3))  # held at the eye's centre, tracked
    idle = score_session(ex, SessionData(_events([start, end]), PoseTrack(t, still, still)))
    assert idle.score == 0.0 and not idle.passed, idle.categories
    for c in ex.categories:
        if c.name == "target achievement":
            continue
        assert all(rule["void"] == "no target achievement" for rule in idle.categories[c.name]["rules"]), c.name
    assert any("(no target achievement)" in what for what, _ in idle.lost_points())
    # progress (a target reached) earns them back, scored on their values
    reached = (1.0, "target_reached", {"target": 0, "distance_mm": 0.1})
    one = score_session(ex, SessionData(_events([start, reached, end]), PoseTrack(t, still, still)))
    assert one.categories["target achievement"]["points"] > 0
    assert not any("void" in rule for c in one.categories.values() for rule in c["rules"])
    assert one.score > one.categories["target achievement"]["points"]
