"""Real time for a live run: the loop held to the wall clock, and what it does when it cannot keep up.

:class:`Governor` is called after every base tick (``Session.run``'s ``pace``). Ahead of the wall clock, it sleeps
(to the next tick's time: an input never waits for a coarse sleep). Behind it by more than :data:`BEHIND_S`, over a
window of :data:`WINDOW_S` of wall time, it degrades, one step a window, in this order, and says so each time (an
event, the trainee's overlay line and ``notes``):

1. the view drops frames: its rate halves, stopping at :data:`SPEC_VIEW_HZ` on the way down where the configured
   rate is above it (30 -> 20 -> 15 -> 7.5 Hz: a machine that can draw 20 frames a second keeps the view at the rate
   the simulator is specified for, instead of falling from 30 to 15 at once; never below :data:`MIN_VIEW_HZ`);
2. the tissue steps at half its rate with twice the step, then a quarter (``ocusim.stages.tissue_rate``: only an
   implicit integrator, which stays stable there);
3. nothing left to shed: the clock is set back by the lag (``behind_real_time``, naming the slowest stage), so that
   simulated time runs slower than the wall clock, visibly, instead of falling further behind in silence.

The decisions depend on the wall clock, so they are events of the session, replayed from the file, never
recomputed.
"""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["BEHIND_S", "MIN_VIEW_HZ", "SPEC_VIEW_HZ", "WINDOW_S", "Governor", "view_rates"]

BEHIND_S = 0.05  # behind the wall clock by more than this at the end of a window: degrade one step
WINDOW_S = 1.0
MIN_VIEW_HZ = 7.0
SPEC_VIEW_HZ = 20.0  # the view's rate the simulator is specified for (issue 15: "the view at >= 20 Hz")
GRACE_S = 0.5  # the first half second (caches warming, the first frames) is not judged


def view_rates(view_hz: float) -> list[float]:
    """The view's rates, Hz, from the configured ``view_hz`` down, one a degradation step: halving, with
    :data:`SPEC_VIEW_HZ` on the way where ``view_hz`` is above it, none below :data:`MIN_VIEW_HZ` (30 Hz: 30, 20, 15,
    7.5)."""
    rates = []
    hz = float(view_hz)
    while hz >= MIN_VIEW_HZ:
        rates.append(hz)
        hz /= 2
    if view_hz > SPEC_VIEW_HZ:
        rates.append(SPEC_VIEW_HZ)
    return sorted(set(rates), reverse=True)


