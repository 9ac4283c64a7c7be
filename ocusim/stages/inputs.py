"""Input devices that move the virtual rig's instruments about their trocars, for practice without the rig.

The virtual rig (``mechanical.twin.VirtualRig``) follows a :class:`HandMotion` instead of a scripted maneuver: each
instrument's shaft turns about its trocar (two tilt angles, rad, from the trocar's line towards the eye's centre) and
slides in it (depth, mm); the eye turns on its gimbal; the forceps' jaw opens and closes. The virtual cameras see the
result and tracking, the tissue and the view follow as from the real rig. Devices:

- ``keyboard`` and ``mouse``: the live window's keys and pointer (the viewer process sends them; :data:`KEYS_ENV`).
  Light pipe: W/S/A/D tilt, Q/E depth. Tool: the arrow keys tilt, R/F depth, space closes the jaw while held. Eye:
  I/K/J/L. P is the laser's foot pedal (``laser_fire`` while held: the endolaser fires on its press). V cycles the
  microscope's viewing system, pupil -> wide -> macular (:attr:`InputStage.on_viewing`). Mouse: drag
  with the left button to tilt the tool, the right button the light pipe; the wheel sets the tool's depth.
- ``gamepad`` (pygame; SDL's game-controller layout where SDL knows the pad, :class:`Gamepad`): the left stick tilts
  the tool, the right stick the light pipe (past a radial dead zone of 12 % of the stick's travel, at up to
  :data:`TILT_RATE_RAD_S` at full deflection), the right trigger (or shoulder button) pushes the tool in and the left
  one draws it back (up to :data:`DEPTH_RATE_MM_S`), button 0 (A) closes the jaw, button 1 (B) is the laser's pedal.
  Unplugged, the pad's inputs fall to rest and the run goes on (``input_lost``); plugged in again it is taken up
  (``input_recovered``). None plugged in at the start is the same: ``input_lost`` at the first tick, and the first
  pad plugged in during the run is taken up (``input_recovered``).

The tilts (keys, mouse, sticks) are about axes seen from above as the microscope's image's: right and up move the tip
right and up in the view (within 7 degrees on the trocar's line, 19 within 0.2 rad of it, further out the shaft's
slant turns them more).
- ``spacemouse`` (a 3Dconnexion 3D mouse through hidapi): its translation moves the tool's tip (x, y tilt; z
  depth), its rotation turns the eye.

In the photocoagulation mode the same window's keys (and the gamepad) drive the slit lamp instead: its key map is
``ocusim.live_slitlamp``'s (:data:`ocusim.live_slitlamp.SLITLAMP_KEYS`); P is its fire pedal there too.

A device that is not there (no 3D mouse, no window: a CI machine) is named in :attr:`InputStage.notes` and the run
goes on with the others (:func:`open_devices`); the instruments then hold still. A gamepad is waited for instead:
:class:`Gamepad` opens with none plugged in, and one plugged in later is taken up.
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from mechanical.maneuvers import ManeuverSample
from mechanical.rig import Rig
from ocusim.loop import Tick
from ocusim.state import SimState

__all__ = ["DEVICES", "KEYS_ENV", "MAX_TURN_RAD", "DeviceState", "Gamepad", "HandMotion", "InputStage", "SpaceMouse",
           "WindowInput", "combine", "hotplug_events", "open_devices"]

DEVICES = ("keyboard", "mouse", "gamepad", "spacemouse")
KEYS_ENV = "OCUSIM_VIEWER_EVENTS"  # the viewer sends its windows' key and pointer events to this Unix socket
TILT_RATE_RAD_S = 0.6  # a held key or a full stick turns a shaft this fast
DEPTH_RATE_MM_S = 6.0
EYE_RATE_RAD_S = 0.3
MARGIN_MM = 0.4  # a tip stays this far inside the eye's wall
MAX_TURN_RAD = 0.7  # a shaft turns at most this far from its trocar's inward line
MOUSE_RAD_PER_PX = 0.004
WHEEL_MM = 0.5
# 3Dconnexion's USB vendors (Logitech's 3D mice, and 3Dconnexion's own)
SPACEMOUSE_VENDORS = {0x046D: range(0xC603, 0xC640), 0x256F: range(0xC600, 0xC700)}


@dataclass
class DeviceState:
    """The rates the devices ask for now (rad/s, mm/s), and the moves they made since the last poll (rad, mm)."""

    tilt_rate: dict = field(default_factory=lambda: {"light": np.zeros(2), "tool": np.zeros(2)})
    depth_rate: dict = field(default_factory=lambda: {"light": 0.0, "tool": 0.0})
    eye_rate: np.ndarray = field(default_factory=lambda: np.zeros(2))
    tilt_step: dict = field(default_factory=lambda: {"light": np.zeros(2), "tool": np.zeros(2)})
    depth_step: dict = field(default_factory=lambda: {"light": 0.0, "tool": 0.0})
    jaw_closed: bool = False
    pedal: bool = False  # the laser's foot pedal, held
    viewing_presses: int = 0  # presses of the viewing system's key since the last poll


class HandMotion:
    """A maneuver driven by hand (``mechanical.maneuvers.Maneuver``'s interface, for ``VirtualRig``): the current
    tilt, depth and eye angles, changed by :meth:`move` and kept within the eye and the shafts.

    Args:
        rig: the rig (trocars, eye radius, shafts, gimbal stops). tool: the instrument in the tool trocar.
    """

    tremor = None
    source = None
    duration_s = 0.0

    def __init__(self, rig: Rig, tool: str | None = None):
        self.rig = rig
        self.name = "hands"
        self.tool = tool or rig.mount["tool"]
        self.where = "the input devices"
        self.tilt = {"light": np.zeros(2), "tool": np.zeros(2)}
        # start a third of the way to the far wall, in the middle of the eye's front half
        self.depth = {t: 0.45 * rig.eye_radius_mm for t in ("light", "tool")}
        self.eye = np.zeros(3)
        self.jaw = 1.0
        self._frames = {t: self._frame(t) for t in ("light", "tool")}
        self._tips = {t: self._tip(t) for t in ("light", "tool")}

    def keyframes_at(self, t: float) -> str:
        return "live input"

    def _frame(self, trocar: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The trocar (eye frame), its inward axis, and two unit axes across it (2, 3) whose directions seen from
        above are the rig's x and y: a tilt of (+, 0) moves the tip to the right in the microscope's view, (0, +)
        up (the microscope looks down the rig's -z, its image's right +x, its up +y: ``render.microscope``). Each is
        its rig axis tipped along z until square to the shaft, so the two are not square to each other; a shaft
        nearly level (the inward axis within 11.5 degrees of the xy plane) takes the rig's x and y made square to
        it instead."""
        p = np.asarray(self.rig.trocars[trocar], float)
        inward = np.asarray(self.rig.eye_center_mm, float) - p
        inward /= np.linalg.norm(inward)
        if abs(inward[2]) > 0.2:
            axes = [np.array([1.0, 0.0, -inward[0] / inward[2]]), np.array([0.0, 1.0, -inward[1] / inward[2]])]
        else:
            axes = []
            for e in np.eye(3):
                v = e - inward * float(inward @ e) - sum((u * float(u @ e) for u in axes), np.zeros(3))
                if np.linalg.norm(v) > 0.2:
                    axes.append(v)
                if len(axes) == 2:
                    break
        return p, inward, np.stack([v / np.linalg.norm(v) for v in axes])

    def turn_rad(self, trocar: str) -> float:
        """The shaft's angle from the trocar's inward line now, rad."""
        return float(np.linalg.norm(self._frames[trocar][2].T @ self.tilt[trocar]))

    def _tip(self, trocar: str) -> np.ndarray:
        p, inward, across = self._frames[trocar]
        turn = across.T @ self.tilt[trocar]  # the shaft turns by |turn| rad towards turn (square to the inward line)
        angle = float(np.linalg.norm(turn))
        d = inward * math.cos(angle) + (turn * (math.sin(angle) / angle) if angle > 1e-12 else 0.0)
        d /= np.linalg.norm(d)
        spec = self.rig.instruments[self.rig.mount["light"] if trocar == "light" else self.tool]
        depth = min(max(self.depth[trocar], 1.0), spec.length_mm - 1.0)
        # the farthest the tip may go along d and stay MARGIN_MM inside the sphere |x - c| = R
        R = self.rig.eye_radius_mm - MARGIN_MM
        q = p - np.asarray(self.rig.eye_center_mm, float)
        pd = float(q @ d)
        reach = -pd + math.sqrt(max(pd * pd - (float(q @ q) - R * R), 0.0))
        depth = min(depth, reach)
        self.depth[trocar] = depth
        return p + depth * d

    def move(self, dt: float, dev: DeviceState) -> None:
        """Apply the devices' rates over ``dt`` s and their steps; keep each shaft within :data:`MAX_TURN_RAD` of its
        trocar's inward line (the trocar's reach), the eye within 80 % of its stops."""
        for trocar in ("light", "tool"):
            self.tilt[trocar] = self.tilt[trocar] + dev.tilt_rate[trocar] * dt + dev.tilt_step[trocar]
            turn = self.turn_rad(trocar)
            if turn > MAX_TURN_RAD:
                self.tilt[trocar] = self.tilt[trocar] * (MAX_TURN_RAD / turn)
            self.depth[trocar] += dev.depth_rate[trocar] * dt + dev.depth_step[trocar]
            self._tips[trocar] = self._tip(trocar)
            dev.tilt_step[trocar] = np.zeros(2)
            dev.depth_step[trocar] = 0.0
        lim = 0.8 * np.asarray(self.rig.gimbal.limits_rad, float)
        self.eye[:2] = np.clip(self.eye[:2] + dev.eye_rate * dt, -lim[:2], lim[:2])
        self.jaw = 0.0 if dev.jaw_closed else 1.0

    def sample(self, t: float) -> ManeuverSample:
        return ManeuverSample(t=t, eye_rad=self.eye.copy(), eye_rate_rad_s=np.zeros(3),
                              light_tip_mm=self._tips["light"].copy(), tool_tip_mm=self._tips["tool"].copy(),
                              jaw=self.jaw)

    def sample_many(self, t: np.ndarray) -> ManeuverSample:
        n = len(np.atleast_1d(t))
        s = self.sample(0.0)
        return ManeuverSample(t=np.atleast_1d(t), eye_rad=np.tile(s.eye_rad, (n, 1)),
                              eye_rate_rad_s=np.zeros((n, 3)), light_tip_mm=np.tile(s.light_tip_mm, (n, 1)),
                              tool_tip_mm=np.tile(s.tool_tip_mm, (n, 1)), jaw=np.full(n, s.jaw))


class WindowInput:
    """The live window's keys and pointer, sent by the viewer process over a Unix datagram socket (keyboard and
    mouse). :attr:`path` goes into :data:`KEYS_ENV` before the window opens."""

    KEYS = {"W": ("light", 1, +1), "S": ("light", 1, -1), "A": ("light", 0, -1), "D": ("light", 0, +1),
            "UP": ("tool", 1, +1), "DOWN": ("tool", 1, -1), "LEFT": ("tool", 0, -1), "RIGHT": ("tool", 0, +1)}
    DEPTH = {"E": ("light", +1), "Q": ("light", -1), "R": ("tool", +1), "F": ("tool", -1)}
    EYE = {"I": (0, +1), "K": (0, -1), "J": (1, -1), "L": (1, +1)}
    VIEWING = "V"  # each press: the next viewing system

    def __init__(self, keyboard: bool = True, mouse: bool = True):
        self.keyboard, self.mouse = keyboard, mouse
        self._dir = tempfile.mkdtemp(prefix="ocusim-keys-")
        self.path = os.path.join(self._dir, "events")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setblocking(False)
        self.held: set[str] = set()
        self.other_keys: list[str] = []  # keys no instrument uses (a replay's pause, seek, speed, step)

    def poll(self, dev: DeviceState) -> float | None:
        """Read the events waiting; update ``dev``; the wall time of the first that moved something (None)."""
        first = None
        while True:
            try:
                data = self.sock.recv(256)
            except (BlockingIOError, OSError):
                break
            now = time.perf_counter()
            parts = data.decode(errors="replace").split()
            if not parts:
                continue
            kind, args = parts[0], parts[1:]
            moved = False
            if kind == "key_press" and args and not self.keyboard:
                self.other_keys.append(args[0])  # a tape's keys: nothing here moves the instruments
            elif kind in ("key_press", "key_release") and args and self.keyboard:
                key = args[0]
                (self.held.add if kind == "key_press" else self.held.discard)(key)
                moved = key in self.KEYS or key in self.DEPTH or key in self.EYE or key in ("SPACE", "P")
                if kind == "key_press" and key == self.VIEWING:
                    dev.viewing_presses += 1
                    moved = True  # an input: its latency runs to the first frame through the new system
                elif kind == "key_press" and not moved:
                    self.other_keys.append(key)
            elif kind == "drag" and len(args) == 3 and self.mouse:
                # the viewer's pixels, y down: a drag up moves the tip up in the view
                dx, dy, buttons = float(args[0]), float(args[1]), int(args[2])
                trocar = "tool" if buttons & 1 else "light" if buttons & 4 else None
                if trocar:
                    dev.tilt_step[trocar] = dev.tilt_step[trocar] + MOUSE_RAD_PER_PX * np.array([dx, -dy])
                    moved = True
            elif kind == "scroll" and args and self.mouse:
                dev.depth_step["tool"] += WHEEL_MM * float(args[0])
                moved = True
            if moved and first is None:
                first = now
        if self.keyboard:
            for trocar in ("light", "tool"):
                rate = np.zeros(2)
                for key, (tr, axis, sign) in self.KEYS.items():
                    if tr == trocar and key in self.held:
                        rate[axis] += sign * TILT_RATE_RAD_S
                dev.tilt_rate[trocar] = rate
                dev.depth_rate[trocar] = sum(sign * DEPTH_RATE_MM_S for key, (tr, sign) in self.DEPTH.items()
                                             if tr == trocar and key in self.held)
            eye = np.zeros(2)
            for key, (axis, sign) in self.EYE.items():
                if key in self.held:
                    eye[axis] += sign * EYE_RATE_RAD_S
            dev.eye_rate = eye
            dev.jaw_closed = "SPACE" in self.held
            dev.pedal = "P" in self.held
        return first

    def close(self) -> None:
        """Close the socket and remove its folder (again: nothing)."""
        self.sock.close()
        for p in (self.path,):
            if os.path.exists(p):
                os.unlink(p)
        if os.path.isdir(self._dir):
            os.rmdir(self._dir)


class Gamepad:
    """A gamepad through pygame (SDL's dummy video driver: no window of its own), unplugged and plugged in again
    while the run goes on.

    A pad SDL knows (its game-controller database, or SDL's own drivers: Xbox, PlayStation, Switch pads...) is read
    through SDL's game-controller API, whatever order its raw axes come in: the left stick, the right stick, the
    triggers (0 at rest), the A / B buttons (0, 1) and the shoulder buttons. Any other joystick is read
    raw, in the Linux xpad driver's order: axes 0, 1 the left stick, 3, 4 the right, 2 and 5 the triggers (-1 at
    rest); with fewer than six axes 2, 3 are the right stick and the shoulder buttons 4, 5 slide the tool.

    A stick's deflection goes through a radial dead zone (:attr:`DEAD` of its travel reads 0, the rest is scaled so
    that the rate grows from 0 at its edge to full at full deflection, never beyond), a trigger's through
    :attr:`TRIGGER_DEAD`: a pad at rest moves nothing. Stick up (SDL's negative y) is +y, as the arrow keys.

    The pad unplugged: its rates and buttons drop to rest at once (the instruments hold still, the pedal is let go)
    and :meth:`take_events` tells ``input_lost``; a pad plugged in (the same or another) is taken up, and tells
    ``input_recovered``. None plugged in at the start is the same: :meth:`take_events` tells ``input_lost`` (no
    gamepad found) at once, the inputs rest, and the first pad plugged in during the run is taken up
    (``input_recovered``): SDL hears of it (its ``JOYDEVICEADDED``, its count of joysticks) in the event pump that
    each :meth:`poll` runs (while none is there, a poll costs a fifth of one that reads a pad).

    Raises:
        OSError: SDL cannot start its joysticks or its events (the message says why). ImportError: no pygame.
    """

    DEAD = 0.12  # a stick's radial dead zone, of its travel
    TRIGGER_DEAD = 0.05
    source = "gamepad"

    def __init__(self):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        # the loop's process has no window: its joystick events count (SDL drops them for an unfocused window)
        os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
        import pygame
        from pygame._sdl2 import controller

        self.pygame, self.controller = pygame, controller
        # quit at close only what this opened (pygame quits a subsystem that another part of the process holds)
        self._started = (not pygame.joystick.get_init(), not controller.get_init())
        try:
            pygame.display.init()  # SDL's events (a pad's comings and goings) need its video subsystem
            pygame.joystick.init()
            controller.init()
        except pygame.error as e:  # a video driver SDL does not have (SDL_VIDEODRIVER), no joystick support
            self._quit()
            raise OSError(f"SDL cannot start its joysticks ({e})") from e
        pygame.event.pump()
        self.js = self.pad = None
        self.name = ""
        self._events: list[tuple[str, dict]] = []
        if pygame.joystick.get_count() > 0:
            try:
                self._take(0)
            except pygame.error:  # gone again before it could be opened
                self._drop()
        if self.js is None:  # none yet: the first plugged in is taken up (``input_recovered``)
            self._events.append(("input_lost", {"source": self.source,
                                                "reason": "no gamepad found (pygame sees no joystick)"}))
        pygame.event.get()  # the pads' arrivals at start: no news
        self._last = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, False)  # at rest: a first poll at rest is no move
        self._dev = None

    @property
    def connected(self) -> bool:
        """Whether a pad is plugged in and read now."""
        return self.js is not None

    def _take(self, index: int) -> None:
        if self.controller.is_controller(index):
            self.pad = self.controller.Controller(index)
            self.js = self.pad.as_joystick()
        else:
            self.pad = None
            self.js = self.pygame.joystick.Joystick(index)
        self.instance = self.js.get_instance_id()
        self.name = self.js.get_name()
        self.layout = "controller" if self.pad is not None else "joystick"
        pg = self.pygame
        self._ids = (pg.CONTROLLER_AXIS_LEFTX, pg.CONTROLLER_AXIS_LEFTY, pg.CONTROLLER_AXIS_RIGHTX,
                     pg.CONTROLLER_AXIS_RIGHTY, pg.CONTROLLER_AXIS_TRIGGERLEFT, pg.CONTROLLER_AXIS_TRIGGERRIGHT,
                     pg.CONTROLLER_BUTTON_LEFTSHOULDER, pg.CONTROLLER_BUTTON_RIGHTSHOULDER, pg.CONTROLLER_BUTTON_A,
                     pg.CONTROLLER_BUTTON_B)

    def _drop(self) -> None:
        for h in (self.pad, self.js):
            if h is not None:
                try:
                    h.quit()
                except self.pygame.error:  # already gone with the device
                    pass
        self.pad = self.js = None

    def _present(self) -> bool:
        """Whether the pad read now is still plugged in, asked of SDL rather than told by its events."""
        if self.pad is not None:
            return bool(self.pad.attached())
        for i in range(self.pygame.joystick.get_count()):
            try:
                js = self.pygame.joystick.Joystick(i)  # pygame hands back its own object for the pad it holds
            except self.pygame.error:  # another device that cannot be opened: not this one
                continue
            if js is self.js or js.get_instance_id() == self.instance:
                return True
            js.quit()
        return False

    def _hotplug(self) -> None:
        """Take the device events waiting: the pad gone, a pad come."""
        pg = self.pygame
        try:
            events = pg.event.get()  # nothing else in this process reads pygame's queue: drained, never left to fill
        except (SystemError, KeyError):
            # pygame 2.6 fails on the removal of a device whose arrival it never converted (plugged in and out
            # between two polls: a bouncing plug), and the events it had taken from SDL are lost with it
            events = None
        if self.js is not None:
            if events is None:
                gone = not self._present()
            else:
                gone = any(e.type == pg.JOYDEVICEREMOVED and e.instance_id == self.instance for e in events)
            if gone:
                name = self.name
                self._drop()
                self._events.append(("input_lost", {"source": self.source, "reason": f"{name!r} unplugged"}))
        if self.js is None and pg.joystick.get_count() > 0:
            try:
                self._take(0)
            except pg.error:  # gone again before it could be opened: the next poll looks again
                self._drop()
                return
            self._events.append(("input_recovered", {"source": self.source, "name": self.name}))

    def take_events(self) -> list[tuple[str, dict]]:
        """The pad's comings and goings since the last call: ``("input_lost", {"source", "reason"})``,
        ``("input_recovered", {"source", "name"})`` (the stage adds the time and ``lost_s``)."""
        out, self._events = self._events, []
        return out

    def _stick(self, x: float, y: float) -> tuple[float, float]:
        m = math.hypot(x, y)
        if m <= self.DEAD:
            return 0.0, 0.0
        k = min((m - self.DEAD) / (1.0 - self.DEAD), 1.0) / m
        return x * k, y * k

    def _trigger(self, v: float) -> float:
        return min(max((v - self.TRIGGER_DEAD) / (1.0 - self.TRIGGER_DEAD), 0.0), 1.0)

    def _read(self) -> tuple[tuple[float, float], tuple[float, float], float, float, bool, bool]:
        """(left stick, right stick, push, pull, button A, button B): sticks in -1..1 with +y up, push/pull 0..1."""
        if self.pad is not None:
            c, (lx, ly, rx, ry, lt, rt, lb, rb, a, b) = self.pad, self._ids
            full = 32767.0  # SDL's int16 counts, -32768 taken as -32767: full left or up as full right or down
            left = self._stick(max(c.get_axis(lx), -32767) / full, -max(c.get_axis(ly), -32767) / full)
            right = self._stick(max(c.get_axis(rx), -32767) / full, -max(c.get_axis(ry), -32767) / full)
            push = 1.0 if c.get_button(rb) else self._trigger(c.get_axis(rt) / full)
            pull = 1.0 if c.get_button(lb) else self._trigger(c.get_axis(lt) / full)
            return left, right, push, pull, bool(c.get_button(a)), bool(c.get_button(b))
        js = self.js
        n = js.get_numaxes()
        buttons = [bool(js.get_button(i)) for i in range(js.get_numbuttons())]

        def ax(i):
            return float(js.get_axis(i)) if i < n else 0.0

        def button(i):
            return buttons[i] if i < len(buttons) else False

        left = self._stick(ax(0), -ax(1))
        if n >= 6:
            right = self._stick(ax(3), -ax(4))
            push, pull = self._trigger((ax(5) + 1) / 2), self._trigger((ax(2) + 1) / 2)
        else:
            right = self._stick(ax(2), -ax(3))
            push = pull = 0.0
        push, pull = max(push, float(button(5))), max(pull, float(button(4)))
        return left, right, push, pull, button(0), button(1)

    def poll(self, dev: DeviceState) -> float | None:
        """Read the pad into ``dev`` (tool tilt rate from the left stick, light pipe's from the right, tool depth
        rate from the triggers, jaw, pedal); the wall time if anything changed since the last poll (None)."""
        self.pygame.event.pump()
        self._hotplug()
        if self.js is None:
            left = right = (0.0, 0.0)
            push = pull = 0.0
            jaw = pedal = False
        else:
            left, right, push, pull, jaw, pedal = self._read()
        state = (*left, *right, push, pull, jaw, pedal)
        moved = state != self._last
        if moved or dev is not self._dev:  # the same state into the same DeviceState: nothing to write (1 kHz)
            dev.tilt_rate["tool"] = np.array((TILT_RATE_RAD_S * left[0], TILT_RATE_RAD_S * left[1]))
            dev.tilt_rate["light"] = np.array((TILT_RATE_RAD_S * right[0], TILT_RATE_RAD_S * right[1]))
            dev.depth_rate["tool"] = DEPTH_RATE_MM_S * (push - pull)
            dev.jaw_closed, dev.pedal = jaw, pedal
            self._dev = dev
        self._last = state
        return time.perf_counter() if moved else None

    def _quit(self) -> None:
        joystick, controller = self._started
        if controller:
            self.controller.quit()
        if joystick:
            self.pygame.joystick.quit()

    def close(self) -> None:
        self._drop()
        self._quit()


