"""Tracking as a stage: each exposure's spots (what the cameras' DSPs send) into LED positions and poses, with an
event when an LED or an instrument is lost and when it is found again."""

from __future__ import annotations

from ocusim.loop import Tick
from ocusim.state import SimState
from tracking.tracker import Tracker

__all__ = ["TrackingStage"]


class TrackingStage:
    """Tracks ``sim.exposure`` into ``sim.tracked`` (a ``tracking.TrackedFrame``, rig frame, mm).

    A tick without an exposure (a recording's frame that holds no message: a live session's first ticks, before the
    cameras sent anything, or a lost chunk) tracks nothing: ``sim.tracked`` is None, as a replay skips that frame.
    """

    name = "tracking"

    def __init__(self, tracker: Tracker):
        self.tracker = tracker
        self._lost: dict[str, float] = {}

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        exp = sim.exposure
        if exp is None:
            sim.tracked = None
            return
        tracked = self.tracker.track(exp.frame, exp.t, exp.spots)
        sim.tracked = tracked
        for name, p in tracked.leds.items():
            lost = name in self._lost
            if p is None and not lost:
                self._lost[name] = exp.t
                sim.events.add(exp.t, "tracking_lost", what=name)
            elif p is not None and lost:
                sim.events.add(exp.t, "tracking_recovered", what=name, lost_s=exp.t - self._lost.pop(name))

    def close(self) -> None:
        pass
