"""A session file (DESIGN.md, Session file) read back for scoring: its ``/events``, the instruments' poses the
exercise stage wrote on ``/exercise/poses``, the exercise it ran (``/exercise/definition``), its ``/scores``, and its
SHA-256.

``/exercise/definition`` (written once by ``training.exercise_run.ExerciseStage`` before the run, t = 0): ``{"t",
"name", "source", "sha256", "text"}``, the exercise file as the run used it (shipped, or an expert's version from the
records: ``source`` says which) and its SHA-256 (``training.curriculum.exercise_sha256``).

``/exercise/poses`` (written by ``training.exercise_run.ExerciseStage`` at the camera rate):
``{"t": s, "frame": int, "tool": [x, y, z] | null, "light": [x, y, z] | null}``, the tips in the EYE frame, mm, from
the tracked instruments (null: not tracked at that exposure).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from training.errors import TrainingError
from training.metrics import PoseTrack, SessionData

__all__ = ["DEFINITION_SCHEMA", "DEFINITION_TOPIC", "POSES_SCHEMA", "POSES_TOPIC", "SCORES_SCHEMA", "SCORES_TOPIC",
           "SessionFile", "check_event_data", "check_poses", "exercise_run_in", "file_sha256", "read_session"]

POSES_TOPIC, SCORES_TOPIC, DEFINITION_TOPIC = "/exercise/poses", "/scores", "/exercise/definition"
DEFINITION_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.ExerciseDefinition",
    "description": "The exercise file the run used (shipped or from the records) and its SHA-256.",
    "type": "object",
    "properties": {"t": {"type": "number"}, "name": {"type": "string"}, "source": {"type": "string"},
                   "sha256": {"type": "string"}, "text": {"type": "string"}},
    "required": ["t", "name", "source", "sha256", "text"], "additionalProperties": False,
}
_TIP = {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
POSES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.ExercisePoses",
    "description": "The instruments' tips at an exposure, eye frame, mm (null: not tracked).",
    "type": "object", "properties": {"t": {"type": "number"}, "frame": {"type": "integer"}, "tool": _TIP,
                                     "light": _TIP},
    "required": ["t", "frame", "tool", "light"], "additionalProperties": False,
}
SCORES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.Score",
    "description": "An exercise's score at its end: 0-100, the categories' points and the penalties.",
    "type": "object",
    "properties": {"t": {"type": "number"}, "exercise": {"type": "string"},
                   "score": {"type": "number", "minimum": 0, "maximum": 100},
                   "categories": {"type": "object"}, "penalties": {"type": "array"}, "metrics": {"type": "object"},
                   "passed": {"type": "boolean"}},
    "required": ["exercise", "score", "categories", "penalties"],
}


def check_poses(msg):
    """An ``/exercise/poses`` message as read back (raises ``tracking.messages.Malformed`` saying what is wrong)."""
    from tracking.messages import Malformed, check_object

    msg = check_object(msg)
    t = msg.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
        raise Malformed(f"t = {t!r} is not a finite number")
    for k in ("tool", "light"):
        v = msg.get(k)
        if v is not None and (not isinstance(v, list) or len(v) != 3
                              or not all(isinstance(x, int | float) and math.isfinite(x) for x in v)):
            raise Malformed(f"{k} = {v!r}: expected [x, y, z] or null")
    return msg


_TYPES = {"number": (int, float), "integer": (int,), "string": (str,), "array": (list,), "object": (dict,),
          "boolean": (bool,), "null": (type(None),)}


def _why_not(schema: dict, value, where: str = "data") -> str | None:
    """Why ``value`` does not fit ``schema`` (the JSON-schema subset of ``ocusim.events.EVENT_SCHEMAS``: type, enum,
    required, properties, additionalProperties, items, minItems, maxItems, minimum), or None."""
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        ok = any(isinstance(value, _TYPES[k]) and not (isinstance(value, bool) and k != "boolean") for k in kinds)
        if not ok:
            return f"{where} = {value!r}: expected {' or '.join(kinds)}"
        if isinstance(value, float) and not math.isfinite(value):
            return f"{where} = {value!r}: not finite"
    if "enum" in schema and value not in schema["enum"]:
        return f"{where} = {value!r}: not one of {schema['enum']}"
    if "minimum" in schema and isinstance(value, int | float) and value < schema["minimum"]:
        return f"{where} = {value!r}: below {schema['minimum']}"
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in value:
                return f"{where}.{key}: missing"
        for key, v in value.items():
            if key not in props:
                if schema.get("additionalProperties", True) is False:
                    return f"{where}.{key}: unknown"
                continue
            why = _why_not(props[key], v, f"{where}.{key}")
            if why:
                return why
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", len(value)):
            return f"{where}: {len(value)} items"
        for i, v in enumerate(value):
            why = _why_not(schema.get("items", {}), v, f"{where}[{i}]")
            if why:
                return why
    return None


def check_event_data(msg):
    """An ``/events`` message as read back, its ``data`` checked against its kind's schema (raises
    ``tracking.messages.Malformed`` saying what is wrong): a metric never meets a field it does not expect."""
    from ocusim.events import EVENT_SCHEMAS
    from ocusim.recording import check_event
    from tracking.messages import Malformed

    msg = check_event(msg)
    why = _why_not(EVENT_SCHEMAS[msg["kind"]], msg["data"])
    if why:
        raise Malformed(f"{msg['kind']}: {why}")
    return msg


def _check_definition(msg):
    """An ``/exercise/definition`` message as read back (raises ``tracking.messages.Malformed``)."""
    from tracking.messages import Malformed, check_object

    msg = check_object(msg)
    why = _why_not(DEFINITION_SCHEMA, msg, "definition")
    if why:
        raise Malformed(why)
    return msg


def exercise_run_in(path: Path | str) -> str | None:
    """The topic that shows ``path`` to be the session of an exercise run (:data:`DEFINITION_TOPIC` or
    :data:`POSES_TOPIC`, which the exercise's stage declares before its run, or a score written on
    :data:`SCORES_TOPIC`), or None: not such a
    session, not an MCAP file, or no file. Read record by record up to the first damage, so that a file a crash cut
    off is still recognised: the training records point at such files, and a run's ``--force`` must not overwrite
    one (``ocusim run``)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    if record.topic in (DEFINITION_TOPIC, POSES_TOPIC):
                        return record.topic
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and topics.get(record.channel_id) == SCORES_TOPIC:
                    return SCORES_TOPIC
    except Exception:  # noqa: BLE001 - what could be read named no exercise; its damage is not this check's to report
        return None
    return None


