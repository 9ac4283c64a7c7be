"""``ocusim run``: the simulator live, in real time, with the window, writing a session file."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from mechanical.settings import plural
from ocusim.commands.common import (
    EXIT_USAGE,
    CliError,
    check_exposures,
    check_input_file,
    check_link_named,
    check_number,
    check_output,
    cuda_device_count,
    exit_code_for,
    input_files,
    output_error,
    print_stages,
    run_config,
    stage_rows,
    stamp,
)

__all__ = ["add_parser", "run"]

# --tracking-block: at least one exposure; at most a quarter second of a 250-Hz rig's exposures behind
TRACKING_BLOCK_RANGE = (1, 64)

DEVICE_NAMES = ("keyboard", "mouse", "gamepad", "spacemouse")
# the sources that take no hands input (--input refused with them): where the run's input comes from instead
INPUT_FROM = {"--link": "the serial link", "--emulate": "the emulator", "--camera": "the live cameras",
              "--maneuver": "the scripted maneuver", "--script": "the exercise's script"}


def add_parser(sub) -> None:
    """Register ``ocusim run``."""
    p = sub.add_parser("run", help="the simulator live, in real time, with the window; writes a session file",
                       description="Run the vitrectomy mode live and in real time: tracking from the virtual rig "
                                   "moved by your keyboard, mouse, gamepad or 3D mouse (default), a scripted "
                                   "maneuver (--maneuver), live cameras (--camera x3), the serial link (--link) or "
                                   "its emulator (--emulate); the membrane at 1 kHz; the microscope view in a "
                                   "window. Writes one session file (MCAP: inputs, controls, events, checksums, "
                                   "the configuration, rig and exercise attached) that `ocusim session replay` "
                                   "re-runs. Keys in the window: light pipe W/S/A/D tilt, Q/E depth; tool arrows "
                                   "tilt, R/F depth, space closes the jaw; eye I/K/J/L; P held the laser's pedal; V "
                                   "the viewing system (pupil, wide, macular). Prints the input-to-frame latency. "
                                   "Ctrl-C, SIGTERM or SIGHUP stop "
                                   "and keep a complete file; a kill keeps it up to its last second. --mode "
                                   "photocoagulation runs the slit-lamp laser instead: its view in the window, the "
                                   "slit lamp from the window's keys (base A/D W/S Q/E, lens arrows, pedal P held: "
                                   "the README's key map), a gamepad, the serial link's sensor channels (--link), "
                                   "the exercise's script (--script) or the slit lamp's emulator playing that "
                                   "script over a pty (--emulate).")
    p.add_argument("--mode", default="vitrectomy", choices=["vitrectomy", "photocoagulation"],
                   help="the mode (default vitrectomy); photocoagulation: the slit-lamp laser, its view in the "
                        "window, the slit lamp from the window's keys or a gamepad, --script, the serial link's sensor "
                        "channels (--link) or the slit lamp's emulator (--emulate, --faults); --camera, --maneuver, "
                        "--igtl are refused")
    p.add_argument("--script", action="store_true",
                   help="with --mode photocoagulation: the exercise's scripted barrage drives the slit lamp instead "
                        "of your hands")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--emulate", action="store_true",
                     help="centroid packets from the hardware emulator over a pseudo-terminal pair (with --mode "
                          "photocoagulation: the slit lamp's sensor card playing the exercise's scripted barrage)")
    src.add_argument("--link", metavar="URL", help="centroid packets and controls over the serial link "
                                                   "(a port, or any pyserial URL: socket://, loop://, a pty)")
    src.add_argument("--camera", action="append", metavar="SRC",
                     help="a live camera (device number or video file), three times, one per camera")
    p.add_argument("--maneuver", metavar="NAME|FILE.toml",
                   help="the virtual rig running a scripted maneuver (peel, navigate, brisk, "
                        "core_vitrectomy, retinopexy, or a FILE.toml) instead of your hands; with "
                        "--emulate, what the emulated rig does (default peel)")
    p.add_argument("--faults", metavar="SPEC", help="with --emulate: faults to inject, e.g. "
                                                    "drop=0.01,flip=0.001,garbage=0.001,dup=0.01,burst=0.001 "
                                                    "(mechanical/link/PROTOCOL.md)")
    p.add_argument("--link-config", type=Path, metavar="LINK.toml",
                   help="with --link or --emulate: the link's description, [link] (its rates) and [[sensors]] (the "
                        "sensor card's channels and their calibration), for a rig whose card is not the built-in "
                        "one (default mechanical/link/data/link.toml); the emulator plays it, and the session "
                        "attaches it")
    p.add_argument("--input", metavar="LIST",
                   help="input devices moving the instruments (the slit lamp), comma-separated, from keyboard, "
                        "mouse, gamepad, spacemouse (default all; those absent are named and skipped); refused "
                        "with --link, --emulate, --camera, --maneuver and --script, which take no hands input")
    p.add_argument("--session", type=Path, metavar="FILE.mcap",
                   help="the session file (default sessions/<UTC time>.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --session file")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: until stopped)")
    p.add_argument("--window", choices=["side_by_side", "two"],
                   help="the pair side by side (default) or one window an eye; refused with --no-window or "
                        "--no-render")
    p.add_argument("--no-window", action="store_true",
                   help="no window: the vitrectomy view is still drawn, headless (its cost and latency measured); "
                        "with --mode photocoagulation, no view at all")
    p.add_argument("--no-render", action="store_true", help="no view at all")
    p.add_argument("--igtl", type=int, metavar="PORT", help="stream the tracked poses as OpenIGTLink TRANSFORM "
                                                            "messages on this TCP port (0: any free one)")
    p.add_argument("--igtl-host", metavar="HOST",
                   help="with --igtl: the address the OpenIGTLink server listens on (default 127.0.0.1: this "
                        "machine only; 0.0.0.0 opens it to the network, unauthenticated)")
    p.add_argument("--inline-tracking", action="store_true",
                   help="track in the loop's thread, frame by frame (default: in a process of its own beside the "
                        "physics, four exposures at a time and four behind)")
    p.add_argument("--tracking-block", type=int, metavar="N",
                   help=f"exposures the tracking process tracks together, and as many behind (default 4, "
                        f"{TRACKING_BLOCK_RANGE[0]}..{TRACKING_BLOCK_RANGE[1]}): fewer cut the delay and cost CPU")
    p.add_argument("--eager-view", action="store_true",
                   help="draw a view frame as soon as the view is free and an input waits, while the view runs at "
                        "its full rate (default: at the display rate's next slot)")
    p.add_argument("--seed", type=int, metavar="N",
                   help="seed of the virtual rig's sensor noise and of the emulator (default 0); with --mode "
                        "photocoagulation also the patient's eye movements; refused with --link or --camera in the "
                        "vitrectomy mode, where the noise is the real sensors' own")
    p.add_argument("--images-every", type=float, metavar="S", help="raw camera frames into the session every S "
                                                                   "seconds (default 0: none); the virtual rig's "
                                                                   "only: refused with --link, --emulate, --camera")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig.toml to use instead of the built-in rig")
    p.add_argument("--config", type=Path, metavar="C.toml", help="configuration TOML")
    p.add_argument("--device", choices=["cpu", "cuda"], help="Warp device of the tissue physics (default cpu)")
    p.add_argument("--exercise", metavar="NAME",
                   help="an exercise of the curriculum (ocusim exercise list): its configuration, targets and "
                        "score; needs a login (ocusim login), and the session is recorded under that user")
    p.add_argument("--db", metavar="URL", help="with --exercise: the training records (default $OCUSIM_DB, else "
                                               "the SQLite file in the user's data folder)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no status lines")


def _refuse_for_photocoagulation(args: argparse.Namespace) -> None:
    """The options that do not apply to the slit-lamp mode, refused one at a time (and --script without it)."""
    from ocusim.live_photocoagulation import NOT_FOR_THIS_MODE

    if args.mode != "photocoagulation":
        if args.script:
            raise CliError("--script: only with --mode photocoagulation (the vitrectomy mode's script is "
                           "--maneuver)", EXIT_USAGE)
        return
    if args.link and args.script:
        raise CliError("--script with --link: the slit lamp follows one source, the script or the link", EXIT_USAGE)
    if args.emulate and args.script:
        raise CliError("--script with --emulate: the emulator plays the exercise's script over the link itself; "
                       "give one of them", EXIT_USAGE)
    given = {"--camera": args.camera, "--igtl": args.igtl, "--maneuver": args.maneuver,
             "--inline-tracking": args.inline_tracking or None, "--images-every": args.images_every,
             "--tracking-block": args.tracking_block, "--eager-view": args.eager_view or None}
    for option, value in given.items():
        if value is not None:
            raise CliError(f"{option} with --mode photocoagulation: {NOT_FOR_THIS_MODE[option]}", EXIT_USAGE)


def _options(args: argparse.Namespace):
    from ocusim.live import LiveOptions

    devices = list(DEVICE_NAMES) if args.input is None else [d.strip() for d in args.input.split(",") if d.strip()]
    bad = [d for d in devices if d not in DEVICE_NAMES]
    if bad:
        raise CliError(f"--input {args.input}: {', '.join(bad)} unknown (known: {', '.join(DEVICE_NAMES)})",
                       EXIT_USAGE)
    lo, hi = TRACKING_BLOCK_RANGE
    if args.tracking_block is not None and not lo <= args.tracking_block <= hi:
        raise CliError(f"--tracking-block {args.tracking_block}: from {lo} to {hi} exposures", EXIT_USAGE)
    if args.tracking_block is not None and args.inline_tracking:
        raise CliError("--tracking-block with --inline-tracking: the loop's own tracking takes one exposure at a "
                       "time", EXIT_USAGE)
    if args.eager_view and args.no_render:
        raise CliError("--eager-view with --no-render: there is no view to draw", EXIT_USAGE)
    if args.camera is not None and len(args.camera) != 3:
        given = {1: "once", 2: "twice"}.get(len(args.camera), f"{len(args.camera)} times")
        raise CliError(f"--camera given {given}: give it three times, one per camera of the rig", EXIT_USAGE)
    if args.faults is not None and not args.emulate:
        raise CliError("--faults: only with --emulate", EXIT_USAGE)
    if args.link_config is not None and not (args.link or args.emulate):
        raise CliError("--link-config: only with --link or --emulate (it describes the serial link's device)",
                       EXIT_USAGE)
    _refuse_ignored(args)
    if args.maneuver is not None and (args.link or args.camera):
        raise CliError("--maneuver: with the virtual rig or --emulate, not with --link or --camera", EXIT_USAGE)
    if args.faults:
        from mechanical.link import FaultSpecError, parse_faults

        try:
            parse_faults(args.faults)
        except FaultSpecError as e:
            raise CliError(str(e), EXIT_USAGE) from e
    if args.igtl is not None:
        from mechanical.settings import Range

        check_number("--igtl", args.igtl, Range(lo=0, hi=65535))
    source = "emulate" if args.emulate else "link" if args.link else "cameras" if args.camera else "twin"
    session = args.session or Path("sessions") / time.strftime("%Y%m%dT%H%M%SZ.mcap", time.gmtime())
    if session.suffix != ".mcap":
        raise CliError(f"--session {session}: a session is an .mcap file", EXIT_USAGE)
    window = None if args.no_window or args.no_render else args.window or "side_by_side"
    return LiveOptions(session=session, duration_s=args.duration, source=source, maneuver=args.maneuver,
                       devices=devices, cameras=list(args.camera or []), link=args.link, window=window,
                       igtl_port=args.igtl, igtl_host=args.igtl_host or "127.0.0.1", faults=args.faults or "",
                       pipeline_tracking=not args.inline_tracking, mode=args.mode, script=args.script,
                       tracking_block=args.tracking_block, eager_view=args.eager_view, link_config=args.link_config)


def _refuse_ignored(args: argparse.Namespace) -> None:
    """Options that another one makes contradictory or without effect, refused one at a time (exit 2), before
    anything is written, as ``--faults`` without ``--emulate`` is."""
    if args.window is not None and (args.no_window or args.no_render):
        other = "--no-window" if args.no_window else "--no-render"
        raise CliError(f"--window {args.window} with {other}: {other} opens no window; give one of them", EXIT_USAGE)
    if args.igtl_host is not None and args.igtl is None:
        raise CliError(f"--igtl-host {args.igtl_host}: only with --igtl PORT (the OpenIGTLink server it places)",
                       EXIT_USAGE)
    if args.input is not None:
        hands_off = next((o for o, given in (("--link", args.link is not None), ("--emulate", args.emulate),
                                             ("--camera", args.camera is not None),
                                             ("--maneuver", args.maneuver is not None), ("--script", args.script))
                          if given), None)
        if hands_off is not None:
            raise CliError(f"--input {args.input} with {hands_off}: the devices move nothing when the run's input "
                           f"comes from {INPUT_FROM[hands_off]}; give one of them", EXIT_USAGE)
    real = "--link" if args.link is not None else "--camera" if args.camera is not None else None
    if args.seed is not None and real is not None and args.mode != "photocoagulation":
        raise CliError(f"--seed with {real}: the seed is the virtual rig's sensor noise (and the emulator's); "
                       f"the real sensors' noise is their own", EXIT_USAGE)
    if args.images_every is not None and (real is not None or args.emulate) and args.mode != "photocoagulation":
        raise CliError(f"--images-every with {real or '--emulate'}: only the virtual rig's cameras keep raw frames "
                       "(the link carries centroids, and live cameras' frames are not recorded)", EXIT_USAGE)


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim run``; the exit code (0; 1 a lost window, a broken source or a link that never spoke;
    129/130/143 a signal)."""
    from rich.console import Console

    from ocusim.config import apply

    console = Console(stderr=True)
    # an empty --link first: a link that names nothing is the more basic mistake than what it conflicts with
    check_link_named(args.link)
    _refuse_for_photocoagulation(args)
    options = _options(args)
    check_input_file("--maneuver", args.maneuver)
    link = _link_description(options)
    # run_config reads the options every run shares; a live run has no --source and takes no snapshots or video.
    # Over the link the vitrectomy mode's cameras run at the link's rate, checked below instead of [loop]'s.
    cameras_over_link = options.mode != "photocoagulation" and options.source in ("link", "emulate")
    args.source, args.realtime, args.window = None, False, options.window
    config = _run_config(args, exposures=not cameras_over_link)
    if cameras_over_link:
        config = _link_camera_rate(args, options, config, link)
    overrides = {"render": {"video": False, "snapshots_at_s": []}}
    if args.images_every is None:
        overrides["demo"] = {"images_every_s": 0.0}
    config = apply(config, overrides, "ocusim run")
    say = (lambda line: None) if args.quiet else (lambda line: console.print(f"[yellow]{line}[/]"))
    if args.db is not None and args.exercise is None:
        raise CliError("--db: only with --exercise", EXIT_USAGE)
    exercise = _exercise(args, config, options.session) if args.exercise is not None else None
    more = {}
    if exercise is not None:
        config = exercise.plan.config
        if args.mode == "photocoagulation":
            options = replace(options, exercise_file=Path(exercise.plan.exercise.laser_exercise))
            if options.duration_s is None:
                # the laser exercise file's duration_s (at most the exercise's; a script's end and half a second,
                # if sooner), as the cohorts run it: known once the run has read that file and built its script
                more["run_length"] = exercise.plan.laser_run_s
        elif options.duration_s is None:
            options = replace(options, duration_s=exercise.plan.duration_s)

    from ocusim.live import run_live

    if args.mode == "photocoagulation":
        from ocusim.live_photocoagulation import run_live_photocoagulation as run_live
    try:
        # Warp starts (quietly) once the view's thread is building its scene: the two overlap
        result = run_live(config, options, stamp(argv) | {"seed": str(config.demo.seed)}, say=say,
                          check_outputs=lambda: _check_session_output(options.session, args.force, input_files(args),
                                                                      parents=args.session is None),
                          after_view_start=cuda_device_count,
                          extra_stages=None if exercise is None else exercise.stages, **more)
    except OSError as e:
        raise output_error(e, options.session, "--session") from e
    summary = summarise(result)
    if exercise is not None:
        summary["exercise"] = _record(args, exercise, options.session, console)
    from ocusim.stages.link import silent_link

    summary["silent_link"] = silent_link(summary["notes"])
    if args.json:
        print(json.dumps(summary))
        for line in _endings(summary):  # what a person reading stderr must see, as without --json
            console.print(line)
    else:
        _print(console, summary, args.mode)
    code = exit_code_for(result.stopped_by)
    # the run's only input source never spoke: its session holds nothing from it (hw monitor exits 1 the same way)
    return 1 if code == 0 and summary["silent_link"] is not None else code


