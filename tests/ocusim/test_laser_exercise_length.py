"""How long ``ocusim run --mode photocoagulation --exercise NAME`` runs without ``--duration``: its laser exercise
file's ``duration_s`` (at most the curriculum exercise's own), and with ``--script`` the script's end and half a
second if sooner: the length the cohorts' runner (``training.exercise_run.run_laser_exercise``) gives the same
exercise, not the curriculum exercise's ``duration_s`` (600 s for the shipped ones, whose barrage ends at 8 s)."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import pytest

from ocusim.cli import main

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "training" / "exercises" / "09_slit_lamp_barrage.toml"


def _cli(monkeypatch, capsys, *argv, stdin=""):
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _exercise(folder: Path, name: str, duration_s: float, laser_duration_s: float) -> Path:
    """A copy of the shipped slit-lamp barrage named ``name``, ``duration_s`` long, over a copy of its laser exercise
    file ``laser_duration_s`` long."""
    import re

    laser = folder / f"{name}_laser.toml"
    text = (ROOT / "training" / "exercises" / "laser" / "slit_lamp_barrage.toml").read_text()
    laser.write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {laser_duration_s!r}", text, count=1))
    text = SHIPPED.read_text()
    text = re.sub(r'(?m)^name = .*$', f'name = "{name}"', text, count=1)
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {duration_s!r}", text, count=1)
    text = re.sub(r'(?m)^exercise = .*$', f'exercise = "{laser}"', text, count=1)
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.fixture
def records(tmp_path, monkeypatch, capsys):
    """Private records (XDG folders in ``tmp_path``): an admin adds two exercises, 20 s long each, over laser files of
    15 s and 2 s; a student is logged in."""
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.delenv("OCUSIM_DB", raising=False)
    assert _cli(monkeypatch, capsys, "user", "add", "root", "--role", "admin", "--password-stdin",
                stdin="rootpass1\n")[0] == 0
    assert _cli(monkeypatch, capsys, "login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    files = {"barrage_15": _exercise(tmp_path, "barrage_15", 20.0, 15.0),
             "barrage_2": _exercise(tmp_path, "barrage_2", 20.0, 2.0)}
    for path in files.values():
        code, _, err = _cli(monkeypatch, capsys, "exercise", "add", path)
        assert code == 0, err
    assert _cli(monkeypatch, capsys, "user", "add", "sam", "--role", "student", "--password-stdin",
                stdin="sampass12\n")[0] == 0
    assert _cli(monkeypatch, capsys, "login", "sam", "--password-stdin", stdin="sampass12\n")[0] == 0
    return files


def test_a_scripted_exercise_run_ends_with_its_script_as_the_cohorts_run_does(records, tmp_path, monkeypatch,
                                                                              capsys):
    from ocusim.live_slitlamp import SETTINGS_TOPIC
    from ocusim.sessionfile import read_session

    session = tmp_path / "s.mcap"
    code, out, err = _cli(monkeypatch, capsys, "run", "--mode", "photocoagulation", "--script", "--no-window",
                          "--exercise", "barrage_15", "--session", session, "--json", "--quiet")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    last_change = read_session(session).topic(SETTINGS_TOPIC)[-1]["t"]  # the script's end (its last keyframe)
    # the script's end and half a second (the barrage ends near 8 s): not the exercise's 20 s, nor its laser file's 15
    assert summary["simulated_s"] == pytest.approx(last_change + 0.5, abs=2e-3), summary["simulated_s"]
    assert summary["simulated_s"] < 10.0
    assert any("the exercise runs" in n and "duration_s = 15 s" in n for n in summary["notes"]), summary["notes"]
    # the cohorts' runner gives the same exercise the same length
    import training
    from ocusim.laser_script import scripted_barrage
    from training.curriculum import load_exercise
    from training.exercise_run import run_laser_exercise

    plan = training.start_exercise("barrage_15", curriculum={"barrage_15": load_exercise(records["barrage_15"])})
    cohort = run_laser_exercise(plan, scripted_barrage, tmp_path / "cohort.mcap")
    assert cohort.simulated_s == pytest.approx(summary["simulated_s"], abs=2e-3)


def test_an_exercise_run_by_hand_lasts_its_laser_exercise_s_duration(records, tmp_path, monkeypatch, capsys):
    session = tmp_path / "h.mcap"
    code, out, err = _cli(monkeypatch, capsys, "run", "--mode", "photocoagulation", "--no-window", "--input",
                          "keyboard", "--exercise", "barrage_2", "--session", session, "--json", "--quiet")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["simulated_s"] == pytest.approx(2.0, abs=2e-3), summary["simulated_s"]  # not the exercise's 20 s
    from ocusim.sessionfile import read_session

    ends = [e for e in read_session(session).topic("/events") if e["kind"] == "laser_exercise_end"]
    assert len(ends) == 1 and ends[0]["t"] <= 2.0
