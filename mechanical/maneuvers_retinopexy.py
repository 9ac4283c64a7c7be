"""The retinopexy maneuver: the endolaser probe, in the tool trocar, surrounds a retinal break with a ring of burns.

The break is the case's (``mechanical/data/retinopexy.toml``, a laser exercise file of ``ocusim.laser_exercise``: a
barrage target whose centre is the break, of diameter ``2 (ring_radius_mm - band_mm)``; the ``[endolaser]`` stage
paints it and names each burn's distance to it). The probe enters to :data:`ENTRY_DEPTH_MM` inside its trocar, comes
to the first burn's place by 0.8 s, then for each burn of the ring holds its tip :data:`TIP_DISTANCE_MM` from the
retina on the line from the trocar to the burn's point (the shaft pivots in the trocar, so the beam leaves along that
line), presses the pedal and moves on; the light pipe stays still on the other side. The console is set to
:data:`POWER_MW` and :data:`DURATION_MS` (light to moderate burns some 0.4 mm wide at that distance in an average
fundus), and the burns are spaced about three quarters of a burn width apart, the half to one width of the
retinopexy and barrage rules.

Like ``core_vitrectomy``, the maneuver's classes come from ``mechanical.maneuvers`` (``BUILTIN["retinopexy"]``);
what it needs besides its poses rides on the maneuver: :data:`ENDOLASER` (the ``[endolaser]`` keys, under the
configuration's own) and ``endolaser_controls`` (the pedal and console over time, which the endolaser stage sets as
the maneuver's controls).
"""

from __future__ import annotations

import math
from pathlib import Path
from types import MappingProxyType

import numpy as np

__all__ = ["BREAK_AZIMUTH_DEG", "BREAK_POLAR_DEG", "CASE_PATH", "DURATION_MS", "ENDOLASER", "POWER_MW",
           "RING_RADIUS_MM", "TIP_DISTANCE_MM", "retinopexy"]

CASE_PATH = Path(__file__).parent / "data" / "retinopexy.toml"
BREAK_POLAR_DEG = 14.0  # the case's break (CASE_PATH's barrage target): degrees from the posterior pole
BREAK_AZIMUTH_DEG = 70.0  # its azimuth, degrees (the tool trocar is at 30)
RING_RADIUS_MM = 1.0  # the ring of burns about the break's centre, along the retina, mm
BURNS = 8
TIP_DISTANCE_MM = 1.5  # the probe's tip from the retina when it fires, mm
POWER_MW = 350.0
DURATION_MS = 150.0
ENTRY_DEPTH_MM = 5.0
FIRST_S = 0.8  # at the first burn's place
STEP_S = 0.45  # from one burn to the next (a move, the pedal, the exposure)
PRESS_S = 0.12  # after arriving, the pedal goes down
HOLD_S = 0.35  # the tip stays put this long after arriving
ENDOLASER = MappingProxyType({"enabled": True, "exercise": str(CASE_PATH)})


def _sphere(R: float, polar_deg: float, azimuth_deg: float) -> np.ndarray:
    t, p = math.radians(polar_deg), math.radians(azimuth_deg)
    return R * np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), -math.cos(t)])


def _ring(R: float, centre: np.ndarray, radius_mm: float, n: int) -> list[np.ndarray]:
    """``n`` retina points ``radius_mm`` along the sphere from ``centre`` (3,), evenly around it."""
    q = centre / np.linalg.norm(centre)
    a = np.cross(q, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(q, a)
    ang = radius_mm / R
    return [R * (math.cos(ang) * q + math.sin(ang) * (math.cos(f) * a + math.sin(f) * b))
            for f in np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)]


def retinopexy(radius_mm: float, seed: int = 0, *, maneuver, keyframe, tremor, polar_deg: float = BREAK_POLAR_DEG,
               azimuth_deg: float = BREAK_AZIMUTH_DEG, ring_radius_mm: float = RING_RADIUS_MM, burns: int = BURNS,
               tip_distance_mm: float = TIP_DISTANCE_MM):
    """The retinopexy (see the module's text) around a break at ``polar_deg``, ``azimuth_deg`` in an eye of
    ``radius_mm``: ``burns`` burns on a ring of ``ring_radius_mm`` about it, fired from ``tip_distance_mm``.

    Args:
        radius_mm: the eye's radius, mm (the trocars are placed on it as in the built-in rig).
        seed: the tremor's seed.
        maneuver, keyframe, tremor: ``mechanical.maneuvers``' ``Maneuver``, ``Keyframe`` and ``Tremor``.

    Returns:
        A ``Maneuver`` (tool ``endolaser``) with ``endolaser`` (:data:`ENDOLASER`), ``endolaser_controls``
        ([(t s, {control: value})]: the console's settings at 0 s, the pedal down and up for each burn) and
        ``burn_points_mm`` (the ring's points, eye frame, mm).
    """
    R = float(radius_mm)
    polar, azimuth = math.radians(49.0), math.radians(30.0)  # the built-in rig's tool trocar (mechanical/data)
    trocar = R * np.array([math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth),
                           math.cos(polar)])
    light = _sphere(R - 5.0, 22.0, 150.0)
    zero = np.zeros(3)
    points = _ring(R, _sphere(R, polar_deg, azimuth_deg), ring_radius_mm, burns)

    def tip_for(p: np.ndarray) -> np.ndarray:
        u = (p - trocar) / np.linalg.norm(p - trocar)
        return p - tip_distance_mm * u

    kfs = [keyframe(0.0, zero.copy(), light.copy(), trocar * (1.0 - ENTRY_DEPTH_MM / R), 0.0)]
    # The drawn probe is the forceps' model until the renderer has its own: its jaws shut (jaw 0).
    controls = [(0.0, {"laser_power_mw": POWER_MW, "laser_duration_ms": DURATION_MS, "laser_fire": False,
                       "jaw": 0.0})]
    for k, p in enumerate(points):
        t = FIRST_S + k * STEP_S
        tip = tip_for(p)
        kfs.append(keyframe(round(t, 6), zero.copy(), light.copy(), tip, 0.0))
        kfs.append(keyframe(round(t + HOLD_S, 6), zero.copy(), light.copy(), tip.copy(), 0.0))
        controls.append((round(t + PRESS_S, 6), {"laser_fire": True}))
        controls.append((round(t + PRESS_S + DURATION_MS * 1e-3 + 0.02, 6), {"laser_fire": False}))
    end = FIRST_S + burns * STEP_S + 0.6  # the last burn whitens
    kfs.append(keyframe(round(end, 6), zero.copy(), light.copy(), kfs[-1].tool_tip_mm.copy(), 0.0))
    out = maneuver("retinopexy", "endolaser", kfs, tremor(), seed)
    out.endolaser = ENDOLASER
    out.endolaser_controls = controls
    out.burn_points_mm = points
    return out
