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

from tracking.errors import TrackingError

__all__ = ["CameraSources", "CaptureError", "LiveFrame", "SyncStats"]


class CaptureError(TrackingError, RuntimeError):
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


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def _why_not_opened(source: str) -> str:
    """Why OpenCV could not open a source, where the file system tells (a missing file, a folder), as the rest of
    the one-line error (empty where it does not: a device, a file OpenCV cannot decode)."""
    import re
    from pathlib import Path

    if source.isdigit():
        # on Linux a device number is /dev/videoN (V4L2): the devices there are named, so a wrong number shows
        import sys

        if not sys.platform.startswith("linux"):
            return ""
        n = int(source)
        devices = sorted(int(d.name[5:]) for d in Path("/dev").glob("video*") if d.name[5:].isdigit())
        if not devices:
            return ": no video device on this machine (no /dev/video*): is a camera plugged in?"
        if n not in devices:
            return f": no /dev/video{n} (this machine's: {', '.join(f'/dev/video{d}' for d in devices)})"
        import os

        if not os.access(f"/dev/video{n}", os.R_OK | os.W_OK):
            return f": /dev/video{n} is there, but not for this user (no permission: in the 'video' group?)"
        return f" (/dev/video{n} is there: another program may hold it, or it is not a capture device)"
    if "://" in source:
        return ""
    path = Path(source)
    if path.is_dir():
        try:
            images = sorted(p.name for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        except OSError as e:
            return f": a folder that cannot be read ({e.strerror or e})"
        if not images:
            return (f": a folder with no images ({', '.join(IMAGE_SUFFIXES)}); name a device number, a video file or "
                    "a numbered image sequence (DIR/%06d.png)")
        m = re.fullmatch(r"(.*?)(\d+)(\.[^.]+)", images[0])
        pattern = (str(path / f"{m.group(1).replace('%', '%%')}%0{len(m.group(2))}d{m.group(3)}") if m
                   else str(path / "%06d.png"))
        from mechanical.settings import plural

        return (f": a folder ({plural(len(images), 'image')}); OpenCV reads numbered images as a sequence named by "
                f"a pattern, e.g. {pattern!r}")
    if _is_sequence(source):
        return ": no image of that numbered sequence (OpenCV looks for the first among numbers 0 to 4)"
    if path.exists():  # a file (its name may hold a % too)
        return ": OpenCV cannot read it as a video"
    return ": no such file (a device number, a video file or a numbered image sequence such as DIR/%06d.png)"


def _is_sequence(source: str) -> bool:
    """Whether OpenCV opens ``source`` as a numbered image sequence (a ``%`` pattern that is not a file itself, nor
    a device number or URL)."""
    from pathlib import Path

    return "%" in source and not source.isdigit() and "://" not in source and not Path(source).exists()


class _stderr_held:
    """File descriptor 2 pointed at a temporary file while the block runs (the C libraries' own lines: FFmpeg's
    ``av_log`` ignores OpenCV's log level); what they wrote is passed on at the end where ``keep`` was set (a source
    that opened), dropped where not (the caller says what went wrong, in one line). It is the process's descriptor:
    another thread's lines while the block runs are held (and passed on or dropped) with them, so sources are opened
    before a run's threads start. Where no temporary file can be made, nothing is held."""

    def __enter__(self):
        import os
        import sys
        import tempfile

        self.keep = False
        self._saved = self._held = None
        try:
            self._held = tempfile.TemporaryFile()
        except OSError:
            return self  # nothing held: the libraries' lines go where they would
        sys.stderr.flush()
        self._saved = os.dup(2)
        os.dup2(self._held.fileno(), 2)
        return self

    def __exit__(self, *exc) -> None:
        import os
        import sys

        if self._held is None:
            return
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._held.seek(0)
        said = self._held.read().decode(errors="replace")
        self._held.close()
        if self.keep and said:
            sys.stderr.write(said)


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
            if not s.strip():
                self.close()
                raise CaptureError(f"camera source {s!r}: empty; name a device number or a video file")
            # OpenCV's own warnings of a source that does not open (its backends tried in turn) are not printed: the
            # error below says which source, in one line
            level = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
            try:
                with _stderr_held() as said:  # FFmpeg's own log (an image sequence not found) too
                    cap = cv2.VideoCapture(int(s) if s.isdigit() else s)
                    said.keep = cap.isOpened()
            finally:
                cv2.utils.logging.setLogLevel(level)
            if not cap.isOpened():
                self.close()
                raise CaptureError(f"camera source {s!r}: cannot be opened{_why_not_opened(s)}")
            self.caps.append(cap)
        self.stats = SyncStats()
        self.ended: str | None = None  # which source ended the sets, where one did (frames())
        self._first: tuple[list[np.ndarray], list[float]] | None = None
        # a numbered image sequence has no time of its own (FFmpeg gives it 25 fps): its frames are stamped at the
        # run's rate (set_rate), the n-th at n / rate
        self.timeless = [_is_sequence(s) for s in sources]
        self._hz: float | None = None
        self._grabbed = [0] * len(sources)

    @property
    def rate_hz(self) -> float:
        """The sources' own frame rate (``CAP_PROP_FPS`` of the first), Hz; 0 where the source does not say, or is
        a numbered image sequence (whose 25 fps is FFmpeg's default, not a rate of the images)."""
        import cv2

        if not self.caps or self.timeless[0]:
            return 0.0
        fps = float(self.caps[0].get(cv2.CAP_PROP_FPS))
        return fps if fps > 0 and fps == fps else 0.0

    def set_rate(self, hz: float) -> None:
        """The rate the run reads the sources at, Hz: an image sequence's n-th frame (from 0) is stamped at
        ``n / hz`` (other sources keep their own capture times)."""
        if not (hz > 0 and hz == hz and hz != float("inf")):
            raise ValueError(f"hz = {hz}: must be > 0 and finite")
        self._hz = float(hz)

    def _grab(self) -> list[bool]:
        grabbed = [cap.grab() for cap in self.caps]
        self._grabbed = [n + ok for n, ok in zip(self._grabbed, grabbed, strict=True)]
        return grabbed

    def check_first(self) -> None:
        """Read every source's first frame now and check it (decoded, of the size its camera model expects), so that
        a source that cannot serve the rig is refused before anything is written; :meth:`frames` passes this first
        set on as its first.

        Raises:
            CaptureError: a source that gives no frame, one that cannot be decoded or is of another size (named).
        """
        if self._first is not None:
            return
        for c, (source, cap) in enumerate(zip(self.sources, self.caps, strict=True)):
            if not cap.grab():
                raise CaptureError(f"camera source {source!r}: gives no frame")
            self._grabbed[c] += 1
        self._first = self._retrieve()

    def _retrieve(self) -> tuple[list[np.ndarray], list[float]]:
        """The grabbed set decoded, grey, each frame's size checked: images (H, W) and capture times, ms."""
        import cv2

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
            if self.timeless[c] and self._hz is not None:
                times.append((self._grabbed[c] - 1) * 1000.0 / self._hz)
            else:
                times.append(float(cap.get(cv2.CAP_PROP_POS_MSEC)))
        return images, times

    def frames(self, limit: int | None = None) -> Iterator[LiveFrame]:
        """Synchronised exposure sets, until a source ends or ``limit`` sets were passed on (the first the one
        :meth:`check_first` read, where it was called)."""
        index = 0
        while limit is None or self.stats.synced < limit:
            if self._first is not None:
                (images, times), self._first = self._first, None
                # read before the rate was set: an image sequence's first frame is at 0
                times = [0.0 if self.timeless[c] and self._hz is not None else t for c, t in enumerate(times)]
            elif not all(grabbed := self._grab()):
                lost = [self.sources[c] for c, ok in enumerate(grabbed) if not ok]
                self.ended = (f"camera source{'s' if len(lost) > 1 else ''} {', '.join(repr(s) for s in lost)} gave "
                              f"no frame after {self.stats.read} sets (the end of a file, or a device gone)")
                return
            else:
                images, times = self._retrieve()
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
        self._first = None
