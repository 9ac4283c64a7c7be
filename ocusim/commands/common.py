"""What the commands share: the stamp of a file, the run configuration from the arguments, the checks of what enters
(numbers, devices, outputs) before any work, progress bars, exit codes, and the error a command raises to leave with a
code."""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Iterable, Sequence
from pathlib import Path

from mechanical.errors import OcusimError

__all__ = ["EXIT_INTERRUPTED", "EXIT_USAGE", "CliError", "VERSION", "add_run_options", "check_device",
           "check_exposures", "check_input_file", "check_link_named", "check_number", "check_output",
           "check_run_options", "input_files", "cuda_device_count", "exit_code_for", "output_error", "print_lines",
           "print_stages", "run_config", "sim_progress", "stage_rows", "stamp"]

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


def check_output(path: Path, force: bool, option: str = "--out", folder: bool = False,
                 inputs: Sequence[tuple[str, Path | str | None]] = (), writes: Sequence[str] = ("*",),
                 parents: bool = False) -> Path:
    """Check an output before any work: ``path`` (a file, or with ``folder`` a folder of outputs) must not exist
    (or be an empty folder) unless ``force``, and its place must be writable. A folder of outputs is created here,
    with its missing parents; a file's folder must exist (a missing one is most likely a mistyped path, refused,
    naming it, and nothing is created), unless ``parents`` (a place the command itself chose: ``ocusim run``'s
    default ``sessions/``, the ``cameras/`` of ``rig export``'s folder), which is then created here.

    ``inputs``: the run's input files, each as (what names it: an option, or the argument's name; its path or None).
    An output that is one of them (the same file, through any link), or a folder of outputs that holds one under a
    name the run writes there (``writes``: glob patterns of the names), is refused: writing it would destroy the
    input the run reads (a file read through a memory map even crashes the run as it is cut short).

    Raises:
        CliError: the output exists (pass --force), is the wrong kind (a file where a folder goes, or the reverse),
            is an input, or cannot be written, in one line naming ``option`` and the path.
    """
    try:
        _check_not_an_input(Path(path), option, folder, inputs, writes)
        return _check_output(Path(path), force, option, folder, parents)
    except OSError as e:  # a name too long, a loop of links: the system's reason, in one line
        raise CliError(f"{option} {path}: {e.strerror or e}") from e


# The options that name a run's input files (``--maneuver`` and ``--camera`` may also be a name or a device: only a
# path that exists counts).
INPUT_OPTIONS = ("--source", "--stream", "--maneuver", "--rig", "--config", "--exercise", "--camera", "--link-config")


def input_files(args: argparse.Namespace, *extra: tuple[str, Path | str | None]) -> list[tuple[str, Path]]:
    """The input files a command's arguments name (:data:`INPUT_OPTIONS` it has, and ``extra`` (name, path) pairs:
    a positional argument), for :func:`check_output`'s ``inputs``."""
    out = [(name, Path(p)) for name, p in extra if p is not None and str(p)]
    for option in INPUT_OPTIONS:
        value = getattr(args, option[2:].replace("-", "_"), None)
        for v in value if isinstance(value, list) else [value]:
            if v is not None and str(v) and _exists(Path(v)):
                out.append((option, Path(v)))
    return out


def _exists(path: Path) -> bool:
    """Whether ``path`` names something; False for a name the system refuses (too long, a loop of links), whose
    own check names it."""
    try:
        return path.exists()
    except OSError:
        return False


def _check_not_an_input(path: Path, option: str, folder: bool, inputs: Sequence[tuple[str, Path | str | None]],
                        writes: Sequence[str]) -> None:
    import os
    from fnmatch import fnmatch

    target = path.resolve()
    for name, given in inputs:
        if given is None or not str(given):
            continue
        source = Path(given)
        if not _exists(source):
            continue  # the input's own check names it
        if folder:
            real = source.resolve()
            if real.parent == target and any(fnmatch(real.name, w) for w in writes):
                raise CliError(f"{option} {path}: holds the input {source} ({name}), which the run writes over "
                               "there; name another folder, or move the input out of it")
        elif (path.exists() and os.path.samefile(path, source)) or target == source.resolve():
            raise CliError(f"{option} {path}: is the input {source} ({name}); name another file for the output")


