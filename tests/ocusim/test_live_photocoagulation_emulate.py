"""The slit lamp's emulator (``ocusim.link_emulator``'s slit-lamp side, ``ocusim hw emulate --mode photocoagulation``,
``ocusim run --mode photocoagulation --emulate``): its sensor card playing the exercise's scripted barrage is read by
the host's link stage as the script's settings within one 12-bit count, sample by sample; over a real pty pair with
faults no corrupt setting reaches the lamp and losses are counted exactly; a live emulated run fires the scripted
barrage's shots (compared with the mode running the script itself) and its session replays equal; bad input is one
line."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mechanical.link import (
    Emulator,
    LinkParser,
    MemoryPort,
    PtyPort,
    SensorPacket,
    parse_faults,
    slitlamp_description,
    start_emulator,
)
from mechanical.rig import default_rig
from mechanical.slitlamp import MAGNIFICATIONS, SlitLampSettings
from ocusim.cli import main
from ocusim.config import load_config
from ocusim.link_emulator import script_source, session_script
from ocusim.live_photocoagulation import barrage_script
from ocusim.live_slitlamp import LinkSlitLampStage, LiveSlitLamp
from ocusim.loop import Tick
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import open_session, read_session
from ocusim.state import SimState

CARD = slitlamp_description()
ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 5.0


@pytest.fixture(scope="module")
def barrage():
    """The built-in exercise's scripted barrage (the ring of single burns through the lens's mirror, then 3x3
    patterns at other powers and durations)."""
    return barrage_script(default_rig())


def _count(s) -> float:
    """One raw count of channel ``s`` in its unit."""
    return abs(s.range[1] - s.range[0]) / (abs(s.raw[1] - s.raw[0]) - 2 * s.deadband)


def _nearest(positions, v: float) -> float:
    return min(positions, key=lambda p: abs(p - v))


def assert_within_one_count(got: SlitLampSettings, want: SlitLampSettings, where: str) -> None:
    """The host's settings against the script's: the continuous ones within one count of their channel, the
    switches and the pattern exactly, a selector at the card's position nearest the script's value."""
    rest = SlitLampSettings()
    for name, setting in (("slit_lamp_x_mm", "x_mm"), ("slit_lamp_y_mm", "y_mm"), ("slit_lamp_z_mm", "z_mm"),
                          ("mirror_x_rad", "aim_x_rad"), ("mirror_y_rad", "aim_y_rad"),
                          ("slit_width_mm", "slit_width_mm"), ("slit_angle_rad", "slit_angle_rad"),
                          ("laser_spot_um", "laser_spot_um"), ("lens_spin_rad", "lens_spin_rad"),
                          ("laser_power_mw", "laser_power_mw"), ("laser_duration_ms", "laser_duration_ms")):
        assert abs(getattr(got, setting) - getattr(want, setting)) <= _count(CARD.sensor(name)) + 1e-9, \
            (where, setting, getattr(got, setting), getattr(want, setting))
    # the lens's tilt travels as the joystick's two axes: its size and direction within a count of each
    tilt = _count(CARD.sensor("lens_tilt_x_rad")) * math.sqrt(2)
    assert abs(got.lens_latitude_rad - want.lens_latitude_rad) <= tilt + 1e-9, where
    if want.lens_latitude_rad > 0:
        d = (got.lens_longitude_rad - want.lens_longitude_rad + math.pi) % (2 * math.pi) - math.pi
        assert abs(d) <= tilt / want.lens_latitude_rad + 1e-9, (where, got.lens_longitude_rad)
    assert got.fire == want.fire and got.laser_ready == want.laser_ready, where
    assert got.stereo_reduced == want.stereo_reduced, where
    assert (got.pattern_rows, got.pattern_cols) == (want.pattern_rows, want.pattern_cols), where
    assert got.slit_height_mm == _nearest(CARD.sensor("slit_height_mm").positions, want.slit_height_mm), where
    assert got.lamp == _nearest(CARD.sensor("lamp").positions, want.lamp), where
    assert got.magnification == want.magnification, where  # the card's five positions are the lamp's five
    assert want.magnification in MAGNIFICATIONS and rest.magnification in MAGNIFICATIONS


class _Parsed:
    """The link stage's reader over bytes already received: what the parser made of them (the reader's thread's
    work, here one frame at a time so that the stage sees every sample)."""

    def __init__(self, parser: LinkParser):
        self.parser = parser

    def poll(self):
        return self.parser.take()

    def close(self) -> None:
        pass


class _Seen:
    """The link stage's own reader, keeping the last update the stage polled (what it applied)."""

    def __init__(self, reader):
        self.reader, self.last = reader, None

    def poll(self):
        self.last = self.reader.poll()
        return self.last

    def close(self) -> None:
        self.reader.close()


