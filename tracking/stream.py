"""LED streams: the MCAP files of recorded camera observations (DESIGN.md, Contracts: LED stream).

Writing: :class:`StreamWriter` registers the channels, attaches ``rig.toml`` and the camera models, and writes one
JSON message per exposure and camera. Reading: :func:`stream_info` summarises a file; :func:`scan_stream` walks its
records in order and, on a truncated or corrupt file, stops at the break and says where, having yielded every
readable record before it.
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from tracking.errors import TrackingError
from tracking.messages import Check, Malformed, check_for, frame_of
from tracking.schemas import COMPRESSED_IMAGE_SCHEMA, SPOTS_SCHEMA, TRUTH_SCHEMA, schema_bytes

PROFILE = "ocusim"
RIG_ATTACHMENT = "rig.toml"
# Small chunks: an interrupted recording loses at most one chunk, and a reader can stop at a break cleanly.
CHUNK_SIZE = 32 * 1024
# The chunk in progress is written out at least this often (wall clock), so a killed recorder loses at most this much.
FLUSH_S = 1.0


class StreamError(TrackingError, RuntimeError):
    """A stream that cannot be read as an LED stream; the message names the file and, for a break, the offset."""


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


class StreamWriter:
    """Writes an LED stream.

    Args:
        path: the ``.mcap`` file to create.
        rig_toml: the rig description's text (attached as ``rig.toml``).
        camera_models: ``cameras/<i>.cameramodel`` -> model text, in camera order.
        stamp: key -> text stored as the file's ``ocusim`` metadata (the command that made it, seed, version).
        attachments: more files to attach, name -> (media type, bytes) (a session's ``config.toml``, its maneuver).

    Besides the LED stream's own channels, a writer takes channels of its own (:meth:`channel`, :meth:`message`): a
    session's ``/controls`` and ``/events``.
    """

    def __init__(self, path: str | Path, rig_toml: str, camera_models: dict[str, str], stamp: dict[str, str],
                 attachments: dict[str, tuple[str, bytes]] | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="ocusim")
        self._w.add_metadata("ocusim", dict(stamp))
        self._w.add_attachment(0, 0, RIG_ATTACHMENT, "application/toml", rig_toml.encode())
        for name, text in camera_models.items():
            self._w.add_attachment(0, 0, name, "text/plain", text.encode())
        for name, (media, data) in (attachments or {}).items():
            self._w.add_attachment(0, 0, name, media, data)
        spots = self._w.register_schema("ocusim.Spots", "jsonschema", schema_bytes(SPOTS_SCHEMA))
        image = self._w.register_schema("foxglove.CompressedImage", "jsonschema", schema_bytes(COMPRESSED_IMAGE_SCHEMA))
        truth = self._w.register_schema("ocusim.TruthLeds", "jsonschema", schema_bytes(TRUTH_SCHEMA))
        n = len(camera_models)
        self._spots = [self._w.register_channel(f"/cameras/{i}/spots", "json", spots, {"camera": str(i)})
                       for i in range(n)]
        self._images = [self._w.register_channel(f"/cameras/{i}/image", "json", image, {"camera": str(i)})
                        for i in range(n)]
        self._truth = self._w.register_channel("/truth/leds", "json", truth)
        self._seq: dict[int, int] = {}
        self._topics: dict[str, int] = {}
        self._flushed = time.monotonic()
        self.closed = False

    def channel(self, topic: str, schema_name: str, schema: dict) -> None:
        """Register a JSON channel ``topic`` with its JSON schema (titled ``schema_name``)."""
        sid = self._w.register_schema(schema_name, "jsonschema", schema_bytes(schema))
        self._topics[topic] = self._w.register_channel(topic, "json", sid)

    def has_channel(self, topic: str) -> bool:
        """Whether a JSON channel ``topic`` is registered (by :meth:`channel`)."""
        return topic in self._topics

    def message(self, topic: str, t: float, obj: dict) -> None:
        """One JSON message on a channel registered with :meth:`channel`; log time ``t`` (s)."""
        self._add(self._topics[topic], t, _json(obj))

    def exposure(self, frame: int, t: float, spots: list[np.ndarray | None],
                 images: list[np.ndarray | None] | None = None,
                 truth: tuple[dict[str, np.ndarray], dict[str, list[int]]] | None = None) -> None:
        """One exposure of every camera: the spots of each camera that sent any (None: nothing sent), the raw frames
        present, and the truth ``(leds, visible)`` of a synthetic stream (see :meth:`spots`, :meth:`image`,
        :meth:`truth`)."""
        for camera, s in enumerate(spots):
            if s is not None:
                self.spots(camera, frame, t, s)
        for camera, image in enumerate(images or ()):
            if image is not None:
                self.image(camera, frame, t, image)
        if truth is not None:
            self.truth(frame, t, *truth)

    def _add(self, channel: int, t: float, data: bytes) -> None:
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        self._w.add_message(channel, _ns(t), data, _ns(t), seq)
        now = time.monotonic()
        if now - self._flushed >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Write out the chunk in progress and flush the file (also done at least every :data:`FLUSH_S` s)."""
        self._w.flush()
        self._flushed = time.monotonic()

    def spots(self, camera: int, frame: int, t: float, spots: np.ndarray) -> None:
        """One exposure's spots (N, 4): u, v px, flux counts, area px."""
        rows = np.asarray(spots, dtype=float).reshape(-1, 4).tolist()  # Python floats, as json writes them
        self._add(self._spots[camera], t, _json({"frame": int(frame), "t": float(t), "spots": rows}))

    def image(self, camera: int, frame: int, t: float, image: np.ndarray) -> None:
        """One raw frame (H, W) uint8/uint16, stored as PNG in a foxglove.CompressedImage."""
        import cv2

        ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise StreamError(f"{self.path}: could not PNG-encode camera {camera} frame {frame}")
        ns = _ns(t)
        msg = {"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}, "frame_id": f"camera{camera}",
               "data": base64.b64encode(png.tobytes()).decode(), "format": "png"}
        self._add(self._images[camera], t, _json(msg))

    def truth(self, frame: int, t: float, leds: dict[str, np.ndarray], visible: dict[str, list[int]]) -> None:
        """Ground truth: LED positions (3,) mm rig frame, and the cameras that see each."""
        msg = {"frame": int(frame), "t": float(t), "leds": {k: [float(x) for x in v] for k, v in leds.items()},
               "visible": {k: [int(c) for c in v] for k, v in visible.items()}}
        self._add(self._truth, t, _json(msg))

    def close(self) -> None:
        """Finish the file (summary, index, footer); safe to call twice."""
        if not self.closed:
            self.closed = True
            try:
                self._w.finish()
            finally:
                self._file.close()

    def __enter__(self) -> StreamWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class BadMessage:
    """A message skipped as malformed: its channel, time, the frame it claims (if any), why, and its chunk's byte."""

    topic: str
    t: float
    frame: int | None
    reason: str
    at_byte: int

    def to_json(self) -> dict:
        return {"topic": self.topic, "t": self.t, "frame": self.frame, "reason": self.reason, "at_byte": self.at_byte}


@dataclass
class ScanResult:
    """What :func:`scan_stream` found besides the messages: attachments, metadata, channels, and every damage.

    Attributes:
        attachments: name -> bytes (those whose CRC holds). metadata: name -> key/value. channels: id -> topic.
        damage: the byte ranges that could not be read (:class:`tracking.mcapscan.Damage`), in file order.
        bad_messages: messages skipped as malformed, repeated or out of order (:class:`BadMessage`).
        complete: the writer finished the file (a footer); False for a recording that was cut off.
    """

    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, str] = field(default_factory=dict)
    damage: list = field(default_factory=list)
    bad_messages: list[BadMessage] = field(default_factory=list)
    complete: bool = False
    records: Any = None  # the tracking.mcapscan.Walk underneath: schema and channel records, for a copier

    @property
    def broken_at(self) -> int | None:
        """The first damaged byte, or None."""
        return self.damage[0].start if self.damage else None

    @property
    def error(self) -> str | None:
        """The damage in one line (the first range, and how many more), or None."""
        if not self.damage:
            return None
        more = f"; and {len(self.damage) - 1} more damaged ranges" if len(self.damage) > 1 else ""
        return self.damage[0].describe() + more

    @property
    def damaged_attachments(self) -> list[str]:
        """The names of attachments whose CRC failed (``?`` where even the name is unreadable)."""
        return [d.name or "?" for d in self.damage if d.what == "attachment"]