class Governor:
    """Holds the loop to the wall clock and degrades visibly (see the module docstring).

    Args:
        loop: the run's loop (base rate, per-stage timings). sim: the shared state (events).
        view: the live view stage (``ocusim.stages.live_view.LiveViewStage``) or None.
        tissue: the tissue's rate stage (``ocusim.stages.tissue_rate.TissueRateStage``) or None.
        view_hz: the view's configured rate. say: called with each line the trainee is shown.
    """

    def __init__(self, loop, sim, view=None, tissue=None, view_hz: float = 30.0,
                 say: Callable[[str], None] | None = None):
        self.loop, self.sim, self.view, self.tissue, self.view_hz = loop, sim, view, tissue, view_hz
        self.say = say or (lambda line: None)
        self.start: float | None = None
        self.notes: list[str] = []
        self.behind_s = 0.0  # the worst lag seen, s
        self.last_lag_s = 0.0  # the lag at the last tick, s (0 while ahead of the wall clock)
        self.set_back_s = 0.0  # the wall-clock time given up (simulated time ran slower by this much)
        self._window_end = 0.0
        self._totals: dict[str, float] = {}
        self.view_dropped_reported = 0

    def begin(self) -> None:
        """Start the clock (just before the first tick)."""
        self.start = time.perf_counter()
        self._window_end = self.start + GRACE_S

    def __call__(self, k: int) -> None:
        if self.start is None:
            self.begin()
        base = self.loop.base_hz
        simulated = (k + 1) / base
        now = time.perf_counter()
        ahead = simulated - (now - self.start)
        self.last_lag_s = max(-ahead, 0.0)
        if ahead > 0.0005:
            time.sleep(ahead)
            return
        lag = -ahead
        self.behind_s = max(self.behind_s, lag)
        if now < self._window_end:
            return
        self._window_end = now + WINDOW_S
        if lag > BEHIND_S:
            self._degrade(k + 1, lag)
        self._totals = {t.name: t.total_s for t in self.loop.timings()}
        if self.view is not None and self.view.dropped > self.view_dropped_reported:
            self.view_dropped_reported = self.view.dropped

    def _slowest(self) -> str:
        now = {t.name: t.total_s for t in self.loop.timings()}
        spent = {name: now[name] - self._totals.get(name, 0.0) for name in now}
        return max(spent, key=spent.get) if spent else "?"

    def _tell(self, line: str) -> None:
        self.notes.append(line)
        if self.view is not None:
            self.view.overlay = line
        self.say(line)

    def _degrade(self, tick: int, lag: float) -> None:
        t = tick / self.loop.base_hz
        slowest = self._slowest()
        view = self.view
        lower = [hz for hz in view_rates(self.view_hz) if hz < self.view_hz / view.stride - 1e-9] \
            if view is not None else []
        if lower:
            hz = lower[0]
            view.stride = self.view_hz / hz  # 1.5 for 20 Hz of 30: the view's frames are due by simulated time
            self.sim.events.add(t, "view_degraded", view_hz=hz, dropped=view.dropped,
                                reason=f"{lag * 1000:.0f} ms behind real time ({slowest} the slowest stage)")
            self._tell(f"behind real time ({slowest}): view at {hz:g} Hz")
            return
        if self.tissue is not None and self.tissue.can_lower:
            div = self.tissue.lower(tick, self.sim, reason=f"{lag * 1000:.0f} ms behind real time ({slowest})")
            self._tell(f"behind real time ({slowest}): tissue at {self.loop.base_hz / div:g} Hz")
            return
        self.sim.events.add(t, "behind_real_time", behind_s=lag, stage=slowest)
        self.start += lag  # give the lag up: simulated time runs slower than the wall clock, and says so
        self.set_back_s += lag
        self._tell(f"SLOWER THAN REAL TIME: {self.set_back_s:.1f} s lost ({slowest})")

    def lowest_steps(self) -> str:
        """What the run was degraded to, in words (for the line that says the machine did not keep real time)."""
        parts = []
        if self.view is not None:
            parts.append(f"the view at {self.view_hz / self.view.stride:g} Hz")
        if self.tissue is not None:
            parts.append(f"the tissue at {self.loop.base_hz / self.tissue.divisor:g} Hz")
        return " and ".join(parts) or "nothing left to shed"

    def verdict(self, simulated_s: float, wall_s: float) -> str | None:
        """None when the run kept real time (within :data:`BEHIND_S` at its end, with no time given up); else the
        line that says it did not, and by how much (``wall_s``: the loop's wall time, s): even at its lowest steps,
        or, for a run that ended behind before the governor had shed every step (it sheds one a wall-clock second),
        with the steps it had reached. Judged by the lag at the last tick (the stages' close after it, a tracking
        worker's or a window's, is no lag of the loop's)."""
        behind = self.last_lag_s
        if self.set_back_s <= 0.0 and behind <= BEHIND_S:
            return None
        took = (f"{simulated_s:.2f} s simulated took {wall_s:.2f} s of wall clock ({simulated_s / wall_s:.2f} of "
                f"real time")
        if self.set_back_s > 0.0:
            return (f"this machine did not keep real time even with {self.lowest_steps()}: {took}; "
                    f"{self.set_back_s:.2f} s given up, each time a behind_real_time event)")
        return (f"this machine did not keep real time: {took}), {behind:.2f} s behind at the end, with "
                f"{self.lowest_steps()} (the governor sheds a step each second it is behind; the run ended first)")
