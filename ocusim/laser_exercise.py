"""The photocoagulation exercise: its file (targets on the fundus, the patient), the fundus's zones (fovea, optic
disc, large vessels, the targets) and its scoring as events (the scripted barrage that ``ocusim demo --mode
photocoagulation`` runs is :mod:`ocusim.laser_script`).

An exercise file (TOML; every key checked, errors name the file and the key)::

    name = "barrage around a tear, PRP outside the arcades"
    duration_s = 12.0          # the session's length, s
    nervousness = 0.15         # the patient (mechanical.slitlamp.PatientEye)
    seed = 0

    [fovea]                    # optional: where the fovea is (default: the posterior pole) and its radius
    polar_deg = 0.0
    azimuth_deg = 0.0
    radius_mm = 0.75
    [disc]                     # optional: default, found in the fundus photograph (its brightest blob)
    radius_mm = 0.9
    [vessels]
    min_width_um = 90.0        # a "large vessel" is wider than this (segmented from the fundus's green)

    [[targets]]                # a barrage: a ring of burns around a break
    name = "tear"
    kind = "barrage"
    position_mm = [x, y, z]    # the break's centre, on the retina (eye frame)
    ring_radius_mm = 1.2
    band_mm = 0.6              # burns within ring +- band / 2 count for it
    [[targets]]                # panretinal: burns spread over a zone outside the arcades
    name = "prp"
    kind = "panretinal"
    polar_deg = [40.0, 52.0]
    azimuth_deg = [-25.0, 25.0]

The spacing the score wants is half to one burn width between burns (edge to edge), the rule of the issue and the
Novus Spectra manual's PRP ("a space of untreated retina between the laser burns approximately equal to the diameter
of the laser spot").
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mechanical.textfile import read_text_file
from ocusim.errors import ConfigError

__all__ = ["BUILTIN_EXERCISE", "SPACING_WIDTHS", "Exercise", "Target", "Zones", "load_exercise", "parse_exercise",
           "score", "sphere_point"]

SPACING_WIDTHS = (0.5, 1.0)  # the wanted edge-to-edge gap between burns, in burn widths
ORA_POLAR_DEG = 112.0  # render.eye.ORA_POLAR_DEG: the retina ends at the ora serrata

BUILTIN_EXERCISE = """\
# The built-in photocoagulation exercise: a barrage around a horseshoe tear in the mid-periphery (superior, seen
# through the lens's 73-degree mirror) and a patch of panretinal photocoagulation outside the temporal arcades.
name = "barrage and PRP"
duration_s = 14.0
nervousness = 0.15
seed = 0

[fovea]
radius_mm = 0.75

[disc]
radius_mm = 0.9

[vessels]
min_width_um = 90.0

[[targets]]
name = "tear"
kind = "barrage"
polar_deg = 60.0
azimuth_deg = 90.0
ring_radius_mm = 1.2
band_mm = 0.6

