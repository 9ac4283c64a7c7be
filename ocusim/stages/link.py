"""The serial link as the run's source: centroid packets from the cameras' DSPs and the sensor card's controls
(``mechanical.link.LinkReader``), or the emulator playing the virtual rig over a pseudo-terminal pair.

:class:`LinkControlsStage` (physics rate) polls the reader without blocking: each exposure that arrived is queued, each
sensor that drives a control sets it (source ``link``; a switch, the laser's pedal, every change of it in turn,
``mechanical.link.SwitchTimeline``: a press released before the poll still presses; a device that sends changes faster
than the ticks take them loses the oldest waiting ones, never the last, each loss a ``switch_changes_dropped`` event,
:class:`SwitchDropReport`), each of the link's events (``input_lost``, ``input_recovered``, ``link_errors``) is added
at the tick. :class:`LinkCameraStage` (camera rate)
delivers the newest queued exposure as this camera tick's and drops the older ones, counted: a loop behind the device
never works through a backlog (the device sends in real time whatever the loop does, so a queue would only grow, and an
input would wait for every exposure before it), and an input waits at most one camera tick of the loop for the tick that
applies it. Each episode of drops (camera ticks in a row that found more than one exposure) is one line of the source's
notes (:data:`MAX_EPISODE_NOTES` of them, the rest counted). What the stage delivered is what the recorder writes and a
replay applies. With none queued it delivers the last one again, flagged ``fresh = False`` (the device is late or lost:
the last good input held), so that tracking, the tissue and the view go on. Corrupt, lost, repeated and out-of-order
frames never get this far: the reader drops and counts them.

With ``emulate``, the emulator runs in a process of its own (``python -m ocusim.link_emulator``: the virtual rig's
physics and cameras off this process's cores), sending on a fresh pty pair whose path it says on its first line,
from the run's first tick on (:meth:`LinkSource.start`).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

from mechanical.rig import Rig
from ocusim.errors import StageError
from ocusim.loop import Tick
from ocusim.state import Exposure, SimState

__all__ = ["MAX_EPISODE_NOTES", "SILENT_LINK", "SWITCH_REPORT_S", "EmulatorProcess", "LinkCameraStage",
           "LinkControlsStage", "LinkEnd", "LinkSource", "RecorderAfterEnds", "SwitchDropReport", "emulator_url",
           "silent_link", "silent_link_note"]

MAX_EPISODE_NOTES = 5  # episodes of stale exposures dropped noted one a line; the rest only counted
START_TIMEOUT_S = 60.0
SWITCH_REPORT_S = 1.0  # a switch's dropped changes are one event at most this often while its flood lasts
# how the note of a link that sent no intact frame in the whole run begins (silent_link_note): ocusim run exits 1
SILENT_LINK = ("nothing came over the link ", "nothing intact came over the link ")


def silent_link_note(url: str, seconds: float, stats, held: str, emulated: bool = False) -> str | None:
    """The run's note for a link that sent no intact frame while the run ran (``stats``, the reader's
    ``mechanical.link.LinkStats`` at its close, over ``seconds`` of the run's wall clock), or None when one came.
    ``held`` says what stood still for want of it ("the instruments held still")."""
    if stats.frames_ok:
        return None
    if not stats.bytes:
        ask = ("the emulator sent nothing: see its line" if emulated else
               "is the device connected and sending?")
        return f"{SILENT_LINK[0]}{url} in {seconds:.1f} s: {held}; {ask}"
    ask = ("the emulator's bytes did not parse: see its line" if emulated else
           "is it the device's port, at the link's baud rate, speaking its protocol?")
    return (f"{SILENT_LINK[1]}{url} in {seconds:.1f} s ({stats.bytes} bytes, no frame among them): {held}; "
            f"{ask}")


def silent_link(notes: list[str]) -> str | None:
    """The note of :func:`silent_link_note` among a run's ``notes``, or None."""
    return next((n for n in notes if n.startswith(SILENT_LINK)), None)


