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
    # --- the serial hardware link (mechanical/link): losses summed at most once a second, the device's hello ---
    "link_errors": _obj({"source": {"type": "string", "description": "the link (its name in the run)"},
                         **{k: {"type": "integer", "minimum": 0, "description": d} for k, d in (
                             ("corrupt", "chunks dropped: COBS, length or CRC failed, cut off by a closing port"),
                             ("skipped", "sequence numbers skipped at gaps (frames lost, or late: out_of_order)"),
                             ("repeated", "frames received again"),
                             ("out_of_order", "frames received after a later one"),
                             ("stale", "frames too far behind to tell"),
                             ("malformed", "intact frames whose payload does not fit its type"),
                             ("resets", "device restarts (a new epoch)"),
                             ("unsupported", "frames of another protocol version"))}}),
    "device_hello": _obj({"name": {"type": "string"}, "n_cameras": {"type": "integer", "minimum": 0},
                          "camera_hz": _NUM, "sensor_hz": _NUM, "heartbeat_hz": _NUM,
                          "n_channels": {"type": "integer", "minimum": 0}}),
    # live practice (issue 15: ocusim run, its pacing and view): how a run that cannot keep real time degrades
    "view_degraded": _obj({"view_hz": {**_NUM, "description": "the view's rate from now on, Hz"},
                           "dropped": {"type": "integer", "description": "view frames dropped so far"},
                           "reason": {"type": "string"}}),
    "tissue_rate": _obj({"hz": {**_NUM, "description": "the tissue's step rate from now on, Hz"},
                         "tick": {"type": "integer", "description": "the first base tick at that rate"},
                         "reason": {"type": "string"}}),
    "behind_real_time": _obj({"behind_s": {**_NUM, "description": "how far simulated time fell behind the wall "
                                                                  "clock, s (the clock is set back by it)"},
                              "stage": {"type": "string", "description": "the stage that took the most time"}}),
}


# --- photocoagulation (issue 14: the slit-lamp laser, the endolaser, the laser exercise) ---
_LASER_VIEWS = ["central", "mirror_1", "mirror_2", "mirror_3", "endolaser", "none"]
LASER_GRADES = ["none", "barely_visible", "light", "moderate", "intense"]
LASER_ZONES = ["fovea", "disc", "vessel", "target", "other"]
LASER_REASONS = ["off_lens", "iris", "aiming_only", "missed_retina"]
_VEC3_OR_NULL = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}
_COUNT = {"type": "integer", "minimum": 0}
_NUM_OR_NULL = {"type": ["number", "null"]}
__all__ += ["LASER_GRADES", "LASER_REASONS", "LASER_ZONES"]
EVENT_SCHEMAS.update({
    "laser_shot": _obj({
        "shot": {"type": "integer", "minimum": 1, "description": "the shot's number since the run's start"},
        "pattern": {"type": ["integer", "null"], "description": "the pattern it belongs to (laser_pattern), or null"},
        "view": {"enum": _LASER_VIEWS, "description": "what the beam went through: the three-mirror lens's central "
                                                      "lens or a mirror, the endolaser probe, or none"},
        "position_mm": {**_VEC3_OR_NULL, "description": "where the beam met the retina, eye frame, mm; null when "
                                                        "nothing burned (see reason)"},
        "power_mw": {**_NUM, "description": "the laser's power setting, mW"},
        "duration_ms": {**_NUM, "description": "the exposure, ms"},
        "spot_um": {**_NUM, "description": "the spot-size setting (retinal spot in focus), um"},
        "focus_mm": {**_NUM, "description": "defocus of the beam's waist from the retina, mm (0: in focus)"},
        "beam_um": {**_NUM, "description": "the beam's diameter on the retina (grown by defocus), um"},
        "peak_rise_k": {**_NUM, "description": "the largest temperature rise in the RPE, K"},
        "grade": {"enum": LASER_GRADES, "description": "the burn's grade (none: fired but no visible burn)"},
        "diameter_um": {**_NUM, "description": "the visible burn's diameter, um (0 for none)"},
        "zone": {"enum": [*LASER_ZONES, None], "description": "the exercise's zone the beam fell in; null without "
                                                            "an exercise or when it did not reach the retina"},
        "reason": {"enum": [*LASER_REASONS, None], "description": "null, or why the beam burned nothing: off_lens "
                                                                  "(missed the contact lens), iris (stopped by it), "
                                                                  "aiming_only (laser on standby), missed_retina"},
    }),
    "laser_pattern": _obj({
        "pattern": {"type": "integer", "minimum": 1, "description": "the pattern's number since the run's start"},
        "rows": {"type": "integer", "minimum": 1}, "cols": {"type": "integer", "minimum": 1},
        "spacing_widths": {**_NUM, "description": "edge-to-edge spacing set between spots, in spot diameters"},
        "shots": {**_COUNT, "description": "spots fired"},
        "burned": {**_COUNT, "description": "spots that left a visible burn"},
        "view": {"enum": _LASER_VIEWS, "description": "the view of the pattern's centre"},
    }),
    "laser_exercise_start": _obj({
        "exercise": {"type": "string"},
        "targets": {"type": "array", "items": {"type": "string"}, "description": "the targets' names"},
    }),
    "laser_exercise_end": _obj({
        "exercise": {"type": "string"},
        "shots": {**_COUNT, "description": "pedal presses that fired a spot (patterns count each spot)"},
        "burns": {**_COUNT, "description": "shots that left a visible burn"},
        "grades": _obj({g: _COUNT for g in LASER_GRADES}),
        "forbidden": _obj({z: _COUNT for z in ("fovea", "disc", "vessel")}),
        "no_burn": _obj({r: _COUNT for r in LASER_REASONS}),
        "spacing_widths_mean": {**_NUM_OR_NULL, "description": "mean edge-to-edge gap to the nearest burn, in burn "
                                                              "widths (null: fewer than two burns)"},
        "spacing_error_widths": {**_NUM_OR_NULL, "description": "mean distance of that gap outside the wanted "
                                                               "range (half to one burn width), in burn widths"},
        "targets": {"type": "array", "items": _obj({
            "name": {"type": "string"}, "kind": {"enum": ["barrage", "panretinal"]},
            "burns": {**_COUNT, "description": "visible burns inside the target's zone"},
            "ring_distance_mm_mean": {**_NUM_OR_NULL, "description": "barrage: mean distance of its burns from the "
                                                                    "ring, mm"},
            "coverage": {**_NUM, "description": "share (0..1) of the ring's arc (barrage) or the zone's area "
                                               "(panretinal) that the burns cover"},
        })},
    }),
})


