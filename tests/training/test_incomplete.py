"""Sessions that did not reach their exercise's end (its ``duration_s``, or every target reached where the exercise
ends so) are scored as incomplete: never passed, why said, ``completion`` false in xAPI, said in the report (their
rules scored on their values: see ``training.scoring``); the report flags tampered and missing session files;
``run --exercise`` runs the records' curriculum and does not overwrite a recorded session."""

from __future__ import annotations

import json
import shutil

import pytest

from training.curriculum import CURRICULUM_DIR, find_exercise, load_curriculum, parse_exercise
from training.metrics import METRICS
from training.scoring import score_session
from training.session_data import read_session


def _nav_events(end_t: float, reached: int, stopped_by: str | None = None) -> list:
    """A navigation session's events: ``reached`` of its 4 targets, ended at ``end_t``."""
    events = [(0.0, "run_start", {"mode": "vitrectomy", "source": "test"}),
              (0.0, "exercise_start", {"exercise": "navigation", "targets": 4})]
    events += [(0.2 + 0.1 * k, "target_reached", {"target": k, "distance_mm": 0.1}) for k in range(reached)]
    events += [(end_t, "run_end", {"stopped_by": stopped_by, "simulated_s": end_t}),
               (end_t, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0, "targets_reached": reached})]
    return events


def _still_tip(end_t: float):
    t = [end_t * k / 40 for k in range(41)]
    return t, [[0.01 * k, 0.0, -11.0] for k in range(41)]


def _accruing_rules(result):
    """The score's rules on a metric that grows with the run (time, path, idle) and wants little of it."""
    return [r for c in result.categories.values() for r in c["rules"] if METRICS[r["metric"]].accrues]


def test_a_vitrectomy_run_stopped_early_is_incomplete(tmp_path, write_session):
    ex = find_exercise("navigation")
    assert ex.end_when_targets_reached and ex.duration_s == 30.0 and len(ex.targets) == 4  # its own definition
    # SIGTERM after 0.87 s with one target of four: short time and path, but the exercise did not reach its end
    short = read_session(write_session(tmp_path / "short.mcap", _nav_events(0.87, 1, "SIGTERM"), *_still_tip(0.87)))
    r = score_session(ex, short.data)
    assert not r.passed and r.score >= ex.pass_score  # the score alone would pass: the incomplete run does not
    assert r.metrics["exercise_completed"] == 0.0 and r.completed is False
    assert "SIGTERM" in r.ending and "0.87 s of its 30 s" in r.ending and "1 of 4 targets" in r.ending
    rules = _accruing_rules(r)
    assert {x["metric"] for x in rules} == {"task_time_s", "path_length_mm", "idle_time_s"}
    assert not any("void" in x for x in rules)  # scored on their values (training.scoring)
    # the same session run to the exercise's duration_s is complete
    full = read_session(write_session(tmp_path / "full.mcap", _nav_events(ex.duration_s - 0.004, 1),
                                      *_still_tip(ex.duration_s)))
    f = score_session(ex, full.data)
    assert f.completed and f.metrics["exercise_completed"] == 1.0 and not any("void" in x for x in _accruing_rules(f))
    # every target reached ends the exercise (end_when_targets_reached), however short
    done = read_session(write_session(tmp_path / "done.mcap", _nav_events(0.9, 4), *_still_tip(0.9)))
    d = score_session(ex, done.data)
    assert d.completed and d.passed and d.categories["efficiency"]["points"] > 0
    # an exercise without end_when_targets_reached (ERM peel): its duration only; nothing peeled in 2 s is no pass
    peel = find_exercise("erm_peel")
    assert not peel.end_when_targets_reached
    events = [(0.0, "exercise_start", {"exercise": "erm_peel", "targets": 1}),
              (0.5, "target_reached", {"target": 0, "distance_mm": 0.1}),
              (2.0, "exercise_end", {"exercise": "erm_peel", "peeled_fraction": 0.0, "targets_reached": 1})]
    p = score_session(peel, read_session(write_session(tmp_path / "peel.mcap", events, *_still_tip(2.0))).data)
    assert not p.completed and not p.passed


def _shot(n: int, t: float) -> tuple:
    return (t, "laser_shot", {
        "shot": n, "pattern": None, "view": "central", "position_mm": [0.35 * n, 0.0, -12.0], "power_mw": 200.0,
        "duration_ms": 100.0, "spot_um": 200.0, "focus_mm": 0.0, "beam_um": 200.0, "peak_rise_k": 25.0,
        "grade": "light", "diameter_um": 200.0, "zone": "target", "reason": None})


