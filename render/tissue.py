"""Tissue for drawing: the epiretinal membrane as a translucent mesh updated every frame from plain arrays.

``render`` never imports ``biomech``: it receives the arrays of ``SimState.tissue``: ``vertices`` (N, 3) float32
mm rig frame, ``triangles`` (M, 3) int32 (only intact ones: a tear is a hole), ``detached`` (N,) float32 0..1.

Positions change every frame and the triangle list when the membrane tears; the mesh node stays in the scene
(no rebuild), its GL buffers are refilled in place.

Seams for what no stage produces yet (no stand-ins are drawn): the remaining vitreous (to be drawn faintly, from
the vitreous stage's arrays, as a second translucent layer beside this one) and burns / damage marks on the retina
(from the contact and laser stages, as marks in the eye frame). Each joins as one more ``SimState.tissue`` key and
one more layer class here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

MEMBRANE_RGBA = (0.92, 0.93, 0.96, 0.42)  # a thin, greyish, glistening sheet
DETACHED_RGBA = (1.0, 1.0, 1.0, 0.62)  # a peeled flap scatters more light: whiter, less transparent


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (N, 3) of a triangle mesh; vertices of no triangle get (0, 0, 1)."""
    v = vertices.astype(np.float64)
    if len(triangles) == 0:
        return np.tile(np.array([0.0, 0.0, 1.0]), (len(v), 1))
    t = triangles
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        for c in range(3):
            n[:, c] += np.bincount(t[:, k], weights=fn[:, c], minlength=len(v))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(length > 1e-12, n / np.maximum(length, 1e-12), [0.0, 0.0, 1.0])
    return out