def _link_description(options):
    """A run over the link (``--link``, ``--emulate``): its description (``--link-config``, else the built-in one)
    read before anything is built or written, as the run will read it (the slit lamp's emulator's card completed as
    the emulator completes it); None for another source.

    Raises:
        CliError: not a file (exit 1). mechanical.link.LinkDescriptionError: not a description (file and key named).
    """
    if options.source not in ("link", "emulate"):
        return None
    check_input_file("--link-config", options.link_config)
    if options.mode == "photocoagulation":
        from ocusim.live_photocoagulation import link_description

        return link_description(options)
    from mechanical.link import load_link_description

    return load_link_description(options.link_config)


def _link_camera_rate(args: argparse.Namespace, options, config, d):
    """The vitrectomy mode over the link: its cameras expose at the link description's ``[link] camera_hz``, so that
    rate is the run's ``[loop] camera_hz`` (in the session's configuration, which its replay builds from), checked as
    that key is: at most the physics rate, ``--duration`` one exposure at least; a configuration file that sets
    another ``[loop] camera_hz`` is refused, as the link's device, not the file, sets the rate (``d``: the link's
    description, :func:`_link_description`).

    Raises:
        ocusim.ConfigError: the rate against the file's or the physics rate (one line, the files and keys named).
        CliError: ``--duration`` shorter than one exposure at that rate.
    """
    from ocusim.config import apply, source_of
    from ocusim.errors import ConfigError

    hz = float(d.settings.camera_hz)
    rate = f"[link] camera_hz of {d.source}"
    set_by = source_of(config, "loop", "camera_hz")
    if set_by != "defaults" and config.loop.camera_hz != hz:
        raise ConfigError(f"{set_by}: [loop] camera_hz = {config.loop.camera_hz:g}: over the link the cameras expose "
                          f"at the link's rate, {rate} = {hz:g} Hz (give the device's in its description: "
                          f"--link-config)")
    physics = config.loop.physics_hz
    if hz > physics:
        raise ConfigError(f"{d.source}: [link] camera_hz = {hz:g}: above [loop] physics_hz = {physics:g} Hz of "
                          f"{source_of(config, 'loop', 'physics_hz')}: a camera exposes at most once a physics tick")
    check_exposures(args, hz, rate, 1 if options.link_config is not None else EXIT_USAGE)
    return apply(config, {"loop": {"camera_hz": hz}}, d.source)


