"""The gamepad's mapping against a real SDL joystick: SDL's virtual joysticks (``SDL_JoystickAttachVirtual``, SDL
2.0.14 and later), attached through ctypes to the very SDL library pygame loaded, so that pygame and its
game-controller API see a pad like any other (no mock). The tests set its sticks, triggers and buttons, unplug it
(``SDL_JoystickDetachVirtual``) and plug it in again, and check what the vitrectomy mode's ``InputStage`` and the
slit lamp's ``SlitLampInputStage`` make of it: the documented rates against the deflection, the dead zone, the
trocar's limit, the directions as the microscope's camera (``render.microscope``) sees the tip move."""

from __future__ import annotations

import ctypes
import glob
import math
import os
from dataclasses import dataclass

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import pygame  # noqa: E402

from mechanical.rig import default_rig  # noqa: E402
from mechanical.slitlamp import SlitLampSettings  # noqa: E402
from ocusim.live_slitlamp import BASE_MM_S, FOCUS_MM_S, LENS_RAD_S, LiveSlitLamp, SlitLampInputStage  # noqa: E402
from ocusim.loop import Tick  # noqa: E402
from ocusim.stages.inputs import (  # noqa: E402
    DEPTH_RATE_MM_S,
    MAX_TURN_RAD,
    TILT_RATE_RAD_S,
    Gamepad,
    HandMotion,
    InputStage,
    WindowInput,
)
from ocusim.state import SimState  # noqa: E402

SDL_INIT_JOYSTICK = 0x200
TYPE_GAMECONTROLLER, TYPE_UNKNOWN = 1, 0
# SDL's game-controller layout of a virtual pad (SDL_gamecontroller.h): axes and buttons
LEFTX, LEFTY, RIGHTX, RIGHTY, TRIGGERLEFT, TRIGGERRIGHT = range(6)
A, B, LEFTSHOULDER, RIGHTSHOULDER = 0, 1, 9, 10
DT = 1e-3


def _sdl() -> ctypes.CDLL:
    """The SDL2 that pygame loaded (its wheel's copy): opened again by path, the same library in this process."""
    root = os.path.dirname(pygame.__file__)
    found = sorted(glob.glob(os.path.join(root, "..", "pygame.libs", "libSDL2-2*.so*")) +
                   glob.glob(os.path.join(root, "libSDL2-2*.so*")))
    assert found, f"no libSDL2 beside pygame ({root})"
    lib = ctypes.CDLL(found[0])
    lib.SDL_JoystickOpen.restype = ctypes.c_void_p
    lib.SDL_JoystickOpen.argtypes = [ctypes.c_int]
    lib.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
    lib.SDL_JoystickInstanceID.argtypes = [ctypes.c_void_p]
    lib.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
    lib.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
    lib.SDL_GetError.restype = ctypes.c_char_p
    return lib


class VirtualPad:
    """One virtual joystick: ``axis(i, v)`` with v in -1..1 (SDL's int16 counts, v * 32767, -1 the minimum),
    ``button(i, down)``, ``unplug()``."""

    def __init__(self, sdl: ctypes.CDLL, kind: int = TYPE_GAMECONTROLLER, naxes: int = 6, nbuttons: int = 15):
        self.sdl = sdl
        index = sdl.SDL_JoystickAttachVirtual(kind, naxes, nbuttons, 1)
        if index < 0:
            raise RuntimeError(f"SDL_JoystickAttachVirtual: {sdl.SDL_GetError().decode()}")
        self.handle = sdl.SDL_JoystickOpen(index)
        assert self.handle, sdl.SDL_GetError().decode()
        self.instance = sdl.SDL_JoystickInstanceID(self.handle)
        self.attached = True

    def axis(self, i: int, v: float) -> int:
        counts = -32768 if v <= -1.0 else int(round(v * 32767))
        assert self.sdl.SDL_JoystickSetVirtualAxis(self.handle, i, counts) == 0, self.sdl.SDL_GetError().decode()
        return counts

    def button(self, i: int, down: bool) -> None:
        assert self.sdl.SDL_JoystickSetVirtualButton(self.handle, i, int(down)) == 0, self.sdl.SDL_GetError()

    def unplug(self) -> None:
        self.sdl.SDL_JoystickClose(self.handle)
        index = next(i for i in range(self.sdl.SDL_NumJoysticks())
                     if self.sdl.SDL_JoystickGetDeviceInstanceID(i) == self.instance)
        assert self.sdl.SDL_JoystickDetachVirtual(index) == 0, self.sdl.SDL_GetError().decode()
        self.attached = False


@pytest.fixture
def pads():
    """A maker of virtual pads; all of them unplugged, and SDL's joystick subsystem let go, at the end."""
    assert pygame.get_sdl_version() >= (2, 0, 14), f"SDL {pygame.get_sdl_version()}: no virtual joysticks before 2.0.14"
    sdl = _sdl()
    assert sdl.SDL_InitSubSystem(SDL_INIT_JOYSTICK) == 0, sdl.SDL_GetError().decode()
    made: list[VirtualPad] = []

    def make(kind: int = TYPE_GAMECONTROLLER, naxes: int = 6, nbuttons: int = 15) -> VirtualPad:
        made.append(VirtualPad(sdl, kind, naxes, nbuttons))
        return made[-1]

    yield make
    for p in made:
        if p.attached:
            p.unplug()
    assert sdl.SDL_NumJoysticks() == 0  # nothing left for another test (one with no gamepad) to find
    sdl.SDL_QuitSubSystem(SDL_INIT_JOYSTICK)


