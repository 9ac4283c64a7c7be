"""Live cameras as the run's source: OpenCV capture sources read inside the loop, spots detected each exposure.

Each exposure set is read from the capture sources (``tracking.live.CameraSources``: grab all, then decode, and the
software sync check), and each image's spots are detected around the last exposure's spots (regions of interest),
with a search of the whole frame every :data:`FULL_SEARCH_EVERY` exposures and whenever a camera saw nothing, so
that an LED that comes into view far from the others is found. The exposure's time is the mean capture time. When a
source ends (a video file's end) the stage ends the run (a normal end).
"""

from __future__ import annotations

import numpy as np

from ocusim.loop import Tick
from ocusim.state import Exposure, SimState
from tracking.live import CameraSources

__all__ = ["FULL_SEARCH_EVERY", "LiveCameraStage"]

# Search the whole frame this often (exposures) even when every LED is found near where it was.
FULL_SEARCH_EVERY = 25


class LiveCameraStage:
    """Delivers the next synchronised exposure set of ``sources`` (camera rate).

    Args:
        sources: the opened capture sources (closed when the stage closes).
        images_every: keep every this many exposures' raw frames in the exposure (for the recorder; 0: none).
        limit: stop after this many exposures (None: until a source ends).
    """

    name = "cameras"

    def __init__(self, sources: CameraSources, images_every: int = 0, limit: int | None = None):
        self.sources, self.images_every, self.limit = sources, images_every, limit
        self._frames = None
        self._previous: list[np.ndarray | None] = [None] * len(sources.caps)

    def open(self, sim: SimState) -> None:
        self._frames = self.sources.frames(self.limit)

    def run(self, tick: Tick, sim: SimState) -> None:
        from tracking.spots import detect_spots

        frame = next(self._frames, None)
        if frame is None:
            sim.exposure = None
            sim.end()
            return
        spots = []
        for c, img in enumerate(frame.images):
            prev = self._previous[c]
            full = prev is None or len(prev) == 0 or frame.index % FULL_SEARCH_EVERY == 0
            found = detect_spots(img) if full else detect_spots(img, rois=prev[:, :2])
            self._previous[c] = found
            spots.append(found)
        keep = self.images_every > 0 and frame.index % self.images_every == 0
        sim.exposure = Exposure(frame=frame.index, t=float(np.mean(frame.times_ms)) / 1000.0, spots=spots,
                                images=list(frame.images) if keep else [])
        sim.exposures += 1

    def close(self) -> None:
        self.sources.close()