class SwitchDropReport:
    """The switches' changes dropped beyond their timelines' cap (``mechanical.link.SwitchTimeline.dropped``) as
    ``switch_changes_dropped`` events: a switch's first drop at once, then at most one event every
    :data:`SWITCH_REPORT_S` of the run's time while drops go on, and one as soon as its backlog is played out, so that
    the events' ``dropped`` sum to the timeline's count once the flood ends.

    Args:
        source: the link's name in the run (the events' ``source``).
    """

    def __init__(self, source: str):
        self.source = source
        self._told: dict[str, tuple[int, float]] = {}  # switch -> (dropped told, run s when)

    def run(self, t: float, timelines: dict, sim: SimState) -> None:
        """Add the events due at the run's time ``t`` (s) for ``timelines`` (switch name -> its timeline)."""
        for name, timeline in timelines.items():
            told, at = self._told.get(name, (0, -math.inf))
            if timeline.dropped > told and (t - at >= SWITCH_REPORT_S or timeline.pending == 0):
                sim.events.add(t, "switch_changes_dropped", source=self.source, switch=name,
                               dropped=timeline.dropped - told, total=timeline.dropped)
                self._told[name] = (timeline.dropped, t)


class LinkEnd:
    """A link's end, as the session's recorder closes (the link's stage closes only after it, too late for the file;
    :class:`RecorderAfterEnds` calls :meth:`finish`): the reader closed, what it still held added to the run's events,
    and a last ``link_errors`` with the losses since the reader's last one (the reader sums them at most once a
    second: the run's last part would be in no event), so that the run's ``link_errors`` add up to the link's own
    counts. Then ``line(stats)`` and a silent link's (:func:`silent_link_note`) into :attr:`notes`; :attr:`counts`
    the link's totals. Both modes' live runs end their link through it (:class:`LinkSource`,
    ``ocusim.live_photocoagulation``).

    Args:
        holder: what holds the ``mechanical.link.LinkReader`` as its ``reader`` (set to None once ended: its own
            close has nothing left to close). line: the link's line for the notes from its ``LinkStats``.
        held: what stood still for want of a link (the silent link's note). emulated: the link is an emulator's pty.
        notes: the list the lines go to (default a list of its own). cameras: the host makes exposures of the
            device's cameras (the vitrectomy mode), so that a hello's cameras and their rate are checked against the
            description's (``mechanical.link.reader.description_notes``).
    """

    def __init__(self, holder, line, held: str, emulated: bool = False, notes: list[str] | None = None,
                 cameras: bool = True):
        self.holder, self.line, self.held, self.emulated, self.cameras = holder, line, held, emulated, cameras
        self.started_s: float | None = None  # time.monotonic() at the run's clock start (set by the run)
        self.notes: list[str] = [] if notes is None else notes
        self.counts: dict | None = None

    def finish(self, sim: SimState | None = None, t: float = 0.0) -> None:
        """End the link (once); with ``sim``, add its last events to ``sim``'s at ``t`` (s: the run's end)."""
        from mechanical.link.reader import ERROR_KEYS, description_notes

        reader = self.holder.reader
        if reader is None:
            return
        self.holder.reader = None
        reader.close()
        st = reader.stats
        if sim is not None:
            for e in reader.poll().events:  # what came between the last tick's poll and the close
                sim.events.add(t, e.kind, **e.data)
            told = dict.fromkeys(ERROR_KEYS, 0)
            for e in sim.events.events:
                if e.kind == "link_errors" and e.data.get("source") == reader.source:
                    for k in ERROR_KEYS:
                        told[k] += int(e.data.get(k, 0))
            rest = {k: max(getattr(st, k) - told[k], 0) for k in ERROR_KEYS}
            if any(rest.values()):
                sim.events.add(t, "link_errors", source=reader.source, **rest)
        self.counts = {"frames": st.frames_ok, "bytes": st.bytes, "lost": st.lost,
                       **{k: getattr(st, k) for k in ERROR_KEYS}}
        self.notes.append(self.line(st))
        self.notes.extend(description_notes(reader.hello, reader.description,
                                            reader.n_cameras if self.cameras else None, st.unknown_channels))
        if self.started_s is not None:
            silent = silent_link_note(reader.url, time.monotonic() - self.started_s, st, self.held,
                                      emulated=self.emulated)
            if silent is not None:
                self.notes.append(silent)


