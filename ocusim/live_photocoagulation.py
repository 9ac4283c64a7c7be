"""``ocusim run --mode photocoagulation``: the slit-lamp laser mode live, in real time, writing a session file.

:func:`run_live_photocoagulation` builds ``ocusim.modes.photocoagulation`` over live slit-lamp settings
(``ocusim.live_slitlamp``: the window's keys and a gamepad, or the exercise's scripted barrage with ``script``),
adds the session's channels (the settings on ``/slitlamp/settings``, the retina's checksum, the checksummed
recorder) and runs it held to the wall clock (``ocusim.pacing.Governor``). The view is the slit-lamp view
(``render.slitlamp``) in a window, drawn off the loop's thread at the display rate
(``ocusim.stages.slitlamp_view.SlitLampViewThread``: the newest state, frames dropped never queued, the retina's
changed texels copied to it; the laser burns a texture of the loop's own), so the loop keeps real time; the
governor lowers the view's rate, visibly, before giving time up. Of ``ocusim run``'s sources only the devices and
the script apply, and the serial link's sensor channels (``--link``: ``ocusim.live_slitlamp.LinkSlitLampStage``),
or the same from the slit lamp's emulator (``--emulate``, with ``--faults``: :class:`SlitLampEmulator`, its sensor
card playing the exercise's scripted barrage over a pty pair, ``mechanical.link.slitlamp_source``): this mode has no
tracking cameras, so ``--camera``, ``--igtl`` and ``--maneuver`` are refused by the command line
(:data:`NOT_FOR_THIS_MODE`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ocusim.config import MAX_DURATION_S, Config, check_config, to_toml
from ocusim.loop import Unclosed
from ocusim.stages.link import EmulatorProcess

__all__ = ["NOT_FOR_THIS_MODE", "VIEW_NICE", "SlitLampEmulator", "barrage_script", "build_replay",
           "run_live_photocoagulation"]

# The view's thread (and its rasteriser's) niceness after its first frame, unless the options set one: on the
# loaded 2-core machine (load 9-11) a 10-s scripted run at 640x480 gave none of its time up at 10 (0.93-0.98 of real
# time over its whole wall, open and close included) and 3.0-6.0 s at 0 (0.57-0.73), same run, interleaved
VIEW_NICE = 10

NOT_FOR_THIS_MODE = {
    "--camera": "the slit-lamp mode tracks no instruments: it has no tracking cameras",
    "--igtl": "the slit-lamp mode has no tracked poses to stream",
    "--maneuver": "the slit lamp runs an exercise's scripted barrage (--script), not a maneuver",
    "--inline-tracking": "the slit-lamp mode has no tracking",
    "--images-every": "the slit-lamp mode has no tracking cameras",
    "--tracking-block": "the slit-lamp mode has no tracking",
    "--eager-view": "the slit-lamp view is drawn at the display rate (it follows no tracked input)",
}


def _exercise(config: Config, exercise_file: Path | None, rig):
    from ocusim.laser_exercise import load_exercise

    return load_exercise(exercise_file, rig.eye_radius_mm, rig.eye_center_mm)


def barrage_script(rig, exercise_file: Path | None = None, exercise=None, texture_px: int = 1024):
    """The exercise's scripted barrage (``ocusim.laser_script.scripted_barrage``) on ``rig``'s eye, as ``--script``
    runs it and the emulator plays it: ``exercise`` (an ``ocusim.laser_exercise.Exercise``), else the one in
    ``exercise_file`` (None: the built-in exercise); its zones from the retina texture at ``texture_px``.

    Raises:
        ConfigError: an exercise that cannot be read, a target no view of the lens reaches.
    """
    from mechanical.three_mirror import EyeFront, LensGeometry
    from ocusim.laser_exercise import Zones, load_exercise
    from ocusim.laser_script import scripted_barrage
    from ocusim.stages.laser import TexelStore
    from render.eye import retina_texture
    from render.retina import RetinaLayer

    center, radius = np.asarray(rig.eye_center_mm, float), float(rig.eye_radius_mm)
    if exercise is None:
        exercise = load_exercise(exercise_file, radius, center)
    layer = RetinaLayer(TexelStore(retina_texture(texture_px)), center)
    zones = Zones(exercise, layer.texture.source[..., :3].copy(), radius, center)
    return scripted_barrage(exercise, LensGeometry(EyeFront.for_radius(radius), center), zones)


def run_live_photocoagulation(config: Config, options, stamp: dict[str, str],
                              progress: Callable[[float, float], None] | None = None,
                              say: Callable[[str], None] | None = None,
                              check_outputs: Callable[[], None] | None = None,
                              extra_stages: Callable[[object, object, float], list] | None = None,
                              after_view_start: Callable[[], object] | None = None,
                              run_length: Callable[[float, float | None], float] | None = None):
    """Run the photocoagulation mode live and write ``options.session`` (see the module docstring), named as the
    clock starts (``ocusim.sessionfile.HeldSession``): a run that fails before (the window, the link) leaves none.

    Args:
        options: ``ocusim.live.LiveOptions`` (``script``, ``exercise_file``, ``devices``, ``window``,
            ``duration_s``, ``session``).
        extra_stages: ``(rig, writer, rate_hz)`` -> ``[(stage, hz)]``: an exercise's stage (the command line's
            ``--exercise``), called with the recorder's rate.
        after_view_start: ``ocusim.live.run_live``'s hook for starting Warp beside the view's build; this mode runs
            no Warp kernel, so it is not called.
        run_length: without ``options.duration_s``, ``(the laser exercise's duration_s, the script's end or None)``
            -> the run's length, s (``--exercise``: ``training.exercise_run.ExercisePlan.laser_run_s``); None (and
            no duration): until stopped.

    Returns:
        ``ocusim.live.LiveResult``.

    Raises:
        OcusimError: a bad configuration, rig or exercise (named); the window cannot open.
        OSError: the session file cannot be written.
    """
    from ocusim.demo import load_rig_for
    from ocusim.latency import LatencyTracker
    from ocusim.live import LiveResult, process_age_s
    from ocusim.live_slitlamp import LiveSlitLamp
    from ocusim.modes.photocoagulation import RECORDER_HZ, build
    from ocusim.pacing import Governor
    from ocusim.session import Session
    from ocusim.sessionfile import HeldSession
    from ocusim.stages.link import link_attachment
    from ocusim.stages.session_checks import LatencyRecorderStage, TissueChecksumStage

    t_main = process_age_s()
    t0 = time.perf_counter()
    marks = {"to_main_s": t_main}
    check_config(config, duration=False)
    initial = initial_settings(config)
    rig = load_rig_for(config)
    exercise = _exercise(config, options.exercise_file, rig)
    notes: list[str] = []
    if options.script or options.source == "emulate":
        from ocusim.laser_script import configured_laser_note

        note = configured_laser_note(config)
        if note is not None:
            notes.append(note)
    latency = LatencyTracker()
    texture_px = 1024
    devices: list = []
    window_input = None
    emulator = None
    if options.source == "link":
        notes.append(f"the slit lamp from the serial link's sensor channels ({options.link}); the keys and the "
                     "gamepad are off")
    elif options.source == "emulate":
        # started now, connected when the run opens: the emulator's aiming of the barrage overlaps the mode's build
        emulator = SlitLampEmulator(config, options)
        notes.append("the slit lamp from the emulator's sensor card playing the exercise's scripted barrage over a "
                     "pty" + (f" with faults {options.faults}" if options.faults else "") + "; the keys and the "
                     "gamepad are off")
    elif not options.script:
        from ocusim.stages.inputs import KEYS_ENV, WindowInput, open_devices

        if options.window and "keyboard" in options.devices:
            window_input = WindowInput(True, "mouse" in options.devices)
            os.environ[KEYS_ENV] = window_input.path
            devices.append(window_input)
        elif "keyboard" in options.devices or "mouse" in options.devices:
            notes.append("keyboard and mouse come through the live window: without --window they are off")
        if "mouse" in options.devices:
            notes.append("mouse: the slit lamp is driven by its keys, a gamepad or the script; the mouse moves "
                         "nothing in this mode")
        more, dev_notes, _ = open_devices([d for d in options.devices if d == "gamepad"], window=False)
        devices += more
        notes += dev_notes
        if "spacemouse" in options.devices:
            notes.append("spacemouse: not used by the slit-lamp mode")
        if not devices:
            notes.append("no input device: the slit lamp holds still")
    marks["source_s"] = time.perf_counter() - t0
    try:
        if check_outputs is not None:
            check_outputs()
        extra = {"mode": "photocoagulation",
                 "inputs": "script" if options.script else options.source if options.source in ("link", "emulate")
                 else "devices"}
        from ocusim.interrupts import sigint_held

        # held under a hidden name until the clock starts: a run that fails to start leaves no session file
        with sigint_held():  # the file is created whole (header, attachments, channels), a Ctrl-C handed on after
            session = HeldSession(options.session, rig, dict(stamp) | extra, to_toml(config), exercise.text,
                                  link_attachment(options))
        writer = session.writer
        if session.swept:
            notes.append(f"deleted {len(session.swept)} hidden file(s) left by runs killed while starting: "
                         + ", ".join(p.name for p in session.swept))
    except BaseException:
        for d in devices:
            d.close()
        if emulator is not None:
            emulator.close()
        raise
    marks["session_s"] = time.perf_counter() - t0
    window = None
    try:
        script = barrage_script(rig, exercise=exercise, texture_px=texture_px) if options.script else None
        if options.duration_s is not None:
            duration = options.duration_s
        elif run_length is not None:
            duration = run_length(exercise.duration_s, None if script is None else script.end_s)
            notes.append(f"the exercise runs {duration:.3f} s: its laser exercise's duration_s = "
                         f"{exercise.duration_s:g} s ({exercise.source})"
                         + ("" if script is None else f", the scripted barrage's last change at {script.end_s:.3f} s "
                                                      "and half a second for its last burn to whiten")
                         + ", whichever ends first, at most the curriculum exercise's own duration_s (--duration S to "
                           "choose)")
        else:
            duration = MAX_DURATION_S
        lamp = LiveSlitLamp(initial, "input", script)
        render = config.render.enabled and options.window is not None
        if render:  # first: the renderer and the window build in the view's thread while the mode builds
            window = _view(config, options, rig, texture_px, latency)
        # headless: the laser burns a texture of the loop's own, whose changes the view's thread copies into its
        # renderer's at each frame (the view draws off the loop: ocusim.stages.slitlamp_view.SlitLampViewThread)
        run = build(config, exercise, lamp, None, rig=rig, texture_px=texture_px, end_s=duration, render=False,
                    out_dir=None)
        # the inputs' latency is measured to the view's frames: without a view no input waits for one
        link_end = _session_stages(run, writer, options, latency if window is not None else None, lamp, devices,
                                   extra_stages, rig, emulator)
    except BaseException:
        session.discard()
        for d in devices:
            d.close()
        if emulator is not None:
            emulator.close()
        if window is not None:
            window.shutdown()
        raise
    try:
        loop, sim = run.loop, run.sim
        if window is not None:
            window.bind(run.stages["slitlamp"], run.stages["laser"].photo.layer)
            # called at 4x the display rate: a due frame starts within a quarter of a frame of the thread being free
            loop.add(window, min(float(loop.base_hz), 4.0 * config.render.display_hz))
        loop.add(TissueChecksumStage(loop.base_hz, writer), loop.base_hz)
        loop.add(LatencyRecorderStage(latency, writer), min(RECORDER_HZ, loop.base_hz))
        for stage, hz in (extra_stages(rig, writer, min(RECORDER_HZ, loop.base_hz)) if extra_stages else []):
            loop.add(stage, hz)
        marks["build_s"] = time.perf_counter() - t0
        governor = Governor(loop, sim, window, None, config.render.display_hz, say)
        if script is not None:
            source = script.name
        elif options.source == "link":
            source = f"slit lamp over the link {options.link}"
        elif options.source == "emulate":
            source = "slit lamp from the emulator over a pty"
        else:
            source = "slit lamp (" + (", ".join(type(d).__name__ for d in devices) or "no device") + ")"

        def on_open() -> None:
            # the stages' open: the view's scene, the link (the emulator's pty): the first frame's third part
            marks["open_s"] = time.perf_counter() - t0 - marks["build_s"]
            if link_end is not None:
                link_end.started_s = time.monotonic()
            session.publish()  # every stage open (the window, the link): from here on the run keeps its file
            governor.begin()

        result = Session(loop, sim, paced=False, mode="photocoagulation", source=source).run(
            duration, progress, pace=governor, on_open=on_open)
    except BaseException:
        session.discard()  # before the clock (a stage that did not open): the run never started; after, kept
        raise
    counts: dict[str, int] = {}
    for e in sim.events.events:
        counts[e.kind] = counts.get(e.kind, 0) + 1
    verdict = governor.verdict(result.simulated_s, result.wall_s)
    if verdict is not None:
        notes.append(verdict)
    first = None
    if window is not None and window.first_frame_s is not None:
        first = t_main + (window.first_frame_s - t0)
    laser = run.stages["laser"]
    shots = [s.data for s in laser.shots]
    if link_end is not None:
        notes += link_end.notes
    if emulator is not None:
        notes += emulator.notes
    inputs = run.stages.get("inputs")
    notes += list(getattr(getattr(inputs, "inputs", inputs), "notes", None) or [])  # a gamepad unplugged, back
    return LiveResult(
        session=options.session, source=source, simulated_s=result.simulated_s, wall_s=result.wall_s,
        stopped_by=result.stopped_by, stop_sender=result.stop_sender, timings=result.timings,
        real_time_ratio=result.simulated_s / result.wall_s if result.wall_s > 0 else 0.0, first_frame_s=first,
        start=marks, latency=latency.summary(),
        view=None if window is None else {"drawn": window.drawn, "dropped": window.dropped, "skipped": window.skipped,
                                          "draw_ms": sorted(window.draw_ms)[len(window.draw_ms) // 2]
                                          if window.draw_ms else None},
        degraded=governor.notes, set_back_s=governor.set_back_s, behind_s=governor.behind_s, events=counts,
        tissue={"shots": len(shots), "burns": sum(1 for s in shots if s["grade"] != "none")}, notes=notes,
        inputs=None if options.script else {"devices": [type(d).__name__ for d in devices] or
                                            ([options.source] if options.source in ("link", "emulate") else []),
                                            "moves": run.stages["inputs"].moves}
        | ({} if link_end is None or link_end.counts is None else {"link": link_end.counts}))


# the [controls] keys that start the slit lamp's settings of the same name (the slit lamp's ranges are narrower than
# the controls' own, which are every mode's), with what their range is said as
CONTROLS_TO_SLITLAMP = {"laser_spot_um": ("the slit lamp's laser spots are", ""),
                        "laser_power_mw": ("the slit lamp's laser fires", ""),
                        "laser_duration_ms": ("the slit lamp's laser fires", ""),
                        "slit_width_mm": ("the slit lamp's slit is", " wide"),
                        "slit_height_mm": ("the slit lamp's slit is", " high"),
                        "lamp": ("the slit lamp's lamp's power is", "")}


def initial_settings(config: Config):
    """The slit lamp's settings at the start of a run: ``[controls]``' laser (spot, power, duration), slit (width,
    height) and lamp, the rest the slit lamp's defaults.

    Raises:
        ConfigError: a ``[controls]`` value outside the slit lamp's range (the controls' own ranges are wider: they
            are every mode's), naming the file that set it and the key, as the endolaser's check does.
    """
    from mechanical.settings import show
    from mechanical.slitlamp import SlitLampSettings
    from ocusim.config import source_of
    from ocusim.errors import ConfigError

    c = config.controls
    values = {}
    ranges = {f.name: f.metadata.get("range") for f in dataclasses.fields(SlitLampSettings)}
    for name, (what, after) in CONTROLS_TO_SLITLAMP.items():
        value = float(getattr(c, name))
        rng = ranges[name]
        if not rng.lo <= value <= rng.hi:
            unit = f" {rng.unit}" if rng.unit else ""
            raise ConfigError(f"{source_of(config, 'controls', name)}: [controls] {name} = {show(value)}: {what} "
                              f"{rng.lo:g}-{rng.hi:g}{unit}{after} (in the photocoagulation mode)")
        values[name] = value
    return SlitLampSettings(**values)


def _view(config: Config, options, rig, texture_px: int, latency):
    """The slit-lamp view in a thread of its own at the display rate (``SlitLampViewThread``), its thread started:
    the renderer's build overlaps with what is left to build (the run's stages are bound to it once built)."""
    from ocusim.stages.slitlamp_view import SlitLampDraw, SlitLampViewThread

    r = config.render
    raster = options.raster_threads
    if raster is None and "LP_NUM_THREADS" not in os.environ:
        # the software GL's threads bounded to all cores but one, as the vitrectomy mode's view (ocusim.live): the
        # loop keeps a core however hard the view draws
        raster = max(1, (os.cpu_count() or 2) - 1)
    if raster is not None:
        os.environ["LP_NUM_THREADS"] = str(int(raster))
    inner = SlitLampDraw(r.width, r.height, options.window, texture_px, rig.eye_radius_mm, rig.eye_center_mm)
    view = SlitLampViewThread(inner, None, None, latency, display_hz=r.display_hz,
                              nice=options.view_nice or VIEW_NICE)
    view.start()
    return view


def _session_stages(run, writer, options, latency, lamp, devices, extra_stages, rig, emulator=None):
    """The live run's stages around the mode's: the inputs first (before the slit lamp reads them), the settings'
    recorder after it, the retina as the session's tissue, the checksummed recorder; just before it closes
    (``ocusim.stages.link.RecorderAfterEnds``), the link's end (``ocusim.stages.link.LinkEnd``, returned; else None)
    and the laser's exercise end, so that the events they add are written, before ``run_end``."""
    from ocusim.live_slitlamp import RetinaTissue, SettingsRecorderStage, SlitLampInputStage
    from ocusim.modes.photocoagulation import RECORDER_HZ
    from ocusim.stages.link import RecorderAfterEnds
    from ocusim.stages.recorder import RecorderStage

    loop, sim = run.loop, run.sim
    link_end = None
    if options.source in ("link", "emulate"):
        from ocusim.live_slitlamp import LinkSlitLampStage

        stage = LinkSlitLampStage(lamp, options.link, link_description(options), latency=latency)
        first = [stage] if emulator is None else [_EmulatorStage(stage, emulator), stage]
        loop.replace("slitlamp", _Chain("slitlamp", *first, run.stages["slitlamp"]))
        run.stages[stage.name] = stage
        link_end = _link_end(stage, emulator is not None)
    elif not options.script:
        stage = SlitLampInputStage(lamp, devices, latency)
        loop.replace("slitlamp", _Chain("slitlamp", stage, run.stages["slitlamp"]))
        run.stages[stage.name] = stage
    rec = SettingsRecorderStage(run.stages["slitlamp"], writer)
    loop.add(rec, loop.base_hz)
    sim.tissues["retina"] = RetinaTissue(run.stages["laser"].photo.layer)
    # the laser closes after the recorder: its exercise's end (a run stopped before it) is added just before
    laser = _LaserEnd(run.stages["laser"])
    loop.replace("laser", laser)
    ends = [] if link_end is None else [link_end.finish]
    ends.append(laser.finish)
    loop.add(RecorderAfterEnds(RecorderStage(writer, checksum=True), loop, *ends), min(RECORDER_HZ, loop.base_hz))
    return link_end


