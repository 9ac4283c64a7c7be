"""The vitrectomy mode's link stage (``ocusim.stages.link.LinkControlsStage``) plays every change of a switch that
drives a control (the laser's pedal, ``laser_fire``; ``ocusim.stages.endolaser`` fires on its press): a press
released before the stage polled still presses for a tick at least, and N presses between two polls are N. The
card's samples are written frame by frame onto a real pty pair (the test's own encoding of the wire), and the stage
polls once the reader's thread took every one."""

from __future__ import annotations

import time

from mechanical.link import PtyPort, SensorPacket, load_link_description
from mechanical.link.framing import encode_frame
from mechanical.link.protocol import encode
from mechanical.rig import default_rig
from ocusim.config import apply, load_config
from ocusim.loop import Tick
from ocusim.stages.link import LinkSource
from ocusim.state import SimState

FIRE = load_link_description().sensor("laser_fire")


def pedal_over_pty(pressed: list[bool], ticks: int = 60) -> list[bool]:
    """``laser_fire`` after each tick of the stage, the pedal's samples (2 ms apart) all sent before its first
    poll."""
    return _pedal_run(pressed, ticks)[0]


def _pedal_run(pressed: list[bool], ticks: int, until_played: bool = False):
    """(``laser_fire`` after each tick, the stage, the state) for ``pressed`` sent as in :func:`pedal_over_pty`; with
    ``until_played``, the stage goes on ticking (``ticks`` at most) until no change of the pedal waits."""
    port = PtyPort()
    config = apply(load_config(None), {"demo": {"images_every_s": 0.0}, "render": {"enabled": False}}, "test")
    src = LinkSource(default_rig(), config, url=port.url)
    controls, _ = src.stages()
    sim = SimState()
    controls.open(sim)
    try:
        for j, on in enumerate(pressed):
            typ, payload = encode(SensorPacket(2000 * (j + 1), {FIRE.channel: FIRE.raw[1] if on else FIRE.raw[0]}))
            assert port.write(encode_frame(typ, 5, j, payload)) > 0
        t0 = time.monotonic()
        while src.reader.stats.sensor_packets < len(pressed) and time.monotonic() - t0 < 10.0:
            time.sleep(0.002)
        assert src.reader.stats.sensor_packets == len(pressed)
        seen = []
        for k in range(ticks):
            controls.run(Tick(k, k * 1e-3, k, 1e-3), sim)
            seen.append(bool(sim.controls.laser_fire))
            if until_played and k > 0 and all(t.pending == 0 for t in controls._switches.values()):
                break
    finally:
        controls.close()
        port.close()
    return seen, controls, sim


def _presses(values: list[bool]) -> int:
    return sum(1 for a, b in zip([False, *values], values, strict=False) if b and not a)


def test_a_pedal_press_released_before_the_poll_presses_once():
    seen = pedal_over_pty([False, True, False, False])
    assert _presses(seen) == 1 and not seen[-1]


def test_three_pedal_presses_between_polls_are_three():
    seen = pedal_over_pty([False] + [True, True, False, False, False] * 3)
    assert _presses(seen) == 3 and not seen[-1]


def test_a_flooding_pedal_drops_the_oldest_changes_and_says_so():
    """A bouncing pedal (2,001 changes, one a sample, the last pressed) all sent before the stage's first poll: at
    most a second of the card's samples wait (``switch_pending_cap``), the oldest beyond are dropped, never the
    newest; every change is taken or dropped, the drops are ``switch_changes_dropped`` events (this mode's link
    stage, as the slit lamp's) that sum to the count, and once the backlog is played the pedal is pressed, as the
    card sent it last."""
    from mechanical.link import switch_pending_cap

    cap = switch_pending_cap(load_link_description().settings.sensor_hz)
    pressed = [j % 2 == 0 for j in range(2001)]
    seen, controls, sim = _pedal_run(pressed, 3 * cap, until_played=True)
    fire = controls._switches["laser_fire"]
    assert fire.pending == 0 and seen[-1] is True
    assert fire.added == len(pressed) and fire.taken + fire.dropped == len(pressed)
    assert fire.dropped >= len(pressed) - cap
    drops = [e for e in sim.events.events if e.kind == "switch_changes_dropped"]
    assert drops and all(e.data["switch"] == "laser_fire" and e.data["source"] == "link" for e in drops)
    assert sum(e.data["dropped"] for e in drops) == drops[-1].data["total"] == fire.dropped
