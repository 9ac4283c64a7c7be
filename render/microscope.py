"""The stereo microscope: two pinhole cameras above the eye looking down through the pupil.

Rig frame, mm. The microscope's axis is the rig's ``-z`` through ``(0, 0)``: the two camera centres lie
``baseline_mm`` apart along the rig's ``x`` (left eye at ``-x``), ``height_mm`` above the eye centre, and each is
turned to look at the convergence point on the axis, ``convergence_mm`` below them (toe-in), so a point at that
distance has zero disparity, nearer points are crossed (left image right of the right one) and farther ones
uncrossed. ``focus_mm`` is the distance of the focal plane (the convergence distance when that is not given), where
the image is sharp if a depth of field is drawn. ``zoom`` scales the focal length (``fov_deg`` is the horizontal
field at zoom 1).

Cameras follow mrcal: ``x`` right, ``y`` down, ``z`` forward; in the image ``+x`` of the rig (the surgeon's right)
is to the right and ``+y`` (the patient's head) is up. Pixel coordinates are mrcal's: the centre of the top-left
pixel is (0, 0).

The wide-angle viewing lens (a BIOM-like non-contact system) is approximated by moving the pair's centres of
projection down to the eye's nodal point, just behind the pupil, with a wide field: it sees the periphery out to the
ora serrata, upright (the system's image inverter is assumed), with the stereo angle of the microscope.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from render.errors import SceneError


@dataclass(frozen=True)
class MicroscopeSettings:
    """Settings of the stereo microscope (see the module docstring).

    Attributes:
        width, height: pixels per eye.
        height_mm: the camera centres' height above the eye centre (rig z), mm.
        baseline_mm: distance between the two camera centres, mm.
        convergence_mm: distance from the centres (along the axis) to where the two optical axes cross, mm;
            None: ``focus_mm``.
        focus_mm: distance from the centres to the focal plane, mm; None: to the posterior pole.
        zoom: focal-length factor (1: ``fov_deg`` across the image).
        fov_deg: horizontal field of view at zoom 1, degrees.
        wide_angle: the wide-angle viewing-lens approximation.
        znear_mm, zfar_mm: clip planes, mm.
    """

    width: int = 640
    height: int = 480
    height_mm: float = 36.0
    baseline_mm: float = 4.0
    convergence_mm: float | None = None
    focus_mm: float | None = None
    zoom: float = 1.0
    fov_deg: float = 34.0
    wide_angle: bool = False
    znear_mm: float = 1.0
    zfar_mm: float = 200.0

    @staticmethod
    def wide(width: int = 640, height: int = 480) -> MicroscopeSettings:
        """The wide-angle viewing-lens preset: centres at the eye's nodal point, a 110-degree field."""
        return MicroscopeSettings(width=width, height=height, height_mm=6.5, baseline_mm=1.0, fov_deg=110.0,
                                  wide_angle=True, znear_mm=0.3)


@dataclass(frozen=True)
class StereoCamera:
    """One camera of the pair: intrinsics (mrcal convention) and pose.

    Attributes:
        name: ``left`` or ``right``.
        fx, fy, cx, cy: pinhole intrinsics, pixels (``cx, cy``: the principal point, mrcal pixel centres).
        width, height: pixels.
        T_rig_cam: 4x4 camera -> rig (camera frame as mrcal's: x right, y down, z forward).
    """

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    T_rig_cam: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix (mrcal pixel centres)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_rig_mm: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of rig points (..., 3) mm (mrcal convention, centre of the top-left pixel
        at (0, 0)). Points behind the camera give NaN."""
        p = np.asarray(p_rig_mm, dtype=float)
        T_cam_rig = np.linalg.inv(self.T_rig_cam)
        pc = p @ T_cam_rig[:3, :3].T + T_cam_rig[:3, 3]
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(z > 0, self.fx * pc[..., 0] / z + self.cx, np.nan)
            v = np.where(z > 0, self.fy * pc[..., 1] / z + self.cy, np.nan)
        return np.stack([u, v], axis=-1)

    def depth_mm(self, p_rig_mm: np.ndarray) -> np.ndarray:
        """Depth (...,) mm of rig points along this camera's optical axis."""
        T_cam_rig = np.linalg.inv(self.T_rig_cam)
        return (np.asarray(p_rig_mm, float) @ T_cam_rig[2, :3]) + T_cam_rig[2, 3]

    def gl_pose(self) -> np.ndarray:
        """The pose of the pyrender camera node (OpenGL convention: looking down its -z, y up)."""
        return self.T_rig_cam @ np.diag([1.0, -1.0, -1.0, 1.0])

    def gl_intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) for ``pyrender.IntrinsicsCamera``: its principal point counts from the top-left pixel's
        corner, mrcal's from its centre, hence the half pixel."""
        return self.fx, self.fy, self.cx + 0.5, self.cy + 0.5


