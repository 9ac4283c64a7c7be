"""Tearing and the topology it leaves: springs that break above their strain, and the triangles that go with them.

A structural spring stretched past its tear strain breaks. A triangle is intact while its three edges are, so a
broken edge removes the (one or two) triangles on either side, and the renderer, which draws intact triangles only,
shows the tear as a gap a triangle wide. An edge left with no intact triangle, and a bending spring that lost either
of the two triangles it spans, break too: what no triangle holds carries nothing. This is element deletion rather
than node splitting; it keeps the node arrays (and the renderer's buffers) fixed in size.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from biomech.membrane import kernels as K
from biomech.membrane.model import Model, State
from biomech.membrane.solver import record

__all__ = ["Tearing"]


class Tearing:
    """Applies tearing to a state in place, and keeps which triangles are intact.

    Attributes:
        tri_intact: (M,) int on the device, 1 for triangles still whole (after the last :meth:`apply`).
        torn: (1,) int on the device, springs broken by strain so far.
        torn_rest: (1,) float on the device, the sum of their rest lengths, mm (a tear's size).
    """

    def __init__(self, model: Model):
        self.model = model
        self.tri_intact = wp.ones(model.tri_count, dtype=int, device=model.device)
        self.torn = wp.zeros(1, dtype=int, device=model.device)
        self.torn_rest = wp.zeros(1, dtype=float, device=model.device)
        self._seen = wp.zeros(1, dtype=int, device=model.device)  # tears the topology has been updated for
        self._cmds: dict[int, list] = {}

    def apply(self, state: State) -> None:
        """Break the springs of ``state`` stretched past their tear strain, then update triangles and orphans.

        The topology kernels return at once unless something tore since they last ran (tested on the device), so a
        step replayed from a graph pays for them only when a spring breaks.
        """
        cmds = self._cmds.get(id(state))
        if cmds is None:
            m, d = self.model, self.model.device
            cmds = self._cmds[id(state)] = [
                record(K.tear_by_strain, m.spring_count,
                       [state.particle_q, m.spring_indices, m.spring_rest, m.spring_tear_strain, m.spring_kind],
                       [state.spring_intact, self.torn, self.torn_rest], d),
            ]
            if m.tri_count:
                cmds += [
                    record(K.triangles_intact, m.tri_count, [m.tri_edges, state.spring_intact, self.torn, self._seen],
                           [self.tri_intact], d),
                    record(K.springs_orphaned, m.spring_count,
                           [m.spring_tris, m.spring_kind, self.tri_intact, self.torn, self._seen],
                           [state.spring_intact], d),
                    wp.launch(K.topology_seen, 1, inputs=[self.torn], outputs=[self._seen], device=d,
                              record_cmd=True),
                ]
        for cmd in cmds:
            cmd.launch()

    def torn_count(self) -> int:
        """Springs broken by strain so far (reads the device)."""
        return int(self.torn.numpy()[0])

    def intact_triangles(self) -> np.ndarray:
        """(M', 3) int32 node indices of the triangles still whole."""
        keep = self.tri_intact.numpy().astype(bool)
        return self.model.tri_indices_np[keep].astype(np.int32)