def _run_config(args: argparse.Namespace, exposures: bool = True):
    """``run_config``; in the photocoagulation mode, which has no cameras, ``--duration`` is held to one physics tick
    at least (``[loop] physics_hz``), not to one exposure of ``[loop] camera_hz``.

    Raises:
        CliError: ``--duration`` shorter than a tick (exit 2; 1 where a file set the rate, as ``check_exposures``).
    """
    if args.mode != "photocoagulation" or args.duration is None:
        return run_config(args, exposures)
    from ocusim.commands.common import check_run_options
    from ocusim.config import apply, source_of

    duration, args.duration = args.duration, None
    try:
        check_run_options(argparse.Namespace(**(vars(args) | {"duration": duration})))  # its range, first
        config = run_config(args)
    finally:
        args.duration = duration
    tick = 1.0 / config.loop.physics_hz
    if duration < tick:
        rate_from = source_of(config, "loop", "physics_hz")
        rate = "[loop] physics_hz" + ("" if rate_from == "defaults" else f" of {rate_from}")
        raise CliError(f"--duration {duration:g}: shorter than one physics tick: must be at least {tick:g} s (one "
                       f"tick at {rate} = {config.loop.physics_hz:g} Hz; the slit lamp's mode has no cameras)",
                       EXIT_USAGE if rate_from == "defaults" else 1)
    return apply(config, {"demo": {"duration_s": duration}}, "command line")


