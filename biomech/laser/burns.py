"""A laser burn from an exposure: its grade, size and whiteness, the beam on the fundus (slit-lamp laser through a
contact lens, or an endolaser probe), the pigmentation read from the fundus's colour, patterns of shots, and the
texels a burn paints.

Grades (the ophthalmoscopic grades of Jain et al. 2008, *Arch Ophthalmol* 126:78, and Palanker et al. 2011,
*Retina* 31:1664) follow from how far coagulation (``Omega >= 1``, :mod:`biomech.laser.thermal`) reaches into the
retina above the RPE at the burn's centre, after the histology of those grades: barely visible, the photoreceptors'
outer segments (>= 20 um); light, into the outer nuclear layer (>= 50 um); moderate, into the inner nuclear layer
(>= 115 um); intense, through to the ganglion cells (>= 185 um). Below 20 um the burn is not seen (``none``). The
burn's diameter is that of the coagulated zone at the photoreceptors (10 um above the RPE), what OCT measures as
the lesion's width; its whiteness at each radius grows with the thickness of retina coagulated there (coagulated
retina scatters: ``alpha = 1 - exp(-thickness / 80 um)``), and it whitens over the first second after the exposure
(a first-order rise, time constant :data:`WHITENING_S`; the seconds-long whitening is what clinicians wait for, the
constant itself is ours).

The one constant fitted to clinical practice is ``TissueOptics.media_transmission``: with it, a 300 um spot for
200 ms at 350 mW makes a moderate burn (coagulation 150 um into the retina) in an average fundus, in the middle of
the settings the Lumenis Novus Spectra manual gives for a barrage around a retinal break (200-500 um, 250-450 mW,
0.1-1.0 s; operator manual 0642-543-01, p. 88). Everything else (the sizes' growth with power, duration and spot, the
power needed at shorter durations, defocus) follows from the model; ``tests/biomech/laser`` compares it with the
trends of Jain et al. 2008 and Palanker et al. 2011, and with Jain's therapeutic windows (the power that ruptures,
where the RPE reaches the 180-190 C at which Sramek et al. 2009 found it vaporises, over that of the first visible
burn: here 4.9-6.0 at 100 ms and 3.4-4.2 at 20 ms for 132-330 um beams; Jain's rabbits, 3.9-5.4 and 3.0-3.7).

Known limit: the grades do not hold at short pulses, and no grading by the burn's appearance mends them. Palanker et
al. 2011 measured moderate 20-ms lesions 0.83 as wide as 100-ms ones with a 400-um beam (0.72 with 200 um). Graded by
depth, a 20-ms moderate burn comes 1.05 as wide, and heats the RPE past vaporisation (it would rupture). A 20-ms
burn as narrow as Palanker's is less coagulated at every point of the fundus than the 100-ms moderate one (``Omega``
lower everywhere, by e^3.4 with the 400-um beam and e^1.5 with 200 um; with 400 um cooler everywhere too): it
coagulates 65 um (200 um: 90 um) into the retina, the outer nuclear layer. So any whiteness that grows with the
coagulation at each point (the reflectance of the coagulated layer, its scattering times its thickness seen through
the inner retina against the local pigmentation; its denatured share ``1 - exp(-Omega)``; either averaged over the
spot) grades a 20-ms burn like a 100-ms moderate one only where it is wider than Palanker's: by the whiteness at the
centre 1.05 (the same depth, whatever the scattering and the fundus), by the whiteness over the spot 1.02-1.05, by
the denatured share 1.08, by a whitening that needs ``Omega >= 10^k`` (k = 1-5) 0.94-1.01 (from k = 2 a 100-ms
barely visible burn shows none), by the retina's coagulation with a higher activation energy (628-670 kJ/mol, as
remembered for Welch & Polhamus 1984 and Takata et al. 1974) 0.98-1.00. The thermal field, not the grading, would
have to change (``tests/biomech/laser/test_burns.py`` says so as tests).

What else was tried, with the 400-um beam and grading by depth (ratio 1.05; the tests there try each but the Gaussian
and the wings): the visible lesion's own kinetics as Schlott et al. 2012 measured them (273 kJ/mol, A 3e44 1/s: 1.06),
or a damage that is nearly a temperature threshold (1000 kJ/mol: 1.04); a softer beam (a Gaussian edge of 40-140 um:
1.05-1.11; a Gaussian: 1.18), where Palanker's patients had PASCAL's flat top (Sramek et al. 2011), or a flat top with
wide wings (10-50 % of the power in a Gaussian halo of 300-1000 um, the model's kernels superposed: 1.05-1.09); half the
light absorbed in the RPE (Schlott et al. 2016), all of it, or a paler choroid (1.05-1.06, the Palanker-wide 20-ms burn
still cooler everywhere); the width taken higher in the retina (up to 1.10 at the inner nuclear layer). Reaching a depth
in 20 ms takes a hotter source than in 100 ms, and a hotter source coagulates wider, whatever its profile, kinetics or
depth. The barely-visible grade's threshold itself agrees with Schlott et al. 2012's measured temperatures: it falls
13-16 C from 20 to 400 ms (measured: 63 to 49 C), 4-9 C warmer. Paulus et al. 2008 (one power, 5-100 ms) supports
grading by depth: there are powers at which a 330-um beam's burns are invisible at 5 ms, barely visible at 7 ms and
light from 10 ms, as they saw (though the 100-ms burn at that power heats the RPE past vaporisation here, a rupture,
which their abstract neither reports nor excludes). What does give Palanker's widths is the RPE's peak temperature: a
20-ms burn as hot as the 100-ms light or moderate one is 0.71 and 0.87 as wide as the 100-ms moderate one with 400 um
(Palanker: 0.71, 0.83) and 0.52 and 0.72 with 200 um (0.60, 0.72), and shallower, as Jain saw; but graded by that
temperature no 7-ms burn could be barely visible (the first visible one is hotter than a 100-ms light one), against
Paulus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from biomech.errors import ModelError
from biomech.laser.thermal import Beam, Exposure, ThermalModel, ThermalResult

__all__ = ["CONE_HALF_ANGLE_RAD", "ENDO_FIBRE_UM", "ENDO_NA", "GRADES", "GRADE_HEIGHTS_UM", "LENS_SPOT_MAGNIFICATION",
           "PIGMENT_REFERENCE_GREEN", "WHITE_RGB", "WHITENING_S", "Burn", "BurnPatch", "advance_whiteness",
           "advance_whitening",
           "burn", "endolaser_beam", "paint", "pattern_offsets_mm", "pigment_from_rgb", "slit_lamp_beam",
           "whiteness", "whitening"]

GRADES = ("none", "barely_visible", "light", "moderate", "intense")
GRADE_HEIGHTS_UM = {"barely_visible": 20.0, "light": 50.0, "moderate": 115.0, "intense": 185.0}
WIDTH_HEIGHT_UM = 10.0  # the photoreceptors' outer segments: where the burn's width is taken
SCATTER_UM = 80.0  # coagulated retina's whitening length: alpha = 1 - exp(-thickness / SCATTER_UM)
WHITENING_S = 0.25  # the burn's whitening time constant (98 % within the first second)
WHITE_RGB = np.array([236.0, 232.0, 222.0])  # coagulated retina, grey-white
_WHITE32 = WHITE_RGB.astype(np.float32)
# The slit-lamp laser's delivery cone in the eye, half-angle (rad): defocus by d mm spreads the spot by a blur disc of
# 2 d tan(angle). About 5 degrees: "at the 50 um setting, each diopter of induced accommodation, or erroneous ocular
# setting, almost doubles the actual spot size" ("Laser photocoagulation spot size errors stemming from the
# refractive state of the surgeon's eye"), and a diopter at the cornea moves the focus about 0.37 mm in the eye
# (1.336 / 60^2 m), so the blur is about 50 um over 0.37 mm.
CONE_HALF_ANGLE_RAD = math.radians(5.0)
LENS_SPOT_MAGNIFICATION = 1.08  # a Goldmann three-mirror lens's laser-spot factor (the makers' tables)
ENDO_FIBRE_UM = 200.0  # an endolaser probe's fibre core
ENDO_NA = 0.22  # its numerical aperture (silica fibre), in saline of index 1.336
SALINE_N = 1.336
# The fundus photograph's median green (skimage.data.retina(), inside 85 % of its field): the average pigmentation.
PIGMENT_REFERENCE_GREEN = 83.0


def slit_lamp_beam(spot_um: float, defocus_mm: float, magnification: float = LENS_SPOT_MAGNIFICATION) -> Beam:
    """The slit-lamp laser's spot on the fundus: the spot-size setting ``spot_um`` times the contact lens's
    ``magnification``, blurred by the cone (:data:`CONE_HALF_ANGLE_RAD`) over ``defocus_mm`` (either sign)."""
    blur = 2.0 * abs(defocus_mm) * 1e3 * math.tan(CONE_HALF_ANGLE_RAD)
    return Beam(spot_um * magnification, blur, edge_um=max(5.0, 0.05 * spot_um))


def endolaser_beam(distance_mm: float, fibre_um: float = ENDO_FIBRE_UM, na: float = ENDO_NA) -> Beam:
    """An endolaser probe's spot at ``distance_mm`` from its tip: the fibre's core seen through its divergence in
    saline (half-angle ``asin(na / 1.336)``), as a blur disc that grows with the distance."""
    if not (math.isfinite(distance_mm) and distance_mm >= 0):
        raise ModelError(f"endolaser: distance_mm = {distance_mm!r}: must be a finite number >= 0")
    half = math.asin(na / SALINE_N)
    return Beam(fibre_um, 2.0 * distance_mm * 1e3 * math.tan(half), edge_um=5.0)


def pigment_from_rgb(rgb: np.ndarray) -> float:
    """The local melanin relative to the average fundus, from its colour (..., 3) uint8 where the beam falls.

    At 532 nm the fundus's reflectance is its green; what it does not return, its pigment absorbs. The pigmentation
    is the optical density of the mean green relative to that of the photograph's median (:data:
    `PIGMENT_REFERENCE_GREEN`): ``ln(256 / (g + 1)) / ln(256 / (g_ref + 1))``, clipped to [0.25, 4].

    Raises:
        ModelError: an empty patch or one that is not (..., 3).
    """
    a = np.asarray(rgb)
    if a.ndim < 1 or a.shape[-1] != 3 or a.size == 0:
        raise ModelError(f"pigment: expected an (..., 3) colour patch, got shape {a.shape}")
    g = float(a[..., 1].mean())
    ref = math.log(256.0 / (PIGMENT_REFERENCE_GREEN + 1.0))
    return min(max(math.log(256.0 / (g + 1.0)) / ref, 0.25), 4.0)


@dataclass(frozen=True)
class Burn:
    """One exposure's burn.

    Attributes:
        grade: one of :data:`GRADES`. diameter_um: the coagulated zone's width at the photoreceptors (0: none).
        height_um: how far coagulation reaches into the retina at the centre (0: not past the RPE).
        peak_rise_k: the largest temperature rise in the RPE, K. absorbed_mw: the power the fundus absorbed, mW.
        beam_um: the beam's diameter on the fundus, um. radii_um (R,), alpha (R,): the final whiteness profile.
        exposure: what made it.
    """

    grade: str
    diameter_um: float
    height_um: float
    peak_rise_k: float
    absorbed_mw: float
    beam_um: float
    radii_um: np.ndarray
    alpha: np.ndarray
    exposure: Exposure

    @property
    def visible(self) -> bool:
        """Whether it left a visible burn."""
        return self.grade != "none"


def burn(model: ThermalModel, exposure: Exposure) -> Burn:
    """The burn of ``exposure`` (see the module docstring)."""
    res = model.solve(exposure)
    heights = res.heights_um
    lo = np.log(np.maximum(res.omega, 1e-300))  # (R, Z): coagulated where >= 0
    centre_h = _coagulated_height(lo[0], heights)
    grade = "none"
    for g in GRADES[1:]:
        if centre_h >= GRADE_HEIGHTS_UM[g]:
            grade = g
    if grade == "none":
        alpha = np.zeros(len(res.radii_um))
        diameter = 0.0
    else:
        h_r = _coagulated_heights(lo, heights)
        alpha = 1.0 - np.exp(-np.maximum(h_r - WIDTH_HEIGHT_UM, 0.0) / SCATTER_UM)
        diameter = 2.0 * _crossing(res, lo, WIDTH_HEIGHT_UM)
    return Burn(grade, diameter, centre_h, res.peak_rise_k, res.absorbed_mw, exposure.beam.effective_diameter_um,
                res.radii_um, alpha, exposure)


def _coagulated_height(lo: np.ndarray, heights: np.ndarray) -> float:
    """How high (um above the RPE) ``Omega >= 1`` reaches along one column (``lo``: ``log Omega`` at ``heights``),
    up to where it first falls below 1 (log-linear between heights); 0 when it does not reach the RPE's face
    (``heights[1]``)."""
    if lo[1] < 0:
        return 0.0
    below = np.flatnonzero(lo[1:] < 0)
    if len(below) == 0:
        return float(heights[-1])
    k = int(below[0])  # lo[k] >= 0 > lo[k + 1]
    return float(heights[k] + (heights[k + 1] - heights[k]) * lo[k] / (lo[k] - lo[k + 1]))


def _coagulated_heights(lo: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """:func:`_coagulated_height` of every column of ``lo`` (R, Z) at once: (R,)."""
    below = lo[:, 1:] < 0
    k = np.argmax(below, axis=1)  # lo[:, k] >= 0 > lo[:, k + 1] where a crossing exists
    rows = np.arange(len(lo))
    kk = np.minimum(k, len(heights) - 2)
    a, b = lo[rows, kk], lo[rows, kk + 1]
    h = heights[kk] + (heights[kk + 1] - heights[kk]) * a / np.where(a - b != 0, a - b, 1.0)
    out = np.where(below.any(axis=1), h, heights[-1])
    return np.where(lo[:, 1] < 0, 0.0, out)


def _crossing(res: ThermalResult, lo_omega: np.ndarray, height_um: float) -> float:
    """The radius (um) where ``Omega`` first falls below 1 at ``height_um`` (log-linear between radii and
    heights; ``lo_omega`` (R, Z) is ``log Omega``)."""
    z = res.heights_um
    j = int(np.searchsorted(z, height_um))
    f = (height_um - z[j - 1]) / (z[j] - z[j - 1])
    lo = (1 - f) * lo_omega[:, j - 1] + f * lo_omega[:, j]
    if lo[0] < 0:
        return 0.0
    below = np.flatnonzero(lo < 0)
    if len(below) == 0:
        return float(res.radii_um[-1])
    k = int(below[0]) - 1
    r = res.radii_um
    return float(r[k] + (r[k + 1] - r[k]) * lo[k] / (lo[k] - lo[k + 1]))


def whitening(t_since_s: float) -> float:
    """The share (0..1) of its final whiteness a burn shows ``t_since_s`` seconds after its exposure ended."""
    return 0.0 if t_since_s <= 0 else 1.0 - math.exp(-t_since_s / WHITENING_S)


@dataclass(frozen=True)
class BurnPatch:
    """What a burn paints: ``rgba`` (h, w, 4) uint8 over ``region`` (x, y, w, h) texels of the retina map; alpha is
    the whiteness shown (0..255), RGB the composite over the texels that were there."""

    region: tuple[int, int, int, int]
    rgba: np.ndarray


def paint(background: np.ndarray, radius_mm: np.ndarray, b: Burn, share: float,
          region: tuple[int, int, int, int]) -> BurnPatch:
    """The patch of ``b`` at ``share`` (0..1) of its whiteness over ``background`` (h, w, 3) uint8, whose texels lie
    ``radius_mm`` (h, w) from the burn's centre on the retina.

    Raises:
        ModelError: shapes that do not match, or a share outside [0, 1].
    """
    bg = np.asarray(background)
    rad = np.asarray(radius_mm, float)
    if bg.ndim != 3 or bg.shape[2] != 3 or rad.shape != bg.shape[:2] or bg.dtype != np.uint8:
        raise ModelError(f"burn patch: background {bg.shape} {bg.dtype} and radii {rad.shape} do not match")
    if not 0.0 <= share <= 1.0:
        raise ModelError(f"burn patch: share = {share!r}: must be in [0, 1]")
    a = share * np.interp(rad * 1e3, b.radii_um, b.alpha, right=0.0)
    rgb = bg.astype(np.float32) * (1.0 - a[..., None]) + WHITE_RGB.astype(np.float32) * a[..., None]
    out = np.empty(bg.shape[:2] + (4,), np.uint8)
    out[..., :3] = np.clip(np.rint(rgb), 0, 255)
    out[..., 3] = np.clip(np.rint(255.0 * a), 0, 255)
    return BurnPatch(tuple(int(v) for v in region), out)


def whiteness(radius_mm: np.ndarray, b: Burn) -> np.ndarray:
    """The final whiteness (0..1, float32) of ``b`` at texels ``radius_mm`` (h, w) from its centre."""
    return np.interp(np.asarray(radius_mm, float) * 1e3, b.radii_um, b.alpha, right=0.0).astype(np.float32)


def advance_whitening(current: np.ndarray, radius_mm: np.ndarray, b: Burn, share_from: float,
                      share_to: float) -> np.ndarray:
    """Texels ``current`` (h, w, 3) uint8 (which hold the burn at ``share_from`` of its whiteness, and whatever
    burns overlap it) moved on to ``share_to``: ``C' = W + (C - W) (1 - a') / (1 - a)``. Every burn blends towards
    the same white, so overlapping burns whiten in any order to the same texels."""
    return advance_whiteness(current, whiteness(radius_mm, b), share_from, share_to)


def advance_whiteness(current: np.ndarray, alpha: np.ndarray, share_from: float, share_to: float) -> np.ndarray:
    """:func:`advance_whitening` with the burn's final whiteness ``alpha`` (h, w) at its texels given
    (:func:`whiteness`, computed once a burn)."""
    k = 1.0 - share_to * alpha
    k /= np.maximum(1.0 - share_from * alpha, 1e-6)
    c = current.astype(np.float32)
    c -= _WHITE32
    c *= k[..., None]
    c += _WHITE32
    np.rint(c, out=c)
    # Between the texel and white (0 <= k <= 1): already within 0..255; clipped all the same, in place.
    np.minimum(np.maximum(c, 0.0, out=c), 255.0, out=c)
    return c.astype(np.uint8)


def pattern_offsets_mm(rows: int, cols: int, spacing_widths: float, spot_um: float) -> np.ndarray:
    """The spots of a rows x cols pattern (PASCAL-style arrays, 2x2 .. 5x5): (N, 2) offsets in mm from the aimed
    point, in firing order (row by row), centre to centre ``spot (1 + spacing)`` apart, the grid centred.

    Raises:
        ModelError: rows or cols outside 1..5, a negative spacing.
    """
    for name, v in (("rows", rows), ("cols", cols)):
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 5:
            raise ModelError(f"laser pattern: {name} = {v!r}: must be an integer in [1, 5]")
    if not (math.isfinite(spacing_widths) and spacing_widths >= 0):
        raise ModelError(f"laser pattern: spacing = {spacing_widths!r}: must be >= 0 spot widths")
    pitch = spot_um * 1e-3 * (1.0 + spacing_widths)
    iy, ix = np.mgrid[0:rows, 0:cols]
    return np.stack([(ix.ravel() - (cols - 1) / 2) * pitch, (iy.ravel() - (rows - 1) / 2) * pitch], axis=1)
