"""``ocusim demo``: the vitrectomy mode on a scripted maneuver (or a recorded stream), recorded, with the view."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mechanical.settings import plural
from ocusim.commands.common import (
    EXIT_USAGE,
    CliError,
    add_run_options,
    check_exposures,
    check_input_file,
    check_output,
    check_run_options,
    cuda_device_count,
    exit_code_for,
    input_files,
    output_error,
    print_stages,
    print_truth,
    run_config,
    sim_progress,
    stage_rows,
    stamp,
)

__all__ = ["add_parser", "run"]

# What a demo writes in its --out folder (an input there under one of these names would be written over).
DEMO_WRITES = ("stream.mcap", "poses.jsonl", "stereo.mkv", "*.png")


def add_parser(sub) -> None:
    """Register ``ocusim demo``."""
    demo = sub.add_parser("demo", help="run a scripted maneuver (or a recording) through the simulator and record it",
                          description="Run the vitrectomy mode - tracking, the membrane, the microscope view - on a "
                                      "scripted maneuver of the virtual rig (default: peel), or on a recorded stream "
                                      "(--source), and record it (OUT/stream.mcap with /controls and /events, "
                                      "OUT/poses.jsonl, OUT/stereo.mkv, snapshots). Ctrl-C, SIGTERM or SIGHUP stop "
                                      "early and keep complete, readable files.")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), metavar="DIR",
                      help="output folder (default: out/demo); it must be empty or new unless --force")
    demo.add_argument("--force", action="store_true", help="write into an --out folder that holds files already "
                                                           "(the run's own files are overwritten)")
    demo.add_argument("--source", type=Path, metavar="STREAM.mcap",
                      help="run from a recorded LED stream or session instead of the virtual rig (its rig, rate "
                           "and controls; its whole length unless --duration)")
    add_run_options(demo, "simulated seconds (default: the configuration's [demo] duration_s, 5 s, whatever the "
                          "maneuver's length: a maneuver holds its last pose after its end; the whole --source; "
                          "with --mode photocoagulation, the exercise's length)")
    demo.add_argument("--device", choices=["cpu", "cuda"], help="Warp device of the tissue physics (default cpu)")
    demo.add_argument("--no-render", action="store_true", help="skip the microscope view (no video, no PNGs)")
    demo.add_argument("--window", nargs="?", const="side_by_side", choices=["side_by_side", "two"],
                      help="show the microscope view live: one window, the pair side by side (default), or two "
                           "windows, one an eye, for a stereo viewer; needs a display; runs in real time; closing "
                           "the window ends the run")
    demo.add_argument("--realtime", action="store_true",
                      help="hold simulated time to the wall clock (default: as fast as the machine goes)")
    demo.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    demo.add_argument("--mode", choices=["vitrectomy", "photocoagulation"], default="vitrectomy",
                      help="which simulator: vitrectomy (default) or photocoagulation (the slit-lamp laser: a "
                           "scripted barrage of the exercise, its shots and score as events)")
    demo.add_argument("--exercise", type=Path, metavar="EXERCISE.toml",
                      help="with --mode photocoagulation: the exercise file (default: the built-in barrage and PRP)")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim demo``; the exit code (0, 1 a lost window or a broken source, 129/130/143 a signal)."""
    from ocusim.interrupts import relay_sigint

    # first, before numpy's threads start: mrcal's calls reset SIGINT to its default while they run
    with relay_sigint():
        return _run(args, argv)


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    from rich.console import Console

    from ocusim.demo import run_demo

    console = Console(stderr=True)
    if args.mode == "photocoagulation":
        return _photocoagulation(args, argv, console)
    if args.exercise is not None:
        raise CliError("--exercise needs --mode photocoagulation", EXIT_USAGE)
    if args.source is not None and args.maneuver is not None:
        raise CliError("--source with --maneuver: a recorded stream is its own maneuver", EXIT_USAGE)
    check_input_file("--source", args.source)
    if args.source is not None and (args.duration is not None or args.images_every):
        check_run_options(args)  # the options' ranges first (exit 2), as run_config checks them
        _check_source_exposures(args)
    config = run_config(args)
    cuda_device_count()  # Warp started quietly before the membrane needs it (see its docstring)
    st = stamp(argv) | {"seed": str(config.demo.seed)}
    label = config.demo.maneuver if args.source is None else args.source.name
    with sim_progress(console, args.quiet) as bar:
        task = bar.add_task(label, total=config.demo.duration_s)

        def progress(done: float, total: float) -> None:
            bar.update(task, completed=done, total=total)

        try:
            result = run_demo(config, args.out, st, progress, source=args.source, duration_s=args.duration,
                              check_outputs=lambda: check_output(args.out, args.force, "--out", folder=True,
                                                                 inputs=input_files(args), writes=DEMO_WRITES))
        except OSError as e:
            raise output_error(e, args.out) from e
    summary = summarise(result)
    if args.json:
        print(json.dumps(summary))
    else:
        _print(console, summary)
    return report_end(console, result)


