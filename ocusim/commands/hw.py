"""``ocusim hw``: the serial hardware link. ``emulate`` plays the rig's devices (the cameras' DSPs, the sensor card)
over a pty, a socket or a port, from the virtual rig or a recorded stream, or (``--mode photocoagulation``) the slit
lamp's sensor card from the exercise's scripted barrage or a recorded photocoagulation session, with faults on
demand; ``monitor`` reads a link and reports what came and what was lost. :func:`spawn_emulator` starts ``hw
emulate`` as a subprocess on a fresh pty and returns the URL to open (``ocusim run --emulate``)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from mechanical.settings import plural
from ocusim.commands.common import (
    EXIT_USAGE,
    CliError,
    check_input_file,
    check_link_named,
    check_number,
    no_bar,
    output_error,
    stamp,
)
from ocusim.interrupts import catch_signals, restore_signals, stop_phrase

__all__ = ["EmulatorProcess", "FaultsLog", "add_parser", "run", "spawn_emulator"]

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
LOG_FLUSH_S = 0.5  # the faults log reaches the file this often at least: a killed emulator loses less than a second
STOP_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}


def add_parser(sub) -> None:
    """Register ``ocusim hw``."""
    hw = sub.add_parser("hw", help="the serial hardware link: emulate the rig's devices, monitor a link",
                        description="The serial hardware link (mechanical/link/PROTOCOL.md): the cameras' centroid "
                                    "packets, the sensor card's 12-bit channels, commands and acknowledgements, "
                                    "heartbeats.")
    hw_sub = hw.add_subparsers(dest="hw_command", metavar="emulate|monitor", required=True)
    em = hw_sub.add_parser("emulate", help="play the rig's devices over a link, as the hardware would",
                           description="Play the cameras' DSPs and the sensor card over a link at their real rate: "
                                       "the virtual rig running a maneuver (default peel), or a recorded LED stream "
                                       "or session (--stream); with --mode photocoagulation, the slit lamp's "
                                       "sensor card playing the exercise's scripted barrage (--script) or a "
                                       "recorded session's settings (--source). --link pty makes a fresh "
                                       "pseudo-terminal pair and prints the path to open; pty:PATH keeps a link to "
                                       "it at PATH (it survives a disconnect fault); socket://HOST:PORT listens "
                                       "there (127.0.0.1 unless --allow-remote: the protocol authenticates no one); "
                                       "anything else is opened with pyserial (a real port, wired to the host).")
    em.add_argument("--link", required=True, metavar="URL", help="pty, pty:PATH, socket://HOST:PORT or a port")
    em.add_argument("--mode", default="vitrectomy", choices=["vitrectomy", "photocoagulation"],
                    help="the rig to play: vitrectomy (default: the cameras' DSPs and the hand controls) or "
                         "photocoagulation (the slit lamp's sensor card: its translations, joystick, "
                         "potentiometers, selectors, switches and pedal, 12-bit, from --script or --source)")
    em.add_argument("--script", action="store_true",
                    help="with --mode photocoagulation: the exercise's scripted barrage (the default)")
    em.add_argument("--source", type=Path, metavar="SESSION.mcap",
                    help="with --mode photocoagulation: a recorded photocoagulation session's slit-lamp settings "
                         "(/slitlamp/settings) to play")
    em.add_argument("--exercise", type=Path, metavar="FILE.toml",
                    help="with --mode photocoagulation --script: the laser exercise whose barrage to play (default "
                         "the built-in one)")
    what = em.add_mutually_exclusive_group()
    what.add_argument("--maneuver", metavar="NAME|FILE.toml",
                      help="built-in maneuver (peel, navigate, brisk, core_vitrectomy, retinopexy) or a "
                           "TOML file")
    what.add_argument("--stream", type=Path, metavar="S.mcap", help="a recorded LED stream or session to play")
    em.add_argument("--faults", default="", metavar="SPEC",
                    help="faults to inject, e.g. drop=0.01,dup=0.01,flip=0.001:3,truncate=0.01,garbage=0.01:64,"
                         "burst=0.001:256,reorder=0.01:3,rate=2,silence=AT:FOR,disconnect=AT:FOR "
                         "(see mechanical/link/faults.py)")
    em.add_argument("--faults-log", type=Path, metavar="F.jsonl",
                    help="write every fault injected and every frame put on the line (seq, intact) as JSON lines, "
                         "as the run goes (on disk within a second); a new file unless --force")
    em.add_argument("--force", action="store_true", help="overwrite an existing --faults-log")
    em.add_argument("--duration", type=float, metavar="S", help="device seconds to play (default: the maneuver's "
                                                                 "or the stream's length)")
    em.add_argument("--seed", type=int, default=0, metavar="N",
                    help="seed of the faults and of the cameras' noise (default 0)")
    em.add_argument("--camera-hz", type=float, metavar="HZ", help="the cameras' rate with --maneuver "
                                                                  "(default [link] camera_hz)")
    em.add_argument("--prepare", action="store_true",
                    help="compute everything to send before sending (the virtual rig's cameras may not keep real "
                         "time on a busy machine; the emulator says when it falls behind)")
    em.add_argument("--wait-for-start", action="store_true",
                    help="power up stopped: only the hello, heartbeats and acks until the host sends START (then "
                         "the source's time starts)")
    em.add_argument("--rig", type=Path, metavar="RIG.toml",
                    help="rig.toml (default: the built-in rig; a stream's own with --stream)")
    em.add_argument("--link-config", type=Path, metavar="LINK.toml",
                    help="the link's [link] and [[sensors]] (default: mechanical/link/data/link.toml)")
    em.add_argument("--allow-remote", action="store_true",
                    help="let socket:// listen on an address other than localhost")
    em.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    em.add_argument("--quiet", action="store_true", help="no progress bar")
    mon = hw_sub.add_parser("monitor", help="read a link and report what came and what was lost",
                            description="Open a link (any pyserial URL: a port, a pty's path, socket://HOST:PORT, "
                                        "loop://) and read it: exposures, sensor values, the device's hello, "
                                        "corrupt, lost, repeated and out-of-order frames, input lost/recovered.")
    mon.add_argument("--link", required=True, metavar="URL", help="the link to read")
    mon.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds to read (default 10)")
    mon.add_argument("--cameras", type=int, default=3, metavar="N", help="cameras of an exposure (default 3)")
    mon.add_argument("--link-config", type=Path, metavar="LINK.toml", help="the link's description")
    mon.add_argument("--wait", action="store_true", help="wait for a port that is not there yet")
    mon.add_argument("--json", action="store_true", help="print the statistics and events as JSON on stdout")
    mon.add_argument("--quiet", action="store_true", help="no progress line")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim hw``; the exit code."""
    if args.hw_command == "emulate":
        return _emulate(args, argv)
    return _monitor(args)


