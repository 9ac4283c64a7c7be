"""The session file (DESIGN.md, Session file): what ``ocusim run`` adds to a run's recording, and reading one back.

A session is an LED stream with the session's channels (``/controls``, ``/events`` from :mod:`ocusim.recording`)
plus:

- ``/scores`` (:data:`SCORES_SCHEMA`): ``{"t", "exercise", "score", "categories", "penalties"}`` at an exercise's end.
- ``/session/checksum`` (:data:`CHECKSUM_SCHEMA`): ``{"t", "bytes": N, "sha256": hex}``, the SHA-256 of the file's
  first N bytes, written after each flush (at least once a wall-clock second) and once more as the run closes. Each
  covers everything written before it; reading back, every checkpoint is recomputed, so a record changed after the
  fact (a byte of a message, an attachment, the metadata) is found, and every record before the first checkpoint
  that fails is kept as good. It is a checksum, not a signature: someone who knows the scheme can recompute it.
- ``/session/tissue`` (:data:`TISSUE_SCHEMA`): ``{"t", "tick", "tissues": {name: hex}}``, a SHA-256 of each tissue's
  state (the membrane's node positions, detachment and intact triangles, bit for bit), every simulated second and at
  the run's end: what ``ocusim session replay --check`` recomputes.
- ``/session/latency`` (:data:`LATENCY_SCHEMA`): ``{"t", "view_frame", "input_to_frame_ms": [...]}``, one message a
  view frame: for each input (an exposure, a device's move) that the frame is the first to show, the wall time from
  its arrival to the frame's hand-over to the display, ms.

The ``ocusim`` metadata record carries ``session_format`` (:data:`SESSION_FORMAT`); a file of a newer format is
refused by name. :func:`read_session` reads one back tolerantly (``tracking.stream.scan_stream``): a truncated file
keeps every record up to its last flush, a damaged chunk is skipped and named, a tampered one is named with the
first checkpoint that fails and the time up to which the file is proven.
"""

from __future__ import annotations

import hashlib
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mechanical.rig import Rig
from ocusim.errors import RunError
from ocusim.recording import (
    CONFIG_ATTACHMENT,
    CONTROLS_SCHEMA,
    CONTROLS_TOPIC,
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    MANEUVER_ATTACHMENT,
    SESSION_CHECKS,
)
from tracking.messages import Malformed, check_object
from tracking.stream import StreamWriter

__all__ = ["CHECKSUM_TOPIC", "FORMAT_KEY", "LATENCY_TOPIC", "LIVE_ONLY_EVENTS", "SCORES_TOPIC", "SESSION_FORMAT",
           "HeldSession", "SessionError", "SessionFile", "TISSUE_TOPIC", "Checksummer", "check_format",
           "open_session", "read_session", "session_channels", "sweep_starting", "tissue_digest", "write_score"]

SESSION_FORMAT = 1
FORMAT_KEY = "session_format"
SCORES_TOPIC, CHECKSUM_TOPIC = "/scores", "/session/checksum"
TISSUE_TOPIC, LATENCY_TOPIC = "/session/tissue", "/session/latency"

# Events that only a live run makes (its inputs, its pacing): a replay takes them from the file instead of
# recomputing them, and --check does not compare them.
LIVE_ONLY_EVENTS = frozenset({"run_start", "run_end", "input_lost", "input_recovered", "link_errors", "device_hello",
                              "view_degraded", "tissue_rate", "behind_real_time"})

_T = {"type": "number", "description": "simulated time, s"}
_HEX = {"type": "string", "pattern": "^[0-9a-f]{64}$"}