class SpaceMouse:
    """A 3Dconnexion 3D mouse through hidapi (six axes in reports 1 and 2, or all six in report 1).

    Raises:
        OSError: none connected, or it cannot be opened (permissions: a udev rule for hidraw).
    """

    FULL = 350.0  # counts at full deflection

    def __init__(self):
        import hid

        found = [d for d in hid.enumerate() if d["product_id"] in SPACEMOUSE_VENDORS.get(d["vendor_id"], ())]
        if not found:
            raise OSError("no 3D mouse found (hidapi sees no 3Dconnexion device)")
        self.dev = hid.device()
        try:
            self.dev.open_path(found[0]["path"])
        except OSError as e:
            raise OSError(f"3D mouse {found[0].get('product_string')!r} cannot be opened ({e}): a udev rule giving "
                          "access to its hidraw device is needed") from e
        self.dev.set_nonblocking(1)
        self.name = found[0].get("product_string") or "3D mouse"
        self.t = np.zeros(3)
        self.r = np.zeros(3)

    def poll(self, dev: DeviceState) -> float | None:
        moved = None
        while True:
            data = self.dev.read(13)
            if not data:
                break
            moved = time.perf_counter()
            vals = np.frombuffer(bytes(data[1:13]), "<i2").astype(float) / self.FULL
            if data[0] == 1:
                self.t = vals[:3]
                if len(vals) >= 6 and len(data) >= 13:
                    self.r = vals[3:6]
            elif data[0] == 2:
                self.r = vals[:3]
        t, r = np.clip(self.t, -1, 1), np.clip(self.r, -1, 1)
        dev.tilt_rate["tool"] = TILT_RATE_RAD_S * np.array([t[0], -t[1]])
        dev.depth_rate["tool"] = -DEPTH_RATE_MM_S * t[2]
        dev.eye_rate = EYE_RATE_RAD_S * np.array([r[0], r[1]])
        return moved

    def close(self) -> None:
        self.dev.close()


