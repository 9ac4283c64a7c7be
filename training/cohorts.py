"""Scripted cohorts of "expert" and "novice" runs through the real loop, and how well the score separates them.

A run of a cohort is a maneuver of the virtual rig written for the exercise (:data:`SCRIPTS`) with a skill drawn from
the cohort's distributions (:data:`EXPERT`, :data:`NOVICE`), run by :func:`training.exercise_run.run_exercise`
through the vitrectomy mode (twin, cameras, tracking, instruments, membrane, vitreous) and scored from its session.

The skills' distributions (drawn per run, seeded):

============================  ===========================  ===========================
                              expert                       novice
============================  ===========================  ===========================
tip tremor, RMS per axis      U(0.008, 0.02) mm            U(0.04, 0.08) mm
move time (per segment)       base × U(0.9, 1.1)           base × U(1.4, 2.0)
detour (sideways, mid-move)   N(0, 0.2) mm                 N(0, 1.5) mm
hesitation before a move      p = 0.05, U(0.1, 0.3) s      p = 0.6, U(0.3, 0.8) s
depth error at a target       N(0, 0.04) mm                N(-0.3, 0.12) mm (closer to the retina)
laser: aim error on retina    N(0, 0.03) mm per axis       N(0, 0.25) mm per axis
laser: power over the plan    U(0.95, 1.05)                U(1.3, 1.9) (burns too white)
laser: spot in a forbidden    not fired (checked first)    fired (not checked)
zone
============================  ===========================  ===========================

The laser cohorts plan their burns as a competent barrage does (a ring of single burns three quarters of a burn
width apart, edge to edge; a panretinal zone in rows 1.75 burn widths apart, centre to centre), then aim, dwell
(0.45 s a shot, times the move-time factor, plus hesitations) and set the power with the skill drawn. An aim that no
view of the lens takes (``ocusim.laser_script.aim`` finds none for a point at a mirror's edge once the aim error moved
it) is tried again with a fresh error, up to :data:`AIM_TRIES` times, rather than leaving the burn out: an expert
leaves no opening in a barrage.

Tremor: surgeons' physiological hand tremor at the tip is of the order of tens of micrometres RMS in the 6-12 Hz band
(e.g. Riviere, Rader & Thakor, IEEE TBME 1998; Singh et al., 2002), and larger in trainees; the values above sit in
that range. Slower, longer paths, hesitations and depth misjudgement are the differences that validation studies of
vitreoretinal simulators score (task time, odometer, retinal contacts: e.g. Rossi et al., Retina 2004; Vergmann
et al., Acta Ophthalmol 2017); their sizes here are this project's assumptions, stated so that they can be changed.

:func:`separation` reports, per exercise, the effect size (Cohen's d with the pooled SD) and the overlap of the two
cohorts' scores (the share of novice scores at or above the lowest expert score, and the share of expert scores at or
below the highest novice score).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mechanical.maneuvers import Keyframe, Maneuver, Tremor, retina_point

__all__ = ["EXPERT", "LASER_EXERCISES", "NOVICE", "SCRIPTS", "CohortResult", "Separation", "Skill", "SkillRange",
           "draw_skill", "laser_script", "run_cohort", "separation"]


@dataclass(frozen=True)
class SkillRange:
    """A cohort's distributions (see the module's table)."""

    name: str
    tremor_mm: tuple[float, float]
    time_factor: tuple[float, float]
    detour_sd_mm: float
    hesitation_p: float
    hesitation_s: tuple[float, float]
    depth_mean_mm: float
    depth_sd_mm: float
    aim_sd_mm: float
    power_factor: tuple[float, float]
    checks_zones: bool


EXPERT = SkillRange("expert", (0.008, 0.02), (0.9, 1.1), 0.2, 0.05, (0.1, 0.3), 0.0, 0.04, 0.03, (0.95, 1.05), True)
NOVICE = SkillRange("novice", (0.04, 0.08), (1.4, 2.0), 1.5, 0.6, (0.3, 0.8), -0.3, 0.12, 0.25, (1.3, 1.9), False)


@dataclass(frozen=True)
class Skill:
    """One run's skill, drawn from a :class:`SkillRange` with its own generator ``rng`` for the per-move draws."""

    cohort: str
    tremor_mm: float
    time_factor: float
    range: SkillRange
    rng: np.random.Generator
    power_factor: float = 1.0

    def move_s(self, base_s: float) -> float:
        return base_s * self.time_factor

    def detour_mm(self) -> float:
        return float(self.rng.normal(0.0, self.range.detour_sd_mm))

    def hesitation_s(self) -> float:
        if self.rng.random() < self.range.hesitation_p:
            return float(self.rng.uniform(*self.range.hesitation_s))
        return 0.0

    def depth_error_mm(self) -> float:
        return float(self.rng.normal(self.range.depth_mean_mm, self.range.depth_sd_mm))