def _checks(args: argparse.Namespace) -> None:
    from mechanical.settings import Range

    if args.duration is not None:
        check_number("--duration", args.duration, Range(0.0, 86400.0, lo_open=True, unit="s"))
    if getattr(args, "seed", None) is not None:
        check_number("--seed", args.seed, Range(0, 2**32 - 1))
    if getattr(args, "camera_hz", None) is not None:
        if getattr(args, "stream", None) is not None:
            raise CliError("--camera-hz: not with --stream (a stream plays at its own rate)", EXIT_USAGE)
        check_number("--camera-hz", args.camera_hz, Range(0.0, 10000.0, lo_open=True, unit="Hz"))
    if getattr(args, "cameras", None) is not None:
        check_number("--cameras", args.cameras, Range(1, 255))
    check_input_file("--link-config", args.link_config)


def _check_link(url: str, allow_remote: bool) -> None:
    """``--link`` refused before any work: a pty path that is taken, a socket address that is malformed or not
    local (without ``--allow-remote``)."""
    check_link_named(url, "the port, pty, pty:PATH, socket://HOST:PORT or pyserial URL")
    if url.startswith("pty:"):
        path = Path(url[4:])
        if not url[4:]:
            raise CliError("--link pty:: expected pty:PATH, the path to keep a link to the pty at", EXIT_USAGE)
        if path.exists() and not path.is_symlink():
            raise CliError(f"--link {url}: {path} exists and is not a link; name a new path")
        if not path.parent.is_dir():
            raise CliError(f"--link {url}: {path.parent} is not a folder")
    elif url.startswith("socket://"):
        host, sep, port = url[len("socket://"):].rpartition(":")
        host = host.strip("[]")
        if not sep or not port.isdigit() or not 0 <= int(port) <= 65535 or not host:
            raise CliError(f"--link {url}: expected socket://HOST:PORT (PORT 0..65535; 0: any free port)",
                           EXIT_USAGE)
        if host not in LOCAL_HOSTS and not allow_remote:
            raise CliError(f"--link {url}: listens on localhost only (127.0.0.1, ::1) unless --allow-remote: the "
                           "protocol authenticates no one", EXIT_USAGE)