@dataclass
class _Exercise:
    """An exercise run by ``--exercise``: its plan, the logged-in user's name, and its stage once the run made it."""

    plan: object
    user: str
    stage: object = None

    def stages(self, rig, writer, camera_hz: float) -> list:
        """``run_live``'s ``extra_stages``: the exercise's stage at the camera rate (the slit-lamp mode: the
        recorder's rate)."""
        self.stage = self.plan.stage(rig.eye_radius_mm, writer)
        return [(self.stage, camera_hz)]


def _exercise(args: argparse.Namespace, config, session: Path) -> _Exercise:
    """The exercise's plan, after checking the login first (a run is not lost to a login that fails at its end).

    The curriculum is the records' (the shipped exercises and those experts added, an added one replacing a shipped
    one of its name), as ``ocusim exercise list|show`` and ``ocusim rescore`` see it. A ``session`` file that the
    records refer to (a recorded session, or one waiting in the pending queue) is refused: overwriting it would leave
    its record pointing at another file's bytes.
    """
    import training

    records, user = training.logged_in(args.db)
    try:
        curriculum = training.curriculum_with(records.exercise_texts())
        held = _held_by_records(records, session)
    finally:
        records.close()
    if args.exercise in curriculum.broken:  # in the records, but left out of the curriculum: say why, not "unknown"
        raise CliError(f"--exercise {args.exercise}: its record in the training records is broken, so the "
                       f"curriculum leaves it out ({curriculum.broken[args.exercise]}); an expert adds it again: "
                       "ocusim exercise add FILE")
    if args.exercise not in curriculum:
        raise CliError(f"--exercise {args.exercise}: not in the curriculum (known: {', '.join(curriculum)}; "
                       "ocusim exercise list)", EXIT_USAGE)
    plan = training.start_exercise(args.exercise, config, curriculum)
    if plan.exercise.mode != args.mode:
        raise CliError(f"--exercise {args.exercise}: a {plan.exercise.mode} exercise, and this run is the {args.mode} "
                       f"mode (run it with ocusim run --mode {plan.exercise.mode})", EXIT_USAGE)
    if held is not None:
        raise CliError(f"--session {session}: the training records refer to this file ({held}); a run may not "
                       "overwrite it: choose another --session")
    return _Exercise(plan, user.name)


