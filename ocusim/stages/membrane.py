"""The membrane stage: the instruments' poses (eye frame) drive the epiretinal membrane at the physics rate.

The solver's substeps happen inside. Tracking runs at the camera rate, so between exposures the last poses hold. The
membrane is simulated in the eye frame; its surface is offered as a typed view in the eye frame, pulled at the
consumer's rate (the view at 30 Hz copies from the device; nothing is copied at 1 kHz). Each tick the stage turns the
tissue's changes into events: a grasp and its release, a tear with its size, a tip's contact with the retina (start,
end, peak force).
"""

from __future__ import annotations

from mechanical.rig import TROCARS, Rig
from ocusim.loop import Tick
from ocusim.stages.instruments import TissueDrive
from ocusim.state import SimState

__all__ = ["MembraneStage"]


class MembraneStage:
    """Steps the membrane each physics tick; publishes ``sim.tissues["membrane"]`` (a ``biomech.Membrane``: its
    ``view()`` is a ``biomech.MembraneView``, eye frame) and appends its events.

    Args:
        rig: the rig (eye sphere, instruments).
        table: the ``[membrane]`` table (tissue and solver settings, ``biomech.membrane_settings``); source: the file it
            came from, for messages.
        device: Warp device, ``cpu`` or ``cuda[:i]``.

    Raises:
        biomech.BiomechError: a wrong key or value of the table (named), a device that does not exist.
    """

    name = "membrane"

    def __init__(self, rig: Rig, table: dict, source: str = "config", device: str = "cpu"):
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING  # Warp's start-up banner would land on stdout, which carries --json
        from biomech import World, make_membrane, membrane_settings

        params, solver = membrane_settings(table, source)
        _check_device(device)
        self.rig = rig
        self._drive = TissueDrive(rig, "membrane")
        self.world = World(device)
        self.membrane = make_membrane(rig.eye_radius_mm, params, solver, device)
        self.world.add(self.membrane)
        self._grasp_t: float | None = None
        self._contact: dict[str, tuple[float, float]] = {}
        self._torn, self._torn_length = 0, 0.0
        self._status = None

    def open(self, sim: SimState) -> None:
        sim.tissues["membrane"] = self.membrane

    def run(self, tick: Tick, sim: SimState) -> None:
        """Advance the membrane by ``tick.dt`` with the instruments of ``sim.instruments``; append events.

        Raises:
            StageError: an instrument the tissue refuses (non-finite, impossible); the message names the tick.
        """
        self._drive.step(self.world, tick, sim)
        self._events(tick.t, sim)

    def _events(self, t: float, sim: SimState) -> None:
        st = self._status = self.membrane.status()
        ev = sim.events
        if st.grasped_nodes and self._grasp_t is None:
            self._grasp_t = t
            ev.add(t, "grasp", trocar="tool", nodes=st.grasped_nodes)
        elif not st.grasped_nodes and self._grasp_t is not None:
            ev.add(t, "release", trocar="tool", held_s=t - self._grasp_t)
            self._grasp_t = None
        if st.torn_springs > self._torn:
            ev.add(t, "tear", springs=st.torn_springs - self._torn, length_mm=st.torn_length_mm - self._torn_length,
                   total_springs=st.torn_springs)
        self._torn, self._torn_length = st.torn_springs, st.torn_length_mm
        for trocar in TROCARS:
            force_n = 1e-3 * float(st.contact_force_mn.get(trocar, 0.0))
            current = self._contact.get(trocar)
            if force_n > 0 and current is None:
                self._contact[trocar] = (t, force_n)
                ev.add(t, "retina_contact_start", trocar=trocar, force_n=force_n)
            elif force_n > 0:
                self._contact[trocar] = (current[0], max(current[1], force_n))
            elif current is not None:
                del self._contact[trocar]
                ev.add(t, "retina_contact_end", trocar=trocar, peak_force_n=current[1], duration_s=t - current[0])

    def summary(self) -> dict:
        """The membrane's state for the run's report: nodes, intact triangles, share peeled off, nodes held, springs
        torn, the tool tip's force on the retina (N)."""
        view = self.membrane.view()
        st = self._status or self.membrane.status()
        return {"nodes": int(len(view.vertices_mm)), "triangles": int(len(view.triangles)),
                "detached_share": float((view.detached > 0.5).mean()), "grasped_nodes": int(st.grasped_nodes),
                "torn_springs": int(st.torn_springs),
                "contact_force_n": 1e-3 * float(st.contact_force_mn.get("tool", 0.0))}

    def close(self) -> None:
        pass


def _check_device(device: str) -> None:
    """Refuse a Warp device that this machine does not have, naming it."""
    import warp as wp

    from ocusim.errors import ConfigError

    if device.startswith("cuda") and not wp.is_cuda_available():
        raise ConfigError(f"device {device!r}: no CUDA device on this machine")
