"""Small vitreous lattices and instruments for the tests (the benchmark holds the large ones)."""

from __future__ import annotations

import numpy as np

EYE_R = 12.0


def vitrector(tip, axis=(0.0, 0.0, -1.0), suction=0.0, radius=0.0, length=1.0, port_offset=0.3):
    """A vitrector at ``tip`` (eye frame, mm) pointing along ``axis``; radius 0: no shaft to push gel (the tests of
    suction and cutting alone)."""
    from biomech import Instrument

    axis = np.asarray(axis, float)
    return Instrument("vitrector", np.asarray(tip, float), axis / np.linalg.norm(axis), radius_mm=radius,
                      length_mm=length, port_offset_mm=port_offset, suction=suction)


def eye_vitreous(lattice=20, **params):
    """The eye's vitreous (radius 12 mm) at ``lattice``³ elements, stepped at every call."""
    from biomech.vitreous import VitreousParams, make_vitreous

    return make_vitreous(EYE_R, VitreousParams(lattice=lattice, tick_hz=1000.0, **params))


def on_sphere(polar_deg: float, azimuth_deg: float, r: float) -> np.ndarray:
    """A point at ``r`` from the eye's centre, ``polar_deg`` from +z."""
    p, a = np.radians(polar_deg), np.radians(azimuth_deg)
    return r * np.array([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)])
