"""``ocusim session replay``: a session re-run from its file, deterministically, and checked against what it recorded.

The replay needs nothing but the file: the rig, the camera models and the configuration are its attachments; its
inputs are its records — each exposure's spots at the camera tick that applied it (a tick with nothing recorded is
an exposure in which no camera sent anything, as it was live), each control change at its time, and each change of
the tissue's rate (``tissue_rate`` events) at its base tick. Tracking, the instruments, the tissue and its events are
recomputed by the same stages as live; the view (when shown) and the latency are not part of the check (they depend
on the wall clock).

:func:`check_session` compares what the replay recomputes with what the run recorded: every event whose kind a
replay recomputes (all but ``ocusim.sessionfile.LIVE_ONLY_EVENTS``), in order, field for field, and each
``/session/tissue`` checksum at its tick, bit for bit. The first difference is named. A check stopped by a signal
(Ctrl-C, SIGTERM, SIGHUP) compares only what it replayed, up to where it stopped, and gives no verdict on the rest.
"""

from __future__ import annotations

import hashlib
import json
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocusim.errors import ConfigError
from ocusim.loop import Tick
from ocusim.recording import CONFIG_ATTACHMENT, CONTROLS_TOPIC, EVENTS_TOPIC
from ocusim.sessionfile import LIVE_ONLY_EVENTS, TISSUE_TOPIC, SessionError, SessionFile, read_session
from ocusim.state import Exposure, SimState

__all__ = ["TAPE_KEYS", "CheckResult", "ReplayControls", "ScriptedKeys", "SessionSource", "Tape", "Uncompared",
           "check_session", "load_session_config", "replay_session", "session_mode"]


def load_session_config(sf: SessionFile):
    """The run's configuration, from its ``config.toml`` attachment (the rig comes from the attachments too).

    Raises:
        SessionError: no configuration attached, or one that does not parse.
    """
    from ocusim.config import Config, apply

    data = sf.attachments.get(CONFIG_ATTACHMENT)
    if data is None:
        raise SessionError(f"{sf.path}: no {CONFIG_ATTACHMENT} attached: the run's configuration is unknown")
    try:
        doc = tomllib.loads(data.decode())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SessionError(f"{sf.path}: the attached {CONFIG_ATTACHMENT} does not parse ({e})") from e
    doc.pop("rig", None)
    try:
        return apply(Config(), doc, f"{sf.path}: {CONFIG_ATTACHMENT}")
    except ConfigError as e:
        raise SessionError(str(e)) from e


class SessionSource:
    """A session's recorded inputs as a mode's source (``stages()``, ``camera_hz``, ``rig``, ``has_truth``)."""

    kind = "session"
    has_truth = False

    def __init__(self, sf: SessionFile, config):
        from tracking.replay import rig_from_stream
        from tracking.stream import ScanResult

        self.sf = sf
        self.rig = rig_from_stream(ScanResult(attachments=dict(sf.attachments)), sf.path, None)
        n = len(self.rig.cameras)
        hz = sf.stamp.get("camera_hz")
        self.camera_hz = float(hz) if hz else float(config.loop.camera_hz)
        self.frames: dict[int, list] = {}
        for topic, _, msg in sf.messages:
            if topic.startswith("/cameras/") and topic.endswith("/spots"):
                cam = int(topic.split("/")[2])
                if cam < n:
                    spots = self.frames.setdefault(int(msg["frame"]), [None] * n)
                    spots[cam] = np.asarray(msg["spots"], dtype=float).reshape(-1, 4)
        self.controls = [m for m in sf.topic(CONTROLS_TOPIC)]
        self.n_cameras = n
        self.name = f"session {sf.path.name}"

    def stages(self) -> tuple:
        return ReplayControls(self.controls), _ReplayCameras(self)


class ReplayControls:
    """The recorded control changes, each applied at the base tick of its time (physics rate)."""

    name = "source"

    def __init__(self, changes: list[dict]):
        self.changes = changes
        self._next = 0

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        while self._next < len(self.changes) and float(self.changes[self._next]["t"]) <= tick.t + 1e-9:
            msg = self.changes[self._next]
            sim.controls.set(float(msg["t"]), str(msg.get("source", "recording")), **msg["values"])
            self._next += 1

    def close(self) -> None:
        pass


class _ReplayCameras:
    name = "cameras"

    def __init__(self, src: SessionSource):
        self.src = src

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        spots = self.src.frames.get(tick.call, [None] * self.src.n_cameras)
        sim.exposure = Exposure(frame=tick.call, t=tick.t, spots=spots, images=[])
        sim.exposures += 1

    def close(self) -> None:
        pass


