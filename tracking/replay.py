"""Replay: recorded LED streams through the tracker, to JSONL or MCAP (DESIGN.md, Contracts: Replay output).

Frames are read in file order; an exposure's spots from all cameras are grouped by their ``frame`` number, and a
camera with no message for a frame is treated as having dropped out of it. A truncated or corrupt stream replays
every readable frame, and the result says where it broke. With ``/truth/leds`` present the error against the truth
is accumulated: in-plane (rig x, y: across the cameras' common viewing direction) and depth (rig z).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from mechanical.rig import LED_NAMES, Rig, RigError, parse_rig
from tracking.messages import Check
from tracking.schemas import schema_bytes
from tracking.stream import RIG_ATTACHMENT, BadMessage, ScanResult, StreamError, damage_report, scan_stream
from tracking.tracker import TrackedFrame, Tracker


@dataclass
class StreamFrame:
    """One exposure read from a stream: spots per camera (None where the camera sent nothing), and the truth."""

    frame: int
    t: float
    spots: list[np.ndarray | None]
    truth: dict[str, np.ndarray] | None = None


def rig_from_stream(result: ScanResult, stream: Path, rig_path: Path | None) -> Rig:
    """The rig: ``rig_path`` if given, else the stream's attachments.

    Raises:
        StreamError: the stream carries no rig or camera models and no ``rig_path`` was given.
    """
    if rig_path is not None:
        from mechanical.rig import load_rig

        return load_rig(rig_path)
    damaged = [d for d in result.damage if d.what == "attachment"]
    # a file cut short or damaged before its attachments' end lost them with it: say so, not that none was attached
    cut = f" (the file is damaged or cut short: {result.error})" if result.damage and not damaged else ""
    if RIG_ATTACHMENT not in result.attachments:
        for d in damaged:
            if d.name in (RIG_ATTACHMENT, None):
                raise StreamError(f"{stream}: the rig.toml attachment is damaged ({d.describe()}); pass --rig "
                                  "RIG.toml")
        raise StreamError(f"{stream}: the stream has no rig.toml or camera models attached{cut}; pass --rig RIG.toml")
    texts = {}
    for name, data in result.attachments.items():
        if name == RIG_ATTACHMENT or name.endswith(".cameramodel"):
            try:
                text = data.decode()
            except UnicodeDecodeError as e:
                raise StreamError(f"{stream}: attachment {name} is not UTF-8 text (byte {e.start}); pass --rig "
                                  "RIG.toml") from e
            if name != RIG_ATTACHMENT:
                texts[name] = text
    try:
        return parse_rig(result.attachments[RIG_ATTACHMENT].decode(), stream.parent / f"{stream.name}#rig.toml",
                         model_texts=texts)
    except RigError as e:
        lost = [d.name for d in damaged if d.name and d.name.endswith(".cameramodel")]
        why = f" (damaged attachments: {', '.join(lost)})" if lost else cut
        raise StreamError(f"{e}{why}; pass --rig RIG.toml to use another rig") from e


def read_frames(path: Path, result: ScanResult, n_cameras: Callable[[], int],
                checks: dict[str, Check] | None = None) -> Iterator[StreamFrame]:
    """Group a stream's messages into exposures, in order; see :func:`tracking.stream.scan_stream` for ``result``.

    Args:
        path: the stream.
        result: filled as the file is read (attachments first, so the rig is known before the first frame).
        n_cameras: called once, at the first message, for the number of cameras.
        checks: checks of channels beyond the LED stream's (see :func:`tracking.stream.scan_stream`).
    """
    current: StreamFrame | None = None
    C = None
    for topic, _, msg in scan_stream(path, result, checks):
        if topic.endswith("/image") or "frame" not in msg:
            continue
        if C is None:
            C = n_cameras()
        frame = int(msg["frame"])
        if current is not None and frame != current.frame:
            yield current
            current = None
        if current is None:
            current = StreamFrame(frame=frame, t=float(msg["t"]), spots=[None] * C)
        if topic == "/truth/leds":
            current.truth = {k: np.asarray(v, dtype=float) for k, v in msg["leds"].items()}
        elif topic.startswith("/cameras/") and topic.endswith("/spots"):
            cam = int(topic.split("/")[2])
            if cam < C:
                current.spots[cam] = np.asarray(msg["spots"], dtype=float).reshape(-1, 4)
    if current is not None:
        yield current


@dataclass
class TruthError:
    """Accumulated tracking error against the truth, per LED (mm)."""

    sq_xy: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LED_NAMES, 0.0))
    sq_z: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LED_NAMES, 0.0))
    count: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LED_NAMES, 0))
    frames: int = 0
    frames_all_tracked: int = 0

    def add(self, tracked: TrackedFrame, truth: dict[str, np.ndarray]) -> None:
        self.frames += 1
        self.frames_all_tracked += all(tracked.leds.get(n) is not None for n in truth)
        for n, p in truth.items():
            got = tracked.leds.get(n)
            if got is None or n not in self.count:
                continue
            e = got - p
            self.sq_xy[n] += float(e[0] ** 2 + e[1] ** 2)
            self.sq_z[n] += float(e[2] ** 2)
            self.count[n] += 1

    def summary(self) -> dict:
        """RMS in-plane and depth error per LED (mm), and the share of frames with every LED tracked."""
        per = {n: {"rms_inplane_mm": float(np.sqrt(self.sq_xy[n] / c)) if c else None,
                   "rms_depth_mm": float(np.sqrt(self.sq_z[n] / c)) if c else None, "tracked_frames": c}
               for n, c in self.count.items()}
        return {"frames": self.frames, "all_tracked_share": self.frames_all_tracked / self.frames if self.frames else 0,
                "leds": per}


@dataclass
class ReplayResult:
    """What a replay did: frames replayed, the truth comparison (if any), and where the stream broke (if it did)."""

    frames: int
    truth: dict | None
    broken_at_byte: int | None
    error: str | None
    last_frame: int | None
    rejected_spots: int = 0
    unmatched_spots: int = 0
    missing_camera_frames: int = 0
    untracked: dict[str, int] = field(default_factory=dict)
    damage: list = field(default_factory=list)  # tracking.mcapscan.Damage, in file order
    bad_messages: list[BadMessage] = field(default_factory=list)
    finished: bool = True  # the writer finished the file (False: a recording cut off)
    damage_report: list[dict] = field(default_factory=list)  # see tracking.stream.damage_report

    @property
    def intact(self) -> bool:
        """No damage and no malformed message (a recording cut off at a chunk's end is intact up to there)."""
        return not self.damage and not self.bad_messages


# Exposures tracked per batch: the triangulation is vectorised over a block (see Tracker.track_many).
REPLAY_BLOCK = 256


class _Output:
    """Where a replay writes its output until it ends: a hidden file beside it (beside the file a link points at),
    put in its place by :meth:`finish`, so that a replay that fails (a stream that is not one, no rig, an interrupt,
    a full disk) leaves an existing output as it was and no new one. An output that is no regular file (a device, a
    pipe: nothing to hold back) is written directly, as ``ocusim.sessionfile.StartingSession`` writes a session."""

    def __init__(self, path: Path, mode: str):
        self.target = Path(os.path.realpath(path))
        direct = self.target.exists() and not self.target.is_file()
        self.part = self.target if direct else self.target.with_name(f".{self.target.name}.{os.getpid()}.part")
        self.f: IO = open(self.part, mode)  # noqa: SIM115 - closed in finish()

    def finish(self, keep: bool) -> None:
        """Close the file and put it in the output's place (``keep``), or remove it."""
        try:
            self.f.close()
            if keep and self.part != self.target:
                os.replace(self.part, self.target)
        finally:
            if self.part != self.target:
                self.part.unlink(missing_ok=True)  # gone once it took the output's place


class _JsonlSink:
    def __init__(self, path: Path):
        self.out = _Output(path, "w")

    def write(self, tracked: TrackedFrame) -> None:
        self.out.f.write(json.dumps(tracked.to_json(), separators=(",", ":")) + "\n")

    def close(self, keep: bool) -> None:
        self.out.finish(keep)


TRACKING_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.Tracked",
                   "description": "Replay output of one exposure (DESIGN.md, Replay output); mm, rig frame.",
                   "type": "object", "required": ["frame", "t"]}


