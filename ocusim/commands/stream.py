"""``ocusim stream info`` (what an LED stream or session file holds, and its damage) and ``ocusim stream recover``
(a clean copy of everything intact)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim stream``."""
    stream = sub.add_parser("stream", help="inspect LED streams (MCAP)", description="Inspect LED streams.")
    ssub = stream.add_subparsers(dest="stream_command", metavar="info|recover")
    info = ssub.add_parser("info", help="what a stream holds: cameras, frames, duration, channels",
                           description="Print what an LED stream holds: cameras, frames, duration, channels with "
                                       "message counts, attachments, and where a damaged file breaks.")
    info.add_argument("file", type=Path, help="the .mcap file")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    recover = ssub.add_parser("recover", help="write a clean copy of everything intact in a damaged stream",
                              description="Copy every message of every intact chunk that is well formed, the "
                                          "attachments whose CRC holds and the metadata into a new, finished MCAP "
                                          "file; damaged byte ranges and malformed messages are left out and "
                                          "listed. The copy replays to the same output as the intact parts of the "
                                          "original. A session of `ocusim run` copies to an LED stream, no longer "
                                          "a session: its checksums prove the original's bytes, which the copy does "
                                          "not keep; read the damaged session itself with `ocusim session info` or "
                                          "`ocusim session replay`, which keep every record up to the damage, "
                                          "proven.")
    recover.add_argument("input", type=Path, help="the damaged .mcap file")
    recover.add_argument("output", type=Path, help="the .mcap file to write")
    recover.add_argument("--force", action="store_true", help="overwrite an existing output")
    recover.add_argument("--json", action="store_true", help="print what was copied and left out as JSON")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim stream ACTION``; 1 for a damaged file."""
    from ocusim.commands.common import EXIT_USAGE, CliError

    if args.stream_command == "info":
        return _info(args)
    if args.stream_command == "recover":
        return _recover(args)
    raise CliError("ocusim stream: give an action (info, recover); see ocusim stream --help", EXIT_USAGE)


def _info(args: argparse.Namespace) -> int:
    from ocusim.commands.damage import damage_lines
    from ocusim.recording import SESSION_CHECKS
    from tracking.stream import damage_summary, stream_info

    info = stream_info(args.file, SESSION_CHECKS)
    if args.json:
        print(json.dumps(info))
    else:
        _print_info(info)
        for line in damage_lines(info["damage"], info["bad_messages"]):
            print(line)
    if info["damage"] or info["bad_messages"]:
        print("ocusim: error: " + damage_summary(info["file"], info["broken_at_byte"], len(info["damage"]),
                                                 len(info["bad_messages"]),
                                                 "everything intact is listed above; `ocusim stream recover` "
                                                 "writes a clean copy"), file=sys.stderr)
        return 1
    if not info["finished"]:
        print(f"ocusim: error: {info['file']}: the file was not finished (no footer), though every record in it is "
              "intact", file=sys.stderr)
        return 1
    return 0


def _recover(args: argparse.Namespace) -> int:
    from mechanical.settings import plural
    from ocusim.commands.common import CliError, check_output
    from ocusim.commands.damage import damage_lines
    from ocusim.recording import SESSION_CHECKS
    from tracking.stream import stream_info

    if args.input.resolve() == args.output.resolve():
        raise CliError(f"{args.output}: the copy must be another file than the damaged one")
    check_output(args.output, args.force, "output")
    got = _recover_into(args.input, args.output)
    if got.messages == 0:  # a copy with no message saves nothing: none is left, and an existing output stays
        left = (f"{plural(len(got.damage), 'damaged byte range')} and "
                f"{plural(len(got.bad_messages), 'malformed message')} left out")
        if args.json:
            print(json.dumps({"input": str(args.input), "output": None, "messages": 0,
                              "attachments": got.attachments, "frames": 0,
                              "damage_left_out": [d.describe() for d in got.damage],
                              "bad_messages_left_out": [b.to_json() for b in got.bad_messages],
                              "session": False, "note": None}))
        else:
            before = stream_info(args.input, SESSION_CHECKS)
            for line in damage_lines(before["damage"], before["bad_messages"]):
                print(line)
        raise CliError(f"{args.input}: no intact message to copy ({left}); nothing saved to {args.output}")
    after = stream_info(args.output, SESSION_CHECKS)
    session = _session_note(args.input, args.output, after["metadata"])  # the input's metadata, copied as it is
    payload = {"input": str(args.input), "output": str(args.output), "messages": got.messages,
               "attachments": got.attachments, "frames": after["frames"],
               "damage_left_out": [d.describe() for d in got.damage],
               "bad_messages_left_out": [b.to_json() for b in got.bad_messages],
               "session": session is not None, "note": session}
    if args.json:
        print(json.dumps(payload))
    else:
        before = stream_info(args.input, SESSION_CHECKS)
        for line in damage_lines(before["damage"], before["bad_messages"]):
            print(line)
        print(f"wrote {args.output}: {plural(got.messages, 'message')} ({plural(after['frames'], 'frame')}), "
              f"{plural(got.attachments, 'attachment')}; left out {plural(len(got.damage), 'damaged byte range')} "
              f"and {plural(len(got.bad_messages), 'malformed message')}")
    if session is not None:
        print(f"ocusim: note: {session}", file=sys.stderr)
    return 0


def _recover_into(src: Path, dst: Path):
    """``recover_stream`` into a hidden file beside ``dst`` (beside the file a link points at), put in its place
    only where at least one message was copied: a recovery that fails (an input that is not MCAP, an interrupt) or
    saves no message leaves an existing output as it was and no new one. An output that is no regular file (a
    device) is written directly."""
    import os

    from ocusim.recording import SESSION_CHECKS
    from tracking.stream import recover_stream

    target = Path(os.path.realpath(dst))
    if target.exists() and not target.is_file():
        return recover_stream(src, target, SESSION_CHECKS)
    part = target.with_name(f".{target.name}.{os.getpid()}.part")
    try:
        got = recover_stream(src, part, SESSION_CHECKS)
        if got.messages:
            os.replace(part, target)
        return got
    finally:
        part.unlink(missing_ok=True)


def _session_note(src: Path, dst: Path, metadata: dict) -> str | None:
    """What a copy of a session is (None: ``src`` is no session). A session's ``/session/checksum`` messages are the
    SHA-256 of the original file's first bytes, and the copy lays its records out anew (attachments first, chunks of
    its own), so no checksum can hold in it: re-computing them would certify a file as the run's without proof. The
    copy is therefore an LED stream, and the damaged file itself is what reads as a session up to the damage."""
    from ocusim.sessionfile import FORMAT_KEY

    if FORMAT_KEY not in metadata.get("ocusim", {}):
        return None
    return (f"{src} is a session of `ocusim run`: {dst} is an LED stream, no longer a session (the session's "
            f"checksums prove the original file's bytes, which a copy does not keep, so `ocusim session info` and "
            f"`ocusim session replay` would call it tampered with); it serves `ocusim stream info` and `ocusim "
            f"replay`. To read the session up to the damage with every proven record, read "
            f"{src} itself: `ocusim session info {src}`, `ocusim session replay {src} --check`")


def no_exposures(path, metadata: dict | None = None) -> str:
    """What to say of a stream at ``path`` (its ``metadata``, read if not given) that holds no camera exposure."""
    if metadata is None:
        from tracking.stream import stream_info

        metadata = stream_info(path)["metadata"]
    from ocusim.sessionfile import FORMAT_KEY

    stamp = metadata.get("ocusim", {})
    if stamp.get("mode") == "photocoagulation":
        said = ("no camera exposure to track: a recording of the photocoagulation mode, whose slit lamp has no "
                "tracking cameras (its camera channels are declared and empty); ")
        if FORMAT_KEY in stamp:  # a session of `ocusim run --mode photocoagulation`
            return said + (f"a session: `ocusim session info {path}` says what it holds (its shots, its score) and "
                           f"`ocusim session replay {path} --check` replays it")
        # the demo's stream: no session (no checksums), which `ocusim session info` would refuse
        return said + (f"its /events hold the shots and the exercise's score (laser_exercise_end), `ocusim stream info "
                       f"{path} --json` lists its channels (it is no session: `ocusim session info` reads those "
                       "of `ocusim run --mode photocoagulation`)")
    return "no camera exposure to track: its camera channels hold no message"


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
    if info["frames"] == 0 and info["complete"]:
        console.print(no_exposures(info["file"], info["metadata"]), highlight=False, markup=False)
    table = Table(title="channels", title_justify="left")
    for col in ("topic", "messages", "first s", "last s"):
        table.add_column(col, justify="left" if col == "topic" else "right")
    for topic, c in info["channels"].items():
        table.add_row(topic, str(c["messages"]), "-" if c["first_s"] is None else f"{c['first_s']:.4f}",
                      "-" if c["last_s"] is None else f"{c['last_s']:.4f}")
    console.print(table)
    console.print("attachments: " + (", ".join(f"{k} ({v:,} B)" for k, v in info["attachments"].items()) or "none"))
