"""A recorded stream as the run's source: its exposures, its controls and (in a synthetic stream) its truth, played
through the mode's stages as the cameras and hands first gave them.

:class:`RecordedStream` reads the file once, in order, a little ahead of the loop: :class:`RecordedControlsStage`
(at the physics rate) applies each recorded control change at its time; :class:`RecordedCameraStage` (at the camera
rate) delivers the exposure of its frame, or none where the file has no message for that frame (a camera that sent
nothing is ``None`` in the exposure, as in replay). A damaged file plays every frame of every intact chunk (a lost
chunk's exposures are frames with no exposure) and, at its end, stops the run saying what was damaged.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mechanical.rig import Rig
from ocusim.errors import StageError
from ocusim.loop import Tick
from ocusim.recording import CONTROLS_TOPIC, SESSION_CHECKS
from ocusim.state import Exposure, SimState, Truth
from tracking.replay import rig_from_stream
from tracking.stream import ScanResult, damage_summary, scan_stream, stream_info

__all__ = ["RecordedCameraStage", "RecordedControlsStage", "RecordedStream"]

_EPS_S = 1e-9


def _why_no_rate(info: dict) -> str:
    """Why a file (its ``tracking.stream.stream_info``) cannot be a source: fewer than two exposures, and what
    explains it (damage, the photocoagulation mode's recording, no camera channels at all)."""
    n = int(info["frames"])
    count = f"{n} exposure{'' if n == 1 else 's'}"
    if info["error"]:
        return f"{count} before its damage ({info['error']}): a source needs at least two to know its rate"
    if info["metadata"].get("ocusim", {}).get("mode") == "photocoagulation":
        return ("a recording of the photocoagulation mode: its slit lamp has no tracking cameras, so it has no "
                "exposure to play (`ocusim session replay` replays a session of that mode)")
    if not info["complete"]:
        return (f"{count} in its {info['bytes']} bytes: the file is cut off (no footer: a recording killed, or a copy "
                "cut short) before a source's two exposures at least")
    if not any(t.startswith("/cameras/") for t in info["channels"]):
        return "no camera channel (/cameras/N/spots): not an LED stream, nor a session of the vitrectomy mode"
    return f"{count}: a source needs at least two to know its rate"


class RecordedStream:
    """An LED stream or session file opened as a source.

    Args:
        path: the ``.mcap`` file.
        rig_path: a ``rig.toml`` to use instead of the stream's attachments.

    Attributes:
        rig: the rig (attached, or ``rig_path``). camera_hz: the exposure rate, Hz (from the exposures' times).
        frames: exposures in the file. duration_s: the simulated time that covers them, s.
        has_controls: whether the file carries ``/controls`` (a file without them plays with the configured ones).
        has_truth: whether it carries ``/truth/leds``.

    Raises:
        tracking.StreamError: not an LED stream, or no rig to track it with.
        StageError: fewer than two exposures (no rate can be read from it).
    """

    def __init__(self, path: str | Path, rig_path: str | Path | None = None):
        self.path = Path(path)
        info = stream_info(self.path, SESSION_CHECKS)
        self.info = info
        self.frames = int(info["frames"])
        if self.frames < 2 or not info["camera_hz"]:
            raise StageError(f"{self.path}: {_why_no_rate(info)}")
        # the rate from the frame numbers, so that exposures lost to damage do not slow it
        self.camera_hz = round(info["camera_hz"], 6)
        self.duration_s = (info["last_frame"] + 1) / self.camera_hz
        self.has_controls = CONTROLS_TOPIC in info["channels"]
        self.has_truth = "/truth/leds" in info["channels"]
        self.result = ScanResult()
        self._messages: Iterator = scan_stream(self.path, self.result, SESSION_CHECKS)
        self._pending: tuple[str, float, dict] | None = self._next()
        self.rig: Rig = rig_from_stream(self.result, self.path, None if rig_path is None else Path(rig_path))
        self.n_cameras = len(self.rig.cameras)
        self._frames: dict[int, dict] = {}
        self._controls: deque = deque()
        self._last_frame = -1
        self._last_control_t = -1.0
        self.ended = False
        self.name = str(self.path)

    def stages(self) -> tuple:
        """The source's stages: the controls at the physics rate, the exposures at the camera rate."""
        return RecordedControlsStage(self), RecordedCameraStage(self)

    def _next(self):
        try:
            return next(self._messages)
        except StopIteration:
            self.ended = True
            return None

    def _read_one(self) -> bool:
        """Take one message into the buffers; False at the end of the file (or its break)."""
        item = self._pending if self._pending is not None else (None if self.ended else self._next())
        self._pending = None
        if item is None:
            return False
        topic, _, msg = item
        if topic == CONTROLS_TOPIC:
            self._controls.append(msg)
            self._last_control_t = float(msg["t"])
        elif "frame" in msg and not topic.endswith("/image"):
            frame = int(msg["frame"])
            entry = self._frames.setdefault(frame, {"t": float(msg["t"]), "spots": [None] * self.n_cameras,
                                                    "truth": None})
            if topic == "/truth/leds":
                entry["truth"] = msg
            elif topic.startswith("/cameras/") and topic.endswith("/spots"):
                cam = int(topic.split("/")[2])
                if cam < self.n_cameras:
                    entry["spots"][cam] = np.asarray(msg["spots"], dtype=float).reshape(-1, 4)
            self._last_frame = max(self._last_frame, frame)
        return True

    def controls_until(self, t: float) -> list[dict]:
        """The recorded control changes up to time ``t`` (s), in order, not given before."""
        while (self._last_control_t <= t + _EPS_S or self._last_frame_t() <= t + 2.0 / self.camera_hz) \
                and self._read_one():
            pass
        out = []
        while self._controls and float(self._controls[0].get("t", 0.0)) <= t + _EPS_S:
            out.append(self._controls.popleft())
        return out

    def _last_frame_t(self) -> float:
        return self._last_frame / self.camera_hz if self._last_frame >= 0 else -1.0

    def frame(self, frame: int) -> dict | None:
        """The exposure ``frame`` (``{"t", "spots", "truth"}``), or None if the file has none for it."""
        while self._last_frame <= frame and self._read_one():
            pass
        for old in [f for f in self._frames if f < frame]:
            del self._frames[old]
        return self._frames.pop(frame, None)

    def done_after(self, frame: int) -> bool:
        """Whether the file holds nothing after exposure ``frame`` (its end, or its break, was reached)."""
        return self.ended and not any(f > frame for f in self._frames)

    @property
    def broken(self) -> str | None:
        """The damage and malformed messages met so far, in one line; None for an intact file. Every intact frame
        is played: damage does not stop a run before the file's end."""
        r = self.result
        if not r.damage and not r.bad_messages:
            return None
        return damage_summary(self.path, r.broken_at, len(r.damage), len(r.bad_messages),
                              "every intact frame was played")


class RecordedControlsStage:
    """Applies the recorded control changes at their times (physics rate)."""

    name = "source"

    def __init__(self, stream: RecordedStream):
        self.stream = stream

    def open(self, sim: SimState) -> None:
        if self.stream.has_truth:
            sim.truth = sim.truth or Truth()

    def run(self, tick: Tick, sim: SimState) -> None:
        for msg in self.stream.controls_until(tick.t):
            values = msg.get("values")
            if not isinstance(values, dict):
                raise StageError(f"{self.stream.path}: /controls at t = {msg.get('t')}: no values")
            sim.controls.set(float(msg["t"]), str(msg.get("source", "recording")), **values)

    def close(self) -> None:
        pass


class RecordedCameraStage:
    """Delivers each recorded exposure in turn (camera rate); stops the run at the file's end or break."""

    name = "cameras"

    def __init__(self, stream: RecordedStream):
        self.stream = stream

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        s = self.stream
        entry = s.frame(tick.call)
        if entry is None:
            sim.exposure = None
            if s.done_after(tick.call):
                if s.broken:
                    sim.request_stop(s.broken)
                else:
                    sim.end()
            return
        sim.exposure = Exposure(frame=tick.call, t=entry["t"], spots=entry["spots"], images=[])
        sim.exposures += 1
        truth = entry["truth"]
        if truth is not None and sim.truth is not None:
            sim.truth.leds = {k: np.asarray(v, dtype=float) for k, v in truth["leds"].items()}
            sim.truth.visible = {k: list(v) for k, v in truth.get("visible", {}).items()}

    def close(self) -> None:
        pass
