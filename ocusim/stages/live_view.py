"""The view off the loop's critical path: the render stage drawn in a thread of its own, at most at the display
rate, always from the newest state.

The stage is run at the camera rate (every exposure). A frame is due once ``stride / display_hz`` simulated seconds
have passed since the last one began (simulated, not wall: a loop that falls behind the wall clock sheds view
frames in proportion, the view's cost falling with it, before anything of the physics is given up); the first call
at or after that which finds the thread idle hands it a
snapshot (the instruments' poses, the controls the view reads, the events since the last frame, the membrane's view
pulled at that tick) and goes on. A due frame that finds the thread still drawing is dropped (counted once in
:attr:`LiveViewStage.dropped`) and the next exposure's state is handed over as soon as the thread is free: frames are
never queued, and an input waits at most one draw plus one exposure for the frame that starts showing it. The view
is never waited for. The tissue's state is never touched by the thread: what it draws is a copy.

``eager``: a call that finds the thread idle with an input waiting for a frame (``LatencyTracker.waiting``) hands it
over at once, before the display rate's clock says a frame is due (counted in :attr:`LiveViewStage.early`; the clock
then counts from that frame): where a frame draws in less than the display's interval (a GPU), an input waits for
the draw and at most an exposure, not for the next slot of the display rate (up to 33 ms at 30 Hz), and the view
draws as often as the thread is free and inputs come, at most once an exposure. Only while the view runs at its full
rate: once the governor lowers it (:attr:`LiveViewStage.stride` above 1, the loop behind real time), the clock rules.

After its first frame the thread lowers its own scheduling priority and that of the software rasteriser's threads it
made (``nice``): on a machine of few cores the physics and the tracking take the CPU first and the view what is left,
which shows as a lower frame rate, never as a loop that falls behind.

Each frame reports, through ``ocusim.latency.LatencyTracker``, every input it is the first to show. A failure in the
thread (the GL context, a window lost) stops the run at the next tick, saying why.

The viewing system (pupil, wide, macular) changes from the tick that asks for it (:meth:`LiveViewStage.set_viewing`,
the window's V key): each frame's job carries the system in force at its tick, and the thread switches its render
stage (``RenderStage.set_viewing``) before drawing it; from the first change on, the window's status line (the band
over the view, beside the pacing's line) names the system. A live run records each change on :data:`VIEWING_TOPIC`.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from ocusim.errors import StageError
from ocusim.events import EventLog
from ocusim.loop import Tick
from ocusim.state import Controls, InstrumentPoses, SimState

__all__ = ["RASTER_THREAD_PREFIXES", "VIEWING_TOPIC", "LiveViewStage", "lower_priority", "viewing_schema"]

VIEWING_TOPIC = "/view/viewing"  # a session's viewing system changes: {"t", "viewing", "source"}


def viewing_schema() -> dict:
    """The JSON schema of a :data:`VIEWING_TOPIC` message (``render.VIEWING_SYSTEMS`` are its choices)."""
    from render import VIEWING_SYSTEMS

    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.ViewingSystem",
            "description": "The microscope's viewing system from simulated time t on (the window's V key).",
            "type": "object", "required": ["t", "viewing", "source"], "additionalProperties": False,
            "properties": {"t": {"type": "number", "description": "simulated time, s"},
                           "viewing": {"enum": list(VIEWING_SYSTEMS)},
                           "source": {"type": "string", "description": "who changed it (input: a device)"}}}

# the software GL's worker threads (Mesa llvmpipe, softpipe), made by the GL context in the view's thread
RASTER_THREAD_PREFIXES = ("llvmpipe", "softpipe", "lp:")


class _Pulled:
    """A tissue layer whose view was pulled already (the snapshot the thread draws)."""

    def __init__(self, view):
        self._view = view

    def view(self):
        return self._view


class LiveViewStage:
    """Draws ``inner`` (an ``ocusim.stages.render.RenderStage``) in a thread; see the module docstring.

    Args:
        inner: the render stage (not opened: the thread opens it).
        latency: where frames report the inputs they show (None: not measured).
        display_hz: the most frames a simulated second (None: a frame each ``stride``-th call that finds the thread
            idle, for a stage registered at the display rate itself, as a replay's window is).
        nice: the niceness (Linux: 0..19) the view's thread and its rasteriser threads take after the first frame;
            0 leaves them at the loop's priority.
        eager: start a frame as soon as the thread is idle and an input waits (see the module docstring); needs a
            display rate.

    Attributes:
        dropped: due frames that found the thread busy (not drawn at their time). drawn: frames drawn.
            handed: frames handed over to the thread.
        skipped: calls at which no frame was due (between two frames at the display rate).
        early: frames handed over before they were due (``eager``: an input waiting and the thread idle).
        stride: the display rate's divisor (the governor raises it to lower the view's rate: 1.5 for 20 Hz of 30; a
            whole number without a display rate, where it counts calls).
        first_frame_s: ``time.perf_counter()`` when the first frame was handed over (None before).
        draw_ms: the last frames' draw times, ms.
        reniced: the thread ids whose priority the view lowered.
    """

    name = "render"

    def __init__(self, inner, latency=None, display_hz: float | None = None, nice: int = 0, eager: bool = False):
        if display_hz is not None and not display_hz > 0:
            raise ValueError(f"display_hz = {display_hz!r}: must be > 0 Hz")
        if not 0 <= int(nice) <= 19:
            raise ValueError(f"nice = {nice!r}: 0..19")
        if eager and display_hz is None:
            raise ValueError("eager = True: needs a display rate (display_hz), whose clock it starts frames before")
        self.inner, self.latency, self.display_hz, self.nice = inner, latency, display_hz, int(nice)
        self.eager = bool(eager)
        self.dropped = self.drawn = 0
        self.skipped = self.early = 0
        self.handed = 0
        self.stride = 1
        self.first_frame_s: float | None = None
        self.draw_ms: list[float] = []
        self.reniced: list[int] = []
        self._frame_times: list[float] = []  # perf_counter of the last frames' hand-overs
        self._job = None
        self._cv = threading.Condition()
        self._busy = False
        self._stop = False
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop_reason: str | None = None
        self._thread: threading.Thread | None = None
        self._next_t: float | None = None  # the simulated time the next frame is due at
        self._late = False  # the due frame found the thread busy (counted once)
        self._events: EventLog = EventLog()
        self._viewing: str | None = None  # the viewing system asked for (None: the render stage's own)
        self._status = ""  # the pacing's line
        self._viewing_label = ""
        # a view kept open across runs (a replay that seeks back runs again from the start): close() leaves it
        # drawing until shutdown()
        self.persistent = False

    @property
    def overlay(self) -> str:
        """The pacing's line over the view (the viewing system's name goes beside it: :meth:`set_viewing`)."""
        return self._status

    @overlay.setter
    def overlay(self, text: str) -> None:
        self._status = text
        self.inner.overlay = "   ".join(x for x in (self._viewing_label, self._status) if x)

    @property
    def viewing(self) -> str:
        """The viewing system frames from now on are drawn through."""
        return self._viewing if self._viewing is not None else self.inner.viewing

    def set_viewing(self, viewing: str) -> None:
        """Draw through ``viewing`` (one of ``render.VIEWING_SYSTEMS``) from the next frame due on, and name it in the
        status line.

        Raises:
            ValueError: an unknown system.
        """
        from render import VIEWING_SYSTEMS

        if viewing not in VIEWING_SYSTEMS:
            raise ValueError(f"viewing = {viewing!r}: one of {', '.join(VIEWING_SYSTEMS)}")
        self._viewing = viewing
        self._viewing_label = f"viewing: {viewing}"
        self.overlay = self._status

    def attach_endolaser(self, stage) -> None:
        """Show the run's endolaser ``stage`` in the view: its aiming beam and, since it burns a texture of its own,
        its shots painted from the snapshots' events into the view's (:meth:`ocusim.stages.render.RenderStage.
        attach_endolaser`; the painter is made in the view's thread at its next frame)."""
        self.inner.attach_endolaser(stage)

    @property
    def rate_hz(self) -> float | None:
        """The rate the view is set to draw at (the display rate over the stride), Hz; None without a rate."""
        return None if self.display_hz is None else self.display_hz / self.stride

    def frames_per_s(self, window_s: float = 1.0) -> float:
        """Frames handed over in the last ``window_s`` wall seconds, per second."""
        now = time.perf_counter()
        times = self._frame_times
        return sum(1 for t in times if now - t <= window_s) / window_s

    def start(self) -> None:
        """Start the thread and the scene's build in it (before the other stages are built: the scene's texture
        and GL set-up overlap with the tissue's start); :meth:`open` waits for it."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, name="ocusim-view", daemon=True)
            self._thread.start()

    def open(self, sim: SimState) -> None:
        self.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        self._next_t = None
        self._late = False

    def _main(self) -> None:
        try:
            self.inner.open(SimState())
        except BaseException as e:  # noqa: BLE001 - handed to the loop's thread, which raises it
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                with self._cv:
                    while self._job is None and not self._stop:
                        self._cv.wait()
                    if self._job is None:
                        return
                    tick, snap, arrivals, viewing = self._job
                    self._job = None
                if viewing is not None and viewing != self.inner.viewing:
                    self.inner.set_viewing(viewing)  # in this thread: the scene is never changed while it draws
                start = time.perf_counter()
                self.inner.run(tick, snap)
                now = time.perf_counter()
                self.draw_ms = (self.draw_ms + [1000.0 * (now - start)])[-30:]
                self._frame_times = (self._frame_times + [now])[-200:]
                if self.first_frame_s is None:
                    self.first_frame_s = now
                    if self.nice:
                        self.reniced = lower_priority(self.nice)
                self.drawn += 1
                if self.latency is not None:
                    self.latency.shown(self.drawn - 1, tick.t, arrivals, now)
                if snap.stop_reason is not None:
                    self._stop_reason = snap.stop_reason
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
        except BaseException as e:  # noqa: BLE001
            self._error = e
            with self._cv:
                self._busy = False
                self._cv.notify_all()
        finally:
            try:
                self.inner.close()
            except BaseException as e:  # noqa: BLE001
                self._error = self._error or e

    def run(self, tick: Tick, sim: SimState) -> None:
        if self._error is not None:
            raise StageError(f"view at t = {tick.t:.3f} s: {self._error}") from self._error
        if self._stop_reason is not None:
            sim.request_stop(self._stop_reason)
            return
        if self.display_hz is None:
            due = tick.call % self.stride == 0
        else:
            due = self._next_t is None or tick.t >= self._next_t - 1e-9
        # (``_busy`` read unlocked: a hint, checked again under the lock)
        early = (not due and self.eager and self.stride == 1 and not self._busy
                 and (self.latency is None or self.latency.waiting(tick.index)))
        if not due and not early:
            self.skipped += 1
            return
        with self._cv:
            if self._busy:
                if early:
                    self.skipped += 1
                    return
                if not self._late:
                    self.dropped += 1
                    self._late = self.display_hz is not None  # at the display rate: wait for the thread
                return
            snap = self._snapshot(sim)
            arrivals = self.latency.take(tick.index) if self.latency is not None else []
            self._job = (tick, snap, arrivals, self._viewing)
            self._busy = True
            self.handed += 1
            self._cv.notify()
        if early:
            self.early += 1
            self._next_t = tick.t + self.stride / self.display_hz
        elif self.display_hz is not None:
            interval = self.stride / self.display_hz
            on_time = self._next_t is not None and not self._late and tick.t - self._next_t < interval
            self._next_t = (self._next_t if on_time else tick.t) + interval
            self._late = False

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until the thread has drawn the frame it was handed (at most ``timeout_s``); False if it still draws."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._busy or self._error is not None, timeout=timeout_s)

    def _snapshot(self, sim: SimState) -> SimState:
        """What the view reads, copied: the instruments' poses, the tool and jaw, the events so far, the membrane's
        view (pulled now)."""
        ins = sim.instruments
        snap = SimState(controls=Controls(sim.controls.values, "view"),
                        instruments=InstrumentPoses(t=ins.t, T_rig_eye=np.array(ins.T_rig_eye),
                                                    eye_tracked=ins.eye_tracked, poses=dict(ins.poses)),
                        events=EventLog(list(sim.events.events)))
        for name, layer in sim.tissues.items():
            snap.tissues[name] = _Pulled(layer.view())
        return snap

    def close(self) -> None:
        if self.persistent:
            with self._cv:  # the next run's ticks start afresh: no frame of this one is left to draw
                self._job = None
            return
        self.shutdown()

    def shutdown(self) -> None:
        """Stop the thread (after the frame it is drawing) and close the window and the GL context."""
        self.persistent = False
        with self._cv:
            self._stop = True
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(timeout=60.0)
        if self._error is not None and not isinstance(self._error, StageError):
            raise StageError(f"view: {self._error}") from self._error


def lower_priority(nice: int) -> list[int]:
    """Give the calling thread, and the software rasteriser's threads of this process, the niceness ``nice`` (Linux:
    a thread's priority is its own). The thread ids changed; none where the system has no per-thread priority."""
    if not hasattr(os, "setpriority") or not os.path.isdir("/proc/self/task"):
        return []
    me = threading.get_native_id()
    tids = [me]
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().strip().startswith(RASTER_THREAD_PREFIXES):
                    tids.append(int(tid))
        except OSError:  # a thread that ended meanwhile
            continue
    done = []
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, max(nice, os.getpriority(os.PRIO_PROCESS, tid)))
            done.append(tid)
        except OSError:
            continue
    return done
