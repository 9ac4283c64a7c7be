"""A Ctrl-C always reaches a run, even one that lands where a library swallows it: real processes, real signals.

numpysane's import runs ``from distutils.version import StrictVersion`` inside a bare ``except:`` (slow: setuptools'
distutils shim), mrcal.utils' ``import pipes`` likewise. A SIGINT relayed there raised its KeyboardInterrupt inside
that ``try``: swallowed, and the command ran to its end with exit 0 (``ocusim record`` printed ``750 exposures of 3
cameras``, ``ocusim replay`` and ``ocusim demo`` the same). Here the process signals itself at that very point, from
an import hook, and waits until the relay has taken the signal (held, or handed on), so the window is hit every time
whatever the machine's load.

A signal swallowed elsewhere (any bare ``except:`` while the run is built) is not lost either: the run's own handlers,
once installed, get it (``ocusim.interrupts.catch_signals``).
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ocusim.procs import terminal_signals

ROOT = Path(__file__).resolve().parents[2]

# ocusim's command line with an import hook that, as TRIGGER is first imported (inside the library's try), sends
# this process one SIGINT and waits until the relay has taken it: held (the fix) or handed on (its KeyboardInterrupt
# then raised here, inside the library's try). Nothing heavy imported before main: the relay must be entered first.
SIGNAL_IN_IMPORT = """
import os, signal, sys, time
from ocusim import interrupts

TRIGGER = sys.argv.pop(1)

