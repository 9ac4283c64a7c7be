"""The link's description: ``[link]`` (rates, baud, when a silent device is lost) and ``[[sensors]]`` (each 12-bit
channel of the sensor card, its kind and its raw-to-physical calibration).

A file (the built-in is ``mechanical/link/data/link.toml``: the slit lamp's and the vitrectomy rig's sensors)::

    [link]
    lost_after_s = 0.25        # a device silent this long is lost
    [[sensors]]
    name = "slit_lamp_x_mm"    # 1..100 characters, unique
    channel = 0                # the card's channel, 0..255, unique
    kind = "potentiometer"     # potentiometer | pedal | joystick | switch | selector
    raw = [0, 4095]            # raw values at the two ends of `range` (may be reversed: a pot wired the other way)
    range = [-20.0, 20.0]      # physical values at raw[0] and raw[1]
    unit = "mm"
    control = ""               # the control it drives (ocusim.state.ControlValues' name), "" none

A ``joystick`` may have ``deadband`` (raw counts either side of the middle of ``raw`` read as the middle of
``range``); a ``switch`` reads true nearer ``raw[1]``; a ``selector`` (a multi-position switch) has ``positions``
(the physical value of each position, in order from ``raw[0]``) instead of ``range``, the raw span cut in equal bins.
A raw value beyond ``raw`` reads as the nearer end (a potentiometer's travel past its calibration); ``rest``
(default: the first end) is what the emulator sends when nothing drives the channel.
"""

from __future__ import annotations

import math
import tomllib
from collections import deque
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from mechanical import settings
from mechanical.errors import MechanicalError
from mechanical.link.protocol import RAW_MAX
from mechanical.settings import NAME_CHARS, setting, show, show_key
from mechanical.textfile import read_text_file

__all__ = ["KINDS", "SLOWEST_TICK_S", "LinkDescription", "LinkDescriptionError", "LinkSettings", "SensorChannel",
           "SensorValue", "SwitchTimeline", "default_link_path", "load_link_description", "parse_link_description",
           "switch_pending_cap"]

KINDS = ("potentiometer", "pedal", "joystick", "switch", "selector")
SENSOR_KEYS = ("name", "channel", "kind", "raw", "range", "unit", "control", "positions", "deadband", "rest")
MAX_PHYSICAL = 1e9
MAX_POSITIONS = 64


