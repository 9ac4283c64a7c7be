"""The slit lamp's light: only the lit slit of the eye is seen, its edges falling off as a squared cosine.

The seed (``000_…``, section 6.3): the slit's light is a rectangle on the screen (the lamp's illumination arm is
focused on the microscope's focal plane and aimed where it looks), and the brightness falls from 1 to 0 with a
squared cosine of the distance from the point to the rectangle's edge, precomputed so that lighting a pixel costs a
table look-up. Here the precomputed part is the mask (H, W, 3) uint8 of one slit (width, height, angle, centre,
power, the lamp's colour), made once whenever a setting changes; lighting a frame is one saturating multiply
(``cv2.multiply``, about a third of a millisecond at 640x480 on this project's CPU) on the CPU, or one tensor
product on a GPU.

Across the slit, at a distance ``s`` from its centre line (half width ``a``, fall-off band ``e`` inside the edge)::

    f(s) = 1                                    |s| <= a - e
    f(s) = cos^2(pi/2 (|s| - (a - e)) / e)      a - e < |s| < a
    f(s) = 0                                    |s| >= a

and the same along it (half height, same band); the light is ``ambient + (1 - ambient) power f_across f_along``
(``ambient``: scattered light outside the slit, 0 by default: the rest of the eye too dark to be seen). Pixels
follow mrcal (the centre of the top-left pixel at (0, 0)); the angle turns the slit's long axis from the image's
vertical, counter-clockwise on the screen.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from render.errors import RenderError

__all__ = ["SlitBeam", "SlitLight", "slit_profile"]


@dataclass(frozen=True)
class SlitBeam:
    """One slit on the screen.

    Attributes:
        width_px: the slit's full width across, px (> 0).
        height_px: its full length, px (> 0).
        angle_rad: the long axis from the image's vertical, counter-clockwise on the screen, rad.
        center_px: (u, v) of the slit's centre, px.
        power: the lamp's power, 0..1 (scales the light).
        edge_px: the fall-off band inside each edge, px (> 0; at most the half width or height, clamped there).
        color: the lamp's colour, RGB 0..1 (a halogen lamp: warm white).
        ambient: the light outside the slit, 0..1.
    """

    width_px: float
    height_px: float
    angle_rad: float = 0.0
    center_px: tuple[float, float] = (319.5, 239.5)
    power: float = 1.0
    edge_px: float = 4.0
    color: tuple[float, float, float] = (1.0, 0.97, 0.9)
    ambient: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px", "edge_px"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise RenderError(f"slit: {name} = {v!r}, must be a finite number > 0")
        for name in ("power", "ambient"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise RenderError(f"slit: {name} = {v!r}, must be in [0, 1]")
        if not math.isfinite(self.angle_rad) or not all(math.isfinite(c) for c in self.center_px):
            raise RenderError(f"slit: angle_rad {self.angle_rad!r} and center_px {self.center_px!r} must be finite")
        if len(self.color) != 3 or not all(0.0 <= c <= 1.0 for c in self.color):
            raise RenderError(f"slit: color {self.color!r}, expected three values in [0, 1]")

    def roi(self, shape: tuple[int, int], margin_px: int = 0) -> tuple[int, int, int, int]:
        """The part of an image of ``shape`` (H, W) the slit lights, grown by ``margin_px``: (x0, y0, x1, y1),
        end-exclusive, clipped to the image (the whole image when ``ambient`` > 0)."""
        H, W = shape
        if self.ambient > 0.0:
            return 0, 0, W, H
        c, s = abs(math.cos(self.angle_rad)), abs(math.sin(self.angle_rad))
        hx = 0.5 * (self.width_px * c + self.height_px * s) + 1 + margin_px
        hy = 0.5 * (self.width_px * s + self.height_px * c) + 1 + margin_px
        u, v = self.center_px
        return (max(0, int(math.floor(u - hx))), max(0, int(math.floor(v - hy))),
                min(W, int(math.ceil(u + hx)) + 1), min(H, int(math.ceil(v + hy)) + 1))


def slit_profile(s: np.ndarray, half_px: float, edge_px: float) -> np.ndarray:
    """The squared-cosine profile ``f(s)`` (see the module docstring) at distances ``s`` (px) from the centre
    line, for a half width ``half_px`` and a band ``edge_px`` (clamped to ``half_px``); float64."""
    e = min(float(edge_px), float(half_px))
    d = np.abs(np.asarray(s, float)) - (half_px - e)
    t = np.clip(d / e, 0.0, 1.0)
    return np.cos(0.5 * math.pi * t) ** 2


class SlitLight:
    """Lights frames with a slit: the mask of the last beam is kept until a setting changes."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._grown: np.ndarray | None = None  # the light over the image grown by _pad on every side
        self._pad = 0

    def mask(self, shape: tuple[int, int], beam: SlitBeam) -> np.ndarray:
        """The light (H, W, 3) uint8 (255 = full light) of ``beam`` over an image of ``shape`` (H, W)."""
        H, W = shape
        grown, p = self._over(shape, beam, 0)
        return grown[p:p + H, p:p + W]

    def window(self, shape: tuple[int, int], beam: SlitBeam, rect: tuple[int, int, int, int]) -> np.ndarray:
        """The light (h, w, 3) uint8 of ``beam`` over ``rect`` (x0, y0, x1, y1) of an image of ``shape`` (H, W),
        which may reach beyond the image (the slit's profile goes on there)."""
        H, W = shape
        x0, y0, x1, y1 = rect
        grown, p = self._over(shape, beam, max(0, -x0, -y0, x1 - W, y1 - H))
        return grown[y0 + p:y1 + p, x0 + p:x1 + p]

    def _over(self, shape: tuple[int, int], beam: SlitBeam, reach: int) -> tuple[np.ndarray, int]:
        """The light over the image grown by at least ``reach`` px on every side, and by how much: made once a
        setting changes (grown by the largest reach asked for since, rounded up to 32 px), so that the image's
        mask and any window beyond it are views of one array."""
        key = (tuple(shape), beam)
        if key != self._key or reach > self._pad:
            pad = max(self._pad if key == self._key else 0, -(-reach // 32) * 32)
            H, W = shape
            u, v = beam.center_px
            self._grown = self._make((H + 2 * pad, W + 2 * pad), dataclasses.replace(beam, center_px=(u + pad,
                                                                                                     v + pad)))
            self._key, self._pad = key, pad
        return self._grown, self._pad

    @staticmethod
    def _make(shape: tuple[int, int], beam: SlitBeam) -> np.ndarray:
        H, W = shape
        u0, v0 = beam.center_px
        # The slit's axes on the screen (v down): the long axis turned counter-clockwise from the vertical.
        ca, sa = math.cos(beam.angle_rad), math.sin(beam.angle_rad)
        x = np.arange(W, dtype=np.float64) - u0
        y = np.arange(H, dtype=np.float64)[:, None] - v0
        across = x * ca - y * sa
        along = x * sa + y * ca
        f = slit_profile(across, 0.5 * beam.width_px, beam.edge_px) * \
            slit_profile(along, 0.5 * beam.height_px, beam.edge_px)
        light = beam.ambient + (1.0 - beam.ambient) * beam.power * f
        rgb = light[..., None] * np.asarray(beam.color, float)
        return np.round(255.0 * rgb).astype(np.uint8)

    def apply_roi(self, part: np.ndarray, beam: SlitBeam, shape: tuple[int, int],
                  roi: tuple[int, int, int, int]) -> np.ndarray:
        """``part`` (y1 - y0, x1 - x0, 3) uint8, the ``roi`` (x0, y0, x1, y1) of an image of ``shape`` (H, W), lit
        by ``beam``: a new array of the part's shape.

        Raises:
            RenderError: ``part`` not uint8 of the roi's shape.
        """
        import cv2

        x0, y0, x1, y1 = roi
        a = np.asarray(part)
        if a.shape != (y1 - y0, x1 - x0, 3) or a.dtype != np.uint8:
            raise RenderError(f"slit: part of shape {a.shape} dtype {a.dtype}, expected {(y1 - y0, x1 - x0, 3)} "
                              "uint8")
        m = self.mask(shape, beam)
        return cv2.multiply(np.ascontiguousarray(a), np.ascontiguousarray(m[y0:y1, x0:x1]), scale=1.0 / 255.0)

    def apply(self, rgb: np.ndarray, beam: SlitBeam, roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """``rgb`` (H, W, 3) uint8 lit by ``beam``: a new array, black outside ``roi`` (x0, y0, x1, y1) when one
        is given (it must hold every lit pixel: :meth:`SlitBeam.roi`).

        Raises:
            RenderError: ``rgb`` not (H, W, 3) uint8.
        """
        import cv2

        a = np.asarray(rgb)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise RenderError(f"slit: rgb of shape {a.shape} dtype {a.dtype}, expected (H, W, 3) uint8")
        m = self.mask(a.shape[:2], beam)
        if roi is None:
            return cv2.multiply(a, np.ascontiguousarray(m), scale=1.0 / 255.0)
        x0, y0, x1, y1 = roi
        out = np.zeros_like(a)
        out[y0:y1, x0:x1] = cv2.multiply(np.ascontiguousarray(a[y0:y1, x0:x1]),
                                         np.ascontiguousarray(m[y0:y1, x0:x1]), scale=1.0 / 255.0)
        return out