@dataclass
class Hands:
    """A virtual pad (None: not plugged in yet), the :class:`Gamepad` reading it, and the stage it drives: the
    vitrectomy mode's ``InputStage`` over ``motion`` or the slit lamp's ``SlitLampInputStage`` over ``lamp``."""

    pad: VirtualPad | None
    gp: Gamepad
    stage: InputStage | SlitLampInputStage
    sim: SimState
    motion: HandMotion | None = None
    lamp: LiveSlitLamp | None = None


@pytest.fixture
def hands(pads):
    """A maker of :class:`Hands`: ``hands(mode, plugged, others, **pad)`` plugs in a virtual pad of ``pad``'s kind
    first (``plugged``), opens a ``Gamepad`` and builds the mode's input stage over ``[*others, gamepad]``; every
    gamepad closed at the end, before its pads are unplugged."""
    opened: list[Gamepad] = []

    def make(mode: str = "vitrectomy", plugged: bool = True, others: tuple = (), **pad) -> Hands:
        vpad = pads(**pad) if plugged else None
        opened.append(Gamepad())
        devices = [*others, opened[-1]]
        if mode == "vitrectomy":
            motion = HandMotion(default_rig())
            return Hands(vpad, opened[-1], InputStage(motion, devices), SimState(), motion=motion)
        lamp = LiveSlitLamp(SlitLampSettings())
        return Hands(vpad, opened[-1], SlitLampInputStage(lamp, devices), SimState(), lamp=lamp)

    yield make
    for gp in opened:
        gp.close()


def _tick(k: int) -> Tick:
    return Tick(index=k, t=k * DT, call=k, dt=DT)


def _past_dead(v: float) -> float:
    """The documented scaling of a deflection of size ``v`` past the dead zone: 0 at its edge, 1 at full."""
    return min(max((v - Gamepad.DEAD) / (1.0 - Gamepad.DEAD), 0.0), 1.0)


def _run(stage, sim, start: int, n: int) -> int:
    for k in range(start, start + n):
        stage.run(_tick(k), sim)
    return start + n