@dataclass
class CheckResult:
    """What a replay found against the recording.

    Attributes:
        equal: nothing differed. difference: the first difference, in one line (None when equal).
        events_compared / tissue_compared: how many events and tissue checksums were compared.
        simulated_s: how far the replay ran, s. recorded_to_s: how far the recording goes.
        notes: what the comparison could not cover (a cut-off file, no tissue checksum).
        stopped_by: the signal's stop reason (``interrupt``, ``terminated``, ``hangup``: ``ocusim.session``) when
            one cut the replay short at ``simulated_s``, None when it ran to ``recorded_to_s``. Then only what was
            replayed is compared (the events and tissue checksums up to there), ``equal`` says nothing of the rest.
        stop_sender: who sent that signal (``ocusim.interrupts.describe_sender``), None where unknown.
        uncompared: a cut-off file's (a killed run's): up to where its checksums prove it and it was compared, and
            the records after that, left out (:class:`Uncompared`); None for a finished file.
    """

    equal: bool
    difference: str | None
    events_compared: int
    tissue_compared: int
    simulated_s: float
    recorded_to_s: float
    wall_s: float
    notes: list[str] = field(default_factory=list)
    final_tissue: dict | None = None
    stopped_by: str | None = None
    stop_sender: str | None = None
    uncompared: Uncompared | None = None


def session_mode(sf: SessionFile) -> str:
    """The mode a session ran (its stamp's ``mode``; a session without one is vitrectomy's, the first mode)."""
    return sf.stamp.get("mode", "vitrectomy")


def _build(sf: SessionFile, config, extra_stages=None):
    if session_mode(sf) == "photocoagulation":
        from ocusim.live_photocoagulation import build_replay

        run, checks = build_replay(sf, config, extra_stages)
        return run, checks, []
    from ocusim.modes.vitrectomy import build
    from ocusim.stages.session_checks import TissueChecksumStage
    from ocusim.stages.tissue_rate import TissueRateStage

    src = SessionSource(sf, config)
    closers: list = []
    run = build(config, src, None, track=True, tissue=True, render=False, out_dir=None, poses=False)
    loop = run.loop
    if sf.stamp.get("tracking") == "pipelined":  # the run tracked its blocks of exposures behind: so does its replay
        from ocusim.tracking_worker import PipelinedTracker

        raw = sf.stamp.get("tracking_block", "1")  # a session from before the blocks tracked one exposure behind
        try:
            block = int(raw)
        except ValueError:
            block = 0
        if block < 1:
            raise SessionError(f"{sf.path}: tracking_block = {raw!r} in its stamp: a whole number of exposures >= 1")
        run.stages["tracking"].tracker = PipelinedTracker(src.rig, block=block)
        closers.append(run.stages["tracking"].tracker)
    membrane = run.stages.get("membrane")
    if membrane is not None:
        tissue = TissueRateStage(membrane, loop.base_hz, implicit=True)
        for e in sf.topic(EVENTS_TOPIC):
            if e["kind"] == "tissue_rate":
                tissue.schedule(int(e["data"]["tick"]), int(round(loop.base_hz / float(e["data"]["hz"]))))
        loop.replace("membrane", tissue)
    checks = TissueChecksumStage(loop.base_hz)
    loop.add(checks, loop.base_hz)
    for stage, hz in (extra_stages(sf, src.rig, src.camera_hz) if extra_stages is not None else []):
        loop.add(stage, hz)  # after the mode's, as the live run adds them
    return run, checks, closers


def _readable(path) -> SessionFile:
    """The session, refused when tampered with or damaged inside; a file cut off (a killed run, a copy cut short)
    is replayed up to where it ends."""
    sf = read_session(path)
    if sf.tampered:
        raise SessionError(sf.tampered)
    if any(d.what not in ("truncated", "summary") for d in sf.damage):
        raise SessionError(sf.problem)
    return sf


@dataclass
class Uncompared:
    """What a check of a cut-off session (a killed run) left out: the records after the point up to which its
    checksums prove the file and a tissue checksum closes the comparison.

    Attributes:
        proven_to_s: the time of the file's last checkpoint that verified (``/session/checksum``: the records before
            it are proven), None where none did. compared_to_s: the time of the last tissue checksum compared (every
            record up to it is proven). records: the records after it, left out (checksums not counted), from
            ``from_s`` to ``to_s``. unproven: how many of them lie after the last checkpoint, which no checksum
            proves (the rest are proven, but after the last tissue checksum: nothing closes their comparison).
    """

    proven_to_s: float | None
    compared_to_s: float
    records: int
    unproven: int
    from_s: float | None
    to_s: float | None

    def to_json(self) -> dict:
        from dataclasses import asdict

        return asdict(self)

    def describe(self) -> str:
        """What was left out, in words (for the check's line)."""
        if not self.records:
            return "nothing recorded after it"
        proven = self.records - self.unproven
        why = []
        if self.unproven:
            why.append(f"{self.unproven} after its last checkpoint, which no checksum proves")
        if proven:
            why.append(f"{proven} proven but after its last proven tissue checksum")
        return (f"not comparable: the {self.records} records from t = {self.from_s:.3f} to {self.to_s:.3f} s "
                f"({'; '.join(why)})")


