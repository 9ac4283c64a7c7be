"""The vitrectomy mode: which stages run at which rates from which source.

Stages in run order (each tick, those that are due):

========================  =============  ==========================================================================
stage                     rate           what
========================  =============  ==========================================================================
source (rig / source)     physics        the twin's physics and the maneuver's controls, or a recording's controls
cameras                   camera         the exposure: the twin's cameras, a recording's, or live capture sources
tracking                  camera         spots to LED positions and poses (``tracking.Tracker``)
truth                     camera         the error against the truth, when the source has one
instruments               camera         the instruments in the eye frame
poses                     camera         ``poses.jsonl``, line by line
membrane                  physics        the epiretinal membrane (and the vitreous, in the same world)
vitreous                  physics        the gel's events and the vitrector's console (``[vitreous] enabled``)
render                    display        the stereo microscope view
endolaser                 physics        the laser probe in the tool trocar: shots burned into the view's retina
                                         (``[endolaser] enabled``)
recorder                  camera         the run's MCAP file: exposures, truth, controls, events
========================  =============  ==========================================================================

A source is one of :class:`TwinSource` (the virtual rig running a maneuver), ``stages.RecordedStream`` (a recording)
or live cameras (``stages.LiveCameraStage``); nothing downstream knows which.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mechanical.rig import Rig
from ocusim.config import Config
from ocusim.loop import Loop
from ocusim.state import Controls, SimState

__all__ = ["Run", "TwinSource", "as_run", "build", "endolaser_settings", "look"]


class TwinSource:
    """The virtual rig running a maneuver, seen by its three virtual cameras.

    Args:
        rig: the rig. maneuver: a ``mechanical.maneuvers.Maneuver``. config: for the sensor, the seed and the
            raw-frame interval (``[demo] images_every_s``, seconds, converted to exposures at the camera rate).

    Raises:
        mechanical.MechanicalError: the maneuver leaves the eye or passes the gimbal's stops (named by time).
    """

    kind = "twin"

    def __init__(self, rig: Rig, maneuver, config: Config):
        from mechanical.twin import VirtualRig
        from mechanical.virtual_cameras import VirtualCameras

        self.rig, self.maneuver = rig, maneuver
        self.vrig = VirtualRig(rig, maneuver)
        self.vrig.validate(1.0 / config.loop.physics_hz)
        self.cameras = VirtualCameras(rig, config.sensor, seed=config.demo.seed)
        every = config.demo.images_every_s
        self.image_every = round(every * config.loop.camera_hz) if every > 0 else 0
        self.camera_hz = config.loop.camera_hz
        self.has_truth = True
        self.name = f"twin ({maneuver.name})"

    def stages(self) -> list:
        """The source's stages: physics rate first, then camera rate."""
        from ocusim.stages.twin import RigStage, TwinCameraStage

        return [RigStage(self.vrig), TwinCameraStage(self.cameras, self.image_every)]


@dataclass
class Run:
    """A built vitrectomy run: the loop with its stages, the shared state, and the stages by name."""

    loop: Loop
    sim: SimState
    stages: dict[str, object] = field(default_factory=dict)
    source: object = None


def build(config: Config, source, writer=None, *, track: bool = True, tissue: bool = True, render: bool = False,
          out_dir: Path | None = None, poses: bool = True, texture_px: int = 2048) -> Run:
    """The vitrectomy mode over ``source``.

    Args:
        config: rates, controls, tissue, render settings.
        source: a :class:`TwinSource`, an ``ocusim.stages.RecordedStream`` or a live camera source (any object with
            ``stages()``, ``camera_hz``, ``rig`` and ``has_truth``).
        writer: the run's recording (``ocusim.recording.open_recording``), or None for none.
        track: run tracking (and everything that needs it: the instruments, tissue, view and ``poses.jsonl``).
        tissue: run the membrane (and the vitreous when ``[vitreous] enabled``).
        render: draw the view (video and snapshots in ``out_dir``).
        poses: write ``out_dir/poses.jsonl``.
        texture_px: the retina texture's side, px: the view's (``render.EyeScene``), or the endolaser's without a
            view.

    Raises:
        OcusimError: ``[controls]`` laser settings out of the endolaser's ranges while it is enabled (named with the
            file and key), a bad ``[endolaser] exercise``.
    """
    from ocusim.stages.instruments import InstrumentStage
    from ocusim.stages.recorder import PosesStage, RecorderStage
    from ocusim.stages.tracking import TrackingStage
    from ocusim.stages.truth_score import TruthScoreStage
    from tracking.tracker import Tracker

    rig = source.rig
    physics_hz, camera_hz = config.loop.physics_hz, source.camera_hz
    loop = Loop(physics_hz)
    sim = SimState(controls=Controls(config.controls, "config"))
    run = Run(loop, sim, source=source)

    def add(stage, rate: float) -> None:
        loop.add(stage, rate)
        run.stages[stage.name] = stage

    physics_stage, camera_stage = source.stages()
    if physics_stage is not None:
        add(physics_stage, physics_hz)
    add(camera_stage, camera_hz)
    if track:
        add(TrackingStage(Tracker(rig)), camera_hz)
        if source.has_truth:
            add(TruthScoreStage(len(rig.cameras)), camera_hz)
        add(InstrumentStage(rig), camera_hz)
        if poses and out_dir is not None:
            add(PosesStage(Path(out_dir) / "poses.jsonl"), camera_hz)
        if tissue:
            membrane = _membrane_stage(rig, config)
            add(membrane, physics_hz)
            # a maneuver may need the gel (``vitreous``: [vitreous] keys, under the configuration's own)
            vitreous = {**getattr(getattr(source, "maneuver", None), "vitreous", {}), **config.vitreous}
            if vitreous.get("enabled", False):
                add(_vitreous_stage(rig, config, membrane, vitreous), physics_hz)
        view = None
        if render:
            view = _render_stage(rig, config, out_dir, texture_px)
            add(view, config.render.display_hz)
        laser = endolaser_settings(config, getattr(source, "maneuver", None))
        if laser.enabled:
            add(_endolaser_stage(rig, config, laser, view, getattr(source, "maneuver", None), texture_px),
                physics_hz)
    if writer is not None:
        add(RecorderStage(writer), camera_hz)
    return run