SCORES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.Score",
    "description": "An exercise's score at its end: the total 0..100, per category, and the penalties.",
    "type": "object",
    "properties": {"t": _T, "exercise": {"type": "string"}, "score": {"type": "number"},
                   "categories": {"type": "object"}, "penalties": {"type": "array"}},
    "required": ["exercise", "score", "categories", "penalties"],
}
CHECKSUM_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.SessionChecksum",
    "description": "SHA-256 of the file's first `bytes` bytes (everything written before this message).",
    "type": "object", "properties": {"t": _T, "bytes": {"type": "integer", "minimum": 0}, "sha256": _HEX},
    "required": ["t", "bytes", "sha256"], "additionalProperties": False,
}
TISSUE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.TissueChecksum",
    "description": "SHA-256 of each tissue's state at base tick `tick` (ocusim.sessionfile.tissue_digest).",
    "type": "object",
    "properties": {"t": _T, "tick": {"type": "integer", "minimum": 0},
                   "tissues": {"type": "object", "additionalProperties": _HEX}},
    "required": ["t", "tick", "tissues"], "additionalProperties": False,
}
LATENCY_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.InputToFrame",
    "description": "For each input a view frame is the first to show: ms from its arrival to the frame's hand-over "
                   "to the display (wall clock).",
    "type": "object",
    "properties": {"t": _T, "view_frame": {"type": "integer", "minimum": 0},
                   "input_to_frame_ms": {"type": "array", "items": {"type": "number", "minimum": 0}}},
    "required": ["t", "view_frame", "input_to_frame_ms"], "additionalProperties": False,
}


class SessionError(RunError):
    """A session file that cannot be used as one: not a session, a newer format, tampered with, damaged (named)."""


def session_channels() -> list[tuple[str, str, dict]]:
    """The session's own channels beyond ``/controls`` and ``/events``: (topic, schema title, schema)."""
    return [(SCORES_TOPIC, "ocusim.Score", SCORES_SCHEMA), (CHECKSUM_TOPIC, "ocusim.SessionChecksum", CHECKSUM_SCHEMA),
            (TISSUE_TOPIC, "ocusim.TissueChecksum", TISSUE_SCHEMA),
            (LATENCY_TOPIC, "ocusim.InputToFrame", LATENCY_SCHEMA)]


def open_session(path: Path, rig: Rig, stamp: dict[str, str], config_toml: str, exercise_toml: str | None = None,
                 attachments: dict[str, tuple[str, bytes]] | None = None) -> StreamWriter:
    """A live run's session file, opened for writing: the recording of ``ocusim.recording.open_recording`` with the
    session format in its ``ocusim`` metadata, ``config.toml`` and the exercise (or maneuver, as ``maneuver.toml``)
    attached with any more attachments (name -> (media type, bytes)), and every session channel registered."""
    files = {CONFIG_ATTACHMENT: ("application/toml", config_toml.encode())}
    if exercise_toml is not None:
        files[MANEUVER_ATTACHMENT] = ("application/toml", exercise_toml.encode())
    files |= attachments or {}
    stamp = dict(stamp) | {FORMAT_KEY: str(SESSION_FORMAT)}
    writer = StreamWriter(path, rig.to_toml(), rig.camera_model_texts(), stamp, files)
    writer.channel(CONTROLS_TOPIC, "ocusim.Controls", CONTROLS_SCHEMA)
    writer.channel(EVENTS_TOPIC, "ocusim.Event", EVENTS_SCHEMA)
    for topic, title, schema in session_channels():
        writer.channel(topic, title, schema)
    return writer


def _starting_name(target: Path, pid: int) -> Path:
    return target.with_name(f".{target.name}.{socket.gethostname()}.{pid}.starting")