def _proven(sf: SessionFile) -> tuple[SessionFile, list[tuple[str, float, dict]]]:
    """A session's records that its checkpoints prove (a cut-off file keeps the intact records after its last
    checkpoint too: ``SessionFile.unproven`` of them, at its end, checksum records not counted), as a session of its
    own, and the others."""
    import dataclasses

    from ocusim.sessionfile import CHECKSUM_TOPIC

    if not sf.unproven:
        return sf, []
    i, seen = len(sf.messages), 0
    while seen < sf.unproven and i > 0:
        i -= 1
        if sf.messages[i][0] != CHECKSUM_TOPIC:
            seen += 1
    return dataclasses.replace(sf, messages=sf.messages[:i], unproven=0), sf.messages[i:]


def _length(sf: SessionFile, base_hz: int, unproven: list[tuple[str, float, dict]] | None = None
            ) -> tuple[float, list[str], Uncompared | None]:
    """How long to replay, s: the recorded run's length (its ``run_end``), or, for a cut-off file (``sf`` its proven
    records, ``unproven`` the intact ones after its last checkpoint), up to its last tissue checksum before every
    record that no checksum proves; and what that leaves out."""
    from ocusim.sessionfile import CHECKSUM_TOPIC

    notes = []
    ends = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "run_end"]
    if ends:
        return float(ends[-1]["data"]["simulated_s"]), notes, None
    unproven = [r for r in unproven or [] if r[0] != CHECKSUM_TOPIC]
    # an event is written a few ticks after its time at most (pipelined tracking's, its block behind): a tissue
    # checksum closes a comparison only where no record of a time up to it lies in the unproven part
    limit = min((t for _, t, _ in unproven), default=np.inf)
    tissue = [m for m in sf.topic(TISSUE_TOPIC) if m["t"] < limit - 1e-9]
    records = [(topic, t) for topic, t, _ in sf.messages if topic != CHECKSUM_TOPIC] + \
              [(topic, t) for topic, t, _ in unproven]
    last_t = max((t for _, t in records), default=None)
    if not tissue:
        if not sf.topic(TISSUE_TOPIC) and not any(topic == TISSUE_TOPIC for topic, _ in records):
            raise SessionError(f"{sf.path}: cut off before its first tissue checksum: nothing to compare")
        proven = "no checkpoint verified" if sf.proven_t is None else f"its checksums prove it to t = " \
                                                                       f"{sf.proven_t:.3f} s"
        raise SessionError(f"{sf.path}: cut off before its first tissue checksum that its checksums prove "
                           f"({proven}; records to t = {0.0 if last_t is None else last_t:.3f} s): nothing to "
                           "compare")
    end = tissue[-1]
    after = [t for _, t in records if t > end["t"] + 1e-9]
    left = Uncompared(proven_to_s=sf.proven_t, compared_to_s=float(end["t"]), records=len(after),
                      unproven=len(unproven), from_s=min(after, default=None), to_s=max(after, default=None))
    return (end["tick"] + 1) / base_hz, notes, left


def _norm(e: dict) -> tuple:
    return (e["t"], e["kind"], json.dumps(e["data"], sort_keys=True))


