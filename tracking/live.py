"""Live input: one OpenCV ``VideoCapture`` per camera, with a software synchronisation check.

The rig's cameras are meant to be hardware-synchronised; over USB or from files there is no such guarantee, so each
exposure set is grabbed from every camera first (``grab`` is cheap and brings the exposures close in time), then
decoded, and the capture timestamps (``CAP_PROP_POS_MSEC``) are compared: a set whose timestamps spread by more than
the tolerance is out of sync, counted, and not passed on as one exposure.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


class CaptureError(RuntimeError):
    """A camera source that cannot be opened or read; the message names it."""


@dataclass
class LiveFrame:
    """One synchronised exposure set: grey images (H, W) per camera and their capture times (ms)."""

    index: int
    images: list[np.ndarray]
    times_ms: list[float]


@dataclass
class SyncStats:
    """Exposure sets read, passed on, and dropped for being out of sync."""

    read: int = 0
    synced: int = 0
    out_of_sync: int = 0
    worst_spread_ms: float = 0.0


class CameraSources:
    """The cameras as OpenCV capture sources (device numbers or video files/URLs), in camera order.

    Args:
        sources: one per camera: ``"0"`` opens device 0, anything else is passed to ``cv2.VideoCapture`` as a path.
        sizes: the (width, height) the rig's camera models expect, per camera; a frame of another size is an error.
        sync_tolerance_ms: the largest spread of capture times within one exposure set, ms.
    """

    def __init__(self, sources: list[str], sizes: list[tuple[int, int]], sync_tolerance_ms: float = 1.0):
        import cv2

        if len(sources) != len(sizes):
            raise CaptureError(f"{len(sources)} camera sources for a rig of {len(sizes)} cameras")
        self.sources, self.sizes, self.tolerance = sources, sizes, sync_tolerance_ms
        self.caps = []
        for s in sources:
            cap = cv2.VideoCapture(int(s) if s.isdigit() else s)
            if not cap.isOpened():
                self.close()
                raise CaptureError(f"camera source {s!r}: cannot be opened")
            self.caps.append(cap)
        self.stats = SyncStats()

    def frames(self, limit: int | None = None) -> Iterator[LiveFrame]:
        """Synchronised exposure sets, until a source ends or ``limit`` sets were passed on."""
        import cv2

        index = 0
        while limit is None or self.stats.synced < limit:
            if not all(cap.grab() for cap in self.caps):
                return
            images, times = [], []
            for c, cap in enumerate(self.caps):
                ok, img = cap.retrieve()
                if not ok or img is None:
                    raise CaptureError(f"camera source {self.sources[c]!r}: a grabbed frame could not be decoded")
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                if (img.shape[1], img.shape[0]) != self.sizes[c]:
                    raise CaptureError(f"camera source {self.sources[c]!r}: frame is {img.shape[1]}x{img.shape[0]}, "
                                       f"the camera model expects {self.sizes[c][0]}x{self.sizes[c][1]}")
                images.append(img)
                times.append(float(cap.get(cv2.CAP_PROP_POS_MSEC)))
            self.stats.read += 1
            spread = max(times) - min(times)
            self.stats.worst_spread_ms = max(self.stats.worst_spread_ms, spread)
            if spread > self.tolerance:
                self.stats.out_of_sync += 1
                continue
            self.stats.synced += 1
            yield LiveFrame(index=index, images=images, times_ms=times)
            index += 1

    def close(self) -> None:
        """Release every capture."""
        for cap in self.caps:
            cap.release()
        self.caps = []


# Search the whole frame this often (exposures) even when every LED is found near where it was, so that an LED that
# comes into view far from the others is found.
FULL_SEARCH_EVERY = 25


def record_live(sources: CameraSources, rig, path, stamp: dict[str, str], limit: int | None = None,
                images_every: int = 0, progress=None) -> int:
    """Detect the spots of every synchronised exposure set and write them as an LED stream.

    Args:
        sources: the opened cameras.
        rig: the rig (its camera models are attached to the stream).
        path: the ``.mcap`` to write.
        stamp: the stream's ``ocusim`` metadata.
        limit: stop after this many exposure sets (None: until a source ends).
        images_every: also store every this many exposures' raw frames (0: none).
        progress: called with the number of exposures written.

    Returns:
        The number of exposures written. On KeyboardInterrupt the file is finished (complete and readable) before
        the interrupt propagates.
    """
    from tracking.spots import detect_spots
    from tracking.stream import StreamWriter

    C = len(rig.cameras)
    previous: list[np.ndarray | None] = [None] * C
    n = 0
    with StreamWriter(path, rig.to_toml(), rig.camera_model_texts(), stamp) as writer:
        for frame in sources.frames(limit):
            t = float(np.mean(frame.times_ms)) / 1000.0
            for c, img in enumerate(frame.images):
                prev = previous[c]
                full = prev is None or len(prev) == 0 or frame.index % FULL_SEARCH_EVERY == 0
                spots = detect_spots(img) if full else detect_spots(img, rois=prev[:, :2])
                previous[c] = spots
                writer.spots(c, frame.index, t, spots)
                if images_every and frame.index % images_every == 0:
                    writer.image(c, frame.index, t, img)
            n += 1
            if progress is not None:
                progress(n)
    return n
