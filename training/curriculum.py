"""The curriculum: exercises authored as TOML by experts, each a mode configuration with targets, pass criteria and
its score's categories, weights and penalties; every file checked where it enters.

An exercise file (``training/exercises/*.toml`` ships the curriculum)::

    name = "navigation"                 # 1-64 of a-z 0-9 _ -
    title = "Navigation"
    description = "Touch targets above the retina without touching it."
    mode = "vitrectomy"                 # vitrectomy | photocoagulation: ocusim/modes/<mode>.py
    requires = ["membrane"]             # stages the exercise needs: ocusim/stages/<stage>.py
    instrument = "vitrector"            # the tool trocar's instrument (a key of the rig's [instruments])
    duration_s = 30.0                   # the longest the exercise runs, s: its end
    end_when_targets_reached = true     # the exercise ends once every target is reached (default false)

    [config]                            # overlaid on the mode's configuration ([loop], [controls], [vitreous], ...)

    [[targets]]                         # points to reach: on the retina's sphere, `height_mm` above it
    polar_deg = 0.0                     # from the posterior pole, degrees [0, 90]
    azimuth_deg = 0.0                   # degrees
    height_mm = 0.6                     # above the retina, mm (0, radius)
    radius_mm = 0.4                     # reached when the tool tip comes this close, mm

    [pass]
    score = 70.0                        # the least total score that passes, 0..100
    max_task_time_s = 20.0              # optional: slower fails

    [laser]                             # laser exercises: the wanted burn grades and spacing, and the
    wanted_grades = ["light", "moderate"]   # photocoagulation mode's exercise file (its targets and zones,
    spacing_widths = [0.5, 1.0]             # ocusim.laser_exercise), relative to this file; in the vitrectomy
    exercise = "laser/slit_lamp_barrage.toml"   # mode, the endolaser's ([config] endolaser.exercise, set from it)

    [laser.file]                        # optional: that file's text held in the exercise (``ocusim exercise add``
    source = "/path/it/was/read/from.toml"  # writes it: :func:`self_contained`), read instead of any file; a run
    text = "name = ..."                 # gets a copy in the data folder named by its SHA-256 (a run needs a file)

    [[scoring.categories]]              # weights are relative: the categories share 100 points in proportion
    name = "target achievement"
    weight = 40.0
    rules = [{metric = "targets_reached_share", full = 1.0, zero = 0.0}]   # a linear ramp from zero to full points

    [[scoring.categories]]
    name = "efficiency"
    weight = 20.0
    scaled_by = "target achievement"    # optional: its points times that category's earned share (a quick run
    rules = [{metric = "task_time_s", full = 10.0, zero = 30.0}]           # that achieved little is not efficient)
    void_without = "target achievement" # optional: its rules earn nothing while that category earned nothing (no
                                        # progress on the task: doing nothing is neither efficient nor safe)

    [[scoring.penalties]]               # a named complication: points off per unit of its metric, up to max_points
    complication = "retinal break"
    metric = "retinal_breaks"
    points = 25.0
    max_points = 50.0

The exercise's end is every target reached (with ``end_when_targets_reached``) or its ``duration_s`` run (a
photocoagulation exercise's: its laser exercise file's ``duration_s``, at most its own, as long as its runs last); a
session that did not reach it (a run stopped early or cut off) is incomplete (``training.metrics.completion``): it
never passes (``training.scoring``).

Refused, with the file and key named: an unknown key, a wrong type or range, a metric that does not exist, a metric
both in a category and a penalty (a penalty must move the score by exactly its points), a ``scaled_by`` that names no
other category or one that is scaled itself (``void_without`` likewise), a ``[laser.file]`` whose text is not a
laser exercise, a target the instrument cannot reach from its trocar (outside the eye,
beyond the instrument's length) and targets without a rule that scores them. An exercise whose mode or stage is not
built is listed and refused by :func:`check_available`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mechanical.settings import setting, show, show_key
from mechanical.textfile import read_text_file
from training.errors import CurriculumError, UnavailableExercise
from training.metrics import METRICS, MetricContext, Ring

__all__ = ["CURRICULUM_DIR", "Category", "Curriculum", "Exercise", "Penalty", "Rule", "Target", "available",
           "check_available", "curriculum_with", "exercise_sha256", "find_exercise", "held_laser_file",
           "laser_asks", "load_curriculum", "load_exercise", "parse_exercise", "self_contained"]

CURRICULUM_DIR = Path(__file__).parent / "exercises"
MODES = ("vitrectomy", "photocoagulation")
_NAME = re.compile(r"[a-z0-9_-]{1,64}")
_TOP_KEYS = ("name", "title", "description", "mode", "requires", "instrument", "duration_s", "config", "targets",
             "pass", "laser", "scoring", "order", "end_when_targets_reached")


@dataclass(frozen=True)
class Target:
    """A point to reach: ``height_mm`` above the retina at ``polar_deg`` from the posterior pole and ``azimuth_deg``
    (eye frame); reached within ``radius_mm``."""

    polar_deg: float = setting(0.0, lo=0.0, hi=90.0, unit="deg")
    azimuth_deg: float = setting(0.0, lo=-360.0, hi=360.0, unit="deg")
    height_mm: float = setting(0.6, lo=0.0, lo_open=True, hi=12.0, unit="mm")
    radius_mm: float = setting(0.4, lo=0.0, lo_open=True, hi=5.0, unit="mm")

    def point_mm(self, eye_radius_mm: float) -> np.ndarray:
        """The target point, eye frame, mm (3,)."""
        th, ph = math.radians(self.polar_deg), math.radians(self.azimuth_deg)
        r = eye_radius_mm - self.height_mm
        return r * np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), -math.cos(th)])


@dataclass(frozen=True)
class Rule:
    """A metric scored on a linear ramp: all points at ``full`` (or better), none at ``zero`` (or worse); ``full`` may
    be above or below ``zero`` (more is better, or less is)."""

    metric: str
    full: float
    zero: float

    def fraction(self, value: float) -> float:
        """The share of the points ``value`` earns, 0..1."""
        if self.full == self.zero:
            return 1.0 if value == self.full else 0.0
        return float(min(1.0, max(0.0, (value - self.zero) / (self.full - self.zero))))


@dataclass(frozen=True)
class Category:
    """A category of the score: ``name``, relative ``weight``, its ``rules`` (equal shares of the category),
    ``source`` (where the category comes from), and ``scaled_by``: the name of another category whose earned share
    (its points over its worth) multiplies this one's points (efficiency counted as far as the target was achieved:
    ``training.scoring``), or None; ``void_without``: the name of another category while which earned nothing this
    one's rules earn nothing (no progress on the task), or None."""

    name: str
    weight: float
    rules: tuple[Rule, ...]
    source: str = ""
    scaled_by: str | None = None
    void_without: str | None = None


