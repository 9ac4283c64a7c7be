"""The tracking error against a twin's truth, kept beside the run (only a twin has truth; nothing else needs it)."""

from __future__ import annotations

import numpy as np

from ocusim.loop import Tick
from ocusim.state import SimState
from tracking.replay import TruthError

__all__ = ["TruthScoreStage"]


class TruthScoreStage:
    """After tracking, at the camera rate: the error of ``sim.tracked`` against ``sim.truth``, and which camera saw
    which LED.

    Attributes:
        error: the accumulated error (``tracking.replay.TruthError``).
        visible_counts: LED name -> per-camera count of exposures in which that camera saw it.
    """

    name = "truth"

    def __init__(self, n_cameras: int):
        self.n_cameras = n_cameras
        self.error = TruthError()
        self.visible_counts: dict[str, np.ndarray] = {}

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        truth = sim.truth
        for name in truth.leds:
            counts = self.visible_counts.setdefault(name, np.zeros(self.n_cameras, dtype=int))
            for camera in truth.visible.get(name, ()):
                counts[camera] += 1
        # a live session has the channel but no truth in it (its host never knows where the LEDs are): no error
        if sim.tracked is not None and truth.leds:
            self.error.add(sim.tracked, truth.leds)

    def close(self) -> None:
        pass
