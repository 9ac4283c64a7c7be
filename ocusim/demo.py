"""``ocusim demo``: a scripted maneuver through everything that exists, recorded as an LED stream."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mechanical.maneuvers import load_maneuver
from mechanical.rig import Rig, default_rig, load_rig
from mechanical.twin import VirtualRig
from mechanical.virtual_cameras import VirtualCameras
from ocusim.config import Config
from ocusim.loop import StageTiming
from ocusim.render_stage import WindowClosed
from ocusim.vitrectomy import SimState, build_loop
from tracking.stream import StreamWriter
from tracking.tracker import Tracker


@dataclass
class DemoResult:
    """What a demo run did: where it wrote, how far it got, and the stages' timings."""

    stream: Path
    maneuver: str
    simulated_s: float
    frames: int
    timings: list[StageTiming]
    visible_counts: dict
    wall_s: float
    interrupted: bool = False
    # What ended the run early: "interrupt" (Ctrl-C), "window closed" (by the user) or "window lost: <how>".
    stopped_by: str | None = None
    tracking: dict | None = None
    tissue: dict | None = None
    video: Path | None = None
    snapshots: list[Path] | None = None
    window: dict | None = None  # frames the live window was handed ("shown") and skipped while busy ("dropped")


def load_rig_for(config: Config) -> Rig:
    """The rig the configuration names, or the built-in one."""
    return load_rig(config.rig) if config.rig else default_rig()


def run_demo(config: Config, out_dir: Path, stamp: dict[str, str],
             progress: Callable[[float, float], None] | None = None, track: bool = True,
             stream_name: str = "stream.mcap", membrane: bool = True) -> DemoResult:
    """Run the demo maneuver, record ``out_dir/stream.mcap`` and (``track``) write the tracked poses
    ``out_dir/poses.jsonl`` (the replay-output records of DESIGN.md). With ``track`` and ``membrane`` the tracked
    instruments also drive the epiretinal membrane.

    The stream is finished (summary and index written) even when the run is interrupted (KeyboardInterrupt, or the
    live window closed): the result then has ``interrupted`` and ``stopped_by`` set, and everything simulated so far
    is in the file. With ``config.demo.realtime`` (or a window) simulated time is held to the wall clock.

    Args:
        config: the configuration (loop rates, maneuver, duration, seed, sensor).
        out_dir: created if missing.
        stamp: stored in the stream's metadata (the command line, seed, version).
        progress: called with (simulated s, total s) about 50 times a simulated second.
    """
    import time

    rig = load_rig_for(config)
    maneuver = load_maneuver(config.demo.maneuver, rig.eye_radius_mm, seed=config.demo.seed)
    vrig = VirtualRig(rig, maneuver)
    vrig.validate(1.0 / config.loop.physics_hz)
    cameras = VirtualCameras(rig, config.sensor, seed=config.demo.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / stream_name
    image_every = round(config.demo.images_every_s * config.loop.camera_hz) if config.demo.images_every_s > 0 else 0
    ticks = int(round(config.demo.duration_s * config.loop.physics_hz))
    every = max(config.loop.physics_hz // 50, 1)
    start = time.perf_counter()
    stopped_by = None
    with StreamWriter(path, rig.to_toml(), rig.camera_model_texts(), stamp) as writer:
        tracker = Tracker(rig) if track else None
        stage = _membrane_stage(rig, config) if track and membrane else None
        view = _render_stage(rig, config, out_dir) if track and config.render.enabled else None
        realtime = config.demo.realtime or (view is not None and view.window is not None)
        loop, sim = build_loop(vrig, cameras, writer, config.loop.physics_hz, config.loop.camera_hz, image_every,
                               tracker, membrane=stage, render=view, display_hz=config.render.display_hz)

        def on_tick(k: int) -> None:
            if (k + 1) % every:
                return
            simulated = (k + 1) / config.loop.physics_hz
            if progress is not None:
                progress(simulated, config.demo.duration_s)
            if realtime:
                ahead = simulated - (time.perf_counter() - run_start)
                if ahead > 0:
                    time.sleep(ahead)

        run_start = time.perf_counter()
        try:
            loop.run(ticks, sim, on_tick)
        except KeyboardInterrupt:
            stopped_by = "interrupt"
        except WindowClosed as e:
            stopped_by = "window closed" if e.failure is None else f"window lost: {e.failure}"
        finally:
            if view is not None:
                view.close()
    if track:
        with open(out_dir / "poses.jsonl", "w") as f:
            for tracked in sim.tracked_frames:
                f.write(json.dumps(tracked.to_json(), separators=(",", ":")) + "\n")
    result = _result(path, maneuver.name, loop, sim, time.perf_counter() - start, stopped_by)
    if view is not None:
        result.video = view.video.path if view.video is not None else None
        result.snapshots = list(view.snapshots)
        if view.window is not None:
            result.window = {"mode": view.window.mode, "shown": view.window.shown, "dropped": view.window.dropped}
    return result


def _membrane_stage(rig: Rig, config: Config):
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # Warp's start-up banner would land on stdout, which carries --json
    from ocusim.membrane_stage import MembraneStage

    return MembraneStage(rig, config.membrane, device=config.device)


def _render_stage(rig: Rig, config: Config, out_dir: Path):
    from ocusim.render_stage import RenderStage

    r = config.render
    return RenderStage(rig, out_dir, width=r.width, height=r.height, shadows=r.shadows, video=r.video,
                       snapshots_at_s=r.snapshots_at_s, fps=r.display_hz, window=r.window or None)


def _tissue_summary(sim: SimState) -> dict | None:
    t = sim.tissue
    if t is None:
        return None
    return {"nodes": int(len(t["vertices"])), "triangles": int(len(t["triangles"])),
            "detached_share": float((t["detached"] > 0.5).mean()), "grasped_nodes": int(t.get("grasped_nodes", 0)),
            "torn_springs": int(t.get("torn_springs", 0)), "contact_force_n": float(t["contact_force_n"])}


def _result(path: Path, name: str, loop, sim: SimState, wall_s: float, stopped_by: str | None) -> DemoResult:
    return DemoResult(stream=path, maneuver=name, simulated_s=loop.t, frames=sim.recorded_frames,
                      timings=loop.timings(), visible_counts={k: v.tolist() for k, v in sim.visible_counts.items()},
                      wall_s=wall_s, interrupted=stopped_by is not None, stopped_by=stopped_by,
                      tracking=sim.truth_error.summary() if sim.truth_error.frames else None,
                      tissue=_tissue_summary(sim))
