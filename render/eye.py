"""The eye as seen through the microscope: the retina inside the shell, the iris and pupil, the lens rim, the sclera.

Eye frame, mm: centre at the origin, the posterior pole at ``-z``, the pupil towards ``+z`` (the microscope).

The retina texture is an azimuthal map of the inner shell about the posterior pole: texture coordinates
``(u, v) = 0.5 + 0.5 rho(theta) (cos phi, sin phi)`` for a point ``theta`` from the pole at azimuth ``phi``
(``phi`` from the eye's ``+x`` towards ``+y``). ``rho`` is piecewise linear: the fundus photograph that scikit-image
ships (``skimage.data.retina()``, a 45-degree fundus camera field, macula at its centre, the optic disc to the
left) covers ``theta <= PHOTO_POLAR_DEG`` on the inner half of the map, so the posterior pole gets the photograph's
resolution; the periphery out to the ciliary body takes the outer half. Beyond the photograph the fundus is extended
smoothly: its rim colour with low-frequency choroidal mottling, the photograph's vessels continued outwards from
where they cross its rim (tapering, wandering, branching; seeded), the ora serrata as a scalloped edge at
``ORA_POLAR_DEG``, then the darker pars plana.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from mechanical.three_mirror import EyeFront

PHOTO_POLAR_DEG = 32.0  # the photograph's field radius on the shell, degrees from the posterior pole
PHOTO_FIELD_RADIUS = 0.93  # the part of the photograph used, as a fraction of its half-width (its rim is dark)
PHOTO_BLEND_DEG = (25.0, 31.5)  # photograph -> extended fundus, degrees from the pole
ORA_POLAR_DEG = 112.0  # ora serrata, degrees from the posterior pole (about 6 mm behind the limbus)
MAP_POLAR_DEG = 145.0  # the texture's outer edge, degrees from the pole (past the iris root)
PHOTO_RHO = 0.45  # map radius at PHOTO_POLAR_DEG


@dataclass(frozen=True)
class EyeAnatomy:
    """Dimensions of the eye model, mm (eye frame). The front (radius, pupil, iris plane) is the three-mirror lens's
    (``mechanical.three_mirror.EyeFront``, its defaults and its scaling), so that the slit-lamp view clips the
    fundus at the pupil that the lens's trace passes through.

    Attributes:
        radius_mm: inner radius of the shell (the retina), mm.
        sclera_mm: shell thickness, mm.
        pupil_radius_mm: dilated pupil, mm.
        iris_z_mm: the iris plane, mm above the centre; the shell is cut there.
        lens_radius_mm, lens_rim_z_mm: the crystalline lens equator: radius and height, mm.
    """

    radius_mm: float = EyeFront.radius_mm
    sclera_mm: float = 0.3
    pupil_radius_mm: float = EyeFront.pupil_radius_mm
    iris_z_mm: float = EyeFront.iris_z_mm
    lens_radius_mm: float = 4.6
    lens_rim_z_mm: float = 7.6

    @staticmethod
    def for_radius(radius_mm: float) -> EyeAnatomy:
        """The default anatomy scaled to an eye of ``radius_mm`` (its front: ``EyeFront.for_radius``)."""
        s = radius_mm / EyeFront.radius_mm
        front = EyeFront.for_radius(radius_mm)
        return EyeAnatomy(radius_mm, 0.3 * s, front.pupil_radius_mm, front.iris_z_mm, 4.6 * s, 7.6 * s)

    @property
    def cut_polar_rad(self) -> float:
        """Where the shell ends (the iris root), rad from the posterior pole."""
        return math.acos(-self.iris_z_mm / self.radius_mm)


def map_rho(polar_rad: np.ndarray) -> np.ndarray:
    """Texture-map radius (0..1) of points ``polar_rad`` from the posterior pole (piecewise linear)."""
    deg = np.degrees(polar_rad)
    inner = deg / PHOTO_POLAR_DEG * PHOTO_RHO
    outer = PHOTO_RHO + (deg - PHOTO_POLAR_DEG) / (MAP_POLAR_DEG - PHOTO_POLAR_DEG) * (1.0 - PHOTO_RHO)
    return np.where(deg <= PHOTO_POLAR_DEG, inner, outer)


def map_polar_rad(rho: np.ndarray) -> np.ndarray:
    """Inverse of :func:`map_rho`: polar angle (rad) from the posterior pole of map radius ``rho``."""
    inner = rho / PHOTO_RHO * PHOTO_POLAR_DEG
    outer = PHOTO_POLAR_DEG + (rho - PHOTO_RHO) / (1.0 - PHOTO_RHO) * (MAP_POLAR_DEG - PHOTO_POLAR_DEG)
    return np.radians(np.where(rho <= PHOTO_RHO, inner, outer))


def retina_uv(polar_rad: np.ndarray, azimuth_rad: np.ndarray) -> np.ndarray:
    """Texture coordinates (N, 2) of shell points at ``polar_rad`` from the pole and ``azimuth_rad`` (both (N,))."""
    rho = map_rho(polar_rad)
    return np.stack([0.5 + 0.5 * rho * np.cos(azimuth_rad), 0.5 + 0.5 * rho * np.sin(azimuth_rad)], axis=1)


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@functools.lru_cache(maxsize=4)
def retina_texture(size: int = 2048, seed: int = 0) -> np.ndarray:
    """The retina texture map (size, size, 3) uint8, row 0 at the top (``v = 1``); see the module docstring.

    Deterministic for a given ``size`` and ``seed``.
    """
    import cv2
    from skimage import data

    photo = data.retina().astype(np.float32)
    S = photo.shape[0]
    rng = np.random.default_rng(seed)
    # Map pixel centres -> (theta, phi).
    c = (np.arange(size, dtype=np.float32) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    rho = np.hypot(x, y)
    phi = np.arctan2(y, x)
    theta_deg = np.degrees(map_polar_rad(rho))

    # The photograph on the posterior pole.
    r_photo = np.minimum(theta_deg / PHOTO_POLAR_DEG, 1.0) * PHOTO_FIELD_RADIUS * (S / 2)
    map_x = (S / 2 - 0.5 + r_photo * np.cos(phi)).astype(np.float32)
    map_y = (S / 2 - 0.5 - r_photo * np.sin(phi)).astype(np.float32)
    from_photo = cv2.remap(photo, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    # The extended fundus: the photograph's rim colour, mottled, darker towards the ora.
    yy, xx = np.mgrid[0:S, 0:S]
    rr = np.hypot(xx - S / 2 + 0.5, yy - S / 2 + 0.5) / (S / 2)
    rim = photo[(rr > 0.80) & (rr < 0.88)].mean(axis=0)
    noise = cv2.resize(rng.normal(0.0, 1.0, (48, 48)).astype(np.float32), (size, size),
                       interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.normal(0.0, 1.0, (256, 256)).astype(np.float32), (size, size),
                      interpolation=cv2.INTER_CUBIC)
    mottle = 1.0 + 0.03 * noise + 0.015 * fine
    shade = 1.0 - 0.18 * _smoothstep(PHOTO_POLAR_DEG, ORA_POLAR_DEG, theta_deg)
    fundus = rim[None, None, :] * (mottle * shade)[..., None]

    # Vessels continued from the photograph's rim.
    vessel_alpha = np.zeros((size, size), np.float32)
    vessel_color = np.zeros((size, size, 3), np.float32)
    for path, width_mm, color in _peripheral_vessels(photo, rng):
        _draw_vessel(vessel_alpha, vessel_color, path, width_mm, color, size)
    a = np.clip(vessel_alpha, 0.0, 1.0)[..., None]
    fundus = fundus * (1.0 - a) + vessel_color * a

    # Ora serrata (scalloped: the dentate processes point forwards) and the pars plana beyond.
    ora = ORA_POLAR_DEG + 2.2 * (0.5 + 0.5 * np.cos(48.0 * phi)) ** 3
    pars_plana = np.array([86.0, 55.0, 42.0], np.float32) * mottle[..., None]
    ciliary = np.array([48.0, 30.0, 24.0], np.float32)
    w_ora = _smoothstep(0.0, 0.8, theta_deg - ora)[..., None]
    edge = np.exp(-0.5 * ((theta_deg - ora) / 0.35) ** 2)[..., None]  # the ora's pigmented rim
    out = fundus * (1.0 - w_ora) + pars_plana * w_ora
    out = out * (1.0 - 0.35 * edge)
    out = out * (1.0 - _smoothstep(134.0, 141.0, theta_deg)[..., None]) + \
        ciliary * _smoothstep(134.0, 141.0, theta_deg)[..., None]

    w_photo = 1.0 - _smoothstep(*PHOTO_BLEND_DEG, theta_deg)[..., None]
    out = from_photo * w_photo + out * (1.0 - w_photo)
    return np.clip(out, 0, 255).astype(np.uint8)


def _peripheral_vessels(photo: np.ndarray, rng: np.random.Generator):
    """Vessel paths beyond the photograph: ``(path (K, 2) theta, phi in rad, width_mm (K,), color (3,))``."""
    import cv2

    S = photo.shape[0]
    green = photo[..., 1]
    tophat = cv2.morphologyEx(green, cv2.MORPH_BLACKHAT, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (21, 21)))
    r_sample = 0.86  # where the vessels are sampled, in the photograph's half-widths (inside its field)
    n = 2048
    az = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    px = S / 2 - 0.5 + r_sample * (S / 2) * np.cos(az)
    py = S / 2 - 0.5 - r_sample * (S / 2) * np.sin(az)
    prof = tophat[py.round().astype(int), px.round().astype(int)]
    is_vessel = prof > 10.0
    theta0 = math.radians(r_sample / PHOTO_FIELD_RADIUS * PHOTO_POLAR_DEG)
    theta_end = math.radians(ORA_POLAR_DEG - 4.0)
    mm_per_px = math.radians(PHOTO_POLAR_DEG) * 12.0 / (S / 2 * PHOTO_FIELD_RADIUS)  # photograph px -> shell mm
    # Runs of vessel samples around the rim (the profile is circular: start at a non-vessel sample).
    start = int(np.argmin(is_vessel))
    rolled = np.roll(is_vessel, -start)
    runs, i = [], 0
    while i < n:
        if rolled[i]:
            j = i
            while j < n and rolled[j]:
                j += 1
            runs.append((i + start, j - i))
            i = j
        else:
            i += 1
    out = []
    for first, length in runs:
        mid = (first + length / 2.0) % n
        width_px = length * 2.0 * np.pi * r_sample * (S / 2) / n
        if width_px < 3.0:
            continue
        k = int(mid) % n
        color = photo[int(round(py[k])), int(round(px[k]))] * 0.9
        out.extend(_grow(theta0, az[k], width_px * mm_per_px, color, theta_end, rng, depth=0))
    return out


def _grow(theta0: float, phi0: float, width_mm: float, color: np.ndarray, theta_end: float,
          rng: np.random.Generator, depth: int):
    """One vessel (and its branches) from ``(theta0, phi0)`` outwards to ``theta_end``, tapering."""
    step = math.radians(0.5)
    thetas = np.arange(theta0, theta_end, step)
    if len(thetas) < 3:
        return []
    turn = np.cumsum(rng.normal(0.0, 0.0035, len(thetas)))
    phis = phi0 + np.cumsum(turn) * 0.25 + rng.normal(0.0, 0.0008, len(thetas))
    taper = 1.0 - 0.65 * (thetas - theta0) / max(theta_end - theta0, 1e-6)
    widths = width_mm * taper
    paths = [(np.stack([thetas, phis], axis=1), widths, color)]
    if depth < 2:
        for i in np.flatnonzero(rng.random(len(thetas)) < 0.012):
            if widths[i] < 0.03:
                continue
            sign = rng.choice([-1.0, 1.0])
            end = min(theta_end, thetas[i] + math.radians(rng.uniform(12.0, 35.0)))
            for path, w, c in _grow(thetas[i], phis[i], 0.65 * widths[i], color, end, rng, depth + 1):
                spread = sign * np.linspace(0.0, rng.uniform(0.15, 0.35), len(path))
                paths.append((np.stack([path[:, 0], path[:, 1] + spread / np.maximum(np.sin(path[:, 0]), 0.2)],
                                       axis=1), w, c))
    return paths


def _draw_vessel(alpha: np.ndarray, color_img: np.ndarray, path: np.ndarray, width_mm: np.ndarray,
                 color: np.ndarray, size: int, radius_mm: float = 12.0) -> None:
    import cv2

    rho = map_rho(path[:, 0])
    col = ((0.5 + 0.5 * rho * np.cos(path[:, 1])) * size - 0.5)
    row = ((0.5 - 0.5 * rho * np.sin(path[:, 1])) * size - 0.5)
    # Texture pixels per mm along the radius of the map.
    drho = (1.0 - PHOTO_RHO) / math.radians(MAP_POLAR_DEG - PHOTO_POLAR_DEG)
    px_per_mm = 0.5 * size * drho / radius_mm
    shift = 4
    scale = 1 << shift
    layer = np.zeros_like(alpha)
    for k in range(len(path) - 1):
        thick = max(2, int(round(width_mm[k] * px_per_mm)))
        p0 = (int(col[k] * scale), int(row[k] * scale))
        p1 = (int(col[k + 1] * scale), int(row[k + 1] * scale))
        cv2.line(layer, p0, p1, 1.0, thick, cv2.LINE_AA, shift)
    # Vessels fade out towards the ora.
    fade = float(np.clip(1.0 - (np.degrees(path[-1, 0]) - 95.0) / 20.0, 0.4, 1.0))
    alpha_new = layer * 0.9 * fade
    m = alpha_new > alpha
    alpha[m] = alpha_new[m]
    color_img[m] = color


def _ring_grid(polar: np.ndarray, n_phi: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (R*n_phi, 3) of rings at ``polar`` (rad from -z) on a sphere, their (theta, phi), quad faces."""
    phi = np.linspace(0.0, 2.0 * np.pi, n_phi, endpoint=False)
    th, ph = np.meshgrid(polar, phi, indexing="ij")
    v = radius * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)], axis=-1)
    faces = _grid_faces(len(polar), n_phi)
    return v.reshape(-1, 3), np.stack([th.ravel(), ph.ravel()], axis=1), faces