def _port(url: str, allow_remote: bool, baudrate: int, console):
    from mechanical.link import PtyPort, SocketServerPort, UrlPort

    _check_link(url, allow_remote)
    if url == "pty":
        return PtyPort()
    if url.startswith("pty:"):
        return PtyPort(Path(url[4:]))
    if url.startswith("socket://"):
        host, _, port = url[len("socket://"):].rpartition(":")
        return SocketServerPort(host.strip("[]"), int(port))
    return UrlPort(url, baudrate)


def _emulate(args: argparse.Namespace, argv: list[str]) -> int:
    import threading

    from rich.console import Console

    from mechanical.link import Emulator, FaultSpecError, load_link_description, parse_faults
    from mechanical.link.sensors import LinkDescription

    console = Console(stderr=True)
    _checks(args)
    _check_mode(args)
    check_input_file("--rig", args.rig)
    check_input_file("--maneuver", args.maneuver)
    if args.stream is not None:
        check_input_file("--stream", args.stream)
    try:
        faults = parse_faults(args.faults)
    except FaultSpecError as e:  # a usage error, as in ocusim run --emulate --faults
        raise CliError(str(e), EXIT_USAGE) from e
    description: LinkDescription = load_link_description(args.link_config)
    if args.mode == "photocoagulation":
        from mechanical.link import slitlamp_description

        description = slitlamp_description(description)
    if args.faults_log is not None:
        from ocusim.commands.common import check_output, input_files

        check_output(args.faults_log, args.force, "--faults-log",
                     inputs=input_files(args, ("--link-config", args.link_config)))
    _check_link(args.link, args.allow_remote)
    # a port is opened before the source is built (a wrong one is said at once), a pty or a socket after it: the
    # host that waits for them finds a device that sends at once
    own = args.link == "pty" or args.link.startswith(("pty:", "socket://"))
    port = None if own else _port(args.link, args.allow_remote, description.settings.baudrate, console)
    try:
        source, note = _source(args, description)
    except BaseException:
        if port is not None:
            port.close()
        raise
    if args.prepare:
        from rich.progress import BarColumn, Progress, TextColumn

        with Progress(TextColumn("[bold]prepare[/]"), BarColumn(), TextColumn("{task.completed:.2f} s"),
                      console=console, disable=no_bar(console, args.quiet), transient=True) as bar:
            task = bar.add_task("prepare", total=source.duration_s)
            source.prepare(lambda t: bar.update(task, completed=t))
    if port is None:
        port = _port(args.link, args.allow_remote, description.settings.baudrate, console)
    log = None
    if args.faults_log is not None:  # opened once the link is there: a run that does not start leaves it as it was
        try:
            log = FaultsLog(args.faults_log, args.force, argv)
        except BaseException:
            port.close()
            raise
    stop = threading.Event()
    stopped_by: list[int] = []

    def on_signal(signum, frame) -> None:
        stopped_by.append(signum)
        stop.set()

    # the handlers before the line that says where the link is: a caller that signals on reading it stops the
    # emulator as a signal should (its report written), not by the signal's default
    old = catch_signals(dict.fromkeys(STOP_CODES, on_signal))  # an ignored one stays ignored
    where = f"socket://{port.host}:{port.port}" if hasattr(port, "host") else port.url
    if hasattr(port, "host"):
        scope = "localhost only" if port.host in LOCAL_HOSTS else f"on {port.host}: reachable from the network"
        _say(f"listening on {where} ({scope}; the protocol authenticates no one)")
    else:
        _say(f"link: {where}" + (f" -> {port.tty}" if getattr(port, "tty", port.url) != port.url else ""))
    if note:
        _say(note)
    total = args.duration or source.duration_s
    try:
        emu = Emulator(source, port, description, faults, seed=args.seed, realtime=True,
                       wait_for_start=args.wait_for_start, on_record=None if log is None else log.record)
        if log is not None:
            log.begin(emu.epoch)
        report = _play(emu, args, stop, console, total, log)
        # the report's wall time starts with the stream, after the wait for START, which the emulator timed
        wait = None if not args.wait_for_start else Waited(emu.waited_s, started=bool(emu.start_came))
        if log is not None:
            log.end(report)
    finally:
        restore_signals(old)
        port.close()
        if log is not None:
            log.close()
    _say(_summary(report, wait))
    if stopped_by:
        _say(f"{stop_phrase(stopped_by[0])} at {report.device_s:.3f} s of device time"
             + ("" if wait is None or wait.started else f", {wait.s:.2f} s into the wait for the host's START"))
    if args.json:
        print(json.dumps({"link": where, **report.to_json(),
                          **({} if wait is None else {"waited_for_start_s": round(wait.s, 3),
                                                      "started": wait.started})}))
    return STOP_CODES.get(stopped_by[0], 1) if stopped_by else 0