def check_session(path: str | Path, progress: Callable[[float, float], None] | None = None,
                  config: str | Path | None = None,
                  extra_stages: Callable[[SessionFile, object, float], list[tuple[object, float]]] | None = None
                  ) -> CheckResult:
    """Replay ``path`` headless and compare (see the module docstring).

    ``config`` overlays a configuration file on the attached one: the same inputs through other settings (or another
    version of the simulator), to see where the outcome first departs. ``extra_stages(session_file, rig, camera_hz)``
    gives the stages the live run added after the mode's (``ocusim.live.run_live``'s ``extra_stages``: an exercise's,
    from the command line, which knows the curriculum), each with its rate; their events are compared with the rest.

    Raises:
        SessionError: not a session, a newer format, tampered with, or damaged (named); the records before the damage
            are what :func:`ocusim.sessionfile.read_session` keeps.
    """
    from ocusim.session import SIGNAL_REASONS, Session

    sf, unproven = _proven(_readable(path))  # a cut-off file is compared on the records its checksums prove
    overlay = config
    config = load_session_config(sf)
    if overlay is not None:
        from ocusim.config import apply

        try:
            doc = tomllib.loads(Path(overlay).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"{overlay}: cannot be read as TOML ({e})") from e
        config = apply(config, doc, str(overlay))
        hz = sf.stamp.get("camera_hz")
        if hz and abs(config.loop.camera_hz - float(hz)) > 1e-9 * float(hz):
            # the exposures are applied at the camera ticks that applied them: another rate would be ignored
            raise ConfigError(f"{overlay}: [loop] camera_hz = {config.loop.camera_hz:g}: the session's exposures "
                              f"came at {float(hz):g} Hz, and its replay applies them at the ticks they came; that "
                              "key cannot change")
    try:
        run, checks, closers = _build(sf, config, extra_stages=extra_stages)
    except (ConfigError, SessionError):
        # a file cut off before anything to compare lacks what the build reads too (a photocoagulation session its
        # settings): the cut is the reason to give
        _length(sf, int(round(config.loop.physics_hz)), unproven)
        raise
    duration, notes, left = _length(sf, run.loop.base_hz, unproven)
    start = time.perf_counter()
    ticked = [0]  # events added by the end of the last tick run, before the stages' close adds theirs

    def tick_end(k: int) -> None:
        ticked[0] = len(run.sim.events.events)

    try:
        result = Session(run.loop, run.sim, mode="replay", source=str(sf.path)).run(duration, progress,
                                                                                      pace=tick_end)
    finally:
        for c in closers:
            c.close()
    wall = time.perf_counter() - start
    # a signal cut the replay short: what it did not reach was not replayed, not a difference
    stopped = result.stopped_by if result.stopped_by in SIGNAL_REASONS.values() else None
    recorded = [_norm(e) for e in sf.topic(EVENTS_TOPIC) if e["kind"] not in LIVE_ONLY_EVENTS
                and e["t"] <= result.simulated_s + 1e-9]
    events = run.sim.events.events
    if stopped is not None:
        # what the stages add as they close (an exercise's end, at the stop) the recording has at its own end
        events = events[:ticked[0]]
    replayed = [_norm(json.loads(json.dumps(e.to_json()))) for e in events if e.kind not in LIVE_ONLY_EVENTS]
    if stopped is not None:
        # up to the last tick run (simulated_s is the next one's time), and no further than the replay came: an event
        # of a time before the stop may have been added after it (pipelined tracking's, its block behind)
        recorded = [e for e in recorded if e[0] < result.simulated_s - 1e-9][:len(replayed)]
    difference = None
    for i, (a, b) in enumerate(zip(recorded, replayed, strict=False)):
        if a != b:
            difference = (f"event #{i} differs: recorded {a[1]} at t = {a[0]:.4f} s {a[2]}, replayed {b[1]} at "
                          f"t = {b[0]:.4f} s {b[2]}")
            break
    if difference is None and len(recorded) != len(replayed):
        longer, what = (recorded, "recorded") if len(recorded) > len(replayed) else (replayed, "replayed")
        extra = longer[min(len(recorded), len(replayed))]
        difference = (f"{len(recorded)} events recorded, {len(replayed)} replayed: the first only {what} is "
                      f"{extra[1]} at t = {extra[0]:.4f} s {extra[2]}")
    mine = {r["tick"]: r for r in checks.records}
    compared = 0
    if difference is None:
        for rec in sf.topic(TISSUE_TOPIC):
            if stopped is not None and rec["tick"] >= result.ticks:
                continue  # not reached
            if left is not None and rec["t"] > left.compared_to_s + 1e-9:
                continue  # a cut-off file's, after the checksum its comparison ends at (_length): not replayed
            got = mine.get(rec["tick"])
            if got is None:
                difference = f"tissue checksum at tick {rec['tick']} (t = {rec['t']:.3f} s): recorded, not replayed"
                break
            compared += 1
            if got["tissues"] != rec["tissues"]:
                name = next(k for k in rec["tissues"] if got["tissues"].get(k) != rec["tissues"][k])
                difference = (f"tissue {name} at t = {rec['t']:.3f} s (tick {rec['tick']}): recorded "
                              f"{rec['tissues'][name][:16]}…, replayed {str(got['tissues'].get(name))[:16]}…")
                break
    if not sf.topic(TISSUE_TOPIC):
        notes.append("no tissue checksum recorded")
    if not sf.finished or sf.damage:
        notes.append(sf.problem)
    return CheckResult(equal=difference is None, difference=difference, events_compared=min(len(recorded),
                       len(replayed)), tissue_compared=compared, simulated_s=result.simulated_s,
                       recorded_to_s=duration, wall_s=wall, notes=notes,
                       final_tissue=checks.records[-1] if checks.records else None, stopped_by=stopped,
                       stop_sender=result.stop_sender if stopped is not None else None, uncompared=left)


