"""``ocusim run --mode photocoagulation``: the slit-lamp laser mode live, its session file, and what its replay reads.

The mode (``ocusim.modes.photocoagulation``) is built over a live source of slit-lamp settings instead of its
script: :class:`LiveSlitLamp` holds the settings that the input devices (:class:`SlitLampInputStage`: the window's
keys, a gamepad) or, with ``script``, the exercise's scripted barrage (``ocusim.laser_script``) set each physics
tick. Whatever sets them, every change of the whole ``mechanical.slitlamp.SlitLampSettings`` (the lamp's position,
the lens's joystick, the micromanipulator, the slit, the laser and its pedal) is written on
:data:`SETTINGS_TOPIC` at its tick (:class:`SettingsRecorderStage`): the session's inputs, which
``ocusim session replay`` plays back as a script (:func:`recorded_script`), so that the replay fires the same shots
at the same ticks. The burned retina's texels are the session's tissue (:class:`RetinaTissue`): their SHA-256 every
simulated second and at the end, on ``/session/tissue``, which ``--check`` compares bit for bit.

Keys in the window (:data:`SLITLAMP_KEYS`; held keys move at a rate, the others step once a press):

=================================  ==========================================================================
keys                               what
=================================  ==========================================================================
A / D, W / S, Q / E                the slit lamp's base: sideways (x), forwards and back (y), focus (z)
arrow keys, Z / X                  the contact lens's joystick: latitude (UP / DOWN), longitude (LEFT / RIGHT),
                                   its spin about its axis
J / L, K / I                       the laser's micromanipulator mirror (x, y)
BRACKETLEFT / BRACKETRIGHT         the slit's width (narrower / wider)
MINUS / EQUAL                      the slit's height
COMMA / PERIOD                     the slit's angle
N / M                              magnification down / up (5, 8, 12, 20, 32 x)
Y / U                              the lamp's power down / up
F / R                              the laser's power down / up (:data:`POWER_STEP_MW` a press)
G / T                              the laser's duration down / up (:data:`DURATION_STEP_MS` a press)
C / V                              the laser's spot smaller / larger (:data:`SPOT_STEP_UM` a press)
_1 .. _5                           the pattern: 1 x 1 (single shots) .. 5 x 5 (spots 20 ms, clamped to 10-30 ms)
H                                  the laser ready / standby (standby: the pedal fires the aiming beam only)
B                                  the microscope's stereo variator: 13 / 4.5 degrees (both eyes through a mirror)
P (held)                           the fire pedal
=================================  ==========================================================================

A gamepad (``ocusim.stages.inputs.Gamepad``: SDL's game-controller layout, a radial dead zone of 12 % of a stick's
travel): the left stick moves the base (right +x, up +y as D and W, up to :data:`BASE_MM_S` at full deflection), the
right trigger focuses in (+z, as E) and the left one out (up to :data:`FOCUS_MM_S`), the right stick the lens's
joystick (right +longitude, up +latitude, as the arrow keys, up to :data:`LENS_RAD_S`), button 1 (B) is the fire
pedal. Each setting stops at its range's end. Unplugged, the pad's inputs fall to rest (the pedal let go) and the lamp
holds still (``input_lost``); plugged in again it is taken up (``input_recovered``). A run started with none plugged
in waits for one the same way (``input_lost`` at its first tick, ``input_recovered`` when one is plugged in).

Over the serial link (:class:`LinkSlitLampStage`, ``ocusim run --mode photocoagulation --link URL``) the sensor card's
channels (``mechanical/link/data/link.toml``) set the slit lamp as the seed's potentiometers did: the base's three
translations (about the lamp's rest position), the lens's three-axis joystick (its tilt's size is the latitude, its
direction the longitude, its third axis the lens's spin), the micromanipulator, the slit's width, height and angle,
the spot, the magnification and lamp selectors (the card's five positions are the lamp's five), the pattern
selector, the power and duration interrupters (one step a press, as the keys) and their absolute knobs, the
microscope's stereo variator and the laser's ready key (latching switches: the state they are in), and the
pedal. Every change of the pedal and of the interrupters is played (``mechanical.link.SwitchTimeline``:
spaced as the card sampled them, each held a tick at least), so a press released before the next poll still fires
its shot or takes its step, and N presses between two polls are N. A card that sends changes faster than the ticks
take them (a bouncing switch, a faulty card) loses the oldest waiting ones beyond a second of its samples, never the
last (``switch_changes_dropped`` events, :attr:`LinkSlitLampStage.dropped`). A value the reader holds while the device
is lost is not applied (the last good one stays); the link's events (``input_lost``, ``input_recovered``,
``link_errors``) go into the session.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from mechanical.slitlamp import MAGNIFICATIONS, PATTERN_DURATION_MS, SlitLampError, SlitLampSettings
from ocusim.errors import ConfigError
from ocusim.loop import Tick
from ocusim.state import SimState

__all__ = ["DURATION_STEP_MS", "LINK_SENSORS", "POWER_STEP_MW", "SETTINGS_TOPIC", "SLITLAMP_KEYS", "SPOT_STEP_UM",
           "LinkSlitLampStage", "LiveSlitLamp", "RetinaTissue", "RetinaView", "SettingsRecorderStage",
           "SlitLampInputStage", "recorded_script", "settings_schema"]

SETTINGS_TOPIC = "/slitlamp/settings"
POWER_STEP_MW = 25.0
DURATION_STEP_MS = 10.0
SPOT_STEP_UM = 50.0
BASE_MM_S = 4.0  # a held key (or a full stick) moves the slit lamp's base this fast
FOCUS_MM_S = 3.0
LENS_RAD_S = 0.4
SPIN_RAD_S = 0.8
AIM_RAD_S = 0.03
SLIT_MM_S = 3.0
ANGLE_RAD_S = 0.8
LAMP_PER_S = 0.5

# held keys: setting -> (rate a second, key down, key up)
_HELD = {"x_mm": (BASE_MM_S, "A", "D"), "y_mm": (BASE_MM_S, "S", "W"), "z_mm": (FOCUS_MM_S, "Q", "E"),
         "lens_latitude_rad": (LENS_RAD_S, "DOWN", "UP"), "lens_longitude_rad": (LENS_RAD_S, "LEFT", "RIGHT"),
         "lens_spin_rad": (SPIN_RAD_S, "Z", "X"), "aim_x_rad": (AIM_RAD_S, "J", "L"),
         "aim_y_rad": (AIM_RAD_S, "K", "I"), "slit_width_mm": (SLIT_MM_S, "BRACKETLEFT", "BRACKETRIGHT"),
         "slit_height_mm": (SLIT_MM_S, "MINUS", "EQUAL"), "slit_angle_rad": (ANGLE_RAD_S, "COMMA", "PERIOD"),
         "lamp": (LAMP_PER_S, "Y", "U")}
# pressed keys: setting -> (step a press, key down, key up)
_STEPS = {"laser_power_mw": (POWER_STEP_MW, "F", "R"), "laser_duration_ms": (DURATION_STEP_MS, "G", "T"),
          "laser_spot_um": (SPOT_STEP_UM, "C", "V")}
SLITLAMP_KEYS = ("base A/D W/S Q/E; lens arrows, Z/X spin; mirror J/L K/I; slit width [ ], height - =, angle , .; "
                 "magnification N/M; lamp Y/U; laser power F/R, duration G/T, spot C/V; pattern 1..5; ready H; "
                 "stereo variator B; pedal P (held)")
_RANGES = {f.name: f.metadata.get("range") for f in dataclasses.fields(SlitLampSettings)}


def _clamp(name: str, value: float) -> float:
    rng = _RANGES[name]
    return float(min(max(value, rng.lo), rng.hi))


def settings_schema() -> dict:
    """The JSON schema of a :data:`SETTINGS_TOPIC` message: ``{"t": s, "settings": {name: value}}`` (every field
    of ``mechanical.slitlamp.SlitLampSettings``, its unit in its name)."""
    props = {}
    for f in dataclasses.fields(SlitLampSettings):
        kind = {bool: "boolean", int: "integer"}.get(type(f.default), "number")
        props[f.name] = {"type": kind}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "ocusim.SlitLampSettings",
            "description": "The slit lamp's and its laser's settings (mechanical.slitlamp.SlitLampSettings) from t "
                           "(s) on: the photocoagulation session's inputs.",
            "type": "object", "properties": {"t": {"type": "number"},
                                             "settings": {"type": "object", "properties": props,
                                                          "additionalProperties": False}},
            "required": ["t", "settings"], "additionalProperties": False}


class LiveSlitLamp:
    """The slit lamp's settings now, as ``ocusim.stages.slitlamp.SlitLampStage`` reads a script (``at(t)``, ``name``):
    the same object until something sets new ones (:meth:`set`), so the stage publishes only changes.

    Args:
        initial: the settings at the start. name: the source the controls carry (``input``, ``link``).
        script: a ``SlitLampScript`` that drives the settings instead (the scripted barrage), or None.
    """

    def __init__(self, initial: SlitLampSettings, name: str = "input", script=None):
        self.settings, self.name, self.script = initial, name, script
        if script is not None:
            self.settings = script.at(0.0)
            self.name = script.name

    def at(self, t: float) -> SlitLampSettings:
        if self.script is not None:
            self.settings = self.script.at(t)
        return self.settings

    def set(self, **changes) -> None:
        """New settings from ``changes`` (each clamped to its range by the caller; checked here).

        Raises:
            SlitLampError: a value out of range, settings that do not fit together.
        """
        self.settings = self.settings.replace(**changes)

    @property
    def end_s(self) -> float:
        return math.inf if self.script is None else self.script.end_s


class SlitLampInputStage:
    """Each physics tick (before the slit-lamp stage): the devices polled and the settings moved (see the module
    docstring's key map). ``devices`` are ``ocusim.stages.inputs.WindowInput`` (its held keys) and
    ``ocusim.stages.inputs.Gamepad`` (its sticks, each device through a ``DeviceState`` of its own, summed: the
    keys still move the lamp beside a gamepad at rest). Each input that changes the settings (a key pressed or let
    go, a stick moved) registers its arrival with ``latency`` at the tick that applies it
    (``ocusim.latency.LatencyTracker.input_applied``: the first view frame at or after it shows it). A gamepad
    unplugged or plugged in again (or first plugged in after the start) is an ``input_lost`` / ``input_recovered``
    event and a line in :attr:`notes` (``ocusim.stages.inputs.hotplug_events``); while it is gone its sticks are at
    rest."""

    name = "inputs"

    def __init__(self, lamp: LiveSlitLamp, devices: list, latency=None):
        from ocusim.stages.inputs import DeviceState

        self.lamp, self.devices, self.latency = lamp, devices, latency
        self.state = DeviceState()  # the devices other than the window's keys, together
        self._states = [DeviceState() for _ in devices]
        self._held: set[str] = set()
        self._lost_at: dict[str, float] = {}
        self.notes: list[str] = []
        if devices and not any(getattr(d, "connected", True) for d in devices):  # a gamepad waited for, alone
            self.notes.append("no input device: the slit lamp holds still until a gamepad is plugged in")
        self.moves = 0

    def open(self, sim: SimState) -> None:
        pass

    def run(self, tick: Tick, sim: SimState) -> None:
        from ocusim.stages.inputs import WindowInput, combine, hotplug_events

        keys: set[str] = set()
        pads = []
        arrival = None  # when the first device event of this poll that may have changed something came
        for d, state in zip(self.devices, self._states, strict=True):
            at = d.poll(state)
            if isinstance(d, WindowInput):
                keys |= d.held
                d.other_keys.clear()
            else:
                pads.append(state)
                if at is not None:
                    arrival = at if arrival is None else min(arrival, at)
        if keys != self._held:  # a key pressed or let go: read at this poll
            at = time.perf_counter()
            arrival = at if arrival is None else min(arrival, at)
        st = combine(pads, self.state)
        hotplug_events(self.devices, tick.t, sim, self.notes, self._lost_at)
        pressed = keys - self._held
        self._held = keys
        s = self.lamp.settings
        ch: dict = {}
        dt = tick.dt
        for name, (rate, down, up) in _HELD.items():
            v = (up in keys) - (down in keys)
            if v:
                ch[name] = _clamp(name, getattr(s, name) + v * rate * dt)
        # a gamepad: left stick the base, triggers the focus, right stick the lens
        if pads:
            from ocusim.stages.inputs import DEPTH_RATE_MM_S, TILT_RATE_RAD_S

            # the gamepad's deflections (-1..1, past its dead zone), as the vitrectomy mode's rates carry them
            left, right = st.tilt_rate["tool"] / TILT_RATE_RAD_S, st.tilt_rate["light"] / TILT_RATE_RAD_S
            moves = {"x_mm": BASE_MM_S * left[0], "y_mm": BASE_MM_S * left[1],
                     "z_mm": FOCUS_MM_S * st.depth_rate["tool"] / DEPTH_RATE_MM_S,
                     "lens_longitude_rad": LENS_RAD_S * right[0], "lens_latitude_rad": LENS_RAD_S * right[1]}
            for name, rate in moves.items():
                if rate:
                    ch[name] = _clamp(name, ch.get(name, getattr(s, name)) + float(rate) * dt)
        for name, (step, down, up) in _STEPS.items():
            v = (up in pressed) - (down in pressed)
            if v:
                ch[name] = _clamp(name, getattr(s, name) + v * step)
        if "M" in pressed or "N" in pressed:
            i = MAGNIFICATIONS.index(s.magnification) + (1 if "M" in pressed else -1)
            ch["magnification"] = MAGNIFICATIONS[min(max(i, 0), len(MAGNIFICATIONS) - 1)]
        if "H" in pressed:
            ch["laser_ready"] = not s.laser_ready
        if "B" in pressed:
            ch["stereo_reduced"] = not s.stereo_reduced
        for n in range(1, 6):
            if f"_{n}" in pressed:
                ch["pattern_rows"] = ch["pattern_cols"] = n
        rows = ch.get("pattern_rows", s.pattern_rows) * ch.get("pattern_cols", s.pattern_cols)
        if rows > 1:
            lo, hi = PATTERN_DURATION_MS
            d = ch.get("laser_duration_ms", s.laser_duration_ms)
            if not lo <= d <= hi:
                ch["laser_duration_ms"] = min(max(d, lo), hi) if "pattern_rows" not in ch else 20.0
        fire = "P" in keys or st.pedal
        if fire != s.fire:
            ch["fire"] = fire
        ch = {k: v for k, v in ch.items() if getattr(s, k) != v}
        if ch:
            self.lamp.set(**ch)
            self.moves += 1
            if self.latency is not None and arrival is not None:
                # an input (a key, a stick) that changed the settings at this tick: the first frame at or after it
                # shows it (a held key's later moves are that press's)
                self.latency.input_applied(tick.index, arrival)

    def close(self) -> None:
        for d in self.devices:
            d.close()


# sensor card channel -> the slit-lamp setting it sets (absolute channels)
LINK_SENSORS = {"slit_lamp_x_mm": "x_mm", "slit_lamp_y_mm": "y_mm", "slit_lamp_z_mm": "z_mm",
                "mirror_x_rad": "aim_x_rad", "mirror_y_rad": "aim_y_rad", "slit_width_mm": "slit_width_mm",
                "slit_height_mm": "slit_height_mm", "slit_angle_rad": "slit_angle_rad",
                "laser_spot_um": "laser_spot_um", "lamp": "lamp"}
_LINK_STEPS = {"laser_power_up": ("laser_power_mw", POWER_STEP_MW),
               "laser_power_down": ("laser_power_mw", -POWER_STEP_MW),
               "laser_duration_up": ("laser_duration_ms", DURATION_STEP_MS),
               "laser_duration_down": ("laser_duration_ms", -DURATION_STEP_MS)}
# channels named as the settings they set (absolute)
_LINK_ABSOLUTE = ("lens_spin_rad", "laser_power_mw", "laser_duration_ms")
# latching switches named as the settings they set (the state the card sends, not its changes)
LINK_LATCHES = ("stereo_reduced", "laser_ready")


class LinkSlitLampStage:
    """Each physics tick (before the slit-lamp stage): the serial link's sensor channels polled
    (``mechanical.link.LinkReader``, never blocking) and applied to the settings (see the module docstring).

    The built-in card also sets the lens's spin (``lens_spin_rad``: the lens joystick's third axis), the pattern
    (``pattern``: n x n), the laser's power and duration absolutely (``laser_power_mw``, ``laser_duration_ms``),
    beside the power and duration interrupters, and by two latching switches the microscope's stereo variator
    (``stereo_reduced``) and the laser's ready key (``laser_ready``); a pattern's duration is held within its spots'
    range. A card without some of these channels sends nothing for them, and those settings stay as the host has
    them.

    Args:
        lamp: the live settings. url: the link's pyserial URL (None: set :attr:`url` before :meth:`open`).
            description: the link's description (default the built-in ``mechanical/link/data/link.toml``).
            latency: where each change's arrival is registered, at the tick that applies it
                (``ocusim.latency.LatencyTracker.input_applied``).

    Raises:
        mechanical.link.LinkError: the port cannot be opened (at :meth:`open`).
    """

    name = "inputs"

    def __init__(self, lamp: LiveSlitLamp, url: str | None, description=None, latency=None):
        from mechanical.link import SwitchTimeline, load_link_description
        from ocusim.stages.link import SwitchDropReport

        self.lamp, self.url, self.latency = lamp, url, latency
        self.description = description or load_link_description()
        self.reader = None
        self.moves = 0
        self._rest = SlitLampSettings()
        # the pedal and the interrupters: each change of each played at the ticks (a press never lost in a poll)
        hz = self.description.settings.sensor_hz
        self._switches = {name: SwitchTimeline(hz) for name in ("laser_fire", *_LINK_STEPS)}
        self._drops = SwitchDropReport("link")
        self._tilt = [0.0, 0.0]
        # the latching switches' changes in the card's sample order, each applied once every pedal or interrupter
        # change sampled before it has played (a press then fires in the state the card had when it was pressed)
        self._latched: deque = deque()

    def open(self, sim: SimState) -> None:
        from mechanical.link import LinkReader

        self.reader = LinkReader(self.url, self.description, source="link")
        self.reader.open()

    @property
    def pending(self) -> int:
        """The pedal's and the interrupters' changes received and not applied yet (see the module docstring)."""
        return sum(t.pending for t in self._switches.values())

    @property
    def switches(self) -> dict:
        """The pedal's and the interrupters' timelines (name -> ``mechanical.link.SwitchTimeline``: what each
        received, took and dropped)."""
        return dict(self._switches)

    @property
    def dropped(self) -> int:
        """The pedal's and the interrupters' changes dropped beyond their timelines' cap (a device sending changes
        faster than the ticks take them: ``switch_changes_dropped`` events)."""
        return sum(t.dropped for t in self._switches.values())

    def _magnification(self, value: float) -> float:
        positions = list(self.description.sensor("magnification").positions)
        i = min(range(len(positions)), key=lambda k: abs(positions[k] - value))
        return MAGNIFICATIONS[min(i, len(MAGNIFICATIONS) - 1)]

    def run(self, tick: Tick, sim: SimState) -> None:
        up = self.reader.poll()
        for e in up.events:
            sim.events.add(tick.t, e.kind, **e.data)
        s = self.lamp.settings
        ch: dict = {}
        arrival = None
        for name, v in up.sensors.items():
            if v.held or name in LINK_LATCHES:  # the latches: below, in order with the pedal
                continue
            arrival = v.arrival_s if arrival is None else min(arrival, v.arrival_s)
            if name in LINK_SENSORS:
                setting = LINK_SENSORS[name]
                base = getattr(self._rest, setting) if setting in ("x_mm", "y_mm", "z_mm") else 0.0
                ch[setting] = _clamp(setting, base + float(v.value))
            elif name in ("lens_tilt_x_rad", "lens_tilt_y_rad"):
                self._tilt[0 if name.endswith("x_rad") else 1] = float(v.value)
                ch["lens_latitude_rad"] = _clamp("lens_latitude_rad", math.hypot(*self._tilt))
                ch["lens_longitude_rad"] = math.atan2(self._tilt[1], self._tilt[0]) if any(self._tilt) else 0.0
            elif name == "magnification":
                ch["magnification"] = self._magnification(float(v.value))
            elif name in _LINK_ABSOLUTE:
                ch[name] = _clamp(name, float(v.value))
            elif name == "pattern":
                ch["pattern_rows"] = ch["pattern_cols"] = int(round(float(v.value)))
        now = tick.t  # the changes spaced in the run's time, which the laser's pulses keep
        for name, timeline in self._switches.items():
            values = up.switches.get(name)
            if values:
                timeline.add(values, now, up.switches_unread.get(name, 0))
        # A latch's change waits until the pedal's and the interrupters' changes sampled before it have played
        # (looked at before this tick takes any: a latch does not join, in one tick, a press it came after).
        self._latched.extend(sorted(((v.t, name, v) for name in LINK_LATCHES for v in up.switches.get(name, ())),
                                    key=lambda e: e[0]))
        while self._latched and not any(t.waiting_before(self._latched[0][0]) for t in self._switches.values()):
            _, name, v = self._latched.popleft()
            arrival = v.arrival_s if arrival is None else min(arrival, v.arrival_s)
            ch[name] = bool(v.value)
        for name, timeline in self._switches.items():
            v = timeline.take(now)
            if v is None:
                continue
            arrival = v.arrival_s if arrival is None else min(arrival, v.arrival_s)
            on = bool(v.value)
            if name == "laser_fire":
                ch["fire"] = on
            elif on:
                setting, step = _LINK_STEPS[name]
                ch[setting] = _clamp(setting, ch.get(setting, getattr(s, setting)) + step)
        self._drops.run(now, self._switches, sim)
        if ch.get("pattern_rows", s.pattern_rows) * ch.get("pattern_cols", s.pattern_cols) > 1:
            lo, hi = PATTERN_DURATION_MS
            d = ch.get("laser_duration_ms", s.laser_duration_ms)
            if not lo <= d <= hi:
                ch["laser_duration_ms"] = min(max(d, lo), hi)
        ch = {k: v for k, v in ch.items() if getattr(s, k) != v}
        if ch:
            self.lamp.set(**ch)
            self.moves += 1
            if self.latency is not None and arrival is not None:
                # the reader stamps time.monotonic(); the latency's clock is perf_counter
                self.latency.input_applied(tick.index, arrival - time.monotonic() + time.perf_counter())

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()
            self.reader = None


class SettingsRecorderStage:
    """Writes the slit lamp's settings on :data:`SETTINGS_TOPIC` when they change (physics rate, after the slit-lamp
    stage), and the first at its open (t = 0)."""

    name = "settings_recorder"

    def __init__(self, slitlamp, writer):
        self.slitlamp, self.writer = slitlamp, writer
        self._last = None
        self.written = 0
        writer.channel(SETTINGS_TOPIC, "ocusim.SlitLampSettings", settings_schema())

    def _write(self, t: float) -> None:
        s = self.slitlamp.settings
        if s is self._last:
            return
        self._last = s
        self.writer.message(SETTINGS_TOPIC, t, {"t": float(t), "settings": dataclasses.asdict(s)})
        self.written += 1

    def open(self, sim: SimState) -> None:
        self._write(0.0)

    def run(self, tick: Tick, sim: SimState) -> None:
        self._write(tick.t)

    def close(self) -> None:
        pass


def recorded_script(messages: list[dict], where: str):
    """The recorded settings (:data:`SETTINGS_TOPIC` messages, in order) as a ``SlitLampScript`` (a later message at
    the same time replaces the earlier).

    Raises:
        ConfigError: no settings recorded, or a message whose settings are not the slit lamp's (named with
            ``where`` and the time).
    """
    from ocusim.stages.slitlamp import Keyframe, SlitLampScript

    frames: dict[float, SlitLampSettings] = {}
    for m in messages:
        try:
            frames[float(m["t"])] = SlitLampSettings.from_table(dict(m["settings"]), f"{where} at t = {m['t']}")
        except (KeyError, TypeError, ValueError, SlitLampError) as e:
            raise ConfigError(f"{where}: {SETTINGS_TOPIC}: {e}") from None
    if not frames:
        raise ConfigError(f"{where}: no {SETTINGS_TOPIC} recorded: the slit lamp's inputs are unknown")
    return SlitLampScript([Keyframe(t, s) for t, s in sorted(frames.items())], "recording")


@dataclass
class RetinaView:
    """The burned retina as the session's checksum sees it: its texels' colour (S, S, 3) uint8."""

    texels: np.ndarray


class RetinaTissue:
    """The retina layer the laser burns, as a ``ocusim.state.TissueLayer`` (``sim.tissues["retina"]``)."""

    def __init__(self, layer):
        self.layer = layer

    def view(self) -> RetinaView:
        return RetinaView(np.ascontiguousarray(self.layer.texture.source[..., :3]))