def open_devices(names: list[str], window: bool) -> tuple[list, list[str], WindowInput | None]:
    """Open the named devices (:data:`DEVICES`); those not there are named in the notes, never fatal. A gamepad
    opens with none plugged in (:class:`Gamepad` waits for one and tells of it at the first tick), unless SDL
    cannot read joysticks at all.

    Returns:
        (devices, notes, the window's input or None).
    """
    devices, notes = [], []
    win = None
    if "keyboard" in names or "mouse" in names:
        if window:
            win = WindowInput(keyboard="keyboard" in names, mouse="mouse" in names)
            devices.append(win)
        else:
            notes.append("keyboard and mouse come through the live window: without --window they are off")
    for name, cls in (("gamepad", Gamepad), ("spacemouse", SpaceMouse)):
        if name in names:
            try:
                devices.append(cls())
            except (OSError, ImportError) as e:
                notes.append(f"{name}: {e}; going on without it")
    return devices, notes, win


class InputStage:
    """Polls the devices and moves the :class:`HandMotion` every physics tick (before the rig steps); the forceps'
    jaw follows as a control, and the laser's pedal is the ``laser_fire`` control (set, from the source ``input``,
    when it changes). Registers each move's arrival (wall clock) with ``latency`` (``ocusim.latency``). Each device
    polls into a ``DeviceState`` of its own and :func:`combine` sums them; a device unplugged or plugged in again
    is an event and a line in :attr:`notes` (:func:`hotplug_events`).

    Each press of the viewing system's key (V) moves :attr:`viewing` to the next of ``render.VIEWING_SYSTEMS`` and
    calls ``on_viewing(t, viewing)`` at the tick that read it (the live run records it and tells its view).

    Args:
        viewing: the viewing system the run starts with (``[render] viewing``).
    """

    name = "inputs"

    def __init__(self, motion: HandMotion, devices: list, latency=None, notes: list[str] | None = None,
                 viewing: str = "pupil"):
        from render import VIEWING_SYSTEMS

        if viewing not in VIEWING_SYSTEMS:
            raise ValueError(f"viewing = {viewing!r}: one of {', '.join(VIEWING_SYSTEMS)}")
        self.motion, self.devices, self.latency = motion, devices, latency
        self.state = DeviceState()  # what the devices ask for together (each polls into its own)
        self._states = [DeviceState() for _ in devices]
        self.notes = list(notes or [])
        if devices and not any(getattr(d, "connected", True) for d in devices):  # a gamepad waited for, alone
            self.notes.append("no input device: the instruments hold still until a gamepad is plugged in")
        self.moves = 0
        self._pedal = False
        self._lost_at: dict[str, float] = {}
        self._systems = VIEWING_SYSTEMS
        self.viewing = viewing
        self.on_viewing = None  # called with (t, viewing) at each change

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        first = None
        for d, st in zip(self.devices, self._states, strict=True):
            at = d.poll(st)
            if at is not None:
                first = at if first is None else min(first, at)
        if first is not None:
            self.moves += 1
            if self.latency is not None:
                self.latency.device_input(first)
        combine(self._states, self.state)
        hotplug_events(self.devices, tick.t, sim, self.notes, self._lost_at)
        self.motion.move(tick.dt, self.state)
        if self.state.pedal != self._pedal:
            self._pedal = self.state.pedal
            sim.controls.set(tick.t, "input", laser_fire=self._pedal)
        while self.state.viewing_presses:
            self.state.viewing_presses -= 1
            self.viewing = self._systems[(self._systems.index(self.viewing) + 1) % len(self._systems)]
            if self.on_viewing is not None:
                self.on_viewing(tick.t, self.viewing)

    def close(self) -> None:
        for d in self.devices:
            d.close()