def _check_source_exposures(args: argparse.Namespace) -> None:
    """``--duration`` with ``--source`` covers one of the stream's exposures at least, and ``--images-every`` (when
    not 0) is one of them or more (at the stream's own rate, which the run takes whatever ``[loop] camera_hz``
    says), refused before any work (exit 1) as they are against the configured rate without ``--source``. A stream
    whose rate cannot be read here passes: the run names what is wrong with it."""
    hz = _source_rate(args.source, min(v for v in (args.duration, args.images_every) if v))
    if hz is not None:  # exit 1, as where a file sets the rate (check_exposures): the recording is in it as well
        check_exposures(args, hz, f"the rate of --source {args.source}", code=1)


def _source_rate(path: Path, shortest_s: float) -> float | None:
    """The exposure rate of a recorded stream, Hz, as the run reads it (``ocusim.stages.recorded.RecordedStream``:
    frames over time, first to last exposure), or None where it cannot be read (fewer than two exposures, not a
    stream). Only the first two exposures are read unless ``shortest_s`` (the shortest of the times to check against
    one exposure) comes near one exposure at their rate."""
    from ocusim.recording import SESSION_CHECKS
    from tracking.stream import ScanResult, StreamError, scan_stream, stream_info

    first: tuple[str, int, float] | None = None
    rough = None
    messages = scan_stream(path, ScanResult(), SESSION_CHECKS)
    try:
        for topic, t, msg in messages:
            if not (topic.startswith("/cameras/") and topic.endswith("/spots")):
                continue
            if first is None:
                first = (topic, int(msg["frame"]), float(t))
            elif topic == first[0] and float(t) > first[2]:
                rough = (int(msg["frame"]) - first[1]) / (float(t) - first[2])
                break
    except (StreamError, OSError, ValueError):
        return None
    finally:
        messages.close()
    if rough is None or rough <= 0:
        return None
    if shortest_s >= 4.0 / rough:  # clear of one exposure whatever the capture times' jitter: no need to read more
        return rough
    try:  # near the limit: the rate exactly as the run will take it
        hz = stream_info(path, SESSION_CHECKS)["camera_hz"]
    except (StreamError, OSError, ValueError):
        return None
    return None if not hz else round(hz, 6)


def _photocoagulation(args: argparse.Namespace, argv: list[str], console) -> int:
    """``ocusim demo --mode photocoagulation``: the exercise's scripted barrage, recorded."""
    from rich.markup import escape

    from ocusim.laser_script import configured_laser_note
    from ocusim.live_photocoagulation import initial_settings
    from ocusim.modes.photocoagulation import run_demo

    for option, value in (("--source", args.source), ("--maneuver", args.maneuver), ("--window", args.window)):
        if value is not None:
            raise CliError(f"{option} with --mode photocoagulation: that mode runs an exercise's script", EXIT_USAGE)
    if args.images_every is not None:
        raise CliError("--images-every with --mode photocoagulation: the slit lamp has no tracking cameras to record",
                       EXIT_USAGE)
    check_input_file("--exercise", args.exercise)
    config = run_config(args)
    initial_settings(config)  # a [controls] laser setting the slit lamp cannot take is refused, as in a run
    note = configured_laser_note(config)
    st = stamp(argv) | {"seed": str(config.demo.seed), "mode": "photocoagulation"}  # as a live run's session says
    with sim_progress(console, args.quiet) as bar:
        task = bar.add_task("photocoagulation", total=args.duration or 1.0)

        def progress(done: float, total: float) -> None:
            bar.update(task, completed=done, total=total)

        try:
            result = run_demo(config, args.out, st, args.exercise, args.duration, progress,
                              check_outputs=lambda: check_output(args.out, args.force, "--out", folder=True,
                                                                 inputs=input_files(args), writes=DEMO_WRITES))
        except OSError as e:
            raise output_error(e, args.out) from e
    summary = {"stream": str(result.stream), "mode": "photocoagulation", "exercise": result.exercise,
               "simulated_s": round(result.simulated_s, 6), "wall_s": round(result.wall_s, 3),
               "interrupted": result.interrupted, "stopped_by": result.stopped_by,
               "stages": stage_rows(result.timings),
               "events": result.events, "score": result.score, "notes": [] if note is None else [note]}
    if args.json:
        print(json.dumps(summary))
    else:
        console.print(f"[bold]{result.exercise}[/]: {result.simulated_s:.3f} s simulated in {result.wall_s:.2f} s "
                      f"wall -> {result.stream}")
        for t in summary["stages"]:
            console.print(f"  {t['stage']:<10} {t['calls']:>7} calls, mean {t['mean_ms']:.3f} ms, "
                          f"max {t['max_ms']:.2f} ms")
        console.print("events: " + ", ".join(f"{k} {v}" for k, v in result.events.items()))
        if note is not None:
            console.print(f"note: {escape(note)}")
        sc = result.score
        if sc:
            console.print(f"score: {plural(sc['shots'], 'shot')}, {plural(sc['burns'], 'burn')}, grades "
                          + ", ".join(f"{k} {v}" for k, v in sc["grades"].items())
                          + "; forbidden " + ", ".join(f"{k} {v}" for k, v in sc["forbidden"].items())
                          + "; no burn " + ", ".join(f"{k} {v}" for k, v in sc["no_burn"].items()))
            for tg in sc["targets"]:
                ring = "" if tg["ring_distance_mm_mean"] is None else \
                    f", {tg['ring_distance_mm_mean']:.3f} mm from the ring"
                console.print(f"  {tg['name']} ({tg['kind']}): {plural(tg['burns'], 'burn')}, coverage "
                              f"{100 * tg['coverage']:.1f} %{ring}")
    return report_end(console, _Ended(result))