def _say(text: str) -> None:
    """One line on stderr, never wrapped (other programs read these: the port to open, the summary)."""
    print(text, file=sys.stderr, flush=True)


@dataclass
class Waited:
    """``--wait-for-start``: how long the emulator waited, powered up stopped, for the host's START (s), and whether
    it came (False: the run ended, by a signal, while it waited)."""

    s: float
    started: bool


def _summary(report, wait: Waited | None = None) -> str:
    """The run's line: frames the port took, in the run's whole wall time (with ``wait``, the wait for the host's
    START and what came of it, then the stream's own time); those it did not take (no host, a full output) apart
    from the faults injected, which are only what ``--faults`` asked for."""
    ns = report.not_sent
    if wait is None:
        took = f"{report.wall_s:.2f} s ({report.device_s:.3f} s of device time)"
    elif wait.started:
        took = (f"{wait.s + report.wall_s:.2f} s (waited {wait.s:.2f} s for the host's START, then streamed "
                f"{report.device_s:.3f} s of device time in {report.wall_s:.2f} s)")
    else:
        took = (f"{wait.s + report.wall_s:.2f} s (waited {wait.s:.2f} s for the host's START, which never came: "
                "nothing streamed, 0 s of device time)")
    line = (f"{plural(sum(report.sent.values()), 'frame')} sent in {took}"
            + (": " + ", ".join(f"{k} {v}" for k, v in sorted(report.sent.items())) if report.sent else ""))
    if ns.get("no_host") or ns.get("overflow"):
        line += f"; not sent (no host connected: {ns.get('no_host', 0)}; output full: {ns.get('overflow', 0)})"
    if ns.get("stopped"):
        line += f"; not streamed while the host had stopped it: {ns['stopped']}"
    if report.faults:
        line += "; faults: " + ", ".join(
            f"{k} {v}" + (f" ({plural(ns.get(k, 0), 'frame')} withheld)" if k in ("silence", "disconnect") else "")
            for k, v in sorted(report.faults.items()))
    if report.behind_s > 0.01:
        line += f"; fell behind by up to {report.behind_s * 1e3:.1f} ms"
    return line


def _play(emu, args, stop, console, total, log):
    from rich.progress import BarColumn, Progress, TextColumn

    with Progress(TextColumn("[bold]emulate[/]"), BarColumn(),
                  TextColumn("{task.completed:.2f}/{task.total:.2f} s device time"), console=console,
                  disable=no_bar(console, args.quiet), transient=True) as bar:
        task = bar.add_task("emulate", total=total)

        def progress(t: float) -> None:  # called every 0.2 s or so while the source plays
            bar.update(task, completed=t)
            if log is not None:
                log.flush(due_only=True)

        return emu.run(args.duration, stop, progress)