def draw_skill(cohort: SkillRange, seed: int) -> Skill:
    """A run's skill from ``cohort``'s distributions, seeded."""
    rng = np.random.default_rng(seed)
    return Skill(cohort.name, float(rng.uniform(*cohort.tremor_mm)), float(rng.uniform(*cohort.time_factor)), cohort,
                 rng, float(rng.uniform(*cohort.power_factor)))


class _Path:
    """Keyframes built move by move: the tool tip and jaw, the light pipe held still."""

    def __init__(self, light: np.ndarray, tool: np.ndarray, jaw: float):
        self.light, self.t = light, 0.0
        self.kfs = [Keyframe(0.0, np.zeros(3), light, np.asarray(tool, float), jaw)]

    @property
    def tool(self) -> np.ndarray:
        return self.kfs[-1].tool_tip_mm

    def hold(self, s: float, jaw: float | None = None) -> None:
        if s <= 0:
            return
        last = self.kfs[-1]
        self.t += s
        self.kfs.append(Keyframe(self.t, np.zeros(3), self.light, last.tool_tip_mm, last.jaw if jaw is None else jaw))

    def move(self, to: np.ndarray, s: float, skill: Skill, radius_mm: float, jaw: float | None = None) -> None:
        """A move to ``to`` in ``s`` seconds, through a detour point halfway (sideways, kept inside the eye)."""
        start = self.tool
        self.hold(skill.hesitation_s())
        detour = skill.detour_mm()
        if abs(detour) > 0.05:
            mid = 0.5 * (start + to)
            d = to - start
            side = np.cross(d, mid)
            n = np.linalg.norm(side)
            if n > 1e-9:
                mid = mid + detour * side / n
                r = np.linalg.norm(mid)
                if r > radius_mm - 1.0:  # a detour stays a millimetre off the retina
                    mid = mid * (radius_mm - 1.0) / r
                self.t += s / 2
                self.kfs.append(Keyframe(self.t, np.zeros(3), self.light, mid, self.kfs[-1].jaw))
                s = s / 2
        self.t += s
        self.kfs.append(Keyframe(self.t, np.zeros(3), self.light, np.asarray(to, float),
                                 self.kfs[-1].jaw if jaw is None else jaw))

    def maneuver(self, name: str, tool: str, skill: Skill, seed: int) -> Maneuver:
        return Maneuver(name, tool, self.kfs, Tremor(tip_rms_mm=skill.tremor_mm), seed)


def _target_point(target, R: float, skill: Skill) -> np.ndarray:
    # never closer than four tremor RMS to the retina's sphere: the tremor must not carry the tip out of the eye
    height = max(0.02, 4.0 * skill.tremor_mm, target.height_mm + skill.depth_error_mm())
    return retina_point(R, target.polar_deg, target.azimuth_deg, height)


def navigation_script(exercise, R: float, skill: Skill, seed: int) -> Maneuver:
    """The tool visits the targets in order (a move of 0.5 s each, a dwell of 0.15 s), from 5 mm above the retina."""
    p = _Path(retina_point(R, 28.0, 160.0, 6.0), retina_point(R, 25.0, 20.0, 5.0), 0.0)
    for target in exercise.targets:
        p.move(_target_point(target, R, skill), skill.move_s(0.5), skill, R)
        p.hold(0.15)
    p.move(retina_point(R, 10.0, 0.0, 4.0), skill.move_s(0.5), skill, R)
    return p.maneuver(exercise.name, exercise.instrument, skill, seed)


