"""``ocusim run``: live, held to the wall clock, degrading visibly, recording the input-to-frame latency; its input
devices; and the emulated rig over a real pty, replayed bit for bit from its session file.

Real processes (the run, the emulator, the viewer under Xvfb), real datagrams for the devices, a real loop for the
governor.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mechanical.rig import default_rig
from mechanical.twin import VirtualRig
from ocusim.cli import main
from ocusim.config import apply, load_config
from ocusim.latency import LatencyTracker
from ocusim.live import LiveOptions, run_live
from ocusim.loop import Loop, Tick
from ocusim.pacing import Governor
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import LATENCY_TOPIC, read_session
from ocusim.stages.inputs import MARGIN_MM, TILT_RATE_RAD_S, HandMotion, InputStage, WindowInput
from ocusim.stages.tissue_rate import TissueRateStage
from ocusim.state import SimState

ROOT = Path(__file__).resolve().parents[2]
SMALL = "[render]\nwidth = 160\nheight = 120\n"


def test_emulated_run_in_the_window_replays_bit_for_bit(xdisplay, tmp_path):
    """The issue's own: ``ocusim run --emulate --duration 10 --session S.mcap`` under Xvfb, then
    ``ocusim session replay S.mcap --check`` exits 0."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL)
    session = tmp_path / "S.mcap"
    env = dict(os.environ, DISPLAY=xdisplay)
    p = subprocess.run([sys.executable, "-m", "ocusim", "run", "--emulate", "--duration", "10", "--session",
                        str(session), "--config", str(cfg), "--json", "--quiet"], cwd=ROOT, capture_output=True,
                       text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["simulated_s"] == 10.0 and s["stopped_by"] is None
    # the link delivered: no frame lost or corrupt on a clean pty
    link = [n for n in s["notes"] if n.startswith("link: ")][0]
    assert " 0 corrupt, 0 lost," in link
    # input to frame: measured for every input a frame showed, recorded in the file, frame by frame
    lat = s["input_to_frame"]
    assert lat["inputs"] > 0 and 0 < lat["median_ms"] <= lat["p99_ms"] <= lat["max_ms"]
    sf = read_session(session)
    assert sf.problem is None
    recorded = [x for m in sf.topic(LATENCY_TOPIC) for x in m["input_to_frame_ms"]]
    assert len(recorded) == lat["inputs"] and math.isclose(float(np.median(recorded)), lat["median_ms"],
                                                           rel_tol=1e-3, abs_tol=1e-3)
    assert s["view"]["drawn"] == len(sf.topic(LATENCY_TOPIC)) > 0
    # never behind silently: every step the governor took is an event in the file, and what it did not give up
    # stays within a window or two of real time
    kinds = [e["kind"] for e in sf.topic(EVENTS_TOPIC)]
    steps = sum(k in ("view_degraded", "tissue_rate", "behind_real_time") for k in kinds)
    assert steps == len(s["degraded"])
    assert s["wall_s"] - s["set_back_s"] <= s["simulated_s"] + 3.0
    assert main(["session", "replay", str(session), "--check"]) == 0


def test_a_run_s_tracking_block_is_stamped_and_its_replay_tracks_the_same_blocks(tmp_path):
    """``LiveOptions.tracking_block``: the run tracks its exposures that many at a time and as far behind, stamps it,
    and the replay, which builds its tracker from the stamp, recomputes the same tissue (with another delay the
    poses would reach the membrane at other ticks)."""
    from ocusim.session_replay import check_session

    config = apply(load_config(None), {"demo": {"images_every_s": 0.0}, "render": {"enabled": False}}, "test")
    path = tmp_path / "b2.mcap"
    r = run_live(config, LiveOptions(session=path, duration_s=1.2, maneuver="peel", tracking_block=2),
                 {"command": "test"})
    assert r.stopped_by is None
    assert read_session(path).stamp["tracking_block"] == "2"
    res = check_session(path)
    assert res.equal, res.difference


def test_the_window_s_viewing_key_switches_the_view_is_recorded_and_replays_equal(xdisplay, tmp_path, monkeypatch):
    """V in the live window (the viewer's datagrams, the path every window key takes) cycles pupil -> wide ->
    macular: the render stage looks through the new system, each change is in the session at the tick that read it,
    and ``session replay --check`` of the session is equal."""
    from ocusim.stages.inputs import KEYS_ENV
    from ocusim.stages.live_view import VIEWING_TOPIC

    monkeypatch.setenv("DISPLAY", xdisplay)
    monkeypatch.delenv(KEYS_ENV, raising=False)
    config = apply(load_config(None), {"render": {"width": 160, "height": 120}, "demo": {"images_every_s": 0.0}},
                   "test")
    session = tmp_path / "s.mcap"
    out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    pressed = []

    def progress(simulated: float, total: float) -> None:
        # from the loop's thread, as the window's process sends them: a press at 1 s and one at 2 s
        if len(pressed) < 2 and simulated >= 1.0 + len(pressed):
            for what in (b"key_press V", b"key_release V"):
                out.sendto(what, os.environ[KEYS_ENV])
            pressed.append(simulated)

    try:
        r = run_live(config, LiveOptions(session=session, duration_s=3.0, window="side_by_side",
                                         devices=["keyboard"]), {"command": "test"}, progress=progress)
    finally:
        out.close()
    assert len(pressed) == 2 and r.stopped_by is None
    assert r.view["viewing"] == "macular" and r.view["drawn"] > 0
    sf = read_session(session)
    changes = sf.topic(VIEWING_TOPIC)
    assert [(m["viewing"], m["source"]) for m in changes] == [("wide", "input"), ("macular", "input")]
    for m, at in zip(changes, pressed, strict=True):
        assert at <= m["t"] <= at + 0.1  # at the first tick that read the datagram
    assert main(["session", "replay", str(session), "--check"]) == 0


def _tick(k: int, base: int = 1000) -> Tick:
    return Tick(index=k, t=k / base, call=k, dt=1.0 / base)


def test_keys_move_the_tool_about_its_trocar_and_never_out_of_the_eye():
    rig = default_rig()
    motion = HandMotion(rig)
    keys = WindowInput()
    try:
        stage = InputStage(motion, [keys], LatencyTracker())
        import socket

        out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        out.sendto(b"key_press UP", keys.path)
        sim = SimState()
        for k in range(200):  # 0.2 s held: the tilt grows at the key's rate
            stage.run(_tick(k), sim)
        assert math.isclose(motion.tilt["tool"][1], 200 * 1e-3 * TILT_RATE_RAD_S, rel_tol=1e-9)
        assert motion.tilt["light"].tolist() == [0.0, 0.0]
        out.sendto(b"key_release UP", keys.path)
        out.sendto(b"key_press R", keys.path)  # push the tool in for 5 s: it stops short of the far wall
        for k in range(200, 5200):
            stage.run(_tick(k), sim)
        tip = motion.sample(0.0).tool_tip_mm
        r = float(np.linalg.norm(tip - rig.eye_center_mm))
        assert math.isclose(r, rig.eye_radius_mm - MARGIN_MM, rel_tol=1e-9)
        # the virtual rig takes every pose the hands reach (no PoseError), and its tip is where the hands put it
        vrig = VirtualRig(rig, motion)
        state = vrig.step(1e-3)
        np.testing.assert_allclose(state.instruments["tool"].tip_mm, tip, atol=1e-9)
        assert stage.moves == 2  # the press of UP; the release of UP and the press of R, read in one poll
        out.close()
    finally:
        keys.close()


def test_absent_devices_are_named_and_the_run_goes_on(tmp_path):
    config = apply(load_config(None), {"render": {"enabled": False}, "demo": {"images_every_s": 0.0}}, "test")
    result = run_live(config, LiveOptions(session=tmp_path / "s.mcap", duration_s=0.2,
                                          devices=["gamepad", "spacemouse", "keyboard"]), {"command": "test"})
    notes = " | ".join(result.notes)
    assert "gamepad: no gamepad found" in notes and "spacemouse: no 3D mouse found" in notes
    assert "keyboard and mouse come through the live window" in notes
    assert "no input device: the instruments hold still" in notes
    assert result.stopped_by is None and result.simulated_s == pytest.approx(0.2)


class _SlowTissue:
    name = "membrane"

    def __init__(self):
        self.steps: list[tuple[int, float]] = []

    def open(self, sim):
        pass

    def run(self, tick, sim):
        self.steps.append((tick.index, tick.dt))
        time.sleep(0.0012)  # 1.2 ms a 1 ms step: cannot keep up at 1 kHz, can at 500 Hz

    def close(self):
        pass


def test_governor_drops_the_view_first_then_the_tissue_rate_and_says_so():
    loop = Loop(1000)
    sim = SimState()
    inner = _SlowTissue()
    tissue = TissueRateStage(inner, 1000, implicit=True)
    loop.add(tissue, 1000)

    class View:  # what the governor reads and sets on the live view
        stride, dropped, skipped, overlay = 1, 0, 0, ""

    view = View()
    said: list[str] = []
    gov = Governor(loop, sim, view, tissue, view_hz=30.0, say=said.append)
    gov.begin()
    loop.run(5000, sim, gov)
    kinds = [(e.kind, e.data) for e in sim.events.events]
    # the view first: 30 -> 20 Hz (the specified rate, kept where it suffices) -> 15 -> 7.5, then the tissue
    assert [k for k, _ in kinds[:4]] == ["view_degraded", "view_degraded", "view_degraded", "tissue_rate"]
    assert [d["view_hz"] for _, d in kinds[:3]] == [20.0, 15.0, 7.5] and kinds[3][1]["hz"] == 500.0
    assert view.stride == 4 and said and view.overlay == said[-1]
    assert said[:4] == ["behind real time (membrane): view at 20 Hz", "behind real time (membrane): view at 15 Hz",
                        "behind real time (membrane): view at 7.5 Hz", "behind real time (membrane): tissue at 500 Hz"]
    # from the tick the event names on, the tissue steps every other tick with a 2 ms step
    k0 = kinds[3][1]["tick"]
    after = [(i, dt) for i, dt in inner.steps if i >= k0][:50]
    assert [i for i, _ in after] == list(range(k0, k0 + 100, 2)) and {dt for _, dt in after} == {0.002}
    assert all(dt == 0.001 for i, dt in inner.steps if i < k0)


def test_the_view_s_rates_halve_with_a_stop_at_the_specified_rate():
    from ocusim.pacing import MIN_VIEW_HZ, SPEC_VIEW_HZ, view_rates

    assert SPEC_VIEW_HZ == 20.0 and MIN_VIEW_HZ == 7.0
    assert view_rates(30.0) == [30.0, 20.0, 15.0, 7.5]
    assert view_rates(60.0) == [60.0, 30.0, 20.0, 15.0, 7.5]
    assert view_rates(20.0) == [20.0, 10.0]  # at the specified rate already: halving only
    assert view_rates(12.0) == [12.0]  # half of it is below the least the view goes to
    assert view_rates(5.0) == []


def test_latency_counts_an_input_from_its_arrival_to_the_first_frame_that_shows_it():
    lt = LatencyTracker()
    lt.device_input(10.000)  # a key at 10.000 s, carried by the exposure at tick 4
    lt.exposure(4, 10.004)
    lt.exposure(8, 10.008)
    lt.exposure(12, 10.012)
    first = lt.take(9)  # a frame drawn at tick 9 shows the inputs of ticks 4 and 8
    assert first == [10.000, 10.008]
    rec = lt.shown(0, 0.009, first, at_s=10.030)
    assert rec.input_to_frame_ms == pytest.approx((30.0, 22.0))
    # the frame at tick 13 is dropped (the view busy): its input waits for the next frame that is drawn
    later = lt.take(20)
    assert later == [10.012]
    lt.shown(1, 0.020, later, at_s=10.050)
    s = lt.summary()
    assert s["inputs"] == 3 and s["median_ms"] == pytest.approx(30.0) and s["max_ms"] == pytest.approx(38.0)


def test_live_cameras_run_and_replay(tmp_path):
    """``--camera`` x3: OpenCV capture sources (lossless videos of the virtual cameras); the run ends with the
    videos, its session replays equal, and what it tracked is where the LEDs were."""
    import cv2

    from mechanical.maneuvers import load_maneuver
    from mechanical.virtual_cameras import SensorSpec, VirtualCameras

    rig = default_rig()
    cams = VirtualCameras(rig, SensorSpec(flux_e=4.0e5), seed=9)
    vrig = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=9))
    paths = [tmp_path / f"cam{i}.avi" for i in range(3)]
    writers = [cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"FFV1"), 30, (1280, 1024), isColor=False)
               for p in paths]
    truth = []
    for k in range(12):
        for _ in range(33):
            vrig.step(1e-3)
        for w, f in zip(writers, cams.observe(vrig.state, k, vrig.state.t, images=True), strict=True):
            w.write(np.clip(f.image // 16, 0, 255).astype(np.uint8))
        truth.append(vrig.state.leds)
    for w in writers:
        w.release()
    session = tmp_path / "s.mcap"
    p = subprocess.run([sys.executable, "-m", "ocusim", "run", *sum((["--camera", str(x)] for x in paths), []),
                        "--no-render", "--session", str(session), "--json", "--quiet"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["stopped_by"] is None and s["source"].startswith("cameras ")
    assert len(read_session(session).topic("/cameras/0/spots")) == 12
    assert main(["session", "replay", str(session), "--check"]) == 0
    out = tmp_path / "o.jsonl"
    assert main(["replay", str(session), "--out", str(out), "--quiet"]) == 0
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(recs) == 12
    for rec, leds in zip(recs, truth, strict=True):
        for name, pos in leds.items():
            assert np.linalg.norm(np.array(rec["leds"][name]) - pos) < 0.05, (rec["frame"], name)


def test_a_run_says_how_many_shadow_maps_its_view_drew_and_kept(tmp_path):
    """The no-rig trainee's run (the virtual rig moved by devices, none here: the hands hold still) counts its
    lamp's shadow maps, one a frame, drawn or kept (``render.passes.FastRenderer.keep_still_shadows``). The
    instruments' poses are tracked, and move between exposures by the cameras' noise, so every frame here draws
    its map again: a map is kept only where the casters' poses are the same to the bit
    (tests/render/test_still_work.py)."""
    config = apply(load_config(None), {"render": {"width": 160, "height": 120, "video": False, "snapshots_at_s": []},
                                       "demo": {"images_every_s": 0.0}}, "test")
    result = run_live(config, LiveOptions(session=tmp_path / "s.mcap", duration_s=1.0, devices=[]),
                      {"command": "test"})
    maps = result.view["shadow_maps"]
    assert result.view["drawn"] >= 2 and maps["drawn"] >= 1
    assert maps["drawn"] + maps["kept"] == result.view["drawn"]
