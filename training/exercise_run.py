"""An exercise in a run: the mode's configuration, the stage that watches the exercise, and its score.

:func:`start_exercise` is what ``ocusim run --exercise NAME`` calls: it refuses an exercise whose mode is not built,
and returns an :class:`ExercisePlan` with the mode's configuration (the exercise's ``[config]`` over the given one)
and :meth:`ExercisePlan.stage`, a stage to add to the run's loop (after the mode's stages) that

- adds ``exercise_start`` at the first tick, ``target_reached`` when the tool tip comes within a target's radius,
  ``peel_progress`` whenever the peeled share of the membrane grows by a percentage point (checked at 10 Hz), and
  ``exercise_end`` when it closes (the recorder, closed after it, writes them);
- writes the exercise file it runs on ``/exercise/definition`` once, before the run (the shipped one, or an
  expert's version kept in the records), and the tracked instruments' tips on ``/exercise/poses`` (eye frame, mm)
  at the camera rate;
- ends the run as a normal end once every target is reached (``sim.end()``) where the exercise says so
  (``end_when_targets_reached``), and at its close writes the score on
  ``/scores`` (``training.scoring``): the same numbers a re-score of the file gives.

:func:`run_exercise` runs an exercise on the virtual rig with a scripted maneuver through the real loop (the cohorts
and the tests use it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from training.curriculum import Exercise, check_available, exercise_sha256, find_exercise
from training.metrics import PoseTrack, SessionData
from training.scoring import ScoreResult, score_session
from training.session_data import (
    DEFINITION_SCHEMA,
    DEFINITION_TOPIC,
    POSES_SCHEMA,
    POSES_TOPIC,
    SCORES_SCHEMA,
    SCORES_TOPIC,
)

__all__ = ["ExercisePlan", "ExerciseRun", "ExerciseStage", "PEEL_CHECK_HZ", "SCRIPT_TAIL_S", "run_exercise",
           "run_laser_exercise", "start_exercise"]

PEEL_CHECK_HZ = 10.0  # how often the membrane's peeled share is read back (a copy from the device)
PEEL_STEP = 0.01  # peel_progress whenever the share grew by this much
SCRIPT_TAIL_S = 0.5  # a scripted laser run goes on this long after its script's last change: the last burn whitens


class ExerciseStage:
    """Watches the exercise each camera tick (see the module's docstring); ``writer`` (the run's recording, or None)
    receives ``/exercise/definition`` (at once), ``/exercise/poses`` and, unless ``write_scores`` is False,
    ``/scores`` (registered here unless the writer has it already, as a session file does); ``eye_radius_mm``
    places the targets."""

    name = "exercise"

    def __init__(self, exercise: Exercise, eye_radius_mm: float, writer=None, write_scores: bool = True):
        self.exercise = exercise
        self.writer = writer
        self.write_scores = write_scores
        self.targets = [t.point_mm(eye_radius_mm) for t in exercise.targets]
        self.reached: set[int] = set()
        self.t: list[float] = []
        self.tool: list[list[float]] = []
        self.light: list[list[float]] = []
        self.result: ScoreResult | None = None
        self._sim = None
        self._started = False
        self._peeled = 0.0
        self._last_peel_check = -math.inf
        self._t = 0.0
        self._frame = 0
        if writer is not None:
            writer.channel(DEFINITION_TOPIC, "ocusim.ExerciseDefinition", DEFINITION_SCHEMA)
            writer.message(DEFINITION_TOPIC, 0.0, {"t": 0.0, "name": exercise.name, "source": exercise.source,
                                                   "sha256": exercise_sha256(exercise), "text": exercise.text})
            writer.channel(POSES_TOPIC, "ocusim.ExercisePoses", POSES_SCHEMA)
            if write_scores and not writer.has_channel(SCORES_TOPIC):  # a session file registers it itself
                writer.channel(SCORES_TOPIC, "ocusim.Score", SCORES_SCHEMA)

    def open(self, sim) -> None:
        self._sim = sim

    @staticmethod
    def _tip(pose) -> list[float] | None:
        if pose is None or pose.held:
            return None
        tip = np.asarray(pose.tip_mm, dtype=float)
        return [float(x) for x in tip] if np.isfinite(tip).all() else None

    def run(self, tick, sim) -> None:
        """Record the tips, the targets reached and the peel's progress at ``tick``."""
        t = tick.t
        self._t = t
        if not self._started:
            sim.events.add(t, "exercise_start", exercise=self.exercise.name, targets=len(self.targets))
            self._started = True
        poses = sim.instruments.poses
        tool, light = self._tip(poses.get("tool")), self._tip(poses.get("light"))
        self.t.append(t)
        nan3 = [math.nan] * 3
        self.tool.append(tool or nan3)
        self.light.append(light or nan3)
        if self.writer is not None:
            self.writer.message(POSES_TOPIC, t, {"t": t, "frame": self._frame, "tool": tool, "light": light})
        self._frame += 1
        if tool is not None:
            p = np.asarray(tool)
            for i, target in enumerate(self.targets):
                d = float(np.linalg.norm(p - target))
                if i not in self.reached and d <= self.exercise.targets[i].radius_mm:
                    self.reached.add(i)
                    sim.events.add(t, "target_reached", target=i, distance_mm=d)
            if self.exercise.end_when_targets_reached and self.targets and len(self.reached) == len(self.targets):
                sim.end()  # every target reached: the exercise is done, a normal end
        if t - self._last_peel_check >= 1.0 / PEEL_CHECK_HZ - 1e-9:
            self._last_peel_check = t
            share = self._peeled_share(sim)
            if share >= self._peeled + PEEL_STEP:
                self._peeled = share
                sim.events.add(t, "peel_progress", peeled_fraction=share)

    @staticmethod
    def _peeled_share(sim) -> float:
        membrane = sim.tissues.get("membrane")
        if membrane is None:
            return 0.0
        return float((np.asarray(membrane.view().detached) > 0.5).mean())

    def session(self) -> SessionData:
        """What the stage saw, as the metrics read it (the run's events and the tips)."""
        events = list(self._sim.events.events) if self._sim is not None else []
        return SessionData(events, PoseTrack(np.array(self.t), np.array(self.tool).reshape(-1, 3),
                                             np.array(self.light).reshape(-1, 3)))

    def close(self) -> None:
        """Add ``exercise_end``, score the session and write ``/scores``."""
        sim = self._sim
        if sim is None:
            return
        if not self._started:  # a run stopped before its first camera tick
            sim.events.add(self._t, "exercise_start", exercise=self.exercise.name, targets=len(self.targets))
            self._started = True
        sim.events.add(self._t, "exercise_end", exercise=self.exercise.name,
                       peeled_fraction=max(self._peeled, self._peeled_share(sim)), targets_reached=len(self.reached))
        self.result = score_session(self.exercise, self.session())
        if self.writer is not None and self.write_scores and not self.writer.closed:
            self.writer.message(SCORES_TOPIC, self._t, {"t": self._t, **self.result.to_json()})