def link_description(options):
    """The description the host reads the slit lamp's link with: ``options.link_config``'s (default the built-in
    card's); the emulator's card (``--emulate``) is that one completed as the emulator completes it
    (``mechanical.link.slitlamp_description``), so that both read one card.

    Raises:
        mechanical.link.LinkDescriptionError: the file cannot be read, or a key is wrong (named).
    """
    from mechanical.link import load_link_description, slitlamp_description

    description = load_link_description(options.link_config)
    return slitlamp_description(description) if options.source == "emulate" else description


def _link_end(stage, emulated: bool):
    """The slit lamp's link's end (``ocusim.stages.link.LinkEnd``: its last events, a last ``link_errors``, all
    before ``run_end``), its line for the notes as the vitrectomy mode's."""
    from ocusim.stages.link import LinkEnd

    def line(st) -> str:
        dropped = getattr(stage, "dropped", 0)
        return (f"link: {st.frames_ok} frames, {st.corrupt} corrupt, {st.lost} lost, {st.repeated} repeated, "
                f"{st.out_of_order} out of order; {st.sensor_packets} sensor packets"
                + (f", {dropped} switch changes dropped" if dropped else ""))

    return LinkEnd(stage, line, "the slit lamp held its settings", emulated=emulated, cameras=False)


