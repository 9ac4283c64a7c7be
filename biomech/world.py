"""The world: every tissue stepped together with the instruments they share, one tick at a time.

``world = World(device)``, ``world.add(tissue)``, then each tick ``world.step(dt, instruments)`` with the
instruments' poses (trocar -> :class:`~biomech.instruments.Instrument`, eye frame) at the end of the tick. The world
uploads the instruments once (:class:`~biomech.instruments.Instruments`), lets each tissue do its host work (a grasp
closing), then launches every tissue's kernels; from the second tick on, the launches of the whole tick are captured
once as a graph (a CUDA graph on a GPU, Warp's APIC graph on the CPU) and replayed, which removes Python's launch
overhead. A tissue is anything that follows :class:`Tissue`; its solver follows :class:`Solver`.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from typing import Any, Protocol, runtime_checkable

import warp as wp

from biomech.errors import StepError
from biomech.instruments import Instrument, Instruments

__all__ = ["Solver", "Tissue", "World"]


@runtime_checkable
class Solver(Protocol):
    """A tissue's integrator, bound to one model: reads ``state_in``, writes ``state_out`` (distinct objects; the
    caller swaps them each substep) under ``control``, over ``dt`` seconds."""

    def step(self, state_in: Any, state_out: Any, control: Any, dt: float) -> None: ...


@runtime_checkable
class Tissue(Protocol):
    """What the world needs of a tissue (``biomech.membrane.Membrane`` is one).

    Attributes:
        name: a short name, for messages. device: its Warp device. use_graph: whether its tick may be captured.
        jaw_clearance_mm: how far in front of a forceps' shaft its jaws hold this tissue, mm (the shaft's capsule
            starts behind the largest of these).
    """

    name: str

    @property
    def device(self) -> Any: ...

    @property
    def use_graph(self) -> bool: ...

    @property
    def jaw_clearance_mm(self) -> float: ...

    def bind(self, instruments: Instruments) -> None:
        """Read these shared instruments from now on."""

    def prepare(self, dt: float) -> None:
        """Host work of a tick, before any launch (the instruments are set): may launch kernels and read back."""

    def graph_key(self) -> Hashable:
        """What its captured launches depend on besides ``dt`` (which of its states is current, say)."""

    def launch(self, dt: float) -> Any:
        """Launch the tick's kernels (maybe inside a capture: no host reads); return what :meth:`finish` takes."""

    def finish(self, after: Any) -> None:
        """Take up what :meth:`launch` returned, after the launches ran or their graph was replayed."""


class World:
    """Every tissue, stepped with the shared instruments.

    Args:
        device: Warp device, ``cpu`` or ``cuda[:i]``; every tissue must be on it.
        use_graph: capture each tick as a graph (from the second tick on) when every tissue allows it.

    Attributes:
        instruments: the shared :class:`~biomech.instruments.Instruments` (device arrays, eye frame).
        tissues: the tissues, in the order they were added (and are stepped).
    """

    def __init__(self, device="cpu", use_graph: bool = True):
        self.device = wp.get_device(device)
        self.use_graph = bool(use_graph)
        self.instruments = Instruments(self.device)
        self.tissues: list = []
        self._graphs: dict = {}
        self._afters: dict = {}
        self._ticks = 0

    def add(self, tissue):
        """Add ``tissue`` (stepped after those already added); returns it.

        Raises:
            StepError: a tissue on another device, or one already added.
        """
        if tissue.device != self.device:
            raise StepError(f"{tissue.name}: on {tissue.device}, the world on {self.device}: must be one device")
        if any(t is tissue for t in self.tissues):
            raise StepError(f"{tissue.name}: already in the world")
        tissue.bind(self.instruments)
        self.tissues.append(tissue)
        self.instruments.jaw_clearance_mm = max(t.jaw_clearance_mm for t in self.tissues)
        self._graphs.clear()
        self._afters.clear()
        return tissue

    def step(self, dt: float, instruments: Mapping[str, Instrument | None]) -> None:
        """Advance every tissue ``dt`` seconds with the instruments where they are at the end of the step.

        Args:
            dt: the tick, s (> 0).
            instruments: trocar name (``mechanical.rig.TROCARS``) -> its instrument, eye frame; a trocar absent or
                None has no instrument in the eye.

        Raises:
            StepError: a non-positive or non-finite ``dt``, an unknown trocar, or a non-finite or impossible pose
                (the message starts with the trocar's name).
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise StepError(f"dt = {dt}: must be > 0 and finite")
        self.instruments.set(instruments)
        for t in self.tissues:
            t.prepare(dt)
        key = (float(dt), tuple(t.graph_key() for t in self.tissues))
        graph = self._graphs.get(key)
        if graph is None and self._ticks > 0 and self.use_graph and all(t.use_graph for t in self.tissues):
            with wp.ScopedCapture(device=self.device) as cap:
                afters = [t.launch(dt) for t in self.tissues]
            graph = self._graphs[key] = cap.graph
            self._afters[key] = afters
        if graph is not None:
            wp.capture_launch(graph)
            afters = self._afters[key]
        else:
            afters = [t.launch(dt) for t in self.tissues]
        for t, after in zip(self.tissues, afters, strict=True):
            t.finish(after)
        self._ticks += 1