@dataclass
class _Tape:
    """The tape's state: paused, speed, a pending seek (s) or single step."""

    paused: bool = False
    speed: float = 1.0
    seek_to: float | None = None
    step: bool = False
    quit: bool = False


#: the longest a seek's progress frame waits for the view to finish the frame it draws, s (a progress frame every
#: ``Tape.progress_every_s`` is shown even when the seek outruns the view)
PROGRESS_FRAME_WAIT_S = 1.0

TAPE_KEYS = "space: pause/play; RIGHT/LEFT: seek 5 s; UP/DOWN: speed x2 / /2; PERIOD: one frame while paused; " \
            "ESCAPE: quit"


class ScriptedKeys:
    """Tape keys pressed at replayed times instead of the window's: ``[(t, key), ...]`` (keys of
    :data:`TAPE_KEYS` by their window names: ``SPACE``, ``RIGHT``, ``LEFT``, ``UP``, ``DOWN``, ``PERIOD``, ``ESCAPE``),
    taken in order, one a call once the replay has reached its time (a seek back replays the times again: the
    next key is the one after). A scripted review, and what the tests press."""

    def __init__(self, keys: list[tuple[float, str]]):
        self.keys = [(float(t), str(k)) for t, k in keys]
        self.pressed: list[tuple[float, str]] = []

    def __call__(self, t: float) -> list[str]:
        if self.keys and self.keys[0][0] <= t + 1e-9:
            at, key = self.keys.pop(0)
            self.pressed.append((t, key))
            return [key]
        return []

    def close(self) -> None:
        pass


class _WindowKeys:
    """The window's keys (``ocusim.stages.inputs.WindowInput``: datagrams from the view's window) as the tape's."""

    def __init__(self):
        import os

        from ocusim.stages.inputs import KEYS_ENV, DeviceState, WindowInput

        self.input = WindowInput(keyboard=False, mouse=False)
        os.environ[KEYS_ENV] = self.input.path
        self._dev = DeviceState()

    def __call__(self, t: float) -> list[str]:
        self.input.poll(self._dev)
        keys = list(self.input.other_keys)
        self.input.other_keys.clear()
        return keys

    def close(self) -> None:
        self.input.close()


class _TapeRender:
    """The vitrectomy view's render stage (``ocusim.stages.render.RenderStage``) for a tape: each run of the replay
    (the start, and every seek, which replays from the start) begins on the retina as it was before anything was
    painted, with the run's endolaser attached (its shots painted from the run's own events), so that the view shows
    the contacts, breaks and shots up to the replayed time, none of a later time and none twice. The rewind happens
    in the view's thread, at the run's first frame.

    Attributes:
        frames: ``(t, shots painted since the rewind, SHA-256 of the retina's texels)`` per frame, with
            ``keep_digests`` (for tests).
    """

    name = "render"

    def __init__(self, inner, keep_digests: bool = False):
        self.inner, self.keep_digests = inner, keep_digests
        self.frames: list[tuple[float, int, str]] = []
        self._pristine: np.ndarray | None = None
        self._rewind: tuple[object] | None = None
        self._painted = 0

    @property
    def overlay(self) -> str:
        return self.inner.overlay

    @overlay.setter
    def overlay(self, text: str) -> None:
        self.inner.overlay = text

    def rewind(self, endolaser=None) -> None:
        """From the next frame: the retina unpainted, the events read from the first, ``endolaser`` (the run's
        ``EndolaserStage``, or None) attached."""
        self._rewind = (endolaser,)

    def open(self, sim: SimState) -> None:
        self.inner.open(sim)
        self._pristine = self.inner.scene.retina.texture.source[..., :3].copy()

    def run(self, tick: Tick, sim: SimState) -> None:
        inner = self.inner
        if self._rewind is not None:
            (endolaser,), self._rewind = self._rewind, None
            inner.restart(self._pristine)
            self._painted = 0
            if endolaser is not None:
                inner.attach_endolaser(endolaser)
        seen = inner.events_seen
        inner.run(tick, sim)
        if self.keep_digests:
            self._painted += sum(1 for e in sim.events.events[seen:] if e.kind == "endolaser_shot"
                                 and e.data.get("position_mm") is not None and inner.shots is not None)
            texels = np.ascontiguousarray(inner.scene.retina.texture.source[..., :3])
            self.frames.append((tick.t, self._painted, hashlib.sha256(texels).hexdigest()))

    def close(self) -> None:
        self.inner.close()