[[targets]]
name = "prp"
kind = "panretinal"
polar_deg = [40.0, 52.0]
azimuth_deg = [-25.0, 25.0]
"""


def sphere_point(polar_deg: float, azimuth_deg: float, radius_mm: float, center_mm: np.ndarray) -> np.ndarray:
    """(3,) the retina point ``polar_deg`` from the posterior pole (-z) at ``azimuth_deg`` (from +x towards +y)."""
    t, p = math.radians(polar_deg), math.radians(azimuth_deg)
    return np.asarray(center_mm, float) + radius_mm * np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p),
                                                                -math.cos(t)])


@dataclass(frozen=True)
class Target:
    """One target. ``kind`` ``barrage``: ``center_mm`` (3,) on the retina, ``ring_radius_mm``, ``band_mm``;
    ``panretinal``: ``polar_deg`` (lo, hi) and ``azimuth_deg`` (lo, hi) from the posterior pole."""

    name: str
    kind: str
    center_mm: np.ndarray | None = None
    ring_radius_mm: float = 0.0
    band_mm: float = 0.0
    polar_deg: tuple[float, float] = (0.0, 0.0)
    azimuth_deg: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Exercise:
    """A parsed exercise file (see the module docstring); ``text`` is the file as read (a session attaches it)."""

    name: str
    duration_s: float
    nervousness: float
    seed: int
    targets: tuple[Target, ...]
    fovea: tuple[float, float, float] = (0.0, 0.0, 0.75)  # polar, azimuth (deg), radius (mm)
    disc: tuple[float, float, float] | None = None  # None: found in the photograph
    disc_radius_mm: float = 0.9
    vessel_min_width_um: float = 90.0
    text: str = ""
    source: str = "exercise"


class _Keys:
    """One table's checked keys (messages: ``source: [table] key = value: what is wrong``)."""

    def __init__(self, source: str, table: str, values: Any, known: tuple[str, ...]):
        self.source, self.table = source, table
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: {table}: expected a table")
        unknown = sorted(set(values) - set(known))
        if unknown:
            where = f"{source}: {table} {unknown[0]}" if table else f"{source}: {unknown[0]}"
            raise ConfigError(f"{where}: unknown key (known: {', '.join(known)})")
        self.values = values

    def where(self, key: str) -> str:
        return f"{self.source}: {self.table} {key}" if self.table else f"{self.source}: {key}"

    def number(self, key: str, default: float | None, lo: float, hi: float) -> float:
        v = self.values.get(key, default)
        if v is None:
            raise ConfigError(f"{self.where(key)}: missing")
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{self.where(key)} = {v!r}: expected a finite number in [{lo:g}, {hi:g}]")
        if not lo <= v <= hi:
            raise ConfigError(f"{self.where(key)} = {v!r}: out of range: must be in [{lo:g}, {hi:g}]")
        return float(v)

    def pair(self, key: str, lo: float, hi: float) -> tuple[float, float]:
        v = self.values.get(key)
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) and not isinstance(x, bool)
                                                             and math.isfinite(x) for x in v)):
            raise ConfigError(f"{self.where(key)} = {v!r}: expected [from, to], two finite numbers")
        if not (lo <= v[0] < v[1] <= hi):
            raise ConfigError(f"{self.where(key)} = {v!r}: must be from < to within [{lo:g}, {hi:g}]")
        return float(v[0]), float(v[1])

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        v = self.values.get(key, default)
        if not isinstance(v, str) or not 1 <= len(v) <= 100:
            raise ConfigError(f"{self.where(key)} = {v!r}: expected a name of 1-100 characters")
        if choices is not None and v not in choices:
            raise ConfigError(f"{self.where(key)} = {v!r}: must be one of {', '.join(choices)}")
        return v


