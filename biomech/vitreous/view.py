"""What the vitreous hands out: a :class:`VitreousView` of the gel (pulled at the consumer's rate: it copies the
elements from the device) and a cheap :class:`VitreousStatus` each tick, from which the loop makes its events (cuts,
cut attached gel, traction, retinal breaks) without copying the lattice.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RetinalBreak", "VitreousStatus", "VitreousView"]


@dataclass(frozen=True)
class VitreousView:
    """The gel at one instant, eye frame: plain arrays for the renderer (``render.vitreous.GelView`` reads
    ``positions_mm``, ``rest_mm`` and ``spacing_mm``), one row per element still there; what is cut is gone.

    Attributes:
        positions_mm: (K, 3) float32, the elements that are still there, mm.
        rest_mm: (K, 3) float32, where each of them rests, mm (its place in the lattice: what identifies it).
        index: (K,) int32, each one's index in the lattice (the same element keeps it for the whole run; an index
            missing from a later view is an element cut since).
        stained: (K,) bool, carries triamcinolone crystals (the white specks that make the clear gel visible); all
            False with staining off (``[vitreous] stain`` 0), the share ``stain`` of the cavity's elements otherwise,
            seeded, and an element keeps its flag until it is cut.
        fluidity: (K,) float32, 0 formed gel .. 1 liquefied.
        cortex: (K,) bool, cortical gel.
        spacing_mm: the lattice's spacing, mm (an element stands for a cube of this side).
        port_mm: (3,) float32, the vitrector's port, mm; NaN where no vitrector is in the eye.
        port_open: whether the port is open now (the cutter's blade back: the duty cycle's open share of each cycle;
            always with the cutter off; False with no vitrector).
    """

    positions_mm: np.ndarray
    rest_mm: np.ndarray
    index: np.ndarray
    stained: np.ndarray
    fluidity: np.ndarray
    cortex: np.ndarray
    spacing_mm: float
    port_mm: np.ndarray
    port_open: bool


@dataclass(frozen=True)
class RetinalBreak:
    """A retinal break made by traction: ``position_mm`` (3,) on the retina, eye frame; ``size_mm`` its diameter;
    ``traction_mn`` the pull that made it; ``region`` where (``base`` ...)."""

    position_mm: tuple[float, float, float]
    size_mm: float
    traction_mn: float
    region: str


@dataclass(frozen=True)
class VitreousStatus:
    """The gel after its last tick.

    Attributes:
        ticks: gel ticks so far. elements: elements still there. removed_elements, removed_volume_mm3: cut so far.
        cuts: cuts in the last tick; cut_elements: elements they removed; cut_attached: region -> attached elements
            among them (the cutter bit gel held to the retina).
        in_port: elements in the vitrector's port (drawn in, waiting for a cut).
        traction_mn: region -> the sum of the attachments' pulls, mN; traction_peak_mn: region -> the largest on one
            attachment element, mN.
        breaks: retinal breaks made in the last tick.
        taut: the last suction pull was refused, wholly or in part, by the attachments (the gel is taut).
        refused_pull_mn: the part of the suction's pull the gel refused in the last tick, mN (0 unless taut): the
            attachments of the regions that hold it bear it, shared as a point load spreads over the surface it
            pulls on (``Vitreous._traction``), beside the gel's own elastic pull.
        coupled_nodes: membrane nodes moving with the gel; freed_nodes: those freed by cutting so far.
        pierced: attachment elements an instrument shaft passed through in the last tick.
    """

    ticks: int = 0
    elements: int = 0
    removed_elements: int = 0
    removed_volume_mm3: float = 0.0
    cuts: int = 0
    cut_elements: int = 0
    cut_attached: Mapping[str, int] = field(default_factory=dict)
    in_port: int = 0
    traction_mn: Mapping[str, float] = field(default_factory=dict)
    traction_peak_mn: Mapping[str, float] = field(default_factory=dict)
    breaks: tuple[RetinalBreak, ...] = ()
    taut: bool = False
    refused_pull_mn: float = 0.0
    coupled_nodes: int = 0
    freed_nodes: int = 0
    pierced: int = 0
