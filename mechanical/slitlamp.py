"""The slit lamp with its photocoagulation laser, and the patient's eye in front of it (000_..., section 4.1).

The seed's degrees of freedom, each a typed, range-checked value (:class:`SlitLampSettings`): the slit lamp's 3
translations (2 horizontal, 1 vertical: linear potentiometers), the 3 rotations of the contact lens on the eye (its
3-axis joystick: latitude, longitude, about its axis; their stops are the lens's, ``mechanical.three_mirror``), the
2 rotations of the laser's micromanipulator mirror, the slit's width, height and angle, the magnification, the
lamp's power, the laser's spot size, power and duration (with a pattern: rows, columns, spacing), the laser's
standby/ready switch and the fire pedal. The laser's ranges are those of 532 nm slit-lamp photocoagulators (power
50-2000 mW, exposure 10-3000 ms, spot 50-1000 um on the slit-lamp adapter; the Lumenis Novus Spectra's operator
manual 0642-543-01 gives the clinical settings inside them: PRP 100-400 um at 400-800 mW, a barrage 200-500 um at
250-450 mW for 0.1-1.0 s); a pattern (PASCAL-style 2x2 .. 5x5 arrays, spacing 0-3 spot widths) fires 10-30 ms
spots. The slit lamp's ranges are those of a Zeiss-type lamp: slit 0-14 mm wide and 0.3-14 mm high, turning
through +-90 degrees, five magnifications 5x, 8x, 12x, 20x, 32x; its base travels about 100 mm sideways, 90 mm
forwards and back and 30 mm up and down (the seed's 3 potentiometers).

Frames: the RIG frame of DESIGN.md. The slit lamp looks down its axis, along -z; ``x_mm, y_mm`` place that axis
(across the rig's x and y), ``z_mm`` the height of its focal plane. The micromanipulator tilts the laser about the
objective, :data:`WORKING_DISTANCE_MM` above the focal plane: ``aim_x_rad`` towards +x, ``aim_y_rad`` towards +y.

The patient's eye (:class:`PatientEye`) drifts and jerks by itself (the seed: angles chosen "depending upon how
nervous the virtual patient is: random numbers with Gaussian distribution"), with fixation microsaccades on top:
seeded and reproducible (the path is generated in fixed chunks, in order, whatever times are asked).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mechanical.errors import MechanicalError
from mechanical.settings import check_value, setting
from mechanical.three_mirror import LATITUDE_STOP_RAD

__all__ = ["MAGNIFICATIONS", "PATTERN_DURATION_MS", "STEREO_ANGLE_DEG", "STEREO_REDUCED_DEG", "WORKING_DISTANCE_MM",
           "Beam", "PatientEye", "SlitLampError", "SlitLampSettings", "laser_beam", "stereo_base_mm"]

WORKING_DISTANCE_MM = 100.0  # the objective above the focal plane: the micromanipulator's pivot
MAGNIFICATIONS = (5.0, 8.0, 12.0, 20.0, 32.0)
PATTERN_DURATION_MS = (10.0, 30.0)  # a pattern's spots: short exposures, as pattern lasers fire them
# The binocular's convergence at the focal plane, and with its stereo variator: 13 and 4.5 degrees are Haag-Streit's
# figures for the BQ 900's (as remembered from its brochure, not checked against a datasheet). Through a mirror of
# the contact lens the fundus lies some 40 mm behind the mirror's edge: at 13 degrees the two eyes' lines of sight
# are 8 mm apart there, more than a mirror is wide, so each eye sees a different part of the fundus through it.
STEREO_ANGLE_DEG = 13.0
STEREO_REDUCED_DEG = 4.5


def stereo_base_mm(reduced: bool = False) -> float:
    """How far apart the binocular's objectives are, mm: converging on the focal plane from
    :data:`WORKING_DISTANCE_MM` at :data:`STEREO_ANGLE_DEG` (22.8 mm), or with the stereo variator (``reduced``) at
    :data:`STEREO_REDUCED_DEG` (7.9 mm)."""
    angle = STEREO_REDUCED_DEG if reduced else STEREO_ANGLE_DEG
    return 2.0 * WORKING_DISTANCE_MM * math.tan(math.radians(angle) / 2)


class SlitLampError(MechanicalError, ValueError):
    """A slit-lamp or laser setting out of its range, or settings that do not fit together (named)."""


@dataclass(frozen=True)
class SlitLampSettings:
    """Every control of the slit lamp and its laser (see the module docstring for the frames).

    Attributes:
        x_mm, y_mm: the slit lamp's axis across the rig, mm. z_mm: its focal plane's height, mm.
        lens_latitude_rad, lens_longitude_rad, lens_spin_rad: the contact lens on the eye (the joystick).
        aim_x_rad, aim_y_rad: the laser's micromanipulator mirror.
        slit_width_mm, slit_height_mm, slit_angle_rad: the slit. magnification: one of :data:`MAGNIFICATIONS`.
        lamp: the lamp's power 0..1.
        laser_spot_um, laser_power_mw, laser_duration_ms: the laser's settings.
        pattern_rows, pattern_cols, pattern_spacing: the pattern (1 x 1: single shots), its spacing edge to edge
            in spot widths.
        laser_ready: the laser is ready (False: standby, the pedal fires the aiming beam only).
        fire: the fire pedal.
        stereo_reduced: the microscope's stereo variator (a lever on the binocular; the built-in sensor card's
            channel 25, a latching switch): the
            objectives' convergence angle reduced from :data:`STEREO_ANGLE_DEG` to :data:`STEREO_REDUCED_DEG`,
            so that both eyes' lines of sight fit through a mirror of the contact lens or a small pupil. The view
            alone reads it.
    """

    x_mm: float = setting(0.0, lo=-50.0, hi=50.0, unit="mm")
    y_mm: float = setting(0.0, lo=-45.0, hi=45.0, unit="mm")
    z_mm: float = setting(-12.0, lo=-45.0, hi=45.0, unit="mm")
    lens_latitude_rad: float = setting(0.0, lo=0.0, hi=LATITUDE_STOP_RAD, unit="rad")
    lens_longitude_rad: float = setting(0.0, lo=-math.pi, hi=math.pi, unit="rad")
    lens_spin_rad: float = setting(0.0, lo=-math.pi, hi=math.pi, unit="rad")
    aim_x_rad: float = setting(0.0, lo=-0.06, hi=0.06, unit="rad")
    aim_y_rad: float = setting(0.0, lo=-0.06, hi=0.06, unit="rad")
    slit_width_mm: float = setting(1.0, lo=0.0, hi=14.0, unit="mm")
    slit_height_mm: float = setting(8.0, lo=0.3, hi=14.0, unit="mm")
    slit_angle_rad: float = setting(0.0, lo=-math.pi / 2, hi=math.pi / 2, unit="rad")
    magnification: float = setting(12.0, choices=MAGNIFICATIONS)
    lamp: float = setting(0.5, lo=0.0, hi=1.0)
    laser_spot_um: float = setting(200.0, lo=50.0, hi=1000.0, unit="um")
    laser_power_mw: float = setting(200.0, lo=50.0, hi=2000.0, unit="mW")
    laser_duration_ms: float = setting(100.0, lo=10.0, hi=3000.0, unit="ms")
    pattern_rows: int = setting(1, lo=1, hi=5)
    pattern_cols: int = setting(1, lo=1, hi=5)
    pattern_spacing: float = setting(1.0, lo=0.0, hi=3.0, unit="spot widths")
    laser_ready: bool = True
    fire: bool = False
    stereo_reduced: bool = False

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            checked = check_value("slit lamp", f.name, value, f.default, f.metadata.get("range"), SlitLampError)
            if checked is not value:
                object.__setattr__(self, f.name, checked)
        if self.pattern and not PATTERN_DURATION_MS[0] <= self.laser_duration_ms <= PATTERN_DURATION_MS[1]:
            lo, hi = PATTERN_DURATION_MS
            raise SlitLampError(f"slit lamp laser_duration_ms = {self.laser_duration_ms:g} with a "
                                f"{self.pattern_rows}x{self.pattern_cols} pattern: a pattern's spots must be "
                                f"{lo:g}-{hi:g} ms")

    @property
    def pattern(self) -> bool:
        """Whether the laser fires a pattern (more than one spot)."""
        return self.pattern_rows * self.pattern_cols > 1

    def replace(self, **changes: Any) -> SlitLampSettings:
        """These settings with ``changes`` applied, each checked.

        Raises:
            SlitLampError: an unknown setting, a wrong type or a value out of its range (named, with its range).
        """
        known = {f.name for f in dataclasses.fields(self)}
        for name in changes:
            if name not in known:
                raise SlitLampError(f"slit lamp {name}: unknown setting (known: {', '.join(sorted(known))})")
        return dataclasses.replace(self, **changes)

    @staticmethod
    def from_table(table: dict, source: str) -> SlitLampSettings:
        """Settings from a TOML table (``source`` names the file for the messages).

        Raises:
            SlitLampError: not a table, an unknown key, a wrong type, a value out of range (named with the file).
        """
        if not isinstance(table, dict):
            raise SlitLampError(f"{source}: slit lamp settings: expected a table")
        try:
            return SlitLampSettings().replace(**table)
        except SlitLampError as e:
            raise SlitLampError(f"{source}: {e}") from None


@dataclass(frozen=True)
class Beam:
    """The laser's central ray in the rig frame: ``origin_mm`` (3,) the micromanipulator's pivot, ``direction``
    (3,) unit, and ``focus_distance_mm``: how far along it the beam comes to its focus (on the focal plane)."""

    origin_mm: np.ndarray
    direction: np.ndarray
    focus_distance_mm: float


def laser_beam(s: SlitLampSettings, offset_mm: np.ndarray | None = None) -> Beam:
    """The beam the settings aim (rig frame): from the pivot above the slit lamp's focal point, tilted by the
    micromanipulator; ``offset_mm`` (2,) shifts its focus in the focal plane (a pattern's spot)."""
    pivot = np.array([s.x_mm, s.y_mm, s.z_mm + WORKING_DISTANCE_MM])
    target = np.array([s.x_mm + WORKING_DISTANCE_MM * math.tan(s.aim_x_rad),
                       s.y_mm + WORKING_DISTANCE_MM * math.tan(s.aim_y_rad), s.z_mm])
    if offset_mm is not None:
        target[:2] += np.asarray(offset_mm, float)
    d = target - pivot
    n = float(np.linalg.norm(d))
    return Beam(pivot, d / n, n)


@dataclass(frozen=True)
class _Transient:
    """A jerk or a saccade: a displacement (2,) rad reached in ``rise_s`` (minimum jerk) from ``t0``, then given
    back with time constant ``return_s``."""

    t0: float
    amplitude: np.ndarray
    rise_s: float
    return_s: float

    def at(self, t: np.ndarray) -> np.ndarray:
        u = np.clip((t - self.t0) / self.rise_s, 0.0, 1.0)
        shape = u**3 * (10 - 15 * u + 6 * u * u)
        back = np.exp(-np.maximum(t - self.t0 - self.rise_s, 0.0) / self.return_s)
        return (shape * back)[:, None] * self.amplitude[None, :]


class PatientEye:
    """The patient's eye's own motion: rotations (rad) about the rig's x and y axes (it looks up the slit lamp's
    axis; its turn about the visual axis is not modelled), as a function of time.

    Three parts, all scaled by ``nervousness`` (0: a still eye, 1: a very nervous patient):

    - drift: an Ornstein-Uhlenbeck process per axis (correlation time :attr:`DRIFT_TAU_S`), of standard deviation
      ``0.3 deg x nervousness`` (fixational drift is about a tenth of a degree in a calm subject);
    - jerks: Poisson events at ``0.6 nervousness`` a second, Gaussian amplitudes of ``1.5 deg x nervousness`` per
      axis, reached in 60 ms and given back over 0.35 s (the patient startles and looks back at the light);
    - fixation microsaccades: 1.5 a second (Martinez-Conde et al. 2004: 1-2 a second, under a degree), of about
      ``0.2 deg (0.5 + nervousness)``, 25 ms, mostly corrected within half a second.

    Args:
        nervousness: 0..1. seed: the random stream's seed (reproducible: the same seed gives the same path).

    Raises:
        SlitLampError: nervousness outside [0, 1], a seed that is not an integer >= 0.
    """

    DRIFT_TAU_S = 0.4
    STEP_S = 1e-3
    CHUNK_S = 1.0

    def __init__(self, nervousness: float = 0.3, seed: int = 0):
        if isinstance(nervousness, bool) or not isinstance(nervousness, int | float) or \
                not (math.isfinite(nervousness) and 0.0 <= nervousness <= 1.0):
            raise SlitLampError(f"patient nervousness = {nervousness!r}: must be in [0, 1]")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise SlitLampError(f"patient seed = {seed!r}: must be an integer >= 0")
        self.nervousness = float(nervousness)
        self._rng = np.random.default_rng(seed)
        self._drift = np.zeros((1, 2))
        self._events: list[_Transient] = []
        self._until = 0.0

    def _extend(self, t: float) -> None:
        n = self.nervousness
        while self._until <= t:
            steps = int(round(self.CHUNK_S / self.STEP_S))
            a = math.exp(-self.STEP_S / self.DRIFT_TAU_S)
            sd = math.radians(0.3) * n * math.sqrt(1.0 - a * a)
            noise = self._rng.normal(0.0, 1.0, (steps, 2)) * sd
            out = np.empty((steps, 2))
            x = self._drift[-1]
            for k in range(steps):  # an AR(1) recursion: one step a millisecond
                x = a * x + noise[k]
                out[k] = x
            self._drift = np.concatenate([self._drift, out])
            t0 = self._until
            for rate, amp, rise, back in ((0.6 * n, math.radians(1.5) * n, 0.06, 0.35),
                                          (1.5 if n > 0 else 0.0, math.radians(0.2) * (0.5 + n), 0.025, 0.5)):
                count = self._rng.poisson(rate * self.CHUNK_S)
                times = np.sort(self._rng.uniform(t0, t0 + self.CHUNK_S, count))
                for tt in times:
                    self._events.append(_Transient(float(tt), self._rng.normal(0.0, amp, 2), rise, back))
            self._until += self.CHUNK_S

    def angles(self, t_s: float | np.ndarray) -> np.ndarray:
        """The eye's rotations about the rig's x and y at ``t_s`` (scalar or (N,)), rad: (2,) or (N, 2).

        Raises:
            SlitLampError: a negative or non-finite time.
        """
        t = np.atleast_1d(np.asarray(t_s, float))
        if not np.all(np.isfinite(t)) or np.any(t < 0):
            raise SlitLampError(f"patient eye: time {t_s!r} s: must be finite and >= 0")
        self._extend(float(t.max()))
        grid = np.arange(len(self._drift)) * self.STEP_S
        out = np.stack([np.interp(t, grid, self._drift[:, i]) for i in range(2)], axis=1)
        lo, hi = float(t.min()), float(t.max())
        for ev in self._events:  # those begun by then and not yet given back (e^-12 of them left)
            if ev.t0 <= hi and lo - ev.t0 < ev.rise_s + 12.0 * ev.return_s:
                out += ev.at(t)
        return out[0] if np.ndim(t_s) == 0 else out

    def _angles_at(self, t: float) -> tuple[float, float]:
        """:meth:`angles` at one time, in scalar arithmetic (the loop asks once a tick)."""
        if not (math.isfinite(t) and t >= 0):
            raise SlitLampError(f"patient eye: time {t!r} s: must be finite and >= 0")
        self._extend(t)
        f = t / self.STEP_S
        i = min(int(f), len(self._drift) - 2)
        w = f - i
        ax = (1 - w) * self._drift[i, 0] + w * self._drift[i + 1, 0]
        ay = (1 - w) * self._drift[i, 1] + w * self._drift[i + 1, 1]
        for ev in self._events:
            dt = t - ev.t0
            if dt < 0 or dt > ev.rise_s + 12.0 * ev.return_s:
                continue
            u = min(dt / ev.rise_s, 1.0)
            k = u**3 * (10 - 15 * u + 6 * u * u) * math.exp(-max(dt - ev.rise_s, 0.0) / ev.return_s)
            ax += k * ev.amplitude[0]
            ay += k * ev.amplitude[1]
        return float(ax), float(ay)

    def R_rig_eye(self, t_s: float) -> np.ndarray:
        """(3, 3) the eye's rotation at ``t_s`` (``Rx(ax) @ Ry(ay)``, about the eye centre)."""
        ax, ay = self._angles_at(float(t_s))
        cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
        return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
