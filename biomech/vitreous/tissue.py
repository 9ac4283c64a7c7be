"""The vitreous cavity's lattice: which elements exist (inside the retina, behind the lens), which are cortex, core
or liquefied lacunae, and which hold to the retina (the vitreous base about the ora serrata, the optic disc, the
macula, the rest of the posterior retina). Eye frame, mm: +z towards the cornea, the fovea at ``(0, 0, -R)``, the
disc nasal of it (towards -x).
"""

from __future__ import annotations

import numpy as np

from biomech.errors import ModelError
from biomech.vitreous.model import REGION_CODE, Lattice, Model
from biomech.vitreous.settings import VitreousParams

__all__ = ["RETINA_CLEARANCE_MM", "build_lattice", "build_vitreous"]

# How far inside the eye sphere the gel's outer elements sit at most, mm: the retina (0.1-0.3 mm) and the membrane
# on it lie between.
RETINA_CLEARANCE_MM = 0.1

# Caps on the strains at which links go taut (see settings): compression, stretch, shear.
MAX_COMPRESSION, MAX_STRETCH, MAX_SHEAR = 0.9, 2.0, 1.0


def _lacunae(rest: np.ndarray, core: np.ndarray, share: float, radius_mm: float, seed: int) -> np.ndarray:
    """The liquefied share of the core: a smooth seeded field over it (a sum of Gaussian pockets, central ones first:
    liquefaction starts in the centre), its top ``share`` taken."""
    out = np.zeros(len(rest), bool)
    idx = np.flatnonzero(core)
    if share <= 0 or len(idx) == 0:
        return out
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 0.35 * radius_mm, (16, 3))
    widths = rng.uniform(0.12, 0.25, 16) * radius_mm
    p = rest[idx]
    field = np.zeros(len(idx))
    for c, w in zip(centres, widths, strict=True):
        field += np.exp(-np.sum((p - c) ** 2, axis=1) / (2 * w * w))
    field -= 0.1 * np.linalg.norm(p, axis=1) / radius_mm
    k = int(round(share * len(idx)))
    if k:
        out[idx[np.argsort(-field, kind="stable")[:k]]] = True
    return out


def build_lattice(eye_radius_mm: float, params: VitreousParams | None = None) -> Lattice:
    """The cavity's lattice for an eye of ``eye_radius_mm`` (host arrays; :meth:`Lattice.finalize` uploads it).

    Raises:
        ModelError: a setting out of range, an eye too small for the gel.
    """
    params = VitreousParams() if params is None else params
    params.check()
    if not (eye_radius_mm > 2 * RETINA_CLEARANCE_MM + params.cortex_thickness_mm):
        raise ModelError(f"eye radius {eye_radius_mm} mm: too small for the vitreous")
    n = params.lattice
    cavity = eye_radius_mm - RETINA_CLEARANCE_MM
    h = 2 * cavity / n
    origin = np.full(3, -cavity + 0.5 * h)
    lat = Lattice.box(n, h, origin_mm=origin)
    rest = lat.rest_mm()
    r = np.linalg.norm(rest, axis=1)
    rho2 = rest[:, 0] ** 2 + rest[:, 1] ** 2
    # the anterior hyaloid behind the lens is concave (the patellar fossa), reaching the wall at the pars plana
    inside = (r <= cavity - 0.5 * h) & (rest[:, 2] <= params.front_z_mm + 0.12 * rho2)
    depth = (cavity - 0.5 * h) - r  # how far inside the outermost shell, mm
    wall = inside & (depth < h)
    cortex = inside & (depth < max(params.cortex_thickness_mm, h))
    unit = rest / np.maximum(r, 1e-9)[:, None]
    polar = np.degrees(np.arccos(np.clip(unit[:, 2], -1.0, 1.0)))
    fovea = np.array([0.0, 0.0, -1.0])
    a = np.radians(params.disc_offset_deg)
    disc = np.array([-np.sin(a), 0.0, -np.cos(a)])
    arc_fovea = eye_radius_mm * np.arccos(np.clip(unit @ fovea, -1.0, 1.0))
    arc_disc = eye_radius_mm * np.arccos(np.clip(unit @ disc, -1.0, 1.0))
    region = np.zeros(len(rest), np.int32)
    base = wall & (polar >= params.base_from_deg) & (polar <= params.base_to_deg)
    region[wall & (polar > params.base_to_deg)] = REGION_CODE["posterior"]
    region[wall & (arc_fovea <= params.macula_radius_mm)] = REGION_CODE["macula"]
    region[wall & (arc_disc <= params.disc_radius_mm)] = REGION_CODE["disc"]
    region[base] = REGION_CODE["base"]
    liquid = _lacunae(rest, inside & ~cortex, params.liquefied_share, cavity, params.seed)
    g = np.where(cortex, params.cortex_modulus_pa, params.core_modulus_pa)
    g = np.where(region > 0, params.cortex_modulus_pa * params.attachment_stiffening, g)
    g = np.where(liquid, params.liquid_modulus_pa, g)
    strain = params.limit_stress_pa / g  # limit_strain, elementwise
    lat.inside = inside
    lat.min_ratio = 1.0 - np.minimum(strain, MAX_COMPRESSION)
    lat.max_ratio = 1.0 + np.minimum(strain, MAX_STRETCH)
    lat.shear_ratio = np.minimum(strain, MAX_SHEAR)
    lat.modulus_pa = g
    lat.fluidity = liquid.astype(float)
    lat.region = np.where(inside, region, 0).astype(np.int32)
    lat.cortex = cortex
    return lat


def build_vitreous(eye_radius_mm: float, params: VitreousParams | None = None, device="cpu") -> Model:
    """:func:`build_lattice`, checked and uploaded to ``device``."""
    return build_lattice(eye_radius_mm, params).finalize(device)