def sweep_starting(folder: Path) -> list[Path]:
    """Delete the hidden files (``.NAME.HOST.PID.starting``) that runs of this host left in ``folder`` when they
    were killed while starting (SIGKILL, a crash: no :meth:`HeldSession.discard` ran), those whose process is gone;
    a run that is still starting, or one of another host sharing the folder, keeps its file. Such a file holds no
    session: the run's clock never started. Returns the files deleted; one that cannot be read or deleted is left."""
    suffix = f".{socket.gethostname()}"
    gone = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return gone
    for entry in entries:
        name = entry.name
        if not (name.startswith(".") and name.endswith(".starting")):
            continue
        rest, _, pid = name[1:-len(".starting")].rpartition(".")
        if not (pid.isdigit() and rest.endswith(suffix)) or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        try:
            os.unlink(entry.path)
        except OSError:
            continue
        gone.append(Path(entry.path))
    return gone


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class HeldSession:
    """A live run's session file while the run starts: written (:func:`open_session`) under a hidden name beside
    its own, ``.NAME.HOST.PID.starting``, until :meth:`publish` renames it to ``path`` as the run's clock starts
    (replacing a file there: ``--force``). A run that fails before (no display for its window, a link that does not
    open, a tracking worker that does not start) deletes it with :meth:`discard`: it leaves no session file, and the
    file it was to overwrite stays as it was. Once published, the writer goes on writing the same file, and a run that
    crashes or is killed keeps it. A run killed while starting cannot delete its hidden file: the next run in the
    folder does (:func:`sweep_starting`, ``swept``).

    ``path`` through a symbolic link is published where the link points; a ``path`` that is no regular file (a
    device, a pipe) is written directly, as there is no file to hold back.

    Attributes:
        path: the session file's name. writer: the open writer. published: the file has its name.
        swept: hidden files of runs killed while starting, deleted from the folder before this one was created.

    Raises:
        OSError: the file cannot be created (named by ``path``).
    """

    def __init__(self, path: Path, rig: Rig, stamp: dict[str, str], config_toml: str,
                 exercise_toml: str | None = None, attachments: dict[str, tuple[str, bytes]] | None = None):
        self.path = Path(path)
        target = Path(os.path.realpath(self.path))
        special = target.exists() and not target.is_file()
        self._target = target
        self._held = self.path if special else _starting_name(target, os.getpid())
        self.published = special
        self.swept = [] if special else sweep_starting(target.parent)
        try:
            self.writer = open_session(self._held, rig, stamp, config_toml, exercise_toml, attachments)
        except OSError as e:
            self._remove()
            raise OSError(e.errno, e.strerror, str(self.path)) from e
        except BaseException:
            self._remove()
            raise

    def publish(self) -> None:
        """Give the file its name (the run's clock starts); idempotent."""
        if not self.published:
            os.replace(self._held, self._target)
            self.writer.path = self.path
            self.published = True

    def discard(self) -> None:
        """Close and delete a file that was never published (a run that failed to start); a published one is
        kept as it is."""
        if self.published:
            return
        try:
            self.writer.close()
        finally:
            self._remove()

    def _remove(self) -> None:
        if not self.published:
            self._held.unlink(missing_ok=True)


def write_score(writer: StreamWriter, t: float, exercise: str, score: float, categories: dict | None = None,
                penalties: list | None = None) -> dict:
    """Write an exercise's score on ``/scores`` at its end (simulated ``t``, s): ``score`` 0..100, ``categories``
    name -> points, ``penalties`` a list of plain JSON objects. Returns the message.

    Raises:
        SessionError: a score outside 0..100 or not finite, an empty exercise name.
    """
    if not exercise:
        raise SessionError("a score needs its exercise's name")
    if not (isinstance(score, int | float) and np.isfinite(score) and 0.0 <= float(score) <= 100.0):
        raise SessionError(f"score {score!r} of {exercise!r}: must be a number in 0..100")
    msg = {"t": float(t), "exercise": exercise, "score": float(score), "categories": dict(categories or {}),
           "penalties": list(penalties or [])}
    writer.message(SCORES_TOPIC, float(t), msg)
    return msg


def _check_t(msg: dict) -> None:
    t = msg.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool) or not np.isfinite(t):
        raise Malformed("no finite time t")


def _check_checksum(msg: Any) -> dict:
    msg = check_object(msg)
    _check_t(msg)
    n, h = msg.get("bytes"), msg.get("sha256")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise Malformed(f"bytes = {n!r}: not a byte count")
    if not isinstance(h, str) or len(h) != 64 or any(c not in "0123456789abcdef" for c in h):
        raise Malformed("sha256 is not 64 hex digits")
    return msg


def _check_tissue(msg: Any) -> dict:
    msg = check_object(msg)
    _check_t(msg)
    if not isinstance(msg.get("tick"), int) or not isinstance(msg.get("tissues"), dict):
        raise Malformed("no tick or tissues")
    return msg


def _check_latency(msg: Any) -> dict:
    msg = check_object(msg)
    _check_t(msg)
    ms = msg.get("input_to_frame_ms")
    if not isinstance(ms, list) or not all(isinstance(x, int | float) and x >= 0 for x in ms):
        raise Malformed("input_to_frame_ms is not a list of durations")
    return msg