@dataclass(frozen=True)
class Penalty:
    """A named complication: ``points`` off per unit of ``metric`` (a count), at most ``max_points``."""

    complication: str
    metric: str
    points: float
    max_points: float
    source: str = ""


@dataclass(frozen=True)
class Exercise:
    """One exercise of the curriculum (see the module's docstring for the file): ``text`` is its file's text (hashed
    by :func:`exercise_sha256`), ``laser_exercise`` the path of its ``[laser] exercise`` file (a copy of
    ``[laser.file]``'s text where it holds one: :func:`held_laser_file`) and ``laser_text`` that file's text."""

    name: str
    title: str
    description: str
    mode: str
    requires: tuple[str, ...]
    instrument: str
    duration_s: float
    config: dict
    targets: tuple[Target, ...]
    pass_score: float
    max_task_time_s: float | None
    categories: tuple[Category, ...]
    penalties: tuple[Penalty, ...]
    context: MetricContext = field(default_factory=MetricContext)
    order: int = 0
    source: str = ""
    text: str = ""
    end_when_targets_reached: bool = False
    laser_exercise: str = ""
    laser_text: str = ""

    def metric_names(self) -> list[str]:
        """Every metric the score reads."""
        names = [r.metric for c in self.categories for r in c.rules] + [p.metric for p in self.penalties]
        names += ["task_time_s", "exercise_completed"]
        return list(dict.fromkeys(names))