def _view_step(rig, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The tip's move in the microscope's left image (pixels, +u right, +v down) from ``before`` to ``after``."""
    from render.microscope import Microscope

    cam = Microscope(eye_radius_mm=rig.eye_radius_mm, eye_center_mm=rig.eye_center_mm).cameras[0]
    return cam.project(after) - cam.project(before)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))))


def test_the_sticks_tilt_the_tool_and_the_light_pipe_at_the_documented_rate_and_direction(hands):
    h = hands()
    pad, motion, stage, sim, rig = h.pad, h.motion, h.stage, h.sim, h.motion.rig
    assert h.gp.layout == "controller" and h.gp.name == "Virtual Controller" and h.gp.connected
    k = _run(stage, sim, 0, 5)
    assert motion.tilt["tool"].tolist() == [0.0, 0.0] and stage.moves == 0
    # the left stick half right: the tool turns at the scaled rate (0.6 rad/s = 34.4 deg/s at full), x only
    counts = pad.axis(LEFTX, 0.5)
    tip0 = motion.sample(0.0).tool_tip_mm
    k = _run(stage, sim, k, 200)
    rate = TILT_RATE_RAD_S * _past_dead(counts / 32767)
    np.testing.assert_allclose(motion.tilt["tool"], [200 * DT * rate, 0.0], rtol=1e-9, atol=1e-15)
    assert math.degrees(rate) == pytest.approx(14.8, abs=0.05)  # 0.6 rad/s x (0.5 - 0.12) / 0.88
    assert motion.tilt["light"].tolist() == [0.0, 0.0]
    right = _view_step(rig, tip0, motion.sample(0.0).tool_tip_mm)
    assert _angle_deg(right, np.array([1.0, 0.0])) < 30.0  # to the right in the microscope's view
    # full up (SDL's y is down): the tip goes up in the view, at the full rate
    pad.axis(LEFTX, 0.0)
    pad.axis(LEFTY, -1.0)
    tilt0, tip0 = motion.tilt["tool"].copy(), motion.sample(0.0).tool_tip_mm
    k = _run(stage, sim, k, 100)
    np.testing.assert_allclose(motion.tilt["tool"] - tilt0, [0.0, 100 * DT * TILT_RATE_RAD_S], atol=1e-12)
    up = _view_step(rig, tip0, motion.sample(0.0).tool_tip_mm)
    assert _angle_deg(up, np.array([0.0, -1.0])) < 30.0
    # the right stick: the light pipe, left and down in the view
    pad.axis(LEFTY, 0.0)
    pad.axis(RIGHTX, -1.0)
    pad.axis(RIGHTY, 1.0)
    tool, light0 = motion.tilt["tool"].copy(), motion.sample(0.0).light_tip_mm
    k = _run(stage, sim, k, 100)
    full = 100 * DT * TILT_RATE_RAD_S / math.sqrt(2)  # a diagonal at full deflection: the full rate, not more
    np.testing.assert_allclose(motion.tilt["light"], [-full, -full], rtol=1e-6)
    assert motion.tilt["tool"].tolist() == tool.tolist()
    step = _view_step(rig, light0, motion.sample(0.0).light_tip_mm)
    assert step[0] < 0 and step[1] > 0


def test_a_pad_at_rest_and_a_stick_inside_its_dead_zone_move_nothing(hands):
    h = hands()
    pad, motion, stage, sim = h.pad, h.motion, h.stage, h.sim
    before, changes = motion.sample(0.0), len(sim.controls.changes)
    k = _run(stage, sim, 0, 1000)  # 1 s at rest: its triggers at their minimum, its sticks centred
    after = motion.sample(0.0)
    assert after.tool_tip_mm.tolist() == before.tool_tip_mm.tolist()
    assert after.light_tip_mm.tolist() == before.light_tip_mm.tolist()
    assert stage.moves == 0 and len(sim.controls.changes) == changes
    # a worn stick resting off centre, inside the radial dead zone on a diagonal (|v| = 0.113 < 0.12)
    pad.axis(LEFTX, 0.08)
    pad.axis(LEFTY, -0.08)
    pad.axis(RIGHTX, -0.11)
    k = _run(stage, sim, k, 1000)
    assert motion.tilt["tool"].tolist() == [0.0, 0.0] and motion.tilt["light"].tolist() == [0.0, 0.0]
    assert motion.sample(0.0).tool_tip_mm.tolist() == before.tool_tip_mm.tolist()
    # just past its edge on the same diagonal: it moves, slowly, along the diagonal
    cx, cy = pad.axis(LEFTX, 0.1), pad.axis(LEFTY, -0.1)
    k = _run(stage, sim, k, 100)
    m = math.hypot(cx, cy) / 32767
    expect = 100 * DT * TILT_RATE_RAD_S * _past_dead(m) * np.array([cx, -cy]) / math.hypot(cx, cy)
    np.testing.assert_allclose(motion.tilt["tool"], expect, rtol=1e-9)
    assert 0 < np.linalg.norm(motion.tilt["tool"]) < 0.002


def test_a_held_stick_stops_at_the_trocar_s_limit_and_the_tip_stays_in_the_eye(hands):
    h = hands()
    pad, motion, rig = h.pad, h.motion, h.motion.rig
    pad.axis(LEFTX, 1.0)
    pad.axis(LEFTY, -1.0)  # beyond the unit circle at the corner: the rate is still the full one
    pad.axis(TRIGGERRIGHT, 1.0)  # and pushed in all the while
    _run(h.stage, h.sim, 0, 3000)  # 3 s at 0.6 rad/s: far past the trocar's limit
    # the shaft (trocar to tip) at MAX_TURN_RAD from the trocar's line to the eye's centre, on the diagonal
    tip, trocar = motion.sample(0.0).tool_tip_mm, np.asarray(rig.trocars["tool"], float)
    inward = np.asarray(rig.eye_center_mm, float) - trocar
    shaft = tip - trocar
    turn = math.acos(float(shaft @ inward) / (np.linalg.norm(shaft) * np.linalg.norm(inward)))
    assert turn == pytest.approx(MAX_TURN_RAD, abs=1e-9)
    assert motion.tilt["tool"][0] == pytest.approx(motion.tilt["tool"][1], rel=1e-9)
    assert float(np.linalg.norm(tip - rig.eye_center_mm)) <= rig.eye_radius_mm - 0.4 + 1e-9


def test_the_triggers_and_shoulders_slide_the_tool_and_the_buttons_are_the_jaw_and_the_pedal(hands):
    h = hands()
    pad, motion, stage, sim = h.pad, h.motion, h.stage, h.sim
    d0 = motion.depth["tool"]
    pad.axis(TRIGGERRIGHT, 1.0)  # push in at 6 mm/s
    k = _run(stage, sim, 0, 100)
    assert motion.depth["tool"] - d0 == pytest.approx(100 * DT * DEPTH_RATE_MM_S, rel=1e-9)
    assert motion.depth["light"] == pytest.approx(0.45 * default_rig().eye_radius_mm)
    pad.axis(TRIGGERRIGHT, -1.0)
    # the left trigger half way: its raw axis (-32768..32767) at 0 is 16383 of the controller's 0..32767
    pad.axis(TRIGGERLEFT, 0.0)
    d1 = motion.depth["tool"]
    k = _run(stage, sim, k, 100)
    pull = (0.5 - Gamepad.TRIGGER_DEAD) / (1 - Gamepad.TRIGGER_DEAD)
    assert motion.depth["tool"] - d1 == pytest.approx(-100 * DT * DEPTH_RATE_MM_S * pull, rel=1e-4)
    pad.axis(TRIGGERLEFT, -1.0)
    pad.button(RIGHTSHOULDER, True)  # the shoulder button as a full trigger
    d2 = motion.depth["tool"]
    k = _run(stage, sim, k, 50)
    assert motion.depth["tool"] - d2 == pytest.approx(50 * DT * DEPTH_RATE_MM_S, rel=1e-9)
    pad.button(RIGHTSHOULDER, False)
    # button 0 (A) closes the jaw while held; button 1 (B) is the laser's pedal: laser_fire while held
    pad.button(A, True)
    k = _run(stage, sim, k, 3)
    assert motion.jaw == 0.0 and sim.controls.laser_fire is False
    pad.button(A, False)
    before = len(sim.controls.changes)
    pad.button(B, True)
    k = _run(stage, sim, k, 3)
    assert motion.jaw == 1.0 and sim.controls.laser_fire is True
    assert sim.controls.changes[-1].t == (k - 3) * DT and sim.controls.sources["laser_fire"] == "input"
    pad.button(B, False)
    k = _run(stage, sim, k, 2)
    assert sim.controls.laser_fire is False
    assert [c.values for c in sim.controls.changes[before:]] == [{"laser_fire": True}, {"laser_fire": False}]


def test_a_joystick_sdl_does_not_know_is_read_in_the_xpad_order(hands):
    """A joystick with no game-controller mapping: raw axes, 0/1 left, 3/4 right, 2/5 the triggers (-1 at rest)."""
    h = hands(kind=TYPE_UNKNOWN, naxes=6, nbuttons=12)
    pad, motion, stage, sim = h.pad, h.motion, h.stage, h.sim
    pad.axis(2, -1.0)
    pad.axis(5, -1.0)  # the triggers at rest, as the xpad driver reports them
    assert h.gp.layout == "joystick"
    k = _run(stage, sim, 0, 500)
    assert motion.tilt["light"].tolist() == [0.0, 0.0] and motion.depth["tool"] == pytest.approx(5.4)
    pad.axis(3, 1.0)  # the right stick right: the light pipe
    pad.axis(5, 1.0)  # the right trigger in full: the tool in
    d0 = motion.depth["tool"]
    k = _run(stage, sim, k, 100)
    # (pygame reads a raw axis as counts / 32768: full is 0.99997)
    np.testing.assert_allclose(motion.tilt["light"], [100 * DT * TILT_RATE_RAD_S, 0.0], rtol=1e-4, atol=1e-12)
    assert motion.depth["tool"] - d0 == pytest.approx(100 * DT * DEPTH_RATE_MM_S, rel=1e-4)
    pad.button(1, True)
    _run(stage, sim, k, 2)
    assert sim.controls.laser_fire is True


def test_the_keys_still_move_the_tool_beside_a_gamepad_at_rest(hands):
    import socket

    keys = WindowInput()
    out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        h = hands(others=(keys,))
        out.sendto(b"key_press UP", keys.path)
        out.sendto(b"key_press P", keys.path)
        _run(h.stage, h.sim, 0, 100)
        np.testing.assert_allclose(h.motion.tilt["tool"], [0.0, 100 * DT * TILT_RATE_RAD_S], atol=1e-12)
        assert h.sim.controls.laser_fire is True  # the pad's pedal up does not let go of the key's
    finally:
        out.close()
        keys.close()


def test_a_pad_unplugged_mid_run_is_an_event_its_inputs_rest_and_one_plugged_in_is_taken_up(hands, pads):
    h = hands()
    pad, motion, stage, sim = h.pad, h.motion, h.stage, h.sim
    pad.axis(LEFTX, 1.0)
    pad.button(B, True)
    k = _run(stage, sim, 0, 100)
    assert sim.controls.laser_fire is True
    pad.unplug()  # the stick still deflected, the pedal still down
    k = _run(stage, sim, k, 1)
    lost = [e for e in sim.events.events if e.kind == "input_lost"]
    assert len(lost) == 1 and lost[0].t == (k - 1) * DT
    assert lost[0].data == {"source": "gamepad", "reason": "'Virtual Controller' unplugged"}
    assert sim.controls.laser_fire is False  # the pedal let go: no laser from a pad that is not there
    tilt = motion.tilt["tool"].copy()
    k = _run(stage, sim, k, 500)  # the run goes on; the tool holds still
    assert motion.tilt["tool"].tolist() == tilt.tolist()
    assert any("gamepad: 'Virtual Controller' unplugged at t = 0.100 s" in n for n in stage.notes)
    again = pads(nbuttons=15)
    again.axis(LEFTY, -1.0)
    k = _run(stage, sim, k, 1)
    back = [e for e in sim.events.events if e.kind == "input_recovered"]
    assert len(back) == 1 and back[0].t == (k - 1) * DT
    assert back[0].data["source"] == "gamepad" and back[0].data["lost_s"] == pytest.approx(0.501, abs=1e-9)
    assert any("plugged in at t = 0.601 s, taken up" in n for n in stage.notes)
    k = _run(stage, sim, k, 100)
    np.testing.assert_allclose(motion.tilt["tool"] - tilt, [0.0, 101 * DT * TILT_RATE_RAD_S], atol=1e-12)
    assert sum(e.kind == "input_lost" for e in sim.events.events) == 1


def test_a_pad_plugged_in_after_the_start_is_taken_up_and_moves_the_tool(hands, pads):
    h = hands(plugged=False)  # the run starts with no pad: the source waits for one
    motion, stage, sim = h.motion, h.stage, h.sim
    assert not h.gp.connected and h.gp.name == ""
    assert stage.notes == ["no input device: the instruments hold still until a gamepad is plugged in"]
    before = motion.sample(0.0)
    k = _run(stage, sim, 0, 300)
    assert [(e.t, e.kind, e.data) for e in sim.events.events] == [
        (0.0, "input_lost", {"source": "gamepad", "reason": "no gamepad found (pygame sees no joystick)"})]
    assert "gamepad: no gamepad found (pygame sees no joystick) at t = 0.000 s" in stage.notes[-1]
    assert motion.sample(0.0).tool_tip_mm.tolist() == before.tool_tip_mm.tolist() and stage.moves == 0
    # a pad plugged in and out again between two polls: never seen, nothing to tell
    pads().unplug()
    k = _run(stage, sim, k, 10)
    assert len(sim.events.events) == 1 and not h.gp.connected
    # one plugged in with its stick already full right and its pedal down: taken up at the next tick
    pad = pads()
    pad.axis(LEFTX, 1.0)
    pad.button(B, True)
    k = _run(stage, sim, k, 1)
    back = sim.events.events[-1]
    assert (back.t, back.kind) == ((k - 1) * DT, "input_recovered")
    assert back.data == {"source": "gamepad", "lost_s": pytest.approx(0.31, abs=1e-12)}
    assert h.gp.connected and h.gp.name == "Virtual Controller" and h.gp.layout == "controller"
    assert stage.notes[-1] == "gamepad: 'Virtual Controller' plugged in at t = 0.310 s, taken up (0.310 s without)"
    assert sim.controls.laser_fire is True and sim.controls.changes[-1].t == (k - 1) * DT
    k = _run(stage, sim, k, 99)
    np.testing.assert_allclose(motion.tilt["tool"], [100 * DT * TILT_RATE_RAD_S, 0.0], rtol=1e-9)
    # a second pad plugged in beside it is not read; the first unplugged, the second is taken up in the same tick
    second = pads()
    second.axis(LEFTY, -1.0)
    k = _run(stage, sim, k, 10)
    np.testing.assert_allclose(motion.tilt["tool"], [110 * DT * TILT_RATE_RAD_S, 0.0], rtol=1e-9)
    tilt = motion.tilt["tool"].copy()
    pad.unplug()
    k = _run(stage, sim, k, 100)
    at = (k - 100) * DT
    assert [(e.t, e.kind) for e in sim.events.events[2:]] == [(at, "input_lost"), (at, "input_recovered")]
    assert sim.events.events[-1].data["lost_s"] == 0.0 and h.gp.connected
    np.testing.assert_allclose(motion.tilt["tool"] - tilt, [0.0, 100 * DT * TILT_RATE_RAD_S], atol=1e-12)
    assert sim.controls.laser_fire is False  # the second pad's pedal is up


@pytest.mark.parametrize("kind", [TYPE_GAMECONTROLLER, TYPE_UNKNOWN])
def test_a_bouncing_plug_beside_the_pad_in_use_changes_nothing_and_its_own_unplugging_is_still_seen(hands, pads,
                                                                                                      kind):
    """A device plugged in and out between two polls: pygame fails to read its removal (it never saw it arrive) and
    loses the events of that poll; the pad in use is asked of SDL instead, with either layout."""
    h = hands(kind=kind, naxes=6, nbuttons=12)
    pad, motion, stage, sim = h.pad, h.motion, h.stage, h.sim
    if kind == TYPE_UNKNOWN:
        pad.axis(2, -1.0)
        pad.axis(5, -1.0)  # the raw triggers at rest
    pad.axis(LEFTX, 1.0)  # axis 0 in either layout: the left stick's x
    k = _run(stage, sim, 0, 10)
    pads().unplug()
    k = _run(stage, sim, k, 10)
    assert h.gp.connected and sim.events.events == []
    np.testing.assert_allclose(motion.tilt["tool"], [20 * DT * TILT_RATE_RAD_S, 0.0], rtol=1e-4)
    name = h.gp.name
    pads().unplug()
    pad.unplug()  # the pad itself, between the same two polls
    k = _run(stage, sim, k, 1)
    assert [(e.t, e.kind, e.data) for e in sim.events.events] == [
        ((k - 1) * DT, "input_lost", {"source": "gamepad", "reason": f"{name!r} unplugged"})]
    assert not h.gp.connected

def test_the_slit_lamp_waits_for_a_pad_plugged_in_after_the_start(hands, pads):
    h = hands("photocoagulation", plugged=False)
    lamp, stage, sim = h.lamp, h.stage, h.sim
    assert stage.notes == ["no input device: the slit lamp holds still until a gamepad is plugged in"]
    s0 = lamp.settings
    k = _run(stage, sim, 0, 200)
    assert [(e.t, e.kind) for e in sim.events.events] == [(0.0, "input_lost")] and lamp.settings is s0
    pad = pads(kind=TYPE_UNKNOWN, naxes=6, nbuttons=12)  # a joystick SDL has no mapping for: the xpad order
    pad.axis(2, -1.0)
    pad.axis(5, -1.0)
    pad.axis(0, 1.0)
    k = _run(stage, sim, k, 100)
    back = sim.events.events[-1]
    assert (back.kind, back.t, back.data["lost_s"]) == ("input_recovered", 0.2, pytest.approx(0.2, abs=1e-12))
    assert h.gp.layout == "joystick" and "plugged in at t = 0.200 s, taken up" in stage.notes[-1]
    # (pygame reads a raw axis as counts / 32768: full is 0.99997)
    assert lamp.settings.x_mm - s0.x_mm == pytest.approx(100 * DT * BASE_MM_S, rel=1e-4)
    assert lamp.settings.y_mm == s0.y_mm and lamp.settings.z_mm == s0.z_mm


def test_sdl_that_cannot_start_its_joysticks_is_a_gamepad_named_and_skipped():
    """SDL_VIDEODRIVER naming a driver SDL does not have (a user's environment): the gamepad is named in one note and
    left out, the run goes on (in a process of its own: SDL's subsystems are the process's)."""
    import subprocess
    import sys

    code = ("from ocusim.stages.inputs import open_devices\n"
            "devices, notes, _ = open_devices(['gamepad', 'keyboard'], window=False)\n"
            "print(len(devices)); print(*notes, sep='\\n')\n")
    env = {**os.environ, "SDL_VIDEODRIVER": "nosuchdriver"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "0" and "gamepad: SDL cannot start its joysticks (nosuchdriver not available); going on " \
                                "without it" in lines[1:]

def test_the_slit_lamp_s_gamepad_moves_the_base_the_focus_and_the_lens_and_fires(hands):
    h = hands("photocoagulation")
    pad, lamp, stage, sim = h.pad, h.lamp, h.stage, h.sim
    s0 = lamp.settings
    k = _run(stage, sim, 0, 500)
    assert lamp.settings is s0 and stage.moves == 0  # at rest: not one change
    pad.axis(LEFTX, 1.0)
    pad.axis(LEFTY, -1.0)  # up: forwards (+y), as W
    pad.axis(TRIGGERRIGHT, 1.0)  # focus in (+z), as E
    k = _run(stage, sim, k, 100)
    s = lamp.settings
    assert s.x_mm - s0.x_mm == pytest.approx(100 * DT * BASE_MM_S / math.sqrt(2), rel=1e-6)
    assert s.y_mm - s0.y_mm == pytest.approx(100 * DT * BASE_MM_S / math.sqrt(2), rel=1e-6)
    assert s.z_mm - s0.z_mm == pytest.approx(100 * DT * FOCUS_MM_S, rel=1e-9)
    assert s.lens_longitude_rad == s0.lens_longitude_rad and s.fire is False
    for a in (LEFTX, LEFTY, TRIGGERRIGHT):
        pad.axis(a, -1.0 if a == TRIGGERRIGHT else 0.0)
    pad.axis(RIGHTX, 1.0)  # the lens: longitude with the right stick's x, latitude with its y
    k = _run(stage, sim, k, 100)
    assert lamp.settings.lens_longitude_rad - s.lens_longitude_rad == pytest.approx(100 * DT * LENS_RAD_S,
                                                                                      rel=1e-9)
    assert lamp.settings.x_mm == s.x_mm
    pad.axis(RIGHTX, 0.0)
    pad.button(B, True)  # button 1: the fire pedal
    k = _run(stage, sim, k, 2)
    assert lamp.settings.fire is True
    pad.button(B, False)
    k = _run(stage, sim, k, 2)
    assert lamp.settings.fire is False
    # held against its range: the lens's latitude (stick up) stops at its range's end, and down at the other
    import dataclasses

    rng = next(f for f in dataclasses.fields(SlitLampSettings) if f.name == "lens_latitude_rad").metadata["range"]
    pad.axis(RIGHTY, -1.0)
    k = _run(stage, sim, k, int((rng.hi - lamp.settings.lens_latitude_rad) / (LENS_RAD_S * DT)) + 200)
    assert lamp.settings.lens_latitude_rad == rng.hi
    pad.axis(RIGHTY, 1.0)
    k = _run(stage, sim, k, int((rng.hi - rng.lo) / (LENS_RAD_S * DT)) + 200)
    assert lamp.settings.lens_latitude_rad == rng.lo
    pad.axis(RIGHTY, 0.0)
    pad.unplug()
    held = lamp.settings
    _run(stage, sim, k, 50)
    assert [e.kind for e in sim.events.events] == ["input_lost"] and lamp.settings is held
    assert stage.notes and "unplugged" in stage.notes[0]


class _PadScript:
    """A stage of the live loop that works the virtual pads at given simulated times (the trainee's hands)."""

    name = "pad_script"

    def __init__(self, steps: list[tuple[float, object]]):
        self.steps = sorted(steps, key=lambda s: s[0])

    def open(self, sim):
        pass

    def run(self, tick, sim):
        while self.steps and tick.t >= self.steps[0][0] - 1e-9:
            self.steps.pop(0)[1](sim)

    def close(self):
        pass


def test_ocusim_run_with_the_gamepad_headless_records_its_moves_its_pedal_and_its_unplugging(pads, tmp_path):
    """``ocusim run --input gamepad --no-render --duration 2`` in this process (the virtual pad lives here): the
    function the command calls, with the options it makes of those arguments; the session replays equal."""
    from ocusim.cli import main
    from ocusim.config import apply, load_config
    from ocusim.live import LiveOptions, run_live
    from ocusim.recording import CONTROLS_TOPIC, EVENTS_TOPIC
    from ocusim.sessionfile import read_session

    pad = pads()
    pad.axis(LEFTX, 1.0)  # the tool turning from the start
    held = {}

    def plug_in():
        held["pad"] = pads()
        held["pad"].axis(LEFTY, -1.0)

    tips = {}

    def tip(name):  # the twin's tool tip (its ground truth, rig frame, mm): where the hands put it
        return name, lambda sim: tips.__setitem__(name, sim.truth.rig.instruments["tool"].tip_mm.copy())

    steps = [(0.5, lambda sim: pad.button(B, True)), (0.7, lambda sim: pad.button(B, False)),
             (1.0, lambda sim: pad.unplug()), (1.3, lambda sim: plug_in())]
    steps += [(t, tip(name)[1]) for t, name in ((0.1, "start"), (0.98, "before"), (1.04, "gone"), (1.28, "still"),
                                                (1.34, "back"), (1.96, "end"))]
    config = apply(load_config(None), {"render": {"enabled": False}, "demo": {"images_every_s": 0.0}}, "test")
    session = tmp_path / "s.mcap"
    result = run_live(config, LiveOptions(session=session, duration_s=2.0, devices=["gamepad"]),
                      {"command": "ocusim run --input gamepad --no-render --duration 2"},
                      extra_stages=lambda rig, writer, hz: [(_PadScript(steps), hz)])
    assert result.stopped_by is None and result.simulated_s == pytest.approx(2.0)
    assert result.inputs["devices"] == ["Gamepad"] and result.inputs["moves"] >= 4
    assert result.events.get("input_lost") == 1 and result.events.get("input_recovered") == 1
    assert not any("gamepad: no gamepad" in n for n in result.notes)
    sf = read_session(session)
    assert sf.finished and sf.tampered is None
    events = [m for topic, t, m in sf.messages if topic == EVENTS_TOPIC and m["kind"].startswith("input_")]
    assert [e["kind"] for e in events] == ["input_lost", "input_recovered"]
    assert 1.0 <= events[0]["t"] <= 1.01 and events[0]["data"]["source"] == "gamepad"
    assert 1.3 <= events[1]["t"] <= 1.31 and events[1]["data"]["lost_s"] == pytest.approx(0.3, abs=0.011)
    fire = [(t, m) for topic, t, m in sf.messages if topic == CONTROLS_TOPIC and "laser_fire" in m.get("values", {})]
    pressed = [(t, m["values"]["laser_fire"]) for t, m in fire if m.get("source") == "input"]
    assert [v for _, v in pressed] == [True, False]
    assert 0.5 <= pressed[0][0] <= 0.51 and 0.7 <= pressed[1][0] <= 0.71
    rig = default_rig()
    assert _angle_deg(_view_step(rig, tips["start"], tips["before"]), np.array([1.0, 0.0])) < 30.0  # right
    assert np.linalg.norm(tips["before"] - tips["start"]) > 1.0
    assert np.linalg.norm(tips["still"] - tips["gone"]) < 1e-9  # unplugged: the tool holds still
    assert _angle_deg(_view_step(rig, tips["back"], tips["end"]), np.array([0.0, -1.0])) < 35.0  # up
    assert main(["session", "replay", str(session), "--check"]) == 0


def test_ocusim_run_photocoagulation_with_the_gamepad_moves_the_lamp_and_fires(pads, tmp_path):
    """``ocusim run --mode photocoagulation --input gamepad --no-render --duration 2``, in this process: the base
    follows the stick (its settings on /slitlamp/settings), button 1 fires a shot, the pad unplugged holds the lamp
    still and is taken up again; the session replays equal."""
    from ocusim.cli import main
    from ocusim.config import apply, load_config
    from ocusim.live import LiveOptions
    from ocusim.live_photocoagulation import run_live_photocoagulation
    from ocusim.live_slitlamp import SETTINGS_TOPIC
    from ocusim.recording import EVENTS_TOPIC
    from ocusim.sessionfile import read_session

    pad = pads()
    counts = pad.axis(LEFTX, 0.3)  # a little to the right: about 0.8 mm/s

    def plug_in():
        pads().axis(LEFTX, 0.3)

    steps = [(0.5, lambda sim: pad.button(B, True)), (0.7, lambda sim: pad.button(B, False)),
             (1.0, lambda sim: pad.unplug()), (1.3, lambda sim: plug_in())]
    config = apply(load_config(None), {"render": {"enabled": False}}, "test")
    session = tmp_path / "p.mcap"
    result = run_live_photocoagulation(
        config, LiveOptions(session=session, duration_s=2.0, devices=["gamepad"], mode="photocoagulation"),
        {"command": "ocusim run --mode photocoagulation --input gamepad --no-render --duration 2"},
        extra_stages=lambda rig, writer, hz: [(_PadScript(steps), hz)])
    assert result.stopped_by is None and result.inputs["devices"] == ["Gamepad"]
    assert result.events.get("input_lost") == 1 and result.events.get("input_recovered") == 1
    assert result.tissue["shots"] == 1
    sf = read_session(session)
    x = [(t, m["settings"]["x_mm"]) for topic, t, m in sf.messages if topic == SETTINGS_TOPIC]
    rate = BASE_MM_S * _past_dead(counts / 32767)

    def x_at(t):  # the base's x at t: the last setting written at or before t
        return max(((tt, v) for tt, v in x if tt <= t + 1e-9), default=(0.0, 0.0))[1]

    assert x_at(0.99) == pytest.approx(0.99 * rate, abs=3 * rate * 1e-3 + 1e-9)
    assert x_at(1.29) == x_at(1.01)  # unplugged: the lamp holds still
    assert x_at(2.0) - x_at(1.31) == pytest.approx(0.69 * rate, abs=0.02 * rate)
    fire = [(t, m["settings"]["fire"]) for topic, t, m in sf.messages if topic == SETTINGS_TOPIC]
    changes = [(t, v) for (t, v), (_, before) in zip(fire[1:], fire[:-1], strict=True) if v != before]
    assert [v for _, v in changes] == [True, False]
    assert 0.5 <= changes[0][0] <= 0.501 and 0.7 <= changes[1][0] <= 0.701
    fired = [m for topic, t, m in sf.messages if topic == EVENTS_TOPIC and m["kind"] == "laser_shot"]
    # one shot, at the end of its exposure (the settings' 100 ms)
    assert len(fired) == 1 and 0.6 <= fired[0]["t"] <= 0.602
    assert main(["session", "replay", str(session), "--check"]) == 0


@pytest.mark.parametrize("mode", ["vitrectomy", "photocoagulation"])
def test_ocusim_run_takes_up_a_pad_plugged_in_after_it_started(pads, tmp_path, mode):
    """``ocusim run [--mode photocoagulation] --input gamepad --no-render --duration 1.2`` started with no pad, in
    this process: the pad plugged in at 0.5 s with its stick full right is taken up (an event, a note), moves the
    tool (the twin's truth) or the lamp's base (its recorded settings) from then on and not before; the session
    replays equal."""
    from ocusim.cli import main
    from ocusim.config import apply, load_config
    from ocusim.live import LiveOptions, run_live
    from ocusim.live_photocoagulation import run_live_photocoagulation
    from ocusim.live_slitlamp import SETTINGS_TOPIC
    from ocusim.recording import EVENTS_TOPIC
    from ocusim.sessionfile import read_session

    tips = {}

    def tip(name):  # the twin's tool tip (its ground truth, rig frame, mm)
        return lambda sim: tips.__setitem__(name, sim.truth.rig.instruments["tool"].tip_mm.copy())

    steps = [(0.5, lambda sim: pads().axis(LEFTX, 1.0))]
    session = tmp_path / "late.mcap"
    stages = lambda rig, writer, hz: [(_PadScript(list(steps)), hz)]  # noqa: E731
    command = {"command": f"ocusim run --mode {mode} --input gamepad --no-render --duration 1.2"}
    if mode == "vitrectomy":
        steps += [(t, tip(name)) for t, name in ((0.05, "start"), (0.49, "before"), (0.6, "after"), (1.19, "end"))]
        config = apply(load_config(None), {"render": {"enabled": False}, "demo": {"images_every_s": 0.0}}, "test")
        result = run_live(config, LiveOptions(session=session, duration_s=1.2, devices=["gamepad"]), command,
                          extra_stages=stages)
        held = "no input device: the instruments hold still until a gamepad is plugged in"
    else:
        config = apply(load_config(None), {"render": {"enabled": False}}, "test")
        result = run_live_photocoagulation(
            config, LiveOptions(session=session, duration_s=1.2, devices=["gamepad"], mode="photocoagulation"),
            command, extra_stages=stages)
        held = "no input device: the slit lamp holds still until a gamepad is plugged in"
    assert result.stopped_by is None and result.inputs["devices"] == ["Gamepad"] and result.inputs["moves"] >= 1
    assert result.events.get("input_lost") == 1 and result.events.get("input_recovered") == 1
    assert held in result.notes
    assert any(n.startswith("gamepad: no gamepad found (pygame sees no joystick) at t = 0.000 s") for n in result.notes)
    taken = [n for n in result.notes if "'Virtual Controller' plugged in at t = 0.5" in n and "taken up" in n]
    assert len(taken) == 1, result.notes
    sf = read_session(session)
    assert sf.finished and sf.tampered is None
    events = [m for topic, t, m in sf.messages if topic == EVENTS_TOPIC and m["kind"].startswith("input_")]
    assert [(e["kind"], e["t"]) for e in events[:1]] == [("input_lost", 0.0)] and len(events) == 2
    assert events[1]["kind"] == "input_recovered" and 0.5 <= events[1]["t"] <= 0.502
    assert events[1]["data"] == {"source": "gamepad", "lost_s": pytest.approx(events[1]["t"], abs=1e-9)}
    if mode == "vitrectomy":
        rig = default_rig()
        assert np.linalg.norm(tips["before"] - tips["start"]) < 1e-9  # no pad: the tool held still
        assert np.linalg.norm(tips["end"] - tips["after"]) > 1.0
        assert _angle_deg(_view_step(rig, tips["after"], tips["end"]), np.array([1.0, 0.0])) < 30.0  # right
    else:
        x = [(t, m["settings"]["x_mm"]) for topic, t, m in sf.messages if topic == SETTINGS_TOPIC]
        assert x[0] == (0.0, 0.0) and all(t >= 0.5 for t, _ in x[1:])  # not one change before the pad came
        t_up = events[1]["t"]
        assert x[-1][1] == pytest.approx((1.2 - t_up) * BASE_MM_S, abs=2 * BASE_MM_S * 1e-3)
    assert main(["session", "replay", str(session), "--check"]) == 0
