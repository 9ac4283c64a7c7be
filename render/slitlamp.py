"""The slit-lamp view of the photocoagulation mode: the patient's fundus through the central lens of a three-mirror
contact lens and through its mirrors, lit by the slit, with the aiming beam and the depth of field, composited into
one image as the seed draws it (``000_…``, section 6).

Frames, mm. ``world`` is the patient's eye at rest: its centre at the origin, the pupil towards ``+z`` (the slit
lamp), ``+x`` to the image's right and ``+y`` up in the image of a lamp looking straight in; the ``eye`` frame turns
about the centre (:meth:`SlitLampRenderer.set_eye`: the patient's drift and saccades). Cameras are
:class:`render.microscope.StereoCamera` (mrcal axes, ``T_rig_cam`` read as ``T_world_cam``).

How one frame is made:

- the central view: the slit lamp's microscope as a pinhole camera (:func:`lamp_camera`), which sees the fundus
  through the pupil (the contact lens's central lens neutralises the cornea) and the iris around it (both
  textured), clipped to the central lens's outline;
- the iris is not drawn by GL: each view draws the fundus whole, and the iris is a layer over it
  (:func:`iris_layer`: the iris plane's texels by one homography a view), lit by the slit and blurred by the
  circle of confusion of the pupil's edge (as the view sees it: through a mirror, its mirror image), so that an
  out-of-focus pupil hides the fundus from part of the aperture near its edge, and the fundus stays sharp
  (partial occlusion, which the per-pixel depth of field cannot give);
- one more view a mirror: a plane mirror shows the world as the camera reflected in its plane sees it. That camera
  ``M T_world_cam`` (``M`` the reflection, det -1) is left-handed; the renderer draws the right-handed camera whose
  x axis is turned back (``M T_world_cam diag(-1, 1, 1)``, principal point mirrored) and the image is flipped left
  to right, which is the reflected camera's image exactly: the fundus in a mirror appears inverted along the
  mirror's meridian, as a real mirror image is. The mirror's outline (a convex polygon in its plane) is projected
  by the lamp's camera (the reflection leaves its plane in place), clipped by the near plane and by the lens's front
  outline (Sutherland–Hodgman, :func:`clip_polygon`), and rasterised with antialiased edges as the view's mask;
- only the part of the frame the slit lights is drawn (the views' pinholes moved into that window: the cost of a
  software rasteriser follows the pixels drawn), the views stacked in one framebuffer (one context, one readback),
  their depth read back with them;
- everything outside the slit is dark, and outside every view the lens body is black, so the rest of the frame is
  worked out only over the slit's rectangle (:meth:`render.slit.SlitBeam.roi`) within the views' bounds, grown by
  the largest blur: the views composited by their masks (the mirrors
  over the central lens, the lens body black), lit by the slit (:class:`render.slit.SlitLight`), the aiming beam
  added where it lands (seen only where its spot is not hidden: the depth at its pixel must be its own), then
  blurred by defocus (:class:`render.dof.DepthOfField`, the depth of each view along its own folded path), then
  the iris laid over it.

Burns are painted into the retina's texture (:class:`render.retina.RetinaLayer`, ``renderer.retina``); the part
written is uploaded before the next frame, and the views show it as any texel.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from render.dof import DepthOfField, ThinLens, level_boxes
from render.errors import SceneError
from render.eye import EyeAnatomy, MeshData, retina_mesh_even, retina_texture
from render.hints import DrawHints
from render.microscope import StereoCamera
from render.retina import RetinaLayer
from render.slit import SlitBeam, SlitLight

__all__ = ["AimBeam", "Mirror", "SlitLampFrame", "SlitLampRenderer", "SlitLampSettings", "circle_outline",
           "clip_near", "clip_polygon", "edge_blur_px", "iris_texture", "lamp_camera", "lens_views", "project_outline",
           "view_mask"]

CENTRAL = "central"
FLIP_X = np.diag([-1.0, 1.0, 1.0, 1.0])
GL_FROM_MRCAL = np.diag([1.0, -1.0, -1.0, 1.0])
MASK_FULL_SIGMA_PX = 6.0  # a view's outline blurred by more than this is blurred at a lower resolution
EDGE_REACH_SIGMAS = 2.5  # how far beyond its outline a view's out-of-focus edge is drawn, in its blur's sigma
AIM_DEPTH_TOLERANCE_MM = 0.5  # the aiming spot is seen where the depth buffer is within this of its own depth
IRIS_FULL_SIGMA_PX = 3.0  # the iris layer is blurred at a lower resolution past this (within 2.6 grey levels)
IRIS_LIFT_MM = 0.02  # the iris's surface this far in front of the plane the eye's shell is cut at


@dataclass(frozen=True)
class Mirror:
    """A plane mirror of the contact lens, in the world frame (mm).

    Attributes:
        name: the view's name (``"mirror_73"`` ...); not ``"central"``.
        point_mm: (3,) a point of the plane.
        normal: (3,) the plane's unit normal, towards the reflecting side.
        outline_mm: (N, 3) the mirror's edge, a convex polygon in the plane, N >= 3.
    """

    name: str
    point_mm: np.ndarray
    normal: np.ndarray
    outline_mm: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, float).reshape(3)
        p = np.asarray(self.point_mm, float).reshape(3)
        o = np.asarray(self.outline_mm, float)
        if self.name == CENTRAL or not self.name:
            raise SceneError(f"mirror name {self.name!r}: must be non-empty and not {CENTRAL!r}")
        if not (np.all(np.isfinite(n)) and abs(np.linalg.norm(n) - 1.0) < 1e-6 and np.all(np.isfinite(p))):
            raise SceneError(f"mirror {self.name!r}: normal {n.tolist()} must be a finite unit vector, point finite")
        if o.ndim != 2 or o.shape[1] != 3 or len(o) < 3 or not np.all(np.isfinite(o)):
            raise SceneError(f"mirror {self.name!r}: outline of shape {o.shape}, expected (N >= 3, 3) finite")
        off = np.abs((o - p) @ n).max()
        if off > 1e-6 * max(1.0, np.abs(o).max()):
            raise SceneError(f"mirror {self.name!r}: outline {off:.3g} mm off its plane")
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "point_mm", p)
        object.__setattr__(self, "outline_mm", o)

    def reflection(self) -> np.ndarray:
        """The reflection in the plane, (4, 4) world -> world (det -1): ``p - 2 ((p - q) . n) n``."""
        n, q = self.normal, self.point_mm
        M = np.eye(4)
        M[:3, :3] -= 2.0 * np.outer(n, n)
        M[:3, 3] = 2.0 * float(q @ n) * n
        return M

    def moved(self, T: np.ndarray) -> Mirror:
        """The same mirror moved by the rigid motion ``T`` (4, 4): e.g. from the eye frame (a lens riding on the
        cornea) to the world, ``mirror.moved(T_world_eye)``."""
        T = np.asarray(T, float)
        return Mirror(self.name, T[:3, :3] @ self.point_mm + T[:3, 3], T[:3, :3] @ self.normal,
                      self.outline_mm @ T[:3, :3].T + T[:3, 3])

    def reflect(self, p_mm: np.ndarray) -> np.ndarray:
        """Points (..., 3) world mm reflected in the plane."""
        p = np.asarray(p_mm, float)
        return p - 2.0 * ((p - self.point_mm) @ self.normal)[..., None] * self.normal


@dataclass(frozen=True)
class AimBeam:
    """The laser's aiming beam where it lands on the retina.

    Attributes:
        point_eye_mm: (3,) the spot's centre on the retina, eye frame, mm (traced through the lens or a mirror).
        view: the view it was traced through: ``"central"`` or a mirror's name.
        diameter_mm: the spot's diameter on the retina, mm (> 0).
        power: its brightness, 0..1.
        color: RGB 0..1 (a red diode or a green 532 nm aiming beam).
    """

    point_eye_mm: np.ndarray
    view: str = CENTRAL
    diameter_mm: float = 0.2
    power: float = 0.8
    color: tuple[float, float, float] = (1.0, 0.12, 0.05)


@dataclass(frozen=True)
class SlitLampSettings:
    """How the slit-lamp view is drawn.

    Attributes:
        width, height: pixels.
        texture_px: the retina texture's side (a power of two).
        znear_mm, zfar_mm: clip planes of every view, mm.
        msaa_samples: multisampling (0 on the CPU).
        dof_method: ``"box"``, ``"sat"``, ``"gaussian"`` (CPU) or ``"kornia"`` (torch on ``device``); None: no
            depth of field.
        device: torch device of ``"kornia"``.
    """

    width: int = 640
    height: int = 480
    texture_px: int = 2048
    znear_mm: float = 5.0
    zfar_mm: float = 400.0
    msaa_samples: int = 0
    dof_method: str | None = "box"
    device: str = "cpu"


@dataclass
class SlitLampFrame:
    """One slit-lamp image and how it was made.

    Attributes:
        image: (H, W, 3) uint8, row 0 at the top.
        roi: (x0, y0, x1, y1) the lit part (outside it the image is black), px.
        zfar_mm: the far clip plane (the depth outside the lit part), mm.
        depth_roi: (y1 - y0, x1 - x0) float32, the depth over ``roi`` (see :attr:`depth_mm`).
        windows: view name -> (image (h, w, 3) uint8, x, y): the part of each view drawn (mirror views already
            flipped), unlit, its top-left pixel at (x, y) of the frame.
        mask_roi: view name -> (y1 - y0, x1 - x0) float32 0..1, where the view shows over ``roi``.
        timings_ms: where the frame's time went, ms: ``views`` (drawing and reading back the views' colour),
            ``depth`` (their depth), ``composite``, ``slit``, ``aim``, ``dof``.
        aim_px: (x, y) the pixel the aiming spot was drawn at, or None where it was not seen (no beam, outside the
            lit part, outside its view, behind the iris).
        iris_roi: (y1 - y0, x1 - x0) float32 0..1 over ``roi``: the share of the microscope's aperture the iris
            hides at each pixel (its edge blurred by its circle of confusion), times the views' cover (0 on the
            lens body); None where nothing was drawn.

    The full-frame arrays (:attr:`depth_mm`, :attr:`views`, :attr:`masks`) are made when asked for: a frame at
    1280x1024 works on its lit part only.
    """

    image: np.ndarray
    roi: tuple[int, int, int, int]
    zfar_mm: float
    depth_roi: np.ndarray
    windows: dict[str, tuple[np.ndarray, int, int]] = field(default_factory=dict)
    mask_roi: dict[str, np.ndarray] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    aim_px: tuple[int, int] | None = None
    iris_roi: np.ndarray | None = None

    @property
    def depth_mm(self) -> np.ndarray:
        """(H, W) float32, each pixel's depth along its view's (folded) path, mm; ``zfar_mm`` outside ``roi``."""
        out = np.full(self.image.shape[:2], self.zfar_mm, np.float32)
        x0, y0, x1, y1 = self.roi
        out[y0:y1, x0:x1] = self.depth_roi
        return out

    @property
    def views(self) -> dict[str, np.ndarray]:
        """View name -> (H, W, 3) uint8: each view as drawn, black outside the part drawn."""
        out = {}
        for name, (img, x, y) in self.windows.items():
            full = np.zeros_like(self.image)
            full[y:y + img.shape[0], x:x + img.shape[1]] = img
            out[name] = full
        return out

    @property
    def masks(self) -> dict[str, np.ndarray]:
        """View name -> (H, W) float32 0..1, where the view shows in the image."""
        x0, y0, x1, y1 = self.roi
        out = {}
        for name, m in self.mask_roi.items():
            full = np.zeros(self.image.shape[:2], np.float32)
            full[y0:y1, x0:x1] = m
            out[name] = full
        return out


def lamp_camera(width: int, height: int, position_mm: Sequence[float], fov_deg: float = 22.0,
                magnification: float = 1.0, name: str = CENTRAL) -> StereoCamera:
    """The slit lamp's microscope at ``position_mm`` (3,) world, looking along the world's ``-z`` (into the eye),
    the world's ``+x`` to the right and ``+y`` up in the image; ``fov_deg`` across at magnification 1.

    Raises:
        SceneError: a size, field or magnification out of range.
    """
    if width <= 0 or height <= 0 or not 0 < fov_deg < 170 or not magnification > 0:
        raise SceneError(f"lamp camera: size {width}x{height}, fov_deg {fov_deg}, magnification {magnification}: "
                         "size and magnification must be positive, the field in (0, 170) degrees")
    f = magnification * (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(position_mm, float)
    return StereoCamera(name, f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height, T)


def circle_outline(center_mm: Sequence[float], radius_mm: float, normal: Sequence[float] = (0.0, 0.0, 1.0),
                   n: int = 64) -> np.ndarray:
    """A circle as a convex polygon (n, 3) world mm: the central lens's or the lens front's edge."""
    z = np.asarray(normal, float)
    z = z / np.linalg.norm(z)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, ref)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.asarray(center_mm, float) + radius_mm * (np.cos(a)[:, None] * x + np.sin(a)[:, None] * y)


def clip_polygon(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman: the part of polygon ``subject`` (N, 2) inside the convex polygon ``clip`` (M, 2) (either
    winding); (K, 2), K = 0 when they do not meet."""
    out = [(float(x), float(y)) for x, y in np.asarray(subject, float)]
    c = [(float(x), float(y)) for x, y in np.asarray(clip, float)]
    area = sum(c[i][0] * c[i - 1][1] - c[i - 1][0] * c[i][1] for i in range(len(c)))
    sign = -1.0 if area > 0 else 1.0  # (the sum above runs backwards: its sign is the winding's opposite)
    for i in range(len(c)):
        ax, ay = c[i]
        ex, ey = c[(i + 1) % len(c)][0] - ax, c[(i + 1) % len(c)][1] - ay
        side = [sign * (ex * (py - ay) - ey * (px - ax)) for px, py in out]
        src, out = out, []
        n = len(src)
        for j in range(n):
            k = (j + 1) % n
            sp, sq = side[j], side[k]
            if sp >= 0.0:
                out.append(src[j])
            if (sp >= 0.0) != (sq >= 0.0):
                t = sp / (sp - sq)
                (px, py), (qx, qy) = src[j], src[k]
                out.append((px + t * (qx - px), py + t * (qy - py)))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def clip_near(poly_cam: np.ndarray, znear: float) -> np.ndarray:
    """Sutherland–Hodgman against the plane ``z = znear`` of a camera frame: the part of polygon ``poly_cam``
    (N, 3) in front of it, (K, 3)."""
    src = np.asarray(poly_cam, float)
    out = []
    for j in range(len(src)):
        p, q = src[j], src[(j + 1) % len(src)]
        pin, qin = p[2] >= znear, q[2] >= znear
        if pin:
            out.append(p)
        if pin != qin:
            out.append(p + (znear - p[2]) / (q[2] - p[2]) * (q - p))
    return np.array(out).reshape(-1, 3)