def _fail(where: str, key: str, why: str) -> CurriculumError:
    """``where`` (the file, or a table of it: ``x.toml: [pass]``, ``... #0``, ``... rules[0]``), its ``key`` and why,
    read as the configuration's messages are: ``x.toml: [pass] score = 'seventy': expected a number``,
    ``x.toml: duration_s: missing``."""
    in_table = where.endswith("]") or re.search(r"#\d+$", where) is not None
    sep = " " if why.startswith("= ") else ": "
    return CurriculumError(f"{where}{' ' if in_table else ': '}{key}{sep}{why}")


def _want(doc: dict, key: str, kind: type | tuple, where: str, default: Any = dataclasses.MISSING) -> Any:
    if key not in doc:
        if default is dataclasses.MISSING:
            raise _fail(where, key, "missing")
        return default
    v = doc[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = isinstance(v, kinds) and not (isinstance(v, bool) and bool not in kinds)
    if float in kinds and isinstance(v, int) and not isinstance(v, bool):
        v, ok = float(v), True
    if not ok:
        names = "/".join({float: "a number", int: "an integer", str: "a string", list: "a list", dict: "a table",
                          bool: "true or false"}[k] for k in kinds)
        raise _fail(where, key, f"= {show(v)}: expected {names}")
    if isinstance(v, float) and not math.isfinite(v):
        raise _fail(where, key, f"= {show(v)}: not a finite number")
    return v


def _known(doc: dict, keys: tuple[str, ...], where: str, section: str = "") -> None:
    for k in doc:
        if k not in keys:
            raise _fail(where, f"{section}{show_key(k)}", f"unknown key (known: {', '.join(keys)})")


def _number_in(doc: dict, key: str, where: str, lo: float, hi: float, default: Any = dataclasses.MISSING,
               lo_open: bool = False) -> float:
    v = _want(doc, key, float, where, default)
    if v is None:
        return v
    if v < lo or v > hi or (lo_open and v == lo):
        raise _fail(where, key, f"= {v:g}: must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]")
    return v


def parse_exercise(text: str, source: str = "exercise", rig=None) -> Exercise:
    """An exercise from the TOML ``text`` (``source`` names it in messages), every key checked.

    Args:
        rig: the ``mechanical.rig.Rig`` the targets must be reachable in (default: the built-in rig).

    Raises:
        CurriculumError: not TOML, an unknown or missing key, a wrong type or range, an unknown metric, a metric in
            a category and a penalty, an unreachable target; one line naming ``source`` and the key.
    """
    from mechanical.settings import load

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CurriculumError(f"{source}: not TOML ({e})") from e
    _known(doc, _TOP_KEYS, source)
    name = _want(doc, "name", str, source)
    if not _NAME.fullmatch(name):
        raise _fail(source, "name", f"= {show(name)}: 1-64 characters of a-z, 0-9, _ and -")
    title = _want(doc, "title", str, source, name)
    description = _want(doc, "description", str, source, "")
    mode = _want(doc, "mode", str, source)
    if mode not in MODES:
        raise _fail(source, "mode", f"= {show(mode)}: must be one of {', '.join(MODES)}")
    requires = _want(doc, "requires", list, source, [])
    for i, r in enumerate(requires):
        if not isinstance(r, str) or not _NAME.fullmatch(r):
            raise _fail(source, f"requires[{i}]", f"= {show(r)}: a stage's name (a-z, 0-9, _)")
    duration = _number_in(doc, "duration_s", source, 0.0, 3600.0, lo_open=True)
    config = _want(doc, "config", dict, source, {})
    order = _want(doc, "order", int, source, 0)
    end_on_targets = _want(doc, "end_when_targets_reached", bool, source, False)

    if rig is None:
        from mechanical.rig import default_rig

        rig = default_rig()
    instrument = _want(doc, "instrument", str, source, "vitrector" if mode == "vitrectomy" else "laser")
    if mode == "vitrectomy" and instrument not in rig.instruments:
        raise _fail(source, "instrument", f"= {show(instrument)}: not an instrument of the rig (known: "
                                          f"{', '.join(rig.instruments)})")
    targets = []
    raw_targets = _want(doc, "targets", list, source, [])
    if raw_targets and mode != "vitrectomy":
        raise _fail(source, "targets", "point targets are for the vitrectomy mode (a laser exercise's zones are the "
                                       "photocoagulation mode's)")
    for i, t in enumerate(raw_targets):
        where = f"{source}: [[targets]] #{i}"
        if not isinstance(t, dict):
            raise CurriculumError(f"{where}: expected a table, got {show(t)}")
        target = load(Target, t, source, f"[[targets]] #{i}", error=CurriculumError)
        _check_reachable(target, rig, instrument, where)
        targets.append(target)

    passing = _want(doc, "pass", dict, source, {})
    _known(passing, ("score", "max_task_time_s"), source, "[pass] ")
    pass_score = _number_in(passing, "score", f"{source}: [pass]", 0.0, 100.0, 70.0)
    max_time = _number_in(passing, "max_task_time_s", f"{source}: [pass]", 0.0, 86400.0, None, lo_open=True)

    laser = _want(doc, "laser", dict, source, {})
    _known(laser, ("wanted_grades", "spacing_widths", "exercise", "file"), source, "[laser] ")
    lx = _laser_exercise(_want(laser, "exercise", str, f"{source}: [laser]", ""),
                         _want(laser, "file", dict, f"{source}: [laser]", None), source, rig)
    laser_exercise, laser_targets = (str(lx.path), lx.targets) if lx is not None else ("", ())
    if mode == "photocoagulation" and not laser_exercise:
        raise _fail(source, "[laser] exercise", "missing: the photocoagulation mode's exercise file (its targets)")
    run_s = duration
    if mode == "photocoagulation":
        # a run lasts the laser exercise file's duration_s, at most the exercise's own (ExercisePlan.laser_run_s):
        # completion asks for that length, so that an expert's short laser file (a 5 s drill in a 60 s exercise)
        # is complete when run to its end; refusing the mismatch would refuse a drill a centre means to set, and
        # asking for 60 s would make every run of it incomplete
        run_s = min(duration, lx.duration_s)
    if mode == "vitrectomy":
        if laser_exercise and isinstance(config.get("endolaser", {}), dict):
            # the endolaser's zones and breaks: the file as resolved here, whatever folder the run starts in
            config = {**config, "endolaser": {**config.get("endolaser", {}), "exercise": laser_exercise}}
        _check_config(config, source)
    grades = tuple(_want(laser, "wanted_grades", list, f"{source}: [laser]", ["light", "moderate"]))
    from ocusim.events import LASER_GRADES

    for i, g in enumerate(grades):
        if g not in LASER_GRADES:
            raise _fail(source, f"[laser] wanted_grades[{i}]", f"= {show(g)}: one of {', '.join(LASER_GRADES)}")
    spacing = _want(laser, "spacing_widths", list, f"{source}: [laser]", [0.5, 1.0])
    if (len(spacing) != 2 or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                                     for x in spacing) or not 0 <= spacing[0] <= spacing[1] <= 20):
        raise _fail(source, "[laser] spacing_widths", f"= {show(spacing)}: [low, high] with 0 <= low <= high <= 20")
    context = MetricContext(tip_radius_mm=rig.instruments[instrument].radius_mm if instrument in rig.instruments
                            else 0.32, wanted_grades=grades, spacing_widths=(float(spacing[0]), float(spacing[1])),
                            eye_center_mm=tuple(float(x) for x in rig.eye_center_mm), duration_s=run_s,
                            end_when_targets_reached=end_on_targets, eye_radius_mm=float(rig.eye_radius_mm),
                            rings=tuple(Ring(tuple(float(x) for x in t.center_mm), float(t.ring_radius_mm),
                                             float(t.band_mm)) for t in laser_targets if t.kind == "barrage"))

    categories, penalties = _scoring(_want(doc, "scoring", dict, source), source)
    if targets and not any(r.metric == "targets_reached_share" for c in categories for r in c.rules):
        raise _fail(source, "[[scoring.categories]]", "the exercise has targets but no rule scores "
                                                      "targets_reached_share")
    return Exercise(name, title, description, mode, tuple(requires), instrument, duration, config, tuple(targets),
                    pass_score, max_time, categories, penalties, context, order, source, text, end_on_targets,
                    laser_exercise, lx.text if lx is not None else "")