def parse_exercise(text: str, source: str, radius_mm: float = 12.0,
                   center_mm: np.ndarray | None = None) -> Exercise:
    """An exercise from its TOML ``text`` (``source`` names it in the messages), on an eye of ``radius_mm``.

    Raises:
        ConfigError: bad TOML, an unknown key, a wrong type or range, a target off the retina (past the ora
            serrata, or a ``position_mm`` not on the retina sphere), or no target; named with the file and key.
    """
    center = np.zeros(3) if center_mm is None else np.asarray(center_mm, float)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    top = _Keys(source, "", doc, ("name", "duration_s", "nervousness", "seed", "fovea", "disc", "vessels",
                                  "targets"))
    name = top.string("name")
    duration = top.number("duration_s", 10.0, 0.01, 24 * 3600.0)
    nervousness = top.number("nervousness", 0.2, 0.0, 1.0)
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= 2**32 - 1:
        raise ConfigError(f"{source}: seed = {seed!r}: expected an integer in [0, 4294967295]")
    fov = _Keys(source, "[fovea]", doc.get("fovea", {}), ("polar_deg", "azimuth_deg", "radius_mm"))
    fovea = (fov.number("polar_deg", 0.0, 0.0, 60.0), fov.number("azimuth_deg", 0.0, -180.0, 180.0),
             fov.number("radius_mm", 0.75, 0.05, 5.0))
    dk = _Keys(source, "[disc]", doc.get("disc", {}), ("polar_deg", "azimuth_deg", "radius_mm"))
    disc = None
    if "polar_deg" in dk.values or "azimuth_deg" in dk.values:
        disc = (dk.number("polar_deg", None, 0.0, 60.0), dk.number("azimuth_deg", None, -180.0, 180.0), 0.0)
    disc_r = dk.number("radius_mm", 0.9, 0.1, 5.0)
    vk = _Keys(source, "[vessels]", doc.get("vessels", {}), ("min_width_um",))
    min_width = vk.number("min_width_um", 90.0, 10.0, 1000.0)
    raw = doc.get("targets")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{source}: [[targets]]: at least one target is needed")
    targets = []
    names = set()
    for i, t in enumerate(raw, 1):
        k = _Keys(source, f"[[targets]] {i}", t, ("name", "kind", "position_mm", "polar_deg", "azimuth_deg",
                                                  "ring_radius_mm", "band_mm"))
        tname = k.string("name")
        if tname in names:
            raise ConfigError(f"{k.where('name')} = {tname!r}: another target has that name")
        names.add(tname)
        k.table = f"[[targets]] {i} ({tname})"
        kind = k.string("kind", None, ("barrage", "panretinal"))
        if kind == "barrage":
            ring = k.number("ring_radius_mm", 1.0, 0.1, 10.0)
            band = k.number("band_mm", 0.5, 0.05, 5.0)
            if "position_mm" in t:
                if "polar_deg" in t or "azimuth_deg" in t:
                    raise ConfigError(f"{k.where('position_mm')}: give position_mm or polar_deg/azimuth_deg, "
                                      "not both")
                p = t["position_mm"]
                if not (isinstance(p, list) and len(p) == 3 and all(isinstance(x, int | float) and
                                                                    not isinstance(x, bool) and math.isfinite(x)
                                                                    for x in p)):
                    raise ConfigError(f"{k.where('position_mm')} = {p!r}: expected [x, y, z], mm")
                c = np.array(p, float)
                off = abs(float(np.linalg.norm(c - center)) - radius_mm)
                if off > 0.05:
                    raise ConfigError(f"{k.where('position_mm')} = {p!r}: off the retina ({off:.3g} mm from the "
                                      f"retina sphere of radius {radius_mm:g} mm about {center.tolist()})")
                q = (c - center) / radius_mm
                polar = math.degrees(math.acos(max(-1.0, min(1.0, -q[2]))))
            else:
                polar = k.number("polar_deg", None, 0.0, 180.0)
                c = sphere_point(polar, k.number("azimuth_deg", None, -180.0, 180.0), radius_mm, center)
            ring_deg = math.degrees((ring + band / 2) / radius_mm)
            if polar + ring_deg > ORA_POLAR_DEG:
                raise ConfigError(f"{k.where('position_mm' if 'position_mm' in t else 'polar_deg')}: the ring "
                                  f"reaches {polar + ring_deg:.1f} degrees from the posterior pole, off the retina "
                                  f"(it ends at the ora serrata, {ORA_POLAR_DEG:g} degrees)")
            targets.append(Target(tname, kind, c, ring, band))
        else:
            for key in ("position_mm", "ring_radius_mm", "band_mm"):
                if key in t:
                    raise ConfigError(f"{k.where(key)}: not a key of a panretinal target (polar_deg, "
                                      "azimuth_deg)")
            polar_r = k.pair("polar_deg", 0.0, 180.0)
            if polar_r[1] > ORA_POLAR_DEG:
                raise ConfigError(f"{k.where('polar_deg')} = {list(polar_r)}: off the retina (it ends at the ora "
                                  f"serrata, {ORA_POLAR_DEG:g} degrees from the posterior pole)")
            targets.append(Target(tname, kind, polar_deg=polar_r, azimuth_deg=k.pair("azimuth_deg", -180.0, 180.0)))
    return Exercise(name, duration, nervousness, int(seed), tuple(targets), fovea, disc, disc_r, min_width, text,
                    source)


