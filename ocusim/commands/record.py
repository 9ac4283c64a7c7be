"""``ocusim record``: an LED stream from the virtual rig, or live from capture sources."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from mechanical.settings import plural
from ocusim.commands.common import (
    EXIT_USAGE,
    CliError,
    add_run_options,
    check_exposures,
    check_input_file,
    check_number,
    check_output,
    check_run_options,
    exit_code_for,
    input_files,
    no_bar,
    output_error,
    run_config,
    sim_progress,
    stamp,
)

__all__ = ["add_parser", "run"]

# Options of one way of recording only: given to the other, they would be ignored without a word.
TWIN_ONLY = (("--maneuver", "maneuver"), ("--seed", "seed"), ("--spurious", "spurious"), ("--config", "config"))
LIVE_ONLY = (("--camera-hz", "camera_hz"), ("--frames", "frames"), ("--sync-tolerance", "sync_tolerance"))
DEFAULT_SYNC_TOLERANCE_MS = 1.0


def add_parser(sub) -> None:
    """Register ``ocusim record``."""
    record = sub.add_parser("record", help="record an LED stream from the virtual rig or live cameras",
                            description="Record an LED stream (MCAP, the contract of DESIGN.md): from the virtual "
                                        "rig running a maneuver (spots of every exposure, raw frames every "
                                        "--images-every seconds, the ground truth, the controls and events), or "
                                        "live from OpenCV capture sources (--camera x3).")
    record.add_argument("--out", type=Path, required=True, metavar="FILE.mcap",
                        help="the .mcap file to write (new unless --force)")
    record.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    add_run_options(record, "simulated seconds (default: the configuration's [demo] duration_s, 5 s, whatever the "
                            "maneuver's length); with --camera, seconds of capture (default: until --frames or "
                            "Ctrl-C)")
    record.add_argument("--spurious", type=float, metavar="N", help="mean spurious spots (reflections) per camera "
                                                                      "and exposure (default 0; not with --camera)")
    record.add_argument("--camera", action="append", metavar="SRC",
                        help="record live from OpenCV capture sources instead, one per camera in order (a device "
                             "number or a video file); needs --rig unless the built-in rig's models fit")
    record.add_argument("--camera-hz", type=float, metavar="HZ",
                        help="with --camera: the exposure rate (default: the sources' own, else 30 Hz)")
    record.add_argument("--frames", type=int, metavar="N", help="with --camera: stop after N exposures")
    record.add_argument("--sync-tolerance", type=float, metavar="MS",
                        help="with --camera: largest spread of capture times in one exposure set, 0..1000 ms "
                             f"(default {DEFAULT_SYNC_TOLERANCE_MS:g} ms)")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim record``; the exit code."""
    from rich.console import Console

    console = Console(stderr=True)
    if args.out.suffix != ".mcap":
        raise CliError(f"--out {args.out}: an LED stream is an .mcap file", EXIT_USAGE)
    for option, name in LIVE_ONLY if not args.camera else TWIN_ONLY:
        if getattr(args, name) is not None:
            why = "only with --camera (live capture)" if not args.camera else "not with --camera (the virtual rig)"
            raise CliError(f"{option}: {why}", EXIT_USAGE)
    if args.camera:
        return _live(args, argv, console)
    from ocusim.demo import run_demo

    config = run_config(args)
    st = stamp(argv) | {"seed": str(config.demo.seed)}
    with sim_progress(console, args.quiet) as bar:
        task = bar.add_task(f"record {config.demo.maneuver}", total=config.demo.duration_s)
        try:
            result = run_demo(config, args.out.parent, st, lambda done, total: bar.update(task, completed=done),
                              track=False, stream_name=args.out.name,
                              check_outputs=lambda: check_output(args.out, args.force, "--out",
                                                                 inputs=input_files(args)))
        except OSError as e:
            raise output_error(e, args.out) from e
    console.print(f"{plural(result.frames, 'exposure')} of {plural(result.cameras, 'camera')}, "
                  f"{result.simulated_s:.3f} s -> {result.stream}")
    return _say_stop(console, result.stopped_by, result.simulated_s, result.stream)


