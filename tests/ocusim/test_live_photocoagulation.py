"""``ocusim run --mode photocoagulation``: the slit-lamp mode live (headless with the scripted barrage, the keys of the
window through real datagrams), its session replayed by ``ocusim session replay --check``, and the options that do not
apply to it refused in one line each."""

from __future__ import annotations

import json
import math
import socket

import pytest

from mechanical.slitlamp import SlitLampSettings
from ocusim.cli import main
from ocusim.config import apply, load_config
from ocusim.laser_exercise import load_exercise
from ocusim.live_photocoagulation import NOT_FOR_THIS_MODE, _Chain
from ocusim.live_slitlamp import (
    BASE_MM_S,
    POWER_STEP_MW,
    SETTINGS_TOPIC,
    LiveSlitLamp,
    SlitLampInputStage,
    recorded_script,
)
from ocusim.modes.photocoagulation import build
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import TISSUE_TOPIC, read_session
from ocusim.stages.inputs import WindowInput


def _run(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    """One headless scripted run of 3 s (the barrage's first shots), shared by the tests that read it."""
    session = tmp_path_factory.mktemp("photo") / "s.mcap"
    code = main(["run", "--mode", "photocoagulation", "--script", "--no-render", "--duration", "3", "--session",
                 str(session), "--json", "--quiet"])
    assert code == 0
    return session


def test_scripted_headless_run_writes_a_session_that_replays_equal(scripted, capsys, tmp_path):
    sf = read_session(scripted)
    assert sf.problem is None and sf.stamp["mode"] == "photocoagulation"
    events = sf.topic(EVENTS_TOPIC)
    shots = [e["data"] for e in events if e["kind"] == "laser_shot"]
    assert len(shots) >= 2 and all(s["grade"] != "none" and s["position_mm"] is not None for s in shots)
    assert [e["kind"] for e in events if e["kind"].startswith("laser_exercise")] == ["laser_exercise_start",
                                                                                     "laser_exercise_end"]
    # the inputs: the whole slit lamp's settings at each change, the pedal pressed once a shot
    settings = sf.topic(SETTINGS_TOPIC)
    presses = sum(1 for a, b in zip(settings, settings[1:], strict=False)
                  if b["settings"]["fire"] and not a["settings"]["fire"])
    assert presses == len(shots)
    assert len(sf.topic(TISSUE_TOPIC)) == 3  # the retina's checksum every second (the last at the end)
    code, out, err = _run(capsys, "session", "replay", scripted, "--check", "--json")
    assert code == 0, err
    check = json.loads(out.strip().splitlines()[-1])
    assert check["equal"] and check["events_compared"] == len(shots) + 2 and check["tissue_compared"] == 3
    # the same inputs through another patient (the eye's motion seeded otherwise): the shots land elsewhere, and
    # the check says where it first departs
    overlay = tmp_path / "seed.toml"
    overlay.write_text("[demo]\nseed = 7\n")
    code, _, err = _run(capsys, "session", "replay", scripted, "--check", "--config", overlay)
    assert code == 1 and "differs" in err and "laser_shot" in err and err.count("\n") == 1, err


def test_the_recorded_settings_are_the_run_s_script(scripted):
    """The settings channel read back is the slit lamp the run had: each keyframe a valid setting, in time order."""
    sf = read_session(scripted)
    script = recorded_script(sf.topic(SETTINGS_TOPIC), "test")
    first = sf.topic(SETTINGS_TOPIC)[0]
    assert first["t"] == 0.0 and script.at(0.0) == SlitLampSettings(**first["settings"])
    with pytest.raises(Exception, match="no /slitlamp/settings recorded"):
        recorded_script([], "s.mcap")
    with pytest.raises(Exception, match="laser_power_mw"):
        recorded_script([{"t": 0.0, "settings": {"laser_power_mw": 9000.0}}], "s.mcap")


def _tick(k: int):
    from ocusim.loop import Tick

    return Tick(index=k, t=k / 1000, call=k, dt=1e-3)


def test_window_keys_move_the_slit_lamp_and_the_pedal_fires():
    """Real datagrams into the window's socket (as the viewer sends them): held keys move at their rate and stop at
    the setting's range, presses step, the pattern keys clamp the duration to a pattern's, B turns the stereo
    variator on and off, P fires a shot."""
    config = apply(load_config(None), {"render": {"enabled": False}}, "test")
    exercise = load_exercise(None)
    keys = WindowInput()
    out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        lamp = LiveSlitLamp(SlitLampSettings(), "input")
        run = build(config, exercise, lamp, None, end_s=60.0)
        stage = SlitLampInputStage(lamp, [keys])
        run.loop.replace("slitlamp", _Chain("slitlamp", stage, run.stages["slitlamp"]))
        sim = run.sim
        for s in run.loop.stages:
            s.open(sim)
        out.sendto(b"key_press D", keys.path)
        run.loop.run(500, sim)  # held 0.5 s: x grows at the key's rate
        assert math.isclose(lamp.settings.x_mm, 500 * 1e-3 * BASE_MM_S, rel_tol=1e-9)
        out.sendto(b"key_release D", keys.path)
        out.sendto(b"key_press A", keys.path)  # 30 s the other way: stops at the range's end, -50 mm
        run.loop.run(30000, sim)
        assert lamp.settings.x_mm == -50.0
        out.sendto(b"key_release A", keys.path)
        for _ in range(2):  # two presses of R: two steps of the laser's power
            out.sendto(b"key_press R", keys.path)
            run.loop.run(5, sim)
            out.sendto(b"key_release R", keys.path)
            run.loop.run(5, sim)
        assert lamp.settings.laser_power_mw == 200.0 + 2 * POWER_STEP_MW
        assert sim.controls.laser_power_mw == lamp.settings.laser_power_mw  # the control the session records
        out.sendto(b"key_press M", keys.path)
        run.loop.run(5, sim)
        assert lamp.settings.magnification == 20.0  # 12 -> 20, the next of the lamp's five
        out.sendto(b"key_press _3", keys.path)
        run.loop.run(5, sim)
        assert (lamp.settings.pattern_rows, lamp.settings.pattern_cols, lamp.settings.laser_duration_ms) == \
               (3, 3, 20.0)
        out.sendto(b"key_press _1", keys.path)
        run.loop.run(5, sim)
        stereo = []  # B: the stereo variator, one change a press
        for _ in range(2):
            out.sendto(b"key_press B", keys.path)
            run.loop.run(5, sim)
            out.sendto(b"key_release B", keys.path)
            run.loop.run(5, sim)
            stereo.append(lamp.settings.stereo_reduced)
        assert stereo == [True, False]
        # back to single shots at the lamp's axis: the pedal fires one shot through the central lens
        lamp.set(x_mm=0.0, laser_duration_ms=150.0)
        before = len(run.stages["laser"].shots)
        out.sendto(b"key_press P", keys.path)
        run.loop.run(300, sim)
        out.sendto(b"key_release P", keys.path)
        run.loop.run(10, sim)
        shots = run.stages["laser"].shots[before:]
        assert len(shots) == 1 and shots[0].data["view"] == "central" and shots[0].data["grade"] != "none"
        assert [c.values.get("laser_fire") for c in sim.controls.changes if "laser_fire" in c.values][-2:] == \
               [True, False]
        for s in reversed(run.loop.stages):
            s.close()
    finally:
        out.close()
        keys.close()


@pytest.mark.parametrize("argv,option", [
    (["--camera", "0", "--camera", "1", "--camera", "2"], "--camera"),
    (["--igtl", "0"], "--igtl"),
    (["--maneuver", "peel"], "--maneuver"),
    (["--inline-tracking"], "--inline-tracking"),
    (["--images-every", "1"], "--images-every"),
    (["--tracking-block", "2"], "--tracking-block"),
    (["--eager-view"], "--eager-view"),
])
def test_options_of_the_vitrectomy_mode_are_refused_in_one_line(capsys, tmp_path, argv, option):
    session = tmp_path / "s.mcap"
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--no-render", "--duration", "1", "--session",
                        session, *argv)
    assert code == 2 and err.count("\n") == 1, err
    assert f"{option} with --mode photocoagulation" in err and NOT_FOR_THIS_MODE[option][:30] in err
    assert not session.exists()