def project_outline(camera: StereoCamera, outline_mm: np.ndarray, znear_mm: float) -> np.ndarray:
    """A world polygon (N, 3) mm as the camera sees it: clipped by the near plane, projected, (K, 2) px."""
    T = np.linalg.inv(camera.T_rig_cam)
    pc = clip_near(np.asarray(outline_mm, float) @ T[:3, :3].T + T[:3, 3], znear_mm)
    if len(pc) < 3:
        return np.zeros((0, 2))
    return np.stack([camera.fx * pc[:, 0] / pc[:, 2] + camera.cx, camera.fy * pc[:, 1] / pc[:, 2] + camera.cy], 1)


def edge_blur_px(camera: StereoCamera, outline_mm: np.ndarray, lens: ThinLens | None, znear_mm: float) -> float:
    """How blurred a view's outline is in ``camera``'s image, px: the standard deviation ``c / 4`` of the thin
    lens's circle of confusion ``c`` (a uniform disc of diameter ``c`` has that second moment along each axis)
    at the outline's depth, its mean over the outline's points in front of the near plane (world mm, (N, 3)).
    The outline is an edge of the lens body, seen where it is (not along the folded path of the fundus behind
    it): a mirror's edge or the central lens's rim some 30-40 mm in front of the fundus it frames is far out of
    focus when the fundus is in focus. 0 without ``lens``."""
    if lens is None:
        return 0.0
    z = camera.depth_mm(np.asarray(outline_mm, float))
    z = z[z > znear_mm]
    if len(z) == 0:
        return 0.0
    return float(np.mean(lens.coc_px(z))) / 4.0


