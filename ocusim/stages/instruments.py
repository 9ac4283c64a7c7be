"""The instruments in the eye frame, built once an exposure by one stage for every tissue and view.

Tracking gives the eye's rotation about its centre and each tip and axis in the rig frame; this stage brings them
into the eye frame (the tissues are attached to the eyeball) and names the instrument in each trocar (the rig's
mount, or the ``tool`` control). An instrument that the latest exposure did not track keeps its last good pose,
flagged ``held``; one never tracked is absent. A pose that is not finite stops the run with an error naming the
time. :class:`TissueDrive` steps a tissue's world with them, as the membrane's and the vitreous' stages do.
"""

from __future__ import annotations

import math

import numpy as np

from mechanical.rig import TROCARS, Rig
from mechanical.transforms import T_about
from ocusim.errors import StageError
from ocusim.loop import Tick
from ocusim.state import InstrumentPose, SimState

__all__ = ["InstrumentStage", "TissueDrive"]


class InstrumentStage:
    """Writes ``sim.instruments`` from ``sim.tracked`` (after tracking, at the camera rate)."""

    name = "instruments"

    def __init__(self, rig: Rig):
        self.rig = rig
        self._center = np.asarray(rig.eye_center_mm, float)

    def open(self, sim: SimState) -> None:
        pass

    def _instrument(self, trocar: str, sim: SimState) -> str:
        if trocar == "tool" and sim.controls.tool:
            return sim.controls.tool
        return self.rig.mount[trocar]

    def run(self, tick: Tick, sim: SimState) -> None:
        tracked = sim.tracked
        out = sim.instruments
        where = f"instruments at t = {tick.t:.3f} s"
        if tracked is not None and tracked.R_rig_eye is not None:
            T = T_about(np.asarray(tracked.R_rig_eye, float), self._center)
            if not np.isfinite(T).all():
                raise StageError(f"{where}: the eye's tracked pose is not finite")
            out.T_rig_eye, out.eye_tracked = T, True
        R_T, t = out.T_rig_eye[:3, :3].T, out.T_rig_eye[:3, 3]
        out.t = tick.t
        for trocar in TROCARS:
            pose = None if tracked is None else tracked.tools.get(trocar)
            name = self._instrument(trocar, sim)
            if pose is None:
                last = out.poses.get(trocar)
                if last is not None and (not last.held or last.instrument != name):
                    out.poses[trocar] = InstrumentPose(trocar, name, self.rig.instruments[name].kind, last.tip_mm,
                                                       last.axis, last.depth_mm, last.tracked_t, held=True)
                continue
            tip, axis_rig = np.asarray(pose.tip_mm, float), np.asarray(pose.axis, float)
            if not (np.isfinite(tip).all() and np.isfinite(axis_rig).all()):
                raise StageError(f"{where}: the {trocar} instrument's tracked pose is not finite (tip "
                                 f"{tip.tolist()}, axis {axis_rig.tolist()})")
            axis = R_T @ axis_rig
            norm = math.sqrt(axis.dot(axis))  # np.linalg.norm's arithmetic, without its dispatch
            if not norm > 1e-9:
                raise StageError(f"{where}: the {trocar} instrument's axis {axis_rig.tolist()} has no direction")
            out.poses[trocar] = InstrumentPose(trocar, name, self.rig.instruments[name].kind, R_T @ (tip - t),
                                               axis / norm, float(pose.depth_mm), tick.t)

    def close(self) -> None:
        pass


class TissueDrive:
    """A tissue's world stepped with ``sim.instruments``: each trocar's pose as the tissues take it
    (``biomech.Instrument``, eye frame: the rig's shaft radius, length, jaw length and port offset; the forceps' jaw
    and the vitrector's suction from the controls), None for a trocar with none.

    Args:
        rig: the rig (its instruments' dimensions). what: the tissue's name, in errors.
    """

    def __init__(self, rig: Rig, what: str):
        from biomech import Instrument

        self.rig, self.what, self._Instrument = rig, what, Instrument

    def instrument(self, pose: InstrumentPose | None, sim: SimState):
        """``pose`` as the tissues take it (a ``biomech.Instrument``), or None."""
        if pose is None:
            return None
        spec = self.rig.instruments[pose.instrument]
        forceps, vitrector = pose.kind == "forceps", pose.kind == "vitrector"
        return self._Instrument(kind=pose.kind, tip_mm=pose.tip_mm, axis=pose.axis, radius_mm=spec.radius_mm,
                                length_mm=spec.length_mm, jaw_opening=float(sim.controls.jaw) if forceps else 1.0,
                                jaw_length_mm=spec.jaw_length_mm, port_offset_mm=spec.port_offset_mm,
                                suction=sim.controls.values.suction if vitrector else 0.0)

    def step(self, world, tick: Tick, sim: SimState) -> None:
        """Advance ``world`` (a ``biomech.World``) by ``tick.dt`` with the instruments of ``sim.instruments``.

        Raises:
            StageError: an instrument the tissue refuses (non-finite, impossible); the message names the tissue and
                the tick.
        """
        poses = sim.instruments.poses
        tools = {trocar: self.instrument(poses.get(trocar), sim) for trocar in TROCARS}
        try:
            world.step(tick.dt, tools)
        except ValueError as e:
            raise StageError(f"{self.what} at tick {tick.index} (t = {tick.t:.3f} s): {e}") from e
