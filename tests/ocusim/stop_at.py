"""A command signalled at a tick it reports, whatever the machine's load: started through ``ocusim.cli.main`` with one
stage's ``run`` patched (as its module is imported: nothing heavy is imported before main, whose signal relay must
come first) to say ``at tick N`` on stderr at the first tick N >= the one asked for and wait there until the run's
stop is requested; the test sends the signal once it reads that line. Shared by the tests of a stopped ``session
replay --check`` and ``record``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.ocusim.procs import terminal_signals

ROOT = Path(__file__).resolve().parents[2]

STOP_AT_TICK = """
import importlib.util, sys, time

MODULE, CLASS, AT = sys.argv.pop(1), sys.argv.pop(1), int(sys.argv.pop(1))

def patch(cls):
    run = cls.run
    fired = []
    def stopping_run(self, tick, sim):
        run(self, tick, sim)
        if tick.index >= AT and not fired:
            fired.append(tick.index)
            print(f"at tick {tick.index}", file=sys.stderr, flush=True)
            deadline = time.monotonic() + 120.0
            while sim.stop_reason is None and time.monotonic() < deadline:
                time.sleep(0.001)
    cls.run = stopping_run

class PatchOnImport:
    def find_spec(self, name, path=None, target=None):
        if name != MODULE:
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        exec_module = spec.loader.exec_module
        def patched(module):
            exec_module(module)
            patch(getattr(module, CLASS))
        spec.loader.exec_module = patched
        return spec

sys.meta_path.insert(0, PatchOnImport())
from ocusim.cli import main
sys.exit(main(sys.argv[1:]))
"""




def signal_at_tick(module: str, cls: str, tick: int, args: list[str], sig: int) -> tuple[int, int, str, str]:
    """Run ``ocusim ARGS`` with ``module.cls``'s run stopping at ``tick`` (the first of its ticks from there), send it
    ``sig`` there; (the tick it stopped at, the exit code, stdout, stderr)."""
    proc = subprocess.Popen([sys.executable, "-c", STOP_AT_TICK, module, cls, str(tick), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=terminal_signals)
    try:
        before = []
        for line in proc.stderr:
            before.append(line)
            if line.startswith("at tick "):
                at = int(line.split()[-1])
                break
        else:
            proc.wait(timeout=60)
            pytest.fail(f"the run ended ({proc.returncode}) before tick {tick}: " + "".join(before)[-3000:])
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return at, proc.returncode, out, "".join(before) + err
