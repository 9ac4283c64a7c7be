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
        rows = [[float(x) for x in row] for row in np.asarray(spots, dtype=float).reshape(-1, 4)]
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
class ScanResult:
    """What :func:`scan_stream` found: the attachments, metadata and channels, and where it broke (if it did)."""

    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, str] = field(default_factory=dict)
    broken_at: int | None = None
    error: str | None = None


def scan_stream(path: str | Path, result: ScanResult | None = None) -> Iterator[tuple[str, float, dict]]:
    """Yield ``(topic, t, message)`` for every readable message of an LED stream, in file order.

    Attachments, metadata and channels land in ``result`` as they are met. A truncated or corrupt file does not
    raise: the scan stops at the break and ``result.broken_at`` / ``result.error`` say where and why.

    Raises:
        StreamError: the file does not exist or is not MCAP at all.
    """
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    path = Path(path)
    result = result if result is not None else ScanResult()
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError as e:
        raise StreamError(f"{path}: no such file") from e
    with f:
        reader = StreamReader(f, skip_magic=False, record_size_limit=1 << 30)
        records = reader.records
        last_good = 0
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except (McapError, ValueError, EOFError, OSError, Exception) as e:  # noqa: B014 - any decoder failure
                if last_good == 0 and not result.channels:
                    raise StreamError(f"{path}: not an MCAP file ({type(e).__name__}: {e})") from e
                result.broken_at, result.error = last_good, f"{type(e).__name__}: {e}".rstrip(": ")
                break
            last_good = f.tell()
            if isinstance(rec, Channel):
                result.channels[rec.id] = rec.topic
            elif isinstance(rec, Attachment):
                result.attachments[rec.name] = rec.data
            elif isinstance(rec, Metadata):
                result.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                topic = result.channels.get(rec.channel_id)
                if topic is None:
                    result.broken_at, result.error = last_good, f"message on unknown channel {rec.channel_id}"
                    break
                try:
                    msg = json.loads(rec.data)
                except ValueError as e:
                    result.broken_at, result.error = last_good, f"{topic}: message is not JSON ({e})"
                    break
                yield topic, rec.log_time / 1e9, msg


def stream_info(path: str | Path) -> dict:
    """Summarise an LED stream: cameras, frames, duration, channels with counts, attachments, stamp, and damage.

    Reads the summary section when the file has one; otherwise (an interrupted recording) scans every record.
    """
    path = Path(path)
    result = ScanResult()
    counts: dict[str, int] = {}
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    for topic, t, _ in scan_stream(path, result):
        counts[topic] = counts.get(topic, 0) + 1
        first.setdefault(topic, t)
        last[topic] = t
    cameras = sorted({int(topic.split("/")[2]) for topic in result.channels.values() if topic.startswith("/cameras/")})
    spot_frames = [counts.get(f"/cameras/{i}/spots", 0) for i in cameras]
    # the exposures' span (a session's /controls and /events may reach past its last exposure)
    spans = [t for t in first if t.startswith("/cameras/")] or list(first)
    t0 = min((first[t] for t in spans), default=None)
    t1 = max((last[t] for t in spans), default=None)
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "cameras": cameras,
        "frames": max(spot_frames, default=0),
        "frames_per_camera": spot_frames,
        "duration_s": (t1 - t0) if t0 is not None else 0.0,
        "start_s": t0,
        "channels": {topic: {"messages": counts.get(topic, 0), "first_s": first.get(topic), "last_s": last.get(topic)}
                     for topic in sorted(set(result.channels.values()))},
        "attachments": {name: len(data) for name, data in result.attachments.items()},
        "metadata": result.metadata,
        "complete": result.broken_at is None,
        "broken_at_byte": result.broken_at,
        "error": result.error,
    }
