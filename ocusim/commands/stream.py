"""``ocusim stream info``: what an LED stream or session file holds."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim stream``."""
    stream = sub.add_parser("stream", help="inspect LED streams (MCAP)", description="Inspect LED streams.")
    ssub = stream.add_subparsers(dest="stream_command", metavar="ACTION")
    info = ssub.add_parser("info", help="what a stream holds: cameras, frames, duration, channels",
                           description="Print what an LED stream holds: cameras, frames, duration, channels with "
                                       "message counts, attachments, and where a damaged file breaks.")
    info.add_argument("file", type=Path, help="the .mcap file")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim stream ACTION``; 1 for a damaged file."""
    from tracking.stream import stream_info

    if args.stream_command != "info":
        from ocusim.commands.common import EXIT_USAGE, CliError

        raise CliError("ocusim stream: give an action (info); see ocusim stream --help", EXIT_USAGE)
    info = stream_info(args.file)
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
    st = info["metadata"].get("ocusim", {})
    if st:
        console.print(f"made by: {st.get('command', '?')} (ocusim {st.get('version', '?')})")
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