@dataclass(frozen=True)
class _Laser:
    """A ``[laser] exercise`` as read: its file's ``path``, ``text``, targets and ``duration_s``."""

    path: Path
    text: str
    targets: tuple
    duration_s: float


def _laser_exercise(name: str, held: dict | None, source: str, rig) -> _Laser | None:
    """The photocoagulation mode's exercise file named by ``[laser] exercise``, checked by that mode's reader: the
    text ``[laser.file]`` holds (``held``), else the file (relative to the exercise file's folder, or to the shipped
    curriculum's for an exercise text that is no file); None where the exercise names none."""
    if not name and held is None:
        return None
    from ocusim.errors import ConfigError
    from ocusim.laser_exercise import parse_exercise as parse_laser

    if held is not None:
        where = f"{source}: [laser.file]"
        _known(held, ("source", "text"), source, "[laser.file] ")
        _want(held, "source", str, where, "")
        text, label = _want(held, "text", str, where), where
    else:
        base = Path(source).parent if Path(source).is_file() else CURRICULUM_DIR
        path = (base / name).resolve()
        if not path.is_file():
            raise _fail(source, "[laser] exercise", f"= {show(name)}: no such file ({path})")
        text, label = read_text_file(path, CurriculumError, "laser exercise file"), str(path)
    try:
        lx = parse_laser(text, label, rig.eye_radius_mm, np.asarray(rig.eye_center_mm, float))
    except ConfigError as e:
        raise CurriculumError(f"{source}: [laser] exercise: {e}") from e
    return _Laser(held_laser_file(text) if held is not None else path, text, lx.targets, float(lx.duration_s))