class RecorderAfterEnds:
    """The session's recorder, each of ``ends`` (``end(sim, t)``: :meth:`LinkEnd.finish`, the laser's exercise end)
    called just before it closes, ``t`` the run's end (its ``run_end``'s time, else the loop's): the events they add
    (stages that close after the recorder, as the source's, would add them too late for the file) are written, placed
    before ``run_end``, which stays the run's last event.

    Args:
        recorder: the ``ocusim.stages.recorder.RecorderStage``. loop: the run's loop (its time).
    """

    name = "recorder"

    def __init__(self, recorder, loop, *ends):
        self.recorder, self.loop, self.ends = recorder, loop, list(ends)
        self._sim: SimState | None = None

    def __getattr__(self, name):  # the recorder's (frames, ...)
        if name == "recorder":
            raise AttributeError(name)
        return getattr(self.recorder, name)

    def open(self, sim: SimState) -> None:
        self._sim = sim
        self.recorder.open(sim)

    def run(self, tick: Tick, sim: SimState) -> None:
        self.recorder.run(tick, sim)

    def close(self) -> None:
        try:
            if self._sim is not None:
                self._end(self._sim)
        finally:
            self.recorder.close()

    def _end(self, sim: SimState) -> None:
        events = sim.events.events
        at = next((i for i in range(len(events) - 1, -1, -1) if events[i].kind == "run_end"), len(events))
        t = events[at].t if at < len(events) else float(self.loop.t)
        n = len(events)
        try:
            for end in self.ends:
                end(sim, t)
        finally:
            if len(events) > n and at < n:  # the run's last event stays run_end
                moved = events[n:]
                del events[n:]
                events[at:at] = moved


def emulator_url(process: subprocess.Popen, err, timeout_s: float) -> tuple[str | None, str]:
    """The link URL an emulator's process (``python -m ocusim.link_emulator``) says on its first stdout line
    (``url …``), once it has built its source and made the pty: (url, "") or (None, why not: its ``error …`` line,
    its stderr's last line if it ended — ``err``, the file its stderr goes to — or no answer within ``timeout_s``)."""
    import os
    import select

    fd = process.stdout.fileno()
    buf = b""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and b"\n" not in buf:
        if select.select([fd], [], [], 0.2)[0]:
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            buf += chunk
    first = buf.split(b"\n")[0].decode(errors="replace").strip()
    if first.startswith("url "):
        return first[4:].strip(), ""
    lines = []
    if process.poll() is not None:
        err.seek(0)
        lines = err.read().decode(errors="replace").strip().splitlines()
    return None, first.removeprefix("error ") if first else (lines[-1] if lines else
                                                             f"no answer within {timeout_s:g} s")


