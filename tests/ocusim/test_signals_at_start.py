"""Signals at a run's start and during it, with real processes and real signals: ``python -m ocusim run`` started
as a terminal would start it (SIGINT at Python's default, whatever the test runner ignores), signalled by this
process with kill(2).

- SIGTERM and SIGHUP while the run is being built (its hidden ``.NAME.HOST.PID.starting`` file there, the emulator
  and the tracking worker started) stop it as Ctrl-C does: 143 / 129, one line naming the sender, no session file,
  no traceback, its children gone with it; one the command was started ignoring stays ignored.
- the sender is named for a SIGINT at the start and known for a SIGTERM mid-run (the tracking worker's start used to
  unblock the relayed signals in the main thread: multiprocessing's resource tracker).
- a tracking worker whose parent is gone as it answers ends without a traceback.
- the jaw the window's space bar closes is recorded on ``/controls`` as the keyboard's, and the session replays
  equal.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ocusim.procs import signal_when, terminal_signals

ROOT = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 240.0  # a loaded 2-core machine builds a run in 5-30 s
SMALL = "[render]\nwidth = 160\nheight = 120\n"




def _ignore_sigterm() -> None:
    terminal_signals()
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _me() -> str:
    """How ``describe_sender`` names this process: ``process PID (ARGV0 ...``."""
    argv0 = Path("/proc/self/cmdline").read_bytes().split(b"\0")[0].decode()
    return f"process {os.getpid()} ({argv0} "


def _run(args: list[str], env: dict | None = None, preexec=terminal_signals, code: str | None = None):
    cmd = [sys.executable, "-m", "ocusim", *args] if code is None else [sys.executable, "-c", code, *args]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=preexec, env=env)


def _wait_for(what, proc: subprocess.Popen, timeout_s: float = START_TIMEOUT_S, poll_s: float = 0.005):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = what()
        if got:
            return got
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended ({proc.returncode}) before it was seen starting: {err[-3000:]}")
        time.sleep(poll_s)
    proc.kill()
    pytest.fail("the run was not seen starting in time")


def _children(pid: int) -> set[int]:
    """The processes ``pid`` started that are running (whichever of its threads started them)."""
    out: set[int] = set()
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                out |= {int(c) for c in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()}
            except OSError:
                pass
    except OSError:
        pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _starting(folder: Path, name: str):
    return list(folder.glob(f".{name}.*.starting"))


def _signal_while_starting(session: Path, args: list[str], sig: int, timeout_s: float, preexec=terminal_signals,
                           seen=None):
    """``ocusim run ARGS --session SESSION`` sent ``sig`` once its hidden starting file is there: its return code,
    stdout and stderr (``seen(proc)`` is called just before the signal is sent)."""
    proc = _run([*args, "--session", str(session)], preexec=preexec)
    out, err, _ = signal_when(proc, lambda: _starting(session.parent, session.name), "the run was not seen starting",
                              poll_s=0.005, before=seen, signum=sig, wait_s=START_TIMEOUT_S, end_s=timeout_s)
    return proc.returncode, out, err


@pytest.mark.parametrize(("sig", "code", "line"), [(signal.SIGTERM, 143, "ocusim: terminated (SIGTERM from "),
                                                   (signal.SIGHUP, 129, "ocusim: hung up (SIGHUP from ")])
def test_sigterm_or_sighup_while_the_run_is_built_stops_it_cleanly(tmp_path, sig, code, line):
    """The review's case: ``ocusim run --emulate --no-render --session early6.mcap`` signalled while it starts.
    Before, SIGTERM had its default action there (exit -15, the hidden file left, the worker's BrokenPipeError
    traceback, the emulator orphaned for seconds)."""
    children: set[int] = set()  # the emulator, the tracking worker (and multiprocessing's tracker)
    rc, out, err = _signal_while_starting(tmp_path / "early6.mcap", ["run", "--emulate", "--no-render"], sig, 120,
                                          seen=lambda proc: children.update(_children(proc.pid)))
    assert rc == code, err
    assert len(children) >= 2, children
    lines = err.strip().splitlines()
    assert lines and lines[-1].startswith(line + _me()), err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "a run stopped while being built leaves no file"
    end = time.monotonic() + 3.0  # stopped with it, not left to find out alone (the emulator took ~8 s)
    while time.monotonic() < end and any(_alive(c) for c in children):
        time.sleep(0.05)
    assert not [c for c in children if _alive(c)], "children left running"


def test_a_sigterm_the_run_was_started_ignoring_stays_ignored(tmp_path):
    """``nohup``-like: started with SIGTERM ignored, the run keeps ignoring it, even while it is being built, and
    runs to its end."""
    session = tmp_path / "ign.mcap"
    rc, out, err = _signal_while_starting(session, ["run", "--emulate", "--no-render", "--duration", "0.5", "--json"],
                                          signal.SIGTERM, 300, preexec=_ignore_sigterm)
    assert rc == 0, err
    assert session.is_file() and not _starting(tmp_path, "ign.mcap")
    assert '"stopped_by": null' in out


def test_a_sigint_sent_while_the_run_is_built_names_its_sender(tmp_path):
    """README: a SIGINT sent by a process is named. Before, the tracking worker's start (multiprocessing's resource
    tracker) had unblocked SIGINT in the main thread, which took it with no sender known: ``ocusim: interrupted``."""
    rc, out, err = _signal_while_starting(tmp_path / "early.mcap", ["run", "--emulate", "--no-render"], signal.SIGINT,
                                          120)
    assert rc == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("ocusim: interrupted (SIGINT from " + _me()), err
    assert "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


# ``ocusim run`` through ``ocusim.cli.main``, saying the run's result's stop_sender on stderr as the command sums the
# run up (the summary's printing is the run command's). Nothing heavy imported before main: numpy's threads, started
# before the relay, would take signals themselves.
SAY_STOP_SENDER = """
import json, sys
import ocusim.commands.run as command
real = command.summarise
def summarise(result):
    print("stop_sender " + json.dumps(getattr(result, "stop_sender", None)), file=sys.stderr, flush=True)
    return real(result)