def _grid_faces(n_rings: int, n_phi: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n_rings - 1), np.arange(n_phi), indexing="ij")
    a = i * n_phi + j
    b = i * n_phi + (j + 1) % n_phi
    c = (i + 1) * n_phi + j
    d = (i + 1) * n_phi + (j + 1) % n_phi
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])


def orient_faces(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Faces (M, 3) wound counter-clockwise when seen from the side their vertex ``normals`` point to."""
    v = vertices[faces]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    flip = np.einsum("ij,ij->i", fn, normals[faces].sum(axis=1)) < 0
    out = faces.copy()
    out[flip] = out[flip][:, ::-1]
    return out


@dataclass
class MeshData:
    """Plain triangle-mesh arrays: vertices (N, 3) mm, normals (N, 3), faces (M, 3) int, optional uv (N, 2),
    colors (N, 4) float 0..1 and chunks (K + 1,) face offsets of patches (see :mod:`render.culling`)."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None
    chunks: np.ndarray | None = None

    @staticmethod
    def concat(parts: list[MeshData]) -> MeshData:
        """One mesh of several (all with colours, no uv)."""
        offs = np.cumsum([0] + [len(p.vertices) for p in parts])
        return MeshData(np.concatenate([p.vertices for p in parts]), np.concatenate([p.normals for p in parts]),
                        np.concatenate([p.faces + o for p, o in zip(parts, offs, strict=False)]),
                        colors=np.concatenate([p.colors for p in parts]))


def retina_mesh(anatomy: EyeAnatomy, n_polar: int = 72, n_phi: int = 128, patch_rings: int = 8,
                patch_sectors: int = 16) -> MeshData:
    """The inner shell from the posterior pole to the iris root, normals inwards, with retina texture uv.

    The faces are grouped into patches (``patch_rings`` rings of quads by ``n_phi / patch_sectors`` of them), so a
    renderer can draw only the patches seen through the pupil; ``chunks`` holds the face offsets.
    """
    polar = np.linspace(0.0, anatomy.cut_polar_rad, n_polar)
    v, tp, faces = _ring_grid(polar, n_phi, anatomy.radius_mm)
    n = -v / anatomy.radius_mm
    # _grid_faces lists the quads' first triangles, then their second ones, ring by ring.
    quad = np.arange(len(faces)) % ((n_polar - 1) * n_phi)
    per_sector = -(-n_phi // patch_sectors)
    patch = (quad // n_phi) // patch_rings * patch_sectors + (quad % n_phi) // per_sector
    order = np.argsort(patch, kind="stable")
    n_patches = int(patch.max()) + 1
    chunks = np.searchsorted(patch[order], np.arange(n_patches + 1))
    return MeshData(v, n, orient_faces(v, faces[order], n), uv=retina_uv(tp[:, 0], tp[:, 1]), chunks=chunks)


def retina_mesh_even(anatomy: EyeAnatomy, spacing_mm: float, patch_mm: float = 1.0) -> MeshData:
    """The inner shell from the posterior pole to the iris root (as :func:`retina_mesh`: normals inwards, retina
    texture uv, patches in ``chunks``), its vertices about ``spacing_mm`` apart along and across the meridians.

    Rings of equal polar spacing, each with as many vertices as its circumference holds at ``spacing_mm`` (a
    multiple of 4, at least 8; the pole one vertex), neighbouring rings zipped together by their vertices' azimuths:
    near-equilateral triangles everywhere, where :func:`retina_mesh`'s grid has slivers near the pole (its sectors
    narrow with ``sin theta``). A triangle's points lie at most about ``spacing_mm^2 / (4 R)`` inside the sphere.
    Patches: bands of about ``patch_mm`` of rings by sectors about ``patch_mm`` wide.

    Args:
        anatomy: the eye.
        spacing_mm: the vertices' spacing, mm (> 0).
        patch_mm: a patch's side, mm (>= spacing_mm).
    """
    R = anatomy.radius_mm
    cut = anatomy.cut_polar_rad
    n_rings = int(math.ceil(cut * R / spacing_mm)) + 1
    polar = np.linspace(0.0, cut, n_rings)
    counts = [1] + [max(8, 4 * math.ceil(2.0 * math.pi * R * math.sin(t) / spacing_mm / 4.0)) for t in polar[1:]]
    # Each ring's vertices at fractions (k + offset) / n of the turn; odd rings shifted by half a step.
    turns = [np.zeros(1)] + [(np.arange(n) + 0.5 * (i % 2)) / n for i, n in enumerate(counts[1:], start=1)]
    starts = np.cumsum([0] + counts[:-1])
    faces, ring_of_face = [], []
    for i in range(n_rings - 1):
        a0, na, b0, nb = int(starts[i]), counts[i], int(starts[i + 1]), counts[i + 1]
        if na == 1:  # the pole: a fan
            k = np.arange(nb)
            tri = np.stack([np.full(nb, a0), b0 + k, b0 + (k + 1) % nb], axis=1)
        else:
            tri = np.array(_zip_rings(a0, turns[i], b0, turns[i + 1]))
        faces.append(tri)
        ring_of_face.append(np.full(len(tri), i))
    f = np.concatenate(faces)
    band = np.concatenate(ring_of_face)
    theta = np.repeat(polar, counts)
    phi = 2.0 * np.pi * np.concatenate(turns)
    v = R * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)], axis=-1)
    n = -v / R
    # Patches: bands of rings by sectors of about patch_mm at each band's outer ring.
    rings_per = max(1, int(round(patch_mm / (cut * R / (n_rings - 1)))))
    b = band // rings_per
    outer = np.minimum((b + 1) * rings_per, n_rings - 1)
    sectors = np.maximum(1, np.round(2.0 * np.pi * R * np.sin(polar[outer]) / patch_mm)).astype(int)
    c = v[f].mean(axis=1)
    az = np.mod(np.arctan2(c[:, 1], c[:, 0]), 2.0 * np.pi)
    sector = np.minimum((az / (2.0 * np.pi) * sectors).astype(int), sectors - 1)
    _, patch = np.unique(b * (int(sectors.max()) + 1) + sector, return_inverse=True)
    order = np.argsort(patch, kind="stable")
    chunks = np.searchsorted(patch[order], np.arange(int(patch.max()) + 2))
    return MeshData(v, n, orient_faces(v, f[order], n), uv=retina_uv(theta, phi), chunks=chunks)