class EmulatorProcess:
    """The emulator in a process of its own (``python -m ocusim.link_emulator`` with ``args``), started at once, its
    stderr into a file (never a pipe nobody reads during the run: a full pipe would stall it). :meth:`url` waits for
    its pty, :meth:`start` (the run's first tick) starts its device time, :meth:`close` ends it. Both modes' live
    runs start theirs through it (:class:`LinkSource`, ``ocusim.live_photocoagulation.SlitLampEmulator``).

    Args:
        args: its command line after the module (``--maneuver peel --seed 0`` ...).
        what: names it in errors ("the emulator", "the slit lamp's emulator").
    """

    def __init__(self, args: list[str], what: str):
        import tempfile

        self.what = what
        self._err = tempfile.TemporaryFile()
        self.process: subprocess.Popen | None = subprocess.Popen(
            [sys.executable, "-m", "ocusim.link_emulator", *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=self._err)
        self._started = False

    def url(self, timeout_s: float = START_TIMEOUT_S) -> str:
        """The pty's path, once the emulator has built its source and made the pty.

        Raises:
            StageError: it did not start (its reason, one line); it is closed.
        """
        url, why = emulator_url(self.process, self._err, timeout_s)
        if url is not None:
            return url
        self.close()
        raise StageError(f"{self.what} did not start: {why}")

    def start(self) -> None:
        """The run's first tick: the device's time starts (once).

        Raises:
            StageError: it went away before.
        """
        if self._started:
            return
        self._started = True
        try:
            self.process.stdin.write(b"start\n")
            self.process.stdin.flush()
        except OSError as e:
            raise StageError(f"{self.what} went away before the run started ({e})") from e

    def close(self) -> str | None:
        """End it (its stdin closed: it stops, says what it sent, and ends; killed after 10 s) and return what it
        sent as a line for the run's notes (None: it said nothing); idempotent."""
        import json

        p = self.process
        if p is None:
            return None
        self.process = None
        try:
            out = p.communicate(timeout=10.0)[0]
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)
            out = b""
        self._err.close()
        note = None
        for line in out.decode(errors="replace").splitlines():
            if line.startswith("report "):
                r = json.loads(line[len("report "):])

                def counts(d: dict) -> str:
                    return ", ".join(f"{k} {v}" for k, v in sorted(d.items()))

                ns = r["not_sent"]
                note = (f"emulator: {sum(r['sent'].values())} frames sent ({counts(r['sent'])})"
                        + (f"; faults: {counts(r['faults'])}" if r["faults"] else "")
                        + (f"; not sent (no host connected: {ns.get('no_host', 0)}; output full: "
                           f"{ns.get('overflow', 0)})" if any(ns.values()) else ""))
        return note


LINK_ATTACHMENT = "link.toml"


def link_attachment(options) -> dict[str, tuple[str, bytes]]:
    """What a live run over the link (``options.source`` ``link`` or ``emulate``) attaches to its session: the link's
    description as read (``options.link_config``, else the built-in ``link.toml``), so that the session names the
    rates and the sensor calibration its inputs came through; nothing for another source."""
    from mechanical.link.sensors import default_link_path

    if options.source not in ("link", "emulate"):
        return {}
    path = default_link_path() if options.link_config is None else Path(options.link_config)
    return {LINK_ATTACHMENT: ("application/toml", path.read_bytes())}


