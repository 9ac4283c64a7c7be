"""The fixed-timestep loop (DESIGN.md, The loop).

The loop ticks at a base rate (the physics rate). Stages are registered in order, each with its own rate at or below
the base rate; at every tick the stages that are due run in registration order. A stage of rate r runs at tick k when
``floor(k r / base)`` advances, so rates need not divide the base rate and the schedule is exact in integers. Each
stage keeps its own timing. Nothing here reads a clock to decide what runs: given the same inputs and seed, a run
is the same. A stop requested through the shared state (``sim.stopping``) ends the run at the end of the tick.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Protocol

__all__ = ["Loop", "Stage", "StageTiming", "Tick", "Unclosed"]


class Stage(Protocol):
    """One stage of the loop.

    ``open(sim)`` once before the first tick (acquire what the stage needs), ``run(tick, sim)`` each time it is due
    (read and write the shared :class:`ocusim.state.SimState`), ``close()`` once after the last tick, also when the
    run failed or was stopped. The session opens stages in order and closes them in reverse.
    """

    name: str

    def open(self, sim: Any) -> None: ...

    def run(self, tick: Tick, sim: Any) -> None: ...

    def close(self) -> None: ...


class Unclosed:
    """``stage`` run as it is, under its name, with its ``close()`` left out: the replay of a run cut off (killed)
    before it closed the stage, so that what closing writes (a laser exercise's score, an exercise's end) is not
    added where the recording never had it."""

    def __init__(self, stage: Stage):
        self.stage, self.name = stage, stage.name

    def open(self, sim: Any) -> None:
        self.stage.open(sim)

    def run(self, tick: Tick, sim: Any) -> None:
        self.stage.run(tick, sim)

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class Tick:
    """When a stage runs: base tick index, simulated time (s), the stage's own call index and step (s)."""

    index: int
    t: float
    call: int
    dt: float


@dataclass
class StageTiming:
    """Wall time a stage spent: calls, total and worst seconds."""

    name: str
    rate_hz: float
    calls: int = 0
    total_s: float = 0.0
    max_s: float = 0.0

    @property
    def mean_ms(self) -> float:
        """Mean wall time per call, ms."""
        return 1000.0 * self.total_s / self.calls if self.calls else 0.0


@dataclass
class _Entry:
    stage: Stage
    ratio: Fraction
    timing: StageTiming
    dt: float
    calls: int = 0

    def __post_init__(self) -> None:
        # ratio's integers: floor(k * ratio) is (k * num) // den exactly; the Fraction's own arithmetic cost 4.8 us
        # a stage and tick against 0.28 us so (load 1.2), some 0.04 of a core for a live run's 9 stages at 1 kHz
        self.num, self.den = self.ratio.numerator, self.ratio.denominator


@dataclass
class Loop:
    """A fixed-timestep loop at ``base_hz`` ticks per second of simulated time."""

    base_hz: int
    _entries: list[_Entry] = field(default_factory=list)
    tick_index: int = 0

    def __post_init__(self):
        if isinstance(self.base_hz, bool) or not isinstance(self.base_hz, int) or self.base_hz <= 0:
            raise ValueError(f"base_hz = {self.base_hz!r}: must be a positive integer")

    def add(self, stage: Stage, rate_hz: float) -> None:
        """Register ``stage`` to run ``rate_hz`` times per simulated second (0 < rate_hz <= base_hz)."""
        ratio = Fraction(rate_hz).limit_denominator(1_000_000) / self.base_hz
        if not 0 < ratio <= 1:
            raise ValueError(f"stage {stage.name!r}: rate {rate_hz} Hz must be in (0, {self.base_hz}] Hz")
        if any(e.stage.name == stage.name for e in self._entries):
            raise ValueError(f"stage {stage.name!r} is registered twice")
        self._entries.append(_Entry(stage, ratio, StageTiming(stage.name, float(rate_hz)),
                                    float(1 / (ratio * self.base_hz))))

    def replace(self, name: str, stage: Stage) -> None:
        """Put ``stage`` in the place (and at the rate) of the stage named ``name`` (a live run wraps the stages a
        mode built: the tissue at a rate its pacing may lower, the recorder with checksums).

        Raises:
            KeyError: no stage of that name.
        """
        for e in self._entries:
            if e.stage.name == name:
                e.stage = stage
                return
        raise KeyError(f"no stage {name!r} (stages: {', '.join(e.stage.name for e in self._entries)})")

    @property
    def stages(self) -> list[Stage]:
        """The stages in registration (and run) order."""
        return [e.stage for e in self._entries]

    @property
    def t(self) -> float:
        """Simulated time of the next tick, s."""
        return self.tick_index / self.base_hz

    def run(self, ticks: int, sim: Any, on_tick: Callable[[int], None] | None = None) -> int:
        """Run up to ``ticks`` base ticks; ``on_tick(k)`` is called after each (for progress and pacing).

        Returns:
            The ticks run: fewer than ``ticks`` when a stage (or ``on_tick``) asked to stop (``sim.stopping``).
        """
        done = 0
        for _ in range(ticks):
            k = self.tick_index
            t = k / self.base_hz
            for e in self._entries:
                if k and (k * e.num) // e.den == ((k - 1) * e.num) // e.den:
                    continue  # not due
                start = time.perf_counter()
                e.stage.run(Tick(index=k, t=t, call=e.calls, dt=e.dt), sim)
                spent = time.perf_counter() - start
                e.calls += 1
                e.timing.calls += 1
                e.timing.total_s += spent
                e.timing.max_s = max(e.timing.max_s, spent)
            self.tick_index += 1
            done += 1
            if on_tick is not None:
                on_tick(k)
            if getattr(sim, "stopping", False):
                break
        return done

    def timings(self) -> list[StageTiming]:
        """Per-stage timings, in registration order."""
        return [e.timing for e in self._entries]
