"""Input to frame: the wall time from an input's arrival to the first view frame that shows it (motion to photon,
up to the frame's hand-over to the display).

An input is an exposure reaching the loop (a camera packet over the link, a virtual camera's exposure) or a device's
move (a key, the mouse, a gamepad) that the next exposure carries. The source registers each exposure
(:meth:`LatencyTracker.exposure`) at the base tick that applies it, with the arrival of the earliest device move not
yet carried (:meth:`LatencyTracker.device_input`) or else its own; the view takes, as it starts a frame, every input
applied at or before the frame's tick (:meth:`take`), and reports the frame's hand-over (:meth:`shown`). An input
whose frame was dropped waits for the next one: it counts from its arrival to the frame that first shows it.
A mode without exposures (the slit lamp's: its settings change at the tick that reads the keys, a gamepad or the
serial link) registers each input at the tick that applies it (:meth:`LatencyTracker.input_applied`).
Thread-safe: the view may draw in a thread of its own.

Where an input's time goes (:data:`PARTS`, :meth:`LatencyTracker.summary`'s ``parts``): four spans that add up to
its input-to-frame time, each a wall-clock interval:

- ``link``: from its arrival to the loop's tick that registers its exposure (the link's queue, the loop's lag, a
  device move waiting for the next exposure);
- ``tracking``: from there to the loop reaching the tick that applies its tracked poses (pipelined tracking's delay,
  ``ocusim.tracking_worker``; nothing where tracking is in the loop), known where the source says which tick it is
  at (``exposure``'s ``at_tick``);
- ``view_wait``: from there to the start of the frame that first shows it (the view busy with an older frame, or
  its next frame not yet due);
- ``draw``: from the frame's start to its hand-over to the display.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["PARTS", "Arrivals", "FrameLatency", "LatencyTracker"]

PARTS = ("link", "tracking", "view_wait", "draw")  # an input's spans, in order (see the module docstring)


@dataclass(frozen=True)
class FrameLatency:
    """One view frame: its number, simulated time (s), and each input it first shows, ms from arrival."""

    view_frame: int
    t: float
    input_to_frame_ms: tuple[float, ...]

    def to_json(self) -> dict:
        """The ``/session/latency`` message."""
        return {"t": self.t, "view_frame": self.view_frame,
                "input_to_frame_ms": [round(x, 4) for x in self.input_to_frame_ms]}


class Arrivals(list):
    """The arrivals (``time.perf_counter``, s) of the inputs a frame takes (:meth:`LatencyTracker.take`): a list of
    floats, with when each was registered (``registered``) and when the loop reached its applying tick
    (``applied``), and when the frame took them (``taken_s``), for the parts."""

    registered: list[float]
    applied: list[float]
    taken_s: float


class LatencyTracker:
    """Inputs waiting for a frame, and the frames' latencies (see the module docstring)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._device: float | None = None
        self._pending: deque[tuple[int, float, float]] = deque()  # (applying tick, arrival, registered), s
        self._ticks: deque[tuple[int, float]] = deque()  # (a base tick the source was at, when), oldest first
        self._frames: deque[FrameLatency] = deque()
        self.all_ms: list[float] = []
        self.parts_ms: dict[str, list[float]] = {name: [] for name in PARTS}
        self.frames = 0
        self._applied_tick: int | None = None  # the tick of the input_applied input waiting for a frame

    def device_input(self, arrival_s: float) -> None:
        """A device moved at ``arrival_s`` (``time.perf_counter``); the next exposure carries it."""
        with self._lock:
            if self._device is None:
                self._device = arrival_s

    def input_applied(self, tick: int, arrival_s: float | None = None) -> None:
        """An input applied by the loop at base tick ``tick`` itself, carried by no exposure (the slit-lamp mode: a
        key, a gamepad's move or the link's sensor channels that changed the settings at that tick), arrived at
        ``arrival_s`` (``time.perf_counter``; default now). While one waits for a frame, a later one is shown by that
        same frame and counts as the one waiting, from the earliest arrival (as :meth:`device_input`'s moves until an
        exposure carries them): a stick moved at every physics tick is not a thousand inputs a second. Its
        ``link`` part is its wait from its arrival to the tick; its ``tracking`` part is 0."""
        registered = time.perf_counter()
        arrival = registered if arrival_s is None else min(arrival_s, registered)
        with self._lock:
            if self._applied_tick is not None:
                return
            self._applied_tick = tick
            self._pending.append((tick, arrival, registered))

    def exposure(self, tick: int, arrival_s: float | None = None, at_tick: int | None = None,
                 now_s: float | None = None) -> None:
        """An exposure applied at base tick ``tick``, arrived at ``arrival_s`` (default now), carrying any device
        move since the last, registered at ``now_s`` (default now); ``at_tick``: the base tick the loop is at now
        (``tick`` less the tracking's delay), which times the ``tracking`` part of the exposures applied then (None:
        none is timed: their ``tracking`` part is 0 and the wait counts as ``view_wait``)."""
        registered = time.perf_counter() if now_s is None else now_s
        arrival = registered if arrival_s is None else arrival_s
        with self._lock:
            if self._device is not None:
                arrival = min(arrival, self._device)
                self._device = None
            self._pending.append((tick, arrival, registered))
            if at_tick is not None:
                self._ticks.append((at_tick, registered))

    def waiting(self, tick: int) -> bool:
        """Whether an input applied at or before base tick ``tick`` waits for a frame (an eager view starts one)."""
        with self._lock:
            return bool(self._pending) and self._pending[0][0] <= tick

    def take(self, tick: int, now_s: float | None = None) -> Arrivals:
        """The arrivals of every input applied at or before ``tick`` not yet taken (the frame about to be drawn, at
        ``now_s``, default now)."""
        out = Arrivals()
        out.registered, out.applied = [], []
        with self._lock:
            out.taken_s = time.perf_counter() if now_s is None else now_s
            ticks = self._ticks
            while self._pending and self._pending[0][0] <= tick:
                applying, arrival, registered = self._pending.popleft()
                # when the loop reached `applying`: the first tick the source was at, at or after it
                while ticks and ticks[0][0] < applying:
                    ticks.popleft()
                reached = ticks[0][1] if ticks and ticks[0][1] <= out.taken_s else registered
                out.append(arrival)
                out.registered.append(registered)
                out.applied.append(max(reached, registered))
            while ticks and ticks[0][0] <= tick and len(ticks) > 1:  # what no input still waiting can ask for
                ticks.popleft()
            if self._applied_tick is not None and self._applied_tick <= tick:
                self._applied_tick = None  # taken: the next input waits for the next frame
        return out

    def shown(self, view_frame: int, t: float, arrivals: list[float], at_s: float | None = None) -> FrameLatency:
        """The frame ``view_frame`` (simulated ``t``) was handed to the display at ``at_s`` (default now); with
        ``arrivals`` from :meth:`take`, each input's parts are counted too."""
        at = time.perf_counter() if at_s is None else at_s
        rec = FrameLatency(view_frame, t, tuple(1000.0 * (at - a) for a in arrivals))
        parts = None
        if isinstance(arrivals, Arrivals) and hasattr(arrivals, "taken_s"):
            taken = arrivals.taken_s
            parts = {"link": [r - a for a, r in zip(arrivals, arrivals.registered, strict=True)],
                     "tracking": [p - r for r, p in zip(arrivals.registered, arrivals.applied, strict=True)],
                     "view_wait": [taken - p for p in arrivals.applied], "draw": [at - taken] * len(arrivals)}
        with self._lock:
            self._frames.append(rec)
            self.all_ms.extend(rec.input_to_frame_ms)
            if parts is not None:
                for name, spans in parts.items():
                    self.parts_ms[name].extend(1000.0 * x for x in spans)
            self.frames += 1
        return rec

    def drain(self) -> list[FrameLatency]:
        """The frames reported since the last drain (for the session file)."""
        with self._lock:
            out = list(self._frames)
            self._frames.clear()
        return out

    def summary(self) -> dict:
        """``{"inputs", "frames", "median_ms", "p99_ms", "max_ms", "parts"}`` over every input shown so far (None
        without). ``parts``: for each of :data:`PARTS`, ``{"median_ms", "p99_ms", "slowest_ms"}`` over the inputs
        whose parts were counted (those taken through :meth:`take`), ``slowest_ms`` its mean over the slowest
        hundredth of them by their sum (where the p99's time goes); None without any."""
        with self._lock:
            ms = np.asarray(self.all_ms, float)
            frames = self.frames
            parts = {name: np.asarray(v, float) for name, v in self.parts_ms.items()}
        if not len(ms):
            return {"inputs": 0, "frames": frames, "median_ms": None, "p99_ms": None, "max_ms": None, "parts": None}
        out = {"inputs": int(len(ms)), "frames": frames, "median_ms": float(np.median(ms)),
               "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "parts": None}
        n = len(parts["draw"])
        if n:
            total = sum(parts.values())
            slowest = np.argsort(total, kind="stable")[-max(1, n // 100):]
            out["parts"] = {name: {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)),
                                   "slowest_ms": float(v[slowest].mean())} for name, v in parts.items()}
        return out