# --- training (issue 17: exercises and their scores) ---
EVENT_SCHEMAS.update({
    "exercise_start": _obj({
        "exercise": {"type": "string", "description": "the curriculum's exercise name"},
        "targets": {**_COUNT, "description": "targets to reach (0: none)"},
    }),
    "target_reached": _obj({
        "target": {**_COUNT, "description": "the target's index in the exercise's [[targets]]"},
        "distance_mm": {**_NUM, "description": "the tool tip's distance from the target point when reached, mm"},
    }),
    "peel_progress": _obj({
        "peeled_fraction": {**_NUM, "description": "share (0..1) of the membrane's nodes lifted off the retina"},
    }),
    "exercise_end": _obj({
        "exercise": {"type": "string"},
        "peeled_fraction": {**_NUM, "description": "share (0..1) of the membrane lifted off at the end"},
        "targets_reached": {**_COUNT, "description": "targets reached"},
    }),
})


# --- the endolaser in the vitrectomy mode (issue 14, its last part: ocusim/stages/endolaser.py) ---
ENDOLASER_REASONS = ["missed_retina", "too_far"]
__all__ += ["ENDOLASER_REASONS"]
EVENT_SCHEMAS.update({
    "endolaser_shot": _obj({
        "shot": {"type": "integer", "minimum": 1, "description": "the endolaser's shot number since the run's start"},
        "tip_mm": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3,
                   "description": "the probe's tip (the fibre's face) when the pedal fired, eye frame, mm"},
        "axis": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3,
                 "description": "the beam's direction (the shaft's axis, trocar to tip), eye frame, unit"},
        "aim_mm": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3,
                   "description": "where the beam met the eye wall, eye frame, mm (the retina, or in front of "
                                  "the ora serrata: missed_retina)"},
        "distance_mm": {**_NUM, "description": "from the tip to aim_mm along the beam, mm"},
        "position_mm": {**_VEC3_OR_NULL, "description": "the burn's centre on the retina, eye frame, mm; null when "
                                                        "the beam did not reach the retina in range (see reason)"},
        "power_mw": {**_NUM, "description": "the laser's power setting, mW"},
        "duration_ms": {**_NUM, "description": "the exposure, ms"},
        "spot_um": {**_NUM, "description": "the beam's diameter where it meets the wall (the fibre grown by its "
                                           "divergence over distance_mm), um"},
        "beam_um": {**_NUM, "description": "the burn model's effective beam diameter, um (0 when nothing burned)"},
        "peak_rise_k": {**_NUM, "description": "the largest temperature rise in the RPE, K"},
        "grade": {"enum": LASER_GRADES, "description": "the burn's grade (none: fired but no visible burn)"},
        "diameter_um": {**_NUM, "description": "the visible burn's diameter, um (0 for none)"},
        "zone": {"enum": [*LASER_ZONES, None], "description": "the [endolaser] exercise's zone of the burn; null "
                                                            "without one or when nothing burned"},
        "break_distance_mm": {**_NUM_OR_NULL, "description": "from the burn's centre (or aim_mm when nothing "
                                                            "burned) to the nearest retinal break's edge along the "
                                                            "retina, mm (negative: inside it); null: no break"},
        "break_size_mm": {**_NUM_OR_NULL, "description": "that break's diameter, mm; null: no break"},
        "break_mm": {**_VEC3_OR_NULL, "description": "that break's centre on the retina, eye frame, mm; null: no "
                                                    "break"},
        "reason": {"enum": [*ENDOLASER_REASONS, None], "description": "null, or why nothing burned: missed_retina "
                                                                      "(the beam met the eye wall in front of the "
                                                                      "ora serrata), too_far (the tip further "
                                                                      "than [endolaser] max_distance_mm)"},
    }),
})


# --- the serial link's switches (issue 15: mechanical.link.SwitchTimeline's cap, ocusim.stages.link) ---
EVENT_SCHEMAS.update({
    "switch_changes_dropped": _obj({
        "source": {"type": "string", "description": "the link (its name in the run)"},
        "switch": {"type": "string", "description": "the switch sensor (the link description's name)"},
        "dropped": {"type": "integer", "minimum": 1, "description": "its oldest waiting changes dropped since the "
                                                                   "last such event (the device sent changes "
                                                                   "faster than the ticks took them, or than the "
                                                                   "host polled the reader)"},
        "total": {"type": "integer", "minimum": 1, "description": "dropped since the run's start"},
    }),
})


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