class Microscope:
    """The stereo pair for ``settings`` above an eye of ``eye_radius_mm`` centred at ``eye_center_mm`` (rig)."""

    def __init__(self, settings: MicroscopeSettings = MicroscopeSettings(), eye_radius_mm: float = 12.0,
                 eye_center_mm: np.ndarray | None = None):
        s = settings
        if s.width <= 0 or s.height <= 0:
            raise SceneError(f"microscope: image size {s.width}x{s.height} must be positive")
        if s.zoom <= 0 or not 0 < s.fov_deg < 170:
            raise SceneError(f"microscope: zoom {s.zoom} must be > 0 and fov_deg {s.fov_deg} in (0, 170)")
        if s.baseline_mm < 0:
            raise SceneError(f"microscope: baseline_mm {s.baseline_mm} must be >= 0")
        self.settings = s
        self.eye_center_mm = np.zeros(3) if eye_center_mm is None else np.asarray(eye_center_mm, float)
        self.eye_radius_mm = float(eye_radius_mm)
        top = self.eye_center_mm + [0.0, 0.0, s.height_mm]
        self.focus_mm = float(s.focus_mm if s.focus_mm is not None else s.height_mm + eye_radius_mm)
        self.convergence_mm = float(s.convergence_mm if s.convergence_mm is not None else self.focus_mm)
        if self.focus_mm <= 0 or self.convergence_mm <= 0:
            raise SceneError(f"microscope: focus {self.focus_mm} mm and convergence {self.convergence_mm} mm must "
                             "be positive")
        f = s.zoom * (s.width / 2.0) / math.tan(math.radians(s.fov_deg) / 2.0)
        cx, cy = (s.width - 1) / 2.0, (s.height - 1) / 2.0
        target = top - [0.0, 0.0, self.convergence_mm]
        cams = []
        for name, sign in (("left", -1.0), ("right", 1.0)):
            c = top + [sign * s.baseline_mm / 2.0, 0.0, 0.0]
            z = target - c
            z /= np.linalg.norm(z)
            x = np.cross(np.array([0.0, -1.0, 0.0]), z)
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            T = np.eye(4)
            T[:3, :3] = np.stack([x, y, z], axis=1)
            T[:3, 3] = c
            cams.append(StereoCamera(name, f, f, cx, cy, s.width, s.height, T))
        self.left, self.right = cams

    @property
    def cameras(self) -> tuple[StereoCamera, StereoCamera]:
        """(left, right)."""
        return self.left, self.right

    def with_settings(self, **changes) -> Microscope:
        """The same microscope with some settings changed (``zoom=2.0``, ``baseline_mm=3.0``, ...)."""
        return Microscope(replace(self.settings, **changes), self.eye_radius_mm, self.eye_center_mm)

    def expected_disparity_px(self, distance_mm: float) -> float:
        """Horizontal disparity ``u_left - u_right`` (px) of a point on the microscope's axis ``distance_mm``
        below the camera centres: ``2 f tan(atan(b / 2d) - atan(b / 2c))`` for baseline ``b``, convergence ``c``
        (positive: nearer than the convergence point)."""
        b, c = self.settings.baseline_mm, self.convergence_mm
        return 2.0 * self.left.fx * math.tan(math.atan(b / (2.0 * distance_mm)) - math.atan(b / (2.0 * c)))
