"""Scripted maneuvers: time-parameterised trajectories of the eye and the two instrument tips, with seeded tremor.

A maneuver is a list of keyframes (time, eye angles, light-pipe tip, tool tip, jaw opening) joined by minimum-jerk
segments, plus physiological tremor: a sum of sinusoids in the 6-12 Hz band with seeded random frequencies and
phases, so that sampling is deterministic in ``t`` for a given seed. Tip positions are in the eye frame, mm (the
instruments sit in trocars fixed on the eye); eye angles in the file are degrees, in code radians.

Built in: ``navigate`` (the vitrector's tip visits targets on the posterior pole) and ``peel`` (the forceps approach
the macula, grasp the membrane and pull tangentially). A TOML file with the same fields defines others.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mechanical.errors import MechanicalError

TREMOR_TERMS = 6


class ManeuverError(MechanicalError, ValueError):
    """A maneuver that cannot be built or driven: a bad file, or a pose it reaches at some time (named)."""


@dataclass(frozen=True)
class Keyframe:
    """One keyframe: time (s), eye angles (3,) rad, light-pipe tip (3,) and tool tip (3,) in the eye frame (mm),
    jaw opening 0..1."""

    t: float
    eye_rad: np.ndarray
    light_tip_mm: np.ndarray
    tool_tip_mm: np.ndarray
    jaw: float


@dataclass(frozen=True)
class ManeuverSample:
    """The scripted targets at one instant (eye frame for tips, mm; eye angles rad and rad/s)."""

    t: float
    eye_rad: np.ndarray
    eye_rate_rad_s: np.ndarray
    light_tip_mm: np.ndarray
    tool_tip_mm: np.ndarray
    jaw: float


@dataclass(frozen=True)
class Tremor:
    """Tremor amplitudes: RMS of each tip coordinate (mm) and of each eye angle (rad), in a frequency band (Hz)."""

    tip_rms_mm: float = 0.015
    eye_rms_rad: float = 0.0003
    band_hz: tuple[float, float] = (6.0, 12.0)


class Maneuver:
    """A scripted maneuver; ``sample(t)`` gives its targets at time ``t`` seconds.

    Args:
        name: shown in errors and summaries.
        tool: the instrument in the tool trocar (key of the rig's ``[instruments]``).
        keyframes: at least one, in increasing time; the maneuver lasts until the last.
        tremor: tremor amplitudes; None for none.
        seed: seeds the tremor's frequencies and phases.
    """

    def __init__(self, name: str, tool: str, keyframes: list[Keyframe], tremor: Tremor | None = Tremor(),
                 seed: int = 0):
        if not keyframes:
            raise ManeuverError(f"maneuver {name!r}: no keyframes")
        times = [k.t for k in keyframes]
        if times[0] != 0.0 or any(b <= a for a, b in zip(times, times[1:], strict=False)):
            raise ManeuverError(f"maneuver {name!r}: keyframe times must start at 0 and increase, got {times}")
        self.name, self.tool, self.keyframes = name, tool, keyframes
        self.duration_s = times[-1]
        self._times = np.array(times)
        rng = np.random.default_rng(seed)
        lo, hi = tremor.band_hz if tremor else (0.0, 0.0)
        # 9 channels: light tip xyz, tool tip xyz, eye angles; TREMOR_TERMS sinusoids each.
        self._freq = rng.uniform(lo, hi, size=(9, TREMOR_TERMS))
        self._phase = rng.uniform(0.0, 2 * math.pi, size=(9, TREMOR_TERMS))
        per_term = math.sqrt(2.0 / TREMOR_TERMS)
        amp = np.zeros(9)
        if tremor:
            amp[:6], amp[6:] = tremor.tip_rms_mm * per_term, tremor.eye_rms_rad * per_term
        self._amp = amp

    def sample(self, t: float) -> ManeuverSample:
        """The targets at ``t`` seconds (held at the last keyframe after the end)."""
        ks = self.keyframes
        i = int(np.searchsorted(self._times, t, side="right")) - 1
        i = min(max(i, 0), len(ks) - 1)
        if i == len(ks) - 1:
            a = b = ks[-1]
            s, ds = 1.0, 0.0
        else:
            a, b = ks[i], ks[i + 1]
            span = b.t - a.t
            u = (t - a.t) / span
            s = u**3 * (10 - 15 * u + 6 * u * u)  # minimum jerk
            ds = 30 * u * u * (1 - u) ** 2 / span
        arg = 2 * math.pi * self._freq * t + self._phase
        trem = self._amp * np.sin(arg).sum(axis=1)
        trem_rate = self._amp * (2 * math.pi * self._freq * np.cos(arg)).sum(axis=1)
        return ManeuverSample(
            t=t,
            eye_rad=a.eye_rad + s * (b.eye_rad - a.eye_rad) + trem[6:],
            eye_rate_rad_s=ds * (b.eye_rad - a.eye_rad) + trem_rate[6:],
            light_tip_mm=a.light_tip_mm + s * (b.light_tip_mm - a.light_tip_mm) + trem[0:3],
            tool_tip_mm=a.tool_tip_mm + s * (b.tool_tip_mm - a.tool_tip_mm) + trem[3:6],
            jaw=float(a.jaw + s * (b.jaw - a.jaw)),
        )


def retina_point(radius_mm: float, polar_deg: float, azimuth_deg: float, height_mm: float) -> np.ndarray:
    """A point ``height_mm`` above the retina (eye frame, mm), ``polar_deg`` from the posterior pole (-z)."""
    th, ph = math.radians(polar_deg), math.radians(azimuth_deg)
    r = radius_mm - height_mm
    return r * np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), -math.cos(th)])


def _kf(t: float, eye_deg: tuple[float, float, float], light: np.ndarray, tool: np.ndarray, jaw: float) -> Keyframe:
    return Keyframe(t, np.radians(np.array(eye_deg, dtype=float)), np.asarray(light, float),
                    np.asarray(tool, float), jaw)


def navigate(radius_mm: float, seed: int = 0, tremor: Tremor | None = Tremor()) -> Maneuver:
    """The vitrector's tip visits five targets 1 mm above the posterior pole; the eye rolls a little."""
    R = radius_mm
    light = retina_point(R, 28.0, 160.0, 6.0)
    targets = [(0.0, 0.0), (12.0, 0.0), (12.0, 90.0), (12.0, 180.0), (12.0, 270.0), (0.0, 0.0)]
    kfs = [_kf(0.0, (0, 0, 0), light, retina_point(R, 25.0, 20.0, 5.0), 0.0)]
    t = 0.0
    for n, (polar, az) in enumerate(targets):
        eye = (2.0 * math.sin(n), 2.0 * math.cos(n) - 2.0, 0.0)
        t += 0.8
        kfs.append(_kf(t, eye, light, retina_point(R, polar, az, 1.0), 0.0))
        t += 0.4
        kfs.append(_kf(t, eye, light, retina_point(R, polar, az, 1.0), 0.0))
    return Maneuver("navigate", "vitrector", kfs, tremor, seed)


def peel(radius_mm: float, seed: int = 0, tremor: Tremor | None = Tremor()) -> Maneuver:
    """The forceps approach the macula with jaws open, close on the membrane, and pull it 2.5 mm tangentially."""
    R = radius_mm
    light = retina_point(R, 22.0, 150.0, 5.0)
    grasp = retina_point(R, 4.0, 0.0, 0.15)
    tangent = np.array([-1.0, 0.0, 0.0])  # along the retina, away from the tool trocar's side
    kfs = [
        _kf(0.0, (0, 0, 0), light, retina_point(R, 22.0, 30.0, 5.0), 1.0),
        _kf(1.5, (1.0, -1.0, 0.0), light, retina_point(R, 5.0, 0.0, 1.0), 1.0),
        _kf(2.2, (1.0, -1.0, 0.0), light, grasp, 1.0),
        _kf(2.6, (1.0, -1.0, 0.0), light, grasp, 0.0),
        _kf(4.4, (-1.0, -2.0, 0.0), retina_point(R, 18.0, 160.0, 5.0), grasp + 2.5 * tangent + [0, 0, 0.5], 0.0),
        _kf(5.0, (-1.0, -2.0, 0.0), retina_point(R, 18.0, 160.0, 5.0), grasp + 2.5 * tangent + [0, 0, 0.5], 0.0),
    ]
    return Maneuver("peel", "forceps", kfs, tremor, seed)


BUILTIN = {"navigate": navigate, "peel": peel}


def load_maneuver(name_or_path: str, radius_mm: float, seed: int = 0) -> Maneuver:
    """A built-in maneuver by name, or one read from a TOML file.

    The file holds ``name``, ``tool``, an optional ``[tremor]`` table (``tip_rms_mm``, ``eye_rms_rad``,
    ``band_hz``) and ``[[keyframes]]`` with ``t`` (s), ``eye_deg`` (3), ``light_tip`` (3, eye frame mm),
    ``tool_tip`` (3, eye frame mm) and ``jaw`` (0..1).

    Raises:
        ManeuverError: unknown name, unreadable file, or a missing or malformed key (named).
    """
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path](radius_mm, seed)
    path = Path(name_or_path)
    if not path.exists():
        raise ManeuverError(f"{name_or_path!r}: neither a built-in maneuver ({', '.join(BUILTIN)}) nor a file")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ManeuverError(f"{path}: not valid TOML: {e}") from e

    def vec(entry: dict, key: str, where: str, n: int = 3) -> np.ndarray:
        v = entry.get(key)
        if not isinstance(v, list) or len(v) != n or not all(isinstance(x, int | float) for x in v):
            raise ManeuverError(f"{path}: {where} {key} = {v!r}: expected {n} numbers")
        return np.array(v, dtype=float)

    def num(entry: dict, key: str, where: str) -> float:
        v = entry.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ManeuverError(f"{path}: {where} {key} = {v!r}: expected a finite number")
        return float(v)

    tool = doc.get("tool")
    if not isinstance(tool, str):
        raise ManeuverError(f"{path}: tool: missing (the instrument in the tool trocar)")
    entries = doc.get("keyframes")
    if not isinstance(entries, list) or not entries:
        raise ManeuverError(f"{path}: [[keyframes]]: missing")
    kfs = []
    for i, e in enumerate(entries):
        where = f"[[keyframes]] #{i}"
        kfs.append(_kf(num(e, "t", where), tuple(vec(e, "eye_deg", where)), vec(e, "light_tip", where),
                       vec(e, "tool_tip", where), num(e, "jaw", where)))
    trem_doc = doc.get("tremor", {})
    tremor = Tremor(tip_rms_mm=float(trem_doc.get("tip_rms_mm", Tremor.tip_rms_mm)),
                    eye_rms_rad=float(trem_doc.get("eye_rms_rad", Tremor.eye_rms_rad)),
                    band_hz=tuple(trem_doc.get("band_hz", Tremor.band_hz)))
    return Maneuver(str(doc.get("name", path.stem)), tool, kfs, tremor, seed)