class _ShownView:
    """The tape's view as its loop runs it: drawn while the tape plays; while a seek runs ahead only its progress
    frames are drawn (:meth:`redraw`), and while paused or held at the end the last tick's state is drawn again now
    and then (:meth:`redraw`: the band's line shows, and a window closed meanwhile is seen)."""

    name = "render"

    def __init__(self, view):
        self.view = view
        self.drawing = True
        self.last: tuple | None = None

    def open(self, sim: SimState) -> None:
        self.view.open(sim)

    def run(self, tick: Tick, sim: SimState) -> None:
        self.last = (tick, sim)
        if self.drawing:
            self.view.run(tick, sim)

    def redraw(self, k: int, base_hz: int, wait_s: float = 0.0) -> bool:
        """A frame of the state after base tick ``k``; False when the view was still drawing one (none handed).
        ``wait_s``: wait up to this long for the view to finish the frame it draws (a seek's progress frame, which
        would otherwise find it busy all through a seek shorter than a frame's draw)."""
        if self.last is None:
            return False
        if wait_s > 0.0:
            self.view.wait_idle(wait_s)
        tick, sim = self.last
        handed = self.view.handed
        self.view.run(Tick(index=k, t=k / base_hz, call=tick.call, dt=tick.dt), sim)
        return self.view.handed > handed

    def close(self) -> None:
        self.view.close()