@dataclass
class ExercisePlan:
    """An exercise ready to run: the ``exercise``, the mode's ``config`` (``ocusim.config.Config``) with the
    exercise's ``[config]`` applied, and how long it may run (``duration_s``)."""

    exercise: Exercise
    config: object
    duration_s: float

    def stage(self, eye_radius_mm: float, writer=None, write_scores: bool = True) -> ExerciseStage:
        """The stage to add to the run's loop at the camera rate, after the mode's stages (see
        :class:`ExerciseStage`)."""
        return ExerciseStage(self.exercise, eye_radius_mm, writer, write_scores)

    def score(self, session: SessionData) -> ScoreResult:
        """Score a session (events and poses) of this exercise."""
        return score_session(self.exercise, session)

    def laser_run_s(self, laser_duration_s: float, script_end_s: float | None = None) -> float:
        """How long a run of this photocoagulation exercise lasts, s: its laser exercise file's ``duration_s``
        (``laser_duration_s``), at most this exercise's own; a scripted run (its script ending at ``script_end_s``)
        ends :data:`SCRIPT_TAIL_S` after the script if that is sooner. ``ocusim run --mode photocoagulation
        --exercise`` (without ``--duration``) and :func:`run_laser_exercise` (the cohorts) both run this long."""
        length = min(float(self.duration_s), float(laser_duration_s))
        if script_end_s is not None:
            length = min(length, float(script_end_s) + SCRIPT_TAIL_S)
        return length


def start_exercise(name: str, config=None, curriculum: dict | None = None) -> ExercisePlan:
    """The plan of the curriculum's exercise ``name`` over ``config`` (default: the default configuration).

    Raises:
        CurriculumError: no such exercise. UnavailableExercise: its mode or a stage it needs is not built yet.
        ocusim.ConfigError: the exercise's ``[config]`` does not fit ``config``.
    """
    from ocusim.config import Config, apply

    exercise = find_exercise(name, curriculum)
    check_available(exercise)
    config = apply(config if config is not None else Config(), exercise.config, f"{exercise.source}: [config]")
    return ExercisePlan(exercise, config, exercise.duration_s)


@dataclass
class ExerciseRun:
    """A scripted exercise run: the session file, the score, and the wall time (s)."""

    path: Path
    result: ScoreResult
    wall_s: float
    simulated_s: float


def _maneuver_text(maneuver) -> str:
    tr = maneuver.tremor

    def vec(v) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    lines = [f'name = "{maneuver.name}"', f'tool = "{maneuver.tool}"']
    if tr is not None:
        lines += ["", "[tremor]", f"tip_rms_mm = {tr.tip_rms_mm!r}", f"eye_rms_rad = {tr.eye_rms_rad!r}",
                  f"band_hz = {vec(tr.band_hz)}"]
    for k in maneuver.keyframes:
        lines += ["", "[[keyframes]]", f"t = {k.t!r}", f"eye_deg = {vec(np.degrees(k.eye_rad))}",
                  f"light_tip = {vec(k.light_tip_mm)}", f"tool_tip = {vec(k.tool_tip_mm)}", f"jaw = {k.jaw!r}"]
    return "\n".join(lines) + "\n"