def _check_session_output(session: Path, force: bool, inputs: list[tuple[str, Path]], parents: bool = False) -> Path:
    """``check_output`` for ``--session``, and with ``force`` never over an exercise run's session file: the training
    records point at such files (recorded, or waiting in the pending queue, or to be recorded by hand), so
    overwriting one would lose a trainee's evidence. A plain run cannot tell which records refer to it (it needs no
    login), so it refuses every such file. ``parents``: the default session's folder (``sessions/``) is created; a
    ``--session`` whose folder does not exist is refused, as every output file's is.

    Raises:
        CliError: as ``check_output``; or the file holds an exercise run (exit 1).
    """
    from training.session_data import exercise_run_in

    check_output(session, force, "--session", inputs=inputs, parents=parents)
    if force and session.is_file() and (topic := exercise_run_in(session)) is not None:
        raise CliError(f"--session {session}: holds an exercise run (its {topic}), which the training records may "
                       "refer to; --force does not overwrite it: move it away first, or choose another --session")
    return session


def _held_by_records(records, session: Path) -> str | None:
    """Which of the records refers to the file ``session`` (by its resolved path, as the records keep it): "session
    N" or "a session waiting in PENDING", or None."""
    path = str(session.resolve())
    for rec in records.sessions():
        if rec.path == path:
            return f"session {rec.id}"
    for entry in records.pending():
        try:
            queued = json.loads(entry.read_text(encoding="utf-8")).get("path")
        except (OSError, ValueError, AttributeError):
            continue  # an entry that cannot be read names no file; flush_pending says what is wrong with it
        if queued == path:
            return f"a session waiting in {entry}"
    return None