def played_sample_by_sample(emu, port, card, lamp, parser):
    """The emulator's wire (``port``'s bytes, ``emu.sent_log``), frame by frame through the host's ``parser`` and a
    link stage driving ``lamp``: after each sensor packet is applied, the time the card sampled it (j / sensor_hz:
    its µs stamp rounds that)."""
    stage = LinkSlitLampStage(lamp, None, card)
    stage.reader = _Parsed(parser)
    sim = SimState()
    hz = card.settings.sensor_hz
    for k, body in enumerate(b for b in bytes(port.data).split(b"\x00") if b):
        parser.feed(b"\x00" + body + b"\x00", float(k))
        _, msg = emu.sent_log[k]
        stage.run(Tick(k, 0.0, k, 1e-3), sim)
        if isinstance(msg, SensorPacket):
            yield round(msg.t_us * 1e-6 * hz) / hz


def test_the_card_plays_the_barrage_and_the_host_reads_it_sample_by_sample(barrage):
    """Every sample of the whole barrage, through the wire's bytes, the host's parser and its link stage: the lamp
    holds the script's settings at that sample's time within one count (the pedal's edges at the first sample at or
    after the script's: within one sensor tick)."""
    port = MemoryPort()
    emu = Emulator(script_source(barrage, CARD), port, CARD, realtime=False, keep_log=True)
    report = emu.run()
    assert report.sent["sensors"] == int((barrage.end_s + 1.0) * CARD.settings.sensor_hz) + 1
    lamp = LiveSlitLamp(SlitLampSettings(laser_power_mw=100.0, laser_duration_ms=300.0), "link")
    samples = edges = 0
    fire = False
    for t in played_sample_by_sample(emu, port, CARD, lamp, LinkParser(CARD, 0)):
        assert_within_one_count(lamp.settings, barrage.at(t), f"sample at {t:.3f} s")
        if lamp.settings.fire != fire:
            fire = lamp.settings.fire
            edges += 1
            # the script's edge lies within one sensor tick before the sample that carried it
            ts = [kf.t for kf in barrage.keyframes if kf.settings.fire == fire and kf.t <= t + 1e-9]
            assert 0 <= t - ts[-1] < 1.0 / CARD.settings.sensor_hz + 1e-9
        samples += 1
    assert samples == report.sent["sensors"]
    presses = sum(1 for a, b in zip(barrage.keyframes, barrage.keyframes[1:], strict=False)
                  if b.settings.fire and not a.settings.fire)
    assert edges == 2 * presses and presses > 20
    assert {(kf.settings.pattern_rows, kf.settings.laser_duration_ms) for kf in barrage.keyframes} >= {(3, 20.0),
                                                                                                       (1, 150.0)}
    assert any(kf.settings.stereo_reduced for kf in barrage.keyframes)  # through the mirror: the variator on


