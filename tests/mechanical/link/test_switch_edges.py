"""A switch's every change between two takes (``LinkUpdate.switches``, ``mechanical.link.parser``) and their
playing at the host's ticks (``mechanical.link.sensors.SwitchTimeline``), against the samples the test sent: each
change of a switch's value once, in the card's order, with its sample's time; a raw value that moves without crossing
the switch's middle is no change; a lost or repeated frame takes nothing it did not carry."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mechanical.link import LinkParser, SensorPacket, SensorValue, slitlamp_description
from mechanical.link.framing import encode_frame
from mechanical.link.protocol import encode
from mechanical.link.sensors import SwitchTimeline

CARD = slitlamp_description()
FIRE = CARD.sensor("laser_fire")
UP = CARD.sensor("laser_power_up")
POT = CARD.sensor("slit_lamp_x_mm")


def frame(j: int, raw: dict[int, int]) -> bytes:
    typ, payload = encode(SensorPacket(1000 * (j + 1), raw))
    return encode_frame(typ, 1, j, payload)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4095), st.integers(0, 4095), st.integers(0, 4095)), min_size=1,
                max_size=60),
       st.sets(st.integers(0, 60), max_size=10), st.sets(st.integers(0, 59), max_size=6))
def test_every_change_of_a_switch_is_handed_on_once_in_order(samples, takes, lost):
    """Raw values anywhere on the 12-bit span (a switch reads pressed nearer ``raw[1]``), takes after random
    samples, some frames never sent: the switches' changes over all takes are those of the samples sent, with their
    samples' times; the potentiometer is never a switch."""
    parser = LinkParser(CARD, 0)
    ups = []
    sent = []
    for j, (fire, up, pot) in enumerate(samples):
        if j not in lost:
            parser.feed(frame(j, {FIRE.channel: fire, UP.channel: up, POT.channel: pot}), float(j))
            sent.append((j, fire, up))
        if j in takes:
            ups.append(parser.take())
    ups.append(parser.take())
    for name, s, col in (("laser_fire", FIRE, 1), ("laser_power_up", UP, 2)):
        want, last = [], None
        for row in sent:
            on = abs(row[col] - s.raw[1]) < abs(row[col] - s.raw[0])  # the module's rule, written out
            if on is not last:
                want.append((round(1e-3 * (row[0] + 1), 9), on, float(row[0])))
                last = on
        got = [(round(v.t, 9), v.value, v.arrival_s) for u in ups for v in u.switches.get(name, [])]
        assert got == want
    assert all(POT.name not in u.switches for u in ups)
    got_seq = [row[0] for row in sent]
    assert parser.snapshot().lost == (sum(1 for j in lost if got_seq and got_seq[0] < j < got_seq[-1]))


def test_a_repeated_frame_is_no_second_press():
    parser = LinkParser(CARD, 0)
    f = frame(0, {FIRE.channel: FIRE.raw[1]})
    parser.feed(f, 0.0)
    parser.feed(f, 1.0)  # the same sequence number again: a repeat, dropped
    parser.feed(frame(1, {FIRE.channel: FIRE.raw[1] - 5}), 2.0)  # noise on the pressed switch: no change
    got = parser.take().switches["laser_fire"]
    assert [(v.value, v.arrival_s) for v in got] == [(True, 0.0)]
    assert parser.snapshot().repeated == 1
    assert parser.take().switches == {}


def _value(on: bool, t: float) -> SensorValue:
    return SensorValue("laser_fire", 17, 4095 if on else 0, on, "", "laser_fire", t, 0.0)


def test_the_timeline_keeps_the_card_s_spacing_and_holds_each_value_a_tick():
    """Changes at device 10.000, 10.0035, 10.0038 and 10.030 s received together at host 2.0 s, ticks of 1 ms:
    taken at the ticks of 2.000, 2.004, 2.005 (the two due by 2.004 a tick apart) and 2.030 s; a device clock that
    went back is due at once."""
    tl = SwitchTimeline()
    tl.add([_value(True, 10.0), _value(False, 10.0035), _value(True, 10.0038), _value(False, 10.030)], 2.0)
    taken = []
    for k in range(40):
        now = 2.0 + k * 1e-3
        v = tl.take(now)
        if v is not None:
            taken.append((k, v.value))
    assert taken == [(0, True), (4, False), (5, True), (30, False)]
    assert tl.pending == 0
    tl.add([_value(True, 1.0)], 5.0)  # the device restarted: its clock is behind the run's anchor, which is gone
    assert tl.take(5.0).value is True
    tl.add([_value(True, 1.5)], 6.0)  # the same value again: no change
    assert tl.take(6.0) is None and tl.value is True