def _record(args: argparse.Namespace, exercise: _Exercise, session: Path, console) -> dict:
    """Record the scored session under the logged-in user; a database that is down queues it (said in a line)."""
    import training
    from training.curriculum import exercise_sha256

    stage, plan = exercise.stage, exercise.plan
    if stage is None or stage.result is None:
        return {"name": plan.exercise.name, "recorded": False, "why": "the run ended before the exercise started"}
    result = stage.result
    score = result.to_json()
    out = {"name": plan.exercise.name, "user": exercise.user, "score": score["score"], "passed": result.passed,
           "completed": result.completed, "ending": result.ending}
    try:
        out["record"] = training.record_session(args.db, exercise.user, session, plan.exercise.name, score,
                                                exercise_sha256(plan.exercise))
        out["recorded"] = True
    except training.DatabaseUnavailable as e:
        console.print(f"[yellow]note: {e}[/]")
        out.update(recorded=False, why=str(e))
    if not args.json:
        verdict = ("passed" if result.passed else f"not passed (pass mark {plan.exercise.pass_score:g})") \
            if result.completed else f"incomplete ({result.ending}): not passed"
        console.print(f"[bold]{plan.exercise.name}[/]: score {score['score']:.1f} / 100 for {exercise.user}, "
                      f"{verdict}" + ("" if out["recorded"] else " (not yet recorded: queued)"))
    return out


