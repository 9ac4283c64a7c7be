"""Rig registration: put the ``rig`` frame on the mechanical eye, so calibrated models can be used by ``tracking``.

A calibration's reference frame is camera 0. The ``rig`` frame has its origin at the gimbal centre, and at rest its
axes are the eye's (DESIGN.md). Both are found from an LED stream recorded while the eye is swept through its
rotations, starting at rest: the equator LEDs, triangulated with the new models, lie on a sphere about the gimbal
centre (a robust sphere fit gives it); at rest the directions from the centre to ``eye_a`` and ``eye_b`` are the rig
description's (their Kabsch fit gives the axes). Of the two ways to name the two LEDs, the one that puts the cameras
below the eye (rig z < 0, where they are mounted) is taken.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from mechanical.rig import EQUATOR_LEDS, ON_SPHERE_TOLERANCE_MM, Rig

# A triangulated point is on the equator sphere within this distance (mm).
SPHERE_INLIER_MM = 0.15
# The fewest on-sphere points a registration accepts.
MIN_SPHERE_POINTS = 50
# An LED moves less than this (mm) between exposures of a sweep (20 deg/s at 12 mm and 250 Hz is 0.02 mm).
TRACK_GATE_MM = 1.0
# A track shorter than this (exposures) is noise, not an LED.
MIN_TRACK_POINTS = 20


class RegistrationError(CalibrationError):
    """A sweep the rig frame cannot be found from; the message says what was missing."""


@dataclass
class Registration:
    """Where the rig frame is, relative to the calibration's reference (camera 0).

    Attributes:
        rt_rig_ref: mrcal rt (6,) mapping reference-frame points to rig-frame points, mm.
        center_ref_mm: the gimbal centre in the reference frame (3,), mm.
        radius_mm: the fitted sphere's radius, mm (compare with the rig's eye radius: a wrong board spacing shows).
        rms_mm: RMS distance of the on-sphere points from the sphere, mm.
        points: how many triangulated LED positions the sphere was fitted to.
        frames: frames of the stream used.
        rest_ref_mm: the two LEDs at rest in the reference frame, name -> (3,), mm.
        angle_error_deg: the angle between the two LEDs seen from the centre, minus the rig description's, deg.
    """

    rt_rig_ref: np.ndarray
    center_ref_mm: np.ndarray
    radius_mm: float
    rms_mm: float
    points: int
    frames: int
    rest_ref_mm: dict[str, np.ndarray]
    angle_error_deg: float

    def summary(self) -> dict:
        """The figures for the report (JSON-friendly)."""
        return {"frames": self.frames, "points": self.points, "rms_mm": self.rms_mm,
                "radii_mm": [self.radius_mm], "center_ref_mm": [float(x) for x in self.center_ref_mm],
                "rt_rig_ref": [float(x) for x in self.rt_rig_ref], "angle_error_deg": self.angle_error_deg}


def fit_sphere(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points (N, 3) mm (algebraic fit): centre (3,) and radius, mm."""
    p = np.asarray(p, float)
    A = np.column_stack([2 * p, np.ones(len(p))])
    b = np.sum(p**2, axis=1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = x[:3]
    return c, float(np.sqrt(max(x[3] + c @ c, 0.0)))


def _tracks(points: list[list[np.ndarray]], gate_mm: float = TRACK_GATE_MM) -> list[list[tuple[int, np.ndarray]]]:
    """Chain each frame's points to the nearest point of the previous frame within ``gate_mm``: (frame, p) lists."""
    tracks: list[list[tuple[int, np.ndarray]]] = []
    open_: list[int] = []
    for k, pts in enumerate(points):
        taken: set[int] = set()
        now = []
        for p in pts:
            best, dist = None, gate_mm
            for t in open_:
                if t in taken:
                    continue
                d = float(np.linalg.norm(tracks[t][-1][1] - p))
                if d < dist:
                    best, dist = t, d
            if best is None:
                tracks.append([(k, p)])
                best = len(tracks) - 1
            else:
                tracks[best].append((k, p))
            taken.add(best)
            now.append(best)
        open_ = now
    return tracks


def fit_common_centre(tracks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares centre (3,) of spheres with one radius per track of points (N_k, 3) mm.

    Returns:
        centre (3,) mm, radii (K,) mm, and per track the RMS distance of its points from its sphere, mm.
    """
    K = len(tracks)
    rows, rhs = [], []
    for k, p in enumerate(tracks):
        a = np.zeros((len(p), 3 + K))
        a[:, :3] = 2 * p
        a[:, 3 + k] = 1.0
        rows.append(a)
        rhs.append(np.sum(p**2, axis=1))
    x, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    c = x[:3]
    radii = np.sqrt(np.maximum(x[3:] + c @ c, 0.0))
    rms = np.array([np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - r) ** 2)) for p, r in zip(tracks, radii,
                                                                                               strict=True)])
    return c, radii, rms


def _rotation_from_directions(src: list[np.ndarray], dst: list[np.ndarray]) -> np.ndarray:
    """Kabsch: the rotation (3, 3) taking unit vectors ``src`` (with their cross product) onto ``dst``."""
    s = [*src, np.cross(src[0], src[1])]
    d = [*dst, np.cross(dst[0], dst[1])]
    H = sum(np.outer(a / np.linalg.norm(a), b / np.linalg.norm(b)) for a, b in zip(s, d, strict=True))
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def register(models_ref: list, frames: list[list[np.ndarray | None]], rig: Rig, rest_frames: int = 50,
             seed: int = 0) -> Registration:
    """Find the rig frame from the spots of a sweep of the eye, starting at rest.

    Args:
        models_ref: the calibrated models (extrinsics relative to camera 0).
        frames: per exposure, per camera its spots (N, 4) [u, v, flux, area] or None; the first ``rest_frames``
            exposures have the eye at rest.
        rig: the rig description (eye radius, the LEDs' positions in the eye frame, the cameras' side).
        rest_frames: exposures at rest at the start.
        seed: seeds the robust fit.

    Raises:
        RegistrationError: too few LED positions on a sphere, no two LEDs at rest, or geometry that does not match
            the rig description.
    """
    import mrcal

    from tracking.correspond import acquire
    from tracking.triangulate import Triangulator

    tri = Triangulator(models_ref)
    pts: list[list[np.ndarray]] = []
    for spots in frames:
        clean = [np.zeros((0, 4)) if s is None else np.asarray(s, float).reshape(-1, 4) for s in spots]
        pts.append([c.p_mm for c in acquire(tri, clean) if sum(s >= 0 for s in c.spots) >= 2])
    n = sum(len(p) for p in pts)
    if n < MIN_SPHERE_POINTS:
        raise RegistrationError(f"the sweep gave {n} triangulated LED positions; registration needs at least "
                                f"{MIN_SPHERE_POINTS} (is the eye in view, and swept through its rotations?)")
    tracks = [t for t in _tracks(pts) if len(t) >= MIN_TRACK_POINTS]
    arrays = [np.array([p for _, p in t]) for t in tracks]
    if not arrays:
        raise RegistrationError("no LED was followed through the sweep")
    # Drop what does not turn rigidly about one centre (an instrument moved in its trocar, a reflection), worst first.
    while True:
        centre, radii, rms = fit_common_centre(arrays)
        worst = int(np.argmax(rms))
        if rms[worst] <= SPHERE_INLIER_MM or len(arrays) == 1:
            break
        del arrays[worst], tracks[worst]
    equator = [k for k, r in enumerate(radii) if abs(r - rig.eye_radius_mm) < ON_SPHERE_TOLERANCE_MM]
    n_points = sum(len(arrays[k]) for k in equator)
    if n_points < MIN_SPHERE_POINTS:
        raise RegistrationError(f"only {n_points} LED positions lie on a sphere of the eye's radius "
                                f"({rig.eye_radius_mm} mm) about a common centre; registration needs at least "
                                f"{MIN_SPHERE_POINTS} (sweep the eye through its rotations)")
    centre, radii_eq, rms_eq = fit_common_centre([arrays[k] for k in equator])
    radius = float(np.average(radii_eq, weights=[len(arrays[k]) for k in equator]))
    rms = float(np.sqrt(np.average(rms_eq**2, weights=[len(arrays[k]) for k in equator])))
    rest = np.array([p for k in equator for f, p in tracks[k] if f < rest_frames])
    if len(rest) < 4:
        raise RegistrationError(f"fewer than two equator LEDs seen in the first {rest_frames} frames (the rest pose)")
    # Two clusters: split by the direction of largest spread.
    d = rest - rest.mean(axis=0)
    axis = np.linalg.svd(d, full_matrices=False)[2][0]
    side = d @ axis > 0
    a1, a2 = rest[side].mean(axis=0), rest[~side].mean(axis=0)
    if np.linalg.norm(a1 - a2) < 0.5 * radius:
        raise RegistrationError("the two equator LEDs at rest could not be told apart")
    la, lb = (rig.leds[n] - rig.eye_center_mm for n in EQUATOR_LEDS)
    centers_ref = np.array([mrcal.invert_rt(m.rt_cam_ref())[3:] for m in models_ref])
    best = None
    for pa, pb in ((a1, a2), (a2, a1)):
        R = _rotation_from_directions([pa - centre, pb - centre], [la, lb])
        t = rig.eye_center_mm - R @ centre
        z = float(np.mean((centers_ref @ R.T + t)[:, 2] - rig.eye_center_mm[2]))
        if best is None or z < best[0]:
            best = (z, R, t, pa, pb)
    z, R, t, pa, pb = best
    if z >= 0:
        raise RegistrationError("neither naming of the equator LEDs puts the cameras below the eye")

    def angle(u: np.ndarray, v: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))

    err = angle(pa - centre, pb - centre) - angle(la, lb)
    if abs(err) > 3.0:
        raise RegistrationError(f"the LEDs at rest are {angle(pa - centre, pb - centre):.1f} deg apart seen from the "
                                f"fitted centre; the rig description says {angle(la, lb):.1f} deg")
    rt_rig_ref = np.concatenate([mrcal.r_from_R(R), t])
    return Registration(rt_rig_ref=rt_rig_ref, center_ref_mm=centre, radius_mm=radius, rms_mm=rms,
                        points=int(n_points), frames=len(frames), rest_ref_mm={"eye_a": pa, "eye_b": pb},
                        angle_error_deg=err)


def read_sweep(stream: str | Path, n_cameras: int) -> list[list[np.ndarray | None]]:
    """The spots of every exposure of an LED stream (per exposure, per camera (N, 4) or None).

    Raises:
        tracking.stream.StreamError: not a readable stream.
    """
    from tracking.replay import read_frames
    from tracking.stream import ScanResult

    result = ScanResult()
    frames = [f.spots for f in read_frames(Path(stream), result, lambda: n_cameras)]
    if result.error and not frames:
        from tracking.stream import StreamError

        raise StreamError(f"{stream}: {result.error}")
    return frames


def models_in_rig_frame(models_ref: list, rt_rig_ref: np.ndarray) -> list:
    """Copies of the models with extrinsics ``rt_cam_rig`` (mm), keeping their optimisation inputs."""
    import mrcal

    rt_ref_rig = mrcal.invert_rt(np.asarray(rt_rig_ref, float))
    out = []
    for m in models_ref:
        copy = mrcal.cameramodel(m)
        copy.rt_cam_ref(mrcal.compose_rt(m.rt_cam_ref(), rt_ref_rig))
        out.append(copy)
    return out
