"""Commands started as a person would start them, and signalled once they run: shared by the tests of Ctrl-C and
of a run's end (``test_cli``, ``test_run_output``, ``test_run_ends``)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

# ocusim as started from a terminal, SIGINT at Python's default (KeyboardInterrupt) whatever the test runner's: a
# runner started in the background of a script inherits SIGINT ignored, and so would every child.
TERMINAL_SIGINT = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler)"
OCUSIM_TTY = [sys.executable, "-c", f"{TERMINAL_SIGINT}; import runpy; "
                          "runpy.run_module('ocusim', run_name='__main__', alter_sys=True)"]


def terminal_signals() -> None:
    """A child's ``preexec_fn``: SIGINT and SIGHUP at their defaults, as a terminal starts a command, whatever the
    test runner ignores (a runner started in a script's background inherits SIGINT ignored, one started by
    ``nohup`` SIGHUP, and ocusim rightly keeps a signal it was started ignoring ignored: a test that sends one
    must start its child as a terminal would)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def signal_when(proc: subprocess.Popen, ready, never: str, poll_s: float = 0.05, settle_s: float = 0.0,
                before=None, signum: int = signal.SIGINT, wait_s: float = 240.0, end_s: float = 120.0):
    """Send ``proc`` one ``signum`` as soon as ``ready()`` returns something true (polled every ``poll_s``, for
    ``wait_s`` at most: ``never`` says what never came), ``settle_s`` later and after ``before(proc)``; then wait
    ``end_s`` at most for it to end (killed if it has not). Returns (stdout, stderr, what ``ready`` returned)."""
    try:
        deadline = time.monotonic() + wait_s
        while not (seen := ready()):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, never
            time.sleep(poll_s)
        if settle_s:
            time.sleep(settle_s)
        if before is not None:
            before(proc)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=end_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return out, err, seen