def test_script_without_the_slit_lamp_mode_is_refused(capsys, tmp_path):
    session = tmp_path / "s.mcap"
    code, _, err = _run(capsys, "run", "--script", "--no-render", "--duration", "1", "--session", session)
    assert code == 2 and "--script" in err and "--mode photocoagulation" in err and err.count("\n") == 1, err
    assert not session.exists()


def test_the_slit_lamp_view_in_the_window_and_its_session_replays(xdisplay, tmp_path):
    """Under Xvfb: the slit-lamp view shown in the window at the display rate (the latency of each frame recorded);
    the drawn run's burned retina is the headless replay's, bit for bit."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwidth = 160\nheight = 120\n")
    session = tmp_path / "w.mcap"
    p = subprocess.run([sys.executable, "-m", "ocusim", "run", "--mode", "photocoagulation", "--script", "--duration",
                        "2", "--session", str(session), "--config", str(cfg), "--json", "--quiet"],
                       cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, DISPLAY=xdisplay))
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    # drawn again and again (on a loaded machine the governor sheds the view to 7.5 Hz: 8 frames at load 4 with a
    # benchmark beside it)
    assert s["view"]["drawn"] >= 5 and s["first_frame_s"] is not None and s["events"]["laser_shot"] >= 1
    # drawn in the view's thread (its draw times), the loop's own call only hands a snapshot over
    assert s["view"]["draw_ms"] is not None and "dropped" in s["view"]
    assert main(["session", "replay", str(session), "--check"]) == 0


def test_the_view_thread_draws_the_burns_of_its_frame_s_tick():
    """The live view off the loop (``SlitLampViewThread``): the run's laser burns the loop's texture, the view's
    renderer gets the changed texels with each frame; every frame's retina equals the loop's at the tick that handed
    it over, bit for bit (hashed then by a stage after the laser), burns appearing as the barrage fires."""
    import hashlib
    import threading

    import numpy as np

    from mechanical.rig import default_rig
    from ocusim.session import Session
    from ocusim.stages.slitlamp_view import SlitLampDraw, SlitLampViewThread

    config = apply(load_config(None), {"render": {"width": 160, "height": 120}}, "test")
    rig = default_rig()
    run = build(config, load_exercise(None), None, rig=rig, end_s=2.0)
    layer = run.stages["laser"].photo.layer
    seen: dict[int, str] = {}

    class Hash:
        name = "hash"

        def open(self, sim):
            pass

        def run(self, tick, sim):
            if tick.index % 100 == 0:
                seen[tick.index] = hashlib.sha256(np.ascontiguousarray(layer.texture.source[..., :3])).hexdigest()

        def close(self):
            pass

    class Draw(SlitLampDraw):
        """Says when a frame is drawn, so the loop can wait for the thread (a loaded machine's view drops frames)."""

        done = threading.Event()

        def run(self, tick, sim):
            super().run(tick, sim)
            self.done.set()

    def pace(k: int) -> None:
        if k % 100 == 0:  # the view's tick (10 Hz): wait for the frame in flight
            assert Draw.done.wait(120), "the view's thread drew nothing for 120 s"
            Draw.done.clear()

    inner = Draw(160, 120, None, layer.shape[0], rig.eye_radius_mm, rig.eye_center_mm, keep_digests=True)
    view = SlitLampViewThread(inner, run.stages["slitlamp"], layer)  # a frame each call that finds it idle
    run.loop.add(Hash(), 1000)
    run.loop.add(view, 10)  # every 100 ticks, after the hash
    Session(run.loop, run.sim, mode="test", source="test").run(2.0, pace=pace)
    assert inner.frames == view.drawn >= 10 and not inner.window
    got = [(round(t * 1000), d) for t, d in inner.digests]
    assert all(seen[k] == d for k, d in got), [(k / 1000, d[:8], seen[k][:8]) for k, d in got]
    assert len({d for _, d in got}) >= 2  # the burns reached the view
    shots = [e.t for e in run.sim.events.events if e.kind == "laser_shot"]
    assert shots and any(k / 1000 > shots[0] + 0.2 for k, _ in got)


def test_the_slit_lamp_from_the_serial_link_s_sensor_channels(tmp_path):
    """A device over a real pty sends the sensor card's channels (the base 5 mm sideways, the pedal pressed for
    0.2 s of every second, the power's interrupter once a second): the run applies them to the slit lamp, fires on
    the pedal, and its session replays equal without the link."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from mechanical.link import DeviceSource, DeviceTick, SensorPacket, load_link_description, start_emulator

    desc = load_link_description()

    def ticks():
        j = 0
        while True:
            t = j / desc.settings.sensor_hz
            phase = t % 1.0
            values = {"slit_lamp_x_mm": 5.0, "laser_fire": 0.5 <= phase < 0.7, "laser_power_up": 0.2 <= phase < 0.3}
            raw = {s.channel: s.to_raw(values.get(s.name, s.rest)) for s in desc.sensors}
            yield DeviceTick(int(round(t * 1e6)), [SensorPacket(int(round(t * 1e6)), raw)])
            j += 1

    handle = start_emulator(DeviceSource("test slit lamp", 3, desc.settings.camera_hz, desc.settings.sensor_hz, None,
                                         ticks()))
    session = tmp_path / "link.mcap"
    try:
        p = subprocess.run([sys.executable, "-m", "ocusim", "run", "--mode", "photocoagulation", "--link", handle.url,
                            "--no-render", "--duration", "3", "--session", str(session), "--json", "--quiet"],
                           cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=300,
                           env=dict(os.environ))
    finally:
        handle.stop()
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["inputs"]["moves"] >= 4
    sf = read_session(session)
    settings = [m["settings"] for m in sf.topic(SETTINGS_TOPIC)]
    x = desc.sensor("slit_lamp_x_mm")
    assert settings[-1]["x_mm"] == pytest.approx(x.to_physical(x.to_raw(5.0)), abs=1e-9)
    msgs = sf.topic(SETTINGS_TOPIC)
    # a press fires once its exposure is over: those whose exposure ended within the run's 3 s
    presses = [b["t"] for a, b in zip(msgs, msgs[1:], strict=False) if b["settings"]["fire"]
               and not a["settings"]["fire"] and b["t"] + b["settings"]["laser_duration_ms"] * 1e-3 < 3.0 - 1e-3]
    shots = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "laser_shot"]
    assert len(presses) >= 2 and len(shots) == len(presses)
    # each press of the power's interrupter is one step
    powers = sorted({m["laser_power_mw"] for m in settings})
    assert len(powers) >= 3 and all(b - a == pytest.approx(POWER_STEP_MW) for a, b in zip(powers, powers[1:],
                                                                                          strict=False))
    assert main(["session", "replay", str(session), "--check"]) == 0


def test_a_chain_of_stages_opens_and_runs_in_order_and_closes_every_one_in_reverse():
    """The devices' stage before the slit lamp's: opened and run first, closed last; a close that fails leaves the
    others' closes done, and its error is the one raised."""
    calls = []

    class Step:
        def __init__(self, name, fails=False):
            self.name, self.fails = name, fails

        def open(self, sim):
            calls.append(("open", self.name))

        def run(self, tick, sim):
            calls.append(("run", self.name, tick.index))

        def close(self):
            calls.append(("close", self.name))
            if self.fails:
                raise OSError(f"{self.name} would not close")

    chain = _Chain("slitlamp", Step("emulator"), Step("inputs", fails=True), Step("slitlamp", fails=True))
    chain.open(None)
    chain.run(_tick(3), None)
    with pytest.raises(OSError, match="slitlamp would not close"):
        chain.close()
    assert chain.name == "slitlamp"
    assert calls == [("open", "emulator"), ("open", "inputs"), ("open", "slitlamp"), ("run", "emulator", 3),
                     ("run", "inputs", 3), ("run", "slitlamp", 3), ("close", "slitlamp"), ("close", "inputs"),
                     ("close", "emulator")]
