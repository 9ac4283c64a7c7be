"""The stained vitreous: white specks carried by the gel's elements, gone with the elements the cutter takes.

The gel is clear in surgery; surgeons make it visible by injecting triamcinolone, whose white crystals stick to
the collagen and show in the light pipe's beam. Each element the gel's view marks ``stained`` (the seeded share
``[vitreous] stain`` of the elements, ``biomech.VitreousView.stained``) carries a speck, placed inside its element at
an offset of its own; the speck moves with its element, and when the vitrector aspirates and cuts the element its
speck goes with it (the view no longer holds the element). With ``stain`` 0 no element is stained and nothing is
drawn. A plain view that does not say which elements are stained (no ``stained`` attribute: a lattice made for a
test, the gallery or a benchmark) has a fixed share of its elements carry one (:data:`SPECK_SHARE`).

Where inside its element a speck sits (and, for a plain view, whether it has one) is decided by the element's rest
position (its place in the lattice), not by its index in the view: cutting elements renumbers the rest, and no
speck jumps to another element. ``render`` never imports ``biomech``: the gel arrives as any object with the
attributes of :class:`GelView` (the vitreous stage's view), in the eye frame, mm.

The specks are drawn as points of :func:`speck_size_px` pixels, as light added to what lies behind them (their
material is ``additive``: :mod:`render.passes` draws them after every other mesh, depth-tested against the scene,
writing no depth, casting no shadow; render/shaders/speck.vert): each scatters the lamps' light that reaches it,
from whichever side it comes, with no ambient term. A speck in the beam shows white; one outside it, or in the dark,
adds (almost) nothing, and none darkens what is behind it, as real triamcinolone crystals do.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from render.errors import SceneError
from render.platform import ensure_offscreen_platform

__all__ = ["SPECK_SHARE", "GelView", "VitreousLayer", "speck_offsets", "speck_size_px"]

SPECK_SHARE = 0.35  # elements that carry a speck in a view that does not say which are stained
SPECK_RGBA = (0.92, 0.92, 0.9, 1.0)


@runtime_checkable
class GelView(Protocol):
    """The gel as the renderer reads it (the vitreous stage's view).

    Attributes:
        positions_mm: (K, 3) float, the elements still there, eye frame, mm.
        rest_mm: (K, 3) float, where each of them rests, eye frame, mm (what identifies an element).
        spacing_mm: the lattice's spacing, mm.
        stained: (K,) bool, optional: the elements that carry triamcinolone (each one speck); a view without it
            has :data:`SPECK_SHARE` of its elements carry one, picked by their rest positions.
    """

    @property
    def positions_mm(self) -> np.ndarray: ...

    @property
    def rest_mm(self) -> np.ndarray: ...

    @property
    def spacing_mm(self) -> float: ...


def _hash01(keys: np.ndarray, salt: int) -> np.ndarray:
    """A uniform number in [0, 1) for each row of integer ``keys`` (K, 3) (a 64-bit mix of the three)."""
    k = keys.astype(np.uint64)
    with np.errstate(over="ignore"):
        h = (k[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (k[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) \
            ^ (k[:, 2] * np.uint64(0x165667B19E3779F9)) ^ np.uint64(salt)
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xFF51AFD7ED558CCD)
        h ^= h >> np.uint64(33)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def speck_offsets(rest_mm: np.ndarray, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The specks of elements at rest positions (K, 3) mm: ``(carries (K,) bool, offset (K, 3) mm)``: which of them
    carry one in a view that does not say which are stained (:data:`SPECK_SHARE` of them), and the offset of an
    element's speck from the element (within 0.4 spacing along each axis)."""
    keys = np.round(np.asarray(rest_mm, float) / spacing_mm).astype(np.int64) + (1 << 20)
    carries = _hash01(keys, 1) < SPECK_SHARE
    offset = np.stack([_hash01(keys, 2 + i) - 0.5 for i in range(3)], axis=1) * (0.8 * spacing_mm)
    return carries, offset


def speck_size_px(width_px: int) -> float:
    """The specks' size on screen, pixels, for views ``width_px`` wide: 2 at 640, growing with the width."""
    return max(1.0, round(width_px / 320.0))


class VitreousLayer:
    """The specks' pyrender mesh (points), refilled from the gel's view every frame.

    Attributes:
        mesh: the pyrender ``Mesh`` (its one primitive is ``POINTS``, its material ``additive``: drawn as light
            added to what lies behind it), hidden until stained and given a gel.
        stained: whether the stained elements' specks are drawn (``[render] stain_vitreous``); False: nothing is.
        n_specks: specks in the last update.
    """

    def __init__(self):
        ensure_offscreen_platform()
        import pyrender

        self.material = pyrender.MetallicRoughnessMaterial(baseColorFactor=SPECK_RGBA, metallicFactor=0.0,
                                                           roughnessFactor=0.9, alphaMode="OPAQUE")
        self.material.additive = True  # light added to what lies behind (render.passes, render/shaders/speck.vert)
        self.mesh = pyrender.Mesh([pyrender.Primitive(positions=np.zeros((1, 3), np.float32), material=self.material,
                                                      mode=0)], name="vitreous_specks")
        self.mesh.is_visible = False
        self.stained = False
        self.n_specks = 0
        # The specks' placement of the last gel's rest positions (a gel's elements keep theirs until cut): (rest,
        # spacing, carries, offset). And the specks last handed out (None: the mesh holds none of this gel's).
        self._placed: tuple[np.ndarray, float, np.ndarray, np.ndarray] | None = None
        self._handed: np.ndarray | None = None

    def positions(self, gel: GelView) -> np.ndarray:
        """The specks' positions (S, 3) float32, eye frame, mm, of ``gel``: one for each of its stained elements
        (``gel.stained``; a view without it: :data:`SPECK_SHARE` of them), in the elements' order.

        Raises:
            SceneError: a view without the attributes of :class:`GelView`, arrays of the wrong shape or ``stained``
                not boolean, a spacing that is not positive, or non-finite positions.
        """
        for name in ("positions_mm", "rest_mm", "spacing_mm"):
            if not hasattr(gel, name):
                raise SceneError(f"vitreous view {type(gel).__name__}: no attribute {name!r} (see "
                                 "render.vitreous.GelView)")
        p = np.asarray(gel.positions_mm, float)
        rest = np.asarray(gel.rest_mm, float)
        spacing = float(gel.spacing_mm)
        if p.ndim != 2 or p.shape[1] != 3 or rest.shape != p.shape:
            raise SceneError(f"vitreous view: positions_mm {p.shape} and rest_mm {rest.shape}, expected (K, 3) each")
        if not (np.isfinite(spacing) and spacing > 0):
            raise SceneError(f"vitreous view: spacing_mm {spacing}, must be > 0")
        if not np.all(np.isfinite(p)):
            raise SceneError(f"vitreous view: {int((~np.isfinite(p)).any(axis=1).sum())} non-finite positions")
        stained = getattr(gel, "stained", None)
        if stained is not None:
            stained = np.asarray(stained)
            if stained.shape != (len(p),) or stained.dtype != np.bool_:
                raise SceneError(f"vitreous view: stained {stained.dtype} {stained.shape}, expected bool "
                                 f"({len(p)},) (one flag an element)")
        placed = self._placed
        if placed is not None and placed[1] == spacing and np.array_equal(placed[0], rest):
            carries, offset = placed[2], placed[3]
        else:  # the hashes of every element (1.5-3 ms a frame of the live run's 32-cubed gel): only when cut
            carries, offset = speck_offsets(rest, spacing)
            self._placed = (rest.copy(), spacing, carries, offset)
        if stained is not None:
            carries = stained
        return (p[carries] + offset[carries]).astype(np.float32)

    def update(self, gel: GelView | None) -> Any:
        """The :class:`render.tissue.MeshUpdate` arguments for the renderer, or None when nothing is drawn (not
        stained, no gel, no speck left) or when the specks are where the mesh has them already (the last update's,
        drawn since: a gel at rest uploads nothing); shows or hides the mesh."""
        from render.tissue import MeshUpdate

        if gel is None or not self.stained:
            self.mesh.is_visible = False
            self._handed = None
            return None
        s = self.positions(gel)
        self.n_specks = len(s)
        self.mesh.is_visible = len(s) > 0
        if not len(s):
            self._handed = None
            return None
        if self._handed is not None and np.array_equal(s, self._handed):
            return None
        self._handed = s
        return MeshUpdate(self.mesh, s, None, None, None)
