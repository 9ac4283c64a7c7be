"""The ``ocusim`` command line. Arguments are parsed before anything heavy is imported, so ``--help`` is instant."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

VERSION = "0.1.0"

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class CliError(Exception):
    """An error to print as one line, with the exit code to leave with."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ocusim",
        description="ocusim: an open-source eye-surgery training simulator (vitrectomy with optical tracking, "
                    "retinal laser photocoagulation). Lengths in mm, times in s, rig frame unless said.",
    )
    p.add_argument("--version", action="version", version=f"ocusim {VERSION}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser("demo", help="run a scripted maneuver through the simulator and record it",
                          description="Run a scripted maneuver (default: peel) through everything that exists - "
                                      "the virtual rig and its three cameras - and record an LED stream "
                                      "(OUT/stream.mcap). Ctrl-C stops early and keeps a readable file.")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    demo.add_argument("--maneuver", help="built-in maneuver (peel, navigate) or a maneuver TOML file")
    demo.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the maneuver's 5 s)")
    demo.add_argument("--seed", type=int, help="seed of tremor and sensor noise (default 0)")
    demo.add_argument("--images-every", type=float, metavar="S",
                      help="write raw camera frames at frame 0 and every S seconds (0: none; default 1)")
    demo.add_argument("--rig", type=Path, help="rig.toml to use instead of the built-in rig")
    demo.add_argument("--config", type=Path, help="configuration TOML ([loop], [demo], [sensor], rig)")
    demo.add_argument("--device", choices=["cpu", "cuda"], help="Warp device of the tissue physics (default cpu)")
    demo.add_argument("--no-render", action="store_true", help="skip the microscope view (no video, no PNGs)")
    demo.add_argument("--window", nargs="?", const="side_by_side", choices=["side_by_side", "two"],
                      help="show the microscope view live: one window, the pair side by side (default), or two "
                           "windows, one an eye, for a stereo viewer; needs a display; runs in real time; closing "
                           "the window ends the run")
    demo.add_argument("--realtime", action="store_true",
                      help="hold simulated time to the wall clock (default: as fast as the machine goes)")
    demo.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")

    record = sub.add_parser("record", help="record an LED stream from the virtual rig",
                            description="Record an LED stream (MCAP, the contract of DESIGN.md) from the virtual "
                                        "rig running a maneuver: spots of every exposure, raw frames every "
                                        "--images-every seconds, and the ground truth.")
    record.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    record.add_argument("--maneuver", help="built-in maneuver (peel, navigate) or a maneuver TOML file")
    record.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the maneuver's)")
    record.add_argument("--seed", type=int, help="seed of tremor and sensor noise (default 0)")
    record.add_argument("--images-every", type=float, metavar="S", help="raw frames every S seconds (0: none)")
    record.add_argument("--spurious", type=float, metavar="N", help="mean spurious spots (reflections) per camera "
                                                                      "and exposure (default 0)")
    record.add_argument("--rig", type=Path, help="rig.toml to use instead of the built-in rig")
    record.add_argument("--config", type=Path, help="configuration TOML")
    record.add_argument("--camera", action="append", metavar="SRC",
                        help="record live from OpenCV capture sources instead, one per camera in order (a device "
                             "number or a video file); needs --rig unless the built-in rig's models fit")
    record.add_argument("--frames", type=int, metavar="N", help="with --camera: stop after N exposures")
    record.add_argument("--sync-tolerance", type=float, default=1.0, metavar="MS",
                        help="with --camera: largest spread of capture times in one exposure set (default 1 ms)")
    record.add_argument("--quiet", action="store_true", help="no progress bar")

    replay = sub.add_parser("replay", help="replay a recorded LED stream through the tracker",
                            description="Replay an LED stream through the tracker and write one record per "
                                        "exposure (DESIGN.md, Replay output) to OUT.jsonl, or as channels to "
                                        "OUT.mcap. With /truth/leds in the stream, print the error against it. A "
                                        "damaged stream replays every readable frame, then names where it broke "
                                        "and exits 1.")
    replay.add_argument("stream", type=Path, help="the .mcap LED stream")
    replay.add_argument("--out", type=Path, help="OUT.jsonl or OUT.mcap")
    replay.add_argument("--rig", type=Path, help="rig.toml with camera models (for streams without attachments)")
    replay.add_argument("--smooth", action="store_true",
                        help="smooth the LED positions with a One-Euro filter (adds latency: see README)")
    replay.add_argument("--smooth-cutoff", type=float, default=5.0, metavar="HZ", help="One-Euro min cutoff (5 Hz)")
    replay.add_argument("--smooth-beta", type=float, default=0.5, metavar="B", help="One-Euro beta (0.5 Hz per mm/s)")
    replay.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    replay.add_argument("--quiet", action="store_true", help="no progress bar")

    bench = sub.add_parser("bench", help="benchmarks, printing JSON",
                           description="Run a benchmark: a readable table on stderr, one JSON object as the last "
                                       "line of stdout (DESIGN.md, Benchmark output).")
    bench.add_argument("name", choices=["tracking", "membrane", "render"], help="what to measure")
    bench.add_argument("--quick", action="store_true", help="the smallest sizes (under a minute)")
    bench.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="device for the batch paths")

    from ocusim import calibrate_cmd

    calibrate_cmd.add_parser(sub)

    stream = sub.add_parser("stream", help="inspect LED streams (MCAP)", description="Inspect LED streams.")
    ssub = stream.add_subparsers(dest="stream_command", metavar="ACTION")
    info = ssub.add_parser("info", help="what a stream holds: cameras, frames, duration, channels",
                           description="Print what an LED stream holds: cameras, frames, duration, channels with "
                                       "message counts, attachments, and where a damaged file breaks.")
    info.add_argument("file", type=Path, help="the .mcap file")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")

    rig = sub.add_parser("rig", help="the rig description", description="Work with rig descriptions.")
    rsub = rig.add_subparsers(dest="rig_command", metavar="ACTION")
    export = rsub.add_parser("export", help="write the built-in rig.toml and camera models",
                             description="Write the built-in rig.toml and its three mrcal camera models into DIR.")
    export.add_argument("dir", type=Path, help="output folder")
    export.add_argument("--force", action="store_true", help="overwrite an existing rig.toml")
    check = rsub.add_parser("check", help="load a rig.toml and its camera models, and report",
                            description="Load and check a rig.toml and the camera models it names.")
    check.add_argument("file", type=Path, help="the rig.toml")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 ok, 1 error, 2 usage, 130 interrupted)."""
    argv = sys.argv[1:] if argv is None else argv
    parser = _parser()
    args = parser.parse_args(argv)
    handlers = {"demo": _demo, "record": _record, "replay": _replay, "bench": _bench, "stream": _stream, "rig": _rig,
                "calibrate": _calibrate}
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return handlers[args.command](args, parser, argv)
    except CliError as e:
        print(f"ocusim: error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        print("ocusim: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _known_errors() -> tuple[type[Exception], ...]:
    from mechanical.gimbal import GimbalError
    from mechanical.instruments import PoseError
    from mechanical.maneuvers import ManeuverError
    from mechanical.rig import RigError
    from ocusim.config import ConfigError
    from ocusim.membrane_stage import MembraneStageError
    from render.sinks import WindowError
    from tracking.stream import StreamError

    return RigError, ManeuverError, ConfigError, StreamError, GimbalError, PoseError, MembraneStageError, WindowError


def _stamp(argv: list[str]) -> dict[str, str]:
    return {"command": shlex.join(["ocusim", *argv]), "version": VERSION}


def _demo(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    from rich.console import Console

    from ocusim.demo import run_demo

    console = Console(stderr=True)
    try:
        config = _run_config(args)
        stamp = _stamp(argv) | {"seed": str(config.demo.seed)}
        with _sim_progress(console, args.quiet) as bar:
            task = bar.add_task(config.demo.maneuver, total=config.demo.duration_s)
            result = run_demo(config, args.out, stamp, lambda done, total: bar.update(task, completed=done))
    except _known_errors() as e:
        raise CliError(str(e)) from e
    summary = {
        "stream": str(result.stream), "maneuver": result.maneuver, "simulated_s": round(result.simulated_s, 6),
        "frames": result.frames, "wall_s": round(result.wall_s, 3), "interrupted": result.interrupted,
        "stopped_by": result.stopped_by,
        "stages": [{"stage": t.name, "rate_hz": t.rate_hz, "calls": t.calls, "mean_ms": round(t.mean_ms, 4),
                    "max_ms": round(1000 * t.max_s, 3), "total_s": round(t.total_s, 3)} for t in result.timings],
        "visible_frames": result.visible_counts,
        "tracking": result.tracking,
        "tissue": result.tissue,
        "poses": str(args.out / "poses.jsonl"),
        "video": None if result.video is None else str(result.video),
        "snapshots": [str(p) for p in result.snapshots or []],
        "window": result.window,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        _print_demo(console, summary)
    if result.stopped_by == "window closed":
        console.print(f"window closed after {result.simulated_s:.3f} s simulated; "
                      f"{result.frames} frames kept in {result.stream}")
        return 0
    if result.stopped_by and result.stopped_by.startswith("window lost"):
        console.print(f"[red]{result.stopped_by}[/] after {result.simulated_s:.3f} s simulated; "
                      f"{result.frames} frames kept in {result.stream}")
        return 1
    if result.interrupted:
        console.print(f"[yellow]interrupted[/] after {result.simulated_s:.3f} s simulated; "
                      f"{result.frames} frames kept in {result.stream}")
        return EXIT_INTERRUPTED
    return 0


def _run_config(args: argparse.Namespace):
    from ocusim.config import apply, load_config

    config = load_config(args.config)
    overrides: dict = {"demo": {}}
    for key, value in (("maneuver", args.maneuver), ("duration_s", args.duration), ("seed", args.seed),
                       ("images_every_s", args.images_every)):
        if value is not None:
            overrides["demo"][key] = value
    if getattr(args, "spurious", None) is not None:
        overrides["sensor"] = {"spurious_per_frame": args.spurious}
    if args.rig is not None:
        overrides["rig"] = str(args.rig)
    if getattr(args, "device", None) is not None:
        overrides["device"] = args.device
    if getattr(args, "realtime", False):
        overrides["demo"]["realtime"] = True
    if getattr(args, "no_render", False):
        if getattr(args, "window", None):
            raise CliError("--window with --no-render: the window shows the render", EXIT_USAGE)
        overrides["render"] = {"enabled": False}
    elif getattr(args, "window", None):
        overrides["render"] = {"window": args.window}
    config = apply(config, overrides, "command line")
    if config.render.window and not config.render.enabled:
        raise CliError(f"a window ({config.render.window}) shows the render, which is off ([render] enabled = "
                       "false)", EXIT_USAGE)
    if not config.demo.duration_s > 0:
        raise CliError(f"--duration {config.demo.duration_s}: must be > 0", EXIT_USAGE)
    return config


def _sim_progress(console, quiet: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(),
                    TextColumn("{task.completed:.2f}/{task.total:.2f} s simulated"), TimeRemainingColumn(),
                    console=console, disable=quiet, transient=True)


def _record(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    from rich.console import Console

    from ocusim.demo import run_demo

    console = Console(stderr=True)
    if args.out.suffix != ".mcap":
        raise CliError(f"--out {args.out}: an LED stream is an .mcap file", EXIT_USAGE)
    if args.camera:
        return _record_live(args, argv, console)
    try:
        config = _run_config(args)
        stamp = _stamp(argv) | {"seed": str(config.demo.seed)}
        with _sim_progress(console, args.quiet) as bar:
            task = bar.add_task(f"record {config.demo.maneuver}", total=config.demo.duration_s)
            result = run_demo(config, args.out.parent, stamp, lambda done, total: bar.update(task, completed=done),
                              track=False, stream_name=args.out.name)
    except _known_errors() as e:
        raise CliError(str(e)) from e
    console.print(f"{result.frames} exposures of {len(result.visible_counts.get('eye_a', []))} cameras, "
                  f"{result.simulated_s:.3f} s -> {result.stream}")
    return EXIT_INTERRUPTED if result.interrupted else 0


def _calibrate(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    from ocusim import calibrate_cmd

    return calibrate_cmd.run(args)


def _record_live(args: argparse.Namespace, argv: list[str], console) -> int:
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from mechanical.rig import default_rig, load_rig
    from tracking.live import CameraSources, CaptureError, record_live

    try:
        rig = load_rig(args.rig) if args.rig else default_rig()
        sources = CameraSources(args.camera, [c.imagersize for c in rig.cameras], args.sync_tolerance)
    except (CaptureError, *_known_errors()) as e:
        raise CliError(str(e)) from e
    every = 0 if not args.images_every else max(int(args.images_every), 1)
    try:
        with Progress(SpinnerColumn(), TextColumn("recording: {task.completed} exposures"), console=console,
                      disable=args.quiet, transient=True) as bar:
            task = bar.add_task("record", total=None)
            n = record_live(sources, rig, args.out, _stamp(argv), args.frames, every,
                            progress=lambda k: bar.update(task, completed=k))
    except CaptureError as e:
        raise CliError(str(e)) from e
    finally:
        sources.close()
    st = sources.stats
    console.print(f"{n} exposures -> {args.out}; {st.read} sets read, {st.out_of_sync} dropped out of sync "
                  f"(worst spread {st.worst_spread_ms:.2f} ms, tolerance {args.sync_tolerance} ms)")
    if st.read and st.synced == 0:
        raise CliError(f"no exposure set was in sync within {args.sync_tolerance} ms: the cameras are not "
                       "synchronised")
    return 0


def _replay(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from tracking.replay import replay

    console = Console(stderr=True)
    try:
        with Progress(SpinnerColumn(), TextColumn("replay {task.completed} frames"), console=console,
                      disable=args.quiet, transient=True) as bar:
            task = bar.add_task("replay", total=None)
            smoothing = {"min_cutoff_hz": args.smooth_cutoff, "beta": args.smooth_beta} if args.smooth else None
            result = replay(args.stream, args.out, args.rig, _stamp(argv),
                            progress=lambda n: bar.update(task, completed=n), smoothing=smoothing)
    except _known_errors() as e:
        raise CliError(str(e)) from e
    summary = {"stream": str(args.stream), "out": None if args.out is None else str(args.out),
               "frames": result.frames, "last_frame": result.last_frame, "truth": result.truth,
               "rejected_spots": result.rejected_spots, "unmatched_spots": result.unmatched_spots,
               "missing_camera_frames": result.missing_camera_frames, "untracked_frames": result.untracked,
               "broken_at_byte": result.broken_at_byte, "error": result.error}
    if args.json:
        print(json.dumps(summary))
    else:
        console.print(f"replayed {result.frames} frames of {args.stream}"
                      + (f" -> {args.out}" if args.out else ""))
        console.print(f"spots rejected (non-finite or outside the image): {result.rejected_spots}; unmatched "
                      f"(reflections, noise): {result.unmatched_spots}; camera messages missing: "
                      f"{result.missing_camera_frames}; frames with an LED seen by no camera: "
                      + ", ".join(f"{k} {v}" for k, v in result.untracked.items()))
        if result.truth:
            _print_truth(console, result.truth)
    if result.broken_at_byte is not None:
        print(f"ocusim: error: {args.stream}: broken at byte {result.broken_at_byte} after frame "
              f"{result.last_frame} ({result.error}); the {result.frames} frames before it were replayed",
              file=sys.stderr)
        return 1
    return 0


def _print_truth(console, truth: dict) -> None:
    from rich.table import Table

    table = Table(title=f"error against the truth ({truth['frames']} frames, every LED tracked in "
                        f"{100 * truth['all_tracked_share']:.2f} %)", title_justify="left")
    for col in ("LED", "RMS in-plane mm", "RMS depth mm", "tracked frames"):
        table.add_column(col, justify="left" if col == "LED" else "right")
    for name, e in truth["leds"].items():
        table.add_row(name, "-" if e["rms_inplane_mm"] is None else f"{e['rms_inplane_mm']:.4f}",
                      "-" if e["rms_depth_mm"] is None else f"{e['rms_depth_mm']:.4f}", str(e["tracked_frames"]))
    console.print(table)


def _bench(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    from rich.console import Console
    from rich.table import Table

    from ocusim import bench

    console = Console(stderr=True, width=150)
    report = bench.run(args.name, quick=args.quick, device=args.device,
                       log=lambda msg: console.print(f"[dim]{msg}[/]"))
    table = Table(title=f"bench {report['benchmark']} ({report['machine']}, {report['device']})",
                  title_justify="left")
    for col in ("case", "metric", "value", "unit", "target", "ok"):
        table.add_column(col, justify="left" if col in ("case", "metric") else "right")
    for r in report["results"]:
        ok = "" if r.get("target") is None else ("yes" if bench.meets(r) else "NO")
        table.add_row(r["case"], r["metric"], f"{r['value']:.4g}", r["unit"],
                      "" if r.get("target") is None else f"{r['target']:g}", ok)
    console.print(table)
    print(json.dumps(report))
    return 0


def _print_demo(console, s: dict) -> None:
    from rich.table import Table

    console.print(f"[bold]{s['maneuver']}[/]: {s['simulated_s']:.3f} s simulated in {s['wall_s']:.2f} s wall, "
                  f"{s['frames']} camera frames -> {s['stream']}")
    table = Table(title="stages", title_justify="left")
    for col in ("stage", "rate Hz", "calls", "mean ms", "max ms", "total s"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for st in s["stages"]:
        table.add_row(st["stage"], f"{st['rate_hz']:g}", str(st["calls"]), f"{st['mean_ms']:.3f}",
                      f"{st['max_ms']:.2f}", f"{st['total_s']:.2f}")
    console.print(table)
    vis = Table(title="frames in which each camera saw each LED", title_justify="left")
    vis.add_column("LED")
    n = len(next(iter(s["visible_frames"].values()), []))
    for i in range(n):
        vis.add_column(f"cam {i}", justify="right")
    for name, counts in s["visible_frames"].items():
        vis.add_row(name, *(str(c) for c in counts))
    console.print(vis)
    if s.get("tracking"):
        _print_truth(console, s["tracking"])
        console.print(f"tracked poses -> {s['poses']}")
    if s.get("video") or s.get("snapshots"):
        console.print(f"microscope view -> {s['video'] or '(no video)'}; snapshots: {', '.join(s['snapshots'])}")
    if s.get("window"):
        w = s["window"]
        console.print(f"window ({w['mode']}): {w['shown']} frames shown, {w['dropped']} skipped while it was busy")
    if s.get("tissue"):
        t = s["tissue"]
        console.print(f"membrane: {t['nodes']} nodes, {t['triangles']} intact triangles, "
                      f"{100 * t['detached_share']:.1f} % peeled off, {t['grasped_nodes']} nodes in the forceps, "
                      f"{t['torn_springs']} springs torn; tip on the retina {1000 * t['contact_force_n']:.2f} mN")


def _stream(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    if args.stream_command != "info":
        parser.parse_args(["stream", "--help"])
    from tracking.stream import StreamError, stream_info

    try:
        info = stream_info(args.file)
    except StreamError as e:
        raise CliError(str(e)) from e
    if args.json:
        print(json.dumps(info))
    else:
        _print_info(info)
    if not info["complete"]:
        print(f"ocusim: error: {info['file']}: damaged at byte {info['broken_at_byte']} ({info['error']}); "
              "everything before it is listed above", file=sys.stderr)
        return 1
    return 0


def _print_info(info: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]{info['file']}[/] ({info['bytes']:,} bytes)")
    stamp = info["metadata"].get("ocusim", {})
    if stamp:
        console.print(f"made by: {stamp.get('command', '?')} (ocusim {stamp.get('version', '?')})")
    console.print(f"cameras: {', '.join(map(str, info['cameras'])) or 'none'}; frames: {info['frames']} "
                  f"(per camera {info['frames_per_camera']}); duration: {info['duration_s']:.3f} s")
    table = Table(title="channels", title_justify="left")
    for col in ("topic", "messages", "first s", "last s"):
        table.add_column(col, justify="left" if col == "topic" else "right")
    for topic, c in info["channels"].items():
        table.add_row(topic, str(c["messages"]), "-" if c["first_s"] is None else f"{c['first_s']:.4f}",
                      "-" if c["last_s"] is None else f"{c['last_s']:.4f}")
    console.print(table)
    console.print("attachments: " + (", ".join(f"{k} ({v:,} B)" for k, v in info["attachments"].items()) or "none"))


def _rig(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    from mechanical.rig import RigError, default_rig, load_rig

    if args.rig_command == "export":
        target = args.dir / "rig.toml"
        if target.exists() and not args.force:
            raise CliError(f"{target} exists; pass --force to overwrite it")
        path = default_rig().save(args.dir)
        print(path)
        for i in range(3):
            print(args.dir / "cameras" / f"{i}.cameramodel")
        return 0
    if args.rig_command == "check":
        try:
            rig = load_rig(args.file)
        except RigError as e:
            raise CliError(str(e)) from e
        cams = ", ".join(f"{c.name} {c.imagersize[0]}x{c.imagersize[1]} {c.model.intrinsics()[0]}"
                         for c in rig.cameras)
        print(f"{args.file}: ok: eye radius {rig.eye_radius_mm} mm, {len(rig.cameras)} cameras ({cams}), "
              f"instruments {', '.join(rig.instruments)}")
        return 0
    parser.parse_args(["rig", "--help"])
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
