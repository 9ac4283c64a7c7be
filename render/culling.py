"""Culling by portal: the parts of a mesh that can be seen only through a round opening in an occluder.

The retina is seen from the microscope only through the pupil; the iris hides the rest, and the depth test rejects
those fragments, but a CPU rasteriser still sets up and scans every hidden triangle (about a third of a frame's
geometry cost and of its fill). A mesh with a chunk table (faces grouped into contiguous patches) is drawn, per
view, as the runs of patches that the pupil can show.

A patch can be seen through the disc (centre ``(0, 0, z)``, ``radius``, in the mesh's frame) from a camera centre
``c`` above the disc's plane only if its central projection from ``c`` onto that plane meets the disc. Central
projection maps each triangle in front of ``c`` onto the triangle of its projected vertices, so the patch's shadow
lies within the disc around its projected vertices' mean that holds them all: the test is conservative.
"""

from __future__ import annotations

import numpy as np

from render.errors import SceneError

__all__ = ["PortalCuller", "chunk_runs"]


class PortalCuller:
    """The patches of a chunked mesh visible through a disc in the plane ``z = portal_z_mm`` of the mesh's frame.

    Args:
        vertices: (N, 3) mm, the mesh's frame; every vertex lies below the portal plane.
        faces: (M, 3) vertex indices, grouped by patch.
        chunks: (K + 1,) face offsets: patch k is ``faces[chunks[k]:chunks[k + 1]]``.
        portal_z_mm, portal_radius_mm: the disc (centred on the frame's z axis).
        margin_mm: added to the radius (the occluder's rim is a polygon, edges are anti-aliased).

    Raises:
        SceneError: a vertex at or above the portal plane, or chunk offsets that do not cover ``faces``.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, chunks: np.ndarray, portal_z_mm: float,
                 portal_radius_mm: float, margin_mm: float = 0.05):
        v = np.asarray(vertices, float)
        f = np.asarray(faces)
        c = np.asarray(chunks, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or v[:, 2].max() > portal_z_mm + 1e-6:
            raise SceneError(f"vertices: shape {v.shape}, must be (N, 3) and below the portal plane z = "
                             f"{portal_z_mm} mm (highest {v[:, 2].max():.3f} mm)")
        if c.ndim != 1 or len(c) < 2 or c[0] != 0 or c[-1] != len(f) or np.any(np.diff(c) < 0):
            raise SceneError(f"chunks: {len(c)} offsets must rise from 0 to the face count {len(f)}")
        self.vertices = v
        self.chunks = c
        self.portal_z_mm = float(portal_z_mm)
        self.radius_mm = float(portal_radius_mm + margin_mm)
        # Each patch's vertex ids, padded to the largest patch by repeating its first vertex (a repeat changes
        # neither the patch's bounding disc nor its test, and keeps the per-view work one vectorised pass).
        patches = [np.unique(f[c[k]:c[k + 1]]) for k in range(len(c) - 1)]
        width = max(len(u) for u in patches)
        ids = np.stack([np.pad(u, (0, width - len(u)), mode="edge") for u in patches])
        count = np.array([len(u) for u in patches], float)[:, None]
        self.patch_ids = ids  # (K, V): each patch's vertex ids, padded
        self._xy = v[ids, :2]  # (K, V, 2)
        self._z = v[ids, 2]  # (K, V)
        self._weight = (np.arange(width)[None, :] < count) / count  # (K, V): a patch's mean over its own vertices

    def visible(self, cam_mm: np.ndarray) -> np.ndarray:
        """Patches (K,) bool that may be seen through the portal from the camera centre ``cam_mm`` (3,) in the
        mesh's frame; all of them when the camera is not above the portal plane (a wide-angle lens inside the
        eye)."""
        c = np.asarray(cam_mm, float)
        if c[2] <= self.portal_z_mm:
            return np.ones(len(self._z), bool)
        t = (self.portal_z_mm - c[2]) / (self._z - c[2])
        x = c[:2] + t[..., None] * (self._xy - c[:2])  # (K, V, 2): where the rays from the camera cross the plane
        mean = np.einsum("kv,kvi->ki", self._weight, x)
        d = x - mean[:, None]
        spread = np.sqrt((d * d).sum(axis=2).max(axis=1))
        return np.sqrt((mean * mean).sum(axis=1)) < self.radius_mm + spread

    def face_runs(self, cam_mm: np.ndarray) -> list[tuple[int, int]]:
        """The faces to draw from ``cam_mm`` (3,), mesh frame: runs ``(first_face, n_faces)`` of adjacent visible
        patches."""
        return chunk_runs(self.visible(cam_mm), self.chunks)


def chunk_runs(patches: np.ndarray, chunks: np.ndarray) -> list[tuple[int, int]]:
    """The faces of the patches where ``patches`` (K,) bool is set, as runs ``(first_face, n_faces)`` of adjacent
    patches, given the patches' face offsets ``chunks`` (K + 1,)."""
    p = np.concatenate([[False], np.asarray(patches, bool), [False]])
    edges = np.flatnonzero(p[1:] != p[:-1])
    return [(int(chunks[a]), int(chunks[b] - chunks[a])) for a, b in zip(edges[0::2], edges[1::2], strict=True)]
