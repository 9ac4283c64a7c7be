"""Discrimination: scripted expert and novice cohorts through the real loop (the vitrectomy mode on the virtual rig:
cameras, tracking, instruments, membrane, vitreous) score apart, per exercise; the score written at the run's end
equals the re-score of its session file; a penalty added to a real run's session costs exactly its points."""

from __future__ import annotations

import math
import os
from dataclasses import replace

import pytest

from training.cohorts import EXPERT, LASER_EXERCISES, NOVICE, SCRIPTS, CohortResult, run_cohort, separation


def _check_run(path, exercise_name):
    """The run's own /scores message equals the session file re-scored, and the file holds what the stage saw."""
    from training.curriculum import find_exercise
    from training.scoring import score_session
    from training.session_data import read_session

    f = read_session(path)
    assert f.exercise == exercise_name
    # what the score reads is whole (seen once: a camera spots message read as going back, a writer/reader matter of
    # the LED stream, which the score does not read)
    assert not {"/events", "/exercise/poses", "/scores"} & set(f.skipped), f.skipped
    [written] = f.scores
    ex = find_exercise(exercise_name)
    again = score_session(ex, f.data).to_json()
    assert {k: v for k, v in written.items() if k != "t"} == again
    kinds = [e.kind for e in f.data.events]
    assert kinds[0] == "run_start" and "exercise_start" in kinds and "exercise_end" in kinds
    assert len(f.data.poses.t) >= 20  # one a camera exposure
    return ex, f


def _penalties_move_by_their_points(ex, f, before: float):
    from ocusim.events import Event
    from training.metrics import SessionData
    from training.scoring import score_session

    def shot(zone, rise_k=30.0, grade="moderate"):
        return [Event(0.5, "laser_shot", {"shot": 999, "pattern": None, "view": "central", "position_mm": [0, 0, -12],
                                          "power_mw": 300.0, "duration_ms": 150.0, "spot_um": 200.0, "focus_mm": 0.0,
                                          "beam_um": 200.0, "peak_rise_k": rise_k, "grade": grade,
                                          "diameter_um": 300.0 if grade != "none" else 0.0, "zone": zone,
                                          "reason": None})]

    units = {"fovea_hits": shot("fovea"), "disc_hits": shot("disc"), "vessel_hits": shot("vessel"),
             # past the RPE's vaporisation; graded none so that only its penalty moves the score
             "rupture_shots": shot("other", 400.0, "none"),
             "retinal_breaks": [Event(0.5, "retinal_break", {"region": "base", "position_mm": [0.0, 11.0, -3.0],
                                                             "size_mm": 0.3, "traction_mn": 2.2})],
             "retinal_contacts": [Event(0.5, "retina_contact_start", {"trocar": "light", "force_n": 0.0}),
                                  Event(0.5, "retina_contact_end", {"trocar": "light", "peak_force_n": 0.0,
                                                                    "duration_s": 0.0})]}
    for p in ex.penalties:
        after = score_session(ex, SessionData(f.data.events[:1] + units[p.metric] + f.data.events[1:], f.data.poses))
        assert after.score == pytest.approx(max(0.0, before - p.points), abs=1e-9), p.metric


# Three runs a cohort in the default run (the suite's time on 2 cores); the README's separation figures are of five
# (OCUSIM_COHORT_RUNS=5): a cohort's run i is seeded by i alone, so the default's runs are the first three of those.
RUNS = int(os.environ.get("OCUSIM_COHORT_RUNS", "3"))
QUICK = ("navigation", "core_vitrectomy", "slit_lamp_barrage")


def _each(names):
    """One parameter an exercise, its tests one xdist group: the worker that simulates its cohorts runs both tests."""
    return [pytest.param(n, marks=pytest.mark.xdist_group(f"cohort-{n}")) for n in names]


def _first(result: CohortResult, n: int) -> CohortResult:
    """The first ``n`` runs of a cohort (run ``i`` is seeded by ``i`` alone: the same as a cohort of ``n``)."""
    return replace(result, scores=result.scores[:n], metrics=result.metrics[:n], paths=result.paths[:n],
                   wall_s=result.wall_s[:n], simulated_s=result.simulated_s[:n])


@pytest.fixture(scope="module")
def cohorts(request, tmp_path_factory):
    """``cohorts(exercise, EXPERT)``: the cohort's runs at the cohorts' default rates, seed 2, simulated once for the
    module: as many as the slow test takes where it is selected (the quick test reads the first two), else two."""
    slow = any(item.get_closest_marker("slow") for item in request.session.items)
    runs = max(2, RUNS) if slow else 2
    done: dict[tuple[str, str], CohortResult] = {}

    def get(exercise: str, cohort) -> CohortResult:
        key = (exercise, cohort.name)
        if key not in done:
            done[key] = run_cohort(exercise, cohort, runs, tmp_path_factory.mktemp(exercise), seed=2)
        return done[key]

    return get


