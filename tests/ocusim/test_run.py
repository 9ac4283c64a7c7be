"""The vitrectomy mode end to end: the same outputs as before the rooms (Architecture II), the session channels in the
recording, and a run from a recorded stream.

The reference checksums were produced by the commit before Architecture II (a2b71f9): ``ocusim demo`` (peel, seed 0,
5 s, no render) through its ``run_demo``, the sha256 of ``poses.jsonl`` and of the membrane's final node positions
(float32, eye frame, C order). They are the previous implementation's outputs, not this code's.
"""

from __future__ import annotations

import hashlib
import json
import tomllib

import jsonschema
import numpy as np
import pytest

from ocusim.config import Config, apply, to_toml
from ocusim.demo import run_demo
from ocusim.recording import CONTROLS_SCHEMA, EVENTS_SCHEMA
from tracking.stream import ScanResult, scan_stream

BEFORE_POSES_SHA256 = "2a1e6bd9d5aeae9e97c2e3b4c2286ab4a88443e17050e1ee00d08a5c60002077"
BEFORE_MEMBRANE_SHA256 = "b1742753de8f5e60a09f902b21e79909482dfa7d7c7488133ef191ea5554ccb9"


@pytest.fixture(scope="module")
def peel(tmp_path_factory):
    """The 5 s peel demo, seed 0, without the view, with its membrane stage kept."""
    import ocusim.modes.vitrectomy as mode

    kept = {}
    build = mode._membrane_stage

    def keep(rig, config):
        kept["stage"] = build(rig, config)
        return kept["stage"]

    out = tmp_path_factory.mktemp("peel")
    config = apply(Config(), {"demo": {"seed": 0}, "render": {"enabled": False}}, "test")
    mode._membrane_stage = keep
    try:
        result = run_demo(config, out, {"command": "test"})
    finally:
        mode._membrane_stage = build
    return out, result, kept["stage"], config


def test_behaviour_unchanged_poses_and_membrane(peel):
    out, result, stage, _ = peel
    assert result.stopped_by is None and result.frames == 1250
    assert hashlib.sha256((out / "poses.jsonl").read_bytes()).hexdigest() == BEFORE_POSES_SHA256
    vertices = np.ascontiguousarray(stage.membrane.view().vertices_mm, dtype=np.float32)
    assert hashlib.sha256(vertices.tobytes()).hexdigest() == BEFORE_MEMBRANE_SHA256


def test_the_recording_carries_controls_events_config_and_maneuver(peel):
    out, result, stage, config = peel
    scan = ScanResult()
    controls, events = [], []
    for topic, t, msg in scan_stream(out / "stream.mcap", scan):
        if topic == "/controls":
            jsonschema.validate(msg, CONTROLS_SCHEMA)
            assert msg["t"] == pytest.approx(t)
            controls.append(msg)
        elif topic == "/events":
            jsonschema.validate(msg, EVENTS_SCHEMA)
            events.append(msg)
    assert scan.broken_at is None
    # the first controls message holds every control as configured; the maneuver then works the forceps' jaw
    assert controls[0]["source"] == "config" and controls[0]["values"]["vacuum_mmhg"] == 325.0
    jaws = [c["values"]["jaw"] for c in controls if c["source"] == "maneuver" and "jaw" in c["values"]]
    assert min(jaws) < 0.3 < max(jaws)  # it closes below the grasp threshold and opens again
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "run_start" and kinds[-1] == "run_end"
    # the peel's grasp and tears are events, with the counts the membrane itself reports
    grasps = [e for e in events if e["kind"] == "grasp"]
    tears = [e for e in events if e["kind"] == "tear"]
    assert len(grasps) == 1 and grasps[0]["data"]["nodes"] >= 1
    assert tears and sum(e["data"]["springs"] for e in tears) == result.tissue["torn_springs"]
    assert tears[-1]["data"]["total_springs"] == result.tissue["torn_springs"]
    assert all(e["data"]["length_mm"] > 0 for e in tears)
    assert grasps[0]["t"] < tears[0]["t"]  # it tears after it was grasped
    times = [e["t"] for e in events]
    assert times == sorted(times)
    # the configuration and the maneuver travel with the file; the configuration reads back as it was
    assert {"config.toml", "maneuver.toml", "rig.toml"} <= set(scan.attachments)
    back = apply(Config(), tomllib.loads(scan.attachments["config.toml"].decode()), "attached")
    assert to_toml(back) == to_toml(config)
    maneuver = tomllib.loads(scan.attachments["maneuver.toml"].decode())
    assert maneuver["tool"] == "forceps" and len(maneuver["keyframes"]) >= 2


@pytest.fixture(scope="module")
def from_stream(peel, tmp_path_factory):
    """The whole mode (tracking, membrane, a small view) run from the peel's recording."""
    out, *_ = peel
    again = tmp_path_factory.mktemp("again")
    config = apply(Config(), {"render": {"width": 160, "height": 120, "snapshots_at_s": [1.0]}}, "test")
    result = run_demo(config, again, {"command": "test"}, source=out / "stream.mcap")
    return again, result


def test_demo_from_a_recording_tracks_as_replay_does(peel, from_stream, tmp_path):
    from tracking.replay import replay

    out, first, *_ = peel
    again, result = from_stream
    assert result.stopped_by is None and result.frames == first.frames
    replay(out / "stream.mcap", tmp_path / "replay.jsonl", None, {"command": "test"})
    ours = [json.loads(line) for line in (again / "poses.jsonl").read_text().splitlines()]
    theirs = [json.loads(line) for line in (tmp_path / "replay.jsonl").read_text().splitlines()]
    assert len(ours) == len(theirs) == first.frames
    for a, b in zip(ours, theirs, strict=True):
        assert a["frame"] == b["frame"] and a["t"] == b["t"] and a["views"] == b["views"]
        assert a["method"] == b["method"]
        for name, p in b["leds"].items():
            assert (a["leds"][name] is None) == (p is None)
            if p is not None:
                np.testing.assert_allclose(a["leds"][name], p, atol=1e-9)
        np.testing.assert_allclose(a["eye_rotation"], b["eye_rotation"], atol=1e-12)


def test_demo_from_a_recording_drives_the_membrane_and_the_view(peel, from_stream):
    _, first, *_ = peel
    again, result = from_stream
    # the recorded controls (the maneuver's jaw) drive the forceps: the same peel comes out of the recording
    assert result.events.get("grasp") == 1 and result.tissue["torn_springs"] == first.tissue["torn_springs"]
    assert result.tissue["grasped_nodes"] == first.tissue["grasped_nodes"]
    import cv2

    video = cv2.VideoCapture(str(result.video))
    frames = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, image = video.read()
    video.release()
    assert ok and image.shape == (120, 320, 3) and frames == pytest.approx(30 * 5, abs=2)
    assert image.std() > 5  # a picture, not a blank frame
    assert len(result.snapshots) == 2