def forceps_script(exercise, R: float, skill: Skill, seed: int) -> Maneuver:
    """The forceps come to each target with the jaws open, close on the membrane, lift 0.6 mm and let go."""
    p = _Path(retina_point(R, 22.0, 150.0, 5.0), retina_point(R, 22.0, 30.0, 5.0), 1.0)
    for target in exercise.targets:
        at = _target_point(target, R, skill)
        p.move(at, skill.move_s(0.7), skill, R)
        p.hold(0.2, jaw=0.0)
        lift = at * (R - target.height_mm - 0.6) / (R - target.height_mm)
        p.move(lift, skill.move_s(0.4), skill, R)
        p.hold(0.2, jaw=1.0)
    return p.maneuver(exercise.name, exercise.instrument, skill, seed)


def peel_script(exercise, R: float, skill: Skill, seed: int) -> Maneuver:
    """The forceps grasp the membrane at the first target and pull it 2.5 mm tangentially, lifting 0.5 mm."""
    p = _Path(retina_point(R, 22.0, 150.0, 5.0), retina_point(R, 22.0, 30.0, 5.0), 1.0)
    target = exercise.targets[0]
    grasp = _target_point(target, R, skill)
    p.move(retina_point(R, target.polar_deg + 1.0, target.azimuth_deg, 1.0), skill.move_s(1.2), skill, R)
    p.move(grasp, skill.move_s(0.5), skill, R)
    p.hold(0.3, jaw=0.0)
    end = grasp + 2.5 * np.array([-1.0, 0.0, 0.0]) + np.array([0.0, 0.0, 0.5])
    # the pull itself: no detour (a sideways jerk with the membrane held is a tear, scored through the tears)
    p.hold(skill.hesitation_s())
    p.t += skill.move_s(1.6)
    p.kfs.append(Keyframe(p.t, np.zeros(3), p.light, end, 0.0))
    p.hold(0.3)
    return p.maneuver(exercise.name, exercise.instrument, skill, seed)


def vitrectomy_script(exercise, R: float, skill: Skill, seed: int) -> Maneuver:
    """The vitrector sweeps through the targets (points in the gel) in order: 0.4 s a move."""
    p = _Path(retina_point(R, 28.0, 160.0, 6.0), retina_point(R, 25.0, 20.0, 6.0), 0.0)
    for target in exercise.targets:
        p.move(_target_point(target, R, skill), skill.move_s(0.4), skill, R)
    return p.maneuver(exercise.name, exercise.instrument, skill, seed)


def laser_script(skill: Skill):
    """The slit-lamp script of a laser run with ``skill``: ``script(laser_exercise, lens_geometry, zones) ->
    SlitLampScript`` (see the module's docstring)."""

    def script(lx, geometry, zones):
        from mechanical.slitlamp import SlitLampSettings
        from ocusim.laser_exercise import sphere_point
        from ocusim.laser_script import aim, barrage_ring, burn_width_mm
        from ocusim.stages.slitlamp import Keyframe, SlitLampScript

        base = SlitLampSettings(laser_spot_um=200.0, laser_power_mw=300.0, laser_duration_ms=150.0)
        width = burn_width_mm(base)
        r, c = zones.radius_mm, zones.center_mm
        planned = []
        for target in lx.targets:
            if target.kind == "barrage":
                planned.extend(barrage_ring(target.center_mm, target.ring_radius_mm, width, c, r))
            else:
                (p0, p1), (a0, a1) = target.polar_deg, target.azimuth_deg
                step = math.degrees(1.75 * width / r)
                for polar in np.arange(p0 + step / 2, p1, step):
                    az_step = step / max(math.sin(math.radians(polar)), 0.1)
                    for az in np.arange(a0 + az_step / 2, a1, az_step):
                        planned.append(sphere_point(float(polar), float(az), r, c))
        power = min(2000.0, base.laser_power_mw * skill.power_factor)
        settings = base.replace(laser_power_mw=power)
        frames = [Keyframe(0.0, base.replace(fire=False))]
        t = 0.3
        dwell = 0.45 * skill.time_factor
        for p in planned:
            if skill.range.checks_zones and zones.zone(p, width / 2) != "target":
                continue
            # aimed with the skill's error; where no view of the lens takes that aim (a point at a mirror's edge),
            # aimed again, as a surgeon would, rather than leaving the planned burn out (an opening in a barrage)
            for _ in range(AIM_TRIES):
                off = skill.rng.normal(0.0, skill.range.aim_sd_mm, 3)
                q = c + r * (p + off - c) / np.linalg.norm(p + off - c)  # back onto the retina's sphere
                s = aim(geometry, settings, q)
                if s is not None:
                    break
            else:
                continue
            t += skill.hesitation_s()
            exposure = s.laser_duration_ms * 1e-3 + 0.05
            frames += [Keyframe(t, s), Keyframe(t + dwell / 2, s.replace(fire=True)),
                       Keyframe(t + dwell / 2 + exposure, s.replace(fire=False))]
            t += dwell + exposure
        return SlitLampScript(frames, f"{skill.cohort} laser script")

    return script