def _check_output(path: Path, force: bool, option: str, folder: bool, parents: bool = False) -> Path:
    import os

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
        _probe(path, option, path)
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
    if not parents and parent != path.parent:
        raise CliError(f"{option} {path}: the folder {path.parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{option} {path}: {parent} is not writable")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"{option} {path}: cannot create {path.parent} ({e.strerror or e})") from e
    _probe(path.parent, option, path)
    if path.exists():
        try:
            with open(path, "r+b"):  # opened for writing, not truncated: the file stays as it is until the run
                pass
        except OSError as e:
            raise CliError(f"{option} {path}: cannot be overwritten ({e.strerror or e})") from e
    return path


def _probe(folder: Path, option: str, path: Path) -> None:
    """Create and remove a file in ``folder``: the permission bits do not say whether a file can be written there
    (root passes ``os.access`` everywhere; /proc and read-only mounts refuse anyway)."""
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".ocusim-probe-"):
            pass
    except OSError as e:
        raise CliError(f"{option} {path}: cannot write in {folder} ({e.strerror or e})") from e


def output_error(e: OSError, out: Path, option: str = "--out") -> CliError:
    """An error while writing the outputs (a full disk, a folder removed during the run) as one line naming the file
    (or ``out``, where the system does not say which)."""
    where = e.filename if e.filename else f"{option} {out}"
    return CliError(f"{where}: cannot be written ({e.strerror or e})")


def _number(value) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"


def check_number(option: str, value, rng, note: str = "", code: int = EXIT_USAGE) -> None:
    """Refuse a command-line number outside ``rng`` (a :class:`mechanical.settings.Range`), NaN included.

    Raises:
        CliError: ``--option value: out of range: must be in [lo, hi] unit`` (with ``note``), exit ``code``.
    """
    why = rng.why_not(value)
    if why:
        raise CliError(f"{option} {_number(value)}: {why}{f' ({note})' if note else ''}", code)


def check_link_named(url: str | None, expected: str = "the port or pyserial URL to read") -> None:
    """``--link`` names something: an empty (or blank) URL is refused before any work, as a usage error, by
    ``ocusim run`` and ``ocusim hw monitor``/``emulate`` alike (``expected``: what to name instead, as the command
    takes it). None (no ``--link``) passes.

    Raises:
        CliError: ``--link '': name <expected>`` (exit 2).
    """
    if url is not None and not url.strip():
        raise CliError(f"--link {shlex.quote(url)}: name {expected}", EXIT_USAGE)


def check_run_options(args: argparse.Namespace) -> None:
    """Every number a run takes on the command line, in its range (those of the config's keys it sets, where it sets
    one), before anything else: ``--duration``, ``--seed``, ``--images-every``, ``--spurious``, ``--camera-hz``,
    ``--frames``, ``--sync-tolerance``.

    Raises:
        CliError: the first option out of its range, named with the range (exit 2).
    """
    from mechanical.settings import Range, range_of
    from mechanical.virtual_cameras import SensorSpec
    from ocusim.config import DemoConfig, LoopConfig

    checks = (("--duration", "duration", range_of(DemoConfig, "duration_s"), "at most a day of simulated time"),
              ("--seed", "seed", range_of(DemoConfig, "seed"), ""),
              ("--images-every", "images_every", range_of(DemoConfig, "images_every_s"), "0: no raw frames"),
              ("--spurious", "spurious", range_of(SensorSpec, "spurious_per_frame"), ""),
              ("--camera-hz", "camera_hz", range_of(LoopConfig, "camera_hz"), ""),
              ("--frames", "frames", Range(lo=1), ""),
              # a spread of a second is no synchronisation at all
              ("--sync-tolerance", "sync_tolerance", Range(lo=0.0, hi=1000.0, unit="ms"), ""))
    for option, name, rng, note in checks:
        value = getattr(args, name, None)
        if value is not None:
            check_number(option, value, rng, note)


