"""A run's lifecycle (STYLE.md, From iMSTK / SOFA): open the stages in order, run the loop as fast as possible or
paced to the wall clock, stop on a request at a tick's end, close the stages in reverse order, and say what happened.

Stopping is a request, never an exception through the loop: a stage (the window closed, an exercise's end) calls
``sim.request_stop(reason)``; Ctrl-C, SIGTERM and SIGHUP do the same through signal handlers installed for the run
(in the main thread), so every stage closes normally and its files are complete. ``stopped_by`` is ``interrupt``,
``terminated``, ``hangup`` or the stage's reason; ``None`` when the run went to its end. A signal that stopped the run
names its sender in ``stop_sender`` where the command's signal relay learnt it (``ocusim.interrupts``: another
process's ``kill``, not a terminal's Ctrl-C). Before the run (while its stages are built) and after it, the command's
own handlers take the signals (``ocusim.cli``: ``KeyboardInterrupt``, ``ocusim.interrupts.StopSignal``).
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ocusim.interrupts import catch_signals, restore_signals, sender_of
from ocusim.loop import Loop, StageTiming
from ocusim.state import SimState

__all__ = ["SIGNAL_REASONS", "Session", "SessionResult", "signal_of"]

# signal -> the stop reason it gives (and the command's exit code: 128 + the signal's number)
SIGNAL_REASONS = {signal.SIGINT: "interrupt", signal.SIGTERM: "terminated", signal.SIGHUP: "hangup"}


def signal_of(stopped_by: str | None) -> int | None:
    """The signal a run's stop reason names (:data:`SIGNAL_REASONS`), or None for one no signal gave."""
    return next((sig for sig, reason in SIGNAL_REASONS.items() if reason == stopped_by), None)


@dataclass
class SessionResult:
    """What a run did.

    Attributes:
        simulated_s: simulated time covered, s. ticks: base ticks run. wall_s: wall time of the loop, s.
        stopped_by: why it ended early (see the module docstring), None if it ran to its end.
        timings: each stage's wall time. behind_s: with pacing, how far simulated time fell behind the wall clock at
            worst, s (0 when it kept real time).
        stop_sender: the process that sent the signal that stopped the run (``ocusim.interrupts.describe_sender``:
            ``"process 1234 (kill -TERM 1234)"``), None when no signal stopped it or its sender is not known (a
            terminal's Ctrl-C, no signal relay).
    """

    simulated_s: float
    ticks: int
    wall_s: float
    stopped_by: str | None
    timings: list[StageTiming] = field(default_factory=list)
    behind_s: float = 0.0
    stop_sender: str | None = None


class Session:
    """Runs the stages of a mode over one loop.

    Args:
        loop: the loop with its stages registered (in run order).
        sim: the shared state.
        paced: hold simulated time to the wall clock (never ahead of it); else as fast as the machine goes.
        mode, source: named in the ``run_start`` event.

    The run's first event is ``run_start``, its last ``run_end`` (added before the stages close, so the recorder
    writes it).
    """

    def __init__(self, loop: Loop, sim: SimState, paced: bool = False, mode: str = "", source: str = ""):
        self.loop, self.sim, self.paced, self.mode, self.source = loop, sim, paced, mode, source
        self._opened: list = []

    def open(self) -> None:
        """Open every stage in order; if one fails, close those already open (in reverse) and re-raise."""
        try:
            for stage in self.loop.stages:
                opener = getattr(stage, "open", None)
                if opener is not None:
                    opener(self.sim)
                self._opened.append(stage)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Close the opened stages in reverse order; every one is closed even if another's close fails (the first
        failure is re-raised after)."""
        failure = None
        while self._opened:
            stage = self._opened.pop()
            closer = getattr(stage, "close", None)
            if closer is None:
                continue
            try:
                closer()
            except BaseException as e:  # noqa: BLE001 - keep closing the rest, then report
                failure = failure or e
        if failure is not None:
            raise failure

    def run(self, duration_s: float, progress: Callable[[float, float], None] | None = None,
            pace: Callable[[int], None] | None = None, on_open: Callable[[], None] | None = None) -> SessionResult:
        """Open, run ``duration_s`` simulated seconds (or until a stop request), close.

        Args:
            duration_s: simulated seconds.
            progress: called with (simulated s, total s) about 50 times a simulated second.
            pace: called after every base tick with its index, instead of the session's own pacing (a live run's
                governor: ``ocusim.pacing``).
            on_open: called once every stage is open, just before the first tick (where a live run starts its
                clock).
        """
        base = self.loop.base_hz
        ticks = int(round(duration_s * base))
        every = max(base // 50, 1)
        behind = 0.0
        start = time.perf_counter()

        def on_tick(k: int) -> None:
            nonlocal behind
            if pace is not None:
                pace(k)
            if (k + 1) % every:
                return
            simulated = (k + 1) / base
            if progress is not None:
                progress(simulated, duration_s)
            if self.paced:
                ahead = simulated - (time.perf_counter() - start)
                if ahead > 0:
                    time.sleep(ahead)
                else:
                    behind = max(behind, -ahead)

        sim = self.sim
        with _StopOnSignals(sim) as signals:
            sim.events.add(self.loop.t, "run_start", mode=self.mode, source=self.source)
            self.open()
            try:
                if on_open is not None:
                    on_open()
                start = time.perf_counter()
                done = self.loop.run(ticks, sim, on_tick)
                sim.events.add(self.loop.t, "run_end", stopped_by=sim.stop_reason, simulated_s=self.loop.t)
            finally:
                self.close()
        sender = signals.sender if sim.stop_reason is not None and sim.stop_reason == signals.reason else None
        return SessionResult(simulated_s=self.loop.t, ticks=done, wall_s=time.perf_counter() - start,
                             stopped_by=sim.stop_reason, timings=self.loop.timings(), behind_s=behind,
                             stop_sender=sender)


class _StopOnSignals:
    """While active (main thread only), SIGINT, SIGTERM and SIGHUP request a stop instead of raising; one the
    process was started ignoring stays ignored (``ocusim.interrupts.catch_signals``). The first signal's reason and
    sender (``ocusim.interrupts.sender_of``) are kept: ``reason``, ``sender``."""

    def __init__(self, sim: SimState):
        self.sim = sim
        self._old: dict = {}
        self.reason: str | None = None
        self.sender: str | None = None

    def __enter__(self) -> _StopOnSignals:
        if threading.current_thread() is threading.main_thread():
            self._old = catch_signals(dict.fromkeys(SIGNAL_REASONS, self._on_signal))
        return self

    def _on_signal(self, signum: int, frame: object = None) -> None:
        reason = SIGNAL_REASONS[signum]
        if self.reason is None:
            self.reason, self.sender = reason, sender_of(signum)
        self.sim.request_stop(reason)

    def __exit__(self, *exc: object) -> None:
        restore_signals(self._old)