class LinkSource:
    """The link (or its emulator) as a mode's source: ``stages()``, ``camera_hz``, ``rig``, ``has_truth``.

    Args:
        rig: the rig (its cameras make an exposure). config: the run's configuration (the emulator's maneuver,
            seed, sensor and duration come from ``[demo]`` and ``[sensor]``).
        url: the link's pyserial URL (None with ``emulate``). emulate: start the emulator. faults: the emulator's
            fault spec (``mechanical.link.parse_faults``), "" for none. duration_s: the emulator's device time.
        maneuver: what the emulated rig does (a built-in name or a file; default ``[demo] maneuver``).
        link_config: the link's description file (None: the built-in one), read by the host and played by the
            emulator.

    Raises:
        mechanical.link.LinkError: the port cannot be opened. StageError: the emulator did not start (its reason).
        mechanical.link.LinkDescriptionError: ``link_config`` cannot be read (its file and key named).
    """

    kind = "link"
    has_truth = False

    def __init__(self, rig: Rig, config, url: str | None = None, emulate: bool = False, faults: str = "",
                 duration_s: float | None = None, maneuver: str | None = None, rig_path: str | None = None,
                 link_config: Path | None = None):
        from mechanical.link import load_link_description

        self.rig = rig
        self.description = load_link_description(link_config)
        self.link_config = link_config
        self.camera_hz = float(self.description.settings.camera_hz)
        self.emulator: EmulatorProcess | None = None
        self.notes: list[str] = []
        maneuver = maneuver or config.demo.maneuver
        self.reader = None
        self.url = url
        if emulate:
            # started now, connected when the run opens (connect()): the emulator's start overlaps the tissue's build
            self._spawn_emulator(maneuver, config.demo.seed, faults, duration_s, rig_path)
            self.exercise_toml = f'# the emulator: the virtual rig running {maneuver!r} over a pty\n' \
                                 f'name = "emulator"\nmaneuver = "{maneuver}"\nfaults = "{faults}"\n'
            self.name = f"emulator ({maneuver}) over a pty"
        else:
            self.exercise_toml = f'# live practice over the serial link {url}\nname = "link"\n'
            self.name = f"link {url}"
        self.queue: deque = deque()
        self.dropped = 0
        self.held = 0
        self.episodes = 0  # episodes of stale exposures dropped (see the module docstring)
        # the reader's end, called by the run's recorder just before it closes (RecorderAfterEnds), else at close
        self._camera: LinkCameraStage | None = None
        self.end = LinkEnd(self, self._line, "the instruments held still", emulated=emulate, notes=self.notes)

    def connect(self) -> None:
        """Open the link (the emulator's pty once it says where it is).

        Raises:
            mechanical.link.LinkError: the port cannot be opened. StageError: the emulator did not start.
        """
        from mechanical.link import LinkReader

        if self.reader is not None:
            return
        if self.emulator is not None:
            self.url = self.emulator.url()
        self.reader = LinkReader(self.url, self.description, n_cameras=len(self.rig.cameras), source="link")
        try:
            self.reader.open()
        except BaseException:
            self.close()
            raise

    def _spawn_emulator(self, maneuver: str, seed: int, faults: str, duration_s: float | None,
                        rig_path: str | None) -> None:
        args = ["--maneuver", maneuver, "--seed", str(seed)]
        if faults:
            args += ["--faults", faults]
        if duration_s is not None:
            args += ["--duration", repr(float(duration_s) + 1.0)]
        if rig_path:
            args += ["--rig", str(rig_path)]
        if self.link_config is not None:
            args += ["--link-config", str(Path(self.link_config).resolve())]
        self.emulator = EmulatorProcess(args, "the emulator")

    def start(self) -> None:
        """The run's first tick: the emulator starts sending; what a real device sent before is dropped (counted):
        the loop was not running to show it."""
        self.end.started_s = time.monotonic()
        if self.emulator is not None:
            self.emulator.start()
        else:
            stale = self.reader.poll().exposures
            self.dropped += len(stale)

    def stages(self) -> tuple:
        """The controls and events at the physics rate, the exposures at the camera rate."""
        self._camera = LinkCameraStage(self)
        return LinkControlsStage(self), self._camera

    def _line(self, st) -> str:
        if self._camera is not None:
            self._camera._end_episode()  # the loop has stopped: an episode of drops lasting to its end is counted
        return (f"link: {st.frames_ok} frames, {st.corrupt} corrupt, {st.lost} lost, {st.repeated} repeated, "
                f"{st.out_of_order} out of order, {st.incomplete_exposures} exposures incomplete; {self.dropped} "
                f"exposures dropped behind in {self.episodes} episodes, {self.held} ticks held")

    def close(self) -> None:
        if getattr(self, "reader", None) is not None:
            self.end.finish()  # not ended by the recorder (it never opened): the notes only
        if self.emulator is not None:
            self.emulator.close()
            self.emulator = None