class _LaserEnd:
    """The live run's laser stage, its exercise's end (``laser_exercise_end``) added as the recorder closes
    (:meth:`finish`, ``ocusim.stages.link.RecorderAfterEnds``) when the run stopped before the exercise's end (an
    interrupt): at the laser's last tick, as its replay, which ends there, adds it (the stage's own close would add
    it after the recorder's, never written, and at the run's end)."""

    name = "laser"

    def __init__(self, laser):
        self.laser = laser
        self._t: float | None = None  # the last tick's

    def __getattr__(self, name):
        if name == "laser":
            raise AttributeError(name)
        return getattr(self.laser, name)

    def open(self, sim) -> None:
        self.laser.open(sim)

    def run(self, tick, sim) -> None:
        self.laser.run(tick, sim)
        self._t = tick.t

    def finish(self, sim, t: float) -> None:
        """End the exercise (once) at the laser's last tick, as the stage does at a tick when the run stops."""
        if self.laser._ended:
            return
        if self._t is None:
            self.laser.close()  # no tick ran: at the run's last event, as its replay's close
        else:
            self.laser._end(self._t, sim.events)

    def close(self) -> None:
        self.laser.close()


class SlitLampEmulator(EmulatorProcess):
    """The slit lamp's emulator in a process of its own (``python -m ocusim.link_emulator --mode photocoagulation``:
    the sensor card playing the exercise's scripted barrage on a fresh pty pair, with ``options.faults``), started
    at once; :meth:`url` waits for its pty, :meth:`start` (the run's first tick) starts its device time, :meth:`close`
    ends it and notes what it sent in :attr:`notes` (``ocusim.stages.link.EmulatorProcess``).

    Raises:
        StageError: the emulator did not start (at :meth:`url`: its reason).
    """

    def __init__(self, config: Config, options):
        args = ["--mode", "photocoagulation", "--seed", str(config.demo.seed)]
        if options.faults:
            args += ["--faults", options.faults]
        if options.duration_s is not None:
            args += ["--duration", repr(float(options.duration_s) + 1.0)]
        if config.rig:
            args += ["--rig", str(config.rig)]
        if options.exercise_file is not None:
            args += ["--exercise", str(options.exercise_file)]
        if options.link_config is not None:
            args += ["--link-config", str(Path(options.link_config).resolve())]
        self.notes: list[str] = []
        super().__init__(args, "the slit lamp's emulator")

    def close(self) -> None:
        """End the emulator (its stdin closed) and note what it sent; idempotent."""
        note = super().close()
        if note is not None:
            self.notes.append(note)


