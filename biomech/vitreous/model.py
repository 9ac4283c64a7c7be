"""The vitreous lattice: what never changes (:class:`Model`: the grid, each link's limits, the attachments) and what
evolves (:class:`State`: each element's position and whether it is still there).

The gel is a cube of ``n³`` elements on a grid of spacing ``h`` (mm) about the eye's centre; those inside the
vitreous cavity (inside the retina, behind the lens) exist. Each element is linked to its six face neighbours. A
link along axis ``d`` between elements ``a`` (lower) and ``b = a + e_d`` holds (3D ChainMail, Gibson 1997) ::

    lo[a, d] <= q_b[d] - q_a[d] <= hi[a, d]      |q_b[k] - q_a[k]| <= sh[a, d]   (k != d)

so every limit is a difference of one coordinate between two elements, axis by axis. The limits are per link (the
mean of the two elements' ratios: Enhanced ChainMail's inhomogeneous material, Schill et al. 1998), so a soft core,
a firmer cortex and a rigid inclusion sit in one lattice.

Positions are integers in units of :data:`UNIT_MM` (0.1 µm). Integer sums are exact and associative, so the
propagation's result does not depend on the order in which elements are visited (see ``chainmail.py``): the
parallel kernels and the sequential reference agree bit for bit, and a rigid link (lower = upper limit) is exactly
rigid, with no rounding to creep through it.

Elements are grouped in blocks of :data:`BLOCK`³ for the kernels, which skip blocks nothing reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from biomech.errors import ModelError
from biomech.vitreous.settings import MAX_ELEMENTS, PVD_STATES

__all__ = ["BLOCK", "REGIONS", "UNIT_MM", "Lattice", "Model", "State", "attached_regions", "link_limits"]

UNIT_MM = 1e-4  # one position unit: 0.1 µm
BLOCK = 4  # elements along each axis of a block

# Attachment regions (an element's ``region``); 0: not attached to the retina.
REGIONS = ("base", "disc", "macula", "posterior")
REGION_CODE = {name: i + 1 for i, name in enumerate(REGIONS)}

# The smallest link length over the grid spacing: closer, two elements would be one.
MIN_RATIO_FLOOR = 0.05


def attached_regions(pvd: str) -> tuple[str, ...]:
    """The regions where the gel holds to the retina in detachment state ``pvd`` (``attached``: everywhere behind
    the base; ``partial``: the base, the disc and the macula; ``complete``: the base only).

    Raises:
        ModelError: an unknown state.
    """
    if pvd == "attached":
        return REGIONS
    if pvd == "partial":
        return ("base", "disc", "macula")
    if pvd == "complete":
        return ("base",)
    raise ModelError(f"[vitreous] pvd = {pvd!r}: must be one of {', '.join(map(repr, PVD_STATES))}")


@dataclass
class Lattice:
    """A lattice in host arrays, before it is checked and uploaded (:meth:`finalize`); flat arrays of ``n³``
    elements in ``(i, j, k)`` order (``e = (i * n + j) * n + k``, ``i`` along x).

    Attributes:
        n: elements per axis. spacing_mm: grid spacing, mm. origin_mm: (3,) the rest position of element 0, mm.
        inside: (n³,) bool, the elements that exist.
        min_ratio, max_ratio: (n³,) each element's half of its links' length limits, over the spacing (a link's
            limit is the mean of its two elements'); ``min_ratio <= 1 <= max_ratio``.
        shear_ratio: (n³,) the same for the transverse limits (>= 0).
        modulus_pa: (n³,) G' (Pa; inf: rigid), for the traction forces.
        fluidity: (n³,) 0 (formed gel) .. 1 (liquid): how easily the vitrector draws it.
        region: (n³,) int, the attachment region (:data:`REGIONS`, 1-based; 0: none).
        cortex: (n³,) bool, cortical gel (the membrane's coupling and the view read it).
    """

    n: int
    spacing_mm: float
    origin_mm: np.ndarray
    inside: np.ndarray
    min_ratio: np.ndarray
    max_ratio: np.ndarray
    shear_ratio: np.ndarray
    modulus_pa: np.ndarray
    fluidity: np.ndarray
    region: np.ndarray
    cortex: np.ndarray

    @classmethod
    def box(cls, n: int, spacing_mm: float, min_ratio=0.8, max_ratio=1.2, shear_ratio=0.2, modulus_pa=3.0,
            origin_mm=(0.0, 0.0, 0.0)) -> Lattice:
        """A full cube of ``n³`` elements with uniform limits (scalars, or (n³,) arrays), nothing attached.

        Raises:
            ModelError: ``n`` not in [1, 256] or too many elements.
        """
        _check_size(n)
        m = n**3

        def each(v, dtype=float):
            return np.broadcast_to(np.asarray(v, dtype=dtype), (m,)).copy()

        return cls(n, float(spacing_mm), np.asarray(origin_mm, float), np.ones(m, bool), each(min_ratio),
                   each(max_ratio), each(shear_ratio), each(modulus_pa), np.zeros(m), np.zeros(m, np.int32),
                   np.zeros(m, bool))

    def index(self, i, j, k):
        """The flat index of element ``(i, j, k)``."""
        return (np.asarray(i) * self.n + np.asarray(j)) * self.n + np.asarray(k)

    def rest_mm(self) -> np.ndarray:
        """(n³, 3) every element's rest position, mm."""
        g = np.arange(self.n)
        i, j, k = np.meshgrid(g, g, g, indexing="ij")
        return self.origin_mm + self.spacing_mm * np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)

    def finalize(self, device="cpu") -> Model:
        """Check the lattice and upload it.

        Raises:
            ModelError: a size <= 0 or past :data:`~biomech.vitreous.settings.MAX_ELEMENTS`; a non-finite or
                non-positive spacing; NaN or negative limits; a minimum above a maximum, or limits the rest lattice
                breaks (``min_ratio > 1`` or ``max_ratio < 1``); a non-positive or NaN modulus; a fluidity outside
                [0, 1]; no element inside.
        """
        _check_size(self.n)
        m = self.n**3
        if not (math.isfinite(self.spacing_mm) and self.spacing_mm > 0):
            raise ModelError(f"vitreous lattice: spacing_mm = {self.spacing_mm}: must be > 0 and finite")
        if round(self.spacing_mm / UNIT_MM) < 10:
            raise ModelError(f"vitreous lattice: spacing_mm = {self.spacing_mm}: must be at least {10 * UNIT_MM} mm")
        names = ("inside", "min_ratio", "max_ratio", "shear_ratio", "modulus_pa", "fluidity", "region", "cortex")
        for name in names:
            shape = np.shape(getattr(self, name))
            if shape != (m,):
                raise ModelError(f"vitreous lattice: {name}: expected shape ({m},), got {shape}")
        lo, hi, sh = (np.asarray(getattr(self, k), float) for k in ("min_ratio", "max_ratio", "shear_ratio"))
        for name, v in (("min_ratio", lo), ("max_ratio", hi), ("shear_ratio", sh)):
            _first_bad(np.isnan(v), name, v, "is NaN")
            _first_bad(v < 0, name, v, "is negative: a limit is a length")
            _first_bad(np.isinf(v) & (name != "max_ratio"), name, v, "must be finite")
        _first_bad(lo > hi, "min_ratio", lo, "is above max_ratio", other=hi)
        _first_bad(lo > 1.0, "min_ratio", lo, "is above 1: the rest lattice would break its own limit")
        _first_bad(hi < 1.0, "max_ratio", hi, "is below 1: the rest lattice would break its own limit")
        _first_bad(lo < MIN_RATIO_FLOOR, "min_ratio", lo, f"is below {MIN_RATIO_FLOOR}: elements would overlap")
        g = np.asarray(self.modulus_pa, float)
        _first_bad(np.isnan(g) | (g <= 0), "modulus_pa", g, "must be > 0 (inf: rigid)")
        f = np.asarray(self.fluidity, float)
        _first_bad(~((f >= 0) & (f <= 1)), "fluidity", f, "must be in [0, 1]")
        if not np.any(self.inside):
            raise ModelError("vitreous lattice: no element inside the cavity")
        if not np.all(np.isfinite(self.origin_mm)) or np.shape(self.origin_mm) != (3,):
            raise ModelError(f"vitreous lattice: origin_mm = {self.origin_mm}: must be a finite 3-vector")
        return Model(self, device)


def _check_size(n) -> None:
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise ModelError(f"[vitreous] lattice = {n!r}: expected an integer")
    if n <= 0:
        raise ModelError(f"[vitreous] lattice = {n}: must be > 0")
    if n**3 > MAX_ELEMENTS:
        raise ModelError(f"[vitreous] lattice = {n}: {n**3} elements is beyond memory (at most "
                         f"{round(MAX_ELEMENTS ** (1 / 3))}³ = {MAX_ELEMENTS})")


def _first_bad(bad: np.ndarray, name: str, values: np.ndarray, why: str, other: np.ndarray | None = None) -> None:
    idx = np.flatnonzero(bad)
    if len(idx):
        e = int(idx[0])
        extra = "" if other is None else f" = {other[e]:g}"
        more = f" ({len(idx)} such)" if len(idx) > 1 else ""
        raise ModelError(f"vitreous lattice: element {e}: {name} = {values[e]:g} {why}{extra}{more}")


def link_limits(lat: Lattice, h_units: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each element's three links towards +x, +y, +z: (n³, 3) int32 lower and upper length limits and transverse
    limits, in position units (the mean of the two elements' ratios times the spacing; a link to an element that does
    not exist is left at the element's own, and never read)."""
    n = lat.n
    shape = (n, n, n)
    lo_e, hi_e, sh_e = (np.asarray(getattr(lat, k), float).reshape(shape) for k in
                        ("min_ratio", "max_ratio", "shear_ratio"))
    hi_e = np.minimum(hi_e, 1e6)  # an unlimited stretch, kept finite
    out = [np.empty((n**3, 3), np.int64) for _ in range(3)]
    for d in range(3):
        for arr, src in zip(out, (lo_e, hi_e, sh_e), strict=True):
            nb = np.roll(src, -1, axis=d)
            mean = 0.5 * (src + nb)
            last = [slice(None)] * 3
            last[d] = -1
            mean[tuple(last)] = src[tuple(last)]
            arr[:, d] = np.round(mean * h_units).ravel()
    lo, hi, sh = out
    lim = np.iinfo(np.int32).max // 4
    return (lo.astype(np.int32), np.minimum(hi, lim).astype(np.int32), np.minimum(sh, lim).astype(np.int32))


class Model:
    """The finalized lattice on one Warp device (see :class:`Lattice`). Never changes while it runs.

    Attributes:
        n: elements per axis; count: ``n³``; blocks_per_axis, block_count: the kernels' blocks.
        spacing_mm, h_units: the grid spacing, mm and position units. origin_mm: (3,) element 0's rest position.
        origin_units: vec3i, the same in units. element_volume_mm3: ``spacing³``.
        lattice: the host :class:`Lattice` it was made from.
        link_lo, link_hi, link_sh: (n³, 3) int32 the +x/+y/+z links' limits, units.
        modulus_pa, fluidity: (n³,) float32. region: (n³,) int32. cortex: (n³,) int32.
        inside: (n³,) int32, 1 for elements that exist at the start.
    """

    def __init__(self, lat: Lattice, device="cpu"):
        self.device = d = wp.get_device(device)
        self.lattice = lat
        self.n = n = int(lat.n)
        self.count = n**3
        self.blocks_per_axis = (n + BLOCK - 1) // BLOCK
        self.block_count = self.blocks_per_axis**3
        self.spacing_mm = float(lat.spacing_mm)
        self.h_units = int(round(self.spacing_mm / UNIT_MM))
        self.origin_mm = np.asarray(lat.origin_mm, float)
        self.origin_units = wp.vec3i(*(int(round(v / UNIT_MM)) for v in self.origin_mm))
        self.element_volume_mm3 = self.spacing_mm**3
        lo, hi, sh = link_limits(lat, self.h_units)
        self.link_lo = wp.array(lo, dtype=wp.int32, device=d)
        self.link_hi = wp.array(hi, dtype=wp.int32, device=d)
        self.link_sh = wp.array(sh, dtype=wp.int32, device=d)
        g = np.asarray(lat.modulus_pa, float)
        self.modulus_np = g
        self.modulus_pa = wp.array(np.minimum(g, 1e30).astype(np.float32), dtype=wp.float32, device=d)
        self.fluidity = wp.array(np.asarray(lat.fluidity, np.float32), dtype=wp.float32, device=d)
        self.region_np = np.asarray(lat.region, np.int32)
        self.region = wp.array(self.region_np, dtype=wp.int32, device=d)
        self.cortex_np = np.asarray(lat.cortex, bool)
        self.cortex = wp.array(self.cortex_np.astype(np.int32), dtype=wp.int32, device=d)
        self.inside_np = np.asarray(lat.inside, bool)
        self.inside = wp.array(self.inside_np.astype(np.int32), dtype=wp.int32, device=d)
        rest = np.rint(lat.rest_mm() / UNIT_MM).astype(np.int64)
        self.rest_units_np = rest
        self.rest_mm_np = rest * UNIT_MM
        # the attachments: every element of a region (a short list the traction kernel walks)
        self.attach_np = np.flatnonzero((self.region_np > 0) & self.inside_np).astype(np.int32)

    def state(self) -> State:
        """A fresh State: every element at rest, every element inside the cavity present."""
        return State(self)


class State:
    """What evolves.

    Attributes:
        pos: (n³,) vec3i, each element's position in units of :data:`UNIT_MM`, eye frame.
        alive: (n³,) int32, 1 while the element exists (inside the cavity and not cut).
    """

    def __init__(self, model: Model):
        d = model.device
        self.pos = wp.array(model.rest_units_np.astype(np.int32), dtype=wp.vec3i, device=d)
        self.alive = wp.clone(model.inside)

    def positions_mm(self) -> np.ndarray:
        """(n³, 3) float64 positions, mm (a copy from the device)."""
        return self.pos.numpy().astype(np.float64) * UNIT_MM
