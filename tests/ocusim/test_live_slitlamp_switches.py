"""A press that comes and goes between two polls of the link (issue 15): the slit lamp's link stage
(``ocusim.live_slitlamp.LinkSlitLampStage``) plays every change of the pedal (``laser_fire``) and of the power and
duration interrupters, so each press the card sent intact is applied once, in order, as far apart in the run's time
as the card sampled it. The card's samples are written by the test frame by frame (its own encoding of the wire:
``encode_frame`` of a ``SensorPacket``) onto a real pty pair, and the stage polls only once the reader's thread has
taken all of them; property-based, the same samples through the parser in memory with polls at random points of the
stream. What is counted is what ``ocusim.stages.laser.LaserStage`` reads: a shot is the lamp's ``fire`` going true
at a tick, a step one interrupter press's ``POWER_STEP_MW`` / ``DURATION_STEP_MS``."""

from __future__ import annotations

import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mechanical.link import LinkParser, PtyPort, SensorPacket, slitlamp_description
from mechanical.link.framing import encode_frame
from mechanical.link.protocol import encode
from mechanical.slitlamp import SlitLampSettings
from ocusim.live_slitlamp import DURATION_STEP_MS, POWER_STEP_MW, LinkSlitLampStage, LiveSlitLamp
from ocusim.loop import Tick
from ocusim.state import SimState

CARD = slitlamp_description()
FIRE = CARD.sensor("laser_fire")
POWER_UP = CARD.sensor("laser_power_up")
DURATION_DOWN = CARD.sensor("laser_duration_down")
SAMPLE_US = 2000  # the card's 500 Hz
DT = 1e-3  # the physics tick
START = SlitLampSettings(laser_power_mw=100.0, laser_duration_ms=300.0)


def sample_frames(samples: list[tuple[bool, bool, bool]], epoch: int = 3) -> list[bytes]:
    """One sensor frame a sample (pedal, power up, duration down: pressed or not), 2 ms apart from t = 2 ms; the
    switches' raw values as the card wires them (``raw[1]`` pressed), a potentiometer beside them that never moves."""
    out = []
    for j, (fire, up, down) in enumerate(samples):
        raw = {FIRE.channel: FIRE.raw[1] if fire else FIRE.raw[0],
               POWER_UP.channel: POWER_UP.raw[1] if up else POWER_UP.raw[0],
               DURATION_DOWN.channel: DURATION_DOWN.raw[1] if down else DURATION_DOWN.raw[0], 0: 2048}
        typ, payload = encode(SensorPacket((j + 1) * SAMPLE_US, raw))
        out.append(encode_frame(typ, epoch, j, payload))
    return out


def presses(values: list[bool]) -> int:
    """Rising edges from rest (released)."""
    return sum(1 for a, b in zip([False, *values], values, strict=False) if b and not a)


class Ticks:
    """The stage run tick by tick on the run's clock; the lamp's settings after each tick."""

    def __init__(self, stage: LinkSlitLampStage):
        self.stage, self.k, self.sim = stage, 0, SimState()
        self.seen: list[SlitLampSettings] = []

    def run(self, n: int) -> None:
        for _ in range(n):
            self.stage.run(Tick(self.k, self.k * DT, self.k, DT), self.sim)
            self.seen.append(self.stage.lamp.settings)
            self.k += 1

    def shots(self) -> int:
        return presses([s.fire for s in self.seen])

    def fire_changes(self) -> list[tuple[int, bool]]:
        """(tick, value) where the pedal changed."""
        last, out = False, []
        for k, s in enumerate(self.seen):
            if s.fire != last:
                out.append((k, s.fire))
                last = s.fire
        return out


def over_pty(samples: list[tuple[bool, bool, bool]]) -> Ticks:
    """The samples written onto a pty pair; the stage's first poll once its reader took every one."""
    port = PtyPort()
    stage = LinkSlitLampStage(LiveSlitLamp(START, "link"), port.url, CARD)
    ticks = Ticks(stage)
    stage.open(ticks.sim)
    try:
        ticks.run(1)  # nothing sent yet: the first poll finds nothing
        assert ticks.seen[-1] == START
        for f in sample_frames(samples):
            assert port.write(f) == len(f)
        t0 = time.monotonic()
        while stage.reader.stats.sensor_packets < len(samples) and time.monotonic() - t0 < 5.0:
            time.sleep(0.002)
        assert stage.reader.stats.sensor_packets == len(samples)
        ticks.run(len(samples) * 2 + 10)
    finally:
        stage.close()
        port.close()
    return ticks


def test_a_press_and_release_within_one_poll_fires_once_and_steps_once():
    """Pressed for one sample (2 ms), released before the stage polled: the newest value alone (released) would
    neither fire nor step; the stage fires one shot and takes one power step and one duration step."""
    rest = (False, False, False)
    ticks = over_pty([rest, (True, True, True), rest, rest])
    assert ticks.shots() == 1
    end = ticks.seen[-1]
    assert end.laser_power_mw == START.laser_power_mw + POWER_STEP_MW
    assert end.laser_duration_ms == START.laser_duration_ms - DURATION_STEP_MS
    assert not end.fire and ticks.stage.pending == 0
    # pressed a tick at least: the laser stage, after this one in the tick, sees it pressed
    (k_on, on), (k_off, off) = ticks.fire_changes()
    assert (on, off) == (True, False) and k_off - k_on >= 1


