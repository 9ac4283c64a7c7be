"""A run of the vitrectomy mode with its outputs: the recording, ``poses.jsonl``, the view's video and snapshots.

:func:`run_demo` is what ``ocusim demo`` and ``ocusim record`` run: the mode built over a source (the virtual rig
running a maneuver, or a recorded stream), a :class:`ocusim.session.Session` that opens, runs and closes it, and a
:class:`DemoResult` that says what happened. Every output is complete and readable even when the run is stopped
early (Ctrl-C, SIGTERM, SIGHUP, the window closed): stopping is a request the session honours at a tick's end.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mechanical.maneuvers import Maneuver, Tremor, load_maneuver
from mechanical.rig import Rig, default_rig, load_rig
from ocusim.config import Config, check_config, to_toml
from ocusim.errors import ConfigError
from ocusim.interrupts import sigint_held
from ocusim.loop import StageTiming
from ocusim.modes.vitrectomy import TwinSource, as_run, build
from ocusim.recording import open_recording
from ocusim.session import Session

__all__ = ["DemoResult", "load_rig_for", "maneuver_toml", "run_demo"]

@dataclass
class DemoResult:
    """What a run did: where it wrote, how far it got, and the stages' timings.

    Attributes:
        stopped_by: what ended it early: ``interrupt`` (Ctrl-C), ``terminated``, ``hangup``, ``window closed`` (by
            the user), ``window lost: <how>``, or the source's break; None when it ran to its end.
        source: what the run's input was (``twin (peel)``, a stream's path).
        cameras: the cameras of the source's rig (those whose exposures the stream holds).
        tissue: the membrane's summary (``MembraneStage.summary()``), with the gel's
            (``VitreousStage.summary()``) as ``vitreous`` when the vitreous is in the run; None without the membrane.
        events: event kind -> count.
    """

    stream: Path
    maneuver: str
    simulated_s: float
    frames: int
    timings: list[StageTiming]
    visible_counts: dict
    wall_s: float
    stopped_by: str | None = None
    stop_sender: str | None = None  # who sent the signal that stopped it, where known (ocusim.session.RunResult)
    source: str = ""
    tracking: dict | None = None
    tissue: dict | None = None
    video: Path | None = None
    snapshots: list[Path] | None = None
    window: dict | None = None  # frames the live window was handed ("shown") and skipped while busy ("dropped")
    poses: Path | None = None
    events: dict | None = None
    notes: list[str] | None = None
    cameras: int = 0

    @property
    def interrupted(self) -> bool:
        """Whether something stopped the run before its end."""
        return self.stopped_by is not None


def load_rig_for(config: Config) -> Rig:
    """The rig the configuration names, or the built-in one."""
    return load_rig(config.rig) if config.rig else default_rig()


def maneuver_toml(maneuver: Maneuver, name_or_path: str, seed: int) -> str:
    """The maneuver as a maneuver file: a file's own text, or a built-in's keyframes (with the default tremor)."""
    if maneuver.source is not None:
        return Path(maneuver.source).read_text(encoding="utf-8")
    tremor = Tremor()

    def vec(v) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    lines = [f"# the built-in maneuver {name_or_path!r}, seed {seed}", f'name = "{maneuver.name}"',
             f'tool = "{maneuver.tool}"', "", "[tremor]", f"tip_rms_mm = {tremor.tip_rms_mm!r}",
             f"eye_rms_rad = {tremor.eye_rms_rad!r}", f"band_hz = {vec(tremor.band_hz)}"]
    for k in maneuver.keyframes:
        lines += ["", "[[keyframes]]", f"t = {k.t!r}", f"eye_deg = {vec(np.degrees(k.eye_rad))}",
                  f"light_tip = {vec(k.light_tip_mm)}", f"tool_tip = {vec(k.tool_tip_mm)}", f"jaw = {k.jaw!r}"]
    return "\n".join(lines) + "\n"


def run_demo(config: Config, out_dir: Path, stamp: dict[str, str],
             progress: Callable[[float, float], None] | None = None, track: bool = True,
             stream_name: str = "stream.mcap", membrane: bool = True, source: Path | None = None,
             duration_s: float | None = None, check_outputs: Callable[[], None] | None = None) -> DemoResult:
    """Run the vitrectomy mode and record ``out_dir/stream.mcap``; with ``track``, the tracked poses
    ``out_dir/poses.jsonl`` (the replay-output records of DESIGN.md), the membrane (``membrane``) driven by the
    tracked instruments, and the view (``config.render.enabled``).

    Args:
        config: the configuration (loop rates, maneuver, duration, seed, sensor, controls, tissue, view).
        out_dir: created if missing.
        stamp: stored in the stream's metadata (the command line, seed, version).
        progress: called with (simulated s, total s) about 50 times a simulated second.
        source: a recorded stream to run from instead of the virtual rig (its rig unless ``rig`` is set).
        duration_s: simulated seconds; None: ``[demo] duration_s`` from the virtual rig, the whole stream from a
            recording.
        check_outputs: called once every input (configuration, rig, maneuver, stream) is read and checked, before
            anything is written: the command's check of its outputs, so that a bad input leaves no folder behind.

    Raises:
        OcusimError: a wrong rig, maneuver, stream or configuration value (named); a run shorter than one exposure.
        OSError: an output cannot be written (the commands check ``out_dir`` before, and name the file).
    """
    check_config(config, duration=False)
    path = out_dir / stream_name
    notes = []
    if source is not None:
        from ocusim.stages.recorded import RecordedStream

        src = RecordedStream(source, config.rig or None)
        if abs(src.camera_hz - config.loop.camera_hz) > 1e-6 * src.camera_hz:
            notes.append(f"camera rate {src.camera_hz:g} Hz from the stream")
        if not src.has_controls:
            notes.append("the stream carries no /controls: the controls keep their configured values")
        duration = src.duration_s if duration_s is None else min(duration_s, src.duration_s)
        maneuver_text, name = None, f"stream {source.name}"
    else:
        rig = load_rig_for(config)
        maneuver = load_maneuver(config.demo.maneuver, rig.eye_radius_mm, seed=config.demo.seed)
        src = TwinSource(rig, maneuver, config)
        duration = config.demo.duration_s if duration_s is None else duration_s
        name = maneuver.name
        maneuver_text = maneuver_toml(maneuver, config.demo.maneuver, config.demo.seed)
    if (source is None or duration_s is not None) and duration < 1.0 / src.camera_hz:
        of = f" of {source.name}" if source is not None else ""
        raise ConfigError(f"duration {duration:g} s: shorter than one exposure{of}: must be at least "
                          f"{1.0 / src.camera_hz:g} s (one exposure at {src.camera_hz:g} Hz)")
    if check_outputs is not None:
        check_outputs()
    out_dir.mkdir(parents=True, exist_ok=True)
    # a run into an earlier one's folder (--force) leaves none of that run's outputs: a video or snapshot this run
    # does not make (--no-render, another duration) would be taken for its own; what it writes (the stream, the
    # poses, its video) it writes over, through whatever is there
    renders = track and config.render.enabled
    for stale in ([] if renders else [out_dir / "stereo.mkv"]) + list(out_dir.glob("snapshot_*s_*.png")):
        stale.unlink(missing_ok=True)
    # the configuration as run: a maneuver's needs ([vitreous], [endolaser] keys) under the configuration's own,
    # so that the session's replay runs the same tissues
    writer = None
    try:
        with sigint_held():  # the file is created whole (header, attachments, channels), a Ctrl-C handed on after
            writer = open_recording(path, src.rig, stamp, to_toml(as_run(config, getattr(src, "maneuver", None))),
                                    maneuver_text)
        run = build(config, src, writer, track=track, tissue=track and membrane,
                    render=renders, out_dir=out_dir)
        view = run.stages.get("render")
        paced = config.demo.realtime or (view is not None and bool(config.render.window))
        sim = run.sim
        result = Session(run.loop, sim, paced=paced, mode="vitrectomy", source=src.name).run(duration, progress)
    except BaseException:
        # a failure, or a Ctrl-C before the session's recorder took the file over: finished all the same (closing
        # twice is safe)
        if writer is not None:
            writer.close()
        raise
    stopped_by = result.stopped_by
    truth = run.stages.get("truth")
    membrane_stage = run.stages.get("membrane")
    tissue = None if membrane_stage is None else membrane_stage.summary()
    if tissue is not None and "vitreous" in run.stages:  # the gel steps in the membrane's world (never without it)
        tissue["vitreous"] = run.stages["vitreous"].summary()
    out = DemoResult(stream=path, maneuver=name, simulated_s=result.simulated_s, frames=run.stages["recorder"].frames,
                     timings=result.timings, visible_counts={} if truth is None else
                     {k: v.tolist() for k, v in truth.visible_counts.items()}, wall_s=result.wall_s,
                     stopped_by=stopped_by, stop_sender=result.stop_sender, source=src.name,
                     tracking=truth.error.summary() if truth is not None and truth.error.frames else None,
                     tissue=tissue,
                     poses=out_dir / "poses.jsonl" if "poses" in run.stages else None,
                     events=_event_counts(sim), notes=notes, cameras=len(src.rig.cameras))
    if source is not None and getattr(src, "broken", None):
        out.notes.append(src.broken)
    if paced and result.behind_s > 0.05:
        # never behind in silence: the loop held to the wall clock could not keep up (``ocusim run`` degrades)
        out.notes.append(f"fell behind real time by up to {result.behind_s:.2f} s: this machine runs the loop "
                         f"slower than real time ({result.simulated_s / max(result.wall_s, 1e-9):.2f} of it)")
    if view is not None:
        out.video = view.video.path if view.video is not None else None
        out.snapshots = list(view.snapshots)
        if view.window is not None:
            out.window = {"mode": view.window.mode, "shown": view.window.shown, "dropped": view.window.dropped}
    return out


def _event_counts(sim) -> dict:
    counts: dict[str, int] = {}
    for e in sim.events.events:
        counts[e.kind] = counts.get(e.kind, 0) + 1
    return counts
