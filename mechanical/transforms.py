"""Rotations and rigid transforms between the frames of DESIGN.md.

Conventions: a transform is named to <- from (``T_rig_eye`` maps eye-frame points to rig-frame points), 4x4
homogeneous matrices in millimetres; quaternions are (w, x, y, z), unit norm. The gimbal's three angles are applied
as ``R = Rx(a) @ Ry(b) @ Rz(c)``: the outer ring turns about the rig's x axis, the middle ring about the (turned) y
axis, the eyeball about its own visual axis z.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def gimbal_rotation(angles_rad: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the gimbal for angles (3,) in radians, ``Rx(a) @ Ry(b) @ Rz(c)``."""
    return Rotation.from_euler("XYZ", np.asarray(angles_rad, dtype=float)).as_matrix()


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (3, 3), with w >= 0."""
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q


def matrix_from_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z); the quaternion need not be normalised."""
    return Rotation.from_quat(np.asarray(q_wxyz, dtype=float), scalar_first=True).as_matrix()


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a rotation (3, 3) and a translation (3,) in mm."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def T_about(R: np.ndarray, center_mm: np.ndarray) -> np.ndarray:
    """4x4 transform that turns points by the rotation ``R`` (3, 3) about ``center_mm`` (3,), mm: ``[R | c - R c]``,
    so ``p -> R (p - c) + c`` and the centre stays put (``T_rig_eye`` of an eye turned about its gimbal centre)."""
    c = np.asarray(center_mm, dtype=float)
    return make_T(R, c - R @ c)


def apply_T(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3) in mm."""
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def T_from_rt(rt: np.ndarray) -> np.ndarray:
    """4x4 transform from mrcal's rt form (Rodrigues rotation, translation in mm)."""
    return make_T(Rotation.from_rotvec(np.asarray(rt[:3], dtype=float)).as_matrix(), np.asarray(rt[3:6], dtype=float))


def rt_from_T(T: np.ndarray) -> np.ndarray:
    """mrcal's rt form (6,) of a 4x4 transform."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def look_at_rt_cam_rig(position_mm: np.ndarray, target_mm: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """mrcal ``rt_cam_rig`` of a camera at ``position_mm`` whose optical axis (+z) points at ``target_mm``.

    The camera's +y (image down) is chosen as close as possible to ``-up_hint`` projected off the axis, so that
    ``up_hint`` appears towards the top of the image.
    """
    z = np.asarray(target_mm, float) - np.asarray(position_mm, float)
    z /= np.linalg.norm(z)
    y = -np.asarray(up_hint, float)
    y = y - z * (y @ z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("up_hint is parallel to the camera's optical axis")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R_rig_cam = np.column_stack([x, y, z])
    T_rig_cam = make_T(R_rig_cam, np.asarray(position_mm, float))
    return rt_from_T(invert_T(T_rig_cam))
