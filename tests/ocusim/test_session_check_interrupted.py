"""``ocusim session replay --check`` stopped by a signal, with real processes and real signals: it exits 130 / 143 /
129 saying where it stopped and what it compared up to there, and gives no verdict of difference on what it never
replayed. Before, the recorded tissue checksums after the stop counted as differences (``tissue checksum at tick
999 (t = 0.999 s): recorded, not replayed``, exit 1, ``"equal": false``).

The signal comes at a tick the process reports (``stop_at``: the replay's tissue-check stage says ``at tick N`` and
waits there until the stop is requested), so the window does not depend on the machine's load.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ocusim.procs import terminal_signals
from tests.ocusim.stop_at import ROOT, signal_at_tick


def _me() -> str:
    """How ``describe_sender`` names this process: ``process PID (ARGV0 ...``."""
    argv0 = Path("/proc/self/cmdline").read_bytes().split(b"\0")[0].decode()
    return f"process {os.getpid()} ({argv0} "


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("session") / "s1.mcap"
    subprocess.run([sys.executable, "-m", "ocusim", "run", "--maneuver", "peel", "--no-render", "--duration", "2",
                    "--session", str(path), "--quiet"], cwd=ROOT, check=True, capture_output=True, timeout=600,
                   preexec_fn=terminal_signals)
    return path


# how the line counts them (one in the singular)
WORDS = {0: "0 tissue checksums", 1: "1 tissue checksum"}


@pytest.mark.parametrize(("sig", "tick", "code", "said", "checksums"), [
    (signal.SIGINT, 300, 130, "interrupted (SIGINT from ", 0),
    (signal.SIGTERM, 1200, 143, "stopped by SIGTERM from ", 1),  # after the first checksum (tick 999): compared
    (signal.SIGHUP, 1200, 129, "stopped by SIGHUP from ", 1),
])
def test_a_signal_stops_the_check_with_no_verdict_of_difference(session, sig, tick, code, said, checksums):
    at, code_got, out, err = signal_at_tick("ocusim.stages.session_checks", "TissueChecksumStage", tick,
                                            ["session", "replay", "--check", str(session), "--json", "--quiet"], sig)
    assert at == tick
    err = " ".join(err.split())  # the line as one, whatever rich's wrapping
    assert code_got == code, err
    t = (tick + 1) / 1000  # stopped at the end of the tick it came in (the session's physics at 1 kHz)
    assert f"{said}{_me()}" in err and f") at t = {t:.3f} s of 2.000 s: {session}: the replay equals the " \
        f"recording up to there (0 events and {WORDS[checksums]}); not checked after it" in err, err
    assert "differs" not in err and "Traceback" not in err, err
    res = json.loads(out.strip().splitlines()[-1])
    assert res["equal"] is None and res["difference"] is None, res
    assert res["stopped_by"] == {130: "interrupt", 143: "terminated", 129: "hangup"}[code], res
    assert res["stop_sender"].startswith(_me()), res
    assert res["simulated_s"] == pytest.approx(t) and res["tissue_compared"] == checksums, res


def test_the_whole_check_is_still_equal(session):
    from ocusim.cli import main

    assert main(["session", "replay", "--check", str(session), "--quiet"]) == 0