def held_laser_file(text: str) -> Path:
    """A laser exercise's ``text`` as a file, for a run that reads one (``ocusim run --mode photocoagulation``, the
    endolaser's ``[config]``): ``$XDG_DATA_HOME/ocusim/laser-exercises/<SHA-256 of the text>.toml``, written once
    (whole, then renamed), rewritten where its bytes differ; the same text is the same file on every machine.

    Raises:
        CurriculumError: the file cannot be written (named).
    """
    import hashlib
    import os

    from training.records.db import data_dir

    data = text.encode()
    path = data_dir() / "laser-exercises" / f"{hashlib.sha256(data).hexdigest()}.toml"
    try:
        if path.is_file() and path.read_bytes() == data:
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as e:
        raise CurriculumError(f"{path}: cannot write the laser exercise file ({e.strerror or e})") from e
    return path


def laser_asks(exercise: Exercise) -> tuple[list[str], str]:
    """What the exercise's laser exercise file (``[laser] exercise``, :mod:`ocusim.laser_exercise`) asks for: a line
    per target (a barrage's ring round its break, a panretinal sector) and one for the zones its burns must spare, as
    ``ocusim exercise check|show`` print them; ``([], "")`` for an exercise without a laser file (its targets are its
    ``[[targets]]``)."""
    if not exercise.laser_text:
        return [], ""
    from ocusim.errors import ConfigError
    from ocusim.laser_exercise import parse_exercise as parse_laser

    c = exercise.context
    center = np.asarray(c.eye_center_mm, float)
    try:
        lx = parse_laser(exercise.laser_text, exercise.laser_exercise, c.eye_radius_mm, center)
    except ConfigError as e:  # parse_exercise read the same text on the same eye: a failure here is a bug
        raise CurriculumError(f"{exercise.source}: [laser] exercise: {e}") from e
    lines = []
    for t in lx.targets:
        if t.kind == "barrage":
            q = (np.asarray(t.center_mm, float) - center) / c.eye_radius_mm
            polar = math.degrees(math.acos(max(-1.0, min(1.0, -float(q[2])))))
            azimuth = math.degrees(math.atan2(float(q[1]), float(q[0])))
            lines.append(f"barrage {t.name}: a ring of burns of radius {t.ring_radius_mm:g} mm round the break at "
                         f"{round(polar, 1):g} deg from the pole, azimuth {round(azimuth, 1):g} deg, in a band "
                         f"{t.band_mm:g} mm wide")
        else:
            lines.append(f"panretinal {t.name}: burns spread over {t.polar_deg[0]:g}-{t.polar_deg[1]:g} deg from "
                         f"the pole, azimuth {t.azimuth_deg[0]:g} to {t.azimuth_deg[1]:g} deg")
    spare = (f"sparing the fovea ({lx.fovea[2]:g} mm), the optic disc ({lx.disc_radius_mm:g} mm) and vessels wider "
             f"than {lx.vessel_min_width_um:g} µm")
    return lines, spare