def combine(states: list[DeviceState], out: DeviceState) -> DeviceState:
    """Several devices at once into ``out``: their rates summed, their steps (and presses) added to those ``out``
    holds and taken from theirs, a jaw or a pedal held if any holds it. A device at rest adds nothing, so a keyboard
    still moves the instruments beside a gamepad at rest.

    Returns:
        ``out``.
    """
    for trocar in ("light", "tool"):
        out.tilt_rate[trocar] = sum((s.tilt_rate[trocar] for s in states), np.zeros(2))
        out.depth_rate[trocar] = float(sum(s.depth_rate[trocar] for s in states))
        out.tilt_step[trocar] = out.tilt_step[trocar] + sum((s.tilt_step[trocar] for s in states), np.zeros(2))
        out.depth_step[trocar] += float(sum(s.depth_step[trocar] for s in states))
        for s in states:
            s.tilt_step[trocar] = np.zeros(2)
            s.depth_step[trocar] = 0.0
    out.eye_rate = sum((s.eye_rate for s in states), np.zeros(2))
    out.jaw_closed = any(s.jaw_closed for s in states)
    out.pedal = any(s.pedal for s in states)
    out.viewing_presses += sum(s.viewing_presses for s in states)
    for s in states:
        s.viewing_presses = 0
    return out


def hotplug_events(devices: list, t: float, sim: SimState, notes: list[str], lost_at: dict[str, float]) -> None:
    """The devices' comings and goings (a device's ``take_events``, :class:`Gamepad`'s) as events at ``t`` (s,
    simulated) in ``sim.events``, ``input_recovered`` with how long it was lost (``lost_s``, simulated); each also a
    line in ``notes``. ``lost_at`` holds the sources lost now and since when (the caller keeps it between ticks)."""
    for d in devices:
        take = getattr(d, "take_events", None)
        for kind, data in take() if take is not None else ():
            source = data["source"]
            if kind == "input_lost":
                lost_at[source] = t
                sim.events.add(t, kind, source=source, reason=data["reason"])
                notes.append(f"{source}: {data['reason']} at t = {t:.3f} s; its inputs at rest until one is "
                             f"plugged in")
            else:
                lost_s = t - lost_at.pop(source, t)
                sim.events.add(t, kind, source=source, lost_s=lost_s)
                notes.append(f"{source}: {data['name']!r} plugged in at t = {t:.3f} s, taken up "
                             f"({lost_s:.3f} s without)")
