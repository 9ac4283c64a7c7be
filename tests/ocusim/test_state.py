"""Typed state: controls refuse values out of their ranges and keep their changes; events need a schema."""

from __future__ import annotations

import jsonschema
import pytest

from ocusim.errors import ConfigError
from ocusim.events import EVENT_SCHEMAS, EventLog
from ocusim.recording import CONTROLS_SCHEMA, EVENTS_SCHEMA
from ocusim.state import VACUUM_MAX_MMHG, Controls, ControlValues


def test_controls_keep_who_set_what_and_only_real_changes():
    c = Controls(ControlValues(vacuum_mmhg=325.0), "config")
    c.set(0.001, "maneuver", jaw=0.5, vacuum_mmhg=325.0)
    c.set(0.002, "maneuver", jaw=0.5)
    c.set(0.003, "pedal", vacuum_mmhg=650.0)
    assert [(ch.t, ch.source, ch.values) for ch in c.changes[1:]] == [(0.001, "maneuver", {"jaw": 0.5}),
                                                                       (0.003, "pedal", {"vacuum_mmhg": 650.0})]
    assert c.sources["jaw"] == "maneuver" and c.sources["vacuum_mmhg"] == "pedal" and c.sources["light"] == "config"
    assert c.values.suction == pytest.approx(650.0 / VACUUM_MAX_MMHG) and c.jaw == 0.5
    for change in c.changes:
        jsonschema.validate(change.to_json(), CONTROLS_SCHEMA)


@pytest.mark.parametrize(("name", "value", "why"), [
    ("jaw", 5.0, "out of range"), ("jaw", float("nan"), "finite"), ("vacuum_mmhg", -1.0, "out of range"),
    ("cut_rate_cpm", 25000.0, "out of range"), ("light", "bright", "expected a number"), ("laser_fire", 1, "true"),
    ("warp_drive", 1.0, "unknown"),
])
def test_controls_refuse_bad_values_naming_them(name, value, why):
    c = Controls()
    with pytest.raises(ConfigError, match=why) as e:
        c.set(1.0, "gamepad", **{name: value})
    assert name in str(e.value) and "gamepad" in str(e.value)
    assert len(c.changes) == 1  # nothing was recorded


def test_every_event_kind_has_a_schema_that_the_channel_schema_accepts():
    log = EventLog()
    log.add(0.5, "grasp", trocar="tool", nodes=4)
    log.add(0.7, "tear", springs=2, length_mm=0.3, total_springs=2)
    log.add(0.8, "retina_contact_end", trocar="light", peak_force_n=0.002, duration_s=0.1)
    for e in log.events:
        jsonschema.validate(e.to_json(), EVENTS_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"t": 1.0, "kind": "grasp", "data": {"trocar": "tool"}}, EVENTS_SCHEMA)
    with pytest.raises(KeyError, match="no schema"):
        log.add(1.0, "explosion")
    assert set(EVENT_SCHEMAS) >= {"grasp", "release", "tear", "retina_contact_start", "retina_contact_end",
                                  "tracking_lost", "tracking_recovered", "input_lost", "input_recovered"}
