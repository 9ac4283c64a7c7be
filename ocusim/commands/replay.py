"""``ocusim replay``: a recorded LED stream through the tracker, to JSONL or MCAP."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mechanical.settings import plural
from ocusim.commands.common import no_bar, print_truth, stamp

__all__ = ["add_parser", "run"]

# The One-Euro filter's defaults (``tracking.filter.OneEuro``), used with --smooth.
SMOOTH_CUTOFF_HZ = 5.0
SMOOTH_BETA = 0.5
# --expect's defaults (``tracking.expect``'s, which a test holds them to): not imported from there, as its numpy
# would start its threads before the signal relay blocks signals in every thread (and slow every --help).
DEFAULT_TOLERANCE_MM = 1e-3
DEFAULT_TOLERANCE_DEG = 1e-3


def add_parser(sub) -> None:
    """Register ``ocusim replay``."""
    replay = sub.add_parser("replay", help="replay a recorded LED stream through the tracker",
                            description="Replay an LED stream through the tracker and write one record per "
                                        "exposure (DESIGN.md, Replay output) to OUT.jsonl, or as channels to "
                                        "OUT.mcap. With /truth/leds in the stream, print the error against it. A "
                                        "damaged stream replays every frame of every intact chunk, skips and "
                                        "counts malformed messages, then lists each damaged byte range with the "
                                        "frames it held and exits 1; a stream cut off at a chunk's end (a "
                                        "recording that was killed: no footer) replays every frame it holds, "
                                        "says how far it got and exits 1 too. With --expect, compares every "
                                        "exposure with an expected replay output (a replay test: exit 1 on a "
                                        "difference, each named).")
    replay.add_argument("stream", type=Path, help="the .mcap LED stream")
    replay.add_argument("--out", type=Path, metavar="OUT.jsonl|OUT.mcap", help="OUT.jsonl or OUT.mcap")
    replay.add_argument("--force", action="store_true", help="overwrite an existing --out")
    replay.add_argument("--rig", type=Path, metavar="RIG.toml",
                        help="rig.toml with camera models (for streams without attachments)")
    replay.add_argument("--smooth", action="store_true",
                        help="smooth the LED positions with a One-Euro filter (adds latency: see README)")
    replay.add_argument("--smooth-cutoff", type=float, metavar="HZ",
                        help=f"with --smooth: the One-Euro min cutoff, > 0 (default {SMOOTH_CUTOFF_HZ:g} Hz)")
    replay.add_argument("--smooth-beta", type=float, metavar="B",
                        help=f"with --smooth: the One-Euro beta, >= 0 (default {SMOOTH_BETA:g} Hz per mm/s)")
    replay.add_argument("--expect", type=Path, metavar="EXPECTED.jsonl|EXPECTED.mcap",
                        help="compare with this replay output (an earlier replay's --out, or a demo's poses.jsonl): "
                             "every exposure's LEDs, cameras, methods, eye and instruments; exit 1 on a difference")
    replay.add_argument("--tolerance-mm", type=float, metavar="MM",
                        help=f"with --expect: positions and depths this close are equal, >= 0 (default "
                             f"{DEFAULT_TOLERANCE_MM:g} mm; 0: to the bit)")
    replay.add_argument("--tolerance-deg", type=float, metavar="DEG",
                        help=f"with --expect: rotations and axes this close are equal, >= 0 (default "
                             f"{DEFAULT_TOLERANCE_DEG:g}°)")
    replay.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    replay.add_argument("--quiet", action="store_true", help="no progress bar")


def _smoothing(args: argparse.Namespace) -> dict[str, float] | None:
    """The One-Euro parameters of --smooth (None without it), each checked before anything is read or written.

    Raises:
        CliError: --smooth-cutoff or --smooth-beta without --smooth (it would be ignored without a word), or out of
            its range (a cutoff > 0 Hz, a beta >= 0, both finite); exit 2.
    """
    from mechanical.settings import Range
    from ocusim.commands.common import EXIT_USAGE, CliError, check_number

    given = (("--smooth-cutoff", args.smooth_cutoff), ("--smooth-beta", args.smooth_beta))
    if not args.smooth:
        for option, value in given:
            if value is not None:
                raise CliError(f"{option}: only with --smooth", EXIT_USAGE)
        return None
    cutoff = SMOOTH_CUTOFF_HZ if args.smooth_cutoff is None else args.smooth_cutoff
    beta = SMOOTH_BETA if args.smooth_beta is None else args.smooth_beta
    check_number("--smooth-cutoff", cutoff, Range(lo=0.0, lo_open=True, unit="Hz"))
    check_number("--smooth-beta", beta, Range(lo=0.0, unit="Hz per mm/s"))
    return {"min_cutoff_hz": cutoff, "beta": beta}


def _comparison(args: argparse.Namespace):
    """The --expect comparison (None without it), its expected output read and checked before the replay.

    Raises:
        CliError: a tolerance without --expect, or out of its range (>= 0, finite), or an --expect that does not end
            in .jsonl or .mcap (as --out); exit 2.
        ExpectError: an expected output that cannot be read or is not one (the line or message named).
    """
    from mechanical.settings import Range
    from ocusim.commands.common import EXIT_USAGE, CliError, check_number
    from tracking.expect import Comparison, read_expected

    given = (("--tolerance-mm", args.tolerance_mm, "mm"), ("--tolerance-deg", args.tolerance_deg, "°"))
    if args.expect is None:
        for option, value, _ in given:
            if value is not None:
                raise CliError(f"{option}: only with --expect", EXIT_USAGE)
        return None
    for option, value, unit in given:
        if value is not None:
            check_number(option, value, Range(lo=0.0, unit=unit))
    if args.expect.suffix not in (".jsonl", ".mcap"):
        raise CliError(f"--expect {args.expect}: must be replay output, .jsonl or .mcap", EXIT_USAGE)
    expected, fields = read_expected(args.expect)
    return Comparison(expected, fields, str(args.expect),
                      DEFAULT_TOLERANCE_MM if args.tolerance_mm is None else args.tolerance_mm,
                      DEFAULT_TOLERANCE_DEG if args.tolerance_deg is None else args.tolerance_deg)


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim replay``; 1 when the stream was damaged or cut off (after replaying everything before the damage,
    or everything it holds), as ``ocusim stream info`` says of it."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from ocusim.commands.common import CliError, check_output, input_files, output_error
    from ocusim.commands.damage import damage_lines
    from ocusim.recording import SESSION_CHECKS
    from tracking.replay import replay
    from tracking.stream import damage_summary

    smoothing = _smoothing(args)
    if args.out is not None:
        if args.out.suffix not in (".jsonl", ".mcap"):
            raise CliError(f"--out {args.out}: the output must end in .jsonl or .mcap", 2)
        check_output(args.out, args.force, inputs=input_files(args, ("the stream", args.stream),
                                                              ("--expect", args.expect)))
    comparison = _comparison(args)
    console = Console(stderr=True)
    with Progress(SpinnerColumn(), TextColumn("replay {task.completed} frames"), console=console,
                  disable=no_bar(console, args.quiet), transient=True) as bar:
        task = bar.add_task("replay", total=None)
        try:
            result = replay(args.stream, args.out, args.rig, stamp(argv),
                            progress=lambda n: bar.update(task, completed=n), smoothing=smoothing,
                            checks=SESSION_CHECKS, each=None if comparison is None else comparison.add)
        except OSError as e:  # the output's write (a full disk); the stream's read errors are its own
            if args.out is None or (e.filename is not None and Path(e.filename) == args.stream):
                raise
            raise output_error(e, args.out) from e
    summary = {"stream": str(args.stream), "out": None if args.out is None else str(args.out),
               "frames": result.frames, "last_frame": result.last_frame, "truth": result.truth,
               "rejected_spots": result.rejected_spots, "unmatched_spots": result.unmatched_spots,
               "missing_camera_frames": result.missing_camera_frames, "untracked_frames": result.untracked,
               "finished": result.finished, "damage": result.damage_report,
               "bad_messages": [b.to_json() for b in result.bad_messages],
               "broken_at_byte": result.broken_at_byte, "error": result.error}
    compared = None if comparison is None else comparison.finish()
    if compared is not None:
        summary["expect"] = compared.to_json()
    if args.json:
        print(json.dumps(summary))
    else:
        console.print(f"replayed {plural(result.frames, 'frame')} of {args.stream}"
                      + (f" -> {args.out}" if args.out else ""))
        console.print(f"spots rejected (non-finite or outside the image): {result.rejected_spots}; unmatched "
                      f"(reflections, noise): {result.unmatched_spots}; camera messages missing: "
                      f"{result.missing_camera_frames}; frames with an LED seen by no camera: "
                      + ", ".join(f"{k} {v}" for k, v in result.untracked.items()))
        if result.truth:
            print_truth(console, result.truth)
        if compared is not None:
            for line in compared.lines():  # each a line, however wide (no wrapping at the console's width)
                console.print(line, highlight=False, markup=False, soft_wrap=True)
    if not result.intact:
        for line in damage_lines(summary["damage"], summary["bad_messages"]):
            console.print(line, highlight=False, markup=False)
        print("ocusim: error: " + damage_summary(args.stream, result.broken_at_byte, len(result.damage),
                                                 len(result.bad_messages),
                                                 f"the {plural(result.frames, 'intact frame')} "
                                                 f"{'was' if result.frames == 1 else 'were'} replayed"),
              file=sys.stderr)
        return 1
    if not result.finished:
        reached = "no frame" if result.last_frame is None else f"up to frame {result.last_frame}"
        print(f"ocusim: error: {args.stream}: cut off: the file was not finished (no footer), though every record in "
              f"it is intact; the {plural(result.frames, 'frame')} it holds ({reached}) "
              f"{'was' if result.frames == 1 else 'were'} replayed", file=sys.stderr)
        return 1
    if result.frames == 0:
        from ocusim.commands.stream import no_exposures

        print(f"ocusim: error: {args.stream}: {no_exposures(args.stream)}", file=sys.stderr)
        return 1
    if compared is not None and not compared.equal:
        how = ([f"{len(compared.differing_frames)} of {plural(compared.compared, 'exposure')} differ, the first at "
                f"frame {compared.differing_frames[0]}"] if compared.differing_frames else [])
        how += [f"{len(compared.not_replayed)} expected not replayed"] if compared.not_replayed else []
        how += [f"{len(compared.not_expected)} replayed not expected"] if compared.not_expected else []
        print(f"ocusim: error: {args.stream}: the replay differs from {args.expect}: " + "; ".join(how),
              file=sys.stderr)
        return 1
    return 0