AIM_TRIES = 5  # a laser run's aims at one planned burn before it is left out (each with a fresh aim error)

LASER_EXERCISES = ("slit_lamp_barrage", "panretinal_laser")
"""Exercises whose cohorts run the photocoagulation mode with :func:`laser_script`."""

SCRIPTS: dict[str, Callable] = {"navigation": navigation_script, "forceps": forceps_script,
                                "erm_peel": peel_script, "core_vitrectomy": vitrectomy_script,
                                "peripheral_shaving": vitrectomy_script}
"""Exercise name -> the script of its cohort runs: ``script(exercise, eye radius mm, skill, seed) -> Maneuver``."""


@dataclass
class CohortResult:
    """A cohort's runs of one exercise: ``scores`` (0..100), the ``metrics`` of each run, the session files, wall
    time (s) and simulated time (s) of each."""

    exercise: str
    cohort: str
    scores: list[float]
    metrics: list[dict]
    paths: list[Path]
    wall_s: list[float]
    simulated_s: list[float]


def run_cohort(exercise_name: str, cohort: SkillRange, runs: int, out_dir: Path, seed: int = 0,
               camera_hz: float = 100.0, physics_hz: int = 500, curriculum: dict | None = None) -> CohortResult:
    """``runs`` scripted runs of ``cohort`` through the real loop, their session files in ``out_dir`` (cameras at
    ``camera_hz``, physics at ``physics_hz``: slower than a live run's 250 Hz and 1 kHz, to keep the cohorts quick;
    the same stages)."""
    from mechanical.rig import default_rig
    from training.exercise_run import run_exercise, start_exercise

    plan = start_exercise(exercise_name, curriculum=curriculum)
    R = default_rig().eye_radius_mm
    out = CohortResult(exercise_name, cohort.name, [], [], [], [], [])
    for i in range(runs):
        run_seed = seed * 1000 + i + (0 if cohort.name == "expert" else 500)
        skill = draw_skill(cohort, run_seed)
        path = Path(out_dir) / f"{exercise_name}-{cohort.name}-{i}.mcap"
        if plan.exercise.mode == "photocoagulation":
            from training.exercise_run import run_laser_exercise

            r = run_laser_exercise(plan, laser_script(skill), path, seed=run_seed)
        else:
            maneuver = SCRIPTS[exercise_name](plan.exercise, R, skill, run_seed)
            r = run_exercise(plan, maneuver, path, seed=run_seed, camera_hz=camera_hz, physics_hz=physics_hz)
        out.scores.append(r.result.score)
        out.metrics.append(r.result.metrics)
        out.paths.append(path)
        out.wall_s.append(r.wall_s)
        out.simulated_s.append(r.simulated_s)
    return out


@dataclass(frozen=True)
class Separation:
    """How far apart two cohorts' scores are: means, SDs, Cohen's d (pooled SD), and the overlaps (see
    :func:`separation`)."""

    expert_mean: float
    novice_mean: float
    expert_sd: float
    novice_sd: float
    cohens_d: float
    novice_above_min_expert: float
    expert_below_max_novice: float

    @property
    def disjoint(self) -> bool:
        """Every expert scored above every novice."""
        return self.novice_above_min_expert == 0.0


def separation(expert: list[float], novice: list[float]) -> Separation:
    """Effect size and overlap of two cohorts' scores (each at least two runs)."""
    e, n = np.asarray(expert, float), np.asarray(novice, float)
    if len(e) < 2 or len(n) < 2:
        raise ValueError("separation: at least two runs a cohort")
    se, sn = e.std(ddof=1), n.std(ddof=1)
    pooled = math.sqrt(((len(e) - 1) * se**2 + (len(n) - 1) * sn**2) / (len(e) + len(n) - 2))
    d = (e.mean() - n.mean()) / pooled if pooled > 0 else math.inf * np.sign(e.mean() - n.mean())
    return Separation(float(e.mean()), float(n.mean()), float(se), float(sn), float(d),
                      float((n >= e.min()).mean()), float((e <= n.max()).mean()))
