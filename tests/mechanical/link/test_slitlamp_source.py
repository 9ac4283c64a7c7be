"""The slit lamp's sensor card as the emulator plays it (``mechanical.link.slitlamp_source``): every channel sampled at
the card's rate, each raw value read back by the host's calibration within one 12-bit count of the value the card
was given (the test's own functions of time, out of range and on the ends included); the built-in card with the
whole slit lamp, and a description made before its last four channels completed from it; over a real
pseudo-terminal pair with the fault injector, every value the reader hands on is one that was sent for that sample,
and every loss is counted exactly (against the injector's log)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mechanical.link import (
    EMULATED_CHANNELS,
    Emulator,
    LinkDescriptionError,
    LinkReader,
    MemoryPort,
    PtyPort,
    SensorPacket,
    load_link_description,
    parse_faults,
    slitlamp_card_source,
    slitlamp_description,
    start_emulator,
)
from mechanical.link.sensors import parse_link_description

from .test_link_pty import expected_counts

BUILTIN = load_link_description()
CARD = slitlamp_description()
OLD_DESCRIPTION = Path(__file__).parent / "data" / "link_21_channels.toml"  # link.toml at commit 810e1dc


def step(s) -> float:
    """One raw count in the channel's physical unit (a joystick's deadband takes counts out of its span)."""
    span = abs(s.raw[1] - s.raw[0]) - 2 * s.deadband
    return abs(s.range[1] - s.range[0]) / span


def wanted(s, t: float):
    """The value the test drives channel ``s`` with at ``t``: beyond both ends of the range, on its middle, every
    position of a selector, a switch toggling (independent of the code under test: functions of time)."""
    if s.kind == "switch":
        return math.sin(7.0 * t + s.channel) > 0.0
    if s.kind == "selector":
        return s.positions[(int(round(t * 1000)) // 20 + s.channel) % len(s.positions)]  # a new one every 20 ms
    lo, hi = s.range
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    return mid + 1.2 * half * math.sin(2 * math.pi * (0.9 + 0.1 * s.channel) * t)


def expected(s, v):
    """What the host must read back: a switch and a selector exactly, a number clamped to the range."""
    if s.kind in ("switch", "selector"):
        return v
    return min(max(v, min(s.range)), max(s.range))


def test_the_built_in_card_carries_the_whole_slit_lamp():
    """The lens joystick's third axis (its spin), the pattern selector, the laser's power and duration knobs, the
    stereo variator and the ready key are the built-in card's, each spanning its setting's range
    (``mechanical.slitlamp.SlitLampSettings``)."""
    import dataclasses

    from mechanical.slitlamp import SlitLampSettings

    assert CARD == BUILTIN  # nothing to add to the built-in card
    assert {BUILTIN.sensor(n).channel for n in EMULATED_CHANNELS} == {18, 19, 23, 24, 25, 26}
    assert len({s.channel for s in BUILTIN.sensors}) == len(BUILTIN.sensors) == 27
    ranges = {f.name: f.metadata.get("range") for f in dataclasses.fields(SlitLampSettings)}
    # the stereo variator and the ready key: latching switches named as the settings they set
    for name in ("stereo_reduced", "laser_ready"):
        assert BUILTIN.sensor(name).kind == "switch" and name in ranges
    for name in ("lens_spin_rad", "laser_power_mw", "laser_duration_ms"):
        assert BUILTIN.sensor(name).range == (ranges[name].lo, ranges[name].hi), name
    rows = ranges["pattern_rows"]
    assert BUILTIN.sensor("pattern").positions == tuple(float(n) for n in range(rows.lo, rows.hi + 1))
    # whole milliseconds and half milliwatts travel exactly
    dur, power = CARD.sensor("laser_duration_ms"), CARD.sensor("laser_power_mw")
    for ms in (10.0, 20.0, 150.0, 3000.0):
        assert dur.to_physical(dur.to_raw(ms)) == ms
    for mw in (50.0, 300.0, 660.0, 2000.0):
        assert power.to_physical(power.to_raw(mw)) == mw


def test_a_description_made_before_the_slit_lamp_s_last_channels_is_completed_from_the_built_in_one():
    """The built-in description as it was at commit 810e1dc (21 channels; the emulator added the four, and the two
    latching switches came later): as one's own ``--link-config`` it still reads, and for the slit lamp it gains
    the built-in card's six channels, after its own, as the built-in card has them; its 21 channels are the
    built-in card's, unchanged."""
    old = load_link_description(OLD_DESCRIPTION)
    assert len(old.sensors) == 21 and not {s.name for s in old.sensors} & set(EMULATED_CHANNELS)
    card = slitlamp_description(old)
    assert [s.name for s in card.sensors] == [s.name for s in old.sensors] + list(EMULATED_CHANNELS)
    assert card.sensors[21:] == tuple(BUILTIN.sensor(n) for n in EMULATED_CHANNELS)
    assert card.source == f"{OLD_DESCRIPTION} + the built-in card's {', '.join(EMULATED_CHANNELS)}"
    assert card.sensors == BUILTIN.sensors and card.settings == BUILTIN.settings
    assert slitlamp_description(card) is card  # one that has them is kept as it is