def test_the_cap_is_a_poll_s_worth_of_the_card_s_samples_at_the_slowest_tick():
    """ceil(sensor_hz * slowest_tick_s) + 1, worked by hand: the built-in card (500 Hz, 1 s) keeps 501; a card
    that sends nothing keeps 2 (the change taken next and the newest)."""
    from mechanical.link import SLOWEST_TICK_S, switch_pending_cap

    assert SLOWEST_TICK_S == 1.0 and CARD.settings.sensor_hz == 500.0
    assert switch_pending_cap(500.0) == 501 and SwitchTimeline().cap == 501
    assert switch_pending_cap(10000.0, 0.25) == 2501
    assert switch_pending_cap(333.0, 0.01) == 5  # 3.33 up to 4, and one
    assert switch_pending_cap(0.0) == 2


@settings(max_examples=150, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=120),
       st.lists(st.integers(1, 8), min_size=1, max_size=40),
       st.lists(st.integers(0, 6), min_size=1, max_size=40),
       st.sampled_from([0.0, 3.0, 20.0, 500.0]))
def test_any_flood_ends_at_the_last_change_and_every_change_is_taken_or_dropped(values, polls, gaps, sensor_hz):
    """Any values (repeats and all: ``add`` is given whatever the parser handed on), sampled 2 ms apart, added in
    polls of random sizes with random numbers of 1 ms ticks between polls, then ticks until nothing is pending: the
    switch ends at the last value sent; ``taken + dropped`` is the number sent; each poll drops exactly what would
    not fit under the cap, so a flood that never outgrew it loses nothing; the changes handed on are sent ones, in
    the order sent, each to the other value."""
    tl = SwitchTimeline(sensor_hz, 0.1)  # caps of 2, 2, 3 and 51
    sent = [_value(on, 10.0 + 2e-3 * j) for j, on in enumerate(values)]
    out: list[SensorValue] = []
    now, j, k, dropped = 0.0, 0, 0, 0
    while j < len(sent):
        n = min(polls[k % len(polls)], len(sent) - j)
        waiting = tl.pending
        tl.add(sent[j:j + n], now)
        j += n
        dropped += max(0, waiting + n - tl.cap)
        assert tl.dropped == dropped and tl.pending == min(tl.cap, waiting + n)
        for _ in range(gaps[k % len(gaps)]):
            v = tl.take(now)
            if v is not None:
                out.append(v)
            now += 1e-3
        k += 1
    while tl.pending:
        v = tl.take(now)
        if v is not None:
            out.append(v)
        now += 1e-3
    assert tl.value is values[-1]
    assert tl.taken + tl.dropped == tl.added == len(sent)
    index = [next(i for i, s in enumerate(sent) if s is v) for v in out]
    assert index == sorted(set(index))
    assert all(a.value is not b.value for a, b in zip(out, out[1:], strict=False))
    if tl.dropped == 0:  # nothing lost: every change of value the samples made, each once
        want = [s for a, s in zip([None, *sent], sent, strict=False) if a is None or s.value is not a.value]
        assert [(v.t, v.value) for v in out] == [(s.t, s.value) for s in want]


def test_a_loop_that_stops_polling_keeps_the_newest_changes_of_a_switch():
    """1200 samples, the pedal changing at each, fed with no take between: the take hands on the newest 501 (the
    cap of the card's 500 Hz), in order, ending at the value sent last; the 699 older ones are counted; a change
    after the take is handed on at the next."""
    from mechanical.link import switch_pending_cap

    cap = switch_pending_cap(CARD.settings.sensor_hz)
    parser = LinkParser(CARD, 0)
    n = 1200
    for j in range(n):
        parser.feed(frame(j, {FIRE.channel: FIRE.raw[1] if j % 2 == 0 else FIRE.raw[0]}), float(j))
    up = parser.take()
    got = up.switches["laser_fire"]
    assert [(round(v.t, 9), v.value) for v in got] == [(round(1e-3 * (j + 1), 9), j % 2 == 0)
                                                       for j in range(n - cap, n)]
    assert parser.snapshot().switch_changes_unread == n - cap and cap == 501
    assert up.switches_unread == {"laser_fire": n - cap}  # said per switch, in the poll that follows the loss
    # a timeline given the poll counts them received and dropped: every change the device sent accounted for
    tl = SwitchTimeline(CARD.settings.sensor_hz)
    tl.add(got, 0.0, up.switches_unread["laser_fire"])
    assert tl.added == n and tl.dropped == n - cap and tl.pending == cap
    with pytest.raises(ValueError, match="unread"):
        tl.add([], 0.0, -1)
    parser.feed(frame(n, {FIRE.channel: FIRE.raw[1]}), float(n))  # the last sent (j = 1199) was a release
    up = parser.take()
    assert [v.value for v in up.switches["laser_fire"]] == [True] and up.switches_unread == {}