def _toml_string(s: str, multiline: bool = False) -> str:
    """``s`` as a TOML string: with ``multiline``, multi-line and literal (as read) where it can be; else basic, its
    control characters escaped, as TOML requires."""
    plain = all(ch in "\t\n" or 0x20 <= ord(ch) != 0x7F for ch in s)
    if multiline and plain and "'''" not in s and not s.endswith("'"):
        return "'''\n" + s + "'''"
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def self_contained(exercise: Exercise) -> str:
    """The exercise's text with its ``[laser] exercise`` file's text held in it (``[laser.file]``, appended), as the
    records keep it (``ocusim exercise add``): read the same on every machine that shares the records, needing no
    file beside it, and hashed with it (:func:`exercise_sha256`), so that an edit of the laser file is a new
    exercise, not a silent change. An exercise without a laser file, or holding its text already: its text.

    Raises:
        CurriculumError: the text cannot take the table (a ``[laser]`` written as an inline table).
    """
    doc = tomllib.loads(exercise.text)
    if not exercise.laser_text or "file" in doc.get("laser", {}):
        return exercise.text
    out = (exercise.text.rstrip("\n") + "\n\n[laser.file]  # [laser] exercise, as `ocusim exercise add` read it\n"
           f"source = {_toml_string(exercise.laser_exercise)}\n"
           f"text = {_toml_string(exercise.laser_text, multiline=True)}\n")
    try:
        held = tomllib.loads(out)["laser"]["file"]
    except (tomllib.TOMLDecodeError, KeyError, TypeError) as e:
        raise CurriculumError(f"{exercise.source}: [laser]: cannot hold the laser exercise file's text ({e}): write "
                              "[laser] as a table, not an inline one") from e
    if held.get("text") != exercise.laser_text:  # the escaping above is TOML's: a difference would be a bug here
        raise CurriculumError(f"{exercise.source}: [laser.file]: the laser exercise file's text did not read back")
    return out


def _check_config(config: dict, source: str) -> None:
    """The ``[config]`` table, read by ocusim's configuration (every key checked there)."""
    from ocusim.config import Config, apply
    from ocusim.errors import ConfigError

    try:
        apply(Config(), config, f"{source}: [config]")
    except ConfigError as e:
        raise CurriculumError(str(e)) from e


def _check_reachable(target: Target, rig, instrument: str, where: str) -> None:
    """A target the instrument's tip can reach: inside the eye, and no further from the tool trocar than the
    instrument's length (the straight shaft pivots in the trocar)."""
    R = rig.eye_radius_mm
    if target.height_mm >= R:
        raise CurriculumError(f"{where} height_mm = {target.height_mm:g}: unreachable: the point would be past the "
                              f"eye's centre (radius {R:g} mm)")
    spec = rig.instruments[instrument]
    p = target.point_mm(R)
    reach = float(np.linalg.norm(p - np.asarray(rig.trocars["tool"], float)))
    if reach > spec.length_mm:
        raise CurriculumError(f"{where}: unreachable: {reach:.1f} mm from the tool trocar, beyond the "
                              f"{instrument}'s {spec.length_mm:g} mm")
    if reach < 1.0:
        raise CurriculumError(f"{where}: unreachable: {reach:.2f} mm from the tool trocar, inside its cannula")