class LinkControlsStage:
    """Polls the reader each physics tick: exposures queued, sensor controls set, link events added."""

    name = "source"

    def __init__(self, src: LinkSource):
        self.src = src
        self._switches: dict[str, object] = {}  # a switch sensor's name -> its SwitchTimeline
        self._drops = SwitchDropReport("link")

    def open(self, sim: SimState) -> None:
        self.src.connect()

    def run(self, tick: Tick, sim: SimState) -> None:
        from mechanical.link import SwitchTimeline

        up = self.src.reader.poll()
        self.src.queue.extend(up.exposures)
        # a switch (the laser's pedal) plays every change, so that a press released before this poll still counts
        kinds = self.src.reader.description.by_channel
        values = {v.control: v.value for v in up.sensors.values()
                  if v.control and not v.held and kinds[v.channel].kind != "switch"}
        now = tick.t
        sensor_hz = self.src.reader.description.settings.sensor_hz
        for name, changes in up.switches.items():
            if changes[0].control:
                self._switches.setdefault(name, SwitchTimeline(sensor_hz)).add(
                    changes, now, up.switches_unread.get(name, 0))
        for timeline in self._switches.values():
            v = timeline.take(now)
            if v is not None:
                values[v.control] = bool(v.value)
        if values:
            from ocusim.state import CONTROL_NAMES

            known = {k: v for k, v in values.items() if k in CONTROL_NAMES}
            if known:
                sim.controls.set(tick.t, "link", **known)
        self._drops.run(now, self._switches, sim)
        for e in up.events:
            sim.events.add(tick.t, e.kind, **e.data)

    def close(self) -> None:
        self.src.close()


class LinkCameraStage:
    """Delivers the newest queued exposure and drops the older ones (see the module docstring); ``arrival_s`` and
    ``fresh`` say when it arrived (``time.perf_counter`` s) and whether it is new."""

    name = "cameras"

    def __init__(self, src: LinkSource):
        self.src = src
        self.arrival_s: float | None = None
        self.fresh = False
        self._last: list | None = None
        self._episode: list | None = None  # [first tick's t, last tick's t, exposures dropped] while one lasts

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        q = self.src.queue
        stale = len(q) - 1
        if stale > 0:
            for _ in range(stale):
                q.popleft()
            self.src.dropped += stale
            if self._episode is None:
                self._episode = [tick.t, tick.t, 0]
            self._episode[1] = tick.t
            self._episode[2] += stale
        else:
            self._end_episode()
        n = len(self.src.rig.cameras)
        if q:
            e = q.popleft()
            spots = [None if s is None else np.asarray(s, float).reshape(-1, 4) for s in e.spots[:n]]
            spots += [None] * (n - len(spots))
            self._last = spots
            # the reader stamps time.monotonic(); the latency's clock is perf_counter (the same clock on Linux,
            # converted where it is not)
            self.arrival_s = e.arrival_s - time.monotonic() + time.perf_counter()
            self.fresh = True
        else:
            spots = self._last if self._last is not None else [None] * n
            self.fresh = False
            self.src.held += 1
        sim.exposure = Exposure(frame=tick.call, t=tick.t, spots=list(spots), images=[])
        sim.exposures += 1

    def _end_episode(self) -> None:
        if self._episode is None:
            return
        t0, t1, n = self._episode
        self._episode = None
        self.src.episodes += 1
        if self.src.episodes <= MAX_EPISODE_NOTES:
            when = f"{t0:.3f} s" if f"{t0:.3f}" == f"{t1:.3f}" else f"{t0:.3f}-{t1:.3f} s"
            self.src.notes.append(f"the loop behind the link's device at t = {when}: {n} stale "
                                  f"exposure{'s' if n != 1 else ''} dropped, the newest taken")
        elif self.src.episodes == MAX_EPISODE_NOTES + 1:
            self.src.notes.append(f"the loop behind the link's device more than {MAX_EPISODE_NOTES} times: the "
                                  f"other episodes of stale exposures dropped only counted (the link's line)")

    def close(self) -> None:
        self._end_episode()
