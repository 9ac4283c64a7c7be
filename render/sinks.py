"""Where stereo frames go: numpy (the renderer's own output), a video file, PNG snapshots, a pyglet window.

A frame is ``{"left": (H, W, 3) uint8, "right": (H, W, 3) uint8}``, row 0 at the top, RGB.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from render.errors import SceneError, WindowError


def side_by_side(views: dict[str, np.ndarray], gap_px: int = 0) -> np.ndarray:
    """The pair as one image (H, 2W + gap, 3) uint8, left view on the left (a cross-eyed viewer wants them
    swapped: pass ``{"left": right, "right": left}``).

    Raises:
        SceneError: a missing view, or views of different shapes or not (H, W, 3) uint8.
    """
    for k in ("left", "right"):
        if k not in views:
            raise SceneError(f"views: missing {k!r}")
        v = views[k]
        if v.ndim != 3 or v.shape[2] != 3 or v.dtype != np.uint8:
            raise SceneError(f"views[{k!r}]: shape {v.shape} dtype {v.dtype}, expected (H, W, 3) uint8")
    if views["left"].shape != views["right"].shape:
        raise SceneError(f"views: left {views['left'].shape} and right {views['right'].shape} differ")
    h = views["left"].shape[0]
    gap = np.zeros((h, gap_px, 3), np.uint8)
    return np.concatenate([views["left"], gap, views["right"]], axis=1)


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB image as PNG; returns the path.

    Raises:
        OSError: the file could not be written.
    """
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[:, :, ::-1])):
        raise OSError(f"{path}: could not write PNG")
    return path


def read_png(path: Path) -> np.ndarray:
    """Read a PNG as (H, W, 3) uint8 RGB.

    Raises:
        FileNotFoundError: no such file or not an image.
    """
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"{path}: no such image")
    return img[:, :, ::-1].copy()


# Matroska (RFC 9559, over EBML: RFC 8794) element IDs, as written: the ID's own length marker included.
_EBML, _EBML_VERSION, _EBML_READ_VERSION, _MAX_ID_LENGTH, _MAX_SIZE_LENGTH = 0x1A45DFA3, 0x4286, 0x42F7, 0x42F2, 0x42F3
_DOC_TYPE, _DOC_TYPE_VERSION, _DOC_TYPE_READ_VERSION = 0x4282, 0x4287, 0x4285
_SEGMENT, _SEEK_HEAD, _SEEK, _SEEK_ID, _SEEK_POSITION = 0x18538067, 0x114D9B74, 0x4DBB, 0x53AB, 0x53AC
_INFO, _TIMESTAMP_SCALE, _DURATION, _MUXING_APP, _WRITING_APP = 0x1549A966, 0x2AD7B1, 0x4489, 0x4D80, 0x5741
_TRACKS, _TRACK_ENTRY, _TRACK_NUMBER, _TRACK_UID, _TRACK_TYPE = 0x1654AE6B, 0xAE, 0xD7, 0x73C5, 0x83
_FLAG_LACING, _CODEC_ID, _DEFAULT_DURATION, _VIDEO, _PIXEL_WIDTH, _PIXEL_HEIGHT = 0x9C, 0x86, 0x23E383, 0xE0, 0xB0, 0xBA
_CLUSTER, _TIMESTAMP, _SIMPLE_BLOCK, _VOID = 0x1F43B675, 0xE7, 0xA3, 0xEC
_CUES, _CUE_POINT, _CUE_TIME, _CUE_TRACK_POSITIONS = 0x1C53BB6B, 0xBB, 0xB3, 0xB7
_CUE_TRACK, _CUE_CLUSTER_POSITION = 0xF7, 0xF1
_UNKNOWN_SIZE = b"\x01\xff\xff\xff\xff\xff\xff\xff"  # an 8-byte size of all ones: "until the file ends"
_SEEK_HEAD_BYTES = 96  # reserved after the segment's start for the seek head written on close (3 entries: 68 bytes)
_DURATION_BYTES = 11  # the Duration element: 2-byte ID, 1-byte size, 8-byte float