class LinkDescriptionError(MechanicalError, ValueError):
    """A link description that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class LinkSettings:
    """``[link]``: how the link runs.

    Attributes:
        baudrate: the serial port's rate (a pty or socket ignores it), baud. Three cameras at 1 kHz with five spots
            each and the card at 500 Hz need some 3.9 Mbaud at 8N1 (PROTOCOL.md, Rates and line speed).
        lost_after_s: a device that sends nothing intact for this long is lost, s.
        reconnect_s: how often a port that vanished is tried again, s.
        camera_hz: the cameras' exposure rate the emulator plays, Hz.
        sensor_hz: the sensor card's sampling rate, Hz.
        heartbeat_hz: the device's heartbeat rate, Hz.
        exposure_us: the cameras' exposure time, µs.
        assemble_wait_s: how long the reader waits for every camera's packet of an exposure before it hands the
            exposure on without the missing ones, s.
    """

    baudrate: int = setting(3_000_000, lo=300, hi=20_000_000, unit="baud")
    lost_after_s: float = setting(0.25, lo=0.01, hi=60.0, unit="s")
    reconnect_s: float = setting(0.2, lo=0.01, hi=60.0, unit="s")
    camera_hz: float = setting(250.0, lo=0.0, lo_open=True, hi=10000.0, unit="Hz")
    sensor_hz: float = setting(500.0, lo=0.0, hi=10000.0, unit="Hz")
    heartbeat_hz: float = setting(20.0, lo=0.5, hi=1000.0, unit="Hz")
    exposure_us: int = setting(1000, lo=1, hi=1_000_000, unit="µs")
    assemble_wait_s: float = setting(0.02, lo=0.0, hi=1.0, unit="s")


@dataclass(frozen=True)
class SensorValue:
    """A channel's value in physical units.

    Attributes:
        name: the sensor's name. channel: its channel. raw: the 12-bit value. value: in ``unit`` (a bool for a
        switch). unit: its unit. control: the control it drives ("" none). t: the device time of the sample where the
        value last changed, s. arrival_s: when the reader took that sample (``time.monotonic()``), s. held: True
        while the device is lost (the last good value, held).
    """

    name: str
    channel: int
    raw: int
    value: float | bool
    unit: str
    control: str
    t: float
    arrival_s: float
    held: bool = False


SLOWEST_TICK_S = 1.0  # the longest base tick of a run that polls the link: ``[loop] physics_hz`` >= 1 Hz


def switch_pending_cap(sensor_hz: float, slowest_tick_s: float = SLOWEST_TICK_S) -> int:
    """The most changes a :class:`SwitchTimeline` keeps pending: one poll's worth at the slowest tick, every
    sample of the card a change (``ceil(sensor_hz * slowest_tick_s) + 1``, at least 2).

    A switch changes at most once a sample of the card (``sensor_hz``, Hz), and a host that polls once a tick of at
    most ``slowest_tick_s`` (s) receives at most that many changes in a poll; a backlog beyond it is a device that
    sends faster than the loop takes (one change a tick), which no poll of a keeping-up loop would bring: a bouncing
    switch, a faulty card, the emulator's ``--faults``. The slowest tick is also the timeline's horizon (a change is
    never due more than 1 s after its poll). The built-in card (500 Hz) keeps 501 a switch.
    """
    return max(2, math.ceil(max(float(sensor_hz), 0.0) * float(slowest_tick_s)) + 1)


class SwitchTimeline:
    """A switch's changes of value (``mechanical.link.LinkUpdate.switches``) played at the host's ticks, so that a
    press whose release came in the same poll is still seen pressed, and N presses between two polls are N.

    Each change is due as late after the first change of its run as the device sampled it after that one (the run
    keeps its spacing, shifted by the poll's lateness; a device clock that went back is due at once, one that jumped
    ahead at most 1 s later), and a tick takes at most one change: every value is held for at least one tick, in
    order, once. A run ends when every change of it was taken; the next change begins another.

    At most :attr:`cap` changes wait (:func:`switch_pending_cap`): a device that sends changes faster than the
    ticks take them drops the oldest waiting ones, counted in :attr:`dropped`, never the newest, so the switch ends
    at the value the device sent last; so are the changes the reader dropped before they reached it (a poll that
    came late: ``LinkUpdate.switches_unread``, given to :meth:`add`). ``added == taken + dropped + pending``
    always.

    Args:
        sensor_hz: the card's sampling rate, Hz (``LinkSettings.sensor_hz``). slowest_tick_s: the host's longest
            tick, s.
    """

    def __init__(self, sensor_hz: float = 500.0, slowest_tick_s: float = SLOWEST_TICK_S) -> None:
        self.value: bool | None = None  # the value taken last (None before the first)
        self.cap = switch_pending_cap(sensor_hz, slowest_tick_s)
        self.added = 0  # changes received
        self.taken = 0  # changes a tick took (one to the value the switch had included)
        self.dropped = 0  # the oldest waiting changes dropped beyond the cap
        self._due: deque[tuple[float, SensorValue]] = deque()
        self._anchor: tuple[float, float] | None = None  # (host s, device s) of the run's first change

    @property
    def pending(self) -> int:
        """Changes received and not taken yet."""
        return len(self._due)

    def add(self, values: list[SensorValue], now: float, unread: int = 0) -> None:
        """Queue a poll's ``values`` of this switch (in sample order; ``SensorValue.t`` device s) received at ``now``
        (the host's clock, s: the run's tick time, as :meth:`take` is given); beyond :attr:`cap` the oldest waiting
        changes are dropped (the run's anchor stays: the newer ones keep their spacing). ``unread``: the changes
        older than ``values`` that the reader dropped (``LinkUpdate.switches_unread``), counted received and
        dropped."""
        if unread < 0:
            raise ValueError(f"unread: expected a count >= 0, got {unread}")
        self.added += unread
        self.dropped += unread
        for v in values:
            if self._anchor is None:
                self._anchor = (now, v.t)
            due = self._anchor[0] + (v.t - self._anchor[1])
            self._due.append((min(max(due, now), now + 1.0), v))
        self.added += len(values)
        over = len(self._due) - self.cap
        if over > 0:
            for _ in range(over):
                self._due.popleft()
            self.dropped += over

    def waiting_before(self, device_t: float) -> bool:
        """Whether a change the device sampled before ``device_t`` (device s) waits to be taken: a latching switch
        sampled after it is applied only once it has played (the order the card sampled them in)."""
        return any(v.t < device_t for _, v in self._due)

    def take(self, now: float) -> SensorValue | None:
        """The next change due by ``now`` (host s), or None (none due, or one to the value the switch has)."""
        if not self._due or self._due[0][0] > now + 1e-9:
            return None
        _, v = self._due.popleft()
        self.taken += 1
        if not self._due:
            self._anchor = None
        on = bool(v.value)
        if on is self.value:
            return None
        self.value = on
        return v


@dataclass(frozen=True)
class SensorChannel:
    """One channel of the sensor card and its calibration (see the module's text for the keys)."""

    name: str
    channel: int
    kind: str
    raw: tuple[int, int]
    range: tuple[float, float]
    unit: str = ""
    control: str = ""
    positions: tuple[float, ...] = ()
    deadband: int = 0
    rest: float | bool = 0.0

    def to_physical(self, raw: int) -> float | bool:
        """The physical value (``unit``; a bool for a switch) of a 12-bit ``raw`` value."""
        r0, r1 = self.raw
        if self.kind == "switch":
            return abs(raw - r1) < abs(raw - r0)
        x = (min(max(raw, min(r0, r1)), max(r0, r1)) - r0) / (r1 - r0)  # 0 at raw[0], 1 at raw[1]
        if self.kind == "selector":
            n = len(self.positions)
            return self.positions[min(int(x * n), n - 1)]
        if self.kind == "joystick" and self.deadband:
            half = abs(r1 - r0) / 2.0
            d = (x - 0.5) * 2.0 * half  # raw counts from the middle
            if abs(d) <= self.deadband:
                x = 0.5
            else:
                x = 0.5 + math.copysign((abs(d) - self.deadband) / (half - self.deadband), d) / 2.0
        lo, hi = self.range
        return lo + x * (hi - lo)

    def to_raw(self, value: float | bool) -> int:
        """The 12-bit value a device sends for ``value`` (the inverse of :meth:`to_physical`, to the nearest count;
        a value beyond the range goes to its end)."""
        r0, r1 = self.raw
        if self.kind == "switch":
            return r1 if value else r0
        if self.kind == "selector":
            n = len(self.positions)
            k = min(range(n), key=lambda i: abs(self.positions[i] - float(value)))
            return int(round(r0 + (k + 0.5) / n * (r1 - r0)))
        lo, hi = self.range
        x = min(max((float(value) - lo) / (hi - lo), 0.0), 1.0)
        if self.kind == "joystick" and self.deadband:
            half = abs(r1 - r0) / 2.0
            s = (x - 0.5) * 2.0
            if s != 0.0:
                d = math.copysign(self.deadband + abs(s) * (half - self.deadband), s)
                x = 0.5 + d / (2.0 * half)
        return int(round(r0 + x * (r1 - r0)))


@dataclass(frozen=True)
class LinkDescription:
    """``[link]`` and ``[[sensors]]``: :attr:`settings`, :attr:`sensors` (in file order), :attr:`source`."""

    settings: LinkSettings
    sensors: tuple[SensorChannel, ...]
    source: str = "built-in"
    by_channel: dict[int, SensorChannel] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "by_channel", {s.channel: s for s in self.sensors})

    def sensor(self, name: str) -> SensorChannel:
        """The sensor called ``name``.

        Raises:
            LinkDescriptionError: no such sensor.
        """
        for s in self.sensors:
            if s.name == name:
                return s
        raise LinkDescriptionError(f"{self.source}: no sensor {show(name)} (known: "
                                   f"{', '.join(s.name for s in self.sensors)})")


def default_link_path() -> Path:
    """The built-in description, ``mechanical/link/data/link.toml``."""
    return Path(str(resources.files("mechanical.link") / "data" / "link.toml"))


def load_link_description(path: str | Path | None = None, other_tables: tuple[str, ...] = ()) -> LinkDescription:
    """Read a link description (default: the built-in one); see :func:`parse_link_description`.

    Raises:
        LinkDescriptionError: the file cannot be read, or a key is wrong (named).
    """
    path = default_link_path() if path is None else Path(path)
    return parse_link_description(read_text_file(path, LinkDescriptionError, "link description"), str(path),
                                  other_tables)


def parse_link_description(text: str, source: str, other_tables: tuple[str, ...] = ()) -> LinkDescription:
    """A link description from TOML text.

    Args:
        text: the TOML. source: names the file in errors.
        other_tables: top-level keys that belong to someone else and are skipped (``rig.toml``'s tables, where a
            rig carries its link); any other key but ``link`` and ``sensors`` is refused.

    Raises:
        LinkDescriptionError: not TOML, an unknown key, a wrong type, a value out of range, two sensors with one
            name or channel; the message names ``source`` and the key.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise LinkDescriptionError(f"{source}: not valid TOML: {e}") from e
    for key in doc:
        if key not in ("link", "sensors") and key not in other_tables:
            raise LinkDescriptionError(f"{source}: {show_key(key)}: unknown table or key (known: link, sensors)")
    link = settings.load(LinkSettings, doc.get("link", {}), source, "link", error=LinkDescriptionError)
    entries = doc.get("sensors", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise LinkDescriptionError(f"{source}: sensors = {show(entries)}: expected [[sensors]] tables")
    sensors = [_sensor(source, i, e) for i, e in enumerate(entries)]
    for key in ("name", "channel"):
        seen: dict[Any, int] = {}
        for i, s in enumerate(sensors):
            v = getattr(s, key)
            if v in seen:
                raise LinkDescriptionError(f"{source}: [[sensors]] #{i} {key} = {show(v)}: already sensor "
                                           f"#{seen[v]}'s")
            seen[v] = i
    return LinkDescription(link, tuple(sensors), source)


def _sensor(source: str, i: int, e: dict) -> SensorChannel:
    where = f"{source}: [[sensors]] #{i}"

    def fail(key: str, value: Any, why: str) -> LinkDescriptionError:
        return LinkDescriptionError(f"{where} {key} = {show(value)}: {why}")

    for key in e:
        if key not in SENSOR_KEYS:
            raise LinkDescriptionError(f"{where} {show_key(key)}: unknown key (known: {', '.join(SENSOR_KEYS)})")
    for key in ("name", "channel", "kind", "raw"):
        if key not in e:
            raise LinkDescriptionError(f"{where} {key}: missing key")
    name, kind = e["name"], e["kind"]
    if not isinstance(name, str) or not 0 < len(name) <= NAME_CHARS:
        raise fail("name", name, f"expected a name of 1 to {NAME_CHARS} characters")
    where = f"{source}: [[sensors]] #{i} ({show_key(name)})"
    if kind not in KINDS:
        raise fail("kind", kind, f"must be one of {', '.join(KINDS)}")
    ch = e["channel"]
    if isinstance(ch, bool) or not isinstance(ch, int) or not 0 <= ch <= 255:
        raise fail("channel", ch, "expected an integer in [0, 255]")
    raw = e["raw"]
    if (not isinstance(raw, list) or len(raw) != 2
            or not all(isinstance(r, int) and not isinstance(r, bool) and 0 <= r <= RAW_MAX for r in raw)):
        raise fail("raw", raw, f"expected two integers in [0, {RAW_MAX}] (12 bits)")
    if raw[0] == raw[1]:
        raise fail("raw", raw, "the two ends must differ")
    for key in ("unit", "control"):
        if key in e and (not isinstance(e[key], str) or len(e[key]) > NAME_CHARS):
            raise fail(key, e[key], f"expected a string of at most {NAME_CHARS} characters")
    positions: tuple[float, ...] = ()
    rng: tuple[float, float] = (0.0, 1.0)
    if kind == "selector":
        if "range" in e:
            raise LinkDescriptionError(f"{where} range: a selector has positions, not a range")
        pos = e.get("positions")
        if (not isinstance(pos, list) or not 2 <= len(pos) <= MAX_POSITIONS
                or not all(_finite(p) and abs(p) <= MAX_PHYSICAL for p in pos)):
            raise fail("positions", pos, f"expected 2 to {MAX_POSITIONS} finite numbers within ±{MAX_PHYSICAL:g}")
        positions = tuple(float(p) for p in pos)
        if len(set(positions)) != len(positions):
            raise fail("positions", pos, "two positions with one value")
    else:
        if "positions" in e:
            raise LinkDescriptionError(f"{where} positions: only a selector has positions (kind = {kind!r})")
        if kind == "switch":
            if "range" in e:
                raise LinkDescriptionError(f"{where} range: a switch reads true or false, it has no range")
        else:
            if "range" not in e:
                raise LinkDescriptionError(f"{where} range: missing key (a {kind} maps raw to a physical range)")
            r = e["range"]
            if (not isinstance(r, list) or len(r) != 2
                    or not all(_finite(x) and abs(x) <= MAX_PHYSICAL for x in r)):
                raise fail("range", r, f"expected two finite numbers within ±{MAX_PHYSICAL:g}")
            if r[0] == r[1]:
                raise fail("range", r, "the two ends must differ")
            rng = (float(r[0]), float(r[1]))
    deadband = e.get("deadband", 0)
    if "deadband" in e:
        if kind != "joystick":
            raise LinkDescriptionError(f"{where} deadband: only a joystick has a deadband (kind = {kind!r})")
        half = abs(raw[1] - raw[0]) // 2
        if isinstance(deadband, bool) or not isinstance(deadband, int) or not 0 <= deadband < half:
            raise fail("deadband", deadband, f"expected an integer in [0, {half}) raw counts (half the raw span)")
    s = SensorChannel(name=name, channel=ch, kind=kind, raw=(raw[0], raw[1]), range=rng, unit=e.get("unit", ""),
                      control=e.get("control", ""), positions=positions, deadband=deadband)
    rest = s.to_physical(raw[0])
    if "rest" in e:
        v = e["rest"]
        if kind == "switch":
            if not isinstance(v, bool):
                raise fail("rest", v, "expected true or false (a switch)")
        elif kind == "selector":
            if not _finite(v) or float(v) not in positions:
                raise fail("rest", v, "expected one of the positions")
        elif not _finite(v) or not min(rng) <= v <= max(rng):
            raise fail("rest", v, f"expected a number in the range [{min(rng):g}, {max(rng):g}]")
        rest = v if kind == "switch" else float(v)
    return replace(s, rest=rest)


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
