"""A run's recording: the LED stream plus the session's channels (DESIGN.md, Session file).

:func:`open_recording` opens the MCAP file with the rig and camera models, the run's ``config.toml`` and its
maneuver attached, and the ``/controls`` and ``/events`` channels registered with their JSON schemas
(:data:`CONTROLS_SCHEMA`, :data:`EVENTS_SCHEMA`). The recorder stage writes into it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from mechanical.rig import Rig
from ocusim.errors import ConfigError
from ocusim.events import EVENT_SCHEMAS
from ocusim.state import ControlValues, check_control
from tracking.messages import Malformed, check_object
from tracking.stream import StreamWriter

__all__ = ["CONFIG_ATTACHMENT", "CONTROLS_SCHEMA", "CONTROLS_TOPIC", "EVENTS_SCHEMA", "EVENTS_TOPIC",
           "MANEUVER_ATTACHMENT", "SESSION_CHECKS", "check_controls", "check_event", "open_recording"]

CONTROLS_TOPIC, EVENTS_TOPIC = "/controls", "/events"
CONFIG_ATTACHMENT, MANEUVER_ATTACHMENT = "config.toml", "maneuver.toml"


def _control_schema(f: dataclasses.Field) -> dict:
    rng = f.metadata.get("range")
    kind = {bool: "boolean", str: "string"}.get(type(f.default), "number")
    out: dict = {"type": kind}
    if rng is not None and rng.lo is not None:
        out["minimum"] = rng.lo
    if rng is not None and rng.hi is not None:
        out["maximum"] = rng.hi
    return out


CONTROLS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ocusim.Controls",
    "description": "Controls that changed at t (s), and who set them: jaw 0..1, vacuum_mmhg mmHg, cut_rate_cpm cuts "
                   "a minute, light 0..1, laser_power_mw mW, laser_duration_ms ms, laser_spot_um um, slit_*_mm mm, "
                   "slit_angle_rad rad (ocusim.state.ControlValues). The first message holds every control.",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "source": {"type": "string"},
        "values": {"type": "object", "properties": {f.name: _control_schema(f)
                                                    for f in dataclasses.fields(ControlValues)},
                   "additionalProperties": False, "minProperties": 1},
    },
    "required": ["t", "source", "values"],
    "additionalProperties": False,
}

EVENTS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ocusim.Event",
    "description": "One event at t (s) of a kind, with the kind's data (ocusim.events.EVENT_SCHEMAS).",
    "type": "object",
    "properties": {"t": {"type": "number"}, "kind": {"enum": sorted(EVENT_SCHEMAS)}, "data": {"type": "object"}},
    "required": ["t", "kind", "data"],
    "additionalProperties": False,
    "oneOf": [{"properties": {"kind": {"const": kind}, "data": schema}} for kind, schema in EVENT_SCHEMAS.items()],
}


def _time(msg: dict) -> None:
    t = msg.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
        raise Malformed("no time t" if t is None else f"t = {t!r} is not a finite number")


def check_controls(msg: Any) -> dict:
    """A ``/controls`` message as read back: ``t``, ``source``, ``values`` of known controls within their ranges
    (the same ranges as ``[controls]``); raises :class:`tracking.messages.Malformed` saying what is wrong."""
    msg = check_object(msg)
    _time(msg)
    if not isinstance(msg.get("source", ""), str):
        raise Malformed("source is not text")
    values = msg.get("values")
    if not isinstance(values, dict) or not values:
        raise Malformed("no values")
    for name, value in values.items():
        try:
            check_control("/controls", name, value)
        except ConfigError as e:
            raise Malformed(str(e)) from None
    return msg


def check_event(msg: Any) -> dict:
    """An ``/events`` message as read back: ``t``, a known ``kind``, its ``data`` object."""
    msg = check_object(msg)
    _time(msg)
    if msg.get("kind") not in EVENT_SCHEMAS:
        raise Malformed(f"event kind {msg.get('kind')!r} is unknown")
    if not isinstance(msg.get("data"), dict):
        raise Malformed("event data is not an object")
    return msg


# The checks of a session's own channels, for the stream reader (tracking.stream.scan_stream's ``checks``).
SESSION_CHECKS = {CONTROLS_TOPIC: check_controls, EVENTS_TOPIC: check_event}


def open_recording(path: Path, rig: Rig, stamp: dict[str, str], config_toml: str | None = None,
                   maneuver_toml: str | None = None) -> StreamWriter:
    """The session's MCAP file at ``path``, opened for writing, with its attachments and channels."""
    attachments = {}
    if config_toml is not None:
        attachments[CONFIG_ATTACHMENT] = ("application/toml", config_toml.encode())
    if maneuver_toml is not None:
        attachments[MANEUVER_ATTACHMENT] = ("application/toml", maneuver_toml.encode())
    writer = StreamWriter(path, rig.to_toml(), rig.camera_model_texts(), stamp, attachments)
    writer.channel(CONTROLS_TOPIC, "ocusim.Controls", CONTROLS_SCHEMA)
    writer.channel(EVENTS_TOPIC, "ocusim.Event", EVENTS_SCHEMA)
    return writer
