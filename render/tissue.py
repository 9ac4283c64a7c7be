"""Tissue for drawing: the epiretinal membrane (and the internal limiting membrane) as translucent meshes, refilled
every frame from plain arrays.

``render`` never imports ``biomech``: the membrane arrives as any object with the attributes of
:class:`MembraneSurface`, in the eye frame (the membrane is attached to the eyeball): the scene draws it in the eye's
node, so it turns with :meth:`render.scene.EyeScene.set_eye`. Positions change every frame and the triangle list
when the membrane tears (``topology`` says when); the mesh node stays in the scene (no rebuild), and the renderer
refills its GL buffers (:meth:`render.stereo.StereoRenderer.set_membrane`): this layer computes arrays, never GL.

How the sheets look (what a surgeon judges a peel by):

- the epiretinal membrane (ERM, ``kind="erm"``) is a thin whitish sheet through which the retina and its vessels
  show (alpha about 0.2 where attached), with a glistening reflex: a sharp specular lobe whose highlights are not
  dimmed by the sheet's translucency (premultiplied blending: :mod:`render.programs`), broken up by wrinkles where
  the membrane contracts (radial folds about its centre, as in a macular pucker: the vertex normals tilted by a
  pattern fixed to the membrane's material, so the wrinkles move with it);
- the internal limiting membrane (ILM, ``kind="ilm"``) is clear until stained: a dye absorbs, so the stained sheet
  darkens and tints the retina under it per channel (:data:`ILM_DYE_TRANSMITTANCE`, through mesh.frag's dual-source
  blend), Brilliant Blue G to a blue-grey, ICG to a green, and adds a little light of its own (:data:`ILM_STAINS`);
  where it has been peeled off, the unstained retina shows;
- a lifted flap scatters more light: whiter (or more deeply stained), more opaque; its free edge, rolled, is the
  brightest line of it; it casts the light pipe's shadow onto the retina under it (a shadow-only mesh of the
  detached triangles, drawn into the shadow map through a screen door so that the sheet shadows by about half);
- every edge of a sheet (its rim, a tear's, a flap's) fades to clear over its last ring of triangles, so no edge
  shows stair steps, with or without multisampling.

Burns, contact damage and breaks are written into the retina's texture (:class:`render.retina.RetinaLayer`, see
:mod:`render.damage`); the stained vitreous is :mod:`render.vitreous`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from render.errors import SceneError
from render.platform import ensure_offscreen_platform

__all__ = ["ILM_DYE_TRANSMITTANCE", "ILM_STAINS", "MEMBRANE_KINDS", "PATCH_GRID", "MembraneArrays", "MembraneLayer",
           "MembraneSurface", "MeshUpdate", "SheetPatches", "boundary_vertices", "check_membrane", "flap_disc",
           "membrane_disc", "rim_coverage", "rim_edges", "surface_from_rig_tissue", "vertex_normals"]

MEMBRANE_RGBA = (0.93, 0.94, 0.97, 0.22)  # a thin whitish sheet: the vessels show through
DETACHED_RGBA = (1.0, 1.0, 1.0, 0.6)  # a peeled flap scatters more light: whiter, less transparent
EDGE_RGBA = (1.0, 1.0, 1.0, 0.85)  # a flap's rolled free edge
ILM_STAINS = {  # attached, detached (the flap: a doubled, rolled layer looks deeper): the light the sheet scatters and
    # its density (alpha)
    None: ((1.0, 1.0, 1.0, 0.0), (1.0, 1.0, 1.0, 0.08)),
    "bbg": ((0.012, 0.02, 0.06, 0.75), (0.02, 0.03, 0.08, 0.9)),
    "icg": ((0.012, 0.04, 0.015, 0.75), (0.02, 0.05, 0.02, 0.9)),
}
# What each dye lets through where the sheet is dense (display values, per channel; mesh.frag's frag_transmit): a dye
# absorbs. Brilliant Blue G absorbs most near 590 nm (yellow to red): the retina's orange under it turns a darker
# blue-grey; indocyanine green absorbs the red end and some blue, passing green. None: the plain alpha blend.
ILM_DYE_TRANSMITTANCE = {None: None, "bbg": (0.10, 0.35, 0.95), "icg": (0.25, 0.80, 0.45)}
MEMBRANE_KINDS = ("erm", "ilm")
RIM_COVERAGE_FADE = (0.5, 0.95)  # an attached sheet fades in from 0 to full as its rim_coverage grows over this
WRINKLES = 11  # radial folds about the membrane's centre
WRINKLE_TILT = 0.45  # their normals' largest tilt (tan of the angle)
PATCH_GRID = 12  # the ILM's triangles are grouped into patches by a PATCH_GRID x PATCH_GRID grid over the sheet


class SheetPatches:
    """A sheet's triangles as patches of its mesh's face list, so that the renderer can draw the ones no caster's
    shadow reaches without the shadow's comparisons (:mod:`render.footprint`; the interface of
    :class:`render.culling.PortalCuller` that the renderer's shadow culling reads).

    The layer sorts the triangles by a cell of a ``PATCH_GRID`` square grid over the sheet (seen from the eye's
    centre, along the sheet's mean direction; in their given order within a cell) when its topology changes; a cell
    is a patch. The vertices follow every update.

    Attributes:
        vertices: (N, 3) mm, the mesh's frame, as last updated.
        chunks: (K + 1,) face offsets: patch k is the faces ``chunks[k]:chunks[k + 1]`` of the mesh's list.
        patch_ids: (K, V) each patch's vertex ids, padded by repeating one of its own.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, chunks: np.ndarray):
        self.vertices = vertices
        self.chunks = chunks
        patches = [np.unique(faces[chunks[k]:chunks[k + 1]]) for k in range(len(chunks) - 1)]
        width = max(len(u) for u in patches)
        self.patch_ids = np.stack([np.pad(u, (0, width - len(u)), mode="edge") for u in patches])

    def visible(self, cam_mm: np.ndarray) -> np.ndarray:  # noqa: ARG002 - the culler's interface
        """Every patch (K,) (the sheet lies on the posterior pole, which the pupil shows from any view)."""
        return np.ones(len(self.patch_ids), bool)

    @staticmethod
    def order(vertices: np.ndarray, faces: np.ndarray, grid: int = PATCH_GRID) -> tuple[np.ndarray, np.ndarray]:
        """The faces' order by grid cell (a stable sort) and the cells' face offsets (K + 1,), empty cells left out;
        ``vertices`` (N, 3) in a frame centred on the eye, ``faces`` (M, 3), M > 0."""
        c = vertices[faces].mean(axis=1).astype(np.float64)
        d = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
        axis = d.mean(axis=0)
        axis /= max(float(np.linalg.norm(axis)), 1e-12)
        e1 = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        xy = np.stack([d @ e1, d @ e2], axis=1)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        cell = np.minimum(((xy - lo) / np.maximum(hi - lo, 1e-12) * grid).astype(np.int64), grid - 1)
        key = cell[:, 1] * grid + cell[:, 0]
        order = np.argsort(key, kind="stable")
        counts = np.bincount(key, minlength=grid * grid)
        chunks = np.concatenate([[0], np.cumsum(counts[counts > 0])])
        return order, chunks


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


def rim_edges(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """(K, 2) the edges that only one triangle has (the sheet's rim, a tear's, a hole's), each as its two vertices
    (lower index first)."""
    if len(triangles) == 0:
        return np.zeros((0, 2), np.int64)
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e.sort(axis=1)
    key = e[:, 0].astype(np.int64) * n_vertices + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    once = uniq[counts == 1]
    return np.stack([once // n_vertices, once % n_vertices], axis=1)


def boundary_vertices(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) bool: the vertices on an edge that only one triangle has (:func:`rim_edges`)."""
    out = np.zeros(n_vertices, bool)
    out[rim_edges(triangles, n_vertices).ravel()] = True
    return out


def rim_coverage(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N,) how much of each vertex's surroundings the sheet covers: its triangles' areas, at their centroids, weighed
    by a Gaussian of the rim edges' mean length ``L`` about the vertex (normalised: about 1 inside the sheet, about
    one half on a straight rim, 0 far outside it). A sheet cut along a lattice's triangles has a rim of teeth one
    edge long; this coverage is that rim smoothed over about ``L``, so a fade by it (:data:`RIM_COVERAGE_FADE`) runs
    along a smooth curve where a fade from the rim's vertices to their neighbours follows every tooth. All ones
    without a rim."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, float)
    out = np.ones(len(v))
    rim = rim_edges(triangles, len(v))
    if len(rim) == 0:
        return out
    sigma = float(np.linalg.norm(v[rim[:, 0]] - v[rim[:, 1]], axis=1).mean())
    a, b, c = v[triangles[:, 0]], v[triangles[:, 1]], v[triangles[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    # Only the vertices within the kernel's reach of the rim see it (the rest are covered whole: ones).
    d, _ = cKDTree(v[np.unique(rim)]).query(v, distance_upper_bound=3.0 * sigma)
    near = np.flatnonzero(np.isfinite(d))
    pairs = cKDTree(v[near]).sparse_distance_matrix(cKDTree((a + b + c) / 3.0), 3.0 * sigma, output_type="ndarray")
    w = area[pairs["j"]] * np.exp(-0.5 * (pairs["v"] / sigma) ** 2)
    out[near] = np.bincount(pairs["i"], weights=w, minlength=len(near)) / (2.0 * math.pi * sigma * sigma)
    return out


def _neighbours_of(mask: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N,) bool: vertices sharing a triangle with a vertex of ``mask``, ``mask`` itself left out."""
    hit = mask[triangles].any(axis=1)
    out = np.zeros_like(mask)
    out[triangles[hit].ravel()] = True
    return out & ~mask


class MembraneLayer:
    """A sheet's pyrender meshes: built once (:meth:`build`), their arrays refilled by :meth:`update`.

    The sheet is double-sided and translucent (premultiplied alpha, drawn after the opaque meshes); its detached
    part casts the lamps' shadow through :attr:`shadow_mesh` (drawn into the shadow map only). See the module
    docstring for the looks.

    Args:
        kind: ``erm`` or ``ilm``.

    Attributes:
        mesh: the pyrender ``Mesh`` (None before :meth:`build`); ``shadow_mesh`` the flap's caster.
        patches: the ILM's :class:`SheetPatches` (its mesh's faces in their order), None for the ERM (a flap folds
            over it: its own triangles' order decides its blending there) and for an empty sheet.
        stain: the ILM's dye (a key of :data:`ILM_STAINS`); the ERM ignores it.
        shadow_update: the caster's :class:`MeshUpdate` from the last :meth:`update` (the renderer applies it).
        n_vertices, n_triangles: of the last surface.
        version: bumped on every build and update (tests and the stage use it).
    """

    def __init__(self, kind: str = "erm"):
        ensure_offscreen_platform()  # pyrender imports OpenGL
        import pyrender

        if kind not in MEMBRANE_KINDS:
            raise SceneError(f"membrane kind {kind!r}: one of {', '.join(MEMBRANE_KINDS)}")
        self.kind = kind
        self.stain: str | None = None
        # Glistening: a sharp lobe (roughness 0.25: a Blinn-Phong exponent of about 500).
        self.material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), metallicFactor=0.0,
                                                           roughnessFactor=0.25 if kind == "erm" else 0.3,
                                                           alphaMode="BLEND", doubleSided=True)
        self.caster_material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0),
                                                                  alphaMode="OPAQUE", doubleSided=True)
        self.mesh: Any = None
        # The flap's caster exists from the start (the scene's draw hints name it); filled by build and update.
        self.shadow_mesh = pyrender.Mesh([pyrender.Primitive(positions=np.zeros((3, 3), np.float32),
                                                             indices=np.zeros((1, 3), np.int32),
                                                             material=self.caster_material, mode=4)],
                                         name=f"membrane_{kind}/shadow")
        self.shadow_mesh.is_visible = False
        self.shadow_update: MeshUpdate | None = None
        self.n_vertices = -1
        self.n_triangles = -1
        self.topology: int | None = None
        self._boundary: np.ndarray | None = None
        self._cover = np.zeros(0)  # rim_coverage of the last topology's vertices
        self._caster_tris: np.ndarray | None = None
        self._wrinkle_phase: np.ndarray | None = None
        self.patches: SheetPatches | None = None
        self.version = 0
        self._drawn: tuple | None = None  # (vertices, triangles, detached, stain) the mesh was last refilled from

    def set_stain(self, dye: str | None) -> None:
        """Stain the ILM with ``dye`` (``bbg``, ``icg`` or None), from the next update.

        Raises:
            SceneError: an unknown dye.
        """
        if dye not in ILM_STAINS:
            raise SceneError(f"ILM stain {dye!r}: one of {', '.join(str(k) for k in ILM_STAINS)}")
        self.stain = dye

    def _colors(self, detached: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        if self.kind == "erm":
            a, b = np.asarray(MEMBRANE_RGBA, np.float32), np.asarray(DETACHED_RGBA, np.float32)
        else:
            a, b = (np.asarray(c, np.float32) for c in ILM_STAINS[self.stain])
            # the dye's transmittance with the colours it goes with (render.programs.sheet_transmittance)
            self.material.transmittance = ILM_DYE_TRANSMITTANCE[self.stain]
        w = detached[:, None]
        c = a * (1.0 - w) + b * w
        edge = self._boundary
        if edge is not None and len(edge) == len(c):
            # A flap's free edge, rolled: the ring inside the rim is its brightest line (the rim itself fades).
            rolled = _neighbours_of(edge, triangles) & (detached > 0.5)
            if self.kind == "erm":
                c[rolled] = np.asarray(EDGE_RGBA, np.float32)
            else:
                c[rolled, 3] = np.minimum(1.0, c[rolled, 3] * 1.25)
            c[edge, 3] = 0.0
            # Where it lies on the retina the sheet fades in with its rim_coverage: a rim cut along the lattice's
            # triangles shows as a smooth edge, not as the triangles' teeth.
            cover = self._cover
            if len(cover) == len(c):
                lo, hi = RIM_COVERAGE_FADE
                x = np.clip((cover - lo) / (hi - lo), 0.0, 1.0)
                attached = detached <= 0.5
                c[attached, 3] *= (x * x * (3.0 - 2.0 * x)).astype(np.float32)[attached]
        return c

    def _wrinkled(self, v: np.ndarray, n: np.ndarray, detached: np.ndarray) -> np.ndarray:
        """The ERM's normals tilted by its wrinkles (a pattern fixed to the nodes, set at the first build)."""
        if self.kind != "erm" or self._wrinkle_phase is None or len(self._wrinkle_phase) != len(v):
            return n
        c = v.mean(axis=0)
        radial = v - c
        radial -= (radial * n).sum(axis=1, keepdims=True) * n
        r = np.linalg.norm(radial, axis=1, keepdims=True)
        tangent = np.cross(n, radial / np.maximum(r, 1e-9))
        # Strongest halfway out, where a contracting membrane folds; a lifted flap is smoothed by its pull.
        amp = WRINKLE_TILT * np.sin(self._wrinkle_phase) * self._wrinkle_amp * (1.0 - 0.7 * detached)
        out = n + amp[:, None] * tangent
        return out / np.linalg.norm(out, axis=1, keepdims=True)

    def _set_wrinkles(self, v: np.ndarray) -> None:
        c = v.mean(axis=0)
        up = -c / np.linalg.norm(c)
        d = v - c
        # Axes from the sheet itself (towards its first node well off the centre), so the pattern is the same in
        # any frame.
        r2 = (d * d).sum(axis=1)
        far = d[int(np.argmax(r2 > 0.25 * r2.max()))]
        e1 = far - (far @ up) * up
        e1 /= max(float(np.linalg.norm(e1)), 1e-12)
        e2 = np.cross(up, e1)
        x, y = d @ e1, d @ e2
        r = np.hypot(x, y)
        extent = max(float(r.max()), 1e-6)
        phi = np.arctan2(y, x)
        self._wrinkle_phase = (WRINKLES * phi + 2.5 * np.sin(3.0 * phi + 7.0 * r / extent)).astype(np.float32)
        t = r / extent
        self._wrinkle_amp = (np.sin(np.pi * np.clip(t, 0.0, 1.0)) ** 2).astype(np.float32)

    @staticmethod
    def _indices(t: np.ndarray) -> np.ndarray:
        # pyrender needs a triangle: a membrane torn to nothing keeps one degenerate triangle and is hidden.
        return t if len(t) else np.zeros((1, 3), np.int32)

    def _caster(self, t: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The flap's triangles: those whose three nodes have let go of the retina."""
        return t[(d[t] >= 0.5).all(axis=1)] if len(t) else t

    def build(self, surface: MembraneSurface) -> Any:
        """The first mesh (a pyrender ``Mesh``, vertices in the eye frame) from ``surface``; the caster is
        :attr:`shadow_mesh`.

        Raises:
            SceneError: see :func:`check_membrane`.
        """
        import pyrender

        v, t, d, topology = check_membrane(surface)
        self._boundary = boundary_vertices(t, len(v))
        self._cover = rim_coverage(v, t)
        self._set_wrinkles(v.astype(np.float64))
        n = self._wrinkled(v, vertex_normals(v, t), d).astype(np.float32)
        prim = pyrender.Primitive(positions=v, normals=n, color_0=self._colors(d, t), indices=self._patched(v, t),
                                  material=self.material, mode=4)
        self.mesh = pyrender.Mesh([prim], name=f"membrane_{self.kind}")
        ct = self._caster(t, d)
        self._caster_tris = ct
        self.shadow_update = MeshUpdate(self.shadow_mesh, v, None, None, self._indices(ct))
        self.shadow_mesh.is_visible = len(ct) > 0
        self.n_vertices, self.n_triangles, self.topology = len(v), len(t), topology
        self.mesh.is_visible = len(t) > 0
        self.version += 1
        self._drawn = (v.copy(), t.copy(), d.copy(), self.stain)
        return self.mesh

    def update(self, surface: MembraneSurface) -> MeshUpdate | None:
        """The arrays that refill the mesh from ``surface`` (the triangles only when the topology changed, or the
        vertex count); shows or hides the mesh; the caster's in :attr:`shadow_update`. None (and no caster's update)
        when ``surface`` is the one the mesh holds already (the same vertices, triangles, detachment and stain: a
        sheet at rest uploads nothing); the arrays returned are the renderer's to upload.

        Raises:
            SceneError: see :func:`check_membrane`.
        """
        v, t, d, topology = check_membrane(surface)
        same_count = len(v) == self.n_vertices
        new_topology = topology != self.topology or not same_count
        last = self._drawn
        if (not new_topology and last is not None and last[3] == self.stain and np.array_equal(v, last[0])
                and np.array_equal(d, last[2]) and np.array_equal(t, last[1])):
            self.mesh.is_visible = len(t) > 0  # shown again after a hide (the scene's set_membrane(None))
            self.shadow_mesh.is_visible = self._caster_tris is not None and len(self._caster_tris) > 0
            self.shadow_update = None
            return None
        self._drawn = (v.copy(), t.copy(), d.copy(), self.stain)
        if new_topology:
            self._boundary = boundary_vertices(t, len(v))
            self._cover = rim_coverage(v, t)
            faces = self._patched(v, t)
        elif self.patches is not None:
            self.patches.vertices = v
        self.mesh.is_visible = len(t) > 0
        self.n_vertices, self.n_triangles, self.topology = len(v), len(t), topology
        self.version += 1
        ct = self._caster(t, d)
        # The caster's triangles go up again with a new vertex count even when they are the same (none, say).
        same = same_count and self._caster_tris is not None and np.array_equal(ct, self._caster_tris)
        self._caster_tris = ct
        self.shadow_mesh.is_visible = len(ct) > 0
        self.shadow_update = MeshUpdate(self.shadow_mesh, v, None, None, None if same else self._indices(ct))
        n = self._wrinkled(v, vertex_normals(v, t), d).astype(np.float32)
        return MeshUpdate(self.mesh, v, n, self._colors(d, t), faces if new_topology else None)

    def _patched(self, v: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The mesh's face list for triangles ``t``: the ILM's sorted into :attr:`patches`, the ERM's as given."""
        if self.kind != "ilm" or not len(t):
            self.patches = None
            return self._indices(t)
        order, chunks = SheetPatches.order(v, t)
        faces = np.ascontiguousarray(t[order])
        self.patches = SheetPatches(v, faces, chunks)
        return faces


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


def flap_disc(radius_mm: float = 12.0, lift_deg: float = 70.0, hinge_mm: float = -0.6, center_polar_deg: float = 4.0,
              extent_mm: float = 2.5, rings: int = 14) -> MembraneArrays:
    """A peeled membrane for demos, the gallery and benchmarks: :func:`membrane_disc` with the part beyond a hinge
    line (``hinge_mm`` from the disc's centre along its ``-x`` side, the line along ``y``) folded up about it by
    ``lift_deg`` (0: flat; 90: standing; 180: turned over onto the rest), detached; eye frame of an eye centred at
    the origin, mm."""
    d = membrane_disc(radius_mm, center_polar_deg=center_polar_deg, extent_mm=extent_mm, rings=rings)
    v = d["vertices"].astype(float)
    c = np.radians(center_polar_deg)
    centre = np.array([np.sin(c), 0.0, -np.cos(c)]) * radius_mm
    e1, e2, up = np.array([np.cos(c), 0.0, np.sin(c)]), np.array([0.0, 1.0, 0.0]), -centre / radius_mm
    x = (v - centre) @ e1
    sel = x < hinge_mm
    dist = hinge_mm - x[sel]
    a = np.radians(lift_deg)
    y = (v[sel] - centre) @ e2
    v[sel] = centre + (hinge_mm - dist * np.cos(a))[:, None] * e1 + y[:, None] * e2 + (dist * np.sin(a))[:, None] * up
    detached = np.zeros(len(v), np.float32)
    detached[sel] = 1.0
    return MembraneArrays(v.astype(np.float32), d["triangles"], detached, 0)
