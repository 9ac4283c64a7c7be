"""Old path, kept for ``ocusim`` (``membrane_stage``, ``bench_membrane``) until it uses :class:`biomech.World` and
:class:`biomech.membrane.Membrane`: re-exports and :class:`MembraneSim`, the old one-membrane interface as a thin
adapter over them (to be removed).
"""

from __future__ import annotations

import numpy as np

from biomech.instruments import INSTRUMENT_KINDS, Instrument
from biomech.membrane.membrane import Membrane, energy
from biomech.membrane.model import Model
from biomech.membrane.settings import MembraneSolverParams
from biomech.world import World

__all__ = ["INSTRUMENT_KINDS", "Instrument", "MembraneSim", "SimParams", "energy"]

SimParams = MembraneSolverParams


class MembraneSim:
    """A world holding one membrane, stepped with ``(tool, light)`` as before (see :class:`Membrane`)."""

    def __init__(self, model: Model, params: MembraneSolverParams | None = None, eye_radius_mm: float = 0.0):
        params = MembraneSolverParams() if params is None else params
        self.world = World(model.device, use_graph=params.use_graph)
        self.membrane = self.world.add(Membrane(model, params, eye_radius_mm))
        self.model, self.params, self.solver, self.tearing = model, params, self.membrane.solver, self.membrane.tearing

    def step(self, dt: float, tool: Instrument | None = None, light: Instrument | None = None) -> None:
        self.world.step(dt, {"tool": tool, "light": light})

    @property
    def state(self):
        return self.membrane.state

    @property
    def control(self):
        return self.membrane.control

    @property
    def grasped_count(self) -> int:
        return self.membrane.grasped_count

    @property
    def grasp_force_mn(self) -> np.ndarray:
        return self.membrane.status().grasp_force_mn

    @property
    def contact_force_mn(self) -> dict[str, float]:
        return dict(self.membrane.status().contact_force_mn)

    def grasp_nodes(self, indices: np.ndarray, tip_mm: np.ndarray) -> None:
        self.membrane.grasp_nodes(indices, tip_mm)

    def release(self) -> None:
        self.membrane.release()

    def vertices(self) -> np.ndarray:
        return self.membrane.view().vertices_mm.copy()

    def triangles(self) -> np.ndarray:
        return self.membrane.tearing.intact_triangles()

    def detached(self) -> np.ndarray:
        return (1 - self.membrane.state.adhesion_intact.numpy()).astype(np.float32)

    def energy(self) -> float:
        return self.membrane.energy()
