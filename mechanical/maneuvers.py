"""Scripted maneuvers: time-parameterised trajectories of the eye and the two instrument tips, with seeded tremor.

A maneuver is a list of keyframes (time, eye angles, light-pipe tip, tool tip, jaw opening) joined by minimum-jerk
segments, plus physiological tremor: a sum of sinusoids in the 6-12 Hz band with seeded random frequencies and
phases, so that sampling is deterministic in ``t`` for a given seed. Tip positions are in the eye frame, mm (the
instruments sit in trocars fixed on the eye); eye angles in the file are degrees, in code radians.

Built in: ``navigate`` (the vitrector's tip visits targets on the posterior pole), ``peel`` (the forceps approach
the macula, grasp the membrane and pull tangentially) and ``brisk`` (fast, jerky moves, for tracking at webcam rates).
A TOML file with the same fields defines others.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np

from mechanical import settings
from mechanical.errors import MechanicalError
from mechanical.maneuvers_retinopexy import retinopexy
from mechanical.maneuvers_vitrectomy import core_vitrectomy
from mechanical.settings import NAME_CHARS, setting, show, show_key

TREMOR_TERMS = 6
# Eye angles a keyframe may ask for, degrees: beyond a quarter turn the trocars would face the cameras; the rig's
# gimbal stops (far smaller) are checked when the maneuver is driven.
MAX_EYE_DEG = 90.0
# The last keyframe's time, s: a day (no training session lasts longer, and the maneuver is checked at every physics
# tick before a run).
MAX_MANEUVER_S = 24 * 3600.0
# A tip coordinate (eye frame), mm: no point of the rig is a metre from its centre (the eye is 12 mm in radius, the
# cameras 110 mm away); whether a tip is inside the eye is checked when the maneuver is driven, with the rig's centre.
MAX_TIP_MM = 1000.0
FILE_KEYS = ("name", "tool", "tremor", "keyframes")
KEYFRAME_KEYS = ("t", "eye_deg", "light_tip", "tool_tip", "jaw")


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
    """Tremor amplitudes: RMS of each tip coordinate (mm) and of each eye angle (rad), in a frequency band (Hz).

    Attributes:
        tip_rms_mm: RMS of each tip coordinate, mm, [0, 1] (a surgeon's physiological tremor is ~0.01-0.1 mm).
        eye_rms_rad: RMS of each eye angle, rad, [0, 0.05].
        band_hz: (low, high) of the tremor band, Hz, each in (0, 100], low < high.
    """

    tip_rms_mm: float = setting(0.015, lo=0.0, hi=1.0, unit="mm")
    eye_rms_rad: float = setting(0.0003, lo=0.0, hi=0.05, unit="rad")
    band_hz: tuple[float, float] = setting((6.0, 12.0), lo=0.0, lo_open=True, hi=100.0, unit="Hz", items=True)


class Maneuver:
    """A scripted maneuver; ``sample(t)`` gives its targets at time ``t`` seconds.

    Args:
        name: shown in errors and summaries.
        tool: the instrument in the tool trocar (key of the rig's ``[instruments]``).
        keyframes: at least one, in increasing time; the maneuver lasts until the last.
        tremor: tremor amplitudes; None for none.
        seed: seeds the tremor's frequencies and phases.
        source: the file it was read from (named in errors), None for a built-in.
    """

    def __init__(self, name: str, tool: str, keyframes: list[Keyframe], tremor: Tremor | None = Tremor(),
                 seed: int = 0, source: Path | None = None):
        if not keyframes:
            raise ManeuverError(f"maneuver {show(name)}: no keyframes")
        times = [k.t for k in keyframes]
        if times[0] != 0.0 or any(b <= a for a, b in zip(times, times[1:], strict=False)):
            raise ManeuverError(f"maneuver {show(name)}: keyframe times must start at 0 and increase, got {times}")
        self.name, self.tool, self.keyframes, self.source, self.tremor = name, tool, keyframes, source, tremor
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

    @property
    def where(self) -> str:
        """How errors name this maneuver: its file and name, or a built-in's name."""
        return f"{self.source}: maneuver {show(self.name)}" if self.source else f"maneuver {show(self.name)}"

    def keyframes_at(self, t: float) -> str:
        """Which keyframes make the path at ``t`` s, for messages: ``[[keyframes]] #1 to #2`` (or one at the end)."""
        i = int(np.searchsorted(self._times, t, side="right")) - 1
        i = min(max(i, 0), len(self.keyframes) - 1)
        return f"[[keyframes]] #{i}" if i == len(self.keyframes) - 1 else f"[[keyframes]] #{i} to #{i + 1}"

    def sample_many(self, t: np.ndarray) -> ManeuverSample:
        """:meth:`sample` at many times at once: ``t`` (N,) s; every field of the result has a leading axis N
        (``eye_rad`` (N, 3), ``jaw`` (N,), ...). The same arithmetic as :meth:`sample`, vectorised."""
        t = np.asarray(t, dtype=float)
        ks = self.keyframes
        i = np.clip(np.searchsorted(self._times, t, side="right") - 1, 0, len(ks) - 1)
        last = i == len(ks) - 1
        j = np.where(last, i, i + 1)
        span = np.where(last, 1.0, self._times[j] - self._times[i])
        u = np.where(last, 0.0, (t - self._times[i]) / span)
        s = np.where(last, 1.0, u**3 * (10 - 15 * u + 6 * u * u))
        ds = np.where(last, 0.0, 30 * u * u * (1 - u) ** 2 / span)
        arg = 2 * math.pi * self._freq[None] * t[:, None, None] + self._phase[None]
        trem = self._amp * np.sin(arg).sum(axis=2)
        trem_rate = self._amp * (2 * math.pi * self._freq[None] * np.cos(arg)).sum(axis=2)

        def path(attr: str) -> tuple[np.ndarray, np.ndarray]:
            values = np.array([getattr(k, attr) for k in ks], dtype=float)
            return values[i], values[j] - values[i]

        eye_a, eye_d = path("eye_rad")
        light_a, light_d = path("light_tip_mm")
        tool_a, tool_d = path("tool_tip_mm")
        jaw_a, jaw_d = path("jaw")
        return ManeuverSample(
            t=t,
            eye_rad=eye_a + s[:, None] * eye_d + trem[:, 6:],
            eye_rate_rad_s=ds[:, None] * eye_d + trem_rate[:, 6:],
            light_tip_mm=light_a + s[:, None] * light_d + trem[:, 0:3],
            tool_tip_mm=tool_a + s[:, None] * tool_d + trem[:, 3:6],
            jaw=jaw_a + s * jaw_d,
        )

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
    """The forceps approach the macula with jaws open, close on the membrane, and pull it 2.5 mm tangentially (the
    pinch tears a small piece out: the first 5 s); then they let go, regrasp the membrane at its edge (13 degrees
    from the pole, on the tool's side) and peel it back across the pole, lifting, for 11.6 s: a flap of about 40 %
    of the default 3 mm membrane comes up by 20 s (measured with the scripted poses)."""
    R = radius_mm
    light = retina_point(R, 22.0, 150.0, 5.0)
    light2 = retina_point(R, 18.0, 160.0, 5.0)
    grasp = retina_point(R, 4.0, 0.0, 0.15)
    tangent = np.array([-1.0, 0.0, 0.0])  # along the retina, away from the tool trocar's side
    pulled = grasp + 2.5 * tangent + [0, 0, 0.5]
    rim = retina_point(R, 13.0, 0.0, 0.15)
    kfs = [
        _kf(0.0, (0, 0, 0), light, retina_point(R, 22.0, 30.0, 5.0), 1.0),
        _kf(1.5, (1.0, -1.0, 0.0), light, retina_point(R, 5.0, 0.0, 1.0), 1.0),
        _kf(2.2, (1.0, -1.0, 0.0), light, grasp, 1.0),
        _kf(2.6, (1.0, -1.0, 0.0), light, grasp, 0.0),
        _kf(4.4, (-1.0, -2.0, 0.0), light2, pulled, 0.0),
        _kf(5.0, (-1.0, -2.0, 0.0), light2, pulled, 0.0),
        # the edge peel
        _kf(5.5, (-1.0, -2.0, 0.0), light2, pulled + [0, 0, 0.3], 1.0),
        _kf(7.0, (0.0, -1.0, 0.0), light2, retina_point(R, 13.0, 0.0, 1.0), 1.0),
        _kf(8.0, (0.0, -1.0, 0.0), light2, rim, 1.0),
        _kf(8.4, (0.0, -1.0, 0.0), light2, rim, 0.0),
        _kf(16.0, (0.0, -1.0, 0.0), light2, retina_point(R, 2.0, 0.0, 1.3), 0.0),
        _kf(20.0, (0.0, -1.0, 0.0), light2, retina_point(R, 6.0, 180.0, 1.6), 0.0),
    ]
    return Maneuver("peel", "forceps", kfs, tremor, seed)


# The brisk maneuver: fast, jerky moves of both tips and quick turns of the eye, for tracking at webcam rates. Both tips
# jump between random targets over the posterior pole (1-6 mm above the retina, up to 35° from the pole) in
# minimum-jerk segments of 0.06-0.2 s, each at least 4 mm, with peak speeds up to BRISK_MAX_TIP_SPEED_MM_S (a brisk
# surgeon: 30-100 mm/s is common, the fastest moves reach 150 mm/s); the eye turns between random angles within
# ±BRISK_MAX_EYE_DEG about x and y in segments of 0.15-0.35 s (its equator LEDs up to about 1 mm between exposures
# at 30 Hz). Moves are held briefly between, as surgeons pause. Seeded: the same seed gives the same path.
BRISK_MAX_TIP_SPEED_MM_S = 150.0
BRISK_MAX_EYE_DEG = 15.0
# a minimum-jerk segment's peak speed over its mean speed
_PEAK = 1.875


def _target(rng: np.random.Generator, radius_mm: float, side: float) -> np.ndarray:
    """A tip target over the posterior pole, on the instrument's own side (``side`` = ±1 along x)."""
    polar = rng.uniform(0.0, 35.0)
    azimuth = rng.uniform(-70.0, 70.0) + (0.0 if side > 0 else 180.0)
    return retina_point(radius_mm, polar, azimuth, rng.uniform(1.0, 6.0))


def _far_target(rng: np.random.Generator, radius_mm: float, side: float, old: np.ndarray) -> np.ndarray:
    """A target at least 4 mm from ``old`` (the moves are sweeps, not nudges)."""
    for _ in range(50):
        p = _target(rng, radius_mm, side)
        if np.linalg.norm(p - old) >= 4.0:
            return p
    return p


def brisk(radius_mm: float, seed: int = 0, tremor: Tremor | None = Tremor(), duration_s: float = 6.0,
          tool: str = "forceps") -> Maneuver:
    """The brisk maneuver (see the module's text), about ``duration_s`` long."""
    rng = np.random.default_rng([seed, 1789])
    light, tip = _target(rng, radius_mm, -1.0), _target(rng, radius_mm, 1.0)
    eye = np.zeros(3)
    kfs = [Keyframe(0.0, eye.copy(), light, tip, 0.5)]
    t = 0.0
    while t < duration_s:
        span = float(rng.uniform(0.06, 0.2))
        new_light, new_tip = _far_target(rng, radius_mm, -1.0, light), _far_target(rng, radius_mm, 1.0, tip)
        # keep the peak speed within the limit: shorten the move where it would be faster
        for new, old in ((new_light, light), (new_tip, tip)):
            d = float(np.linalg.norm(new - old))
            if _PEAK * d / span > BRISK_MAX_TIP_SPEED_MM_S:
                new[:] = old + (new - old) * (BRISK_MAX_TIP_SPEED_MM_S * span / (_PEAK * d))
        if rng.uniform() < 0.5:
            eye = np.radians(np.array([rng.uniform(-BRISK_MAX_EYE_DEG, BRISK_MAX_EYE_DEG),
                                       rng.uniform(-BRISK_MAX_EYE_DEG, BRISK_MAX_EYE_DEG), 0.0]))
            span = max(span, float(rng.uniform(0.15, 0.35)))
        t += span
        light, tip = new_light, new_tip
        kfs.append(Keyframe(round(t, 6), eye.copy(), light.copy(), tip.copy(), float(rng.uniform(0.0, 1.0))))
        hold = float(rng.uniform(0.0, 0.15))
        if hold > 0.02:
            t += hold
            kfs.append(Keyframe(round(t, 6), eye.copy(), light.copy(), tip.copy(), kfs[-1].jaw))
    return Maneuver("brisk", tool, kfs, tremor, seed)


def peak_speeds(maneuver: Maneuver, dt: float = 1e-3) -> dict[str, float]:
    """The largest scripted speeds: tips (mm/s) and eye (rad/s), sampled every ``dt`` s."""
    ts = np.arange(0.0, maneuver.duration_s, dt)
    s = [maneuver.sample(float(t)) for t in ts]
    light = np.array([x.light_tip_mm for x in s])
    tool = np.array([x.tool_tip_mm for x in s])
    eye = np.array([x.eye_rate_rad_s for x in s])
    return {"light_mm_s": float(np.max(np.linalg.norm(np.diff(light, axis=0), axis=1)) / dt),
            "tool_mm_s": float(np.max(np.linalg.norm(np.diff(tool, axis=0), axis=1)) / dt),
            "eye_rad_s": float(np.max(np.linalg.norm(eye, axis=1)))}


BUILTIN = {"navigate": navigate, "peel": peel, "brisk": brisk,
           "core_vitrectomy": partial(core_vitrectomy, maneuver=Maneuver, keyframe=Keyframe, tremor=Tremor),
           "retinopexy": partial(retinopexy, maneuver=Maneuver, keyframe=Keyframe, tremor=Tremor)}


def load_maneuver(name_or_path: str, radius_mm: float, seed: int = 0) -> Maneuver:
    """A built-in maneuver by name, or one read from a TOML file.

    The file holds ``name`` (a string; default: the file's stem), ``tool`` (the instrument in the tool trocar, a key
    of the rig's ``[instruments]``), an optional ``[tremor]`` table (``tip_rms_mm``, ``eye_rms_rad``, ``band_hz``:
    see :class:`Tremor` for units and ranges) and ``[[keyframes]]`` with ``t`` (s, the first 0, increasing),
    ``eye_deg`` (3 angles, degrees, each within +-90), ``light_tip`` and ``tool_tip`` (3 each, eye frame, mm, within
    +-1000) and ``jaw`` (0..1); the last keyframe at most a day (:data:`MAX_MANEUVER_S`) after the first. No other
    key is accepted. Whether the tips stay inside the eye is checked when the maneuver is driven
    (:meth:`mechanical.twin.VirtualRig.validate`), naming the file, the time, the keyframes and the key.

    Raises:
        ManeuverError: unknown name, unreadable file, or a missing, unknown, mistyped or out-of-range key; the message
            names the file and the key.
    """
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path](radius_mm, seed)
    path = Path(name_or_path)
    try:
        exists, is_file = path.exists(), path.is_file()
    except OSError as e:  # a name too long, a loop of links
        raise ManeuverError(f"{show(name_or_path)}: cannot be read: {e.strerror or e}") from e
    if not exists:
        raise ManeuverError(f"{show(name_or_path)}: neither a built-in maneuver ({', '.join(BUILTIN)}) nor a file")
    if not is_file:
        raise ManeuverError(f"{path}: not a file (a maneuver is a TOML file)")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ManeuverError(f"{path}: not a text file (a maneuver is a TOML file): {e.reason} at byte {e.start}") from e
    except OSError as e:
        raise ManeuverError(f"{path}: cannot be read: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ManeuverError(f"{path}: not valid TOML: {e}") from e
    return _parse(doc, path, seed)


def _parse(doc: dict, path: Path, seed: int) -> Maneuver:
    def fail(where: str, key: str, value, why: str) -> ManeuverError:
        return ManeuverError(f"{path}: {where}{key} = {show(value)}: {why}")

    def vec(entry: dict, key: str, where: str, lo: float | None = None, hi: float | None = None) -> np.ndarray:
        if key not in entry:
            raise ManeuverError(f"{path}: {where}{key}: missing key")
        v = entry[key]
        if not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v):
            raise fail(where, key, v, "expected 3 numbers")
        if not all(math.isfinite(x) for x in v):
            raise fail(where, key, v, "expected 3 finite numbers")
        if lo is not None and not all(lo <= x <= hi for x in v):
            raise fail(where, key, v, f"out of range: each must be in [{lo:g}, {hi:g}]")
        return np.array(v, dtype=float)

    def num(entry: dict, key: str, where: str, lo: float, hi: float) -> float:
        if key not in entry:
            raise ManeuverError(f"{path}: {where}{key}: missing key")
        v = entry[key]
        if not _is_number(v):
            raise fail(where, key, v, "expected a number")
        if not math.isfinite(v):
            raise fail(where, key, v, "expected a finite number")
        if not lo <= v <= hi:
            raise fail(where, key, v, f"out of range: must be in [{lo:g}, {hi:g}]")
        return float(v)

    for key in doc:
        if key not in FILE_KEYS:
            raise ManeuverError(f"{path}: {show_key(key)}: unknown key (known: {', '.join(FILE_KEYS)})")
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not 0 < len(name) <= NAME_CHARS:
        raise fail("", "name", name, f"expected a name, a string of 1 to {NAME_CHARS} characters")
    if "tool" not in doc:
        raise ManeuverError(f"{path}: tool: missing key (the instrument in the tool trocar)")
    tool = doc["tool"]
    if not isinstance(tool, str) or not tool:
        raise fail("", "tool", tool, "expected the name of an instrument of the rig (a string)")
    entries = doc.get("keyframes")
    if entries is None:
        raise ManeuverError(f"{path}: [[keyframes]]: missing")
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise fail("", "keyframes", entries, "expected [[keyframes]] tables")
    kfs = []
    for i, e in enumerate(entries):
        where = f"[[keyframes]] #{i} "
        for key in e:
            if key not in KEYFRAME_KEYS:
                raise ManeuverError(f"{path}: {where}{show_key(key)}: unknown key (known: "
                                    f"{', '.join(KEYFRAME_KEYS)})")
        t = num(e, "t", where, 0.0, MAX_MANEUVER_S)
        if i == 0 and t != 0.0:
            raise fail(where, "t", e["t"], "the first keyframe is at t = 0")
        if i > 0 and t <= kfs[-1].t:
            raise fail(where, "t", e["t"], f"keyframe times must increase (the one before is at {kfs[-1].t:g} s)")
        kfs.append(_kf(t, tuple(vec(e, "eye_deg", where, -MAX_EYE_DEG, MAX_EYE_DEG)),
                       vec(e, "light_tip", where, -MAX_TIP_MM, MAX_TIP_MM),
                       vec(e, "tool_tip", where, -MAX_TIP_MM, MAX_TIP_MM), num(e, "jaw", where, 0.0, 1.0)))
    tremor = settings.load(Tremor, doc.get("tremor", {}), str(path), "tremor", error=ManeuverError)
    if len(tremor.band_hz) != 2 or not tremor.band_hz[0] < tremor.band_hz[1]:
        raise fail("[tremor] ", "band_hz", tremor.band_hz, "expected [low, high] in Hz with low < high")
    tremor = replace(tremor, band_hz=(float(tremor.band_hz[0]), float(tremor.band_hz[1])))
    return Maneuver(name, tool, kfs, tremor, seed, source=path)


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)
