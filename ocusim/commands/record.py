"""``ocusim record``: an LED stream from the virtual rig, or live from capture sources."""

from __future__ import annotations

import argparse
from pathlib import Path

from ocusim.commands.common import EXIT_USAGE, CliError, add_run_options, exit_code_for, run_config, sim_progress, stamp

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim record``."""
    record = sub.add_parser("record", help="record an LED stream from the virtual rig or live cameras",
                            description="Record an LED stream (MCAP, the contract of DESIGN.md): from the virtual "
                                        "rig running a maneuver (spots of every exposure, raw frames every "
                                        "--images-every seconds, the ground truth, the controls and events), or "
                                        "live from OpenCV capture sources (--camera x3).")
    record.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    add_run_options(record, "simulated seconds (default: the maneuver's); with --camera, seconds of capture")
    record.add_argument("--spurious", type=float, metavar="N", help="mean spurious spots (reflections) per camera "
                                                                      "and exposure (default 0)")
    record.add_argument("--camera", action="append", metavar="SRC",
                        help="record live from OpenCV capture sources instead, one per camera in order (a device "
                             "number or a video file); needs --rig unless the built-in rig's models fit")
    record.add_argument("--camera-hz", type=float, metavar="HZ",
                        help="with --camera: the exposure rate (default: the sources' own, else 30 Hz)")
    record.add_argument("--frames", type=int, metavar="N", help="with --camera: stop after N exposures")
    record.add_argument("--sync-tolerance", type=float, default=1.0, metavar="MS",
                        help="with --camera: largest spread of capture times in one exposure set (default 1 ms)")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim record``; the exit code."""
    from rich.console import Console

    console = Console(stderr=True)
    if args.out.suffix != ".mcap":
        raise CliError(f"--out {args.out}: an LED stream is an .mcap file", EXIT_USAGE)
    if args.camera:
        return _live(args, argv, console)
    from ocusim.demo import run_demo

    config = run_config(args)
    st = stamp(argv) | {"seed": str(config.demo.seed)}
    with sim_progress(console, args.quiet) as bar:
        task = bar.add_task(f"record {config.demo.maneuver}", total=config.demo.duration_s)
        result = run_demo(config, args.out.parent, st, lambda done, total: bar.update(task, completed=done),
                          track=False, stream_name=args.out.name)
    console.print(f"{result.frames} exposures of {len(result.visible_counts.get('eye_a', []))} cameras, "
                  f"{result.simulated_s:.3f} s -> {result.stream}")
    return exit_code_for(result.stopped_by)


def _live(args: argparse.Namespace, argv: list[str], console) -> int:
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from ocusim.config import MAX_DURATION_S
    from ocusim.loop import Loop
    from ocusim.recording import open_recording
    from ocusim.session import Session
    from ocusim.stages.cameras import LiveCameraStage
    from ocusim.stages.recorder import RecorderStage
    from ocusim.state import SimState
    from tracking.live import CameraSources

    for name, value in (("--frames", args.frames), ("--camera-hz", args.camera_hz)):
        if value is not None and not value > 0:
            raise CliError(f"{name} {value}: must be > 0", EXIT_USAGE)
    from mechanical.rig import default_rig, load_rig

    rig = load_rig(args.rig) if args.rig else default_rig()
    sources = CameraSources(args.camera, [c.imagersize for c in rig.cameras], args.sync_tolerance)
    try:
        hz = args.camera_hz or sources.rate_hz or 30.0
        every = round(args.images_every * hz) if args.images_every else 0
        loop = Loop(1000 if hz <= 1000 else int(hz))
        stage = LiveCameraStage(sources, every, args.frames)
        loop.add(stage, hz)
        writer = open_recording(args.out, rig, stamp(argv))
    except BaseException:
        sources.close()
        raise
    recorder = RecorderStage(writer)
    loop.add(recorder, hz)
    duration = args.duration or (args.frames / hz if args.frames else MAX_DURATION_S)
    with Progress(SpinnerColumn(), TextColumn("recording: {task.completed} exposures"), console=console,
                  disable=args.quiet, transient=True) as bar:
        task = bar.add_task("record", total=None)
        sim = SimState()
        result = Session(loop, sim, mode="record", source="cameras").run(
            duration + 0.5 / hz, lambda done, total: bar.update(task, completed=sim.exposures))
    st = sources.stats
    console.print(f"{recorder.frames} exposures -> {args.out}; {st.read} sets read, {st.out_of_sync} dropped out of "
                  f"sync (worst spread {st.worst_spread_ms:.2f} ms, tolerance {args.sync_tolerance} ms)")
    if st.read and st.synced == 0:
        raise CliError(f"no exposure set was in sync within {args.sync_tolerance} ms: the cameras are not "
                       "synchronised")
    return exit_code_for(result.stopped_by)