def _id(element: int) -> bytes:
    return element.to_bytes((element.bit_length() + 7) // 8, "big")


def _size(n: int, length: int | None = None) -> bytes:
    """An EBML size: the shortest vint (or ``length`` bytes) for ``n``; all ones is reserved for "unknown"."""
    if length is None:
        length = 1
        while n >= (1 << (7 * length)) - 1:
            length += 1
    return ((1 << (7 * length)) | n).to_bytes(length, "big")


def _element(element: int, payload: bytes) -> bytes:
    return _id(element) + _size(len(payload)) + payload


def _uint(element: int, value: int, length: int | None = None) -> bytes:
    return _element(element, int(value).to_bytes(length or max(1, (int(value).bit_length() + 7) // 8), "big"))


def _void(nbytes: int) -> bytes:
    """A Void element of exactly ``nbytes`` (2 to 128) bytes: room kept for what is written on close."""
    return _id(_VOID) + _size(nbytes - 2) + bytes(nbytes - 2)


def _write_all(fd: int, data: bytes, at: int | None = None) -> None:
    """Write all of ``data`` to ``fd`` (at offset ``at``, or where the file is): a write may be short."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view) if at is None else os.pwrite(fd, view, at)
        view = view[n:]
        if at is not None:
            at += n


class VideoWriter:
    """A stereo video file, the pair side by side per frame: Matroska (``.mkv``), each frame a JPEG (``V_MJPEG``).

    Every frame goes to the operating system as it is written (one cluster of one frame, one ``write``), so a
    writer that is killed leaves a file that players and ``cv2.VideoCapture`` read up to its last frame (the one
    being written at the kill may be cut off, and is then dropped by the reader); :meth:`close` adds the duration
    and the index (cues) that seeking uses. The file is opened with the first frame (its size sets the video's).

    Args:
        path: the file, ``.mkv``.
        fps: frames per second of the file.
        quality: JPEG quality, 1 to 100.

    Raises:
        SceneError: a path that is not ``.mkv``, a frame rate that is not positive or a quality out of range.
    """

    def __init__(self, path: Path, fps: float, quality: int = 90):
        self.path = Path(path)
        if self.path.suffix.lower() != ".mkv":
            raise SceneError(f"video {self.path}: the file must be .mkv (Matroska)")
        if not fps > 0:
            raise SceneError(f"video {self.path}: fps = {fps!r}, must be positive")
        if not 1 <= quality <= 100:
            raise SceneError(f"video {self.path}: quality = {quality!r}, must be 1 to 100")
        self.fps = float(fps)
        self.quality = int(quality)
        self.frames = 0
        self._fd: int | None = None
        self._size: tuple[int, int] | None = None
        self._segment = 0  # where the segment's contents start (positions inside it count from there)
        self._offsets: dict[int, int] = {}  # Info, Tracks -> position in the segment
        self._cues: list[tuple[int, int]] = []  # (timestamp ms, cluster position in the segment) per frame
        self._end = 0
        self._failed = False  # a write failed: the file is left as a kill would leave it, not finished

    def write(self, views: dict[str, np.ndarray]) -> None:
        """Append one stereo frame.

        Raises:
            OSError: the file could not be opened or written.
            SceneError: bad views, or a frame of another size than the first.
        """
        import cv2

        img = side_by_side(views)
        h, w = img.shape[:2]
        if self._fd is None:
            self._open(w, h)
        elif (w, h) != self._size:
            raise SceneError(f"{self.path}: frame {w}x{h} differs from the first {self._size[0]}x{self._size[1]}")
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(img[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise OSError(f"{self.path}: could not encode frame {self.frames} as JPEG")
        t_ms = round(self.frames * 1000.0 / self.fps)
        block = b"\x81\x00\x00\x80" + jpeg.tobytes()  # track 1, at the cluster's timestamp, a keyframe
        cluster = _element(_CLUSTER, _uint(_TIMESTAMP, t_ms) + _element(_SIMPLE_BLOCK, block))
        at = self._end - self._segment
        self._write(cluster)
        self._cues.append((t_ms, at))
        self.frames += 1

    def _open(self, w: int, h: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as e:
            raise OSError(e.errno, f"{self.path}: could not open the video for writing ({e.strerror})") from e
        self._size = (w, h)
        header = _element(_EBML, _uint(_EBML_VERSION, 1) + _uint(_EBML_READ_VERSION, 1) + _uint(_MAX_ID_LENGTH, 4)
                          + _uint(_MAX_SIZE_LENGTH, 8) + _element(_DOC_TYPE, b"matroska")
                          + _uint(_DOC_TYPE_VERSION, 4) + _uint(_DOC_TYPE_READ_VERSION, 2))
        head = header + _id(_SEGMENT) + _UNKNOWN_SIZE
        self._segment = len(head)
        info = _element(_INFO, _uint(_TIMESTAMP_SCALE, 1_000_000) + _element(_MUXING_APP, b"ocusim")
                        + _element(_WRITING_APP, b"ocusim") + _void(_DURATION_BYTES))
        video = _element(_VIDEO, _uint(_PIXEL_WIDTH, w) + _uint(_PIXEL_HEIGHT, h))
        track = _element(_TRACK_ENTRY, _uint(_TRACK_NUMBER, 1) + _uint(_TRACK_UID, 1) + _uint(_TRACK_TYPE, 1)
                         + _uint(_FLAG_LACING, 0) + _element(_CODEC_ID, b"V_MJPEG")
                         + _uint(_DEFAULT_DURATION, round(1e9 / self.fps)) + video)
        self._offsets[_INFO] = _SEEK_HEAD_BYTES
        self._offsets[_TRACKS] = _SEEK_HEAD_BYTES + len(info)
        self._write(head + _void(_SEEK_HEAD_BYTES) + info + _element(_TRACKS, track))

    def _write(self, data: bytes, at: int | None = None) -> None:
        try:
            _write_all(self._fd, data, at)
        except OSError as e:
            self._failed = True
            raise OSError(e.errno, f"{self.path}: could not write the video ({e.strerror})") from e
        if at is None:
            self._end += len(data)

    def close(self) -> None:
        """Finish the file: the cues (an index for seeking), the duration and the segment's size. After a failed
        write it only closes the file, which stays readable up to its last whole frame."""
        if self._fd is None:
            return
        try:
            if self._failed:
                return
            cues = b"".join(_element(_CUE_POINT, _uint(_CUE_TIME, t) + _element(
                _CUE_TRACK_POSITIONS, _uint(_CUE_TRACK, 1) + _uint(_CUE_CLUSTER_POSITION, pos)))
                for t, pos in self._cues)
            cues_at = self._end - self._segment
            self._write(_element(_CUES, cues))
            seeks = b"".join(_element(_SEEK, _element(_SEEK_ID, _id(e)) + _uint(_SEEK_POSITION, pos, 8))
                             for e, pos in ((_INFO, self._offsets[_INFO]), (_TRACKS, self._offsets[_TRACKS]),
                                            (_CUES, cues_at)))
            seek_head = _element(_SEEK_HEAD, seeks)
            self._write(seek_head + _void(_SEEK_HEAD_BYTES - len(seek_head)), at=self._segment)
            duration = _id(_DURATION) + _size(8) + struct.pack(">d", self.frames * 1000.0 / self.fps)
            self._write(duration, at=self._segment + self._offsets[_TRACKS] - _DURATION_BYTES)
            self._write(_size(self._end - self._segment, 8), at=self._segment - 8)
        finally:
            os.close(self._fd)
            self._fd = None


WINDOW_MODES = ("side_by_side", "two")  # one window with the pair; one window an eye


class WindowSink:
    """Pyglet windows showing the pair side by side, or two windows (``mode="two"``) for a stereo viewer with one
    display per eye, drawn by a viewer process of their own (:mod:`render.viewer`: a window's GL context and the
    renderer's do not mix in one thread, and the loop never waits on the display).

    ``show`` hands a frame over through shared memory and returns at once; a frame that finds the viewer still
    busy with the two before it is dropped (counted in ``dropped``). ``show`` returns False once the user closed
    a window (``closed_by_user``) or the viewer ended otherwise (``failure`` says how: it crashed, was killed, lost
    its display).

    Raises:
        WindowError: the window could not be opened (no display, no GL), with the viewer's reason.
        SceneError: an unknown mode or a bad size.
    """

    def __init__(self, width: int, height: int, mode: str = "side_by_side", title: str = "ocusim microscope",
                 start_timeout_s: float = 30.0):
        import subprocess
        import sys
        from multiprocessing import shared_memory

        from render import viewer

        if mode not in WINDOW_MODES:
            raise SceneError(f"window mode {mode!r}: one of {', '.join(WINDOW_MODES)}")
        if width <= 0 or height <= 0:
            raise SceneError(f"window size {width}x{height}: must be positive")
        self.width, self.height, self.mode = int(width), int(height), mode
        self.closed = False
        self.closed_by_user = False
        self.failure: str | None = None
        self.shown = 0
        self.dropped = 0
        self._proc: Any = None
        self._lines: Any = None
        self._free = [0, 1]
        self._shm: Any = shared_memory.SharedMemory(create=True, size=2 * 2 * self.height * self.width * 3)
        try:
            self._frames: Any = viewer.slots(self._shm, self.height, self.width)
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "render.viewer", self._shm.name, str(self.width), str(self.height), mode,
                 title], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
            self._lines = viewer.LineReader(self._proc.stdout.fileno())
            line = self._first_line(start_timeout_s)
            if line != "ready":
                if line is None:
                    why = f"no answer within {start_timeout_s:g} s" if self._proc.poll() is None else \
                        f"the viewer process exited with code {self._proc.returncode}"
                else:
                    why = line.removeprefix("error ")
                shown = os.environ.get("DISPLAY")
                raise WindowError(f"window: could not open ({why}); a window needs a display "
                                  + (f"(DISPLAY={shown!r})" if shown else "(DISPLAY is not set: no X display; use "
                                                                          "--no-window, or xvfb-run)"))
        except BaseException:
            self.close()  # no viewer left running, no shared memory left behind
            raise

    @property
    def pid(self) -> int | None:
        """The viewer process's id (None once closed)."""
        return None if self._proc is None else self._proc.pid

    def _first_line(self, timeout_s: float) -> str | None:
        """The viewer's first line, waiting up to ``timeout_s`` (None: none came)."""
        import time

        end = time.monotonic() + timeout_s
        while not self._lines.eof and (left := end - time.monotonic()) > 0:
            lines = self._lines.read(left)
            if lines:
                return lines[0].decode(errors="replace")
        return None

    def _drain(self) -> None:
        """Read what the viewer said since the last frame (free slots, a closed window), and whether it ended."""
        code = self._proc.poll()  # first: once it has ended, all it wrote is in the pipe
        try:
            lines = self._lines.read(0.0)
        except OSError:
            lines = []
        for line in lines:
            if line.startswith(b"shown "):
                self._free.append(int(line.split()[1]))
            elif line == b"closed":
                self.closed = self.closed_by_user = True
        if code is not None and not self.closed_by_user:
            self.closed = True
            self.failure = f"the viewer process ended with code {code}" + (
                f" (signal {-code})" if code < 0 else "")

    def show(self, views: dict[str, np.ndarray]) -> bool:
        """Hand one stereo frame to the window; False when a window was closed or the viewer ended (see
        ``closed_by_user`` and ``failure``).

        Raises:
            SceneError: views that are not (H, W, 3) uint8 of the window's size.
        """
        for k in ("left", "right"):
            v = views.get(k)
            if v is None or v.shape != (self.height, self.width, 3) or v.dtype != np.uint8:
                got = "missing" if v is None else f"shape {v.shape} dtype {v.dtype}"
                raise SceneError(f"views[{k!r}]: {got}, the window shows ({self.height}, {self.width}, 3) uint8")
        if self.closed or self._proc is None:
            return False
        self._drain()
        if self.closed:
            return False
        if not self._free:
            self.dropped += 1
            return True
        slot = self._free.pop(0)
        self._frames[slot, 0] = views["left"]
        self._frames[slot, 1] = views["right"]
        try:
            self._proc.stdin.write(f"frame {slot}\n".encode())
            self._proc.stdin.flush()
        except OSError as e:
            self.closed = True
            self.failure = self.failure or f"the viewer stopped reading ({e})"
            return False
        self.shown += 1
        return True

    def close(self) -> None:
        """Close the windows and end the viewer."""
        import subprocess

        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                proc.stdin.write(b"quit\n")
                proc.stdin.close()
            except OSError:
                pass
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
            proc.stdout.close()
        if self._shm is not None:
            self._frames = None
            self._shm.close()
            self._shm.unlink()
            self._shm = None
        self.closed = True

    def __enter__(self) -> WindowSink:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
