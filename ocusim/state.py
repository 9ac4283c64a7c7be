"""What the stages of a run exchange (DESIGN.md, The loop): typed, with shapes, units and frames.

- :class:`Controls`: what the surgeon drives (jaw, vacuum, cut rate, light, laser, pedals, slit lamp), each value
  with its unit in its name and the source that set it last; changes are kept in order for the recorder.
- :class:`Exposure`: one camera exposure as a source delivers it (spots per camera, raw images when present).
- :class:`InstrumentPoses`: the instruments in the EYE frame, one per trocar, built once an exposure by one stage;
  a pose that tracking lost is held and flagged.
- :class:`Truth`: what only a twin knows (the rig's true state, the LEDs' true positions and visibility); tracking,
  tissue and rendering never read it; only the truth score does.
- :class:`SimState`: the run's blackboard holding the above, the tracker's output, the tissue layers (each offers a
  typed view pulled at the consumer's rate), the event log, and the stop request.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mechanical.settings import check_value, setting
from ocusim.errors import ConfigError
from ocusim.events import EventLog

__all__ = ["VACUUM_MAX_MMHG", "ControlChange", "ControlValues", "Controls", "Exposure", "InstrumentPose",
           "InstrumentPoses", "SimState", "TissueLayer", "Truth", "check_control"]

VACUUM_MAX_MMHG = 650.0  # the highest vacuum of today's vitrectomy consoles (e.g. 650 mmHg), the scale of suction


@dataclass(frozen=True)
class ControlValues:
    """The values of every control a mode may read, with their units and ranges (a ``[controls]`` table sets the
    initial values; a source changes them during a run).

    Attributes:
        tool: the instrument in the tool trocar (a name of the rig's ``[instruments]``); "" for the rig's mount.
        jaw: the forceps' opening, 0 closed .. 1 open.
        vacuum_mmhg: the vitrector's vacuum, mmHg (suction = vacuum / 650 mmHg).
        cut_rate_cpm: the vitrector's cut rate, cuts per minute (0: the cutter off, suction only).
        vitrector_gauge: the vitrector's gauge, 23, 25 or 27 (its port's size).
        duty_cycle: the vitrector's duty cycle, ``biased_open``, ``50_50`` or ``biased_closed``.
        light: the light pipe's intensity, 0 .. 1.
        pedal: the foot pedal's travel, 0 .. 1.
        laser_power_mw, laser_duration_ms, laser_spot_um: the laser's settings, mW, ms, µm.
        laser_fire: the laser's fire pedal.
        slit_width_mm, slit_height_mm: the slit lamp's slit, mm. slit_angle_rad: its rotation, rad.
        magnification: the slit lamp's or microscope's magnification.
        lamp: the slit lamp's power, 0 .. 1.
    """

    tool: str = ""
    jaw: float = setting(1.0, lo=0.0, hi=1.0)
    vacuum_mmhg: float = setting(0.5 * VACUUM_MAX_MMHG, lo=0.0, hi=VACUUM_MAX_MMHG, unit="mmHg")
    cut_rate_cpm: float = setting(5000.0, lo=0.0, hi=20000.0, unit="cuts/min")
    vitrector_gauge: int = setting(25, choices=(23, 25, 27))
    duty_cycle: str = setting("50_50", choices=("biased_open", "50_50", "biased_closed"))
    light: float = setting(1.0, lo=0.0, hi=1.0)
    pedal: float = setting(0.0, lo=0.0, hi=1.0)
    laser_power_mw: float = setting(200.0, lo=0.0, hi=3000.0, unit="mW")
    laser_duration_ms: float = setting(100.0, lo=1.0, hi=5000.0, unit="ms")
    laser_spot_um: float = setting(200.0, lo=50.0, hi=1000.0, unit="µm")
    laser_fire: bool = False
    slit_width_mm: float = setting(1.0, lo=0.0, hi=14.0, unit="mm")
    slit_height_mm: float = setting(8.0, lo=0.0, hi=14.0, unit="mm")
    slit_angle_rad: float = setting(0.0, lo=-3.15, hi=3.15, unit="rad")
    magnification: float = setting(10.0, lo=1.0, hi=40.0)
    lamp: float = setting(0.5, lo=0.0, hi=1.0)

    @property
    def suction(self) -> float:
        """The vitrector's suction level 0 .. 1 (vacuum over :data:`VACUUM_MAX_MMHG`)."""
        return self.vacuum_mmhg / VACUUM_MAX_MMHG


_CONTROL_RANGES = {f.name: f.metadata.get("range") for f in dataclasses.fields(ControlValues)}
_CONTROL_DEFAULTS = {f.name: f.default for f in dataclasses.fields(ControlValues)}
CONTROL_NAMES = tuple(_CONTROL_RANGES)


@dataclass(frozen=True)
class ControlChange:
    """Controls that changed at ``t`` (s), set by ``source`` (``config``, ``maneuver``, ``recording``, a device)."""

    t: float
    source: str
    values: dict[str, Any]

    def to_json(self) -> dict:
        """The ``/controls`` message."""
        return {"t": self.t, "source": self.source, "values": self.values}


def check_control(where: str, name: str, value: Any, current: Any | None = None) -> Any:
    """``value`` of control ``name`` checked against its type and range (``current``: the value it replaces, whose
    type it takes; default the control's default).

    Raises:
        ConfigError: an unknown control, a wrong type or a value out of its range, named with ``where``.
    """
    if name not in _CONTROL_RANGES:
        raise ConfigError(f"{where}: control {name!r} is unknown (known: {', '.join(CONTROL_NAMES)})")
    if current is None:
        current = _CONTROL_DEFAULTS[name]
    return check_value(f"{where}: control", name, value, current, _CONTROL_RANGES[name], ConfigError)