command.summarise = summarise
assert "numpy" not in sys.modules
from ocusim.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_sigterm_mid_run_is_a_stop_that_knows_its_sender(tmp_path):
    session = tmp_path / "mid.mcap"
    proc = _run(["run", "--emulate", "--no-render", "--session", str(session), "--json"], code=SAY_STOP_SENDER)
    # the session is named as the clock starts; a second of the run later, SIGTERM
    out, err, _ = signal_when(proc, session.is_file, "the run's clock was not seen starting", poll_s=0.005,
                              settle_s=1.0, signum=signal.SIGTERM, wait_s=START_TIMEOUT_S, end_s=120)
    assert proc.returncode == 143, err
    assert '"stopped_by": "terminated"' in out
    said = [ln for ln in err.splitlines() if ln.startswith("stop_sender ")]
    assert said and said[-1].startswith('stop_sender "' + _me()), err
    assert "Traceback" not in err, err


# a parent that starts a tracking worker and says its pid, then waits to be killed
WORKER_PARENT = """
import sys, time
from mechanical.rig import default_rig
from ocusim.tracking_worker import PipelinedTracker
t = PipelinedTracker(default_rig())
print(t._proc.pid, flush=True)
time.sleep(120)
"""


def test_a_worker_whose_parent_is_gone_ends_without_a_traceback():
    """The worker answers "ready" into a pipe whose other end died with its parent (SIGKILL: no clean-up at all):
    it ends quietly. Before, multiprocessing printed its BrokenPipeError's traceback."""
    proc = subprocess.Popen([sys.executable, "-c", WORKER_PARENT], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        worker = int(proc.stdout.readline())
        proc.kill()  # before the worker has built its tracker (its imports take seconds)
        proc.wait()
        end = time.monotonic() + 120.0
        while _alive(worker) and time.monotonic() < end:
            time.sleep(0.05)
        assert not _alive(worker), "the worker outlived its parent"
        err = proc.stderr.read()  # the worker wrote its stderr (inherited) until it ended
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_the_space_bar_s_jaw_is_recorded_as_the_keyboard_s_and_replays_equal(xdisplay, tmp_path):
    """``ocusim run --input keyboard`` in its window (Xvfb): space held closes the forceps' jaw and releasing it
    opens it, each change on /controls with the source ``keyboard`` (the datagrams the window's viewer sends, to the
    run's key socket); no control of the hands' run is a maneuver's; ``session replay --check`` is equal."""
    from ocusim.cli import main
    from ocusim.recording import CONTROLS_TOPIC
    from ocusim.sessionfile import read_session

    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    session = tmp_path / "keys.mcap"
    env = dict(os.environ, DISPLAY=xdisplay, TMPDIR=str(tmp))
    proc = _run(["run", "--input", "keyboard", "--duration", "4", "--session", str(session), "--config", str(cfg),
                 "--json", "--quiet"], env=env)
    out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        keys = _wait_for(lambda: list(tmp.glob("ocusim-keys-*/events")), proc)[0]
        _wait_for(session.is_file, proc)  # the clock started
        started = time.monotonic()

        def send(message: bytes) -> None:
            try:
                out.sendto(message, str(keys))
            except OSError as e:  # the run closed its key socket: it ended, and says why
                _, said = proc.communicate(timeout=300)
                pytest.fail(f"the run's key socket went ({e}) {time.monotonic() - started:.2f} s after its clock "
                            f"started; the run exited {proc.returncode}: {said[-3000:]}")

        time.sleep(0.5)
        send(b"key_press SPACE")
        time.sleep(0.8)
        send(b"key_release SPACE")
        stdout, err = proc.communicate(timeout=300)
    finally:
        out.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    sf = read_session(session)
    assert sf.problem is None
    controls = sf.topic(CONTROLS_TOPIC)
    jaw = [(m["source"], m["values"]["jaw"]) for m in controls[1:] if "jaw" in m["values"]]
    assert jaw == [("keyboard", 0.0), ("keyboard", 1.0)], jaw
    assert not [m for m in controls if m["source"] == "maneuver"], controls
    assert main(["session", "replay", str(session), "--check"]) == 0