def _check_mode(args: argparse.Namespace) -> None:
    """The options of one mode refused in the other, and the slit lamp's two sources together."""
    if args.mode != "photocoagulation":
        for option, value in (("--script", args.script or None), ("--source", args.source),
                              ("--exercise", args.exercise)):
            if value is not None:
                raise CliError(f"{option}: only with --mode photocoagulation (the slit lamp's sensor card)", EXIT_USAGE)
        return
    for option, value in (("--maneuver", args.maneuver), ("--stream", args.stream), ("--camera-hz", args.camera_hz)):
        if value is not None:
            raise CliError(f"{option} with --mode photocoagulation: the slit lamp's card has no cameras and plays "
                           "--script or --source", EXIT_USAGE)
    if args.script and args.source is not None:
        raise CliError("--script with --source: the slit lamp plays one of them, the exercise's scripted barrage or "
                       "a recorded session's settings", EXIT_USAGE)
    if args.exercise is not None and args.source is not None:
        raise CliError("--exercise with --source: a recorded session plays its own settings (the exercise chooses "
                       "the script's barrage)", EXIT_USAGE)
    check_input_file("--source", args.source)
    check_input_file("--exercise", args.exercise)


def _slitlamp_source(args: argparse.Namespace, description):
    """The slit lamp's card playing the exercise's barrage or a recorded session's settings, and a line on it."""
    from ocusim.link_emulator import not_carried, script_source, session_script

    if args.source is not None:
        from ocusim.errors import ConfigError

        try:
            script, end = session_script(args.source)
        except ConfigError as e:
            raise CliError(str(e)) from e
        what = f"{args.source}: {plural(len(script.keyframes), 'setting')} recorded over {end:.3f} s"
    else:
        from mechanical.rig import default_rig, load_rig
        from ocusim.live_photocoagulation import barrage_script

        rig = load_rig(args.rig) if args.rig else default_rig()
        script = barrage_script(rig, args.exercise)
        end = script.end_s + 1.0
        what = f"{script.name}: {plural(len(script.keyframes), 'keyframe')} over {script.end_s:.3f} s"
    src = script_source(script, description, args.duration or end, f"ocusim emulator: slit lamp, {script.name}"[:60])
    note = (f"the slit lamp's sensor card ({len(description.sensors)} channels at "
            f"{description.settings.sensor_hz:g} Hz) playing {what}")
    missing = not_carried(script, description)
    if missing:
        note += f"; the card has no channel for {', '.join(missing)}: those stay at the host's"
    return src, note


def _source(args: argparse.Namespace, description):
    from mechanical.link import frames_source, twin_source
    from mechanical.rig import default_rig, load_rig

    if args.mode == "photocoagulation":
        return _slitlamp_source(args, description)
    if args.stream is None:
        from mechanical.maneuvers import load_maneuver

        rig = load_rig(args.rig) if args.rig else default_rig()
        maneuver = load_maneuver(args.maneuver or "peel", rig.eye_radius_mm, seed=args.seed)
        src = twin_source(rig, maneuver, description, seed=args.seed, camera_hz=args.camera_hz,
                          duration_s=args.duration)
        return src, None
    from ocusim.recording import SESSION_CHECKS
    from tracking.replay import read_frames, rig_from_stream
    from tracking.stream import ScanResult, scan_stream, stream_info

    info = stream_info(args.stream, SESSION_CHECKS)
    if not info["frames"] or not info["camera_hz"]:
        raise CliError(f"--stream {args.stream}: {info['frames']} exposure(s): nothing to play at a known rate")
    result = ScanResult()
    holder = {}

    def n_cameras() -> int:
        holder["rig"] = rig_from_stream(result, args.stream, args.rig)
        return len(holder["rig"].cameras)

    frames = read_frames(args.stream, result, n_cameras, SESSION_CHECKS)
    first = next(frames, None)
    if first is None:
        raise CliError(f"--stream {args.stream}: no exposure could be read")

    def all_frames():
        yield first
        yield from frames

    controls = [m for topic, _, m in scan_stream(args.stream, None, SESSION_CHECKS) if topic == "/controls"]
    n = len(holder["rig"].cameras)
    src = frames_source(all_frames(), n, float(info["camera_hz"]), description, controls=controls,
                        duration_s=args.duration, name=f"ocusim emulator: {args.stream.name}")
    src.duration_s = args.duration or (int(info["last_frame"]) + 1) / float(info["camera_hz"])
    note = f"{args.stream}: {plural(info['frames'], 'exposure')} of {plural(n, 'camera')} at {info['camera_hz']:g} Hz"
    if controls:
        note += f", {plural(len(controls), 'control change')} on the sensor card"
    return src, note


