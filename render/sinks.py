"""Where stereo frames go: numpy (the renderer's own output), a video file, PNG snapshots, a pyglet window.

A frame is ``{"left": (H, W, 3) uint8, "right": (H, W, 3) uint8}``, row 0 at the top, RGB.
"""

from __future__ import annotations

import os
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


class VideoWriter:
    """A stereo video file, the pair side by side per frame (OpenCV; ``.mp4`` with the ``mp4v`` codec, ``.avi``
    with MJPG).

    Args:
        path: the file.
        fps: frames per second of the file.
    """

    def __init__(self, path: Path, fps: float):
        self.path = Path(path)
        self.fps = float(fps)
        self._writer: Any = None
        self.frames = 0
        self._size: tuple[int, int] | None = None

    def write(self, views: dict[str, np.ndarray]) -> None:
        """Append one stereo frame.

        Raises:
            OSError: the file could not be opened for writing.
            SceneError: a frame of another size than the first.
        """
        import cv2

        img = side_by_side(views)
        h, w = img.shape[:2]
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fourcc = cv2.VideoWriter_fourcc(*("MJPG" if self.path.suffix.lower() == ".avi" else "mp4v"))
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                raise OSError(f"{self.path}: could not open a video writer")
            self._size = (w, h)
        elif (w, h) != self._size:
            raise SceneError(f"{self.path}: frame {w}x{h} differs from the first {self._size[0]}x{self._size[1]}")
        self._writer.write(np.ascontiguousarray(img[:, :, ::-1]))
        self.frames += 1

    def close(self) -> None:
        """Finish the file."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None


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
                raise WindowError(f"window: could not open ({why}); a window needs a display "
                                  f"(DISPLAY={os.environ.get('DISPLAY')!r})")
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