def scan_stream(path: str | Path, result: ScanResult | None = None, checks: dict[str, Check] | None = None,
                raw: bool = False) -> Iterator[tuple[str, float, dict]]:
    """Yield ``(topic, t, message)`` for every intact, well-formed message of an LED stream, in file order.

    Damaged chunks are skipped (see :mod:`tracking.mcapscan`) and every later intact one is read. Each message is
    checked (:func:`tracking.messages.check_for`, with ``checks`` for channels this package does not know): a
    malformed one, or one that repeats or goes back (a sequence number or frame not after the last on its channel:
    a chunk written twice), is skipped and noted in ``result.bad_messages``. Attachments, metadata and channels land
    in ``result`` as they are met. With ``raw``, yields ``(topic, t, (message, RawMessage))`` for a copier.

    Raises:
        StreamError: the file does not exist or is not MCAP at all.
    """
    from tracking.mcapscan import Walk, walk

    path = Path(path)
    result = result if result is not None else ScanResult()
    found = result.records = Walk()
    if not path.exists():
        raise StreamError(f"{path}: no such file")
    if path.is_dir():
        raise StreamError(f"{path}: is a folder, not an MCAP file")
    messages = walk(path, found)
    result.damage = found.damage  # the same list: it grows as the walk meets damage
    seen_attachments = seen_metadata = seen_channels = 0
    last_seq: dict[int, int] = {}
    last_frame: dict[int, int] = {}
    check_cache: dict[int, Check] = {}
    while True:
        try:
            m = next(messages)
        except StopIteration:
            break
        except ValueError as e:
            raise StreamError(f"{path}: not an MCAP file ({e})") from e
        except OSError as e:
            raise StreamError(f"{path}: cannot be read ({e.strerror or e})") from e
        finally:
            result.complete = found.complete
            # what the walk met since the last message (usually nothing: checked by counts, not copied)
            if len(found.channels) != seen_channels:
                for ch in found.channels.values():
                    result.channels.setdefault(ch.id, ch.topic)
                seen_channels = len(found.channels)
            if len(found.attachments) != seen_attachments:
                for a in found.attachments[seen_attachments:]:
                    result.attachments[a.name] = a.data
                seen_attachments = len(found.attachments)
            if len(found.metadata) != seen_metadata:
                for md in found.metadata[seen_metadata:]:
                    result.metadata[md.name] = dict(md.metadata)
                seen_metadata = len(found.metadata)
        topic = result.channels.get(m.channel_id)
        t = m.log_time / 1e9
        if topic is None:
            result.bad_messages.append(BadMessage(f"channel {m.channel_id}", t, None, "on a channel never defined",
                                                  m.chunk_offset))
            continue
        prev = last_seq.get(m.channel_id)
        if prev is not None and m.sequence <= prev and (m.sequence, prev) != (0, 0):
            result.bad_messages.append(BadMessage(topic, t, None, f"sequence {m.sequence} repeats or goes back "
                                                                  f"(last {prev}): a repeated chunk?", m.chunk_offset))
            continue
        try:
            msg = json.loads(m.data)
        except ValueError as e:
            result.bad_messages.append(BadMessage(topic, t, None, f"not JSON ({e})", m.chunk_offset))
            last_seq[m.channel_id] = m.sequence
            continue
        check = check_cache.get(m.channel_id)
        if check is None:
            check = check_cache[m.channel_id] = check_for(topic, checks)
        try:
            msg = check(msg)
        except Malformed as e:
            result.bad_messages.append(BadMessage(topic, t, frame_of(msg), str(e), m.chunk_offset))
            last_seq[m.channel_id] = m.sequence
            continue
        frame = frame_of(msg)
        if frame is not None:
            pf = last_frame.get(m.channel_id)
            if pf is not None and frame <= pf:
                result.bad_messages.append(BadMessage(topic, t, frame, f"frame {frame} repeats or goes back (last "
                                                                       f"{pf})", m.chunk_offset))
                continue
            last_frame[m.channel_id] = frame
        last_seq[m.channel_id] = m.sequence
        yield topic, t, ((msg, m) if raw else msg)


