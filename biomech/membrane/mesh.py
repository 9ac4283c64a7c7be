"""The membrane's geometry: a triangulated disc lying on the retina over the posterior pole, and its adhesion map.

The eye frame has its origin at the eye's centre and the posterior pole (the macula) at ``(0, 0, -R)``. The disc is
laid out as an equilateral-triangle lattice in polar-map coordinates ``(u, v)`` (mm along the retina from the pole:
the azimuthal equidistant map), then wrapped onto the sphere, so its rest shape is curved like the retina under it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["lattice_disc", "vessel_adhesion", "wrap_on_sphere"]


def lattice_disc(radius_mm: float, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A disc of equilateral triangles: nodes (N, 2) mm and triangles (M, 3) (counter-clockwise in ``u, v``).

    Args:
        radius_mm: disc radius, mm (> 0).
        spacing_mm: edge length, mm (> 0, well below the radius).
    """
    if not (radius_mm > 0 and spacing_mm > 0 and spacing_mm < radius_mm):
        raise ValueError(f"lattice_disc: radius {radius_mm} mm, spacing {spacing_mm} mm: need 0 < spacing < radius")
    rows = int(math.ceil(radius_mm / (spacing_mm * math.sqrt(3) / 2)))
    cols = int(math.ceil(radius_mm / spacing_mm)) + 1
    r, c = np.meshgrid(np.arange(-rows, rows + 1), np.arange(-cols, cols + 1), indexing="ij")
    p = np.stack([(c + 0.5 * (r % 2)) * spacing_mm, r * spacing_mm * math.sqrt(3) / 2], axis=-1).reshape(-1, 2)
    pts = p[np.hypot(p[:, 0], p[:, 1]) <= radius_mm + 1e-9]
    from scipy.spatial import Delaunay

    tris = Delaunay(pts).simplices
    # Delaunay also fills the disc's convex hull with slivers along the rim: keep only lattice triangles.
    e = np.stack([np.linalg.norm(pts[tris[:, a]] - pts[tris[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))])
    tris = tris[np.all(e < 1.01 * spacing_mm, axis=0)]
    a, b, c3 = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    ccw = (b[:, 0] - a[:, 0]) * (c3[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c3[:, 0] - a[:, 0]) > 0
    tris[~ccw] = tris[~ccw][:, [0, 2, 1]]
    return pts, tris.astype(np.int64)


def wrap_on_sphere(uv_mm: np.ndarray, sphere_radius_mm: float) -> np.ndarray:
    """Map polar-map coordinates (N, 2) mm (distance along the sphere from the pole) to points (N, 3) mm on a sphere
    of ``sphere_radius_mm`` about the origin, the pole at ``(0, 0, -radius)``."""
    uv = np.asarray(uv_mm, dtype=float)
    rho = np.hypot(uv[:, 0], uv[:, 1])
    theta = rho / sphere_radius_mm
    phi = np.arctan2(uv[:, 1], uv[:, 0])
    s = np.sin(theta)
    return sphere_radius_mm * np.stack([s * np.cos(phi), s * np.sin(phi), -np.cos(theta)], axis=1)


def vessel_adhesion(uv_mm: np.ndarray, factor: float = 3.0, width_mm: float = 0.15) -> np.ndarray:
    """The adhesion map (N,): 1 on bare retina, up to ``factor`` over the vessels.

    The vessels are the temporal arcades as seen around the macula: arcs of a circle of radius 3.2 mm centred 3.6 mm
    nasal (+u) of the fovea (towards the optic disc), plus a small branch; the fovea itself is avascular. A membrane
    holds fastest along the vessels, which is where peeling tears and where surgeons slow down.
    """
    uv = np.asarray(uv_mm, dtype=float)
    centre = np.array([3.6, 0.0])
    d_arc = np.abs(np.linalg.norm(uv - centre, axis=1) - 3.2)
    d_arc = np.where(np.abs(uv[:, 1]) > 0.9, d_arc, np.inf)  # the arcades part around the avascular fovea
    # a branch running down from the superior arcade towards the fovea
    a, b = np.array([-1.2, 1.8]), np.array([-2.4, 0.6])
    t = np.clip(((uv - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
    d_branch = np.linalg.norm(uv - (a + t[:, None] * (b - a)), axis=1)
    d = np.minimum(d_arc, d_branch)
    return 1.0 + (factor - 1.0) * np.exp(-((d / width_mm) ** 2))
