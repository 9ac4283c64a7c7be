"""Where stereo frames go: numpy (the renderer's own output), a video file, PNG snapshots, a pyglet window.

A frame is ``{"left": (H, W, 3) uint8, "right": (H, W, 3) uint8}``, row 0 at the top, RGB.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def side_by_side(views: dict[str, np.ndarray], gap_px: int = 0) -> np.ndarray:
    """The pair as one image (H, 2W + gap, 3) uint8, left view on the left (a cross-eyed viewer wants them
    swapped: pass ``{"left": right, "right": left}``).

    Raises:
        ValueError: a missing view, or views of different shapes or not (H, W, 3) uint8.
    """
    for k in ("left", "right"):
        if k not in views:
            raise ValueError(f"views: missing {k!r}")
        v = views[k]
        if v.ndim != 3 or v.shape[2] != 3 or v.dtype != np.uint8:
            raise ValueError(f"views[{k!r}]: shape {v.shape} dtype {v.dtype}, expected (H, W, 3) uint8")
    if views["left"].shape != views["right"].shape:
        raise ValueError(f"views: left {views['left'].shape} and right {views['right'].shape} differ")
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
            ValueError: a frame of another size than the first.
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
            raise ValueError(f"{self.path}: frame {w}x{h} differs from the first {self._size[0]}x{self._size[1]}")
        self._writer.write(np.ascontiguousarray(img[:, :, ::-1]))
        self.frames += 1

    def close(self) -> None:
        """Finish the file."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None


class WindowSink:
    """A pyglet window showing the pair side by side, or two windows (``mode="two"``) for a stereo viewer with one
    display per eye.

    Opening needs a display; nothing is imported from pyglet before. ``show`` returns False once the user closed
    a window.
    """

    def __init__(self, width: int, height: int, mode: str = "side_by_side", title: str = "ocusim microscope"):
        if mode not in ("side_by_side", "two"):
            raise ValueError(f"window mode {mode!r}: side_by_side or two")
        import pyglet

        self._pyglet = pyglet
        self.mode = mode
        self.closed = False
        if mode == "side_by_side":
            self.windows = {"both": pyglet.window.Window(2 * width, height, caption=title)}
        else:
            self.windows = {k: pyglet.window.Window(width, height, caption=f"{title} ({k})") for k in ("left", "right")}
        for w in self.windows.values():
            w.on_close = self._on_close

    def _on_close(self) -> None:
        self.closed = True

    def show(self, views: dict[str, np.ndarray]) -> bool:
        """Draw one stereo frame; False when a window was closed."""
        if self.closed:
            return False
        pyglet = self._pyglet
        images = {"both": side_by_side(views)} if self.mode == "side_by_side" else views
        for key, win in self.windows.items():
            img = images[key]
            h, w = img.shape[:2]
            win.switch_to()
            win.dispatch_events()
            win.clear()
            # pyglet's rows run bottom-up.
            data = np.ascontiguousarray(img[::-1]).tobytes()
            pyglet.image.ImageData(w, h, "RGB", data, pitch=w * 3).blit(0, 0)
            win.flip()
        return not self.closed

    def close(self) -> None:
        """Close the windows."""
        for w in self.windows.values():
            w.close()
        self.closed = True
