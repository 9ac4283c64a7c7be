"""Culling by portal: the parts of a mesh that can be seen only through a round opening in an occluder.

The retina is seen from the microscope only through the pupil; the iris hides the rest, and the depth test rejects
those fragments, but a CPU rasteriser still sets up and scans every hidden triangle (about a third of a frame's
geometry cost and of its fill). A mesh with a chunk table (faces grouped into contiguous patches) is drawn, per
view, as the runs of patches that the pupil can show.

A patch can be seen through the disc (centre ``(0, 0, z)``, ``radius``, in the mesh's frame) from a camera centre
``c`` above the disc's plane only if a ray from ``c`` through the disc meets it. Those rays lie in the circular cone
about the axis from ``c`` to the disc's centre whose half-angle reaches the farthest corner of a polygon
circumscribed about the disc (a cone narrower than a right angle is convex: holding the corners, it holds the
polygon and the disc); a patch inside its bounding sphere meets the cone only if the sphere's centre lies within the
half-angle plus the sphere's angular radius (``asin(r / d)``) of the axis. The test is conservative, and per view a
few operations on one number a patch (the retina's 2304 patches: 0.12 ms a view, where projecting every vertex onto
the plane took 1.15 ms, for 4 % more patches drawn).
"""

from __future__ import annotations

import numpy as np

from render.errors import SceneError

__all__ = ["RIM_CORNERS", "PortalCuller", "chunk_runs"]

RIM_CORNERS = 64  # the polygon about the portal's disc that the per-view cone is fitted to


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
        # Each patch's vertex ids, padded to the largest patch by repeating its first vertex (a repeat changes
        # neither the patch's bounding disc nor its test, and keeps the per-view work one vectorised pass).
        patches = [np.unique(f[c[k]:c[k + 1]]) for k in range(len(c) - 1)]
        width = max(len(u) for u in patches)
        ids = np.stack([np.pad(u, (0, width - len(u)), mode="edge") for u in patches])
        count = np.array([len(u) for u in patches], float)[:, None]
        self.patch_ids = ids  # (K, V): each patch's vertex ids, padded
        # Each patch's bounding sphere: the mean of its own vertices and the farthest of them.
        pv = v[ids]  # (K, V, 3)
        self._centre = (pv * ((np.arange(width)[None, :] < count) / count)[..., None]).sum(axis=1)  # (K, 3)
        self._radius = np.sqrt(((pv - self._centre[:, None]) ** 2).sum(axis=2).max(axis=1))  # (K,)
        self.set_radius(portal_radius_mm + margin_mm)

    def set_radius(self, radius_mm: float) -> None:
        """Make the portal's disc ``radius_mm`` (> 0) across from now on (a view that shows what lies just behind
        the occluder's rim: an out-of-focus rim's blur reaches there).

        Raises:
            SceneError: a radius that is not a finite number > 0.
        """
        r = float(radius_mm)
        if not (np.isfinite(r) and r > 0):
            raise SceneError(f"portal radius_mm = {radius_mm!r}: must be a finite number > 0")
        self.radius_mm = r
        # The disc's rim as the corners of a circumscribed polygon (it holds the disc).
        a = np.linspace(0.0, 2.0 * np.pi, RIM_CORNERS, endpoint=False)
        self._rim = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) * (r / np.cos(np.pi / RIM_CORNERS))
        self._rim[:, 2] = self.portal_z_mm

    def visible(self, cam_mm: np.ndarray) -> np.ndarray:
        """Patches (K,) bool that may be seen through the portal from the camera centre ``cam_mm`` (3,) in the
        mesh's frame; all of them when the camera is not above the portal plane (a wide-angle lens inside the
        eye)."""
        c = np.asarray(cam_mm, float)
        if c[2] <= self.portal_z_mm:
            return np.ones(len(self._radius), bool)
        # Every ray from the camera through the disc lies in the cone about the axis to the disc's centre whose
        # half-angle reaches the circumscribed polygon's farthest corner (the cone is convex and holds the
        # polygon's corners, so the polygon); a patch seen through the disc has a point in that cone, so its
        # sphere's centre lies within the half-angle plus the sphere's own angular radius of the axis.
        axis = np.array([0.0, 0.0, self.portal_z_mm]) - c
        axis /= np.linalg.norm(axis)
        rim = self._rim - c
        half = float(np.arccos(np.min(rim @ axis / np.linalg.norm(rim, axis=1))))
        d = self._centre - c
        dist = np.sqrt(np.einsum("ki,ki->k", d, d))
        off = np.arccos(np.clip(d @ axis / dist, -1.0, 1.0))
        spread = np.arcsin(np.minimum(self._radius / dist, 1.0))
        return off <= half + spread + 1e-9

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
