"""A photocoagulation exercise session killed outright (SIGKILL) replays equal with ``ocusim session replay --check``
up to its last tissue checksum: the exercise's stage, which the replay runs again, adds no ``exercise_end`` the
killed run never wrote."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ocusim.cli import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def student(tmp_path, monkeypatch):
    """Private training records (XDG folders in ``tmp_path``) with an admin and a logged-in student; the environment
    a child ``ocusim`` needs to find that login."""
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.delenv("OCUSIM_DB", raising=False)
    for argv, stdin in ((["user", "add", "root", "--role", "admin", "--password-stdin"], "rootpass1\n"),
                        (["login", "root", "--password-stdin"], "rootpass1\n"),
                        (["user", "add", "sam", "--role", "student", "--password-stdin"], "sampass12\n"),
                        (["login", "sam", "--password-stdin"], "sampass12\n")):
        monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
        assert main(argv) == 0
    return dict(os.environ)


def _tissue_checksums(path: Path) -> int:
    from ocusim.sessionfile import TISSUE_TOPIC, read_session

    try:
        return len(read_session(path).topic(TISSUE_TOPIC))
    except Exception:  # noqa: BLE001 -- a file still being written may not read yet
        return 0


def test_a_killed_photocoagulation_exercise_session_replays_equal(student, tmp_path, capsys):
    session = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "ocusim", "run", "--mode", "photocoagulation", "--script",
                             "--no-window", "--exercise", "slit_lamp_barrage", "--session", str(session), "--quiet"],
                            cwd=ROOT, env=student, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        # killed with a few shots and tissue checksums in the file (one a simulated second, written out each second)
        while not (session.exists() and _tissue_checksums(session) >= 3):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run wrote no session with 3 tissue checksums in 240 s"
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    from ocusim.recording import EVENTS_TOPIC
    from ocusim.sessionfile import read_session

    sf = read_session(session)
    kinds = [e["kind"] for e in sf.topic(EVENTS_TOPIC)]
    assert "run_end" not in kinds and "exercise_end" not in kinds and "exercise_start" in kinds, kinds
    assert "laser_shot" in kinds, kinds
    capsys.readouterr()
    code = main(["session", "replay", "--check", str(session)])
    err = " ".join(capsys.readouterr().err.split())  # the console's lines joined
    assert code == 0, err
    assert "the replay equals the recording" in err and "cut off" in err, err
    assert "was not scored: the run was cut off before its end" in err, err