def _scoring(doc: dict, source: str) -> tuple[tuple[Category, ...], tuple[Penalty, ...]]:
    _known(doc, ("categories", "penalties"), source, "[scoring] ")
    cats = []
    raw = _want(doc, "categories", list, f"{source}: [scoring]")
    if not raw:
        raise _fail(source, "[[scoring.categories]]", "at least one category")
    in_cats: set[str] = set()
    for i, c in enumerate(raw):
        where = f"{source}: [[scoring.categories]] #{i}"
        if not isinstance(c, dict):
            raise CurriculumError(f"{where}: expected a table")
        _known(c, ("name", "weight", "rules", "source", "scaled_by", "void_without"), where)
        rules = []
        raw_rules = _want(c, "rules", list, where)
        if not raw_rules:
            raise _fail(where, "rules", "at least one rule")
        for j, r in enumerate(raw_rules):
            rw = f"{where} rules[{j}]"
            if not isinstance(r, dict):
                raise CurriculumError(f"{rw}: expected a table {{metric, full, zero}}")
            _known(r, ("metric", "full", "zero"), rw)
            metric = _metric_name(r, rw)
            full, zero = _want(r, "full", float, rw), _want(r, "zero", float, rw)
            if full == zero:
                raise _fail(rw, "zero", f"= {zero:g}: must differ from full")
            rules.append(Rule(metric, full, zero))
            in_cats.add(metric)
        cats.append(Category(_want(c, "name", str, where), _number_in(c, "weight", where, 0.0, 1000.0, lo_open=True),
                             tuple(rules), _want(c, "source", str, where, ""), _want(c, "scaled_by", str, where, None),
                             _want(c, "void_without", str, where, None)))
    names = [c.name for c in cats]
    for i, c in enumerate(cats):
        where = f"{source}: [[scoring.categories]] #{i}"
        for key, by in (("scaled_by", c.scaled_by), ("void_without", c.void_without)):
            if by is None:
                continue
            if by == c.name or by not in names:
                raise _fail(where, key, f"= {show(by)}: not another category of the exercise (known: "
                                        f"{', '.join(n for n in names if n != c.name)})")
            # the score reads the other category's points first: one that depends on none
            other = cats[names.index(by)]
            if other.scaled_by is not None or other.void_without is not None:
                how = (f"scaled itself (by {show(other.scaled_by)})" if other.scaled_by is not None
                       else f"void itself without {show(other.void_without)}")
                raise _fail(where, key, f"= {show(by)}: that category is {how}: name one that depends on no other")
    pens = []
    for i, p in enumerate(_want(doc, "penalties", list, f"{source}: [scoring]", [])):
        where = f"{source}: [[scoring.penalties]] #{i}"
        if not isinstance(p, dict):
            raise CurriculumError(f"{where}: expected a table")
        _known(p, ("complication", "metric", "points", "max_points", "source"), where)
        metric = _metric_name(p, where)
        if metric in in_cats:
            raise _fail(where, "metric", f"= {show(metric)}: already scored in a category (a penalty must move the "
                                         f"score by exactly its points)")
        points = _number_in(p, "points", where, 0.0, 100.0, lo_open=True)
        pens.append(Penalty(_want(p, "complication", str, where), metric, points,
                            _number_in(p, "max_points", where, points, 100.0, 100.0), _want(p, "source", str, where,
                                                                                             "")))
    return tuple(cats), tuple(pens)


def _metric_name(doc: dict, where: str) -> str:
    m = _want(doc, "metric", str, where)
    if m not in METRICS:
        raise _fail(where, "metric", f"= {show(m)}: unknown metric (known: {', '.join(METRICS)})")
    return m


def load_exercise(path: Path | str, rig=None) -> Exercise:
    """An exercise file, checked (:func:`parse_exercise`).

    Raises:
        CurriculumError: the file is missing or unreadable, or any check fails (named with the file).
    """
    path = Path(path)
    return parse_exercise(read_text_file(path, CurriculumError, "exercise file"), str(path), rig)


