"""``ocusim run``: the vitrectomy mode live, in real time, with its session file.

:func:`run_live` builds the mode over a live source, wraps what real time needs around it and runs it held to the
wall clock (``ocusim.pacing.Governor``):

- sources: the virtual rig moved by input devices (``ocusim.stages.inputs``) or by a scripted maneuver, live
  cameras (``--camera`` x3), or centroid packets over the serial link (``--link``, ``--emulate``:
  ``ocusim.stages.link``). Whatever the source, each exposure is renumbered to the loop's camera tick and stamped
  with its arrival (``ocusim.latency``), so the session replays tick for tick.
- the view in a thread of its own (``ocusim.stages.live_view``), started first so that the scene's build overlaps
  the rest of the start; the first frame's time after the process started is measured. It runs at every exposure
  and draws at most at the display rate, from the newest state as soon as its thread is free; the software GL's
  threads are bounded to every core but one (``LP_NUM_THREADS``), so that the loop keeps a core.
- tracking beside the physics: in a process of its own, a block of exposures behind (``ocusim.tracking_worker``);
- the tissue at a rate the governor may lower (``ocusim.stages.tissue_rate``), the recorder with checksums, the
  tissue's checksum and the latency of every frame in the session file (``ocusim.sessionfile``).
- with ``igtl_port``, the tracked poses over OpenIGTLink (``ocusim.igtl``).
- with the hands (the twin moved by the devices), the controls the hands set (the forceps' jaw) are recorded on
  ``/controls`` with the device they came from as their source (``keyboard``, ``gamepad``...: :class:`HandsRigStage`),
  never as a maneuver's.

A run stopped while it is being built (a signal, a failure) closes what it started, in order: the view, the devices,
the tracking worker and the source (an emulator still starting is killed, there is nothing it would finish), then
deletes its hidden session file; a signal during that clean-up does not cut it short (``ocusim.interrupts``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mechanical.maneuvers import load_maneuver
from ocusim.config import MAX_DURATION_S, Config, check_config, to_toml
from ocusim.demo import load_rig_for, maneuver_toml
from ocusim.errors import ConfigError
from ocusim.latency import LatencyTracker
from ocusim.loop import StageTiming, Tick
from ocusim.state import Exposure, SimState

__all__ = ["HEAVY_IMPORTS", "LiveOptions", "LiveResult", "SourceStamp", "process_age_s", "run_live", "uncached_imports"]


@dataclass
class LiveOptions:
    """What ``ocusim run`` was asked for.

    Attributes:
        session: the session file to write. duration_s: simulated seconds (None: until stopped).
        source: ``twin`` (the virtual rig), ``cameras``, ``link`` or ``emulate``.
        maneuver: with ``twin``, a scripted maneuver instead of the devices (None: the devices move the hands).
        devices: input devices for ``twin`` (``ocusim.stages.inputs.DEVICES``).
        cameras: three capture sources for ``cameras``. link: the link's URL for ``link``.
        window: ``side_by_side``, ``two`` or None (headless). igtl_port / igtl_host: OpenIGTLink (None: off).
        faults: with ``emulate``, the emulator's faults (``mechanical.link.parse_faults``' spec), "" for none.
        pipeline_tracking: track in a process of its own, ``tracking_block`` exposures at a time and as far behind
            (``ocusim.tracking_worker``); off:
            in the loop's thread, as ``ocusim demo`` does.
        tracking_block: the pipelined tracking's block (None: ``ocusim.tracking_worker.BLOCK``, read as the run
            starts; in the session's stamp, so that its replay tracks the same blocks).
        eager_view: the view starts a frame as soon as it is idle and an input waits, before its display rate's
            clock (``ocusim.stages.live_view``: for a view that draws faster than the display's interval).
        link_config: with ``link`` or ``emulate``, the link's description (``mechanical.link.load_link_description``:
            its rates, its sensor card's channels and calibration; None: the built-in ``link.toml``), which the
            emulator plays too.
        view_nice: the niceness the view's threads take after its first frame (``ocusim.stages.live_view``; 0: the
            loop's priority). raster_threads: the software GL's threads (Mesa's ``LP_NUM_THREADS``; None: the
            environment's, else every core but one).
    """

    session: Path
    duration_s: float | None = None
    source: str = "twin"
    maneuver: str | None = None
    devices: list[str] = field(default_factory=lambda: ["keyboard", "mouse", "gamepad", "spacemouse"])
    cameras: list[str] = field(default_factory=list)
    link: str | None = None
    window: str | None = None
    igtl_port: int | None = None
    igtl_host: str = "127.0.0.1"
    faults: str = ""
    pipeline_tracking: bool = True
    tracking_block: int | None = None
    eager_view: bool = False
    link_config: Path | None = None
    view_nice: int = 0
    raster_threads: int | None = None
    mode: str = "vitrectomy"
    script: bool = False
    exercise_file: Path | None = None


@dataclass
class LiveResult:
    """What a live run did (see :func:`run_live`).

    Attributes:
        real_time_ratio: simulated over wall seconds of the loop (1.0: real time).
        first_frame_s: from the process's start to the first view frame handed to the display, s (None: no view).
        start: where the start went, s: ``to_main_s`` (the interpreter and imports, before ``run_live``), then from
            ``run_live``'s start: ``warp_s`` (Warp started), ``source_s`` (the source made), ``session_s`` (the file
            opened), ``build_s`` (the mode built), and ``open_s`` (the stages opened: the wait for the view's scene,
            then for the tracking worker's start).
        latency: ``ocusim.latency.LatencyTracker.summary()``.
        stop_sender: the process that sent the signal that stopped the run (``ocusim.session.SessionResult``), None
            when it was not stopped by a signal or its sender is not known (a terminal's Ctrl-C).
        view: ``{"drawn", "dropped", "skipped", "draw_ms", "viewing", "shadow_maps"}``: frames drawn, frames due
            while the thread drew the last (drawn late, from a newer state), calls with no frame due, the median draw
            (ms), the viewing system the render stage looked through at the end, the lamps' shadow maps drawn and
            kept (``{"drawn", "kept"}``: a still lamp's kept). degraded: the governor's lines.
    """

    session: Path
    source: str
    simulated_s: float
    wall_s: float
    stopped_by: str | None
    timings: list[StageTiming]
    real_time_ratio: float
    first_frame_s: float | None
    start: dict
    latency: dict
    view: dict | None
    degraded: list[str]
    set_back_s: float
    behind_s: float
    events: dict
    tissue: dict | None
    notes: list[str]
    igtl: dict | None = None
    inputs: dict | None = None
    stop_sender: str | None = None


def process_age_s() -> float:
    """Seconds since this process started (Linux: ``/proc/self/stat``; elsewhere since this module's import)."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _IMPORTED


_IMPORTED = time.perf_counter()


class SourceStamp:
    """Wraps a source's camera stage: its exposure renumbered to the loop's camera call (frame) and tick time (t),
    and registered with the latency tracker at its arrival (the inner stage's ``arrival_s`` where it has one: a
    packet's time of arrival; else when the stage delivered it); an exposure the inner stage marks ``fresh = False``
    (the last one held, nothing new came) is no input.

    ``delay_ticks``: the base ticks between an exposure's tick and the tick that applies its tracked poses (pipelined
    tracking's delay, ``ocusim.tracking_worker``): a frame shows an exposure only from there on, so the latency counts
    that wait too."""

    def __init__(self, inner, latency: LatencyTracker | None, n_cameras: int, delay_ticks: int = 0):
        self.inner, self.latency, self.n_cameras = inner, latency, n_cameras
        self.delay_ticks = int(delay_ticks)
        self.name = inner.name

    def __getattr__(self, name):
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def open(self, sim: SimState) -> None:
        self.inner.open(sim)

    def run(self, tick: Tick, sim: SimState) -> None:
        self.inner.run(tick, sim)
        exp = sim.exposure
        if exp is None:
            # the source ended at this tick (a video's end): an exposure in which no camera sent anything, as a
            # replay sees a tick with nothing recorded, so that the stages after it run as they do there
            sim.exposure = Exposure(frame=tick.call, t=tick.t, spots=[None] * self.n_cameras, images=[])
            return
        exp.frame, exp.t = tick.call, tick.t
        if self.latency is not None and getattr(self.inner, "fresh", True):
            arrival = getattr(self.inner, "arrival_s", None)
            self.latency.exposure(tick.index + self.delay_ticks, arrival, at_tick=tick.index)

    def close(self) -> None:
        self.inner.close()


def run_live(config: Config, options: LiveOptions, stamp: dict[str, str],
             progress: Callable[[float, float], None] | None = None, say: Callable[[str], None] | None = None,
             check_outputs: Callable[[], None] | None = None,
             after_view_start: Callable[[], object] | None = None,
             extra_stages: Callable[[object, object, float], list[tuple[object, float]]] | None = None) -> LiveResult:
    """Run the vitrectomy mode live (see the module docstring) and write ``options.session`` (the slit-lamp mode's
    is ``ocusim.live_photocoagulation.run_live_photocoagulation``, over the same options). The file takes its name
    as the clock starts (``ocusim.sessionfile.HeldSession``): a run that fails before (the window, the link, a device,
    the tracking worker) leaves none, and a file it was to overwrite as it was.

    ``extra_stages(rig, writer, camera_hz)`` gives stages to run after the mode's, each with its rate (Hz): an
    exercise's (the command line's ``--exercise``, from ``training``, which nothing here may import).

    ``after_view_start`` is called once the view's thread builds its scene (the command line starts Warp there,
    quietly, so that its start overlaps the scene's).

    Raises:
        OcusimError: a bad configuration, rig, maneuver, source or device (named); the view cannot open.
        OSError: the session file cannot be written.
    """
    import sys

    from ocusim.modes.vitrectomy import build, look
    from ocusim.session import Session
    from ocusim.sessionfile import HeldSession
    from ocusim.stages.link import link_attachment
    from ocusim.stages.recorder import RecorderStage
    from ocusim.stages.session_checks import LatencyRecorderStage, TissueChecksumStage
    from ocusim.stages.tissue_rate import TissueRateStage

    # The link's reader and the view are threads: a shorter switch interval than Python's 5 ms lets the reader drain
    # the port (a pty holds about 4 KB: some 70 ms of three cameras' packets) while the loop computes.
    sys.setswitchinterval(0.001)
    t_main = process_age_s()
    marks = {"to_main_s": t_main}
    t0 = time.perf_counter()
    check_config(config, duration=False)
    rig = load_rig_for(config)
    notes: list[str] = []
    latency = LatencyTracker()
    view = None
    window_input = None
    devices: list = []
    input_stage = None
    closers: list = []
    session = None
    src = None
    try:
        if config.render.enabled:
            from ocusim.stages.inputs import KEYS_ENV
            from ocusim.stages.live_view import LiveViewStage
            from ocusim.stages.render import RenderStage

            if options.source == "twin" and options.maneuver is None and options.window:
                from ocusim.stages.inputs import WindowInput

                window_input = WindowInput("keyboard" in options.devices, "mouse" in options.devices)
                closers.append(window_input)
                os.environ[KEYS_ENV] = window_input.path
            r = config.render
            # A 1024 px retina texture where a view is no wider than 800 px: the texture's build is most of the
            # view's start (1.7 s against 9.1 s for 2048 px on the 2-core machine under load).
            inner = RenderStage(rig, None, width=r.width, height=r.height, shadows=r.shadows, video=False,
                                snapshots_at_s=(), fps=r.display_hz, window=options.window,
                                texture_px=1024 if r.width <= 800 else 2048, **look(r))
            # In a thread, not a process: a spawned view (a fresh interpreter's imports) gave the first frame at
            # 24.9-25.4 s against 15.0-19.2 s in a thread and drew no faster (ocusim run --emulate, same machine,
            # minutes apart, load 8-11 on 2 cores).
            raster = options.raster_threads
            if raster is None and "LP_NUM_THREADS" not in os.environ:
                # the software GL's threads bounded to all cores but one: however hard the view draws, the loop keeps
                # a core (read when the view's thread makes its GL context, below)
                raster = max(1, (os.cpu_count() or 2) - 1)
            if raster is not None:
                os.environ["LP_NUM_THREADS"] = str(int(raster))
            view = LiveViewStage(inner, latency, display_hz=r.display_hz, nice=options.view_nice,
                                 eager=options.eager_view)
            view.start()  # the scene builds in its thread while the rest starts
        if after_view_start is not None:
            after_view_start()
        marks["warp_s"] = time.perf_counter() - t0
        src, exercise = _source(config, options, rig, notes)
        marks["source_s"] = time.perf_counter() - t0
        tracker = None
        import ocusim.tracking_worker as tracking_worker

        block = tracking_worker.BLOCK if options.tracking_block is None else options.tracking_block
        if options.pipeline_tracking:
            # its worker's start (a fresh interpreter's imports) overlaps the session's and the tissue's
            tracker = tracking_worker.PipelinedTracker(rig, block=block)
            closers.append(tracker)
        if options.source == "twin" and options.maneuver is None:
            from ocusim.stages.inputs import InputStage, open_devices

            names = [d for d in options.devices if d not in ("keyboard", "mouse")]
            devices, dev_notes, _ = open_devices(names, window=False)
            if window_input is not None:
                devices.insert(0, window_input)
                closers.remove(window_input)
            elif "keyboard" in options.devices or "mouse" in options.devices:
                dev_notes.insert(0, "keyboard and mouse come through the live window: without --window they are off")
            notes.extend(dev_notes)
            if not devices:
                notes.append("no input device: the instruments hold still")
            input_stage = InputStage(src.maneuver, devices, latency, dev_notes, viewing=config.render.viewing)
        if check_outputs is not None:
            check_outputs()
        extra = {"camera_hz": repr(float(src.camera_hz)),
                 "tracking": "pipelined" if options.pipeline_tracking else "inline"}
        if options.pipeline_tracking:
            extra["tracking_block"] = str(block)  # the exposures tracked together, and the delay in exposures
        from ocusim.interrupts import sigint_held
        from ocusim.modes.vitrectomy import as_run

        # held under a hidden name until the clock starts: a run that fails to start leaves no session file, and
        # the configuration as run (a maneuver's [vitreous], [endolaser] needs), so that the replay builds the same
        with sigint_held():  # the file is created whole (header, attachments, channels), a Ctrl-C handed on after
            session = HeldSession(options.session, rig, dict(stamp) | extra,
                                  to_toml(as_run(config, getattr(src, "maneuver", None))), exercise,
                                  link_attachment(options))
        writer = session.writer
        if session.swept:
            notes.append(f"deleted {len(session.swept)} hidden file(s) left by runs killed while starting: "
                         + ", ".join(p.name for p in session.swept))
        marks["session_s"] = time.perf_counter() - t0
        run = build(config, src, writer, track=True, tissue=True, render=False, out_dir=None, poses=False)
        loop, sim = run.loop, run.sim
        delay_ticks = 0
        if tracker is not None:
            run.stages["tracking"].tracker = tracker
            delay_ticks = tracker.delay * round(loop.base_hz / src.camera_hz)
        camera = next(s for s in loop.stages if s.name == "cameras")
        loop.replace("cameras", SourceStamp(camera, latency, len(rig.cameras), delay_ticks))
        membrane = run.stages.get("membrane")
        tissue = None
        if membrane is not None:
            implicit = config.membrane.get("integrator", "implicit") == "implicit"
            tissue = TissueRateStage(membrane, loop.base_hz, implicit)
            loop.replace("membrane", tissue)
        recorder = RecorderStage(writer, checksum=True)
        link_end = getattr(src, "end", None)  # a link's: its last events written before run_end (LinkEnd)
        if link_end is not None:
            from ocusim.stages.link import RecorderAfterEnds

            recorder = RecorderAfterEnds(recorder, loop, link_end.finish)
        loop.replace("recorder", recorder)
        if input_stage is not None:
            loop.add(input_stage, loop.base_hz)
            _record_viewing(input_stage, writer, view)
            rig_stage = next((s for s in loop.stages if s.name == "rig"), None)
            if rig_stage is not None:  # the jaw the hands close: labelled with the device, not as a maneuver's
                loop.replace("rig", HandsRigStage(rig_stage, input_stage))
        # before the view, so that it closes after it: the view's last frame (drawn while its thread is joined) is
        # written too (registered after it, a frame of a loaded machine's last tick was counted and not written)
        loop.add(LatencyRecorderStage(latency, writer), src.camera_hz)
        if view is not None:
            # at every exposure, drawing at most at the display rate: a frame starts as soon as the thread is free
            loop.add(view, min(float(loop.base_hz), max(float(src.camera_hz), config.render.display_hz)))
            if "endolaser" in run.stages:
                view.attach_endolaser(run.stages["endolaser"])  # its aiming beam, and its shots painted into the view
        igtl = None
        if options.igtl_port is not None:
            from ocusim.igtl import IgtlServer, IgtlStage

            igtl = IgtlServer(options.igtl_port, options.igtl_host)
            loop.add(IgtlStage(igtl), min(src.camera_hz, 60.0))
            where = "this machine only" if igtl.local_only else "ANY machine that can reach it: OpenIGTLink " \
                                                                "authenticates nobody"
            notes.append(f"OpenIGTLink TRANSFORM server on {igtl.host}:{igtl.port} ({where})")
            if say is not None:
                say(notes[-1])
        loop.add(TissueChecksumStage(loop.base_hz, writer), loop.base_hz)
        for stage, hz in (extra_stages(rig, writer, src.camera_hz) if extra_stages is not None else []):
            loop.add(stage, hz)
        marks["build_s"] = time.perf_counter() - t0
        from ocusim.pacing import Governor

        governor = Governor(loop, sim, view, tissue, config.render.display_hz, say)
    except BaseException:
        try:
            for c in (view, *devices, *closers):
                if c is not None and hasattr(c, "close"):
                    try:
                        c.close()
                    except Exception:  # noqa: BLE001, S110 - the first failure is the one to report
                        pass
            if src is not None:
                try:
                    _abandon_source(src, close=True)
                except Exception:  # noqa: BLE001, S110 - the first failure is the one to report
                    pass
        finally:
            if session is not None:
                session.discard()  # whatever the clean-up met: the run never started, it leaves no file
        raise
    opened = {}

    def on_open() -> None:
        if tracker is not None:
            tracker.wait_ready()  # before the clock starts: the first exposure would wait for the worker's start
        opened["t"] = time.perf_counter()
        if hasattr(src, "start"):
            src.start()
        session.publish()  # everything opened and started: from here on the run keeps its file, whatever happens
        governor.begin()

    duration = MAX_DURATION_S if options.duration_s is None else options.duration_s
    try:
        result = Session(loop, sim, paced=False, mode="vitrectomy", source=src.name).run(
            duration, progress, pace=governor, on_open=on_open)
    except BaseException:
        try:
            if "t" not in opened:
                # stopped before its clock: a source still starting is not waited for, and the view is closed even
                # where its stage never opened (the stages' close skips those)
                for close in (lambda: _abandon_source(src, close=False), getattr(view, "close", None)):
                    try:
                        if close is not None:
                            close()
                    except Exception:  # noqa: BLE001, S110 - the first failure is the one to report
                        pass
        finally:
            # before the clock (the window, the link did not open): the run never started; after, the file is kept
            session.discard()
        raise
    finally:
        for c in closers:
            c.close()
    marks["open_s"] = opened.get("t", t0) - t0 - marks["build_s"]
    first = None
    if view is not None and view.first_frame_s is not None:
        first = t_main + (view.first_frame_s - t0)
    counts: dict[str, int] = {}
    for e in sim.events.events:
        counts[e.kind] = counts.get(e.kind, 0) + 1
    notes.extend(getattr(src, "notes", []) or [])
    if input_stage is not None:  # what the devices said during the run (a gamepad unplugged, plugged in again)
        notes.extend(input_stage.notes[len(dev_notes):])
    verdict = governor.verdict(result.simulated_s, result.wall_s)
    if verdict is not None:
        notes.append(verdict)
    cold = uncached_imports()
    if cold:
        notes.append(f"{', '.join(cold)} imported from source, with no bytecode cache to read or write "
                     f"(PYTHONDONTWRITEBYTECODE): seconds of every start, the first frame's largest part; "
                     f"`uv sync --compile-bytecode` writes the caches once")
    return LiveResult(
        session=options.session, source=src.name, simulated_s=result.simulated_s, wall_s=result.wall_s,
        stopped_by=result.stopped_by, timings=result.timings,
        real_time_ratio=result.simulated_s / result.wall_s if result.wall_s > 0 else 0.0, first_frame_s=first,
        start=marks, latency=latency.summary(),
        view=None if view is None else {"drawn": view.drawn, "dropped": view.dropped, "skipped": view.skipped,
                                        "draw_ms": sorted(view.draw_ms)[len(view.draw_ms) // 2] if view.draw_ms
                                        else None, "viewing": view.inner.viewing,
                                        "shadow_maps": _shadow_maps(view.inner)},
        degraded=governor.notes, set_back_s=governor.set_back_s, behind_s=governor.behind_s, events=counts,
        tissue=None if membrane is None else membrane.summary(), notes=notes,
        igtl=None if igtl is None else {"host": igtl.host, "port": igtl.port, "sent": igtl.sent},
        inputs={"link": link_end.counts} if link_end is not None and link_end.counts is not None else
        None if input_stage is None else {"devices": [type(d).__name__ for d in devices], "moves": input_stage.moves},
        stop_sender=result.stop_sender,
    )


def _abandon_source(src, close: bool) -> None:
    """A source of a run that never started its clock: an emulator it started, never told to start (its process
    still importing, or waiting for the word), is killed rather than waited for (it ignores SIGINT, has the parent's
    SIGTERM and SIGHUP blocked, and has nothing to finish); ``close``: the source is closed too (else only one with an
    emulator, whose close is idempotent: its pipes and its stderr's file)."""
    emulator = getattr(src, "emulator", None)
    process = getattr(emulator, "process", None)
    if process is not None and process.poll() is None:
        process.kill()
    if (close or emulator is not None) and hasattr(src, "close"):
        src.close()


# the source an input device's changes are recorded with on /controls (a device's own ``source`` otherwise: the
# gamepad's): the window's input is the keyboard's and mouse's, and only the keyboard closes the jaw (space)
DEVICE_SOURCES = {"WindowInput": "keyboard", "Gamepad": "gamepad", "SpaceMouse": "spacemouse"}
HANDS_SOURCE = "hands"  # what the hands' rig sets that no device did (the instrument in the tool trocar)


def device_source(device) -> str:
    """The ``/controls`` source of a change ``device`` made (``keyboard``, ``mouse``, ``gamepad``, ``spacemouse``)."""
    return DEVICE_SOURCES.get(type(device).__name__) or getattr(device, "source", None) or type(device).__name__.lower()


class HandsRigStage:
    """The twin's rig stage (``ocusim.stages.twin.RigStage``) when the devices move the hands: the same stage, but the
    controls it sets are labelled by who set them: the jaw with the device whose button holds it closed (or, as it
    opens, the one that held it), anything else (the tool in the trocar) ``hands``. Without it every change was the
    maneuver's, as if a script had closed the jaw.

    The label is all it changes: the values, and so a replay (which applies the recorded controls whatever their
    source), are the same."""

    def __init__(self, inner, inputs):
        self.inner, self.inputs = inner, inputs
        self.name = inner.name
        self._jaw_by = HANDS_SOURCE

    def __getattr__(self, name):
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def open(self, sim: SimState) -> None:
        self.inner.open(sim)

    def _jaw_source(self) -> str:
        states = getattr(self.inputs, "_states", ())  # each device's own state, as the inputs stage last polled it
        holding = [device_source(d) for d, st in zip(self.inputs.devices, states, strict=False) if st.jaw_closed]
        if holding:
            self._jaw_by = holding[0]
        return self._jaw_by

    def run(self, tick: Tick, sim: SimState) -> None:
        controls = sim.controls
        sim.controls = _LabelledControls(controls, self._jaw_source())
        try:
            self.inner.run(tick, sim)
        finally:
            sim.controls = controls

    def close(self) -> None:
        self.inner.close()


class _LabelledControls:
    """``sim.controls`` as a stage sees it while :class:`HandsRigStage` relabels its changes: ``set`` records the
    jaw as ``jaw_by``'s and every other control as the hands'; anything else is the controls' own."""

    def __init__(self, controls, jaw_by: str):
        self._controls, self._jaw_by = controls, jaw_by

    def set(self, t: float, source: str, **values) -> None:
        jaw = {k: values.pop(k) for k in ("jaw",) if k in values}
        if values:
            self._controls.set(t, HANDS_SOURCE, **values)
        if jaw:
            self._controls.set(t, self._jaw_by, **jaw)

    def __getattr__(self, name):
        return getattr(self._controls, name)


def _shadow_maps(render_stage) -> dict[str, int] | None:
    """The lamps' shadow maps the view drew and kept (a still lamp's: ``render.passes.FastRenderer``), or None
    where it drew none."""
    renderer = getattr(render_stage, "renderer", None)
    fast = None if renderer is None else renderer.gl.renderer
    if fast is None:
        return None
    return {"drawn": fast.shadow_maps_drawn, "kept": fast.shadow_maps_kept}


HEAVY_IMPORTS = ("pyrender", "trimesh", "networkx", "scipy", "warp", "cv2")


def uncached_imports(names: tuple[str, ...] = HEAVY_IMPORTS) -> list[str]:
    """Those of the packages ``names`` this process imported whose bytecode cache does not exist while the interpreter
    may not write one (``PYTHONDONTWRITEBYTECODE``, ``-B``): each start compiles them from source again."""
    import sys

    if not sys.dont_write_bytecode:
        return []
    out = []
    for name in names:
        mod = sys.modules.get(name)
        cached = getattr(mod, "__cached__", None)
        if cached and not os.path.exists(cached):
            out.append(name)
    return out


def _record_viewing(inputs, writer, view) -> None:
    """Each change of the viewing system the devices ask for (V) goes to the view and, at its tick, into the session
    (``ocusim.stages.live_view.VIEWING_TOPIC``: an input of the run, as its controls are; the physics, and so
    ``session replay --check``, do not depend on it)."""
    from ocusim.stages.live_view import VIEWING_TOPIC, viewing_schema

    writer.channel(VIEWING_TOPIC, "ocusim.ViewingSystem", viewing_schema())

    def changed(t: float, viewing: str) -> None:
        writer.message(VIEWING_TOPIC, t, {"t": float(t), "viewing": viewing, "source": "input"})
        if view is not None:
            view.set_viewing(viewing)

    inputs.on_viewing = changed


def _source(config: Config, options: LiveOptions, rig, notes: list[str]):
    """The run's source and the exercise text to attach (the maneuver, or what moved the hands)."""
    from ocusim.modes.vitrectomy import TwinSource

    if options.source == "twin":
        if options.maneuver is not None:
            maneuver = load_maneuver(options.maneuver, rig.eye_radius_mm, seed=config.demo.seed)
            return TwinSource(rig, maneuver, config), maneuver_toml(maneuver, options.maneuver, config.demo.seed)
        from ocusim.stages.inputs import HandMotion

        motion = HandMotion(rig)
        text = f'# live practice: the instruments moved by {", ".join(options.devices)}\nname = "hands"\n' \
               f'tool = "{motion.tool}"\n'
        return TwinSource(rig, motion, config), text
    if options.source == "cameras":
        from tracking.live import CameraSources

        sources = CameraSources(options.cameras, [c.imagersize for c in rig.cameras], 1.0)
        hz = sources.rate_hz or config.loop.camera_hz
        sources.set_rate(hz)  # an image sequence's frames stamped at it
        return _CameraSource(rig, sources, hz), "# live cameras: " + " ".join(options.cameras) + "\n"
    if options.source in ("link", "emulate"):
        from ocusim.stages.link import LinkSource

        src = LinkSource(rig, config, url=options.link, emulate=options.source == "emulate", faults=options.faults,
                         duration_s=options.duration_s, maneuver=options.maneuver, rig_path=config.rig or None,
                         link_config=options.link_config)
        return src, src.exercise_toml
    raise ConfigError(f"source {options.source!r}: twin, cameras, link or emulate")


class _CameraSource:
    """Live capture sources as a mode's source (no physics stage, no truth)."""

    kind = "cameras"
    has_truth = False

    def __init__(self, rig, sources, camera_hz: float):
        self.rig, self.sources, self.camera_hz = rig, sources, camera_hz
        self.name = "cameras " + " ".join(sources.sources)

    def stages(self) -> tuple:
        from ocusim.stages.cameras import LiveCameraStage

        return None, LiveCameraStage(self.sources, 0)

    def close(self) -> None:
        self.sources.close()