class _McapSink:
    """The replay record split into channels: ``/tracking/leds``, ``/tracking/eye``, ``/tracking/tools``."""

    def __init__(self, path: Path, stamp: dict[str, str]):
        from mcap.writer import CompressionType, Writer

        self.out = _Output(path, "wb")
        self.w = Writer(self.out.f, compression=CompressionType.ZSTD)
        self.w.start(profile="ocusim", library="ocusim")
        self.w.add_metadata("ocusim", dict(stamp))
        sid = self.w.register_schema("ocusim.Tracked", "jsonschema", schema_bytes(TRACKING_SCHEMA))
        self.ch = {k: self.w.register_channel(f"/tracking/{k}", "json", sid) for k in ("leds", "eye", "tools")}
        self.seq = 0

    def write(self, tracked: TrackedFrame) -> None:
        rec = tracked.to_json()
        head = {"frame": rec["frame"], "t": rec["t"]}
        parts = {"leds": {k: rec[k] for k in ("leds", "views", "residual_px", "method")},
                 "eye": {"eye_rotation": rec["eye_rotation"]}, "tools": {"tools": rec["tools"]}}
        ns = int(round(rec["t"] * 1e9))
        for k, body in parts.items():
            self.w.add_message(self.ch[k], ns, json.dumps(head | body, separators=(",", ":")).encode(), ns, self.seq)
        self.seq += 1

    def close(self, keep: bool) -> None:
        try:
            if keep:
                self.w.finish()
        except BaseException:
            self.out.finish(False)  # a summary that could not be written: no output
            raise
        self.out.finish(keep)