class _EmulatorStage:
    """The slit lamp's emulator as a stage before the link stage that reads it: the link stage's url set from the
    emulator's pty at :meth:`open`, the emulator's device time started at the first tick, the emulator ended at
    :meth:`close`."""

    name = "emulator"

    def __init__(self, link, emulator: SlitLampEmulator):
        self.link, self.emulator = link, emulator

    def open(self, sim) -> None:
        self.link.url = self.emulator.url()

    def run(self, tick, sim) -> None:
        self.emulator.start()

    def close(self) -> None:
        self.emulator.close()


class _Chain:
    """Stages run as one, in the place and at the rate of the stage named ``name`` (the devices polled just before
    the slit-lamp stage reads them): opened and run in order, closed in reverse, every close tried (the first
    failure raised once all have been)."""

    def __init__(self, name: str, *stages):
        self.name, self.stages = name, stages

    def open(self, sim) -> None:
        for s in self.stages:
            s.open(sim)

    def run(self, tick, sim) -> None:
        for s in self.stages:
            s.run(tick, sim)

    def close(self) -> None:
        failed = None
        for s in reversed(self.stages):
            try:
                s.close()
            except BaseException as e:  # noqa: BLE001 -- the others still close; the first is raised after
                failed = failed or e
        if failed is not None:
            raise failed


