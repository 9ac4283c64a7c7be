"""``ocusim replay``: a recorded LED stream through the tracker, to JSONL or MCAP."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ocusim.commands.common import print_truth, stamp

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim replay``."""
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


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim replay``; 1 when the stream was damaged (after replaying everything before the damage)."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from tracking.replay import replay

    console = Console(stderr=True)
    with Progress(SpinnerColumn(), TextColumn("replay {task.completed} frames"), console=console,
                  disable=args.quiet, transient=True) as bar:
        task = bar.add_task("replay", total=None)
        smoothing = {"min_cutoff_hz": args.smooth_cutoff, "beta": args.smooth_beta} if args.smooth else None
        result = replay(args.stream, args.out, args.rig, stamp(argv),
                        progress=lambda n: bar.update(task, completed=n), smoothing=smoothing)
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
            print_truth(console, result.truth)
    if result.broken_at_byte is not None:
        print(f"ocusim: error: {args.stream}: broken at byte {result.broken_at_byte} after frame "
              f"{result.last_frame} ({result.error}); the {result.frames} frames before it were replayed",
              file=sys.stderr)
        return 1
    return 0