class Tape:
    """A session replayed in the window like a tape (keys: :data:`TAPE_KEYS`); :meth:`play` runs it.

    A seek forward runs on from the current time without drawing (the replay is deterministic and sequential: the
    state it reaches is the one a replay from the start reaches); a seek back replays from the start to the target,
    without drawing (no snapshot of the whole state is kept to start from). Either way the view's band and
    :attr:`say` give the seek's progress (target, time reached, share done) every :attr:`progress_every_s` wall
    seconds (its frame waits for the view to finish the one it draws, up to :data:`PROGRESS_FRAME_WAIT_S`), and a
    seek back starts the view again from an unpainted retina: the burns (the slit lamp's, the
    endolaser's) and the contact marks shown are those of the replayed time. A single step (PERIOD, paused) says
    the time it stepped to. With ``hold_at_end`` the end of the file holds the last frame, paused, the band saying
    so, until the window is closed or ESCAPE (a seek back plays on from there). A vitrectomy session's view is the
    microscope's (``ocusim.stages.render.RenderStage``; with its endolaser's aiming beam and shots when the run had
    one); a photocoagulation session's is the slit lamp's (``ocusim.stages.slitlamp_view``: the retina's texels
    copied from the replay's own at each frame). Both are drawn in a thread of their own
    (``ocusim.stages.live_view``).

    Args:
        path: the session file. window: ``side_by_side`` or ``two``. speed: the starting speed (1/16 .. 16).
        say: where the tape's lines go (pause, speed, seek and its progress, step, the end). keys: the keys
            pressed, ``keys(t) -> [key, ...]`` (:class:`ScriptedKeys`); None: the window's. keep_digests: each
            frame's retina digest kept (``view.inner.digests`` or ``view.inner.frames``; for tests).
        hold_at_end: at the end of the file, hold (see above) instead of returning.

    Attributes:
        view: the view stage (``LiveViewStage``), once played. reached: the simulated time reached, s.
        seeks: the times sought to, s. runs: how many times the replay started from t = 0 (1 + the seeks back).
        bands: ``(t, line)`` each time the band's line changed ("" : none). progress_every_s: the wall seconds
            between a seek's progress lines (and frames).

    Raises:
        SessionError: as :func:`check_session`. render.WindowError: no display.
    """

    progress_every_s = 0.5
    redraw_every_s = 0.5  # while paused or held: a frame of the same state (the band, a closed window seen)

    def __init__(self, path: str | Path, window: str = "side_by_side", speed: float = 1.0,
                 say: Callable[[str], None] | None = None, keys: Callable[[float], list[str]] | None = None,
                 keep_digests: bool = False, hold_at_end: bool = False):
        self.path, self.window, self.keep_digests = path, window, keep_digests
        self.tape = _Tape(speed=speed)
        self.say = say or (lambda line: None)
        self.keys = keys
        self.hold_at_end = bool(hold_at_end)
        self.view = None
        self.reached = 0.0
        self.seeks: list[float] = []
        self.runs = 0
        self.bands: list[tuple[float, str]] = []

    def _band(self, t: float, text: str) -> None:
        if self.view is not None and (not self.bands or self.bands[-1][1] != text):
            self.view.overlay = text
            self.bands.append((t, text))

    def _status(self, t: float) -> str:
        """The band while playing or paused."""
        tape = self.tape
        speed = "" if tape.speed == 1 else f"speed x{tape.speed:g}"
        if tape.paused:
            return "   ".join(x for x in (f"paused at {t:.3f} s (space: play, PERIOD: one frame, LEFT/RIGHT: seek "
                                          "5 s)", speed) if x)
        return speed

    def _view(self, sf: SessionFile, config, run):
        """The persistent view, made at the first run, bound to ``run`` (each run's first frame starts afresh)."""
        from ocusim.stages.live_view import LiveViewStage

        r = config.render
        photo = session_mode(sf) == "photocoagulation"
        if self.view is None:
            if photo:
                from ocusim.stages.slitlamp_view import SlitLampDraw, SlitLampViewThread

                photo_ = run.stages["laser"].photo
                inner = SlitLampDraw(r.width, r.height, self.window, photo_.layer.shape[0], photo_.radius_mm,
                                     photo_.center_mm, keep_digests=self.keep_digests)
                self.view = SlitLampViewThread(inner, None, None)
            else:
                from ocusim.modes.vitrectomy import look
                from ocusim.stages.render import RenderStage

                inner = RenderStage(run.source.rig, None, width=r.width, height=r.height, shadows=r.shadows,
                                    video=False, snapshots_at_s=(), fps=r.display_hz, window=self.window,
                                    texture_px=1024 if r.width <= 800 else 2048, **look(r))
                self.view = LiveViewStage(_TapeRender(inner, self.keep_digests))
            self.view.persistent = True
        if photo:
            self.view.bind(run.stages["slitlamp"], run.stages["laser"].photo.layer)
        else:
            self.view.inner.rewind(run.stages.get("endolaser"))
        return self.view

    def play(self) -> float:
        """Replay to the end (held there with ``hold_at_end``) or until ESCAPE or the window closes; the simulated
        time reached, s."""
        say = self.say
        sf = _readable(self.path)
        config = load_session_config(sf)
        keys = self.keys if self.keys is not None else _WindowKeys()
        live_keys = isinstance(keys, _WindowKeys)  # read during a seek too (ESCAPE); scripted keys go by time
        start_at: float | None = 0.0
        try:
            while True:
                start_at = self._run(sf, config, keys, live_keys, start_at)
                if start_at is None:
                    return self.reached
                self.seeks.append(start_at)
                say(f"seek to {start_at:.2f} s: back, replaying from the start")
        finally:
            if self.view is not None:
                self.view.shutdown()
            keys.close()


    def _run(self, sf: SessionFile, config, keys, live_keys: bool, start_at: float) -> float | None:
        """One run of the replay from t = 0 (drawing from ``start_at`` on); the time to seek back to, or None
        at its end."""
        from ocusim.session import Session

        say, tape = self.say, self.tape
        run, _, closers = _build(sf, config)
        sim = run.sim
        self.runs += 1
        shown = _ShownView(self._view(sf, config, run))
        run.loop.add(shown, config.render.display_hz)
        duration, _, _ = _length(sf, run.loop.base_hz)
        base = run.loop.base_hz
        ticks = int(round(duration * base))
        frame_ticks = max(1, round(base / config.render.display_hz))
        st = {"wall": None, "sim": 0.0, "start_at": start_at, "from": 0.0, "seek_wall": time.perf_counter(),
              "shown_at": -1e9, "back": None, "pending": []}

        def press(key: str, t: float) -> None:
            _key(tape, key, t, say)
            if key == "SPACE" and not tape.paused:
                st["wall"] = None

        def wait(k: int, t: float) -> None:
            """Paused: the band says so, frames of the same state now and then, until a key moves on."""
            self._band(t, self._status(t))
            owed = not shown.redraw(k, base)  # a frame of this state and band still to hand over
            drawn = time.perf_counter()
            while tape.paused and not tape.step and tape.seek_to is None and not tape.quit \
                    and sim.stop_reason is None:
                time.sleep(0.02)
                for key in keys(t):
                    press(key, t)
                now = time.perf_counter()
                if self.bands and self.bands[-1][1] != self._status(t):
                    self._band(t, self._status(t))
                    owed = True
                if owed or now - drawn >= self.redraw_every_s:
                    owed = not shown.redraw(k, base)
                    drawn = now
            st["wall"] = None

        def seek(t: float) -> bool:
            """A pending seek: ahead in this run, or back (this run stops, the next replays from 0)."""
            target = min(max(tape.seek_to, 0.0), duration)
            tape.seek_to = None
            if target > t + 1e-9:
                self.seeks.append(target)
                st.update(start_at=target, **{"from": t}, seek_wall=time.perf_counter(), shown_at=-1e9)
                say(f"seek to {target:.2f} s: ahead from {t:.2f} s")
                return False
            if target >= t - 1e-9:
                say(f"at {t:.3f} s already" + (" (the end of the session)" if target >= duration else ""))
                return False
            st["back"] = target
            sim.request_stop("seek")
            return True

        def hold(k: int, t: float) -> None:
            """The end of the file: the last frame held, paused, until a seek back, ESCAPE or the window
            closes."""
            line = (f"end of the session at t = {t:.3f} s: seek back or close the window (LEFT: back 5 s, "
                    "ESCAPE: quit)")
            say(line)
            self._band(t, line)
            deadline = time.perf_counter() + 5.0  # the last frame shown before anything else
            while not shown.redraw(k, base) and sim.stop_reason is None and time.perf_counter() < deadline:
                time.sleep(0.02)
            drawn = time.perf_counter()
            pending, st["pending"] = st["pending"], []
            while sim.stop_reason is None:
                time.sleep(0.02)
                for key in pending + keys(t):
                    if key in ("SPACE", "PERIOD"):
                        say(line)
                    else:
                        press(key, t)
                if tape.quit:
                    sim.request_stop("quit")
                    return
                if tape.seek_to is not None and seek(t):
                    return
                now = time.perf_counter()
                if now - drawn >= self.redraw_every_s:
                    self._band(t, line)
                    shown.redraw(k, base)
                    drawn = now

        def pace(k: int) -> None:
            t = (k + 1) / base
            if t < st["start_at"] - 1e-9:  # seeking: run ahead, draw only the progress
                shown.drawing = False
                now = time.perf_counter()
                if now - st["shown_at"] >= self.progress_every_s:
                    st["shown_at"] = now
                    target, origin = st["start_at"], st["from"]
                    share = (t - origin) / (target - origin) if target > origin else 1.0
                    line = (f"seeking to {target:.2f} s: at {t:.2f} s ({100 * share:.0f}%, "
                            f"{now - st['seek_wall']:.1f} s)")
                    say(line)
                    self._band(t, line)
                    shown.redraw(k, base, wait_s=PROGRESS_FRAME_WAIT_S)
                    if live_keys:
                        for key in keys(t):
                            if key == "ESCAPE":
                                tape.quit = True
                            else:
                                st["pending"].append(key)
                    if tape.quit:
                        sim.request_stop("quit")
                return
            if not shown.drawing:  # the seek is done
                shown.drawing = True
                st["wall"] = None
                say(f"at {t:.3f} s (the seek took {time.perf_counter() - st['seek_wall']:.1f} s)")
            end = k + 1 >= ticks and self.hold_at_end
            if end:  # the keys pressed now are the held end's
                hold(k, t)
                return
            for key in st["pending"] + keys(t):
                press(key, t)
            st["pending"] = []
            if tape.step and (k + 1) % frame_ticks == 0:
                tape.step = False
                if tape.paused:
                    say(f"step to {t:.3f} s")
            if tape.paused and not tape.step and tape.seek_to is None and not tape.quit:
                wait(k, t)
            if tape.quit:
                sim.request_stop("quit")
                return
            if tape.seek_to is not None and (seek(t) or t < st["start_at"] - 1e-9):
                return
            if sim.stop_reason is not None:
                return
            self._band(t, self._status(t))
            now = time.perf_counter()
            if st["wall"] is None:
                st["wall"], st["sim"] = now, t
            ahead = (t - st["sim"]) / tape.speed - (now - st["wall"])
            if ahead > 0.0005:
                time.sleep(ahead)

        try:
            result = Session(run.loop, run.sim, mode="replay", source=str(sf.path)).run(duration, pace=pace)
        finally:
            for c in closers:
                c.close()
        self.reached = result.simulated_s
        return None if tape.quit or result.stopped_by != "seek" else st["back"]