def load_curriculum(folder: Path | str = CURRICULUM_DIR, rig=None) -> dict[str, Exercise]:
    """Every ``*.toml`` of ``folder`` (default: the shipped curriculum), name -> exercise, in curriculum order.

    Raises:
        CurriculumError: a file fails its checks, or two files name the same exercise.
    """
    out: dict[str, Exercise] = {}
    for path in sorted(Path(folder).glob("*.toml")):
        ex = load_exercise(path, rig)
        if ex.name in out:
            raise CurriculumError(f"{path}: name = {ex.name!r}: also the name of {out[ex.name].source}")
        out[ex.name] = ex
    return dict(sorted(out.items(), key=lambda kv: (kv[1].order, kv[0])))


def find_exercise(name: str, curriculum: dict[str, Exercise] | None = None) -> Exercise:
    """The exercise ``name`` of the curriculum.

    Raises:
        CurriculumError: no exercise of that name (the known ones listed).
    """
    curriculum = load_curriculum() if curriculum is None else curriculum
    if name not in curriculum:
        raise CurriculumError(f"exercise {show(name)}: not in the curriculum (known: {', '.join(curriculum)})")
    return curriculum[name]


def _missing(exercise: Exercise) -> list[str]:
    out = []
    if importlib.util.find_spec(f"ocusim.modes.{exercise.mode}") is None:
        out.append(f"the {exercise.mode} mode (ocusim/modes/{exercise.mode}.py)")
    for stage in exercise.requires:
        if importlib.util.find_spec(f"ocusim.stages.{stage}") is None:
            out.append(f"the {stage} stage (ocusim/stages/{stage}.py)")
    return out


def available(exercise: Exercise) -> bool:
    """Whether the exercise's mode and every stage it requires are built."""
    return not _missing(exercise)


def check_available(exercise: Exercise) -> None:
    """Refuse an exercise whose mode or stages are not built yet.

    Raises:
        UnavailableExercise: naming what is missing.
    """
    missing = _missing(exercise)
    if missing:
        raise UnavailableExercise(f"exercise {exercise.name!r}: not available yet: needs {' and '.join(missing)}, "
                                  "not built in this version")


def exercise_sha256(exercise: Exercise) -> str:
    """The SHA-256 of the exercise's file text (which weights scored a session)."""
    import hashlib

    return hashlib.sha256(exercise.text.encode()).hexdigest()


class Curriculum(dict):
    """The curriculum: name -> :class:`Exercise`, in curriculum order; ``broken``: the exercises of the records that
    could not be loaded, name -> why (one line each, for a note): left out, the others still usable."""

    def __init__(self, exercises: dict[str, Exercise], broken: dict[str, str] | None = None):
        super().__init__(sorted(exercises.items(), key=lambda kv: (kv[1].order, kv[0])))
        self.broken = dict(broken or {})

    def notes(self) -> list[str]:
        """A line for each exercise left out (:attr:`broken`)."""
        return [f"{why}: exercise {name} left out of the curriculum (add it again: ocusim exercise add)"
                for name, why in self.broken.items()]


def curriculum_with(authored: dict[str, str], folder: Path | str = CURRICULUM_DIR) -> Curriculum:
    """The shipped curriculum with the exercises experts authored into the records (name -> TOML text; an authored
    exercise replaces a shipped one of the same name).

    An authored exercise that cannot be loaded (one added before the records held its laser file, whose file is not
    where it resolves now) is left out and named in :attr:`Curriculum.broken`, never taking the others down; a shipped
    exercise of its name is left out too: its expert replaced it, and scoring by the shipped weights would be a
    silent change.
    """
    out = load_curriculum(folder)
    broken: dict[str, str] = {}
    for name, text in authored.items():
        try:
            out[name] = parse_exercise(text, f"records: exercise {name}")
        except CurriculumError as e:
            out.pop(name, None)
            broken[name] = str(e)
    return Curriculum(out, broken)