def _membrane_stage(rig: Rig, config: Config):
    from ocusim.stages.membrane import MembraneStage

    return MembraneStage(rig, config.membrane, config.sources.get("membrane", "config"), device=config.device)


def _vitreous_stage(rig: Rig, config: Config, membrane, table: dict):
    from ocusim.stages.vitreous import VitreousStage

    return VitreousStage(rig, table, config.sources.get("vitreous", "config"), device=config.device,
                         membrane=membrane)


def endolaser_settings(config: Config, maneuver=None):
    """The ``[endolaser]`` settings as run: a maneuver's needs (its ``endolaser`` table, e.g. ``enabled``) under the
    keys the configuration sets (a key the configuration sets wins)."""
    import dataclasses

    from mechanical import settings
    from mechanical.endolaser import EndolaserSettings
    from ocusim.errors import ConfigError

    needs = dict(getattr(maneuver, "endolaser", None) or {})
    if not needs:
        return config.endolaser
    own = {k: v for k, v in dataclasses.asdict(config.endolaser).items() if f"endolaser.{k}" in config.sources}
    return settings.load(EndolaserSettings, {**needs, **own}, getattr(maneuver, "name", "maneuver"), "endolaser",
                         error=ConfigError)


def as_run(config: Config, maneuver=None) -> Config:
    """The configuration as a run with ``maneuver`` uses it: the maneuver's needs (its ``[vitreous]`` and
    ``[endolaser]`` tables) under the keys the configuration sets. What a recording or session attaches, so that its
    replay builds the same stages."""
    from dataclasses import replace

    needs = getattr(maneuver, "vitreous", None) or {}
    out = replace(config, vitreous={**needs, **config.vitreous}) if needs else config
    return replace(out, endolaser=endolaser_settings(config, maneuver))


def _endolaser_stage(rig: Rig, config: Config, laser, view, maneuver, texture_px: int):
    from mechanical.endolaser import EndolaserError, check_laser
    from ocusim.config import source_of
    from ocusim.errors import ConfigError
    from ocusim.stages.endolaser import ControlScript, EndolaserStage

    c = config.controls
    try:
        check_laser(c.laser_power_mw, c.laser_duration_ms, "[controls]")
    except EndolaserError as e:
        key = "laser_power_mw" if "laser_power_mw" in str(e) else "laser_duration_ms"
        raise ConfigError(f"{source_of(config, 'controls', key)}: {e} (with [endolaser] enabled)") from None
    script = getattr(maneuver, "endolaser_controls", None)
    return EndolaserStage(rig, laser, view, texture_px, None if not script else ControlScript(script, "maneuver"),
                          config.sources.get("endolaser", "config"))


def _render_stage(rig: Rig, config: Config, out_dir: Path | None, texture_px: int = 2048):
    from ocusim.stages.render import RenderStage

    r = config.render
    return RenderStage(rig, out_dir, width=r.width, height=r.height, shadows=r.shadows, video=r.video,
                       snapshots_at_s=r.snapshots_at_s, fps=r.display_hz, window=r.window or None,
                       texture_px=texture_px, **look(r))


def look(r) -> dict:
    """The render stage's look from the ``[render]`` section ``r`` (``ocusim.config.RenderConfig``)."""
    return {"viewing": r.viewing, "light_pipe": r.light_pipe, "chandelier": r.chandelier,
            "depth_of_field": r.depth_of_field, "stain_vitreous": r.stain_vitreous, "ilm_stain": r.ilm_stain or None,
            "msaa_samples": r.msaa_samples, "shadow_taps": r.shadow_taps or None}