class FaultsLog:
    """``--faults-log``: JSON lines written as the run goes, whole lines at a time, on disk every
    :data:`LOG_FLUSH_S` at least (a killed emulator leaves all but the last moments; memory stays flat).

    Lines: ``stamp`` (the command, the version, the device's epoch), then in the order they happened each fault
    injected (``kind`` the fault, ``seq``, ``detail``) and each frame put on the line (``delivery``: ``seq``,
    ``intact``), and ``end`` (frames numbered, sent, not sent and faults, as the summary) when the run ends.

    Raises:
        CliError: the file came into being since it was checked (without ``force``), or it cannot be written (a full
            disk: the lines before stay).
    """

    def __init__(self, path: Path, force: bool, argv: list[str]):
        from mechanical.link import Delivery

        self.path, self.argv, self._delivery = path, argv, Delivery
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL), 0o666)
        except FileExistsError:
            raise CliError(f"--faults-log {path}: exists; pass --force to overwrite it") from None
        except OSError as e:
            raise output_error(e, path, "--faults-log") from e
        self._lines: list[str] = []
        self._flushed = time.monotonic()

    def begin(self, epoch: int) -> None:
        """The stamp line, on disk at once."""
        self._lines.append(json.dumps({"kind": "stamp", **stamp(self.argv), "epoch": epoch}) + "\n")
        self.flush()

    def record(self, r) -> None:
        """A :class:`~mechanical.link.FaultRecord` or :class:`~mechanical.link.Delivery` from the emulator."""
        if isinstance(r, self._delivery):
            self._lines.append(f'{{"kind": "delivery", "seq": {r.seq}, "intact": {"true" if r.intact else "false"}}}\n')
        else:
            self._lines.append(json.dumps({"kind": r.kind, "seq": r.seq, "detail": r.detail}) + "\n")
        self.flush(due_only=True)

    def end(self, report) -> None:
        """The closing line: what the run numbered, sent, did not send and injected."""
        self._lines.append(json.dumps({"kind": "end", "frames": report.frames, "sent": report.sent,
                                       "not_sent": report.not_sent, "faults": report.faults}) + "\n")
        self.flush()

    def flush(self, due_only: bool = False) -> None:
        """Write the lines so far (``due_only``: only once :data:`LOG_FLUSH_S` has passed since the last time)."""
        now = time.monotonic()
        if due_only and now - self._flushed < LOG_FLUSH_S:
            return
        self._flushed = now
        if not self._lines or self._fd < 0:
            return
        data = memoryview("".join(self._lines).encode())
        self._lines = []
        try:
            while data:
                data = data[os.write(self._fd, data):]
        except OSError as e:
            os.close(self._fd)
            self._fd = -1  # nothing more is written: the lines of the flushes before stay whole
            raise output_error(e, self.path, "--faults-log") from e

    def close(self) -> None:
        """Write what is left and close the file."""
        if self._fd < 0:
            return
        try:
            self.flush()
        finally:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1


