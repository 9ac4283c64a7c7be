"""``ocusim run --exercise NAME``: the live run with the exercise's stage, its session scored and recorded under the
logged-in user; refused before any run without a login, for an exercise that is not built or not of this mode."""

from __future__ import annotations

import json

import pytest


@pytest.fixture
def student(user_env, cli):
    """Records with an admin and a logged-in student ``sam``."""
    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("user", "add", "sam", "--role", "student", "--password-stdin", stdin="sampass12\n")[0] == 0
    assert cli("login", "sam", "--password-stdin", stdin="sampass12\n")[0] == 0
    return user_env


def test_run_exercise_scores_and_records_the_session_under_the_user(student, cli):
    from training import file_sha256, open_records, read_session, score_session
    from training.curriculum import find_exercise

    session = student / "nav.mcap"
    code, out, err = cli("run", "--exercise", "navigation", "--maneuver", "navigate", "--duration", "2",
                         "--no-render", "--inline-tracking", "--session", session, "--json", "--quiet")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    ex = summary["exercise"]
    assert ex["user"] == "sam" and ex["recorded"] is True
    # the /scores in the file is what the file's own events and poses score to, and what the records hold
    read = read_session(session)
    assert read.exercise == "navigation" and read.sha256 == file_sha256(session)
    rescored = score_session(find_exercise("navigation"), read.data).to_json()
    assert rescored["score"] == pytest.approx(ex["score"], abs=1e-9)
    assert read.scores and read.scores[-1]["score"] == pytest.approx(ex["score"], abs=1e-9)
    records = open_records(None)
    try:
        rows = records.sessions()
        assert [(r.user.name, r.exercise, r.sha256) for r in rows] == [("sam", "navigation", file_sha256(session))]
        assert rows[0].scores[-1].score == pytest.approx(ex["score"], abs=1e-9)
    finally:
        records.close()
    # the replay runs the exercise's stage as the run did: the same events, and the same score as /scores
    code, out, err = cli("session", "replay", session, "--check", "--json")
    assert code == 0, err
    check = json.loads(out.strip().splitlines()[-1])
    assert check["equal"] and check["events_compared"] >= 2, check


def test_run_exercise_refused_before_the_run(user_env, cli):
    session = user_env / "s.mcap"
    code, _, err = cli("run", "--exercise", "navigation", "--no-render", "--duration", "1", "--session", session)
    assert code == 1 and "log" in err.lower() and err.count("\n") == 1, err
    assert not session.exists()


def test_run_exercise_of_another_mode_or_not_built(student, cli):
    session = student / "s.mcap"
    code, _, err = cli("run", "--exercise", "slit_lamp_barrage", "--no-render", "--duration", "1",
                       "--session", session)
    assert code == 2 and "photocoagulation" in err and "ocusim run --mode photocoagulation" in err, err
    code, _, err = cli("run", "--mode", "photocoagulation", "--exercise", "navigation", "--no-render", "--duration",
                       "1", "--session", session)
    assert code == 2 and "a vitrectomy exercise" in err and "--mode vitrectomy" in err, err
    code, _, err = cli("run", "--exercise", "ilm_peel", "--no-render", "--duration", "1", "--session", session)
    assert code == 1 and "ilm_peel" in err and "not" in err, err
    code, _, err = cli("run", "--exercise", "no_such_thing", "--no-render", "--duration", "1", "--session", session)
    assert code == 2 and "--exercise no_such_thing: not in the curriculum (known: navigation," in err, err
    assert not session.exists()
    code, _, err = cli("run", "--db", "sqlite:///x.db", "--no-render", "--duration", "1", "--session", session)
    assert code == 2 and "--db" in err


def test_run_photocoagulation_exercise_scores_records_and_replays(student, cli):
    """``ocusim run --mode photocoagulation --exercise slit_lamp_barrage``: the curriculum's laser exercise (its
    targets) under the scripted barrage; the score of the file's own events is what the records hold, and the replay
    recomputes the same events and the same /scores."""
    from training import file_sha256, open_records, read_session, score_session
    from training.curriculum import find_exercise

    session = student / "barrage.mcap"
    code, out, err = cli("run", "--mode", "photocoagulation", "--exercise", "slit_lamp_barrage", "--script",
                         "--no-render", "--duration", "4", "--session", session, "--json", "--quiet")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    ex = summary["exercise"]
    assert ex["user"] == "sam" and ex["recorded"] is True
    assert summary["events"]["laser_shot"] >= 3 and summary["events"]["exercise_end"] == 1
    read = read_session(session)
    assert read.exercise == "slit_lamp_barrage"
    rescored = score_session(find_exercise("slit_lamp_barrage"), read.data).to_json()
    assert rescored["score"] == pytest.approx(ex["score"], abs=1e-9)
    assert rescored["metrics"]["laser_burns"] == summary["events"]["laser_shot"]
    records = open_records(None)
    try:
        rows = records.sessions()
        assert [(r.user.name, r.exercise, r.sha256) for r in rows] == [("sam", "slit_lamp_barrage",
                                                                        file_sha256(session))]
    finally:
        records.close()
    code, out, err = cli("session", "replay", session, "--check", "--json")
    assert code == 0, err
    check = json.loads(out.strip().splitlines()[-1])
    assert check["equal"] and check["events_compared"] >= summary["events"]["laser_shot"] + 4, check