def _zip_rings(a0: int, ta: np.ndarray, b0: int, tb: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles between two rings of ``len(ta)`` and ``len(tb)`` vertices (first ids ``a0``, ``b0``) at the turn
    fractions ``ta``, ``tb`` (sorted, in [0, 1)): walking both by azimuth, each step advances the ring whose next
    vertex comes first; ``len(ta) + len(tb)`` triangles."""
    na, nb = len(ta), len(tb)

    def at(t, k):  # the k-th vertex's fraction, unwrapped past the turn
        return t[k % len(t)] + k // len(t)

    out, ia, ib = [], 0, 0
    while ia < na or ib < nb:
        if ib == nb or (ia < na and at(ta, ia + 1) < at(tb, ib + 1)):
            out.append((a0 + ia % na, a0 + (ia + 1) % na, b0 + ib % nb))
            ia += 1
        else:
            out.append((a0 + ia % na, b0 + (ib + 1) % nb, b0 + ib % nb))
            ib += 1
    return out


def _annulus(r0: float, r1: float, z: float, n_r: int, n_phi: int, up: bool) -> tuple[MeshData, np.ndarray]:
    r = np.linspace(r0, r1, n_r)
    phi = np.linspace(0.0, 2.0 * np.pi, n_phi, endpoint=False)
    rr, pp = np.meshgrid(r, phi, indexing="ij")
    v = np.stack([rr * np.cos(pp), rr * np.sin(pp), np.full_like(rr, z)], -1).reshape(-1, 3)
    n = np.tile([0.0, 0.0, 1.0 if up else -1.0], (len(v), 1))
    faces = orient_faces(v, _grid_faces(n_r, n_phi), n)
    return MeshData(v, n, faces), np.stack([rr.ravel(), pp.ravel()], 1)


def body_mesh(anatomy: EyeAnatomy, trocars_eye_mm: list[np.ndarray], seed: int = 0) -> MeshData:
    """The opaque rest of the eye, vertex-coloured: the sclera's outside, the iris (front: stroma with radial
    fibres; back: dark pigment epithelium, what one sees from inside), and the trocar cannulas."""
    rng = np.random.default_rng(seed)
    a = anatomy
    parts = []
    # Sclera, outside, normals outwards.
    outer = a.radius_mm + a.sclera_mm
    polar = np.linspace(0.0, math.acos(-a.iris_z_mm / outer), 48)
    v, tp, faces = _ring_grid(polar, 96, outer)
    n = v / outer
    limbus = _smoothstep(math.radians(130.0), math.radians(141.0), tp[:, 0])[:, None]
    col = np.array([0.86, 0.84, 0.80]) * (1 - limbus) + np.array([0.70, 0.62, 0.60]) * limbus
    parts.append(MeshData(v, n, orient_faces(v, faces, n), colors=np.hstack([col, np.ones((len(v), 1))])))
    # Iris front (towards the microscope), out to the sclera's rim so no gap shows.
    r_root_out = math.sqrt(outer**2 - a.iris_z_mm**2)
    front, rp = _annulus(a.pupil_radius_mm, r_root_out, a.iris_z_mm, 12, 192, up=True)
    fibres = rng.uniform(0.75, 1.25, 192)[((rp[:, 1] / (2 * np.pi)) * 192).astype(int) % 192]
    t = (rp[:, 0] - a.pupil_radius_mm) / (r_root_out - a.pupil_radius_mm)
    collarette = 1.0 + 0.25 * np.exp(-0.5 * ((t - 0.3) / 0.07) ** 2)
    ruff = np.where(t < 0.06, 0.35, 1.0)
    base = np.array([0.36, 0.22, 0.12])
    front.colors = np.hstack([np.clip(base[None] * (fibres * collarette * ruff)[:, None], 0, 1),
                              np.ones((len(front.vertices), 1))])
    parts.append(front)
    # Iris back (pigment epithelium), just below the front.
    r_root_in = math.sqrt(a.radius_mm**2 - (a.iris_z_mm - 0.05) ** 2)
    back, _ = _annulus(a.pupil_radius_mm, r_root_in, a.iris_z_mm - 0.05, 4, 192, up=False)
    back.colors = np.tile([0.07, 0.045, 0.035, 1.0], (len(back.vertices), 1))
    parts.append(back)
    for p in trocars_eye_mm:
        parts.append(_cannula(np.asarray(p, float)))
    return MeshData.concat(parts)


def _cannula(p: np.ndarray) -> MeshData:
    """A trocar cannula at ``p`` on the shell (eye frame): a tube through the wall and a collar outside."""
    import trimesh

    axis = p / np.linalg.norm(p)
    tube = trimesh.creation.annulus(r_min=0.42, r_max=0.52, height=2.2, sections=24)
    tube.apply_translation([0, 0, 0.5])
    collar = trimesh.creation.annulus(r_min=0.42, r_max=1.1, height=0.35, sections=24)
    collar.apply_translation([0, 0, 1.45])
    m = trimesh.util.concatenate([tube, collar])
    m.apply_transform(_frame_z(axis, p))
    col = np.tile([0.55, 0.56, 0.6, 1.0], (len(m.vertices), 1))
    return MeshData(np.asarray(m.vertices), np.asarray(m.vertex_normals), np.asarray(m.faces), colors=col)


def _frame_z(z_axis: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """4x4 pose whose +z is ``z_axis`` (unit) and origin ``origin``."""
    z = z_axis / np.linalg.norm(z_axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = origin
    return T


def lens_rim_mesh(anatomy: EyeAnatomy) -> MeshData:
    """The crystalline lens's equator, as seen from inside behind the iris: a thin translucent torus."""
    import trimesh

    m = trimesh.creation.torus(major_radius=anatomy.lens_radius_mm, minor_radius=0.45 * anatomy.radius_mm / 12.0,
                               major_sections=96, minor_sections=12)
    m.apply_translation([0.0, 0.0, anatomy.lens_rim_z_mm])
    return MeshData(np.asarray(m.vertices), np.asarray(m.vertex_normals), np.asarray(m.faces))
