"""Instrument tips against the retina: the contact force the scoring reads to detect retinal damage.

The retina is the inside of the eye sphere. A tip is a ball of the shaft's radius; pressed ``delta`` mm into the
retina (its surface past the sphere), the retina pushes back with ``k delta`` (a linear, Hertz-free estimate: the
stiffness stands for the retina, choroid and sclera in series, and the scoring compares the force against thresholds
of a few mN, where published limits for safe retinal contact lie).
"""

from __future__ import annotations

import numpy as np

__all__ = ["tip_retina_force_mn"]


def tip_retina_force_mn(tip_mm: np.ndarray, tip_radius_mm: float, retina_radius_mm: float,
                        stiffness_mn_per_mm: float) -> float:
    """The retina's push on a tip, mN (0 when the tip does not touch it).

    Args:
        tip_mm: (3,) tip centre, eye frame (origin at the eye's centre), mm.
        tip_radius_mm: the tip ball's radius, mm.
        retina_radius_mm: the retina sphere's radius, mm.
        stiffness_mn_per_mm: the retina's contact stiffness, mN/mm.
    """
    depth = float(np.linalg.norm(np.asarray(tip_mm, dtype=float))) + tip_radius_mm - retina_radius_mm
    return stiffness_mn_per_mm * depth if depth > 0 else 0.0
