"""Tissue for drawing: the epiretinal membrane as a translucent mesh, refilled every frame from plain arrays.

``render`` never imports ``biomech``: the membrane arrives as any object with the attributes of
:class:`MembraneSurface`, in the eye frame (the membrane is attached to the eyeball): the scene draws it in the eye's
node, so it turns with :meth:`render.scene.EyeScene.set_eye`. Positions change every frame and the triangle list
when the membrane tears (``topology`` says when); the mesh node stays in the scene (no rebuild), and the renderer
refills its GL buffers (:meth:`render.stereo.StereoRenderer.set_membrane`): this layer computes arrays, never GL.

Seams for what no stage produces yet (no stand-ins are drawn): the remaining vitreous (to be drawn faintly, from
the vitreous stage's arrays, as a second translucent layer beside this one). Burns and contact damage are written
into the retina's texture (:class:`render.retina.RetinaLayer`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from render.errors import SceneError
from render.platform import ensure_offscreen_platform

__all__ = ["MembraneArrays", "MembraneLayer", "MembraneSurface", "MeshUpdate", "check_membrane",
           "membrane_disc", "surface_from_rig_tissue", "vertex_normals"]

MEMBRANE_RGBA = (0.92, 0.93, 0.96, 0.42)  # a thin, greyish, glistening sheet
DETACHED_RGBA = (1.0, 1.0, 1.0, 0.62)  # a peeled flap scatters more light: whiter, less transparent


@runtime_checkable
class MembraneSurface(Protocol):
    """The membrane as the renderer reads it: any object with these attributes (a dataclass, a stage's view).

    Attributes:
        vertices_mm: (N, 3) float32, node positions in the eye frame (DESIGN.md: fixed to the eyeball, equal to
            the rig frame at rest), mm.
        triangles: (M, 3) int32 vertex indices of the intact triangles only (a tear is a hole), wound
            counter-clockwise seen from the eye's centre.
        detached: (N,) float32 0..1, how far each node has come off the retina (whiter, more opaque when 1).
        topology: an int that changes whenever ``triangles`` changes (the triangles are uploaded only then).
    """

    @property
    def vertices_mm(self) -> np.ndarray: ...

    @property
    def triangles(self) -> np.ndarray: ...

    @property
    def detached(self) -> np.ndarray: ...

    @property
    def topology(self) -> int: ...


@dataclass(frozen=True)
class MembraneArrays:
    """A :class:`MembraneSurface` of plain arrays (see there for the fields: eye frame, mm)."""

    vertices_mm: np.ndarray
    triangles: np.ndarray
    detached: np.ndarray
    topology: int = 0


class MeshUpdate(NamedTuple):
    """New arrays for a mesh the renderer holds (:meth:`render.passes.FastRenderer.update_mesh`'s arguments):
    positions (N, 3) mm in the mesh's frame, normals (N, 3), colors (N, 4) 0..1, triangles (M, 3) or None when
    they did not change."""

    mesh: Any
    positions: np.ndarray
    normals: np.ndarray | None
    colors: np.ndarray | None
    triangles: np.ndarray | None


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


def check_membrane(surface: MembraneSurface) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The arrays of ``surface`` checked: vertices (N, 3) float32, triangles (M, 3) int32, detached (N,) float32
    clipped to 0..1, and the topology.

    Raises:
        SceneError: a missing attribute, a wrong shape, a non-finite vertex, a triangle index out of range or a
            topology that is not an int; the message names the attribute.
    """
    for name in ("vertices_mm", "triangles", "detached", "topology"):
        if not hasattr(surface, name):
            raise SceneError(f"membrane surface {type(surface).__name__}: no attribute {name!r} (see "
                             "render.tissue.MembraneSurface)")
    v = np.asarray(surface.vertices_mm, dtype=np.float32)
    t = np.asarray(surface.triangles)
    if v.ndim != 2 or v.shape[1] != 3:
        raise SceneError(f"membrane vertices_mm: shape {v.shape}, expected (N, 3)")
    if not np.all(np.isfinite(v)):
        raise SceneError(f"membrane vertices_mm: {int((~np.isfinite(v)).any(axis=1).sum())} non-finite vertices")
    if t.size == 0:
        t = np.zeros((0, 3), np.int32)
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise SceneError(f"membrane triangles: shape {t.shape} dtype {t.dtype}, expected (M, 3) integers")
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise SceneError(f"membrane triangles: indices in [{t.min()}, {t.max()}] outside [0, {len(v)})")
    d = np.asarray(surface.detached, dtype=np.float32)
    if d.shape != (len(v),):
        raise SceneError(f"membrane detached: shape {d.shape}, expected ({len(v)},)")
    topology = surface.topology
    if isinstance(topology, bool) or not isinstance(topology, int | np.integer):
        raise SceneError(f"membrane topology: {topology!r}, expected an int")
    return v, t.astype(np.int32), np.clip(d, 0.0, 1.0), int(topology)


def surface_from_rig_tissue(tissue: Mapping[str, Any], T_rig_eye: np.ndarray, topology: int) -> MembraneArrays:
    """The transition path: a ``SimState.tissue`` dict of rig-frame arrays (``vertices`` (N, 3) mm rig frame,
    ``triangles``, optional ``detached``) as an eye-frame :class:`MembraneArrays`, given the eye's pose
    ``T_rig_eye`` (4, 4) when the arrays were made. ocusim passes such dicts until it hands over the membrane in
    the eye frame.

    Raises:
        SceneError: a missing key or a vertex array that is not (N, 3).
    """
    for key in ("vertices", "triangles"):
        if key not in tissue:
            raise SceneError(f"tissue[{key!r}]: missing")
    p = np.asarray(tissue["vertices"], dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise SceneError(f"tissue['vertices']: shape {p.shape}, expected (N, 3)")
    T = np.asarray(T_rig_eye, float)
    q = (p - T[:3, 3]) @ T[:3, :3]  # R^T (p - t)
    d = tissue.get("detached")
    return MembraneArrays(q.astype(np.float32), np.asarray(tissue["triangles"]),
                          np.zeros(len(p), np.float32) if d is None else np.asarray(d, np.float32), topology)


class MembraneLayer:
    """The membrane's pyrender mesh: built once (:meth:`build`), its arrays refilled by :meth:`update`.

    The primitive is double-sided and translucent (alpha blending, drawn after the opaque meshes); it does not cast
    shadows (a thin, clear sheet). Colour goes from the attached membrane's to a whiter flap with ``detached``.

    Attributes:
        mesh: the pyrender ``Mesh`` (None before :meth:`build`).
        n_vertices, n_triangles: of the last surface.
        version: bumped on every build and update (tests and the stage use it).
    """

    def __init__(self):
        ensure_offscreen_platform()  # pyrender imports OpenGL
        import pyrender

        self.material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, MEMBRANE_RGBA[3]),
                                                           metallicFactor=0.0, roughnessFactor=0.35,
                                                           alphaMode="BLEND", doubleSided=True)
        self.mesh: Any = None
        self.n_vertices = -1
        self.n_triangles = -1
        self.topology: int | None = None
        self.version = 0

    def _colors(self, detached: np.ndarray) -> np.ndarray:
        a = np.asarray(MEMBRANE_RGBA, np.float32)
        b = np.asarray(DETACHED_RGBA, np.float32)
        w = detached[:, None]
        c = a * (1.0 - w) + b * w
        c[:, 3] /= MEMBRANE_RGBA[3]  # the material's alpha multiplies this one
        return c

    @staticmethod
    def _indices(t: np.ndarray) -> np.ndarray:
        # pyrender needs a triangle: a membrane torn to nothing keeps one degenerate triangle and is hidden.
        return t if len(t) else np.zeros((1, 3), np.int32)

    def build(self, surface: MembraneSurface) -> Any:
        """The first mesh (a pyrender ``Mesh``, vertices in the eye frame) from ``surface``.

        Raises:
            SceneError: see :func:`check_membrane`.
        """
        import pyrender

        v, t, d, topology = check_membrane(surface)
        prim = pyrender.Primitive(positions=v, normals=vertex_normals(v, t).astype(np.float32),
                                  color_0=self._colors(d), indices=self._indices(t), material=self.material, mode=4)
        self.mesh = pyrender.Mesh([prim], name="membrane")
        self.n_vertices, self.n_triangles, self.topology = len(v), len(t), topology
        self.mesh.is_visible = len(t) > 0
        self.version += 1
        return self.mesh

    def update(self, surface: MembraneSurface) -> MeshUpdate:
        """The arrays that refill the mesh from ``surface`` (the triangles only when the topology changed, or the
        vertex count); shows or hides the mesh.

        Raises:
            SceneError: see :func:`check_membrane`.
        """
        v, t, d, topology = check_membrane(surface)
        new_topology = topology != self.topology or len(v) != self.n_vertices
        self.mesh.is_visible = len(t) > 0
        self.n_vertices, self.n_triangles, self.topology = len(v), len(t), topology
        self.version += 1
        return MeshUpdate(self.mesh, v, vertex_normals(v, t).astype(np.float32), self._colors(d),
                          self._indices(t) if new_topology else None)


def membrane_disc(radius_mm: float = 12.0, center_polar_deg: float = 4.0, extent_mm: float = 2.5,
                  rings: int = 14, height_mm: float = 0.04, hole: tuple[float, float, float] | None = None
                  ) -> dict[str, np.ndarray]:
    """A membrane for tests and demos: a disc on the retina about a point ``center_polar_deg`` from the posterior
    pole (azimuth 0), ``extent_mm`` in radius, ``height_mm`` above the retina; rig frame with the eye at rest (so
    also the eye frame of an eye centred at the origin: ``MembraneArrays(d["vertices"], d["triangles"],
    d["detached"])`` is its surface).

    ``hole`` = (x, y, radius) in mm removes the triangles whose centroid is inside that circle, as a tear would.
    Returns the ``SimState.tissue`` dict (vertices, triangles, detached, contact_force_n).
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