@pytest.mark.parametrize("name", sorted(n for n, e in load_curriculum().items() if e.mode == "photocoagulation"))
def test_a_photocoagulation_run_stopped_early_is_incomplete(name, tmp_path, write_session):
    from ocusim.laser_exercise import load_exercise

    ex = find_exercise(name)
    # its own definition: the treatment its laser exercise file lays out, as long as that file runs (a run by hand
    # runs the file's duration_s, at most the exercise's: they are one length, so such a run can be complete)
    assert not ex.end_when_targets_reached and ex.duration_s == load_exercise(ex.laser_exercise).duration_s

    def session(end_t: float, file: str):
        events = [(0.0, "exercise_start", {"exercise": name, "targets": 0})]
        events += [_shot(k, 0.5 + 0.4 * k) for k in range(1, 4)]
        events += [(end_t, "exercise_end", {"exercise": name, "peeled_fraction": 0.0, "targets_reached": 0})]
        return read_session(write_session(tmp_path / file, events)).data

    r = score_session(ex, session(2.0, "short.mcap"))  # three burns of the barrage, stopped at 2 s
    assert r.metrics["laser_burns"] == 3 and not r.passed
    assert not r.completed and r.metrics["exercise_completed"] == 0.0
    f = score_session(ex, session(ex.duration_s - 0.02, "full.mcap"))  # the stage's last tick at 50 Hz
    assert f.completed and f.metrics["exercise_completed"] == 1.0


@pytest.fixture
def records(user_env, cli):
    """An admin (root), an expert (eve) and her student (sam) who is logged in."""
    from training.auth import hash_password
    from training.records import open_records

    r = open_records()
    r.add_user("root", "admin", hash_password("rootpass1"))
    r.add_user("eve", "expert", hash_password("evepass12"))
    r.add_user("sam", "student", hash_password("sampass12"), expert="eve")
    r.close()
    assert cli("login", "sam", "--password-stdin", stdin="sampass12\n")[0] == 0
    return user_env


def _record(path, exercise: str = "navigation") -> int:
    from training.records import record_session

    score = score_session(find_exercise(exercise), read_session(path).data).to_json()
    return record_session(None, "sam", path, exercise, score, "w")


def _three_sessions(tmp_path, write_session):
    """Three recorded navigation sessions: stopped by SIGTERM at 0.87 s (incomplete), two with every target."""
    paths = []
    for name, events, end in (("short", _nav_events(0.87, 1, "SIGTERM"), 0.87), ("done", _nav_events(0.9, 4), 0.9),
                              ("moved", _nav_events(0.8, 4), 0.8)):
        (tmp_path / name).mkdir()
        paths.append(write_session(tmp_path / name / "session.mcap", events, *_still_tip(end)))
    return paths, [_record(p) for p in paths]


def test_report_and_xapi_say_incomplete(records, tmp_path, write_session, cli):
    from training.records import open_records

    _, ids = _three_sessions(tmp_path, write_session)
    out = tmp_path / "report"
    code, stdout, err = cli("report", "--out", out, "--xapi")
    assert code == 0, err
    html = (out / "index.html").read_text()
    row = html.split(f'<tr data-session="{ids[0]}"')[1].split("</tr>")[0]
    # why, as training.metrics.completion says it
    assert ('<td class="fail result">incomplete: stopped (SIGTERM) at 0.87 s of its 30 s, 1 of 4 targets '
            'reached</td>') in row
    assert "1 sessions incomplete" in html
    r = open_records()
    sha = {s.id: s.sha256 for s in r.sessions()}
    r.close()
    statements = {s["result"]["extensions"]["https://ocusim.org/xapi/session-sha256"]: s
                  for s in json.loads((out / "xapi.json").read_text())}
    first = statements[sha[ids[0]]]
    assert first["result"]["completion"] is False and first["result"]["success"] is False
    assert first["verb"]["display"]["en-US"] == "failed"
    second = statements[sha[ids[1]]]
    assert second["result"]["completion"] is True and second["verb"]["display"]["en-US"] == "passed"


