"""The live window's laser pedal (P, held): the ``laser_fire`` control while held, set from the source ``input`` when
it changes, through the same Unix datagram socket the viewer process writes to."""

from __future__ import annotations

import socket

from mechanical.rig import default_rig
from ocusim.loop import Tick
from ocusim.stages.inputs import HandMotion, InputStage, WindowInput
from ocusim.state import SimState


def _tick(k: int) -> Tick:
    return Tick(index=k, t=k / 1000, call=k, dt=1e-3)


def test_the_pedal_key_is_laser_fire_while_held():
    keys = WindowInput()
    out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        motion = HandMotion(default_rig())
        stage = InputStage(motion, [keys])
        sim = SimState()
        before = len(sim.controls.changes)
        for k in range(5):
            stage.run(_tick(k), sim)
        assert sim.controls.laser_fire is False and len(sim.controls.changes) == before  # nothing pressed
        out.sendto(b"key_press P", keys.path)
        for k in range(5, 10):
            stage.run(_tick(k), sim)
        assert sim.controls.laser_fire is True and sim.controls.sources["laser_fire"] == "input"
        pressed = sim.controls.changes[-1]
        assert pressed.t == 5e-3 and pressed.values == {"laser_fire": True}  # once, at the tick that read it
        assert motion.jaw == 1.0  # the jaw is SPACE's, not the pedal's
        out.sendto(b"key_release P", keys.path)
        stage.run(_tick(10), sim)
        assert sim.controls.laser_fire is False
        assert [c.values for c in sim.controls.changes[before:]] == [{"laser_fire": True}, {"laser_fire": False}]
    finally:
        out.close()
        keys.close()
