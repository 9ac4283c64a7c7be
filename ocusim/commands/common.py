"""What the commands share: the stamp of a file, the run configuration from the arguments, progress bars, exit codes,
and the error a command raises to leave with a code."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from mechanical.errors import OcusimError

__all__ = ["EXIT_INTERRUPTED", "EXIT_USAGE", "CliError", "VERSION", "add_run_options", "check_output",
           "exit_code_for", "run_config", "sim_progress", "stamp"]

VERSION = "0.1.0"
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
# a run stopped by a signal exits with 128 + the signal's number
STOP_EXIT = {"interrupt": 130, "hangup": 129, "terminated": 143}


class CliError(OcusimError):
    """An error to print as one line, with the exit code to leave with."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def stamp(argv: list[str]) -> dict[str, str]:
    """The ``ocusim`` metadata of a file: the command line that made it and the version."""
    return {"command": shlex.join(["ocusim", *argv]), "version": VERSION}


def check_output(path: Path, force: bool, option: str = "--out", folder: bool = False) -> Path:
    """Check an output before any work: ``path`` (a file, or with ``folder`` a folder of outputs) must not exist
    (or be an empty folder) unless ``force``, and its place must be writable. A folder is created here.

    Raises:
        CliError: the output exists (pass --force), is the wrong kind (a file where a folder goes, or the reverse),
            or cannot be written, in one line naming ``option`` and the path.
    """
    import os

    path = Path(path)
    if folder:
        if path.exists() and not path.is_dir():
            raise CliError(f"{option} {path}: exists and is not a folder")
        if path.is_dir() and any(path.iterdir()) and not force:
            raise CliError(f"{option} {path}: the folder exists and is not empty; pass --force to write into it")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CliError(f"{option} {path}: cannot create the folder ({e.strerror or e})") from e
        if not os.access(path, os.W_OK | os.X_OK):
            raise CliError(f"{option} {path}: the folder is not writable")
        return path
    if path.is_dir():
        raise CliError(f"{option} {path}: is a folder; name a file")
    if path.exists() and not force:
        raise CliError(f"{option} {path}: exists; pass --force to overwrite it")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{option} {path}: {parent} is not writable")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"{option} {path}: cannot create {path.parent} ({e.strerror or e})") from e
    return path


def exit_code_for(stopped_by: str | None) -> int:
    """The exit code of a run that ``stopped_by`` ended (None: it ran to its end)."""
    if stopped_by is None or stopped_by == "window closed":
        return 0
    return STOP_EXIT.get(stopped_by, 1)


def add_run_options(p: argparse.ArgumentParser, seconds_help: str) -> None:
    """The options every command that runs the simulator takes."""
    p.add_argument("--maneuver", help="built-in maneuver (peel, navigate) or a maneuver TOML file")
    p.add_argument("--duration", type=float, metavar="S", help=seconds_help)
    p.add_argument("--seed", type=int, help="seed of tremor and sensor noise (default 0)")
    p.add_argument("--images-every", type=float, metavar="S",
                   help="write raw camera frames at frame 0 and every S seconds (0: none; default 1)")
    p.add_argument("--rig", type=Path, help="rig.toml to use instead of the built-in rig")
    p.add_argument("--config", type=Path, help="configuration TOML ([loop], [demo], [sensor], [render], "
                                               "[controls], [membrane], rig, device)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run_config(args: argparse.Namespace):
    """The configuration file (``--config``) overlaid with the command line's options; every value is checked.

    Raises:
        ocusim.ConfigError: a wrong key or value, named with its file (or ``command line``) and key.
        CliError: options that contradict each other (exit 2).
    """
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
    return config


def sim_progress(console, quiet: bool):
    """A progress bar in simulated seconds."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(),
                    TextColumn("{task.completed:.2f}/{task.total:.2f} s simulated"), TimeRemainingColumn(),
                    console=console, disable=quiet, transient=True)


def print_truth(console, truth: dict) -> None:
    """The error against the truth as a table."""
    from rich.table import Table

    table = Table(title=f"error against the truth ({truth['frames']} frames, every LED tracked in "
                        f"{100 * truth['all_tracked_share']:.2f} %)", title_justify="left")
    for col in ("LED", "RMS in-plane mm", "RMS depth mm", "tracked frames"):
        table.add_column(col, justify="left" if col == "LED" else "right")
    for name, e in truth["leds"].items():
        table.add_row(name, "-" if e["rms_inplane_mm"] is None else f"{e['rms_inplane_mm']:.4f}",
                      "-" if e["rms_depth_mm"] is None else f"{e['rms_depth_mm']:.4f}", str(e["tracked_frames"]))
    console.print(table)