def check_membrane(tissue: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The membrane arrays of ``tissue`` checked: vertices (N, 3) float32, triangles (M, 3) int32, detached (N,).

    Raises:
        ValueError: a missing key, a wrong shape, a non-finite vertex, or a triangle index out of range; the
            message names the key.
    """
    for key in ("vertices", "triangles"):
        if key not in tissue:
            raise ValueError(f"tissue[{key!r}]: missing")
    v = np.asarray(tissue["vertices"], dtype=np.float32)
    t = np.asarray(tissue["triangles"])
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"tissue['vertices']: shape {v.shape}, expected (N, 3)")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"tissue['vertices']: {int((~np.isfinite(v)).any(axis=1).sum())} non-finite vertices")
    if t.size == 0:
        t = np.zeros((0, 3), np.int32)
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"tissue['triangles']: shape {t.shape} dtype {t.dtype}, expected (M, 3) integers")
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError(f"tissue['triangles']: indices in [{t.min()}, {t.max()}] outside [0, {len(v)})")
    d = tissue.get("detached")
    d = np.zeros(len(v), np.float32) if d is None else np.asarray(d, dtype=np.float32)
    if d.shape != (len(v),):
        raise ValueError(f"tissue['detached']: shape {d.shape}, expected ({len(v)},)")
    return v, t.astype(np.int32), np.clip(d, 0.0, 1.0)


class MembraneLayer:
    """The membrane's pyrender mesh: one node, its buffers refilled by :meth:`update`.

    The primitive is double-sided and translucent (alpha blending, drawn after the opaque meshes); it does not cast
    shadows (a thin, clear sheet). Colour goes from the attached membrane's to a whiter flap with ``detached``.
    """

    def __init__(self):
        import pyrender

        self.material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, MEMBRANE_RGBA[3]),
                                                           metallicFactor=0.0, roughnessFactor=0.35,
                                                           alphaMode="BLEND", doubleSided=True)
        self.mesh: Any = None
        self.n_vertices = -1
        self.n_triangles = -1
        self.version = 0  # bumped on every update (tests and the stage use it)

    def _colors(self, detached: np.ndarray) -> np.ndarray:
        a = np.asarray(MEMBRANE_RGBA, np.float32)
        b = np.asarray(DETACHED_RGBA, np.float32)
        w = detached[:, None]
        c = a * (1.0 - w) + b * w
        c[:, 3] /= MEMBRANE_RGBA[3]  # the material's alpha multiplies this one
        return c

    def build(self, tissue: dict[str, Any]) -> Any:
        """The first mesh (a pyrender ``Mesh``) from ``tissue``'s arrays."""
        import pyrender

        v, t, d = check_membrane(tissue)
        prim = pyrender.Primitive(positions=v, normals=vertex_normals(v, t).astype(np.float32),
                                  color_0=self._colors(d), indices=t if len(t) else np.zeros((1, 3), np.int32),
                                  material=self.material, mode=4)
        self.mesh = pyrender.Mesh([prim], name="membrane")
        self.n_vertices, self.n_triangles = len(v), len(t)
        self.mesh.is_visible = len(t) > 0
        self.version += 1
        return self.mesh

    def update(self, tissue: dict[str, Any], gl: Any) -> None:
        """Refill the mesh's buffers from ``tissue`` (positions, normals and colours; the triangles too when they
        changed). ``gl`` is the :class:`render.renderer.OffscreenGL` whose context holds the buffers."""
        v, t, d = check_membrane(tissue)
        prim = self.mesh.primitives[0]
        prim.positions = v
        prim.normals = vertex_normals(v, t).astype(np.float32)
        prim.color_0 = self._colors(d)
        prim.indices = t if len(t) else np.zeros((1, 3), np.int32)
        prim._bounds = None
        self.mesh._bounds = None
        self.mesh.is_visible = len(t) > 0
        self.n_vertices, self.n_triangles = len(v), len(t)
        if prim._in_context():
            # The VAO is rebuilt in place from the new arrays (a few buffer uploads, no scene change).
            gl.make_current()
            prim._remove_from_context()
            prim._add_to_context()
        self.version += 1


def membrane_disc(radius_mm: float = 12.0, center_polar_deg: float = 4.0, extent_mm: float = 2.5,
                  rings: int = 14, height_mm: float = 0.04, hole: tuple[float, float, float] | None = None
                  ) -> dict[str, np.ndarray]:
    """A membrane for tests and demos: a disc on the retina about a point ``center_polar_deg`` from the posterior
    pole (azimuth 0), ``extent_mm`` in radius, ``height_mm`` above the retina; rig frame with the eye at rest.

    ``hole`` = (x, y, radius) in mm (rig frame) removes the triangles whose centroid is inside that circle, as a
    tear would. Returns the ``SimState.tissue`` dict (vertices, triangles, detached, contact_force_n).
    """
    pts = [(0.0, 0.0)]
    for i in range(1, rings + 1):
        r = extent_mm * i / rings
        n = 6 * i
        a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        pts.extend(zip(r * np.cos(a), r * np.sin(a), strict=True))
    p = np.array(pts)
    from scipy.spatial import Delaunay

    tri = Delaunay(p).simplices.astype(np.int32)
    c = np.radians(center_polar_deg)
    center = np.array([np.sin(c), 0.0, -np.cos(c)])
    e1 = np.array([np.cos(c), 0.0, np.sin(c)])
    e2 = np.array([0.0, 1.0, 0.0])
    d = center[None] * 1.0 + (p[:, :1] * e1 + p[:, 1:] * e2) / radius_mm
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    v = (d * (radius_mm - height_mm)).astype(np.float32)
    if hole is not None:
        hx, hy, hr = hole
        cen = v[tri].mean(axis=1)
        tri = tri[np.hypot(cen[:, 0] - hx, cen[:, 1] - hy) > hr]
    # Counter-clockwise seen from the eye's centre (normals towards the microscope side).
    vv = v[tri]
    fn = np.cross(vv[:, 1] - vv[:, 0], vv[:, 2] - vv[:, 0])
    flip = np.einsum("ij,ij->i", fn, -vv.mean(axis=1)) < 0
    tri[flip] = tri[flip][:, ::-1]
    return {"vertices": v, "triangles": tri, "detached": np.zeros(len(v), np.float32),
            "contact_force_n": np.float32(0.0)}