def run_exercise(plan: ExercisePlan, maneuver, out: Path, seed: int = 0, stamp: dict | None = None,
                 camera_hz: float | None = None, physics_hz: int | None = None) -> ExerciseRun:
    """Run ``plan`` on the virtual rig driven by ``maneuver`` (a ``mechanical.maneuvers.Maneuver``) through the
    vitrectomy mode's real loop (tracking, instruments, tissues; no view), recording the session file ``out``.

    The run lasts the maneuver's length (at most the exercise's ``duration_s``), or less when every target is
    reached. ``camera_hz`` and ``physics_hz`` override the loop's rates (the cohorts run at 100 Hz and 500 Hz to stay
    quick).
    """
    import time

    from mechanical.rig import default_rig, load_rig
    from ocusim.config import apply, to_toml
    from ocusim.modes.vitrectomy import TwinSource, build
    from ocusim.recording import open_recording
    from ocusim.session import Session

    overrides: dict = {"demo": {"seed": seed, "images_every_s": 0.0}, "render": {"enabled": False}}
    loop = {k: v for k, v in (("camera_hz", camera_hz), ("physics_hz", physics_hz)) if v is not None}
    if loop:
        overrides["loop"] = loop
    config = apply(plan.config, overrides, "exercise run")
    rig = load_rig(config.rig) if config.rig else default_rig()
    src = TwinSource(rig, maneuver, config)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = open_recording(out, rig, stamp or {"command": f"training exercise {plan.exercise.name}"},
                            to_toml(config), _maneuver_text(maneuver))
    try:
        run = build(config, src, writer, track=True, tissue=True, render=False, out_dir=None, poses=False)
        stage = plan.stage(rig.eye_radius_mm, writer)
        run.loop.add(stage, src.camera_hz)
    except BaseException:
        writer.close()
        raise
    duration = min(plan.duration_s, maneuver.duration_s)
    t0 = time.perf_counter()
    result = Session(run.loop, run.sim, mode="vitrectomy", source=src.name).run(duration)
    return ExerciseRun(out, stage.result, time.perf_counter() - t0, result.simulated_s)


def run_laser_exercise(plan: ExercisePlan, script_for, out: Path, seed: int = 0, stamp: dict | None = None,
                       texture_px: int = 1024) -> ExerciseRun:
    """Run a photocoagulation ``plan`` through that mode's real loop (the slit lamp, the patient's eye, the laser
    traced through the three-mirror lens, the thermal burns), driven by the slit-lamp script
    ``script_for(laser_exercise, lens_geometry, zones)`` (an ``ocusim.stages.slitlamp.SlitLampScript``), recording
    the session file ``out``; the exercise stage watches it at the recorder's rate and scores it at its end.

    The run lasts :meth:`ExercisePlan.laser_run_s`: the script's length and :data:`SCRIPT_TAIL_S` (the last burn
    whitens), at most the laser exercise's ``duration_s`` and the exercise's own.
    """
    import time

    from mechanical.rig import default_rig, load_rig
    from mechanical.three_mirror import EyeFront, LensGeometry
    from ocusim.config import apply, to_toml
    from ocusim.laser_exercise import Zones, load_exercise
    from ocusim.modes.photocoagulation import RECORDER_HZ, build
    from ocusim.recording import open_recording
    from ocusim.session import Session
    from ocusim.stages.laser import TexelStore
    from render.eye import retina_texture
    from render.retina import RetinaLayer

    config = apply(plan.config, {"demo": {"seed": seed}, "render": {"enabled": False}}, "exercise run")
    rig = load_rig(config.rig) if config.rig else default_rig()
    center, radius = np.asarray(rig.eye_center_mm, float), float(rig.eye_radius_mm)
    lx = load_exercise(plan.exercise.laser_exercise, radius, center)
    layer = RetinaLayer(TexelStore(retina_texture(texture_px)), center)
    zones = Zones(lx, layer.texture.source[..., :3].copy(), radius, center)
    script = script_for(lx, LensGeometry(EyeFront.for_radius(radius), center), zones)
    duration = plan.laser_run_s(lx.duration_s, script.end_s)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = open_recording(out, rig, stamp or {"command": f"training exercise {plan.exercise.name}"},
                            to_toml(config), lx.text)
    try:
        run = build(config, lx, script, writer, rig=rig, texture_px=texture_px, layer=layer, end_s=duration)
        stage = plan.stage(radius, writer)
        run.loop.add(stage, min(RECORDER_HZ, config.loop.physics_hz))
    except BaseException:
        writer.close()
        raise
    t0 = time.perf_counter()
    result = Session(run.loop, run.sim, mode="photocoagulation", source=script.name).run(duration)
    return ExerciseRun(out, stage.result, time.perf_counter() - t0, result.simulated_s)