def _frames_at(times: list[float], ts: np.ndarray, frames: np.ndarray) -> list[int]:
    """Frame numbers at ``times`` (s), from the intact exposures' (t, frame): interpolated, extrapolated at the
    rate."""
    if len(ts) == 0:
        return []
    x = np.asarray(times, dtype=float)
    if len(ts) == 1:
        return [int(frames[0])] * len(x)
    rate = (frames[-1] - frames[0]) / (ts[-1] - ts[0]) if ts[-1] > ts[0] else 0.0
    f = np.interp(x, ts, frames)
    f = np.where(x < ts[0], frames[0] + (x - ts[0]) * rate, f)
    f = np.where(x > ts[-1], frames[-1] + (x - ts[-1]) * rate, f)
    return sorted({int(round(v)) for v in f})


def damage_summary(path, first_byte: int | None, ranges: int, bad: int, kept: str) -> str:
    """The one error line of a damaged input: how many damaged ranges (the first at ``first_byte``) and malformed
    messages, and what was kept."""
    parts = []
    if ranges:
        parts.append(f"{ranges} damaged byte range{'s' if ranges > 1 else ''} (the first at byte {first_byte})")
    if bad:
        parts.append(f"{bad} malformed message{'s' if bad > 1 else ''} skipped")
    return f"{path}: {' and '.join(parts)}; {kept}"


