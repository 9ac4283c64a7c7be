"""The session: stages opened in order and closed in reverse, also on failure; stops honoured at a tick's end;
signals are stop requests."""

from __future__ import annotations

import os
import signal

import pytest

from ocusim.loop import Loop
from ocusim.session import Session
from ocusim.state import SimState


class Probe:
    def __init__(self, name, log, fail_open=False, fail_run_at=None, stop_at=None, signal_at=None):
        self.name, self.log = name, log
        self.fail_open, self.fail_run_at, self.stop_at, self.signal_at = fail_open, fail_run_at, stop_at, signal_at
        self.ticks = []

    def open(self, sim):
        self.log.append(("open", self.name))
        if self.fail_open:
            raise RuntimeError(f"{self.name} cannot open")

    def run(self, tick, sim):
        self.ticks.append(tick.index)
        if tick.index == self.fail_run_at:
            raise RuntimeError(f"{self.name} failed at {tick.index}")
        if tick.index == self.stop_at:
            sim.request_stop("exercise ended")
        if tick.index == self.signal_at:
            os.kill(os.getpid(), signal.SIGTERM)

    def close(self):
        self.log.append(("close", self.name))


def _session(*stages, base=100):
    loop = Loop(base)
    for s in stages:
        loop.add(s, base)
    return Session(loop, SimState())


def test_opens_in_order_closes_in_reverse_and_runs_to_the_end():
    log = []
    a, b, c = Probe("a", log), Probe("b", log), Probe("c", log)
    result = _session(a, b, c).run(0.1)
    assert log == [("open", "a"), ("open", "b"), ("open", "c"), ("close", "c"), ("close", "b"), ("close", "a")]
    assert result.ticks == 10 and result.stopped_by is None and a.ticks == list(range(10))


def test_a_stop_request_ends_the_run_at_the_end_of_that_tick():
    log = []
    a, b = Probe("a", log, stop_at=4), Probe("b", log)
    s = _session(a, b)
    result = s.run(1.0)
    assert result.stopped_by == "exercise ended" and result.ticks == 5
    assert b.ticks[-1] == 4  # the later stage still ran in the tick where the stop was asked
    assert [e.kind for e in s.sim.events.events] == ["run_start", "run_end"]
    assert s.sim.events.events[-1].data == {"stopped_by": "exercise ended", "simulated_s": 0.05}


def test_a_failing_stage_still_closes_every_stage():
    log = []
    a, b = Probe("a", log), Probe("b", log, fail_run_at=3)
    with pytest.raises(RuntimeError, match="b failed at 3"):
        _session(a, b).run(1.0)
    assert log[-2:] == [("close", "b"), ("close", "a")]


def test_a_stage_that_cannot_open_closes_those_already_open():
    log = []
    a, b, c = Probe("a", log), Probe("b", log, fail_open=True), Probe("c", log)
    with pytest.raises(RuntimeError, match="b cannot open"):
        _session(a, b, c).run(1.0)
    assert log == [("open", "a"), ("open", "b"), ("close", "a")]
    assert c.ticks == []


def test_sigterm_is_a_stop_request_and_the_handler_is_restored():
    before = signal.getsignal(signal.SIGTERM)
    a = Probe("a", [], signal_at=2)
    result = _session(a).run(1.0)
    assert result.stopped_by == "terminated" and result.ticks == 3
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_normal_end_of_the_source_is_not_a_stop():
    class Ends(Probe):
        def run(self, tick, sim):
            super().run(tick, sim)
            if tick.index == 6:
                sim.end()
                sim.request_stop("ignored after the end")

    result = _session(Ends("a", [])).run(1.0)
    assert result.stopped_by is None and result.ticks == 7