def test_n_presses_between_polls_are_n_spaced_as_the_card_sampled_them():
    """Five presses of the pedal and of the power interrupter (each 6 ms down, 10 ms up) before one poll: five
    shots and five steps, the pedal's changes as far apart in ticks as the card's samples were (2 ms a sample)."""
    n, down, up = 5, 3, 5
    samples = [(False, False, False)]
    for _ in range(n):
        samples += [(True, True, False)] * down + [(False, False, False)] * up
    ticks = over_pty(samples)
    assert ticks.shots() == n
    assert ticks.seen[-1].laser_power_mw == START.laser_power_mw + n * POWER_STEP_MW
    assert ticks.seen[-1].laser_duration_ms == START.laser_duration_ms
    changes = ticks.fire_changes()
    assert [v for _, v in changes] == [True, False] * n
    gaps = [b - a for (a, _), (b, _) in zip(changes, changes[1:], strict=False)]
    want = [d * SAMPLE_US // 1000 for d in [down, up] * n][:-1]
    assert gaps == want


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.booleans(), st.booleans(), st.booleans()), min_size=1, max_size=80),
       st.lists(st.integers(0, 80), max_size=12), st.lists(st.integers(1, 40), min_size=1, max_size=12))
def test_every_press_sent_is_applied_once_in_order_whatever_the_polls(samples, cuts, waits):
    """Random presses and releases of the three switches, the stream cut at random points into what each poll
    finds, the stage ticking a random number of ticks between polls: the shots are the pedal's presses sent, the
    pedal's changes the sent ones in order, the steps the interrupters' presses sent."""
    frames = sample_frames(samples)
    bounds = sorted({min(c, len(frames)) for c in cuts} | {len(frames)})
    parser = LinkParser(CARD, 0)

    class Parsed:  # the reader's thread's work done here, between polls
        def poll(self):
            return parser.take()

        def close(self):
            pass

    stage = LinkSlitLampStage(LiveSlitLamp(START, "link"), None, CARD)
    stage.reader = Parsed()
    ticks = Ticks(stage)
    start = 0
    for i, b in enumerate(bounds):
        for f in frames[start:b]:
            parser.feed(f, float(ticks.k))
        start = b
        ticks.run(waits[i % len(waits)])
    ticks.run(2 * len(samples) + 2)
    assert stage.pending == 0
    fire = [s[0] for s in samples]
    sent_changes = [v for a, v in zip([False, *fire], fire, strict=False) if v != a]
    assert [v for _, v in ticks.fire_changes()] == sent_changes
    assert ticks.shots() == presses(fire)
    end = ticks.seen[-1]
    assert end.laser_power_mw == min(START.laser_power_mw + presses([s[1] for s in samples]) * POWER_STEP_MW, 2000.0)
    assert end.laser_duration_ms == max(START.laser_duration_ms - presses([s[2] for s in samples]) * DURATION_STEP_MS,
                                        10.0)


def test_a_flooding_card_over_a_pty_keeps_memory_bounded_and_the_last_value():
    """A card whose pedal changes at every sample (a bouncing switch: 10001 changes, 500 a burst written onto a real
    pty pair) while the stage ticks 5 times a burst (one change a tick at most): the changes waiting stay within the
    cap (a second of the card's 500 Hz: 501); from the third burst on the memory the process holds grows by less than
    a quarter of 100 bytes for each change beyond the cap (uncapped, the timeline held some 240 bytes a change: 2.4 MB
    more here; capped, some 95 kB more, the reader's window of sequence numbers, ``mechanical.link.sequence.WINDOW``,
    filling); every change sent is taken or dropped, the drops are
    ``switch_changes_dropped`` events that sum to the count, and once the flood stops the pedal ends pressed, as
    the card sent it last."""
    import tracemalloc

    from mechanical.link import switch_pending_cap

    cap = switch_pending_cap(CARD.settings.sensor_hz)
    n_burst, bursts = 500, 20
    samples = [(j % 2 == 0, False, False) for j in range(n_burst * bursts + 1)]  # the last pressed
    frames = sample_frames(samples)
    port = PtyPort()
    stage = LinkSlitLampStage(LiveSlitLamp(START, "link"), port.url, CARD)
    sim, k = SimState(), 0
    stage.open(sim)
    held: list[int] = []

    def tick():
        nonlocal k
        stage.run(Tick(k, k * DT, k, DT), sim)
        k += 1

    tracemalloc.start()
    try:
        for b in range(bursts + 1):
            chunk = frames[b * n_burst:(b + 1) * n_burst]
            for f in chunk:
                assert port.write(f) == len(f)
            t0 = time.monotonic()
            while stage.reader.stats.sensor_packets < min((b + 1) * n_burst, len(frames)) \
                    and time.monotonic() - t0 < 10.0:
                time.sleep(0.002)
            assert stage.reader.stats.sensor_packets == min((b + 1) * n_burst, len(frames))
            for _ in range(5):
                tick()
            assert all(t.pending <= cap for t in stage.switches.values())
            held.append(tracemalloc.get_traced_memory()[0])
        fire = stage.switches["laser_fire"]
        assert fire.pending == cap and fire.dropped > 0
        grown = held[-1] - held[2]
        beyond = (bursts - 2) * (n_burst - 5)  # the changes the later bursts brought beyond those taken
        assert grown < beyond * 100 // 4, (grown, held)
        for _ in range(3 * cap + 2000):
            if stage.pending == 0:
                break
            tick()
    finally:
        tracemalloc.stop()
        stage.close()
        port.close()
    assert stage.pending == 0
    assert stage.lamp.settings.fire is True
    assert fire.value is True and fire.added == len(samples)
    assert fire.taken + fire.dropped == len(samples)
    drops = [e for e in sim.events.events if e.kind == "switch_changes_dropped"]
    assert drops and all(e.data["switch"] == "laser_fire" and e.data["source"] == "link" for e in drops)
    assert sum(e.data["dropped"] for e in drops) == drops[-1].data["total"] == fire.dropped == stage.dropped