def test_report_flags_tampered_and_missing_files(records, tmp_path, write_session, cli):
    (_, done, moved), ids = _three_sessions(tmp_path, write_session)
    data = bytearray(done.read_bytes())
    data[len(data) // 2] ^= 0x01  # one byte changed
    done.write_bytes(bytes(data))
    shutil.move(moved, tmp_path / "elsewhere.mcap")
    out = tmp_path / "report"
    code, stdout, err = cli("report", "--out", out)
    assert code == 0, err
    assert "2 of 3 session files fail their SHA-256 check: 1 tampered, 1 missing" in stdout
    html = (out / "index.html").read_text()
    assert "3 checked against their recorded SHA-256, 1 tampered, 1 missing or unreadable" in html
    assert "3 session files checked: 1 tampered, 1 missing, 0 unreadable" in html
    assert f'<tr data-session="{ids[0]}" data-file="ok">' in html
    assert f'<tr data-session="{ids[1]}" data-file="tampered">' in html
    assert f'<tr data-session="{ids[2]}" data-file="missing">' in html
    rows = {i: html.split(f'<tr data-session="{i}"')[1].split("</tr>")[0] for i in ids[1:]}
    assert f"<strong>TAMPERED</strong>: {done}: changed since it was recorded (SHA-256 differs)" in rows[ids[1]]
    assert f"<strong>MISSING</strong>: {moved}: missing (no file where it was recorded)" in rows[ids[2]]


def test_run_refuses_to_overwrite_a_recorded_session(records, tmp_path, write_session, cli):
    path = write_session(tmp_path / "recorded.mcap", _nav_events(0.9, 4), *_still_tip(0.9))
    sid = _record(path)
    before = path.read_bytes()
    code, _, err = cli("run", "--exercise", "navigation", "--maneuver", "navigate", "--no-render", "--duration", "1",
                       "--session", path, "--force")
    assert code == 1 and err.count("\n") == 1, err
    assert f"--session {path}: the training records refer to this file (session {sid})" in err
    assert path.read_bytes() == before


NAV2 = "nav2"


def test_run_uses_the_records_curriculum(records, tmp_path, cli):
    """An exercise added to the records runs, scored with its own file and recorded under its name; an expert's
    version of a shipped exercise replaces the shipped one for the run."""
    from ocusim.commands.run import _exercise
    from ocusim.config import Config
    from training.curriculum import CURRICULUM_DIR, exercise_sha256
    from training.records import open_records

    text = (CURRICULUM_DIR / "01_navigation.toml").read_text()
    added = tmp_path / "nav2.toml"
    added.write_text(text.replace('name = "navigation"', f'name = "{NAV2}"').replace("weight = 30.0", "weight = 5.0",
                                                                                       1))
    override = tmp_path / "navigation.toml"
    override.write_text(text.replace("score = 70.0", "score = 95.0"))
    assert cli("login", "eve", "--password-stdin", stdin="evepass12\n")[0] == 0
    assert cli("exercise", "add", added)[0] == 0
    assert cli("exercise", "add", override)[0] == 0
    assert cli("login", "sam", "--password-stdin", stdin="sampass12\n")[0] == 0

    session = tmp_path / "nav2.mcap"
    code, out, err = cli("run", "--exercise", NAV2, "--maneuver", "navigate", "--duration", "0.5", "--no-render",
                         "--inline-tracking", "--session", session, "--json", "--quiet")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])["exercise"]
    assert summary["name"] == NAV2 and summary["recorded"] and summary["completed"] is False
    read = read_session(session)
    r = open_records()
    try:
        text = r.exercise_texts()[NAV2]
        [row] = r.sessions()
        nav2 = parse_exercise(text, "records: exercise nav2")
        assert (row.exercise, row.scores[-1].weights_sha256) == (NAV2, exercise_sha256(nav2))
        assert read.exercise == NAV2 and read.definition["sha256"] == row.scores[-1].weights_sha256
        assert read.definition["text"] == text
        again = score_session(nav2, read.data)
        assert row.scores[-1].score == pytest.approx(again.score, abs=1e-9) and not row.scores[-1].passed
        assert again.categories["efficiency"]["max_points"] == pytest.approx(100 * 5 / 75)
    finally:
        r.close()
    # the session replays with the exercise file it recorded (nav2 is in no shipped curriculum), its score equal
    code, _, err = cli("session", "replay", session, "--check", "--quiet")
    assert code == 0, err

    class Args:
        db, exercise, mode = None, "navigation", "vitrectomy"

    plan = _exercise(Args, Config(), tmp_path / "unused.mcap").plan  # the shipped name, the expert's version
    assert plan.exercise.pass_score == 95.0 and plan.exercise.source == "records: exercise navigation"


