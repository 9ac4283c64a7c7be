"""A live run that fails before its clock starts (no display for its window, a link that does not open) writes no
session file and leaves a file it was to overwrite (``--force``) as it was; a run that does start replaces it.

A real display-less environment: DISPLAY is taken out of the environment, so the window's viewer process finds no X
server, as on a machine without one. The link is a port that does not exist. The files are judged by
``ocusim session info`` and MCAP's own reader, not by the writer that made them.
"""

from __future__ import annotations

import json

import pytest
from mcap.reader import make_reader

from ocusim.cli import main

OLD = b"an older session, to keep\n"


@pytest.fixture
def no_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


def _fail(capsys, *argv) -> str:
    code = main(["run", "--duration", "2", "--quiet", *map(str, argv)])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("mode", ["vitrectomy", "photocoagulation"])
def test_no_display_leaves_no_session_file(no_display, tmp_path, capsys, mode):
    session = tmp_path / "w.mcap"
    line = _fail(capsys, "--mode", mode, "--session", session)
    assert line.startswith("ocusim: error: window: could not open"), line
    assert "(DISPLAY is not set: no X display; use --no-window, or xvfb-run)" in line, line
    assert list(tmp_path.iterdir()) == []  # neither the session nor a hidden file it was written under


@pytest.mark.parametrize("mode", ["vitrectomy", "photocoagulation"])
def test_a_link_that_does_not_exist_leaves_no_session_file(no_display, tmp_path, capsys, mode):
    session = tmp_path / "l.mcap"
    line = _fail(capsys, "--mode", mode, "--no-window", "--link", tmp_path / "nonexistent", "--session", session)
    assert f"{tmp_path / 'nonexistent'}: cannot open the link" in line, line
    assert list(tmp_path.iterdir()) == []


def test_a_failed_start_keeps_the_file_force_would_overwrite(no_display, tmp_path, capsys):
    """--force overwrites a session with a run's: a run that never started has none to put in its place, so the
    older file stays. A run that starts replaces it with its own, whole."""
    session = tmp_path / "s.mcap"
    session.write_bytes(OLD)
    _fail(capsys, "--session", session, "--force")
    _fail(capsys, "--no-window", "--link", tmp_path / "nonexistent", "--session", session, "--force")
    assert session.read_bytes() == OLD and list(tmp_path.iterdir()) == [session]

    assert main(["run", "--no-render", "--maneuver", "peel", "--duration", "0.1", "--session", str(session),
                 "--force", "--quiet"]) == 0
    capsys.readouterr()
    assert list(tmp_path.iterdir()) == [session]
    assert main(["session", "info", str(session), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["finished"] and info["problem"] is None and info["exposures"] == 25, info  # 0.1 s at 250 Hz
    with session.open("rb") as f:  # and MCAP's own reader finds the run's summary, written as it closed
        assert make_reader(f).get_summary().statistics.message_count > 0


def test_a_run_killed_while_starting_leaves_a_hidden_file_that_the_next_run_deletes(tmp_path, capsys):
    """SIGKILL runs no clean-up: the hidden file a run was starting under stays. The next run in the folder deletes
    it, and says so; a starting run's file (its process alive) and another host's stay, as does anything else."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).parents[2]
    first = subprocess.Popen([sys.executable, "-m", "ocusim", "run", "--no-render", "--maneuver", "peel",
                              "--duration", "30", "--session", str(tmp_path / "killed.mcap"), "--quiet"],
                             cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (held := list(tmp_path.glob(".killed.mcap.*.starting"))):
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.005)
        first.send_signal(signal.SIGKILL)
        first.wait(30)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
        first.stderr.close()
    assert held == [tmp_path / f".killed.mcap.{socket.gethostname()}.{first.pid}.starting"]
    assert not (tmp_path / "killed.mcap").exists() and held[0].exists()
    alive = subprocess.Popen(["sleep", "60"])
    try:
        keep = [tmp_path / f".other.mcap.{socket.gethostname()}.{alive.pid}.starting",  # a run still starting
                tmp_path / f".other.mcap.elsewhere.{first.pid}.starting",  # another host's, on a shared folder
                tmp_path / ".notes.txt", tmp_path / f".x.{socket.gethostname()}.{first.pid}.starting.bak"]
        for p in keep:
            p.write_bytes(b"kept")
        assert main(["run", "--no-render", "--maneuver", "peel", "--duration", "0.1", "--session",
                     str(tmp_path / "next.mcap")]) == 0
        err = capsys.readouterr().err
    finally:
        alive.kill()
        alive.wait()
    assert f"deleted 1 hidden file(s) left by runs killed while starting: {held[0].name}" in " ".join(err.split())
    assert sorted(tmp_path.iterdir()) == sorted([*keep, tmp_path / "next.mcap"])
    assert os.path.getsize(tmp_path / "next.mcap") > 0
