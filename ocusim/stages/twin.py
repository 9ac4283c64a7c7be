"""The virtual rig as the run's source: the twin's physics and its three cameras.

:class:`RigStage` advances the gimbal and the scripted instruments every physics tick; what a surgeon's hands would
set on the real rig (the instrument in the tool trocar, the forceps' jaw) goes into the controls as the maneuver's,
and the twin's true state into :class:`ocusim.state.Truth`. :class:`TwinCameraStage` exposes the virtual cameras at
the camera rate and delivers the :class:`ocusim.state.Exposure` (and the LEDs' truth).
"""

from __future__ import annotations

from mechanical.twin import VirtualRig
from mechanical.virtual_cameras import VirtualCameras
from ocusim.loop import Tick
from ocusim.state import Exposure, SimState, Truth

__all__ = ["RigStage", "TwinCameraStage"]


class RigStage:
    """Advances the virtual rig every base tick; sets the ``tool`` and ``jaw`` controls (source ``maneuver``)."""

    name = "rig"

    def __init__(self, vrig: VirtualRig):
        self.vrig = vrig

    def open(self, sim: SimState) -> None:
        sim.truth = sim.truth or Truth()

    def run(self, tick: Tick, sim: SimState) -> None:
        state = self.vrig.state if tick.index == 0 else self.vrig.step(tick.dt)
        sim.truth.rig = state
        tool = state.instruments["tool"]
        if tool.kind == "forceps":
            sim.controls.set(tick.t, "maneuver", tool=tool.name, jaw=tool.jaw_opening)
        else:
            sim.controls.set(tick.t, "maneuver", tool=tool.name)

    def close(self) -> None:
        pass


class TwinCameraStage:
    """Exposes the three virtual cameras; raw frames every ``image_every`` exposures (0: never)."""

    name = "cameras"

    def __init__(self, cameras: VirtualCameras, image_every: int):
        self.cameras, self.image_every = cameras, image_every

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        frame = tick.call
        images = self.image_every > 0 and frame % self.image_every == 0
        truth = sim.truth
        cams = self.cameras.observe(truth.rig, frame, tick.t, images=images)
        sim.exposure = Exposure(frame=frame, t=tick.t, spots=[c.spots for c in cams], images=[c.image for c in cams])
        sim.exposures += 1
        truth.leds = truth.rig.leds
        truth.visible = {name: [c.camera for c in cams if c.reason.get(name) == "visible"] for name in truth.rig.leds}

    def close(self) -> None:
        pass