def test_a_plain_run_does_not_overwrite_an_exercise_session_either(records, tmp_path, write_session, cli):
    """A run without --exercise needs no login, so it cannot ask the records: --force refuses any exercise run's
    session file (recorded here), and still replaces a plain run's."""
    path = write_session(tmp_path / "recorded.mcap", _nav_events(0.9, 4), *_still_tip(0.9))
    _record(path)
    before = path.read_bytes()
    code, _, err = cli("run", "--maneuver", "navigate", "--no-render", "--duration", "0.1", "--session", path,
                       "--force", "--quiet")
    assert code == 1 and err.count("\n") == 1, err
    assert f"--session {path}: holds an exercise run (its /exercise/poses)" in err and "move it away first" in err
    assert path.read_bytes() == before
    plain = tmp_path / "plain.mcap"
    for _ in range(2):  # a plain run's file, written and then replaced
        code, _, err = cli("run", "--maneuver", "navigate", "--no-render", "--duration", "0.1", "--session", plain,
                           "--force", "--quiet")
        assert code == 0, err


def test_an_exercise_session_is_known_by_its_channels_even_cut_off(tmp_path, write_session):
    from mechanical.rig import default_rig
    from ocusim.recording import open_recording
    from training.session_data import SCORES_SCHEMA, SCORES_TOPIC, exercise_run_in

    path = write_session(tmp_path / "ex.mcap", _nav_events(0.9, 4), *_still_tip(0.9))
    assert exercise_run_in(path) == "/exercise/poses"
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a crash's file: no summary, no footer, a chunk cut in two
    assert exercise_run_in(cut) == "/exercise/poses"

    def recording(name, scored):  # a session that only declares /scores (every session does), or writes one
        w = open_recording(tmp_path / name, default_rig(), {"command": "test"}, None, None)
        w.channel(SCORES_TOPIC, "ocusim.Score", SCORES_SCHEMA)
        if scored:
            w.message(SCORES_TOPIC, 0.0, {"exercise": "navigation", "score": 80.0, "categories": {}, "penalties": []})
        w.close()
        return tmp_path / name

    assert exercise_run_in(recording("declared.mcap", False)) is None
    assert exercise_run_in(recording("scored.mcap", True)) == "/scores"
    (tmp_path / "text.mcap").write_text("not a recording\n")
    assert exercise_run_in(tmp_path / "text.mcap") is None
    assert exercise_run_in(tmp_path / "absent.mcap") is None


def test_a_photocoagulation_exercise_with_a_shorter_laser_file_can_be_complete(tmp_path, write_session):
    """An exercise whose laser exercise file lasts 5 s, itself 60 s: a run lasts 5 s (the file's duration_s, at most
    the exercise's), so a run to that end is complete; one stopped at 2 s is not."""
    from training.curriculum import load_exercise

    laser = (tmp_path / "laser")
    laser.mkdir()
    text = (CURRICULUM_DIR / "laser" / "slit_lamp_barrage.toml").read_text()
    (laser / "short.toml").write_text(text.replace("\nduration_s = 60.0\n", "\nduration_s = 5.0\n"))
    ex_text = (CURRICULUM_DIR / "09_slit_lamp_barrage.toml").read_text()
    (tmp_path / "b.toml").write_text(ex_text.replace('name = "slit_lamp_barrage"', 'name = "b"')
                                     .replace("laser/slit_lamp_barrage.toml", "laser/short.toml"))
    ex = load_exercise(tmp_path / "b.toml")
    assert ex.duration_s == 60.0

    def session(end_t: float, file: str):
        events = [(0.0, "exercise_start", {"exercise": "b", "targets": 0}), *(_shot(k, 0.5 + 0.4 * k) for k in (1, 2)),
                  (end_t, "exercise_end", {"exercise": "b", "peeled_fraction": 0.0, "targets_reached": 0})]
        return read_session(write_session(tmp_path / file, events)).data

    full = score_session(ex, session(4.98, "full.mcap"))  # the stage's last tick at 50 Hz of a 5 s run
    assert full.completed and full.ending == "ran its 5 s", full.ending
    short = score_session(ex, session(2.0, "short.mcap"))
    assert not short.completed and "at 2.00 s of its 5 s" in short.ending