def damage_report(damage: list, ts, frames) -> list[dict]:
    """The damage as plain JSON, each range with the frames it held: their numbers estimated from the lost spots
    messages' times against the intact exposures' times ``ts`` (s) and frame numbers ``frames``."""
    ts, frames = np.asarray(ts, dtype=float), np.asarray(frames, dtype=float)
    return [_damage_json(d, ts, frames) for d in damage]


def _damage_json(d, ts: np.ndarray, frames: np.ndarray) -> dict:
    spot_times = sorted(t for topic, v in d.lost.items() if topic.endswith("/spots") for t in v)
    lost_frames = _frames_at(spot_times, ts, frames)
    held = _frames_at(sorted(t for topic, v in d.lost.items() if topic.startswith("/cameras/") or
                             topic == "/truth/leds" for t in v), ts, frames)
    all_times = [t for v in d.lost.values() for t in v]
    return {"start_byte": d.start, "end_byte": d.end, "what": d.what, "name": d.name, "reason": d.reason,
            "contents_known": d.known, "lost": {topic: len(v) for topic, v in sorted(d.lost.items())},
            "t": [min(all_times), max(all_times)] if all_times else None,
            "frames": [held[0], held[-1]] if held else None,
            "frames_lost": len(lost_frames), "describe": d.describe()}