def replay_session(path: str | Path, window: str = "side_by_side", speed: float = 1.0,
                   say: Callable[[str], None] | None = None, hold_at_end: bool = True) -> float:
    """Replay ``path`` in the window like a tape (:class:`Tape`; keys: :data:`TAPE_KEYS`); the simulated time
    reached, s. ``hold_at_end``: hold the last frame at the end of the file until a seek back, ESCAPE or the
    window's close (``ocusim session replay``; ``--exit-at-end``: False, for scripts).

    Raises:
        SessionError: as :func:`check_session`. render.WindowError: no display.
    """
    return Tape(path, window, speed, say, hold_at_end=hold_at_end).play()


def _key(tape: _Tape, key: str, t: float, say) -> None:
    if key == "SPACE":
        tape.paused = not tape.paused
        say(f"{'paused' if tape.paused else 'playing'} at {t:.3f} s")
    elif key == "RIGHT":
        tape.seek_to = t + 5.0
    elif key == "LEFT":
        tape.seek_to = max(t - 5.0, 0.0)
    elif key == "UP":
        tape.speed = min(tape.speed * 2, 16.0)
        say(f"speed x{tape.speed:g}")
    elif key == "DOWN":
        tape.speed = max(tape.speed / 2, 1 / 16)
        say(f"speed x{tape.speed:g}")
    elif key == "PERIOD":
        tape.step = tape.paused
    elif key == "ESCAPE":
        tape.quit = True
