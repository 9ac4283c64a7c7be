"""The endolaser probe of the vitrectomy mode: a laser fibre in the tool trocar, its console's ranges, the
``[endolaser]`` settings, and where its beam meets the eye wall.

The probe is an instrument of kind ``endolaser`` in the rig (``mechanical.rig.INSTRUMENT_KINDS``): a straight shaft
pivoting in the tool trocar like the forceps and the vitrector, whose tip is the fibre's face. Its beam leaves the tip
along the shaft's axis (trocar towards tip), goes straight through the saline-filled vitreous cavity and meets the
eye's sphere from inside (:func:`aim`, analytic: the forward root of ``|tip + s axis - centre| = radius``). The spot
there is the fibre's core spread by its divergence (``biomech.laser.endolaser_beam``), so it grows linearly with the
tip-to-retina distance: a nearer tip makes a smaller, brighter spot.

The optics (:class:`ProbeOptics`): a 200 um core of numerical aperture 0.22, the standard step-index silica fibre of
laser delivery (e.g. Thorlabs' 0.22 NA multimode fibres, such as the FG200LEA: 200 um core, NA 0.22 per the
maker's catalogue); in saline (n = 1.336) that is a half-angle of ``asin(0.22 / 1.336)`` = 9.5 degrees. A given
probe's own divergence may differ (some are "focused"); it is a setting of :class:`ProbeOptics`.

The console (:data:`POWER_RANGE_MW`, :data:`DURATION_RANGE_MS`): the 532 nm photocoagulators that take an
endoprobe are the slit lamp's (``mechanical.slitlamp``: 50-2000 mW, 10-3000 ms); power and duration are the
run's ``laser_power_mw`` and ``laser_duration_ms`` controls, fired by ``laser_fire`` (the pedal).

Frames: the EYE frame (mm), as the instruments' poses of ``ocusim.state.InstrumentPoses``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mechanical.errors import MechanicalError
from mechanical.settings import setting

__all__ = ["DURATION_RANGE_MS", "POWER_RANGE_MW", "SALINE_N", "Aim", "EndolaserError", "EndolaserSettings",
           "ProbeOptics", "aim", "check_laser"]

POWER_RANGE_MW = (50.0, 2000.0)
DURATION_RANGE_MS = (10.0, 3000.0)
SALINE_N = 1.336  # the vitreous cavity's fluid (and the vitreous itself), at 532 nm


class EndolaserError(MechanicalError, ValueError):
    """An endolaser setting out of its range, or a pose the probe cannot fire from (named)."""


@dataclass(frozen=True)
class ProbeOptics:
    """The probe's fibre: ``fibre_um`` its core's diameter, ``numerical_aperture`` in air (see the module
    docstring for the source of the defaults)."""

    fibre_um: float = 200.0
    numerical_aperture: float = 0.22

    @property
    def half_angle_rad(self) -> float:
        """The beam's divergence half-angle in saline, rad: ``asin(NA / 1.336)``."""
        return math.asin(self.numerical_aperture / SALINE_N)

    def spot_um(self, distance_mm: float) -> float:
        """The beam's geometric diameter at ``distance_mm`` from the tip, um: the core plus twice the distance times
        the half-angle's tangent."""
        return self.fibre_um + 2.0 * distance_mm * 1e3 * math.tan(self.half_angle_rad)


@dataclass(frozen=True)
class EndolaserSettings:
    """The ``[endolaser]`` table: whether the vitrectomy mode has an endolaser stage, and how it fires.

    Attributes:
        enabled: add the endolaser stage (off: runs are as they were without it).
        max_distance_mm: the farthest tip-to-retina distance at which the probe burns; beyond it a shot is an event
            (``too_far``) and burns nothing. 8 mm by default (this project's choice: the spot is then 2.9 mm
            across, 14 times the fibre's core; surgeons hold the tip a few mm from the retina).
        fibre_um, numerical_aperture: the probe's optics (:class:`ProbeOptics`).
        exercise: a laser exercise file (``ocusim.laser_exercise``: its fovea, disc, vessels and targets) whose
            zones name each burn's zone and whose barrage targets are breaks to treat; empty for none.
    """

    enabled: bool = False
    max_distance_mm: float = setting(8.0, lo=0.0, lo_open=True, hi=24.0, unit="mm")
    fibre_um: float = setting(200.0, lo=25.0, hi=1000.0, unit="um")
    numerical_aperture: float = setting(0.22, lo=0.0, lo_open=True, hi=0.5)
    exercise: str = ""

    @property
    def optics(self) -> ProbeOptics:
        """The probe's fibre."""
        return ProbeOptics(self.fibre_um, self.numerical_aperture)


def check_laser(power_mw: float, duration_ms: float, where: str = "endolaser:") -> None:
    """Refuse a power or duration out of the console's ranges (:data:`POWER_RANGE_MW`, :data:`DURATION_RANGE_MS`);
    ``where`` starts the message (``where laser_power_mw = ...``).

    Raises:
        EndolaserError: naming the setting (``laser_power_mw``, ``laser_duration_ms``), its value and range.
    """
    for name, value, (lo, hi), unit in (("laser_power_mw", power_mw, POWER_RANGE_MW, "mW"),
                                        ("laser_duration_ms", duration_ms, DURATION_RANGE_MS, "ms")):
        if not (isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
                and lo <= value <= hi):
            raise EndolaserError(f"{where} {name} = {value!r}: the endolaser fires {lo:g}-{hi:g} {unit}")


@dataclass(frozen=True)
class Aim:
    """Where the probe's beam meets the eye wall, eye frame.

    Attributes:
        point_mm: (3,) the point on the sphere, mm. distance_mm: from the tip to it along the beam, mm.
        polar_deg: its angle from the posterior pole (-z), degrees (the retina ends at the ora serrata).
    """

    point_mm: np.ndarray
    distance_mm: float
    polar_deg: float


def aim(tip_mm: np.ndarray, axis: np.ndarray, center_mm: np.ndarray, radius_mm: float) -> Aim:
    """The beam from ``tip_mm`` (3,) along ``axis`` (3,) to the sphere (``center_mm``, ``radius_mm``) it starts
    inside, eye frame, mm (the forward root of the ray-sphere quadratic).

    Raises:
        EndolaserError: a tip or axis that is not finite, a zero axis, or a tip not inside the sphere.
    """
    tip = np.asarray(tip_mm, float).reshape(3)
    ax = np.asarray(axis, float).reshape(3)
    c = np.asarray(center_mm, float).reshape(3)
    n = float(np.linalg.norm(ax))
    if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(ax)) and n > 1e-12):
        raise EndolaserError(f"endolaser: tip {tip.tolist()} and axis {ax.tolist()} must be finite, the axis "
                             f"non-zero")
    d = ax / n
    o = tip - c
    oo = float(o @ o)
    if not oo < radius_mm**2:
        raise EndolaserError(f"endolaser: tip {np.round(tip, 3).tolist()} mm is {math.sqrt(oo):.3f} mm from the eye "
                             f"centre, not inside the eye (radius {radius_mm:g} mm)")
    b = float(o @ d)
    s = -b + math.sqrt(b * b - (oo - radius_mm**2))
    p = tip + s * d
    q = (p - c) / radius_mm
    return Aim(p, float(s), math.degrees(math.acos(max(-1.0, min(1.0, -float(q[2]))))))
