"""The vitreous stage: the gel in the same world as the membrane, driven by the shared instruments and the
vitrector's console (gauge, cut rate, vacuum, duty cycle from the controls), turned into events each gel tick: cuts,
cuts into gel held to the retina, traction when the gel goes taut, retinal breaks.

With the membrane stage in the run, the gel is added to its world (stepped with it, after it; the membrane's nodes
under cortical gel are carried by it), and this stage, placed after the membrane's, reads what the tick did and sets
the console for the next one. Without it, this stage steps a world of its own.
"""

from __future__ import annotations

from mechanical.rig import Rig
from ocusim.loop import Tick
from ocusim.stages.instruments import TissueDrive
from ocusim.state import SimState

__all__ = ["TRACTION_EVENT_SHARE", "VitreousStage"]

TRACTION_EVENT_SHARE = 0.1  # a traction event: the peak pull on one attachment past this share of the break threshold


class VitreousStage:
    """Steps (or reads) the vitreous each physics tick; publishes ``sim.tissues["vitreous"]`` (a
    ``biomech.Vitreous``: its ``view()`` is a ``biomech.VitreousView``, eye frame) and appends its events.

    Args:
        rig: the rig (eye sphere, instruments). table: the ``[vitreous]`` table; source: the file it came from.
        device: Warp device. membrane: the run's ``MembraneStage`` (None: the gel steps in a world of its own).

    Raises:
        biomech.BiomechError: a wrong key or value of the table (named).
    """

    name = "vitreous"

    def __init__(self, rig: Rig, table: dict, source: str = "config", device: str = "cpu", membrane=None):
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING
        from biomech import VitrectorSettings, World, make_vitreous, vitreous_settings

        params = vitreous_settings(table, source)
        self.rig = rig
        self._Settings = VitrectorSettings
        self._drive = TissueDrive(rig, "vitreous")
        self.vitreous = make_vitreous(rig.eye_radius_mm, params, device)
        self._own = membrane is None
        self.world = World(device) if self._own else membrane.world
        self.world.add(self.vitreous)
        if not self._own:
            self.vitreous.couple(membrane.membrane)
        self._ticks = 0
        self._pulled: str | None = None  # the region a traction event was last given for while the gel stays taut
        self._breaks = 0

    def open(self, sim: SimState) -> None:
        sim.tissues["vitreous"] = self.vitreous
        self._console(sim)

    def _console(self, sim: SimState) -> None:
        v = sim.controls.values
        self.vitreous.set_vitrector(self._Settings(int(v.vitrector_gauge), float(v.cut_rate_cpm),
                                                   float(v.vacuum_mmhg), str(v.duty_cycle)))

    def run(self, tick: Tick, sim: SimState) -> None:
        """Step the gel (when it has a world of its own), turn the last gel tick into events, set the console.

        Raises:
            StageError: an instrument the tissue refuses; the message names the tick.
        """
        if self._own:
            self._drive.step(self.world, tick, sim)
        self._events(tick.t, sim)
        self._console(sim)

    def _events(self, t: float, sim: SimState) -> None:
        st = self.vitreous.status()
        if st.ticks == self._ticks:
            return
        self._ticks = st.ticks
        ev = sim.events
        if st.cut_elements:
            ev.add(t, "cut", elements=st.cut_elements,
                   volume_mm3=st.cut_elements * self.vitreous.model.element_volume_mm3,
                   total_volume_mm3=st.removed_volume_mm3)
        for region, n in st.cut_attached.items():
            ev.add(t, "cut_attached_gel", region=region, elements=n)
        # traction: once the taut gel pulls an attachment past a tenth of what tears the retina, and again where the
        # pull moves to another region while it stays taut (a pull too weak to matter is no event)
        region = max(st.traction_peak_mn, key=lambda r: st.traction_peak_mn[r]) if st.traction_peak_mn else None
        pulled = st.taut and region is not None and \
            st.traction_peak_mn[region] >= TRACTION_EVENT_SHARE * self.vitreous.params.break_traction_mn
        if pulled and region != self._pulled:
            ev.add(t, "traction", region=region, force_mn=float(st.traction_peak_mn[region]))
        self._pulled = region if pulled else None
        for b in st.breaks:
            self._breaks += 1
            ev.add(t, "retinal_break", region=b.region, position_mm=list(b.position_mm), size_mm=b.size_mm,
                   traction_mn=b.traction_mn)

    def summary(self) -> dict:
        """The gel for the run's report: elements left, stained elements left (carrying triamcinolone), volume
        removed (mm³), retinal breaks, membrane nodes it carries."""
        st = self.vitreous.status()
        return {"elements": int(st.elements), "stained_elements": int(self.vitreous.view().stained.sum()),
                "removed_volume_mm3": float(st.removed_volume_mm3), "retinal_breaks": self._breaks,
                "coupled_nodes": int(st.coupled_nodes)}

    def close(self) -> None:
        pass