def file_sha256(path: Path | str) -> str:
    """The SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class SessionFile:
    """A session file as read: ``data`` for the metrics, the ``/scores`` messages written at its end, the exercise
    named by its ``exercise_start``, its ``sha256``, the messages skipped as malformed, repeated or out of order
    (``skipped``: topic -> count), and the exercise file the run used (``definition``: the ``/exercise/definition``
    message, None in a session written before it was)."""

    path: Path
    data: SessionData
    scores: list[dict] = field(default_factory=list)
    exercise: str | None = None
    sha256: str = ""
    skipped: dict = field(default_factory=dict)
    definition: dict | None = None


def read_session(path: Path | str) -> SessionFile:
    """Read a session file's events, poses and scores (a damaged file gives what its intact chunks hold).

    Raises:
        TrainingError: not a readable MCAP file (named).
    """
    from ocusim.events import Event
    from ocusim.recording import SESSION_CHECKS
    from tracking.stream import ScanResult, StreamError, scan_stream

    path = Path(path)
    result = ScanResult()
    events, scores, ts, tools, lights, definitions = [], [], [], [], [], []
    nan3 = [math.nan] * 3
    checks = {**SESSION_CHECKS, "/events": check_event_data, POSES_TOPIC: check_poses,
              DEFINITION_TOPIC: _check_definition}
    try:
        for topic, _t, msg in scan_stream(path, result, checks):
            if topic == "/events":
                events.append(Event(float(msg["t"]), msg["kind"], msg["data"]))
            elif topic == POSES_TOPIC:
                ts.append(float(msg["t"]))
                tools.append(msg["tool"] or nan3)
                lights.append(msg["light"] or nan3)
            elif topic == SCORES_TOPIC:
                scores.append(msg)
            elif topic == DEFINITION_TOPIC:
                definitions.append(msg)
    except StreamError as e:
        raise TrainingError(str(e)) from e
    start = [e for e in events if e.kind == "exercise_start"]
    poses = PoseTrack(np.array(ts), np.array(tools).reshape(-1, 3), np.array(lights).reshape(-1, 3))
    return SessionFile(path, SessionData(events, poses), scores, start[0].data["exercise"] if start else None,
                       file_sha256(path), _count(b.topic for b in result.bad_messages),
                       definitions[0] if definitions else None)


def _count(topics) -> dict:
    out: dict = {}
    for t in topics:
        out[t] = out.get(t, 0) + 1
    return out
