"""The slit lamp's sensor card as a :class:`~mechanical.link.emulator.DeviceSource`: the Lille photocoagulation
simulator's hardware (``000_…`` 4.1) as its 12-bit conversion card sent it, for the
:class:`~mechanical.link.emulator.Emulator`.

:func:`slitlamp_card_source` samples the card at ``[link] sensor_hz``: at each sample the caller's
``values_at(t)`` gives the physical value of each channel it drives, by sensor name (the slit lamp's translations in
mm about its rest, the lens's joystick in rad, the selectors' positions, the pedal ``laser_fire`` as a bool, ...),
and every channel of the description is sent as its calibration's raw value
(:meth:`~mechanical.link.sensors.SensorChannel.to_raw`: the inverse of what the host reads, to the nearest count);
a channel nobody drives sends its ``rest``. The card has no cameras: the source sends no centroid packet. The
emulator adds the hello, the heartbeat and the faults.

What turns a slit lamp's settings into channel values is the host's business (the slit-lamp mode's link stage and
its inverse live in ``ocusim``): this module knows channels, not settings.

The card is the link's description: the built-in ``link.toml`` has every channel the slit-lamp mode reads, the
lens's spin, the pattern selector, the laser's power and duration (as absolute potentiometers), the microscope's
stereo variator and the laser's ready key among them (:data:`EMULATED_CHANNELS`: the channels that came last).
:func:`slitlamp_description` completes a description made before them (one's own ``--link-config``) with the
built-in card's, so that it still carries the whole slit lamp.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping

from mechanical.link.emulator import DeviceSource, DeviceTick
from mechanical.link.protocol import SensorPacket
from mechanical.link.sensors import LinkDescription, LinkDescriptionError, load_link_description

__all__ = ["EMULATED_CHANNELS", "SlitLampCard", "slitlamp_card_source", "slitlamp_description"]

# the built-in card's channels that came after the others (the emulator played them before link.toml had them): a
# description written before them lacks them
EMULATED_CHANNELS = ("lens_spin_rad", "pattern", "laser_power_mw", "laser_duration_ms", "stereo_reduced",
                     "laser_ready")


def slitlamp_description(base: LinkDescription | None = None) -> LinkDescription:
    """The slit lamp's card: ``base`` (default: the built-in description, which has them all) with each of
    :data:`EMULATED_CHANNELS` it does not name, as the built-in description has it (its channel and calibration).

    Raises:
        LinkDescriptionError: an added channel's number is taken in ``base`` by a sensor of another name.
    """
    builtin = load_link_description()
    base = base or builtin
    names = {s.name for s in base.sensors}
    added = []
    for name in EMULATED_CHANNELS:
        if name in names:
            continue
        s = builtin.sensor(name)
        other = base.by_channel.get(s.channel)
        if other is not None:
            raise LinkDescriptionError(f"{base.source}: [[sensors]] {other.name!r} channel = {s.channel}: the slit "
                                       f"lamp's {s.name!r} (the built-in card's) needs that channel; give "
                                       f"{other.name!r} another")
        added.append(s)
    if not added:
        return base
    return LinkDescription(base.settings, base.sensors + tuple(added),
                           f"{base.source} + the built-in card's {', '.join(s.name for s in added)}")


class SlitLampCard:
    """The card's samples: every channel's raw value (its calibration's :meth:`to_raw`) of the physical value
    ``values`` gives by sensor name, else of its rest. A channel's raw value is computed again only when its value
    changes (the calibration is a pure function, and most channels rest between the surgeon's moves).

    Args:
        description: the card's channels.

    Raises:
        LinkDescriptionError: ``values`` names a sensor the description lacks (at :meth:`packet`).
    """

    def __init__(self, description: LinkDescription):
        self.description = description
        self.sensors = description.sensors
        self._names = {s.name for s in self.sensors}
        self._last: dict[str, tuple[object, int]] = {}
        self._checked: set[frozenset] = set()

    def raw(self, values: Mapping[str, float | bool]) -> dict[int, int]:
        """Channel -> 12-bit raw value for ``values`` (sensor name -> physical value)."""
        keys = frozenset(values)
        if keys not in self._checked:
            unknown = sorted(keys - self._names)
            if unknown:
                raise LinkDescriptionError(f"{self.description.source}: no channel for {', '.join(unknown)} (the "
                                           f"card has {', '.join(sorted(self._names))})")
            self._checked.add(keys)
        out, last = {}, self._last
        for s in self.sensors:
            v = values.get(s.name, s.rest)
            m = last.get(s.name)
            if m is None or type(m[0]) is not type(v) or not m[0] == v:
                if isinstance(v, float) and not math.isfinite(v):
                    raise LinkDescriptionError(f"{self.description.source}: {s.name} = {v}: not a number a "
                                               "12-bit channel can send")
                m = last[s.name] = (v, s.to_raw(v))
            out[s.channel] = m[1]
        return out

    def packet(self, t: float, values: Mapping[str, float | bool]) -> SensorPacket:
        """The sample at device time ``t`` (s)."""
        return SensorPacket(int(round(t * 1e6)), self.raw(values))


def slitlamp_card_source(values_at: Callable[[float], Mapping[str, float | bool]],
                         description: LinkDescription | None = None, duration_s: float | None = None,
                         name: str = "ocusim emulator: slit lamp") -> DeviceSource:
    """The slit lamp's sensor card sampling ``values_at`` (see the module's text).

    Args:
        values_at: device time (s) -> physical value by sensor name (each a name of ``description``'s sensors;
            those it leaves out send their rest). Called once a sample, in time order.
        description: the card (default the built-in description); its ``[link] sensor_hz`` is the sampling
            rate.
        duration_s: device time to sample, s, the last sample at or before it (None: until stopped).
        name: the device's name in its hello.

    Raises:
        LinkDescriptionError: ``[link] sensor_hz`` is 0 (the card would send nothing).
    """
    description = description or load_link_description()
    hz = float(description.settings.sensor_hz)
    if hz <= 0:
        raise LinkDescriptionError(f"{description.source}: [link] sensor_hz = {hz:g}: the slit lamp's card needs a "
                                   "sampling rate above 0")
    card = SlitLampCard(description)
    end = math.inf if duration_s is None else duration_s + 1e-9

    def ticks() -> Iterator[DeviceTick]:
        j = 0
        while j / hz <= end:
            t = j / hz
            yield DeviceTick(int(round(t * 1e6)), [card.packet(t, values_at(t))])
            j += 1

    return DeviceSource(name, 0, 0.0, hz, duration_s, ticks())
