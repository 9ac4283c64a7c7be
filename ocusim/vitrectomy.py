"""The vitrectomy mode's loop: the rig's twin, the tracking cameras and the recorder, as stages.

Each later part (tracking, tissue, rendering) joins as a stage of its own; the stages share one :class:`SimState`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mechanical.twin import RigState, VirtualRig
from mechanical.virtual_cameras import CameraFrame, VirtualCameras
from ocusim.loop import Loop, Tick
from tracking.replay import TruthError
from tracking.stream import StreamWriter
from tracking.tracker import TrackedFrame, Tracker


@dataclass
class SimState:
    """What the stages exchange each tick.

    Attributes:
        rig: the rig's state at this tick (twin), rig frame, mm.
        frame: the last camera exposure number, -1 before the first.
        cameras: that exposure's frames, one per camera.
        recorded_frames: exposures written to the stream so far.
        visible_counts: LED name -> per-camera count of exposures in which that camera saw it.
        tracked: the tracker's output for the last exposure (when tracking runs); tracked_frames: all of them.
        truth_error: the tracking error against the twin's truth so far.
        tissue: the membrane for drawing, plain arrays (``render`` never imports ``biomech``): ``vertices`` (N, 3)
            float32 mm rig frame, ``triangles`` (M, 3) int32 (only intact triangles: a tear shows as a hole),
            ``detached`` (N,) float32 0..1 (how far each node has come off the retina), ``contact_force_n`` ()
            float (instrument tip on the retina, N); None before the membrane stage runs.
        views: the last rendered stereo pair: ``left``, ``right`` (H, W, 3) uint8; None before rendering runs.
    """

    rig: RigState | None = None
    frame: int = -1
    cameras: list[CameraFrame] | None = None
    recorded_frames: int = 0
    visible_counts: dict[str, np.ndarray] = field(default_factory=dict)
    tracked: TrackedFrame | None = None
    tracked_frames: list[TrackedFrame] = field(default_factory=list)
    truth_error: TruthError = field(default_factory=TruthError)
    tissue: dict[str, np.ndarray] | None = None
    views: dict[str, np.ndarray] | None = None


class RigStage:
    """Advances the virtual rig (gimbal physics and instrument kinematics) every base tick."""

    name = "rig"

    def __init__(self, vrig: VirtualRig):
        self.vrig = vrig

    def run(self, tick: Tick, sim: SimState) -> None:
        sim.rig = self.vrig.state if tick.index == 0 else self.vrig.step(tick.dt)


class CameraStage:
    """Exposes the three virtual cameras; raw frames every ``image_every`` exposures (0: never)."""

    name = "cameras"

    def __init__(self, cameras: VirtualCameras, image_every: int):
        self.cameras, self.image_every = cameras, image_every

    def run(self, tick: Tick, sim: SimState) -> None:
        frame = tick.call
        images = self.image_every > 0 and frame % self.image_every == 0
        sim.frame = frame
        sim.cameras = self.cameras.observe(sim.rig, frame, tick.t, images=images)
        for cam in sim.cameras:
            for name, reason in cam.reason.items():
                counts = sim.visible_counts.setdefault(name, np.zeros(len(sim.cameras), dtype=int))
                counts[cam.camera] += reason == "visible"


class TrackingStage:
    """Tracks each exposure's spots (what the cameras' DSPs send) into LED positions and poses."""

    name = "tracking"

    def __init__(self, tracker: Tracker, keep: bool = True):
        self.tracker, self.keep = tracker, keep

    def run(self, tick: Tick, sim: SimState) -> None:
        sim.tracked = self.tracker.track(sim.frame, tick.t, [cam.spots for cam in sim.cameras])
        sim.truth_error.add(sim.tracked, sim.rig.leds)
        if self.keep:
            sim.tracked_frames.append(sim.tracked)


class RecorderStage:
    """Writes each exposure to the LED stream: spots, raw frames when present, and the ground truth."""

    name = "recorder"

    def __init__(self, writer: StreamWriter):
        self.writer = writer

    def run(self, tick: Tick, sim: SimState) -> None:
        w = self.writer
        for cam in sim.cameras:
            w.spots(cam.camera, cam.frame, tick.t, cam.spots)
            if cam.image is not None:
                w.image(cam.camera, cam.frame, tick.t, cam.image)
        visible = {name: [c.camera for c in sim.cameras if c.reason.get(name) == "visible"] for name in sim.rig.leds}
        w.truth(sim.frame, tick.t, sim.rig.leds, visible)
        sim.recorded_frames += 1


def build_loop(vrig: VirtualRig, cameras: VirtualCameras, writer: StreamWriter | None, physics_hz: int,
               camera_hz: float, image_every: int, tracker: Tracker | None = None, membrane=None,
               render=None, display_hz: float = 30.0) -> tuple[Loop, SimState]:
    """The vitrectomy loop, stages in this order: rig at ``physics_hz``; cameras and tracking (if given) at
    ``camera_hz``; the membrane stage (if given) at ``physics_hz``; the render stage (if given) at ``display_hz``;
    the recorder at ``camera_hz``."""
    loop = Loop(physics_hz)
    loop.add(RigStage(vrig), physics_hz)
    loop.add(CameraStage(cameras, image_every), camera_hz)
    if tracker is not None:
        loop.add(TrackingStage(tracker), camera_hz)
    if membrane is not None:
        loop.add(membrane, physics_hz)
    if render is not None:
        loop.add(render, display_hz)
    if writer is not None:
        loop.add(RecorderStage(writer), camera_hz)
    return loop, SimState()