def view_mask(poly_px: np.ndarray, roi: tuple[int, int, int, int], sigma_px: float = 0.0) -> np.ndarray:
    """Where a view shows over ``roi`` (x0, y0, x1, y1): its outline ``poly_px`` (K, 2) rasterised with
    antialiased edges, float32 0..1 of shape (y1 - y0, x1 - x0); with ``sigma_px`` > 0.5 blurred by a Gaussian of
    that standard deviation (:func:`wide_blur`), as an out-of-focus edge is (:func:`edge_blur_px`), the outline
    rasterised over the blur's reach beyond ``roi`` so that an edge just outside it blurs in."""
    import cv2

    x0, y0, x1, y1 = roi
    blur = sigma_px > 0.5
    (rx0, ry0, rx1, ry1), pad = blur_rect(roi, sigma_px)
    mask8 = np.zeros((ry1 - ry0, rx1 - rx0), np.uint8)
    pts = np.round((np.asarray(poly_px, float) - [rx0, ry0]) * 16.0).astype(np.int32)
    cv2.fillPoly(mask8, [pts], 255, cv2.LINE_AA, shift=4)
    alpha = mask8.astype(np.float32) * np.float32(1.0 / 255.0)
    if not blur:
        return alpha
    return np.ascontiguousarray(wide_blur(alpha, sigma_px)[pad:pad + y1 - y0, pad:pad + x1 - x0])