class Controls:
    """The current control values, who set each, and the changes in order (see :class:`ControlValues`)."""

    def __init__(self, initial: ControlValues | None = None, source: str = "config"):
        self.values = initial or ControlValues()
        self.sources = dict.fromkeys(CONTROL_NAMES, source)
        self.changes: list[ControlChange] = [ControlChange(0.0, source, dataclasses.asdict(self.values))]

    def set(self, t: float, source: str, **values: Any) -> None:
        """Set controls at ``t`` (s) by ``source``; only values that differ are recorded as a change.

        Raises:
            ConfigError: an unknown control, a wrong type or a value out of its range (named).
        """
        changed = {}
        for name, value in values.items():
            current = getattr(self.values, name) if name in self.sources else None
            value = check_control(source, name, value, current)
            if value != current:
                changed[name] = value
                self.sources[name] = source
        if changed:
            self.values = dataclasses.replace(self.values, **changed)
            self.changes.append(ControlChange(float(t), source, changed))

    def __getattr__(self, name: str) -> Any:
        if name in CONTROL_NAMES:
            return getattr(self.values, name)
        raise AttributeError(name)


@dataclass
class Exposure:
    """One exposure of the tracking cameras as the source delivers it.

    Attributes:
        frame: the exposure number (the same across cameras: they are synchronised).
        t: mid-exposure time, s.
        spots: per camera, (N, 4) u, v px (mrcal pixel centres), flux counts, area px; None: that camera sent nothing.
        images: per camera, the raw frame (H, W) uint8/uint16 when the source has one this exposure, else None.
    """

    frame: int
    t: float
    spots: list[np.ndarray | None]
    images: list[np.ndarray | None] = field(default_factory=list)


@dataclass(frozen=True)
class InstrumentPose:
    """An instrument in its trocar, EYE frame (mm).

    Attributes:
        trocar: ``light`` or ``tool`` (``mechanical.rig.TROCARS``).
        instrument: its name in the rig's ``[instruments]``; kind: ``light_pipe``, ``vitrector`` or ``forceps``.
        tip_mm: (3,) the tip, eye frame, mm. axis: (3,) unit vector from the trocar towards the tip, eye frame.
        depth_mm: insertion depth past the trocar, mm.
        tracked_t: when this pose was last tracked, s; ``held`` is True when the latest exposure did not track it
            (the pose is the last good one, held).
    """

    trocar: str
    instrument: str
    kind: str
    tip_mm: np.ndarray
    axis: np.ndarray
    depth_mm: float
    tracked_t: float
    held: bool = False


@dataclass
class InstrumentPoses:
    """Every tracked instrument and the eye's pose at time ``t`` (s).

    Attributes:
        T_rig_eye: (4, 4) the eye's pose (eye points to rig points), mm; identity before the eye was tracked.
        eye_tracked: whether the equator LEDs gave the eye's rotation yet.
        poses: trocar -> :class:`InstrumentPose`; a trocar whose instrument was never tracked is absent.
    """

    t: float = 0.0
    T_rig_eye: np.ndarray = field(default_factory=lambda: np.eye(4))
    eye_tracked: bool = False
    poses: dict[str, InstrumentPose] = field(default_factory=dict)


@dataclass
class Truth:
    """What only a twin knows; nothing but the truth score reads it.

    Attributes:
        rig: the twin's state (``mechanical.twin.RigState``) at the last physics tick, rig frame, mm.
        leds: LED name -> true position (3,) mm, rig frame, at the last exposure.
        visible: LED name -> the cameras that saw it at the last exposure.
    """

    rig: Any = None
    leds: dict[str, np.ndarray] = field(default_factory=dict)
    visible: dict[str, list[int]] = field(default_factory=dict)


class TissueLayer(Protocol):
    """A tissue as the other stages see it: ``view()``, its typed view for drawing (eye frame), pulled when needed
    (it copies from the device)."""

    def view(self) -> Any: ...


@dataclass
class SimState:
    """The run's shared state; each field has one writer (named).

    Attributes:
        controls: the controls (sources and the twin write; the tissue and render stages read).
        exposure: the last exposure (the source writes; tracking and the recorder read); None before the first.
        exposures: exposures delivered so far.
        tracked: the tracker's output for the last exposure (``tracking.TrackedFrame``); None before tracking ran.
        instruments: the instruments in the eye frame (the instruments stage writes).
        tissues: layer name (``membrane``, later ``vitreous``) -> the tissue's layer (its stage writes).
        views: the last rendered views, name -> (H, W, 3) uint8 (the render stage writes).
        truth: the twin's truth, None without a twin.
        events: the event log (every stage may append).
        stop_reason: set by :meth:`request_stop`; the session ends the run at the end of the tick. None also when
            a source ran out (``ended``): that is a run's normal end.
    """

    controls: Controls = field(default_factory=Controls)
    exposure: Exposure | None = None
    exposures: int = 0
    tracked: Any = None
    instruments: InstrumentPoses = field(default_factory=InstrumentPoses)
    tissues: dict[str, TissueLayer] = field(default_factory=dict)
    views: dict[str, np.ndarray] | None = None
    truth: Truth | None = None
    events: EventLog = field(default_factory=EventLog)
    stop_reason: str | None = None
    ended: bool = False

    def request_stop(self, reason: str) -> None:
        """Ask the session to stop at the end of this tick (the first reason given is kept)."""
        if self.stop_reason is None and not self.ended:
            self.stop_reason = reason

    def end(self) -> None:
        """The source has no more input: stop at the end of this tick, as a normal end."""
        if self.stop_reason is None:
            self.ended = True

    @property
    def stopping(self) -> bool:
        """Whether the run ends at the end of this tick."""
        return self.ended or self.stop_reason is not None
