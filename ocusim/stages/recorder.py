"""The recorder stage: each exposure, the truth (with a twin), the controls' changes and the events, into the run's
MCAP file (DESIGN.md, Session file), and the tracked poses line by line into ``poses.jsonl``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import IO

from ocusim.loop import Tick
from ocusim.recording import CONTROLS_TOPIC, EVENTS_TOPIC
from ocusim.state import SimState
from tracking.stream import StreamWriter

__all__ = ["PosesStage", "RecorderStage"]


class RecorderStage:
    """Writes ``sim.exposure`` (spots, raw frames, the truth), then every control change and event not yet written.

    When the stage closes (also after a stop or a failure) it writes what is still pending (the run's last changes
    and events) and finishes the file.
    """

    name = "recorder"

    def __init__(self, writer: StreamWriter):
        self.writer = writer
        self.frames = 0
        self._controls = 0
        self._events = 0
        self._sim: SimState | None = None

    def open(self, sim: SimState) -> None:
        self._sim = sim

    def run(self, tick: Tick, sim: SimState) -> None:
        w = self.writer
        exp = sim.exposure
        if exp is not None and exp.frame >= self.frames:
            truth = None if sim.truth is None or not sim.truth.leds else (sim.truth.leds, sim.truth.visible)
            w.exposure(exp.frame, exp.t, exp.spots, exp.images, truth)
            self.frames = exp.frame + 1
        self._flush(sim)

    def _flush(self, sim: SimState) -> None:
        w = self.writer
        for change in sim.controls.changes[self._controls:]:
            w.message(CONTROLS_TOPIC, change.t, change.to_json())
        self._controls = len(sim.controls.changes)
        for event in sim.events.since(self._events):
            w.message(EVENTS_TOPIC, event.t, event.to_json())
        self._events = len(sim.events)

    def close(self) -> None:
        try:
            if self._sim is not None and not self.writer.closed:
                self._flush(self._sim)
        finally:
            self.writer.close()


class PosesStage:
    """Writes each tracked exposure as one line of ``poses.jsonl`` (the replay output of DESIGN.md) as it goes,
    flushed at least once a wall-clock second, so a killed run leaves every line up to its last second."""

    name = "poses"

    def __init__(self, path: Path):
        self.path = Path(path)
        self._file: IO[str] | None = None
        self._flushed = 0.0
        self.lines = 0

    def open(self, sim: SimState) -> None:
        self._file = open(self.path, "w")  # noqa: SIM115 - closed in close()
        self._flushed = time.monotonic()

    def run(self, tick: Tick, sim: SimState) -> None:
        tracked = sim.tracked
        if tracked is None or sim.exposure is None or tracked.frame != sim.exposure.frame:
            return
        self._file.write(json.dumps(tracked.to_json(), separators=(",", ":")) + "\n")
        self.lines += 1
        now = time.monotonic()
        if now - self._flushed >= 1.0:
            self._file.flush()
            self._flushed = now

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