@pytest.mark.parametrize("exercise", _each(QUICK))
def test_experts_and_novices_score_apart(exercise, cohorts):
    """Two runs a cohort (the slow test runs three or more of the same cohorts, the first two these): every expert above
    every novice, by more than 10 points on average; every run's score its session re-scored."""
    expert, novice = _first(cohorts(exercise, EXPERT), 2), _first(cohorts(exercise, NOVICE), 2)
    sep = separation(expert.scores, novice.scores)
    assert sep.disjoint, (expert.scores, novice.scores)
    assert sep.expert_mean - sep.novice_mean > 10.0
    for path in expert.paths + novice.paths:
        _check_run(path, exercise)
    ex, f = _check_run(expert.paths[0], exercise)
    _penalties_move_by_their_points(ex, f, expert.scores[0])
    # what costs a novice points is shown: at least the efficiency category lost some
    from training.session_data import read_session

    [msg] = read_session(novice.paths[0]).scores
    assert msg["categories"]["efficiency"]["points"] < msg["categories"]["efficiency"]["max_points"]
    if exercise in LASER_EXERCISES:
        # against the photocoagulation mode's own score (laser_exercise_end), computed apart: the burns, and the
        # spacing error where no burn fell in a forbidden zone (ours leaves those to their penalties)
        compared = 0
        for path in expert.paths + novice.paths:
            f = read_session(path)
            [end] = [e.data for e in f.data.events if e.kind == "laser_exercise_end"]
            [msg] = f.scores
            assert msg["metrics"]["laser_burns"] + sum(end["forbidden"].values()) == end["burns"]
            if not sum(end["forbidden"].values()):
                assert msg["metrics"]["spacing_error_widths"] == pytest.approx(end["spacing_error_widths"], abs=1e-3)
                compared += 1
        assert compared >= 2
        # the experts' treatment passes the exercise's mark (their runs end after their last burn, before the
        # exercise's duration: incomplete, so "passed" itself stays false; the score is what is checked)
        assert min(expert.scores) >= ex.pass_score, expert.scores


@pytest.mark.slow
@pytest.mark.parametrize("exercise", _each((*SCRIPTS, *LASER_EXERCISES)))
def test_separation_per_exercise(exercise, cohorts):
    """Three runs a cohort (``OCUSIM_COHORT_RUNS=N`` for more; the README's figures: 5) for every exercise the
    cohorts script, at the cohorts' default rates: every expert above every novice, Cohen's d above 2; the effect
    size and the overlap, printed."""
    from training.curriculum import available, load_curriculum

    if not available(load_curriculum()[exercise]):
        pytest.skip(f"{exercise}: not available in this curriculum")
    e, n = cohorts(exercise, EXPERT), cohorts(exercise, NOVICE)
    assert len(e.scores) == len(n.scores) == max(2, RUNS)
    sep = separation(e.scores, n.scores)
    print(f"{exercise}: expert {sep.expert_mean:.1f} ± {sep.expert_sd:.1f}, novice {sep.novice_mean:.1f} ± "
          f"{sep.novice_sd:.1f}, Cohen's d {sep.cohens_d:.2f}, novices at or above the lowest expert "
          f"{100 * sep.novice_above_min_expert:.0f} %, experts at or below the highest novice "
          f"{100 * sep.expert_below_max_novice:.0f} % ({sum(e.wall_s) + sum(n.wall_s):.0f} s of runs)")
    ex, f = _check_run(e.paths[0], exercise)
    _penalties_move_by_their_points(ex, f, e.scores[0])
    assert sep.disjoint and (math.isinf(sep.cohens_d) or sep.cohens_d > 2.0), (e.scores, n.scores)


def test_separation_statistics():
    s = separation([90.0, 92.0, 94.0], [60.0, 70.0, 80.0])
    # pooled SD: sqrt((2*4 + 2*100) / 4) = sqrt(52)
    assert s.cohens_d == pytest.approx((92.0 - 70.0) / math.sqrt(52.0))
    assert s.disjoint and s.novice_above_min_expert == 0.0 and s.expert_below_max_novice == 0.0
    o = separation([70.0, 90.0], [60.0, 75.0])
    assert o.novice_above_min_expert == 0.5 and o.expert_below_max_novice == 0.5 and not o.disjoint
    with pytest.raises(ValueError, match="at least two runs a cohort"):
        separation([1.0], [2.0, 3.0])
