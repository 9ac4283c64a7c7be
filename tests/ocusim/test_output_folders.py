"""An output file whose folder does not exist is refused before any work (exit 1), in one line naming the output and
the missing folder, and nothing is created: a mistyped path, most likely, as the folder outputs' commands take a new
folder (``demo --out``, ``calibrate --out``) but a file's folder must be there. Before, ``check_output`` created the
missing folders of every output file (as root, ``ocusim stream recover IN.mcap /nonexist/OUT.mcap`` made
``/nonexist``). What the command itself names stays: ``ocusim run``'s default ``sessions/`` folder is created, and a
demo's new ``--out`` folder, parents included."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from ocusim.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"
STREAM = DATA / "peel_short.mcap"  # 100 exposures of 3 cameras at 250 Hz
LIVE = ["--camera", "a.avi", "--camera", "b.avi", "--camera", "c.avi"]  # refused before any source is opened


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# (what, the option as the line names it, argv with OUT where the output goes)
CASES = [
    ("stream recover", "output", ["stream", "recover", str(STREAM), "OUT.mcap"]),
    ("replay --out", "--out", ["replay", str(STREAM), "--out", "OUT.jsonl", "--quiet"]),
    ("record --out", "--out", ["record", "--out", "OUT.mcap", "--duration", "0.02", "--quiet"]),
    ("record --out live", "--out", ["record", "--out", "OUT.mcap", "--quiet", *LIVE]),
    ("run --session", "--session", ["run", "--session", "OUT.mcap", "--no-render", "--duration", "0.02", "--quiet"]),
    ("hw emulate --faults-log", "--faults-log",
     ["hw", "emulate", "--link", "pty", "--stream", str(STREAM), "--faults-log", "OUT.jsonl", "--duration", "0.1",
      "--quiet"]),
]


@pytest.mark.parametrize(("what", "option", "argv"), CASES, ids=[c[0] for c in CASES])
def test_an_output_file_in_a_missing_folder_is_refused_and_nothing_is_created(what, option, argv, tmp_path, capsys,
                                                                              monkeypatch):
    monkeypatch.chdir(tmp_path)  # run's default session folder, had it got that far
    missing = tmp_path / "nowhere" / "sub"
    out = None
    args = []
    for a in argv:
        if a.startswith("OUT."):
            out = missing / a.replace("OUT", "out")
            a = str(out)
        args.append(a)
    code = main(args)
    line = _one_line(capsys)
    assert code == 1, line
    assert line.startswith(f"ocusim: error: {option} {out}: "), line
    assert f"{missing} does not exist" in line, line
    assert not (tmp_path / "nowhere").exists(), _tree(tmp_path)
    assert _tree(tmp_path) == [], _tree(tmp_path)  # no folder, no session, no part file


def test_run_creates_its_default_session_folder(tmp_path, capsys, monkeypatch):
    """The folder the command chose itself (``sessions/``, no ``--session``) is still created, with the session."""
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--no-render", "--duration", "0.02", "--quiet"]) == 0
    capsys.readouterr()
    sessions = [p.name for p in (tmp_path / "sessions").iterdir()]
    assert len(sessions) == 1 and sessions[0].endswith(".mcap"), sessions
    assert os.path.getsize(tmp_path / "sessions" / sessions[0]) > 0


def test_a_new_folder_of_outputs_is_created_with_its_parents(tmp_path, capsys):
    """``demo --out DIR`` names a folder of outputs: a new one is made, as before (the contrast to a file's)."""
    out = tmp_path / "a" / "b" / "demo"
    assert main(["demo", "--out", str(out), "--no-render", "--quiet", "--duration", "0.02"]) == 0
    capsys.readouterr()
    assert (out / "stream.mcap").stat().st_size > 0