def replay(stream: str | Path, out: str | Path | None, rig_path: str | Path | None = None,
           stamp: dict[str, str] | None = None, progress: Callable[[int], None] | None = None,
           smoothing: dict[str, float] | None = None, checks: dict[str, Check] | None = None,
           each: Callable[[dict], None] | None = None) -> ReplayResult:
    """Replay ``stream`` through a fresh :class:`Tracker`, writing ``out`` (``.jsonl`` or ``.mcap``; None: none).

    ``smoothing``: One-Euro parameters for the tracker (see :class:`tracking.tracker.Tracker`), or None.
    ``checks``: checks of channels beyond the LED stream's (a session's ``/controls``, ``/events``).
    ``each``: called with each exposure's replay record (``TrackedFrame.to_json()``) in order, as it is written
    (a :class:`tracking.expect.Comparison`'s ``add``).

    A damaged stream replays every frame of every intact chunk; the result lists the damage and the malformed
    messages skipped.

    Raises:
        StreamError: not a stream at all, or no rig to track with (see :func:`rig_from_stream`).
    """
    stream = Path(stream)
    result = ScanResult()
    state: dict = {}

    def n_cameras() -> int:
        state["rig"] = rig_from_stream(result, stream, Path(rig_path) if rig_path else None)
        return len(state["rig"].cameras)

    sink = None
    if out is not None:
        out = Path(out)
        if out.suffix not in (".jsonl", ".mcap"):
            raise StreamError(f"{out}: the output must end in .jsonl or .mcap")
        sink = _JsonlSink(out) if out.suffix == ".jsonl" else _McapSink(out, stamp or {})
    truth = TruthError()
    frames, last = 0, None
    tracker = None
    pending: list[StreamFrame] = []
    counts = {"rejected": 0, "unmatched": 0, "missing": 0}
    untracked = dict.fromkeys(LED_NAMES, 0)
    seen_t: list[float] = []
    seen_f: list[int] = []

    def flush() -> None:
        nonlocal frames, last
        for f, tracked in zip(pending, tracker.track_many([(f.frame, f.t, f.spots) for f in pending]), strict=True):
            if sink is not None:
                sink.write(tracked)
            if each is not None:
                each(tracked.to_json())
            counts["rejected"] += tracked.rejected_spots
            counts["unmatched"] += tracked.unmatched_spots
            counts["missing"] += len(tracked.missing_cameras)
            for name, p in tracked.leds.items():
                untracked[name] += p is None
            if f.truth is not None:
                truth.add(tracked, f.truth)
            frames += 1
            last = f.frame
            seen_t.append(f.t)
            seen_f.append(f.frame)
        pending.clear()
        if progress is not None:
            progress(frames)

    done = False
    try:
        for f in read_frames(stream, result, n_cameras, checks):
            if tracker is None:
                tracker = Tracker(state["rig"], smoothing=smoothing)
            pending.append(f)
            if len(pending) >= REPLAY_BLOCK:
                flush()
        if pending:
            flush()
        done = True
    finally:
        if sink is not None:
            # a stream that turned out to be none (not a stream, no rig) or to hold no exposure writes nothing
            sink.close(keep=done and frames > 0)
    if frames == 0 and "rig" not in state:
        rig_from_stream(result, stream, Path(rig_path) if rig_path else None)  # say why nothing was replayed
    return ReplayResult(frames=frames, truth=truth.summary() if truth.frames else None,
                        broken_at_byte=result.broken_at, error=result.error, last_frame=last,
                        rejected_spots=counts["rejected"], unmatched_spots=counts["unmatched"],
                        missing_camera_frames=counts["missing"], untracked=untracked, damage=list(result.damage),
                        bad_messages=list(result.bad_messages), finished=result.complete,
                        damage_report=damage_report(result.damage, seen_t, seen_f))