def test_a_channel_number_taken_by_another_sensor_is_a_clear_error():
    base = parse_link_description('[[sensors]]\nname = "knob"\nchannel = 18\nkind = "potentiometer"\n'
                                  'raw = [0, 4095]\nrange = [0.0, 1.0]\n', "rig.toml")
    with pytest.raises(LinkDescriptionError, match=r"^rig.toml: \[\[sensors\]\] 'knob' channel = 18: the slit "
                                                   r"lamp's 'lens_spin_rad' \(the built-in card's\) needs that "
                                                   r"channel; give 'knob' another$"):
        slitlamp_description(base)


def test_every_sample_reads_back_within_one_count_of_its_value():
    hz = CARD.settings.sensor_hz
    src = slitlamp_card_source(lambda t: {s.name: wanted(s, t) for s in CARD.sensors}, CARD, duration_s=2.0)
    assert src.n_cameras == 0 and src.sensor_hz == hz
    times = []
    for tick in src.ticks:
        (p,) = tick.messages
        assert isinstance(p, SensorPacket) and p.t_us == tick.t_us
        t = p.t_us * 1e-6
        times.append(t)
        assert sorted(p.raw) == sorted(s.channel for s in CARD.sensors)
        for s in CARD.sensors:
            raw = p.raw[s.channel]
            assert 0 <= raw <= 4095
            got, want = s.to_physical(raw), expected(s, wanted(s, t))
            if s.kind in ("switch", "selector"):
                assert got == want, (s.name, t)
            else:
                assert abs(got - want) <= step(s) + 1e-9, (s.name, t, got, want)
    assert times == pytest.approx([j / hz for j in range(int(2.0 * hz) + 1)], abs=1e-6)


def test_channels_left_out_send_their_rest_and_an_unknown_name_is_refused():
    src = slitlamp_card_source(lambda t: {"laser_fire": True}, CARD, duration_s=0.01)
    p = next(iter(src.ticks)).messages[0]
    for s in CARD.sensors:
        want = True if s.name == "laser_fire" else s.rest
        assert s.to_physical(p.raw[s.channel]) == pytest.approx(want, abs=step(s) if s.kind not in (
            "switch", "selector") else 0)
    bad = slitlamp_card_source(lambda t: {"laser_fyre": True}, CARD, duration_s=0.01)
    with pytest.raises(LinkDescriptionError, match="no channel for laser_fyre"):
        next(iter(bad.ticks))
    nan = slitlamp_card_source(lambda t: {"slit_lamp_x_mm": float("nan")}, CARD, duration_s=0.01)
    with pytest.raises(LinkDescriptionError, match="slit_lamp_x_mm = nan"):
        next(iter(nan.ticks))


def test_the_emulator_adds_its_hello_and_heartbeat_to_the_card():
    port = MemoryPort()
    src = slitlamp_card_source(lambda t: {"laser_fire": t > 0.5}, CARD, duration_s=1.0)
    report = Emulator(src, port, CARD, realtime=False).run()
    hz, hb = CARD.settings.sensor_hz, CARD.settings.heartbeat_hz
    assert report.sent == {"hello": 1, "heartbeat": int(hb) + 1, "sensors": int(hz) + 1}


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31), st.sampled_from([
    "drop=0.05,dup=0.05,flip=0.05,truncate=0.03,garbage=0.05,reorder=0.05,burst=0.005:300",
    "flip=0.3:3,garbage=0.2:100", "reorder=0.3:5,dup=0.2,drop=0.2",
]))
def test_faults_over_a_pty_no_corrupt_value_and_losses_counted_exactly(seed, faults):
    port = PtyPort(write_wait_s=10.0)  # never overflow: the accounting below is exact
    reader = LinkReader(port.url, CARD, n_cameras=0).open()
    src = slitlamp_card_source(lambda t: {s.name: wanted(s, t) for s in CARD.sensors}, CARD, duration_s=0.6)
    time.sleep(0.05)
    handle = start_emulator(src, parse_faults(faults), seed=seed, description=CARD, keep_log=True, port=port)
    emu = handle.emulator
    ups = []
    while handle.running:  # the host polls while the card sends, at its real rate
        ups.append(reader.poll())
        time.sleep(0.005)
    handle.thread.join()
    report = emu.report
    t0 = time.monotonic()
    while reader.stats.bytes < len(emu.wire) and time.monotonic() - t0 < 10.0:
        ups.append(reader.poll())
        time.sleep(0.005)
    time.sleep(0.1)
    ups.append(reader.poll())
    reader.close()
    ups.append(reader.poll())
    port.close()
    st_ = reader.stats
    assert "overflow" not in report.not_sent and st_.bytes == len(emu.wire)
    order = [d.seq for d in emu.injector.deliveries if d.intact]
    exp = expected_counts(order)
    assert {k: getattr(st_, k) for k in exp} == exp, emu.injector.counts
    assert st_.malformed == st_.unsupported == 0
    # every value handed on is the raw value sent in the sample it carries the time of, for that channel
    sent = {m.t_us: m.raw for _, m in emu.sent_log if isinstance(m, SensorPacket)}
    intact_samples = {m.t_us for s in set(order) if isinstance(m := dict(emu.sent_log)[s], SensorPacket)}
    values = 0
    for u in ups:
        for v in u.sensors.values():
            t_us = int(round(v.t * 1e6))
            assert t_us in intact_samples
            assert v.raw == sent[t_us][v.channel]
            assert v.value == CARD.by_channel[v.channel].to_physical(v.raw)
            values += 1
    assert values > 10 * len(CARD.sensors)  # the first sample's every channel, and the changes after it