def test_the_stereo_variator_and_the_ready_key_travel_as_the_card_s_latching_switches():
    """A script that turns the microscope's stereo variator on and off and puts the laser in standby and back,
    through the card's wire and the host's link stage sample by sample: the lamp holds the script's state at every
    sample, the first included, where the host had the other state of each (neither is a window key with a link,
    so only the card can set them)."""
    from ocusim.stages.slitlamp import Keyframe, SlitLampScript

    s0 = SlitLampSettings()
    keys = [Keyframe(0.0, s0), Keyframe(0.2, s0.replace(stereo_reduced=True)),
            Keyframe(0.5, s0.replace(stereo_reduced=True, laser_ready=False)),
            Keyframe(0.8, s0.replace(laser_ready=False)), Keyframe(1.1, s0)]
    script = SlitLampScript(keys)
    port = MemoryPort()
    emu = Emulator(script_source(script, CARD), port, CARD, realtime=False, keep_log=True)
    emu.run()
    lamp = LiveSlitLamp(SlitLampSettings(laser_ready=False, stereo_reduced=True), "link")  # not the card's state
    seen = set()
    for t in played_sample_by_sample(emu, port, CARD, lamp, LinkParser(CARD, 0)):
        want = script.at(t)
        got = lamp.settings
        assert (got.stereo_reduced, got.laser_ready) == (want.stereo_reduced, want.laser_ready), t
        seen.add((got.stereo_reduced, got.laser_ready))
    assert seen == {(False, True), (True, True), (True, False), (False, False)}


def test_over_a_pty_with_faults_no_corrupt_setting_reaches_the_lamp(barrage):
    """The card over a real pty pair with every kind of frame fault, read by the link stage's own reader: after
    every poll whose switch changes were all played the lamp holds the script's settings at the time of the last
    sample that changed them (within one count); every loss is counted exactly (against the injector's log)."""
    port = PtyPort(write_wait_s=10.0)
    lamp = LiveSlitLamp(SlitLampSettings(), "link")
    stage = LinkSlitLampStage(lamp, port.url, CARD)
    sim = SimState()
    stage.open(sim)
    faults = "drop=0.05,dup=0.05,flip=0.05:3,truncate=0.03,garbage=0.05:64,reorder=0.05:3,burst=0.005:300"
    handle = start_emulator(script_source(barrage, CARD, duration_s=2.2), parse_faults(faults), seed=7,
                            description=CARD, keep_log=True, port=port)
    reader = stage.reader
    stage.reader = seen_by_stage = _Seen(reader)
    last_t = None
    polls = k = 0
    done = False
    try:
        while not done:
            done = not handle.running and reader.stats.bytes >= len(handle.emulator.wire)
            stage.run(Tick(k, k * 1e-3, k, 1e-3), sim)
            k += 1
            changed = [v.t for v in seen_by_stage.last.sensors.values()]
            if changed:  # the card samples at j / hz (its µs stamp rounds that)
                hz = CARD.settings.sensor_hz
                last_t = max([last_t or 0.0, *(round(t * hz) / hz for t in changed)])
            if last_t is not None and stage.pending == 0:  # the pedal's and interrupters' changes all played
                assert_within_one_count(lamp.settings, barrage.at(last_t), f"poll {polls} (sample {last_t:.3f} s)")
                polls += 1
            time.sleep(0.004)
    finally:
        handle.thread.join(10.0)
        stage.close()
        port.close()
    emu = handle.emulator
    st = reader.stats
    inj = emu.injector
    assert sum(inj.counts.values()) > 20, inj.counts
    order = [d.seq for d in inj.deliveries if d.intact]
    seen: set[int] = set()
    repeated = 0
    for s in order:
        repeated += s in seen
        seen.add(s)
    lost = sum(1 for s in range(order[0], max(order) + 1) if s not in seen)
    assert (st.frames_ok, st.lost, st.repeated) == (len(seen), lost, repeated)
    assert polls > 200 and last_t >= 2.0
    # the run's events carry the link's losses
    kinds = {e.kind for e in sim.events.events}
    assert "device_hello" in kinds


class SchedulerProbe:
    """How long the scheduler held a thread past its wake-up time while something ran beside it (the machine's
    load, measured, not guessed): a thread sleeping ``period_s`` over and over, its worst lateness, s."""

    def __init__(self, period_s: float = 0.002):
        import threading

        self.period_s, self.worst_s = period_s, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scheduler probe", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(self.period_s)
            self.worst_s = max(self.worst_s, time.monotonic() - t - self.period_s)

    def __enter__(self) -> SchedulerProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


