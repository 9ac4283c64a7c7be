"""Eye and instrument poses from triangulated LEDs.

The eye turns about its known centre, so two equator LEDs fix its rotation: the rotation that takes the LEDs' eye-frame
directions (and their cross product) to the observed ones, by SVD (Kabsch). Each instrument pivots in a trocar that
turns with the eye: its axis runs from the trocar to the tracked tip, its depth is their distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mechanical.transforms import quat_from_matrix


@dataclass(frozen=True)
class ToolPose:
    """One instrument, rig frame: tip (3,) mm, unit axis (3,) from the trocar to the tip, insertion depth mm."""

    tip_mm: np.ndarray
    axis: np.ndarray
    depth_mm: float
    trocar_mm: np.ndarray


def eye_rotation(observed: dict[str, np.ndarray], leds_eye: dict[str, np.ndarray], center_mm: np.ndarray,
                 previous: np.ndarray | None = None) -> np.ndarray | None:
    """Rotation matrix (3, 3) eye -> rig about ``center_mm`` from the equator LEDs seen.

    Args:
        observed: LED name -> rig-frame position (3,) mm, for the equator LEDs tracked this frame.
        leds_eye: LED name -> eye-frame position (3,) mm (the rig description).
        center_mm: the eye centre (3,), rig frame.
        previous: the last rotation; with only one LED seen, the smallest rotation from it that brings that LED's
            direction onto the observation is returned (the roll about that LED's direction stays as it was).

    Returns:
        The rotation, or None when no LED is seen and there is no previous rotation to keep (never invented).
    """
    names = [n for n in leds_eye if n in observed]
    if len(names) >= 2:
        a = np.array([leds_eye[n] - center_mm for n in names])
        b = np.array([observed[n] - center_mm for n in names])
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        a = np.vstack([a, _cross(a[0], a[1])])
        b = np.vstack([b, _cross(b[0], b[1])])
        U, _, Vt = np.linalg.svd(b.T @ a)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        return U @ D @ Vt
    if len(names) == 1 and previous is not None:
        n = names[0]
        predicted = previous @ (leds_eye[n] - center_mm)
        seen = observed[n] - center_mm
        return _align(predicted, seen) @ previous
    return previous


def eye_rotation_batch(a_rig: np.ndarray, b_rig: np.ndarray, a_eye: np.ndarray, b_eye: np.ndarray,
                       center_mm: np.ndarray) -> np.ndarray:
    """Rotations (B, 3, 3) eye -> rig from both equator LEDs seen in each of B frames (the two-LED case of
    :func:`eye_rotation`, vectorised).

    Args:
        a_rig, b_rig: (B, 3) observed positions of the two equator LEDs, rig frame, mm.
        a_eye, b_eye: (3,) their eye-frame positions, mm.
        center_mm: the eye centre (3,).
    """
    def unit(v):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    ua, ub = unit(a_eye - center_mm), unit(b_eye - center_mm)
    A = np.stack([ua, ub, np.cross(ua, ub)])  # (3, 3) rows
    oa, ob = unit(a_rig - center_mm), unit(b_rig - center_mm)
    Bm = np.stack([oa, ob, np.cross(oa, ob)], axis=1)  # (B, 3, 3) rows
    H = np.einsum("bki,kj->bij", Bm, A)  # sum_k b_k a_k^T
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v of two 3-vectors (np.cross costs more than the arithmetic for one pair, per frame)."""
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _align(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction u onto direction v (3, 3)."""
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    axis = _cross(u, v)
    s, c = np.linalg.norm(axis), float(u @ v)
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def tool_pose(tip_mm: np.ndarray, trocar_eye: np.ndarray, R_rig_eye: np.ndarray, center_mm: np.ndarray) -> ToolPose:
    """The instrument's pose from its tracked tip and its trocar (eye frame), rig frame, mm."""
    trocar = center_mm + R_rig_eye @ (trocar_eye - center_mm)
    d = tip_mm - trocar
    depth = float(np.linalg.norm(d))
    return ToolPose(tip_mm=tip_mm, axis=d / depth, depth_mm=depth, trocar_mm=trocar)


def quaternion(R: np.ndarray) -> list[float]:
    """(w, x, y, z) of a rotation, w >= 0."""
    return [float(x) for x in quat_from_matrix(R)]