def check_exposures(args: argparse.Namespace, camera_hz: float, rate: str, code: int = EXIT_USAGE) -> None:
    """``--duration`` covers one exposure at least, and ``--images-every`` (when not 0) is one exposure or more, at
    ``camera_hz`` (``rate`` says where that rate comes from, for the message).

    Raises:
        CliError: naming the option and the minimum (exit ``code``: 2, or 1 where a file set the rate, which is as
            much at fault as the option).
    """
    exposure = 1.0 / camera_hz
    at = f"one exposure at {rate} = {camera_hz:g} Hz"
    if getattr(args, "duration", None) is not None and args.duration < exposure:
        raise CliError(f"--duration {_number(args.duration)}: shorter than one exposure: must be at least "
                       f"{exposure:g} s ({at})", code)
    if getattr(args, "images_every", None) and args.images_every < exposure:
        raise CliError(f"--images-every {_number(args.images_every)}: shorter than one exposure: 0 (no raw frames) "
                       f"or at least {exposure:g} s ({at})", code)


_CUDA_DEVICES: int | None = None


def cuda_device_count() -> int:
    """The CUDA devices Warp (the membrane's device) sees on this machine, asked once.

    Warp starts here, quietly: its banner would land on stdout (which carries ``--json``) and, on a machine without a
    CUDA driver, its C library prints a warning on stderr (which carries the one-line errors). Whatever it printed on
    stderr is passed on where a device was found, and dropped where none was (the caller says so in one line).
    """
    global _CUDA_DEVICES
    if _CUDA_DEVICES is not None:
        return _CUDA_DEVICES
    import os
    import sys
    import tempfile

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            count = int(wp.get_cuda_device_count())
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        held.seek(0)
        said = held.read().decode(errors="replace")
    if count and said:
        sys.stderr.write(said)
    _CUDA_DEVICES = count
    return count


def check_device(device: str, what: str) -> None:
    """Refuse a CUDA device on a machine that has none (``what`` names where the device was asked for: the option or
    the config key); a CPU device passes. Warp is started either way (quietly, see :func:`cuda_device_count`).

    Raises:
        CliError: ``what: no CUDA device on this machine`` (exit 1).
    """
    if cuda_device_count() == 0 and device.startswith("cuda"):
        raise CliError(f"{what}: no CUDA device on this machine")


def exit_code_for(stopped_by: str | None) -> int:
    """The exit code of a run that ``stopped_by`` ended (None: it ran to its end)."""
    if stopped_by is None or stopped_by == "window closed":
        return 0
    return STOP_EXIT.get(stopped_by, 1)


