"""Events: a typed, timestamped record that stages append to (DESIGN.md, Session file: ``/events``).

A grasp, a tear, a retinal contact, a tracking loss exist as events, not only as counters: they are what the
recorder writes on ``/events``, what scoring will read, and what a session replay compares. Every kind has a JSON
schema for its ``data`` (:data:`EVENT_SCHEMAS`); :meth:`EventLog.add` refuses a kind without one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["EVENT_SCHEMAS", "Event", "EventLog"]

_TROCAR = {"type": "string", "description": "the trocar (light, tool)"}
_NUM = {"type": "number"}


def _obj(props: dict, required: list[str] | None = None) -> dict:
    return {"type": "object", "properties": props, "required": list(props) if required is None else required,
            "additionalProperties": False}


EVENT_SCHEMAS: dict[str, dict] = {
    "grasp": _obj({"trocar": _TROCAR, "nodes": {"type": "integer", "minimum": 1,
                                                 "description": "membrane nodes the forceps hold"}}),
    "release": _obj({"trocar": _TROCAR, "held_s": {**_NUM, "description": "how long the grasp lasted, s"}}),
    "tear": _obj({"springs": {"type": "integer", "minimum": 1, "description": "springs torn in this tick"},
                  "length_mm": {**_NUM, "description": "their rest length together, mm"},
                  "total_springs": {"type": "integer", "description": "springs torn since the start"}}),
    "retina_contact_start": _obj({"trocar": _TROCAR, "force_n": {**_NUM, "description": "tip force, N"}}),
    "retina_contact_end": _obj({"trocar": _TROCAR, "peak_force_n": {**_NUM, "description": "largest tip force, N"},
                                "duration_s": {**_NUM, "description": "how long the contact lasted, s"}}),
    "cut": _obj({"elements": {"type": "integer", "minimum": 1, "description": "gel elements the cut removed"},
                 "volume_mm3": {**_NUM, "description": "their volume, mm³"},
                 "total_volume_mm3": {**_NUM, "description": "gel removed since the start, mm³"}}),
    "cut_attached_gel": _obj({"region": {"type": "string", "description": "base, disc, macula or posterior"},
                              "elements": {"type": "integer", "minimum": 1,
                                           "description": "elements held to the retina the cut removed"}}),
    "traction": _obj({"region": {"type": "string", "description": "where the taut gel pulls on the retina"},
                      "force_mn": {**_NUM, "description": "the largest pull on one attachment element, mN"}}),
    "retinal_break": _obj({"region": {"type": "string"},
                           "position_mm": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3,
                                           "description": "the break's centre on the retina, eye frame, mm"},
                           "size_mm": {**_NUM, "description": "its diameter, mm"},
                           "traction_mn": {**_NUM, "description": "the pull that tore it, mN"}}),
    "tracking_lost": _obj({"what": {"type": "string", "description": "the LED or trocar that is no longer tracked"}}),
    "tracking_recovered": _obj({"what": {"type": "string"}, "lost_s": {**_NUM, "description": "how long, s"}}),
    "input_lost": _obj({"source": {"type": "string"}, "reason": {"type": "string"}}),
    "input_recovered": _obj({"source": {"type": "string"}, "lost_s": _NUM}),
    "run_start": _obj({"mode": {"type": "string"}, "source": {"type": "string"}}),
    "run_end": _obj({"stopped_by": {"type": ["string", "null"], "description": "null: ran to its end"},
                     "simulated_s": _NUM}),
}


@dataclass(frozen=True)
class Event:
    """One event: simulated time ``t`` (s), ``kind`` (a key of :data:`EVENT_SCHEMAS`), ``data`` (plain JSON)."""

    t: float
    kind: str
    data: dict[str, Any]

    def to_json(self) -> dict:
        """The ``/events`` message: ``{"t", "kind", "data"}``."""
        return {"t": self.t, "kind": self.kind, "data": self.data}


@dataclass
class EventLog:
    """The run's events in the order stages added them (simulated time never goes back)."""

    events: list[Event] = field(default_factory=list)

    def add(self, t: float, kind: str, **data: Any) -> Event:
        """Append an event of ``kind`` at ``t`` (s).

        Raises:
            KeyError: ``kind`` has no schema (a programming error, not a user's).
        """
        if kind not in EVENT_SCHEMAS:
            raise KeyError(f"event kind {kind!r} has no schema (known: {', '.join(EVENT_SCHEMAS)})")
        event = Event(float(t), kind, data)
        self.events.append(event)
        return event

    def since(self, index: int) -> list[Event]:
        """The events from position ``index`` on (a consumer keeps its own position)."""
        return self.events[index:]

    def count(self, kind: str) -> int:
        """How many events of ``kind``."""
        return sum(e.kind == kind for e in self.events)

    def __len__(self) -> int:
        return len(self.events)