def summarise(result) -> dict:
    """The run's summary as plain JSON."""
    return {
        "session": str(result.session), "source": result.source, "simulated_s": round(result.simulated_s, 6),
        "wall_s": round(result.wall_s, 3), "real_time_ratio": round(result.real_time_ratio, 4),
        "stopped_by": result.stopped_by, "stop_sender": result.stop_sender, "first_frame_s": result.first_frame_s,
        "start": result.start,
        "input_to_frame": result.latency, "view": result.view, "degraded": result.degraded,
        "set_back_s": round(result.set_back_s, 4), "worst_behind_s": round(result.behind_s, 4),
        "stages": stage_rows(result.timings),
        "events": result.events, "tissue": result.tissue, "igtl": result.igtl, "inputs": result.inputs,
        "notes": result.notes,
    }


# what the stages' open waited for (the JSON's start.open_s), by mode
OPEN_WAITS = {"vitrectomy": "the stages' open: the wait for the view's scene, then for the tracking worker",
              "photocoagulation": "the stages' open: the wait for the view's scene, the link"}


def _endings(s: dict) -> list[str]:
    """How the run ended when it did not run to its end, and a link that never spoke: lines for stderr."""
    from rich.markup import escape

    from ocusim.interrupts import stop_phrase
    from ocusim.session import signal_of

    lines = []
    why = s["stopped_by"]
    if why is not None:
        at = f"at t = {s['simulated_s']:.3f} s: the session is complete up to there ({escape(s['session'])})"
        if (signum := signal_of(why)) is not None:  # the signal and its sender, as record and demo say them
            lines.append(f"[yellow]{escape(stop_phrase(signum, s.get('stop_sender')))}[/] {at}")
        elif why == "window closed":
            lines.append(f"window closed {at}")
        else:
            lines.append(f"[red]stopped: {escape(why)}[/] {at}")
    if s.get("silent_link") is not None:
        lines.append(f"[red]{escape(s['silent_link'])}[/]")
    return lines


def _print(console, s: dict, mode: str = "vitrectomy") -> None:
    from rich.markup import escape

    console.print(f"[bold]{s['source']}[/]: {s['simulated_s']:.3f} s simulated in {s['wall_s']:.2f} s wall "
                  f"({s['real_time_ratio']:.3f} of real time) -> {s['session']}")
    endings = _endings(s)
    if s["stopped_by"] is not None:
        console.print(endings.pop(0))
    for note in s["notes"]:
        if note != s.get("silent_link"):
            console.print(f"note: {escape(note)}")  # a note's [section] key is text, not markup
    for line in s["degraded"]:
        console.print(f"[yellow]degraded: {line}[/]")
    lat = s["input_to_frame"]
    if lat["inputs"]:
        console.print(f"input to frame: median {lat['median_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms, max "
                      f"{lat['max_ms']:.1f} ms over {plural(lat['inputs'], 'input')} and "
                      f"{plural(lat['frames'], 'frame')}")
    if s["first_frame_s"] is not None:
        st = s["start"]
        parts = [f"interpreter and imports {st['to_main_s']:.2f} s", f"build {st['build_s']:.2f} s"]
        counted = st["to_main_s"] + st["build_s"]
        if st.get("open_s") is not None:
            parts.append(f"open {st['open_s']:.2f} s ({OPEN_WAITS.get(mode, OPEN_WAITS['vitrectomy'])})")
            counted += st["open_s"]
            rest = s["first_frame_s"] - counted
            if rest >= -0.005:
                parts.append(f"{max(rest, 0.0):.2f} s from the clock's start to the frame")
        console.print(f"first frame {s['first_frame_s']:.2f} s after start: " + " + ".join(parts))
    if s["view"]:
        v = s["view"]
        console.print(f"view: {plural(v['drawn'], 'frame')} drawn, {v['dropped']} due while it drew the last "
                      f"(drawn late, from a newer state); median draw {v['draw_ms'] or 0:.1f} ms")
    print_stages(console, s["stages"])
    if s.get("events"):
        console.print("events: " + ", ".join(f"{k} {v}" for k, v in s["events"].items()))
    for line in endings:  # a link that never spoke, last: what the run lacked
        console.print(line)