def _monitor(args: argparse.Namespace) -> int:
    from mechanical.link import LinkReader, load_link_description
    from mechanical.link.reader import description_notes

    _checks(args)
    check_link_named(args.link)
    description = load_link_description(args.link_config)
    reader = LinkReader(args.link, description, n_cameras=args.cameras, source="link", wait_for_port=args.wait)
    reader.open()
    events, exposures, sensors = [], 0, {}
    t0 = time.monotonic()
    stopped_by: list[int] = []

    def on_signal(signum, frame) -> None:
        stopped_by.append(signum)

    old = catch_signals(dict.fromkeys(STOP_CODES, on_signal))  # an ignored one stays ignored
    last_line = 0.0
    try:
        while time.monotonic() - t0 < args.duration and not stopped_by:
            u = reader.poll()
            exposures += len(u.exposures)
            events += u.events
            sensors.update(u.sensors)
            for e in u.events:
                if not args.quiet:
                    _say(f"{e.arrival_s - t0:8.3f} s  {e.kind}: {json.dumps(e.data)}")
            if not args.quiet and time.monotonic() - last_line > 1.0:
                last_line = time.monotonic()
                st = reader.stats
                _say(f"{last_line - t0:8.3f} s  {plural(exposures, 'exposure')}, {plural(st.frames_ok, 'frame')} ok, "
                     f"{st.corrupt} "
                     f"corrupt, {st.lost} lost, {st.repeated} repeated, {st.out_of_order} out of order")
            time.sleep(0.005)
    finally:
        restore_signals(old)
        reader.close()
    u = reader.poll()
    exposures += len(u.exposures)
    events += u.events
    sensors.update(u.sensors)
    st = reader.stats
    # a description that is not the device's reads wrong or missing values, and no error of the link's: said here
    cameras = None if reader.hello is not None and reader.hello.n_cameras == 0 else args.cameras  # a bare card
    mismatch = description_notes(reader.hello, description, cameras, st.unknown_channels, "--cameras")
    if args.json:
        print(json.dumps({"link": args.link, "seconds": time.monotonic() - t0, "exposures": exposures,
                          "stats": st.to_json(), "hello": None if reader.hello is None else reader.hello.__dict__,
                          "description": {"source": description.source, "mismatch": mismatch},
                          "sensors": {k: v.value for k, v in reader.sensors().items()},
                          "events": [{"t": e.arrival_s - t0, "kind": e.kind, "data": e.data} for e in events]}))
    _say(f"{args.link}: {plural(exposures, 'exposure')}, {plural(st.frames_ok, 'frame')} ok, {st.corrupt} corrupt, "
         f"{st.lost} lost, "
         f"{st.repeated} repeated, {st.out_of_order} out of order, {st.bytes} bytes")
    last = reader.sensors()
    if last:  # the card's last value of each channel, in its unit (--json: sensors)
        def shown(v) -> str:
            return str(v.value) if isinstance(v.value, bool) else f"{v.value:.4g}" + (f" {v.unit}" if v.unit else "")

        _say("sensors: " + ", ".join(f"{name} {shown(v)}" for name, v in sorted(last.items())))
    for line in mismatch:
        _say(line)
    if stopped_by:
        _say(f"{stop_phrase(stopped_by[0])} at {time.monotonic() - t0:.3f} s")
        return STOP_CODES.get(stopped_by[0], 1)
    if st.frames_ok == 0:
        raise CliError(f"{args.link}: nothing intact received in {args.duration:g} s")
    return 0


@dataclass
class EmulatorProcess:
    """``ocusim hw emulate`` running in a subprocess: open :attr:`url`; :meth:`stop` ends it."""

    url: str
    process: subprocess.Popen
    folder: tempfile.TemporaryDirectory

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, then wait; its exit code (143 when it was still running)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        self.folder.cleanup()
        return code


def spawn_emulator(options: list[str] | tuple[str, ...] = (), timeout_s: float = 30.0,
                   stderr=subprocess.DEVNULL) -> EmulatorProcess:
    """Start ``ocusim hw emulate --link pty:TMP/link OPTIONS...`` in a subprocess (the other core does the twin's
    work) and wait for its pty; the URL to open is the returned :attr:`EmulatorProcess.url`.

    Args:
        options: more ``hw emulate`` options (``--maneuver``, ``--stream``, ``--faults``, ``--duration``, ...).
        timeout_s: how long to wait for the pty.
        stderr: where the emulator's messages go.

    Raises:
        CliError: the emulator ended before its pty came, or it did not come in time.
    """
    folder = tempfile.TemporaryDirectory(prefix="ocusim-link-")
    link = Path(folder.name) / "link"
    proc = subprocess.Popen([sys.executable, "-m", "ocusim", "hw", "emulate", "--link", f"pty:{link}", "--quiet",
                             *options], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=stderr)
    t0 = time.monotonic()
    while not link.is_symlink():
        if proc.poll() is not None:
            folder.cleanup()
            raise CliError(f"the emulator (ocusim hw emulate {' '.join(options)}) ended with code {proc.returncode} "
                           "before its pty was ready")
        if time.monotonic() - t0 > timeout_s:
            proc.kill()
            proc.wait()
            folder.cleanup()
            raise CliError(f"the emulator's pty did not come in {timeout_s:g} s")
        time.sleep(0.01)
    return EmulatorProcess(str(link), proc, folder)