def load_exercise(path: Path | str | None, radius_mm: float = 12.0,
                  center_mm: np.ndarray | None = None) -> Exercise:
    """The exercise file at ``path`` (None: :data:`BUILTIN_EXERCISE`).

    Raises:
        ConfigError: a file that cannot be read, or any error of :func:`parse_exercise`.
    """
    if path is None:
        return parse_exercise(BUILTIN_EXERCISE, "built-in exercise", radius_mm, center_mm)
    p = Path(path)
    return parse_exercise(read_text_file(p, ConfigError, "laser exercise"), str(p), radius_mm, center_mm)


@dataclass
class Zones:
    """Where a retina point lies for the exercise: fovea, disc, large vessel, a target, or other.

    Built from the retina texture (H, W, 3) uint8 of ``render.eye.retina_texture`` (its azimuthal map about the
    posterior pole): the optic disc is the photograph's brightest blob (unless the exercise places it); large
    vessels are where the green's black top-hat (vessels are dark, narrow ridges) passes Otsu's threshold, survives an
    opening by a disc of the vessel width (thinner vessels vanish) and belongs to a long or branching piece (three
    times longer than wide, or filling under 40 % of its bounding box: the round dark macula is not a vessel).

    Args:
        exercise: the exercise. texture: the retina map. radius_mm, center_mm: the retina sphere (eye frame).
    """

    exercise: Exercise
    texture: np.ndarray
    radius_mm: float = 12.0
    center_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        import cv2
        from skimage.filters import threshold_otsu

        from render.eye import map_polar_rad

        self.center_mm = np.asarray(self.center_mm, float)
        tex = np.asarray(self.texture)
        size = tex.shape[0]
        self._size = size
        ex = self.exercise
        self.fovea_mm = sphere_point(ex.fovea[0], ex.fovea[1], self.radius_mm, self.center_mm)
        if ex.disc is None:
            lum = cv2.GaussianBlur(tex.astype(np.float32).mean(axis=2), (0, 0), max(size / 90.0, 1.0))
            # Only inside the photograph's field (the posterior pole), away from its rim.
            c = (np.arange(size) + 0.5) / size * 2 - 1
            x, y = np.meshgrid(c, -c)
            polar = np.degrees(map_polar_rad(np.hypot(x, y)))
            lum[polar > 28.0] = 0.0
            row, col = np.unravel_index(int(np.argmax(lum)), lum.shape)
            self.disc_mm = self._point_of(np.array([col]), np.array([row]))[0]
        else:
            self.disc_mm = sphere_point(ex.disc[0], ex.disc[1], self.radius_mm, self.center_mm)
        green = tex[..., 1]
        k = max(3, int(round(size / 60)) | 1)
        hat = cv2.morphologyEx(green, cv2.MORPH_BLACKHAT, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        mask = hat > threshold_otsu(hat)
        # Texels a mm at the posterior pole (the map's inner half: PHOTO_RHO of the half-width for 32 degrees).
        px_per_mm = 0.45 * size / 2 / (math.radians(32.0) * self.radius_mm)
        w = max(1, int(round(ex.vessel_min_width_um * 1e-3 * px_per_mm)))
        wide = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                                                                    (w, w)))
        # Vessels are long or branching; a dark round patch (the macula, a haemorrhage) is neither.
        n, labels, stats, _ = cv2.connectedComponentsWithStats(wide, connectivity=8)
        keep = np.zeros(n, bool)
        for k in range(1, n):
            bw, bh, area = stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT], stats[k, cv2.CC_STAT_AREA]
            keep[k] = max(bw, bh) >= 3 * max(min(bw, bh), 1) or area < 0.4 * bw * bh
        self.vessels = keep[labels]

    def _point_of(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Retina points (N, 3) of texel centres (the inverse of ``render.RetinaLayer.texel_of``)."""
        from render.eye import map_polar_rad

        s = self._size
        u = (col + 0.5) / s * 2 - 1
        v = 1 - (row + 0.5) / s * 2
        polar = map_polar_rad(np.hypot(u, v))
        az = np.arctan2(v, u)
        d = np.stack([np.sin(polar) * np.cos(az), np.sin(polar) * np.sin(az), -np.cos(polar)], axis=-1)
        return self.center_mm + self.radius_mm * d

    def _texel(self, p: np.ndarray) -> tuple[int, int]:
        from render.eye import retina_uv

        q = (np.asarray(p, float) - self.center_mm) / self.radius_mm
        uv = retina_uv(np.array([math.acos(max(-1.0, min(1.0, -q[2])))]), np.array([math.atan2(q[1], q[0])]))[0]
        s = self._size
        return int(np.clip(round(uv[0] * s - 0.5), 0, s - 1)), int(np.clip(round((1 - uv[1]) * s - 0.5), 0, s - 1))

    def arc_mm(self, a: np.ndarray, b: np.ndarray) -> float:
        """The distance between two retina points along the sphere, mm."""
        qa, qb = (np.asarray(a) - self.center_mm), (np.asarray(b) - self.center_mm)
        cos = float(np.dot(qa, qb) / (np.linalg.norm(qa) * np.linalg.norm(qb)))
        return self.radius_mm * math.acos(max(-1.0, min(1.0, cos)))

    def target_of(self, p: np.ndarray) -> Target | None:
        """The first target whose zone holds ``p``."""
        q = (np.asarray(p) - self.center_mm) / self.radius_mm
        polar = math.degrees(math.acos(max(-1.0, min(1.0, -q[2]))))
        az = math.degrees(math.atan2(q[1], q[0]))
        for t in self.exercise.targets:
            if t.kind == "barrage":
                if abs(self.arc_mm(p, t.center_mm) - t.ring_radius_mm) <= t.band_mm / 2:
                    return t
            elif t.polar_deg[0] <= polar <= t.polar_deg[1] and t.azimuth_deg[0] <= az <= t.azimuth_deg[1]:
                return t
        return None

    def zone(self, p: np.ndarray, burn_radius_mm: float = 0.0) -> str:
        """The zone of a burn centred at ``p`` (3,) of radius ``burn_radius_mm``: ``fovea`` or ``disc`` when it
        reaches into them, ``vessel`` when its centre lies on a large vessel, else ``target`` or ``other``."""
        if self.arc_mm(p, self.fovea_mm) < self.exercise.fovea[2] + burn_radius_mm:
            return "fovea"
        if self.arc_mm(p, self.disc_mm) < self.exercise.disc_radius_mm + burn_radius_mm:
            return "disc"
        col, row = self._texel(p)
        if self.vessels[row, col]:
            return "vessel"
        return "target" if self.target_of(p) is not None else "other"


def score(exercise: Exercise, zones: Zones, shots: list[dict]) -> dict:
    """The ``laser_exercise_end`` data of an exercise from its ``laser_shot`` event data (in order).

    Spacing: for each visible burn, the edge-to-edge gap to its nearest visible neighbour (along the sphere) over
    their mean width; its error is how far that lies outside :data:`SPACING_WIDTHS`. A barrage's ring distance is
    the mean distance of its burns from the ring; its coverage the share of the ring's arc (in 2-degree steps) its
    burns cover; a panretinal target's coverage the burns' area inside it over its area.
    """
    grades = dict.fromkeys(("none", "barely_visible", "light", "moderate", "intense"), 0)
    forbidden = dict.fromkeys(("fovea", "disc", "vessel"), 0)
    no_burn = dict.fromkeys(("off_lens", "iris", "aiming_only", "missed_retina"), 0)
    fired = 0
    burns = []
    for s in shots:
        if s["reason"] is not None:
            no_burn[s["reason"]] += 1
        if s["reason"] == "aiming_only":
            continue
        fired += 1
        if s["position_mm"] is None:
            continue
        grades[s["grade"]] += 1
        if s["grade"] != "none":
            burns.append((np.array(s["position_mm"], float), s["diameter_um"] * 1e-3))
            if s["zone"] in forbidden:
                forbidden[s["zone"]] += 1
    gaps = []
    for i, (p, d) in enumerate(burns):
        best = None
        for j, (q, e) in enumerate(burns):
            if i != j:
                gap = (zones.arc_mm(p, q) - (d + e) / 2) / ((d + e) / 2)
                best = gap if best is None or gap < best else best
        if best is not None:
            gaps.append(best)
    lo, hi = SPACING_WIDTHS
    targets = []
    for t in exercise.targets:
        mine = [(p, d) for p, d in burns if zones.target_of(p) is t and zones.zone(p, d / 2) == "target"]
        entry = {"name": t.name, "kind": t.kind, "burns": len(mine), "ring_distance_mm_mean": None,
                 "coverage": 0.0}
        if t.kind == "barrage":
            if mine:
                entry["ring_distance_mm_mean"] = float(np.mean([abs(zones.arc_mm(p, t.center_mm) - t.ring_radius_mm)
                                                                for p, _ in mine]))
            entry["coverage"] = _ring_coverage(t, mine, zones)
        else:
            area = _zone_area(t, zones.radius_mm)
            entry["coverage"] = float(min(1.0, sum(math.pi * (d / 2) ** 2 for _, d in mine) / area))
        targets.append(entry)
    return {"exercise": exercise.name, "shots": fired, "burns": len(burns), "grades": grades,
            "forbidden": forbidden, "no_burn": no_burn,
            "spacing_widths_mean": float(np.mean(gaps)) if gaps else None,
            "spacing_error_widths": float(np.mean([max(lo - g, 0.0, g - hi) for g in gaps])) if gaps else None,
            "targets": targets}


def tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors across the unit normal ``n`` (3,): ``a = n x z`` (``n x x`` within 25.8 degrees of the
    poles, where ``n x z`` vanishes) and ``b = n x a``: the directions from which a ring's angles about ``n`` are
    measured (``ocusim.laser_script.barrage_ring``, the exercise's and the training metrics' ring coverage)."""
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(n, a)


def _ring_coverage(t: Target, burns: list, zones: Zones) -> float:
    """The share of a barrage ring's arc, in 2-degree steps about its centre, that its burns cover."""
    c = t.center_mm - zones.center_mm
    a, b = tangent_basis(c / np.linalg.norm(c))
    covered = np.zeros(180, bool)
    for p, d in burns:
        q = p - zones.center_mm
        ang = math.atan2(float(np.dot(q, b)), float(np.dot(q, a)))
        half = (d / 2) / t.ring_radius_mm
        steps = np.radians(np.arange(180) * 2.0 + 1.0) - math.pi
        covered |= np.abs((steps - ang + math.pi) % (2 * math.pi) - math.pi) <= half
    return float(covered.mean())


def _zone_area(t: Target, radius_mm: float) -> float:
    """A panretinal zone's area on the sphere, mm^2."""
    p0, p1 = (math.radians(v) for v in t.polar_deg)
    a0, a1 = (math.radians(v) for v in t.azimuth_deg)
    return radius_mm**2 * (a1 - a0) * (math.cos(p0) - math.cos(p1))

