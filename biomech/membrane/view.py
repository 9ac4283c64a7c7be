"""What the membrane hands out: a :class:`MembraneView` of its surface, pulled at the consumer's rate (the renderer's,
30-60 Hz), and a cheap :class:`MembraneStatus` each tick, from which the loop derives its events (grasp, release,
tear, retina contact) without copying a vertex.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["MembraneStatus", "MembraneView"]


@dataclass(frozen=True)
class MembraneView:
    """The membrane's surface at one instant, eye frame. The arrays are read-only copies (the triangles are shared
    between views of the same ``topology``).

    Attributes:
        vertices_mm: (N, 3) float32 node positions, mm, ``eye`` frame (origin at the eye's centre).
        triangles: (M, 3) int32 node indices of the intact triangles only, counter-clockwise seen from the vitreous;
            a tear is a hole (its triangles are gone). N never changes, M only falls.
        detached: (N,) float32, 1 for nodes whose adhesion to the retina has let go (or never held), 0 for nodes
            still held (values in 0..1, for shading).
        topology: an int that changes whenever the triangle set changes (and only after a tear), so that a consumer
            re-uploads ``triangles`` only then.
    """

    vertices_mm: np.ndarray
    triangles: np.ndarray
    detached: np.ndarray
    topology: int


@dataclass(frozen=True)
class MembraneStatus:
    """What the loop needs each tick, from a few scalars on the device.

    Attributes:
        grasped_nodes: nodes the forceps hold (0: nothing held).
        torn_springs: structural springs broken by strain so far (monotonic; a rise is a tear).
        torn_length_mm: the sum of their rest lengths, mm (a tear's size: how much membrane edge has parted).
        contact_force_mn: trocar -> the retina's push on that instrument's tip, mN (0 when not touching), for every
            trocar with an instrument in the eye; empty when the membrane was built without the eye's radius.
        grasp_force_mn: (3,) float64, the force the forceps exert on what they hold, mN, ``eye`` frame (zeros when
            nothing is held).
    """

    grasped_nodes: int
    torn_springs: int
    torn_length_mm: float
    contact_force_mn: Mapping[str, float]
    grasp_force_mn: np.ndarray