class SignalAt:
    fired = False

    def find_spec(self, name, path=None, target=None):
        if name != TRIGGER or self.fired:
            return None
        self.fired = True
        relay = interrupts._active
        assert relay is not None and relay.active, "no signal relay active"
        print("signalled in the import of " + name, file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and not relay.held:
            if relay.relayed:  # handed on: its KeyboardInterrupt comes within this wait
                time.sleep(0.01)
                continue
            time.sleep(0.001)
        return None

sys.meta_path.insert(0, SignalAt())
assert "numpy" not in sys.modules and "numpysane" not in sys.modules
from ocusim.cli import main
sys.exit(main(sys.argv[1:]))
"""




def _ocusim(trigger: str, args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SIGNAL_IN_IMPORT, trigger, *args], cwd=ROOT,
                          capture_output=True, text=True, preexec_fn=terminal_signals, timeout=300)


@pytest.fixture(scope="module")
def stream(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stream") / "s.mcap"
    subprocess.run([sys.executable, "-m", "ocusim", "record", "--out", str(path), "--duration", "0.1",
                    "--images-every", "0", "--quiet"], cwd=ROOT, check=True, capture_output=True, timeout=300)
    return path


@pytest.mark.parametrize(("trigger", "command"), [
    ("distutils", "record"),  # numpysane's: the window the audit found (1.0-1.16 s into the run)
    ("pipes", "record"),      # mrcal.utils'
    ("distutils", "replay"),
    ("distutils", "demo"),
])
def test_a_sigint_inside_an_import_that_swallows_it_still_stops_the_command(tmp_path, stream, trigger, command):
    out = tmp_path / "out.mcap"
    args = {"record": ["record", "--out", str(out), "--duration", "1", "--images-every", "0", "--quiet"],
            "replay": ["replay", str(stream), "--out", str(tmp_path / "out.jsonl"), "--quiet"],
            "demo": ["demo", "--duration", "1", "--no-render", "--out", str(tmp_path / "demo"), "--quiet"]}[command]
    proc = _ocusim(trigger, args)
    assert f"signalled in the import of {trigger}" in proc.stderr, "the hook never fired: " + proc.stderr[-3000:]
    assert proc.returncode == 130, proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("ocusim: interrupted (SIGINT from process "), proc.stderr[-3000:]  # itself
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert not out.exists() and not (tmp_path / "out.jsonl").exists() and not (tmp_path / "demo").exists(), \
        "interrupted before anything was written: nothing is"


# a bare except somewhere while a run is built (not an import the relay knows): the KeyboardInterrupt it swallowed
# is handed to the handlers the run installs next, a stop request
SWALLOWED_THEN_RUN = """
import os, signal, sys, time
from ocusim.interrupts import catch_signals, relay_sigint

signal.signal(signal.SIGINT, signal.default_int_handler)
with relay_sigint() as relay:
    swallowed = False
    try:
        os.kill(os.getpid(), signal.SIGINT)  # the relay takes it and hands it on
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            time.sleep(0.001)
    except:  # noqa: E722 - as numpysane's, mrcal's
        swallowed = True
    assert swallowed, "the relay never handed the SIGINT on"
    got = []
    catch_signals({signal.SIGINT: lambda signum, frame: got.append(signum)})
    deadline = time.monotonic() + 120.0
    while not got and time.monotonic() < deadline:
        time.sleep(0.001)
    print("run's handler got", got, flush=True)
"""


def test_a_sigint_swallowed_while_a_run_is_built_reaches_the_run_s_handlers():
    proc = subprocess.run([sys.executable, "-c", SWALLOWED_THEN_RUN], cwd=ROOT, capture_output=True, text=True,
                          preexec_fn=terminal_signals, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"run's handler got [{int(signal.SIGINT)}]" in proc.stdout, proc.stdout + proc.stderr[-3000:]


def test_a_relayed_signal_whose_number_reads_out_of_range_still_stops_the_command(monkeypatch):
    # Once under load in CI the relay's thread died ("ValueError: signal number out of range" from getsignal of the
    # number sigtimedwait gave) and the Ctrl-C it had taken was lost with every later one: the demo ran on. The
    # kernel's odd siginfo cannot be made on purpose, so the call that returns it is replaced, once.
    import signal as _signal
    import time
    from types import SimpleNamespace

    from ocusim.interrupts import relay_sigint

    real = _signal.sigtimedwait
    calls = []

    def odd_once(sigset, timeout):
        if not calls:
            calls.append(1)
            return SimpleNamespace(si_signo=0, si_pid=0, si_code=0)
        return real(sigset, timeout)

    monkeypatch.setattr(_signal, "sigtimedwait", odd_once)
    old = _signal.signal(_signal.SIGINT, _signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt), relay_sigint():
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                time.sleep(0.01)
        assert calls
    finally:
        _signal.signal(_signal.SIGINT, old)


# A stop handed on while the main thread runs a callback of Python's (here a weakref's, as importlib's module-lock
# clean-up is): the handler's StopSignal raised inside it cannot propagate, and Python printed "Exception ignored in"
# with its traceback and dropped it (CI, once: a SIGHUP while a run was built, the run then started and recorded a
# session). The callback signals this process and waits, inside it, until the relay has handed the signal on.
STOP_IN_A_CALLBACK = """
import os, signal, sys, time, weakref
from ocusim import interrupts

with interrupts.relay_sigint() as relay:
    interrupts.catch_signals({signal.SIGTERM: interrupts.raise_stop()})

    class Obj:
        pass

    def cb(_):
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not relay.relayed:
            time.sleep(0.001)
        end = time.monotonic() + 0.5  # handed on: its StopSignal is raised within this wait, inside the callback
        while time.monotonic() < end:
            time.sleep(0.001)

    o = Obj()
    r = weakref.ref(o, cb)
    try:
        del o  # the callback runs here
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            time.sleep(0.01)
        print("not stopped")
    except interrupts.StopSignal as e:
        print("stopped by", e.signum)
"""


def test_a_stop_raised_inside_a_callback_python_runs_is_raised_again_after_it():
    proc = subprocess.run([sys.executable, "-c", STOP_IN_A_CALLBACK], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == f"stopped by {int(signal.SIGTERM)}", proc.stdout + proc.stderr[-3000:]
    assert "Exception ignored" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