def _say_stop(console, stopped_by: str | None, simulated_s: float, path: Path, sender: str | None = None) -> int:
    """Say how a recording ended when it did not run to its end, as ``ocusim run`` words it (``interrupted
    (SIGINT from process 1234 (…)) at t = … s: …``); the exit code. ``sender``: who sent the signal, where the run
    knows it (else the command's relay is asked)."""
    from rich.markup import escape

    from ocusim.interrupts import sender_of, stop_phrase
    from ocusim.session import signal_of

    if stopped_by is None:
        return 0
    at = f"at t = {simulated_s:.3f} s: the recording is complete up to there ({escape(str(path))})"
    signum = signal_of(stopped_by)
    if signum is not None:
        console.print(f"[yellow]{escape(stop_phrase(signum, sender or sender_of(signum)))}[/] {at}", soft_wrap=True)
    else:
        console.print(f"[red]stopped: {escape(stopped_by)}[/] {at}", soft_wrap=True)
    return exit_code_for(stopped_by)


def _live(args: argparse.Namespace, argv: list[str], console) -> int:
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from mechanical.settings import range_of
    from ocusim.config import MAX_DURATION_S, DemoConfig, LoopConfig

    check_run_options(args)
    check_input_file("--rig", args.rig)
    check_output(args.out, args.force, "--out", inputs=input_files(args))
    tolerance = DEFAULT_SYNC_TOLERANCE_MS if args.sync_tolerance is None else args.sync_tolerance

    from mechanical.rig import default_rig, load_rig
    from ocusim.loop import Loop
    from ocusim.recording import open_recording
    from ocusim.session import Session
    from ocusim.stages.cameras import LiveCameraStage
    from ocusim.stages.recorder import RecorderStage
    from ocusim.state import SimState
    from tracking.live import CameraSources

    rig = load_rig(args.rig) if args.rig else default_rig()
    if len(args.camera) != len(rig.cameras):  # a usage error, as in ocusim run, before any source is opened
        given = {1: "once", 2: "twice"}.get(len(args.camera), f"{len(args.camera)} times")
        raise CliError(f"--camera given {given}: give it {len(rig.cameras)} times, one per camera of the rig"
                       + (f" ({args.rig})" if args.rig else ""), EXIT_USAGE)
    sources = CameraSources(args.camera, [c.imagersize for c in rig.cameras], tolerance)
    try:
        # the first frames read and checked (their size against the camera models) before the output is touched: a
        # source that cannot serve leaves no file, and an existing one as it was
        sources.check_first()
        if args.camera_hz is not None:
            hz, rate = args.camera_hz, "--camera-hz"
        else:
            hz, rate = sources.rate_hz or 30.0, "the sources' rate" if sources.rate_hz else "the default rate"
            check_number(f"{rate} (give --camera-hz)", hz, range_of(LoopConfig, "camera_hz"), code=1)
        check_exposures(args, hz, rate)
        sources.set_rate(hz)  # an image sequence's frames stamped at it
        # raw frames as from the twin: at frame 0 and every [demo] images_every_s (1 s) unless --images-every
        images_every_s = DemoConfig().images_every_s if args.images_every is None else args.images_every
        every = max(1, round(images_every_s * hz)) if images_every_s else 0
        loop = Loop(max(1000, math.ceil(hz)))
        stage = LiveCameraStage(sources, every, args.frames)
        loop.add(stage, hz)
        writer = open_recording(args.out, rig, stamp(argv))
    except OSError as e:
        sources.close()
        raise output_error(e, args.out) from e
    except BaseException:
        sources.close()
        raise
    recorder = RecorderStage(writer)
    loop.add(recorder, hz)
    duration = args.duration or (args.frames / hz if args.frames else MAX_DURATION_S)
    with Progress(SpinnerColumn(), TextColumn("recording: {task.completed} exposures"), console=console,
                  disable=no_bar(console, args.quiet), transient=True) as bar:
        task = bar.add_task("record", total=None)
        sim = SimState()
        try:
            result = Session(loop, sim, mode="record", source="cameras").run(
                duration + 0.5 / hz, lambda done, total: bar.update(task, completed=sim.exposures))
        except OSError as e:
            raise output_error(e, args.out) from e
    st = sources.stats
    console.print(f"{plural(recorder.frames, 'exposure')} -> {args.out}; {plural(st.read, 'set')} read, "
                  f"{st.out_of_sync} dropped out of "
                  f"sync (worst spread {st.worst_spread_ms:.2f} ms, tolerance {tolerance:g} ms)")
    if sources.ended is not None:
        console.print(f"ended: {sources.ended}", markup=False, highlight=False, soft_wrap=True)
    if st.read and st.synced == 0:
        raise CliError(f"no exposure set was in sync within {tolerance:g} ms: the cameras are not synchronised")
    return _say_stop(console, result.stopped_by, result.simulated_s, args.out, result.stop_sender)