class _Ended:
    """What :func:`report_end` reads of a photocoagulation run."""

    def __init__(self, result):
        self.stopped_by, self.simulated_s, self.stream = result.stopped_by, result.simulated_s, result.stream
        self.frames = 0


def summarise(result) -> dict:
    """The run's summary as plain JSON (what ``--json`` prints)."""
    return {
        "stream": str(result.stream), "maneuver": result.maneuver, "source": result.source,
        "simulated_s": round(result.simulated_s, 6), "frames": result.frames, "wall_s": round(result.wall_s, 3),
        "interrupted": result.interrupted, "stopped_by": result.stopped_by,
        "stages": stage_rows(result.timings),
        "visible_frames": result.visible_counts,
        "tracking": result.tracking,
        "tissue": result.tissue,
        "events": result.events,
        "poses": None if result.poses is None else str(result.poses),
        "video": None if result.video is None else str(result.video),
        "snapshots": [str(p) for p in result.snapshots or []],
        "window": result.window,
        "notes": result.notes or [],
    }


def report_end(console, result) -> int:
    """Say how a run ended when it did not run to its end; the exit code."""
    code = exit_code_for(result.stopped_by)
    if result.stopped_by is None:
        return code
    from rich.markup import escape

    from ocusim.interrupts import sender_of, stop_phrase
    from ocusim.session import signal_of

    kept = escape(f"after {result.simulated_s:.3f} s simulated; {plural(result.frames, 'frame')} kept in "
                  f"{result.stream}")
    signum = signal_of(result.stopped_by)
    if result.stopped_by == "window closed":
        console.print(f"window closed {kept}", soft_wrap=True)
    elif signum is not None:  # the signal and, where known, its sender, as ocusim run and record say them
        sender = getattr(result, "stop_sender", None) or sender_of(signum)
        console.print(f"[yellow]{escape(stop_phrase(signum, sender))}[/] {kept}", soft_wrap=True)
    elif code == 1:
        console.print(f"[red]{escape(result.stopped_by)}[/] {kept}", soft_wrap=True)
    else:
        console.print(f"[yellow]stopped ({escape(result.stopped_by)})[/] {kept}", soft_wrap=True)
    return code


def _print(console, s: dict) -> None:
    from rich.table import Table

    console.print(f"[bold]{s['maneuver']}[/]: {s['simulated_s']:.3f} s simulated in {s['wall_s']:.2f} s wall, "
                  f"{s['frames']} camera frames -> {s['stream']}")
    for note in s["notes"]:
        console.print(f"note: {note}")
    print_stages(console, s["stages"])
    if s["visible_frames"]:
        vis = Table(title="frames in which each camera saw each LED", title_justify="left")
        vis.add_column("LED")
        n = len(next(iter(s["visible_frames"].values()), []))
        for i in range(n):
            vis.add_column(f"cam {i}", justify="right")
        for name, counts in s["visible_frames"].items():
            vis.add_row(name, *(str(c) for c in counts))
        console.print(vis)
    if s.get("tracking"):
        print_truth(console, s["tracking"])
    if s.get("poses"):
        console.print(f"tracked poses -> {s['poses']}")
    if s.get("video") or s.get("snapshots"):
        console.print(f"microscope view -> {s['video'] or '(no video)'}; snapshots: "
                      f"{', '.join(s['snapshots']) or '(none: no snapshot time within the run)'}")
    if s.get("window"):
        w = s["window"]
        console.print(f"window ({w['mode']}): {plural(w['shown'], 'frame')} shown, {w['dropped']} skipped while it "
                      "was busy")
    if s.get("tissue"):
        t = s["tissue"]
        console.print(f"membrane: {plural(t['nodes'], 'node')}, {plural(t['triangles'], 'intact triangle')}, "
                      f"{100 * t['detached_share']:.1f} % peeled off, {plural(t['grasped_nodes'], 'node')} in the "
                      f"forceps, {plural(t['torn_springs'], 'spring')} torn; tip on the retina "
                      f"{1000 * t['contact_force_n']:.2f} mN")
        if t.get("vitreous"):
            g = t["vitreous"]
            console.print(f"vitreous: {plural(g['elements'], 'element')} left, {g['stained_elements']} of them "
                          f"stained, {g['removed_volume_mm3']:.2f} mm³ removed, "
                          f"{plural(g['retinal_breaks'], 'retinal break')}, "
                          f"{plural(g['coupled_nodes'], 'membrane node')} carried")
    if s.get("events"):
        console.print("events: " + ", ".join(f"{k} {v}" for k, v in s["events"].items()))