def add_run_options(p: argparse.ArgumentParser, seconds_help: str) -> None:
    """The options every command that runs the simulator takes."""
    p.add_argument("--maneuver", metavar="NAME|FILE.toml",
                   help="built-in maneuver (peel, navigate, brisk, core_vitrectomy, retinopexy) or a TOML file")
    p.add_argument("--duration", type=float, metavar="S", help=seconds_help)
    p.add_argument("--seed", type=int, metavar="N", help="seed of tremor and sensor noise (default 0)")
    p.add_argument("--images-every", type=float, metavar="S",
                   help="write raw camera frames at frame 0 and every S seconds (0: none; default 1)")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig.toml to use instead of the built-in rig")
    p.add_argument("--config", type=Path, metavar="C.toml",
                   help="configuration TOML ([loop], [demo], [sensor], [render], "
                        "[controls], [membrane], rig, device)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run_config(args: argparse.Namespace, exposures: bool = True):
    """The configuration file (``--config``) overlaid with the command line's options; every value is checked
    (``exposures`` False: not ``--duration`` and ``[demo]``'s times against ``[loop] camera_hz``, which a source of
    its own rate checks against that).

    Raises:
        ocusim.ConfigError: a wrong key or value, named with its file (or ``command line``) and key.
        CliError: options that contradict each other (exit 2).
    """
    from ocusim.config import apply, check_config, load_config, source_of

    check_run_options(args)
    for option, value in (("--rig", args.rig), ("--maneuver", getattr(args, "maneuver", None))):
        check_input_file(option, value)
    config = load_config(args.config)
    source = getattr(args, "source", None)
    exposures = exposures and source is None
    if exposures:
        rate_from = source_of(config, "loop", "camera_hz")
        check_exposures(args, config.loop.camera_hz,
                        "[loop] camera_hz" + ("" if rate_from == "defaults" else f" of {rate_from}"),
                        EXIT_USAGE if rate_from == "defaults" else 1)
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
    check_config(config, duration=exposures)
    if getattr(args, "device", None) is not None:
        check_device(config.device, f"--device {config.device}")
    elif config.device != "cpu":
        check_device(config.device, f"{source_of(config, None, 'device')}: device = {config.device!r}")
    return config


def check_input_file(option: str | None, value) -> None:
    """A file named on the command line exists and is a file (``--maneuver`` may name a built-in instead); ``option``
    None for a positional argument, named by the file alone."""
    if value is None:
        return
    from mechanical.maneuvers import BUILTIN
    from ocusim.config import path_kind

    if option == "--maneuver" and value in BUILTIN:
        return
    kind = path_kind(value)
    if kind == "file":
        return
    known = f" (nor a built-in maneuver: {', '.join(BUILTIN)})" if option == "--maneuver" else ""
    what = {"missing": f"no such file{known}", "folder": "a folder, not a file", "other": "not a file"}.get(kind, kind)
    raise CliError(f"{value}: {what}" if option is None else f"{option} {value}: {what}")


def no_bar(console, quiet: bool) -> bool:
    """Whether a transient progress bar stays off: ``--quiet``, or a console that is no terminal (where a transient
    bar shows nothing and leaves a blank line before the next one, an error's)."""
    return quiet or not console.is_terminal


def sim_progress(console, quiet: bool):
    """A progress bar in simulated seconds."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(),
                    TextColumn("{task.completed:.2f}/{task.total:.2f} s simulated"), TimeRemainingColumn(),
                    console=console, disable=no_bar(console, quiet), transient=True)


def stage_rows(timings) -> list[dict]:
    """The loop's stage timings (``ocusim.loop``'s, in the loop's order) as the summaries' plain JSON rows:
    ``stage``, ``rate_hz``, ``calls``, ``mean_ms`` (0.1 µs), ``max_ms`` (1 µs), ``total_s`` (1 ms)."""
    return [{"stage": t.name, "rate_hz": t.rate_hz, "calls": t.calls, "mean_ms": round(t.mean_ms, 4),
             "max_ms": round(1000 * t.max_s, 3), "total_s": round(t.total_s, 3)} for t in timings]


def print_stages(console, rows: list[dict]) -> None:
    """:func:`stage_rows`' rows as the ``stages`` table."""
    from rich.table import Table

    table = Table(title="stages", title_justify="left")
    for col in ("stage", "rate Hz", "calls", "mean ms", "max ms", "total s"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for st in rows:
        table.add_row(st["stage"], f"{st['rate_hz']:g}", str(st["calls"]), f"{st['mean_ms']:.3f}",
                      f"{st['max_ms']:.2f}", f"{st['total_s']:.2f}")
    console.print(table)


def print_truth(console, truth: dict) -> None:
    """The error against the truth as a table."""
    from rich.table import Table

    from mechanical.settings import plural

    table = Table(title=f"error against the truth ({plural(truth['frames'], 'frame')}, every LED tracked in "
                        f"{100 * truth['all_tracked_share']:.2f} %)", title_justify="left")
    for col in ("LED", "RMS in-plane mm", "RMS depth mm", "tracked frames"):
        table.add_column(col, justify="left" if col == "LED" else "right")
    for name, e in truth["leds"].items():
        table.add_row(name, "-" if e["rms_inplane_mm"] is None else f"{e['rms_inplane_mm']:.4f}",
                      "-" if e["rms_depth_mm"] is None else f"{e['rms_depth_mm']:.4f}", str(e["tracked_frames"]))
    console.print(table)


def print_lines(lines: Iterable[str]) -> int:
    """Print a listing, a line each; 0, or 1 when its reader closed stdout before its end (``| head``), quietly:
    Python's recipe (the ``signal`` module's note on SIGPIPE) points stdout at /dev/null, so that the interpreter's
    last flush does not fail too."""
    import os
    import sys

    try:
        for line in lines:
            print(line)
        sys.stdout.flush()
        return 0
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