def build_replay(sf, config, extra_stages=None):
    """A photocoagulation session's replay: the mode over the recorded settings (``/slitlamp/settings``), its
    exercise from the attachment, the laser ending where the run ended; the retina's checksum every second.

    Returns:
        (run, checks): the built run and its ``TissueChecksumStage``.

    Raises:
        SessionError: no settings or no exercise recorded, or ones that do not parse (named).
    """
    from ocusim.errors import ConfigError
    from ocusim.laser_exercise import parse_exercise
    from ocusim.live_slitlamp import SETTINGS_TOPIC, RetinaTissue, recorded_script
    from ocusim.modes.photocoagulation import RECORDER_HZ, build
    from ocusim.recording import EVENTS_TOPIC, MANEUVER_ATTACHMENT
    from ocusim.sessionfile import SessionError
    from ocusim.stages.session_checks import TissueChecksumStage
    from tracking.replay import rig_from_stream
    from tracking.stream import ScanResult

    rig = rig_from_stream(ScanResult(attachments=dict(sf.attachments)), sf.path, None)
    text = sf.attachments.get(MANEUVER_ATTACHMENT)
    if text is None:
        raise SessionError(f"{sf.path}: no {MANEUVER_ATTACHMENT} attached: the laser exercise is unknown")
    try:
        exercise = parse_exercise(text.decode(), f"{sf.path}: {MANEUVER_ATTACHMENT}", rig.eye_radius_mm,
                                  rig.eye_center_mm)
        script = recorded_script(sf.topic(SETTINGS_TOPIC), str(sf.path))
    except (ConfigError, UnicodeDecodeError) as e:
        raise SessionError(str(e)) from e
    ends = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "run_end"]
    end_s = float(ends[-1]["data"]["simulated_s"]) if ends else MAX_DURATION_S
    run = build(config, exercise, script, None, rig=rig, texture_px=1024, end_s=end_s)
    if not ends:
        # a run cut off (killed) never scored its exercise: neither does its replay when it closes
        run.loop.replace("laser", Unclosed(run.stages["laser"]))
    run.sim.tissues["retina"] = RetinaTissue(run.stages["laser"].photo.layer)
    checks = TissueChecksumStage(run.loop.base_hz)
    run.loop.add(checks, run.loop.base_hz)
    hz = min(RECORDER_HZ, run.loop.base_hz)
    for stage, rate in (extra_stages(sf, rig, hz) if extra_stages is not None else []):
        run.loop.add(stage, rate)
    return run, checks