def stream_info(path: str | Path, checks: dict[str, Check] | None = None) -> dict:
    """Summarise an LED stream: cameras, frames, duration, channels with counts, attachments, stamp, and damage.

    Every record is read (a damaged file's summary cannot be trusted). ``damage`` lists each unreadable byte range
    with the channels, times and frames it held (where an index says); ``bad_messages`` the messages skipped.
    """
    path = Path(path)
    result = ScanResult()
    counts: dict[str, int] = {}
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    spot_t: list[float] = []
    spot_f: list[int] = []
    spots_topic = None
    for topic, t, msg in scan_stream(path, result, checks):
        counts[topic] = counts.get(topic, 0) + 1
        first.setdefault(topic, t)
        last[topic] = t
        if topic.endswith("/spots") and spots_topic in (None, topic):
            spots_topic = topic
            spot_t.append(t)
            spot_f.append(msg["frame"])
    cameras = sorted({int(topic.split("/")[2]) for topic in result.channels.values() if topic.startswith("/cameras/")})
    spot_frames = [counts.get(f"/cameras/{i}/spots", 0) for i in cameras]
    # the exposures' span (a session's /controls and /events may reach past its last exposure)
    spans = [t for t in first if t.startswith("/cameras/")] or list(first)
    t0 = min((first[t] for t in spans), default=None)
    t1 = max((last[t] for t in spans), default=None)
    damage = damage_report(result.damage, spot_t, spot_f)
    rate = (spot_f[-1] - spot_f[0]) / (spot_t[-1] - spot_t[0]) if len(spot_t) > 1 and spot_t[-1] > spot_t[0] else None
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "cameras": cameras,
        "frames": max(spot_frames, default=0),
        "frames_per_camera": spot_frames,
        "first_frame": spot_f[0] if spot_f else None,
        "last_frame": spot_f[-1] if spot_f else None,
        "camera_hz": rate,
        "duration_s": (t1 - t0) if t0 is not None else 0.0,
        "start_s": t0,
        "channels": {topic: {"messages": counts.get(topic, 0), "first_s": first.get(topic), "last_s": last.get(topic)}
                     for topic in sorted(set(result.channels.values()))},
        "attachments": {name: len(data) for name, data in result.attachments.items()},
        "metadata": result.metadata,
        "finished": result.complete,
        "complete": result.complete and not result.damage and not result.bad_messages,
        "damage": damage,
        "frames_lost": sum(d["frames_lost"] for d in damage),
        "damaged_attachments": result.damaged_attachments,
        "bad_messages": [b.to_json() for b in result.bad_messages],
        "broken_at_byte": result.broken_at,
        "error": result.error,
    }


@dataclass
class Recovered:
    """What :func:`recover_stream` copied and what it left out."""

    messages: int
    attachments: int
    metadata: int
    damage: list
    bad_messages: list[BadMessage]


def recover_stream(src: str | Path, dst: str | Path, checks: dict[str, Check] | None = None) -> Recovered:
    """Write ``dst``: a clean, finished MCAP copy of everything intact in ``src``.

    Every message of every intact chunk that passes its channel's check (see :func:`scan_stream`) is copied byte for
    byte with its times and sequence number; attachments whose CRC holds and the metadata are copied before the
    messages (so a reader knows the rig before the first frame); damaged ranges and malformed messages are left out
    and returned.

    Raises:
        StreamError: ``src`` is not MCAP, or ``dst`` cannot be written.
    """
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    head = ScanResult()
    for _ in scan_stream(src, head, checks):  # first pass: the attachments and metadata, wherever they lie
        pass
    try:
        f = open(dst, "wb")  # noqa: SIM115 - closed below
    except OSError as e:
        raise StreamError(f"{dst}: cannot be written ({e.strerror or e})") from e
    result = ScanResult()
    n = 0
    with f:
        w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="ocusim recover")
        for name, md in head.metadata.items():
            w.add_metadata(name, md)
        for a in head.records.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for _topic, _t, (_msg, m) in scan_stream(src, result, checks, raw=True):
            cid = channel_ids.get(m.channel_id)
            if cid is None:
                ch = result.records.channels[m.channel_id]
                sc = result.records.schemas.get(ch.schema_id)
                if sc is not None and ch.schema_id not in schema_ids:
                    schema_ids[ch.schema_id] = w.register_schema(sc.name, sc.encoding, sc.data)
                cid = channel_ids[m.channel_id] = w.register_channel(ch.topic, ch.message_encoding,
                                                                     schema_ids.get(ch.schema_id, 0),
                                                                     dict(ch.metadata))
            w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
            n += 1
        w.finish()
    return Recovered(messages=n, attachments=len(head.attachments), metadata=len(head.metadata),
                     damage=result.damage, bad_messages=result.bad_messages)