@pytest.fixture(scope="module")
def emulated(tmp_path_factory):
    """``ocusim run --mode photocoagulation --emulate --duration 5 --no-render`` in a process of its own: the
    session, the run's summary, and the scheduler's worst hold on a thread of this process meanwhile, s."""
    session = tmp_path_factory.mktemp("emulate") / "S.mcap"
    with SchedulerProbe() as probe:
        p = subprocess.run([sys.executable, "-m", "ocusim", "run", "--mode", "photocoagulation", "--emulate",
                            "--duration", str(DURATION_S), "--no-render", "--session", str(session), "--json",
                            "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return session, json.loads(p.stdout), probe.worst_s


def _shots(events) -> list:
    return [e for e in events if e["kind"] == "laser_shot"]


class _Polls:
    """A reader whose polls are given: tick k's poll is ``updates.get(k)`` (else nothing new)."""

    def __init__(self, updates: dict):
        self.updates, self.k = updates, -1

    def poll(self):
        from mechanical.link import LinkUpdate

        self.k += 1
        return self.updates.get(self.k, LinkUpdate())

    def close(self) -> None:
        pass


def _switch_values(card, name: str, changes) -> list:
    from mechanical.link import SensorValue

    s = card.sensor(name)
    return [SensorValue(name, s.channel, s.raw[1] if on else s.raw[0], on, "", "", t, 0.0) for t, on in changes]


@pytest.mark.parametrize("case", ["standby_after_the_press", "ready_after_the_press"])
def test_a_latch_that_came_after_a_press_in_one_poll_waits_for_it(case):
    """The card presses the pedal at 100 ms, lets go at 150 ms and turns the ready key at 160 ms, and a stalled
    loop polls all of it at once: the press fires in the state the key had when it was pressed (ready, or
    standby), and the key turns only once the release has played (it was applied at once before: a real shot
    became the aiming beam's, or a press in standby burned)."""
    from mechanical.link import LinkUpdate

    ready_first = case == "standby_after_the_press"
    start = {name: _switch_values(CARD, name, [(0.0, on)])
             for name, on in (("laser_fire", False), ("laser_ready", ready_first), ("stereo_reduced", False))}
    burst = {"laser_fire": _switch_values(CARD, "laser_fire", [(0.10, True), (0.15, False)]),
             "laser_ready": _switch_values(CARD, "laser_ready", [(0.16, not ready_first)])}
    lamp = LiveSlitLamp(SlitLampSettings(), "link")
    stage = LinkSlitLampStage(lamp, None, CARD)
    stage.reader = _Polls({0: LinkUpdate(switches=start), 5: LinkUpdate(switches=burst)})
    sim = SimState()
    seen = []
    for k in range(200):
        stage.run(Tick(k, k * 1e-3, k, 1e-3), sim)
        seen.append((lamp.settings.fire, lamp.settings.laser_ready))
    pressed = [ready for fire, ready in seen if fire]
    assert pressed and set(pressed) == {ready_first}  # fired in the key's state at the press
    turned = next(k for k, (_, ready) in enumerate(seen) if k > 5 and ready != ready_first)
    released = next(k for k in range(6, len(seen)) if not seen[k][0] and seen[k - 1][0])
    assert turned >= released and seen[-1] == (False, not ready_first)


def test_an_emulated_run_fires_the_scripted_barrage_s_shots_and_replays_equal(emulated, barrage):
    """The live run over the emulator fires the scripted barrage as the mode running the script itself does
    (:func:`assert_fires_the_barrage`), and its session replays equal."""
    session, summary, held_s = emulated
    assert_fires_the_barrage(session, summary, held_s, barrage, CARD)


def assert_fires_the_barrage(session: Path, summary: dict, held_s: float, barrage, card) -> None:
    """The shots of a live run over the emulator (its ``session`` and ``summary``; ``card`` the link's description)
    against the mode running the same script itself (no link, not paced): the same count, each through the same
    view, at the same place on the retina within 0.05 mm (a quarter of the 200 µm spot: the card's counts and the
    patient's eye moving during the link's delay), each at most one sensor tick and 50 ms after the script's (the
    pty, the reader and the loop), or by as much more as the scheduler can hold the press's four hops (the run's
    start to the emulator, the card's paced write, the reader's thread, the loop's tick) on this machine now
    (``held_s``, measured beside the run), and no earlier than one sensor tick before it, or by as much more as the
    loop fell behind the wall clock or gave time up (a loop behind the card's clock applies a press at an earlier
    tick of its own); the session replays equal."""
    from ocusim.laser_exercise import load_exercise
    from ocusim.modes.photocoagulation import build
    from ocusim.session import Session

    assert summary["inputs"]["devices"] == ["emulate"] and summary["inputs"]["moves"] > 10
    assert any(n.startswith("emulator: ") for n in summary["notes"])
    sf = read_session(session)
    assert sf.problem is None and sf.stamp["inputs"] == "emulate"
    live = _shots(sf.topic(EVENTS_TOPIC))

    rig = default_rig()
    run = build(load_config(None), load_exercise(None, rig.eye_radius_mm, rig.eye_center_mm), barrage, None,
                rig=rig, end_s=DURATION_S)
    Session(run.loop, run.sim, paced=False, mode="photocoagulation", source="script").run(DURATION_S)
    ref = [{"t": e.t, "data": e.data} for e in run.sim.events.events if e.kind == "laser_shot"]

    assert len(live) == len(ref) >= 5
    tick = 1.0 / card.settings.sensor_hz
    early = tick + summary["worst_behind_s"] + summary["set_back_s"]
    late = tick + 0.05 + 4 * held_s
    for a, b in zip(live, ref, strict=True):
        assert -early - 1e-9 <= a["t"] - b["t"] <= late, (a["t"], b["t"], early, late)
        assert a["data"]["view"] == b["data"]["view"] and a["data"]["pattern"] == b["data"]["pattern"]
        assert a["data"]["duration_ms"] == b["data"]["duration_ms"]
        assert a["data"]["power_mw"] == b["data"]["power_mw"]
        assert np.linalg.norm(np.subtract(a["data"]["position_mm"], b["data"]["position_mm"])) < 0.05
    assert main(["session", "replay", str(session), "--check"]) == 0


def test_hw_emulate_plays_a_recorded_session_s_settings(emulated):
    """``ocusim hw emulate --mode photocoagulation --source S.mcap`` over a pty (a subprocess), read by the link
    stage: the lamp ends on the session's settings at the time played (within one count)."""
    from ocusim.commands.hw import spawn_emulator

    session, _, _ = emulated
    script, end = session_script(session)
    assert end == pytest.approx(DURATION_S, abs=2e-3)
    proc = spawn_emulator(["--mode", "photocoagulation", "--source", str(session), "--duration", "1.5"])
    lamp = LiveSlitLamp(SlitLampSettings(), "link")
    stage = LinkSlitLampStage(lamp, proc.url, CARD)
    sim = SimState()
    try:
        stage.open(sim)
        t0 = time.monotonic()
        k = 0
        while proc.process.poll() is None and time.monotonic() - t0 < 30.0:
            stage.run(Tick(k, 0.0, k, 1e-3), sim)
            k += 1
            time.sleep(0.005)
        stage.run(Tick(k, 0.0, k, 1e-3), sim)
        last = max(v.t for v in stage.reader.sensors().values())
    finally:
        stage.close()
        code = proc.stop()
    assert code == 0
    assert last <= 1.5 + 1e-6  # the last sample that changed a channel; the card played to 1.5 s
    assert_within_one_count(lamp.settings, script.at(1.5), "the end")
    assert stage.moves >= 3


def _hw(capsys, *argv) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["hw", "emulate", *[str(a) for a in argv]])
    return code, capsys.readouterr().err


def test_bad_input_is_one_line(capsys, tmp_path):
    vit = tmp_path / "vitrectomy.mcap"
    w = open_session(vit, default_rig(), {"mode": "vitrectomy"}, "")
    w.close()
    code, err = _hw(capsys, "--mode", "photocoagulation", "--link", "pty", "--source", vit)
    assert code == 1 and err.count("\n") == 1
    assert f"--source {vit}: a vitrectomy session" in err and "/slitlamp/settings" in err
    notmcap = tmp_path / "notes.mcap"
    notmcap.write_text("not a session\n")
    code, err = _hw(capsys, "--mode", "photocoagulation", "--link", "pty", "--source", notmcap)
    assert code == 1 and err.count("\n") == 1 and str(notmcap) in err
    for argv, want in (
            (["--mode", "photocoagulation", "--script", "--source", vit], "--script with --source"),
            (["--mode", "photocoagulation", "--maneuver", "peel"], "--maneuver with --mode photocoagulation"),
            (["--mode", "photocoagulation", "--stream", vit], "--stream with --mode photocoagulation"),
            (["--mode", "photocoagulation", "--exercise", vit, "--source", vit], "--exercise with --source"),
            (["--script"], "--script: only with --mode photocoagulation"),
            (["--source", vit], "--source: only with --mode photocoagulation"),
            (["--mode", "photocoagulation", "--source", tmp_path / "none.mcap"], "no such file"),
    ):
        code, err = _hw(capsys, "--link", "pty", *argv)
        assert code in (1, 2) and err.count("\n") == 1 and want in err, (argv, err)
    capsys.readouterr()
    session = tmp_path / "s.mcap"
    code = main(["run", "--mode", "photocoagulation", "--emulate", "--script", "--no-render", "--duration", "1",
                 "--session", str(session)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--script with --emulate" in err and not session.exists()
    code = main(["run", "--mode", "photocoagulation", "--emulate", "--faults", "drop=2", "--no-render",
                 "--duration", "1", "--session", str(session)])
    err = capsys.readouterr().err
    assert code != 0 and err.count("\n") == 1 and "drop" in err and not session.exists()


def test_settings_no_card_carries_are_named():
    """What the script changes and the card has no channel for: on the built-in card only the pattern's spacing (on
    no card); on a card without its last six channels (link.toml before them) also the lens's spin, the pattern, the
    laser's power, duration and ready key and the microscope's stereo variator."""
    from mechanical.link import load_link_description
    from ocusim.link_emulator import not_carried
    from ocusim.stages.slitlamp import Keyframe, SlitLampScript

    s0 = SlitLampSettings()
    s1 = s0.replace(laser_ready=False, pattern_spacing=0.5, lens_spin_rad=1.0, pattern_rows=3, pattern_cols=3,
                    laser_duration_ms=20.0, laser_power_mw=300.0, x_mm=2.0, fire=True, stereo_reduced=True)
    script = SlitLampScript([Keyframe(0.0, s0), Keyframe(1.0, s1)])
    assert not_carried(script, CARD) == ["pattern_spacing"]
    old = load_link_description(ROOT / "tests" / "mechanical" / "link" / "data" / "link_21_channels.toml")
    assert not_carried(script, old) == ["laser_duration_ms", "laser_power_mw", "laser_ready", "lens_spin_rad",
                                        "pattern_cols", "pattern_rows", "pattern_spacing", "stereo_reduced"]


def test_an_emulator_that_cannot_start_says_why_in_one_line(tmp_path):
    """The run's emulator process given an exercise it cannot read: the run's error names it (one line)."""
    from types import SimpleNamespace

    from ocusim.errors import StageError
    from ocusim.live_photocoagulation import SlitLampEmulator

    bad = tmp_path / "exercise.toml"
    bad.write_text("name = [\n")
    emu = SlitLampEmulator(load_config(None),
                           SimpleNamespace(faults="", duration_s=1.0, exercise_file=bad, link_config=None))
    with pytest.raises(StageError, match=r"^the slit lamp's emulator did not start: ConfigError: .*exercise.toml") as e:
        emu.url()
    assert "\n" not in str(e.value)
    emu.close()