def _check_scores(msg: Any) -> dict:
    msg = check_object(msg)
    if not isinstance(msg.get("exercise"), str) or not isinstance(msg.get("score"), int | float):
        raise Malformed("no exercise or score")
    return msg


SESSION_FILE_CHECKS = {CHECKSUM_TOPIC: _check_checksum, TISSUE_TOPIC: _check_tissue,
                       LATENCY_TOPIC: _check_latency, SCORES_TOPIC: _check_scores}


def tissue_digest(view: Any) -> str:
    """The SHA-256 (hex) of a tissue's view: every array field's dtype, shape and bytes, in field order (a
    ``biomech.MembraneView``: node positions, intact triangles, detachment; its topology counter)."""
    import dataclasses

    h = hashlib.sha256()
    for f in dataclasses.fields(view):
        name, value = f.name, getattr(view, f.name)
        h.update(name.encode())
        if isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()


class Checksummer:
    """The running SHA-256 of a file being written: :meth:`advance` hashes what was written since the last call (the
    writer must have flushed) and returns ``(bytes, hex)`` for a ``/session/checksum`` message."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._h = hashlib.sha256()
        self._n = 0
        self._fd: int | None = os.open(self.path, os.O_RDONLY)

    def advance(self) -> tuple[int, str]:
        """Hash the bytes that reached the file since the last call; the prefix length and its digest."""
        size = os.fstat(self._fd).st_size
        while self._n < size:
            chunk = os.pread(self._fd, min(1 << 20, size - self._n), self._n)
            if not chunk:
                break
            self._h.update(chunk)
            self._n += len(chunk)
        return self._n, self._h.hexdigest()

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def check_format(path: Path, metadata: dict) -> int:
    """The session format a file declares (its ``ocusim`` metadata); refuses a file that is none or newer.

    Raises:
        SessionError: no ``session_format`` (an LED stream or a demo's recording, not a session), or a newer one.
    """
    stamp = metadata.get("ocusim", {})
    raw = stamp.get(FORMAT_KEY)
    if raw is None:
        raise SessionError(f"{path}: not an ocusim session (its ocusim metadata has no {FORMAT_KEY}): "
                           "`ocusim run` writes sessions; `ocusim stream info` reads any LED stream")
    try:
        version = int(raw)
    except ValueError:
        raise SessionError(f"{path}: {FORMAT_KEY} = {raw!r} is not a version number") from None
    if version > SESSION_FORMAT:
        raise SessionError(f"{path}: session format {version} is newer than this ocusim reads (format "
                           f"{SESSION_FORMAT} and older): update ocusim to read it")
    if version < 1:
        raise SessionError(f"{path}: {FORMAT_KEY} = {version}: no such format (1 .. {SESSION_FORMAT})")
    return version


@dataclass
class SessionFile:
    """A session read back.

    Attributes:
        path: the file. format: its session format. stamp: its ``ocusim`` metadata (the command that made it).
        attachments: name -> bytes (``rig.toml``, camera models, ``config.toml``, the exercise).
        messages: ``(topic, t, message)`` of every good record, in file order (the proven ones, then, in a file cut
            off after its last checkpoint, those after it that are intact).
        checkpoints: ``/session/checksum`` messages that verified. proven_bytes: the file's first bytes they prove.
        tampered: the first checkpoint that failed, in one line (None: none failed); records after the last good
            checkpoint are then left out of ``messages``.
        damage: the scan's damage (``tracking.mcapscan.Damage``) and ``bad_messages`` its malformed messages.
        finished: the writer finished the file (its run closed); False for a run that was killed.
    """

    path: Path
    format: int
    stamp: dict
    attachments: dict[str, bytes]
    messages: list[tuple[str, float, dict]]
    checkpoints: int = 0
    proven_bytes: int = 0
    proven_t: float | None = None
    tampered: str | None = None
    damage: list = field(default_factory=list)
    bad_messages: list = field(default_factory=list)
    finished: bool = False
    unproven: int = 0

    def topic(self, name: str) -> list[dict]:
        """The messages of one channel, in order."""
        return [m for topic, _, m in self.messages if topic == name]

    @property
    def problem(self) -> str | None:
        """What is wrong with the file, in one line (None for an intact, finished, proven file)."""
        if self.tampered:
            return self.tampered
        if self.damage:
            return f"{self.path}: damaged: {self.damage[0].describe()}" + (
                f" and {len(self.damage) - 1} more damaged ranges" if len(self.damage) > 1 else "")
        if self.bad_messages:
            b = self.bad_messages[0]
            return f"{self.path}: {len(self.bad_messages)} malformed message(s), the first on {b.topic} at " \
                   f"t = {b.t:.3f} s ({b.reason})"
        if not self.finished:
            return f"{self.path}: cut off (the run did not close it): read up to its last flush"
        return None


def read_session(path: str | Path) -> SessionFile:
    """Read a session file back, checking its format and every checksum (see the module docstring).

    Raises:
        SessionError: not a session, or of a newer format.
        tracking.StreamError: not MCAP at all, no such file.
    """
    from tracking.stream import ScanResult, scan_stream

    path = Path(path)
    result = ScanResult()
    checks = dict(SESSION_CHECKS) | SESSION_FILE_CHECKS
    raw: list[tuple[str, float, dict, int]] = []
    for topic, t, (msg, m) in scan_stream(path, result, checks, raw=True):
        raw.append((topic, t, msg, m.chunk_offset))
    if not result.complete and "ocusim" not in result.metadata:
        # the writer names a session in its first records: a file cut before them cannot say what it was
        raise SessionError(f"{path}: cut off ({path.stat().st_size:,} bytes, no footer) before the metadata that "
                           "names an ocusim session: nothing in it can be read")
    version = check_format(path, result.metadata)
    out = SessionFile(path=path, format=version, stamp=dict(result.metadata.get("ocusim", {})),
                      attachments=dict(result.attachments), messages=[], damage=list(result.damage),
                      bad_messages=list(result.bad_messages), finished=result.complete)
    good_until = _verify(path, [(t, msg) for topic, t, msg, _ in raw if topic == CHECKSUM_TOPIC], out)
    after = [(topic, t) for topic, t, _, offset in raw if offset >= out.proven_bytes and topic != CHECKSUM_TOPIC]
    if out.tampered is None and out.finished and after:
        # A finished file's last checkpoint covers every record but itself: records after it were added later.
        topic, t = after[0]
        out.tampered = (f"{path}: tampered with: {len(after)} record(s) after its last checksum (the first on "
                        f"{topic} at t = {t:.3f} s); records are proven up to byte {out.proven_bytes}")
        good_until = out.proven_bytes
    for topic, t, msg, offset in raw:
        if offset >= out.proven_bytes and topic != CHECKSUM_TOPIC:
            out.unproven += 1
        if out.tampered is not None and offset >= good_until:
            continue
        out.messages.append((topic, t, msg))
    return out


def _verify(path: Path, checkpoints: list[tuple[float, dict]], out: SessionFile) -> int:
    """Recompute each checkpoint's prefix hash in one pass; the bytes proven (records before them are good)."""
    size = path.stat().st_size
    h = hashlib.sha256()
    done = 0
    with open(path, "rb") as f:
        for t, msg in sorted(checkpoints, key=lambda c: c[1]["bytes"]):
            n = int(msg["bytes"])
            if n > size:
                out.tampered = f"{path}: the checksum at t = {t:.3f} s covers {n} bytes, the file has {size}: " \
                               f"tampered with or spliced; records are proven up to byte {done}"
                return done
            while done < n:
                chunk = f.read(min(1 << 20, n - done))
                h.update(chunk)
                done += len(chunk)
            if h.hexdigest() != msg["sha256"]:
                proven = out.proven_t
                out.tampered = (f"{path}: tampered with: the checksum at t = {t:.3f} s does not match the file's "
                                f"first {n} bytes; records are proven up to byte {out.proven_bytes}"
                                + ("" if proven is None else f" (t = {proven:.3f} s)"))
                return out.proven_bytes
            out.checkpoints += 1
            out.proven_bytes, out.proven_t = n, t
    return size