def blur_rect(roi: tuple[int, int, int, int], sigma_px: float, full_sigma_px: float = MASK_FULL_SIGMA_PX
              ) -> tuple[tuple[int, int, int, int], int]:
    """Where a part ``roi`` (x0, y0, x1, y1) must be made for :func:`wide_blur` of ``sigma_px`` to be right over
    it: grown by :func:`blur_pad_px` on every side, its size rounded up to a multiple of :func:`blur_factor` (at
    the right and bottom); ``(rect, pad)``."""
    x0, y0, x1, y1 = roi
    f, pad = blur_factor(sigma_px, full_sigma_px), blur_pad_px(sigma_px)
    h, w = y1 - y0 + 2 * pad, x1 - x0 + 2 * pad
    h, w = -(-h // f) * f, -(-w // f) * f
    return (x0 - pad, y0 - pad, x0 - pad + w, y0 - pad + h), pad


def blur_pad_px(sigma_px: float) -> int:
    """How far beyond a part an image must be made for :func:`wide_blur` of ``sigma_px`` to be right over the part
    (three sigmas); 0 for a blur too small to make (sigma <= 0.5 px)."""
    return int(math.ceil(3.0 * sigma_px)) if sigma_px > 0.5 else 0


def wide_blur(img: np.ndarray, sigma_px: float, full_sigma_px: float = MASK_FULL_SIGMA_PX) -> np.ndarray:
    """``img`` (h, w) or (h, w, C) float32 or uint8 blurred by a Gaussian of standard deviation ``sigma_px`` (edges
    replicated): at full resolution up to ``full_sigma_px``, past it at a lower one (``f`` = sigma / 3 px a pixel,
    at most 4: the image's ``f x f`` area means, a Gaussian there of what is left of sigma^2 once the area mean
    (``(f^2 - 1) / 12``) and the bilinear enlargement back (``f^2 / 6``) are taken out), so that the cost stays that
    of a small kernel. The size should be a multiple of ``f`` (:func:`blur_factor`; else the enlargement shifts by
    a fraction of a pixel); a new array."""
    import cv2

    h, w = img.shape[:2]
    f = blur_factor(sigma_px, full_sigma_px)
    if f == 1:
        k = 2 * blur_pad_px(sigma_px) + 1
        return cv2.GaussianBlur(img, (k, k), sigma_px, borderType=cv2.BORDER_REPLICATE)
    small = cv2.resize(img, (w // f, h // f), interpolation=cv2.INTER_AREA)
    s = math.sqrt(sigma_px * sigma_px - (f * f - 1) / 12.0 - f * f / 6.0) / f
    k = 2 * int(math.ceil(3.0 * s)) + 1
    small = cv2.GaussianBlur(small, (k, k), s, borderType=cv2.BORDER_REPLICATE)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def blur_factor(sigma_px: float, full_sigma_px: float = MASK_FULL_SIGMA_PX) -> int:
    """The resolution :func:`wide_blur` works at for ``sigma_px``: 1 (full) or the factor it shrinks by."""
    return 1 if sigma_px <= full_sigma_px else min(4, max(2, int(sigma_px // 3)))


def iris_levels(anatomy: EyeAnatomy, size: int = 1024, levels: int = 4) -> list[np.ndarray]:
    """The iris's texture as the views sample it: (N, N, 4) uint8 RGBA maps, ``size`` across and halved ``levels``
    - 1 times, over the iris plane's square ``[-o, o]^2`` (eye frame mm, ``o`` the iris root's radius: the texel
    ``(col, row)`` centred at ``x = (2 (col + 0.5) / N - 1) o``, ``y = (1 - 2 (row + 0.5) / N) o``, as GL samples
    a texture that pyrender uploads, row 0 at ``v = 1``): the colour of
    :func:`iris_texture` (its 512 texels enlarged), black beyond the iris root (no sclera: a ray through the
    contact lens meets the iris or passes the pupil), and the coverage (alpha), 0 in the pupil and 255 elsewhere,
    the pupil's edge antialiased over a texel."""
    import cv2

    o = iris_root_mm(anatomy)
    c = ((np.arange(size) + 0.5) / size * 2.0 - 1.0) * o
    r = np.hypot(c[None, :], c[:, None])
    texel = 2.0 * o / size
    inside = np.clip((o - r) / texel + 0.5, 0.0, 1.0)
    rgb = cv2.resize(iris_texture(512), (size, size), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    alpha = np.clip((r - anatomy.pupil_radius_mm) / texel + 0.5, 0.0, 1.0)
    top = np.dstack([rgb * inside[..., None], 255.0 * alpha]).round().astype(np.uint8)
    out = [top]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def iris_root_mm(anatomy: EyeAnatomy) -> float:
    """The iris's outer radius in its plane, mm: out to the shell's outside (no gap at its root)."""
    return math.sqrt((anatomy.radius_mm + anatomy.sclera_mm) ** 2 - anatomy.iris_z_mm ** 2)


def iris_layer(camera: StereoCamera, levels: Sequence[np.ndarray], root_mm: float, plane_z_mm: float,
               T_world_eye: np.ndarray, reflection: np.ndarray | None, rect: tuple[int, int, int, int]
               ) -> tuple[np.ndarray, np.ndarray]:
    """The iris as the pinhole ``camera`` sees it over ``rect`` (x0, y0, x1, y1) of its frame, through the view
    whose world is reflected by ``reflection`` ((4, 4) world -> world; None: the central view): each pixel's ray met
    with the iris plane (``z = plane_z_mm`` of the eye frame, ``T_world_eye`` (4, 4)) and the texel there, from
    the level of ``levels`` (:func:`iris_levels`, over ``[-root_mm, root_mm]^2``) with at most two texels a
    pixel. The plane's points map to pixels by one homography, so the layer is one perspective warp.

    Returns:
        ``(rgba, depth)``: (h, w, 4) uint8, the colour and the coverage (alpha 255: the iris or the dark beyond
        its root; 0: the pupil, or a ray that meets the plane behind the camera); (h, w) float32 mm, the iris
        plane's depth along the optical axis (inf where the ray meets it behind the camera).
    """
    import cv2

    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    K = np.array([[camera.fx, 0.0, camera.cx - x0], [0.0, camera.fy, camera.cy - y0], [0.0, 0.0, 1.0]])
    M = np.eye(4) if reflection is None else np.asarray(reflection, float)
    P = K @ np.linalg.inv(camera.T_rig_cam)[:3] @ M @ np.asarray(T_world_eye, float)  # eye frame -> pixel
    G = np.column_stack([P[:, 0], P[:, 1], P[:, 2] * plane_z_mm + P[:, 3]])  # plane (x, y, 1) -> pixel
    Ginv = np.linalg.inv(G)  # pixel (u, v, 1) -> plane (x, y, 1) / depth
    # The level: its texel no smaller than half the pixel's footprint at the rect's centre.
    uc, vc = 0.5 * (w - 1), 0.5 * (h - 1)
    q = Ginv @ np.array([[uc, uc + 1.0, uc], [vc, vc, vc + 1.0], [1.0, 1.0, 1.0]])
    q = q[:2] / q[2]
    mm_per_px = float(max(np.hypot(*(q[:, 1] - q[:, 0])), np.hypot(*(q[:, 2] - q[:, 0]))))
    level = 0
    while level + 1 < len(levels) and mm_per_px > 2.0 * 2.0 * root_mm / len(levels[level]):
        level += 1
    tex = levels[level]
    n = len(tex)
    a = 2.0 * root_mm / n
    S_inv = np.array([[1.0 / a, 0.0, (root_mm - a / 2) / a], [0.0, -1.0 / a, (root_mm - a / 2) / a],
                      [0.0, 0.0, 1.0]])  # plane (x, y, 1) -> texel (row 0 at y = root_mm)
    rgba = cv2.warpPerspective(tex, S_inv @ Ginv, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 255))
    # 1 / depth, affine in the pixel: its sign over the rectangle is that of its corners.
    k = Ginv[2]
    inv_depth = (k[0] * np.arange(w, dtype=np.float32)[None, :] + k[1] * np.arange(h, dtype=np.float32)[:, None]
                 + np.float32(k[2]))
    behind = inv_depth <= 0
    if behind.any():
        rgba[behind] = 0
    with np.errstate(divide="ignore"):
        depth = np.where(behind, np.float32(np.inf), 1.0 / np.where(behind, 1.0, inv_depth)).astype(np.float32)
    return rgba, depth


def _part(poly_px: np.ndarray, grow_px: float, roi: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
    """The bounds of ``poly_px`` (K, 2) grown by ``grow_px`` within ``roi`` (x0, y0, x1, y1, end-exclusive), or
    None where they do not meet."""
    x0 = max(roi[0], int(math.floor(poly_px[:, 0].min() - grow_px)))
    y0 = max(roi[1], int(math.floor(poly_px[:, 1].min() - grow_px)))
    x1 = min(roi[2], int(math.ceil(poly_px[:, 0].max() + grow_px)) + 1)
    y1 = min(roi[3], int(math.ceil(poly_px[:, 1].max() + grow_px)) + 1)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _within(poly_px: np.ndarray, rect: tuple[int, int, int, int], margin_px: float) -> bool:
    """Whether the convex polygon ``poly_px`` (K, 2) holds the rectangle ``rect`` (x0, y0, x1, y1) with
    ``margin_px`` to spare (its corners that far inside every edge)."""
    import cv2

    if len(poly_px) < 3:
        return False
    x0, y0, x1, y1 = rect
    contour = np.asarray(poly_px, np.float32).reshape(-1, 1, 2)
    return all(cv2.pointPolygonTest(contour, (float(x), float(y)), True) > margin_px
               for x, y in ((x0, y0), (x1 - 1, y0), (x0, y1 - 1), (x1 - 1, y1 - 1)))


def lens_views(lens: Any, T_world_eye: np.ndarray | None = None, segments: int = 64
               ) -> tuple[list[Mirror], np.ndarray, np.ndarray]:
    """The views of a three-mirror lens (``mechanical.three_mirror.LensGeometry``, eye frame) in the world frame:
    ``(mirrors, central lens outline (segments, 3), front face outline (segments, 3))``, mm.

    Args:
        lens: the lens on the eye (its mirrors' planes and outlines, its pose on the cornea).
        T_world_eye: (4, 4) eye frame -> world (the lens rides on the cornea, so it moves with the eye); None: the
            eye at rest, its centre (``lens.center_mm``) at the world's origin.
    """
    from mechanical.three_mirror import CENTRAL as LENS_CENTRAL
    from mechanical.three_mirror import MIRRORS

    if T_world_eye is None:
        T_world_eye = np.eye(4)
        T_world_eye[:3, 3] = -np.asarray(lens.center_mm, float)
    T = np.asarray(T_world_eye, float)
    mirrors = []
    for spec in MIRRORS:
        point, normal = lens.mirror_plane(spec.name)
        mirrors.append(Mirror(spec.name, point, normal, lens.outline(spec.name)).moved(T))
    central = lens.outline(LENS_CENTRAL, segments) @ T[:3, :3].T + T[:3, 3]
    a = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    r = lens.front_radius_mm
    front_lens = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, lens.front_z_lens), np.ones_like(a)], 1)
    front = (front_lens @ (T @ lens.T_eye_lens).T)[:, :3]
    return mirrors, central, front


def iris_texture(size: int = 512, seed: int = 0) -> np.ndarray:
    """A brown iris (size, size, 3) uint8 in polar layout: texel at ``(0.5 + 0.5 r cos a, 0.5 + 0.5 r sin a)`` of
    the map for radius ``r`` (0 at the centre, 1 at the iris root) and azimuth ``a``: radial stromal fibres, the
    collarette, crypts, the pupillary ruff and a darker limbal ring; deterministic for ``size`` and ``seed``."""
    import cv2

    rng = np.random.default_rng(seed)
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    r = np.hypot(x, y)
    a = np.arctan2(y, x)
    n_fib = 360
    fib = rng.uniform(0.7, 1.3, n_fib)
    k = (a / (2 * math.pi) * n_fib) % n_fib
    i0 = np.floor(k).astype(int) % n_fib
    w = k - np.floor(k)
    fibres = fib[i0] * (1 - w) + fib[(i0 + 1) % n_fib] * w
    waves = 1.0 + 0.08 * np.sin(a * 23.0 + 9.0 * r) + 0.06 * np.sin(a * 57.0 - 14.0 * r)
    collarette = 1.0 + 0.35 * np.exp(-0.5 * ((r - 0.55) / 0.035) ** 2)
    ruff = np.where(r < 0.43, 0.45, 1.0)
    limbus = 1.0 - 0.45 * np.clip((r - 0.9) / 0.1, 0.0, 1.0)
    crypts = cv2.GaussianBlur((rng.random((size, size)) < 0.0015).astype(np.float32), (0, 0), size / 160.0)
    crypts = 1.0 - 0.5 * np.clip(crypts / max(float(crypts.max()), 1e-6), 0, 1)
    shade = fibres * waves * collarette * ruff * limbus * crypts
    base = np.array([120.0, 78.0, 45.0])
    return np.clip(base * shade[..., None], 0, 255).astype(np.uint8)


def _mesh(name: str, vertices, normals, faces, *, texture=None, uv=None, colors=None) -> Any:
    import pyrender
    from pyrender.constants import GLTF

    tex = None
    if texture is not None:
        texels = np.concatenate([texture, np.full(texture.shape[:2] + (1,), 255, np.uint8)], axis=2)
        sampler = pyrender.Sampler(magFilter=GLTF.LINEAR, minFilter=GLTF.LINEAR_MIPMAP_NEAREST)
        tex = pyrender.Texture(source=texels, source_channels="RGBA", sampler=sampler)
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), metallicFactor=0.0,
                                             roughnessFactor=1.0, baseColorTexture=tex, alphaMode="OPAQUE")
    prim = pyrender.Primitive(positions=np.asarray(vertices, np.float32), normals=np.asarray(normals, np.float32),
                              indices=np.asarray(faces, np.int32), texcoord_0=uv, color_0=colors, material=mat,
                              mode=4)
    return pyrender.Mesh([prim], name=name)


class SlitLampRenderer:
    """The patient's eye seen at the slit lamp (see the module docstring).

    Args:
        anatomy: the eye's dimensions (mm).
        settings: how to draw.
        retina: the retina's mesh (:class:`render.eye.MeshData` in the eye frame, with uv and patches in
            ``chunks``); None: the mesh of even triangles, as the microscope's (:func:`render.eye.retina_mesh_even`
            at ``render.scene.RETINA_SPACING_MM``). The mesh before was :func:`render.eye.retina_mesh`'s 72 x 128
            grid, which ``tests/render/test_slitlamp.py`` draws for comparison.

    The even mesh draws the same images (over the whole frame, through the central lens and the 73-degree mirror:
    a mean difference of 0.03 grey levels, the largest 7 at a few pixels, PSNR 63 dB and more) with 14520 faces
    instead of 18176 and no slivers at the pole: the benchmark's view (``ocusim bench laser``'s scene) took some
    10 % less CPU a frame on llvmpipe (README, Performance).

    Attributes:
        retina: the retina's writable texture (:class:`render.retina.RetinaLayer`, eye frame centred at 0).
        gl: the :class:`render.renderer.OffscreenGL`.
        scene: the pyrender scene; ``nodes`` name -> node.
    """

    def __init__(self, anatomy: EyeAnatomy | None = None, settings: SlitLampSettings | None = None,
                 retina: MeshData | None = None):
        from render.platform import ensure_offscreen_platform

        ensure_offscreen_platform()
        import pyrender

        from render.culling import PortalCuller
        from render.renderer import OffscreenGL
        from render.scene import RETINA_SPACING_MM

        anatomy = EyeAnatomy() if anatomy is None else anatomy
        settings = SlitLampSettings() if settings is None else settings
        self.anatomy = anatomy
        self.settings = settings
        s = settings
        if s.znear_mm <= 0 or s.zfar_mm <= s.znear_mm:
            raise SceneError(f"slit lamp: clip planes {s.znear_mm}..{s.zfar_mm} mm, need 0 < znear < zfar")
        # Lit by the ambient term alone at 1: the shader returns each texel's colour, the slit does the lighting.
        self.scene = pyrender.Scene(ambient_light=np.ones(3), bg_color=np.zeros(4))
        self.nodes: dict[str, Any] = {}
        eye = self._add(pyrender.Node(name="eye", matrix=np.eye(4)))
        if retina is None:
            r = retina_mesh_even(anatomy, RETINA_SPACING_MM)
        elif not isinstance(retina, MeshData) or retina.uv is None or retina.chunks is None:
            raise SceneError(f"slit lamp: retina {type(retina).__name__}: expected a render.eye.MeshData with uv "
                             f"and chunks, or None")
        else:
            r = retina
        retina = self._add(pyrender.Node(name="eye/retina", matrix=np.eye(4), mesh=_mesh(
            "retina", r.vertices, r.normals, r.faces, uv=r.uv, texture=retina_texture(s.texture_px))), eye)
        self.retina = RetinaLayer(retina.mesh.primitives[0].material.baseColorTexture, np.zeros(3))
        # The iris is not drawn by GL: it is a layer of its own over the fundus (iris_layer), blurred by its own
        # circle of confusion, and the views show the fundus behind it as well, which its out-of-focus edge lets
        # through in part. No sclera: a ray through the contact lens enters the eye through the cornea, so it
        # meets the iris (which reaches the iris root) or passes the pupil, never the sclera's outside.
        self._iris = iris_levels(anatomy)
        self._iris_root_mm = iris_root_mm(anatomy)
        self.gl = OffscreenGL(s.width, s.height, s.msaa_samples)
        culling = any(soft in self.gl.gl_renderer_name().lower() for soft in ("llvmpipe", "softpipe", "swrast"))
        # On a software rasteriser the retina is drawn only where the pupil can show it, out to where the iris's
        # blurred edge reaches (set each frame: PortalCuller.set_radius).
        self._culler = PortalCuller(r.vertices, r.faces, r.chunks, anatomy.iris_z_mm,
                                    anatomy.pupil_radius_mm) if culling else None
        cullers = {retina.mesh: self._culler} if culling else {}
        self.gl.set_hints(DrawHints(shadow_casters=frozenset(), cullers=cullers, draw_order={"eye/retina": 1}))
        self._slit = SlitLight()
        self.set_depth_of_field(s.dof_method, s.device)

    def set_depth_of_field(self, method: str | None, device: str = "cpu") -> None:
        """Blur the frames from now on by ``method`` (see :attr:`SlitLampSettings.dof_method`; None: none) on
        ``device``.

        Raises:
            RenderError: an unknown method.
        """
        self._dof = None if method is None else DepthOfField(method, level_boxes(self.settings.width), device=device)

    def _add(self, node, parent=None):
        self.scene.add_node(node, parent_node=parent)
        self.nodes[node.name] = node
        return node

    # -- per frame ---------------------------------------------------------------------------------------------
    def set_eye(self, R_world_eye: np.ndarray) -> None:
        """Turn the eye about its centre: ``R_world_eye`` (3, 3).

        Raises:
            SceneError: not a finite rotation matrix.
        """
        R = np.asarray(R_world_eye, float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R @ R.T - np.eye(3)).max() > 1e-5 \
                or np.linalg.det(R) < 0:
            raise SceneError(f"R_world_eye: not a finite rotation matrix: {R.tolist()}")
        T = np.eye(4)
        T[:3, :3] = R
        self.scene.set_pose(self.nodes["eye"], T)

    def T_world_eye(self) -> np.ndarray:
        """The eye's pose, (4, 4) eye -> world."""
        return self.scene.get_pose(self.nodes["eye"]).copy()

    def _camera_node(self, name: str, fx: float, fy: float, cx: float, cy: float) -> Any:
        """The view's camera node, its pinhole set to (fx, fy, cx, cy) (px, mrcal's pixel centres, in the window
        drawn)."""
        import pyrender

        s = self.settings
        node = self.nodes.get(f"camera/{name}")
        if node is None:
            cam = pyrender.IntrinsicsCamera(fx, fy, cx + 0.5, cy + 0.5, znear=s.znear_mm, zfar=s.zfar_mm)
            node = self._add(pyrender.Node(name=f"camera/{name}", camera=cam, matrix=np.eye(4)))
        else:
            cam = node.camera
            cam.fx, cam.fy, cam.cx, cam.cy = fx, fy, cx + 0.5, cy + 0.5
        return node

    def _upload_retina(self) -> None:
        retina = self.retina
        if retina.dirty is None:
            return
        x, y, w, h = region = retina.take_dirty()
        self.gl.update_texture(retina.texture, retina.texture.source[y:y + h, x:x + w], region)

    def _read_depth(self, slots: int, w: int, h: int) -> list[np.ndarray]:
        """The depth (mm) of the first ``slots`` stacked views of the last frame, each (h, w)."""
        from OpenGL import GL

        r = self.gl.renderer
        self.gl.make_current()
        if r._main_fb_ms != r._main_fb:  # multisampled: resolve the depth first
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, r._main_fb_ms)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, r._main_fb)
            GL.glBlitFramebuffer(0, 0, w, slots * h, 0, 0, w, slots * h, GL.GL_DEPTH_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, r._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 4)
        # The lit pass draws upside down: image row y of slot k is GL row k h + y.
        d = np.empty((slots * h, w), np.float32)
        GL.glReadPixels(0, 0, w, slots * h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, d)
        n, f = self.settings.znear_mm, self.settings.zfar_mm
        z = (2.0 * n * f) / ((f + n) - (2.0 * d - 1.0) * (f - n))
        return [z[k * h:(k + 1) * h] for k in range(slots)]

    @staticmethod
    def _window(roi: tuple[int, int, int, int], W: int, H: int) -> tuple[int, int, int, int]:
        """The part of the frame drawn: (x, y, w, h) holding ``roi``, its size rounded up to 32 px (so the
        framebuffer is rebuilt only when the lit part's size changes by that much), within the frame."""
        x0, y0, x1, y1 = roi
        ww = min(W, -(-(x1 - x0) // 32) * 32)
        wh = min(H, -(-(y1 - y0) // 32) * 32)
        return min(x0, W - ww), min(y0, H - wh), ww, wh

    def render(self, camera: StereoCamera, slit: SlitBeam, lens: ThinLens | None = None,
               mirrors: Sequence[Mirror] = (), central_outline_mm: np.ndarray | None = None,
               front_outline_mm: np.ndarray | None = None, aim: AimBeam | None = None) -> SlitLampFrame:
        """One slit-lamp image.

        Args:
            camera: the lamp's microscope (world frame; its size must be the settings').
            slit: the slit on the screen (:class:`render.slit.SlitBeam`).
            lens: the optics for the depth of field (focus along each view's path); None: all sharp.
            mirrors: the contact lens's mirrors (world frame), each one more view.
            central_outline_mm: (N, 3) world, the central lens's edge (convex); None: no central view.
            front_outline_mm: (N, 3) world, the lens's front edge (convex), clipping the mirrors' outlines; None:
                not clipped.
            aim: the aiming beam, or None.

        Returns:
            The :class:`SlitLampFrame`.

        Raises:
            SceneError: a camera of another size, mirrors of the same name.
        """
        import cv2

        s = self.settings
        W, H = s.width, s.height
        if (camera.width, camera.height) != (W, H):
            raise SceneError(f"slit lamp: camera of {camera.width}x{camera.height} px, the view is {W}x{H}")
        names = [m.name for m in mirrors]
        if len(set(names)) != len(names):
            raise SceneError(f"slit lamp: mirrors named twice in {names}")
        margin = 0 if self._dof is None else max(level_boxes(W)) // 2
        roi = slit.roi((H, W), margin)
        x0, y0, x1, y1 = roi
        front = None if front_outline_mm is None else project_outline(camera, front_outline_mm, s.znear_mm)
        # The views that show in the lit part: (name, polygon px, mirror or None).
        # Each view's outline blurred by its own circle of confusion where the frame is blurred (edge_blur_px).
        edge_lens = lens if self._dof is not None else None
        views = []
        edge_sigma = {}
        if central_outline_mm is not None:
            views.append((CENTRAL, project_outline(camera, central_outline_mm, s.znear_mm), None))
            edge_sigma[CENTRAL] = edge_blur_px(camera, central_outline_mm, edge_lens, s.znear_mm)
        for m in mirrors:
            poly = project_outline(camera, m.outline_mm, s.znear_mm)
            if front is not None and len(poly) >= 3 and len(front) >= 3:
                poly = clip_polygon(poly, front)
            views.append((m.name, poly, m))
            edge_sigma[m.name] = edge_blur_px(camera, m.outline_mm, edge_lens, s.znear_mm)
        shown = []
        for name, poly, m in views:
            if len(poly) < 3 or x1 <= x0 or y1 <= y0:
                continue
            if poly[:, 0].max() < x0 or poly[:, 0].min() > x1 or poly[:, 1].max() < y0 or poly[:, 1].min() > y1:
                continue
            shown.append((name, poly, m))
        if shown:
            # Outside every view the frame is the lens body's black: the lit part shrinks to the views' bounds
            # (grown by the blur's reach and by that of the views' out-of-focus edges).
            pts = np.concatenate([poly for _, poly, _ in shown])
            grow = margin + int(math.ceil(EDGE_REACH_SIGMAS * max(edge_sigma[name] for name, _, _ in shown)))
            x0, y0 = max(x0, int(math.floor(pts[:, 0].min())) - grow - 1), max(y0, int(math.floor(
                pts[:, 1].min())) - grow - 1)
            x1, y1 = min(x1, int(math.ceil(pts[:, 0].max())) + grow + 2), min(y1, int(math.ceil(
                pts[:, 1].max())) + grow + 2)
            roi = (x0, y0, x1, y1)
        h, w = y1 - y0, x1 - x0
        frame = SlitLampFrame(np.zeros((H, W, 3), np.uint8), roi, s.zfar_mm,
                              np.full((max(h, 0), max(w, 0)), s.zfar_mm, np.float32))
        if not shown:
            return frame
        # The pupil's edge as each view sees it (through a mirror, its image in the mirror): its blur, and how far
        # behind the iris the fundus must be drawn for that blur and the depth of field to read it.
        T_we = self.T_world_eye()
        a = self.anatomy
        ring = circle_outline((0.0, 0.0, a.iris_z_mm), a.pupil_radius_mm, n=32) @ T_we[:3, :3].T + T_we[:3, 3]
        # (the depth of field also reads across the seam between two views, out to the lens edges' blur)
        iris_sigma, pupil_px, reach_mm = {}, {}, 0.0
        seam_sigma = max(edge_sigma[name] for name, _, _ in shown)
        for name, _, m in shown:
            pupil = ring if m is None else m.reflect(ring)
            iris_sigma[name] = edge_blur_px(camera, pupil, edge_lens, s.znear_mm)
            pupil_px[name] = project_outline(camera, pupil, s.znear_mm)
            z = camera.depth_mm(pupil)
            z = z[z > s.znear_mm]
            if len(z):
                reach_px = EDGE_REACH_SIGMAS * max(iris_sigma[name], seam_sigma) + margin + 2.0
                reach_mm = max(reach_mm, reach_px * float(z.max()) / camera.fx)
        if self._culler is not None:
            self._culler.set_radius(a.pupil_radius_mm + reach_mm + 0.05)
        # Only the lit part is drawn: each view's pinhole moved into that window (a mirror's proper camera sees the
        # window flipped left to right).
        xw, yw, ww, wh = self._window(roi, W, H)
        nodes = []
        for name, _, m in shown:
            if m is None:
                node = self._camera_node(name, camera.fx, camera.fy, camera.cx - xw, camera.cy - yw)
                self.scene.set_pose(node, camera.gl_pose())
            else:
                node = self._camera_node(name, camera.fx, camera.fy, (W - 1 - camera.cx) - (W - xw - ww),
                                         camera.cy - yw)
                self.scene.set_pose(node, m.reflection() @ camera.T_rig_cam @ FLIP_X @ GL_FROM_MRCAL)
            nodes.append(node)
        clock = time.perf_counter
        t0 = clock()
        self._upload_retina()
        r = self.gl.renderer
        r.viewport_width, r.viewport_height = ww, wh
        images = self.gl.render_views(self.scene, 0, nodes)
        t1 = clock()
        depths = self._read_depth(len(nodes), ww, wh)
        t2 = clock()
        inner = (slice(y0 - yw, y1 - yw), slice(x0 - xw, x1 - xw))
        # Each pixel of the lit part takes the view whose mask is the largest there, unmasked (a view is drawn over
        # the whole window: its fundus goes on under the lens body), with that view's depth; the slit lights it, the
        # aiming beam is added and the depth of field blurs it, and only then do the masks cut it out (their sum:
        # the lens body black). So an out-of-focus fundus behind a lens edge blurs with more of itself, not with the
        # lens body's black, and the edge is the mask's own (blurred by the edge's own circle: view_mask).
        lit = np.zeros((h, w, 3), np.uint8)
        depth = frame.depth_roi
        near = np.full((h, w), s.zfar_mm, np.float32)  # the depth of the view each pixel takes
        best = np.full((h, w), -1.0, np.float32)
        cover = np.zeros((h, w), np.float32)
        iris = np.zeros((h, w, 4), np.uint8)  # the iris layer: its lit colour premultiplied by coverage, coverage
        ti, drew = 0.0, False
        for (name, poly, m), img, d in zip(shown, images, depths, strict=True):
            if m is not None:
                img, d = img[:, ::-1], d[:, ::-1]
            frame.windows[name] = (img, xw, yw)
            alpha = view_mask(poly, (x0, y0, x1, y1), edge_sigma[name])
            frame.mask_roi[name] = alpha
            take = alpha > best
            np.copyto(lit, img[inner], where=take[..., None])
            np.copyto(near, d[inner], where=take)
            np.maximum(best, alpha, out=best)
            cover += alpha
            np.copyto(depth, d[inner], where=alpha >= 0.5)
            # The view's iris over the part of the lit part its mask reaches (none where that part lies within
            # the pupil, clear of its edge's blur).
            tv = clock()
            if drew:
                np.copyto(iris, 0, where=take[..., None])  # an earlier view's iris is not this view's
            part = _part(poly, 3.0 * edge_sigma[name] + 2.0, roi)
            if part is not None and not _within(pupil_px[name], part, 3.0 * iris_sigma[name] + 2.0):
                layer, sharp, z_iris = self._iris_layer(camera, slit, T_we, m, part, iris_sigma[name])
                sub = (slice(part[1] - y0, part[3] - y0), slice(part[0] - x0, part[2] - x0))
                np.copyto(iris[sub], layer, where=take[sub][..., None])
                np.copyto(depth[sub], z_iris, where=(alpha[sub] >= 0.5) & (sharp >= 128))
                drew = True
            ti += clock() - tv
        np.minimum(cover, 1.0, out=cover)
        hidden = iris[..., 3].astype(np.float32) * np.float32(1.0 / 255.0)
        frame.iris_roi = hidden * cover
        t3 = clock()
        # The rest over the lit part alone: outside it the frame is black, and so is the margin the blur reads.
        lit = self._slit.apply_roi(lit, slit, (H, W), roi)
        t4 = clock()
        if aim is not None:
            self._draw_aim(lit, frame, camera, aim, {m.name: m for m in mirrors})
        t5 = clock()
        if self._dof is not None and lens is not None:
            lit = self._dof(lit, near, lens)
        # The iris over the fundus it hides from part of the aperture (its blurred coverage), then the lens body.
        zeros = np.zeros_like(lit)
        if drew:
            lit = cv2.add(cv2.blendLinear(lit, zeros, 1.0 - hidden, hidden), np.ascontiguousarray(iris[..., :3]))
        lit = cv2.blendLinear(lit, zeros, cover, 1.0 - cover)
        t6 = clock()
        frame.image[y0:y1, x0:x1] = lit
        frame.timings_ms = {k: 1000.0 * v for k, v in (("views", t1 - t0), ("depth", t2 - t1),
                                                      ("composite", t3 - t2 - ti), ("iris", ti), ("slit", t4 - t3),
                                                      ("aim", t5 - t4), ("dof", t6 - t5))}
        return frame

    def _iris_layer(self, camera: StereoCamera, slit: SlitBeam, T_world_eye: np.ndarray, mirror: Mirror | None,
                    roi: tuple[int, int, int, int], sigma_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The iris of one view over ``roi``, lit by the slit and blurred by its edge's circle (``sigma_px``):
        ``(layer, sharp, depth)``, the layer (h, w, 4) uint8 (the lit colour premultiplied by the coverage, then
        the coverage: the share of the aperture's rays to each pixel that the iris stops), the pinhole's coverage
        (h, w) uint8 and the iris plane's depth (h, w) mm (:func:`iris_layer`). The layer is made over the blur's
        reach beyond ``roi``, so that an edge just outside it blurs in."""
        import cv2

        x0, y0, x1, y1 = roi
        rect, pad = blur_rect(roi, sigma_px, IRIS_FULL_SIGMA_PX)
        rgba, depth = iris_layer(camera, self._iris, self._iris_root_mm, self.anatomy.iris_z_mm + IRIS_LIFT_MM,
                                 T_world_eye, None if mirror is None else mirror.reflection(), rect)
        light = self._slit.window((self.settings.height, self.settings.width), slit, rect)
        rgb, a = np.ascontiguousarray(rgba[..., :3]), np.ascontiguousarray(rgba[..., 3])
        lit = cv2.multiply(rgb, np.ascontiguousarray(light), scale=1.0 / 255.0)
        lit = cv2.multiply(lit, cv2.merge([a, a, a]), scale=1.0 / 255.0)
        layer = cv2.merge([lit, a])
        if sigma_px > 0.5:
            layer = wide_blur(layer, sigma_px, IRIS_FULL_SIGMA_PX)
        inner = (slice(pad, pad + y1 - y0), slice(pad, pad + x1 - x0))
        return layer[inner], a[inner], depth[inner]

    def aim_pixel(self, camera: StereoCamera, aim: AimBeam, mirrors: dict[str, Mirror]) -> tuple[np.ndarray, float]:
        """Where the aiming spot is seen: its pixel (2,) and its depth along the view's path (mm)."""
        p = self.T_world_eye() @ np.append(np.asarray(aim.point_eye_mm, float), 1.0)
        p = p[:3]
        if aim.view != CENTRAL:
            m = mirrors.get(aim.view)
            if m is None:
                raise SceneError(f"aiming beam through {aim.view!r}: no such mirror ({', '.join(mirrors) or 'none'})")
            p = m.reflect(p)
        return camera.project(p), float(camera.depth_mm(p))

    def _draw_aim(self, lit: np.ndarray, frame: SlitLampFrame, camera: StereoCamera, aim: AimBeam,
                  mirrors: dict[str, Mirror]) -> None:
        """Add the aiming spot to ``lit``, the frame's lit part (its ``roi``)."""
        q, z = self.aim_pixel(camera, aim, mirrors)
        if not np.all(np.isfinite(q)) or aim.view not in frame.mask_roi:
            return
        x0, y0, _, _ = frame.roi
        h, w = lit.shape[:2]
        q = q - [x0, y0]
        u, v = int(round(q[0])), int(round(q[1]))
        if not (0 <= u < w and 0 <= v < h) or frame.mask_roi[aim.view][v, u] < 0.5:
            return  # outside the lit part, or not seen through its view
        if abs(frame.depth_roi[v, u] - z) > AIM_DEPTH_TOLERANCE_MM:
            return  # hidden (behind the iris)
        sigma = max(0.5, 0.5 * aim.diameter_mm * camera.fx / z / 1.1774)  # FWHM = the spot's diameter
        r = int(math.ceil(3.0 * sigma))
        ua, ub, va, vb = max(0, u - r), min(w, u + r + 1), max(0, v - r), min(h, v + r + 1)
        yy, xx = np.mgrid[va:vb, ua:ub]
        g = np.exp(-0.5 * ((xx - q[0]) ** 2 + (yy - q[1]) ** 2) / sigma ** 2) * aim.power
        add = g[..., None] * 255.0 * np.asarray(aim.color)
        lit[va:vb, ua:ub] = np.clip(lit[va:vb, ua:ub] + add, 0, 255).astype(np.uint8)
        frame.aim_px = (u + x0, v + y0)

    def close(self) -> None:
        """Free the GL context."""
        self.gl.close()

    def __enter__(self) -> SlitLampRenderer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
