"""A 0-100 score per exercise from its documented categories, weights and penalties, with what cost the points.

The structure follows the commercial anchor's (the EyeSi simulator's module scores, as used in Deuchler et al.,
PLOS ONE 2016, "Clinical efficacy of simulated vitreoretinal surgery to prepare surgeons for the upcoming
intervention in the operating room"): a few categories (target achievement, efficiency, tissue treatment,
instrument handling) share 100 points, and named complications (an injured retina, a retinal break, a burn in the
fovea or on a vessel) take points off. The categories' weights, each metric's ramp and each penalty's points are
the exercise file's (``training/exercises/*.toml``, each with its ``source``); the arithmetic is here:

- a rule earns ``fraction = clamp((value - zero) / (full - zero), 0, 1)`` of its share; a category's rules share it
  equally; a category is worth ``100 * weight / sum(weights)`` points;
- a category ``scaled_by`` another earns its points times that one's earned share (its points over its worth): a
  laser exercise's efficiency counts only as far as its target was achieved (a quick treatment that earned a tenth of
  the target achievement's points earns a tenth of the efficiency points its time would), each of its rules scaled
  alike (``scale`` in the rule, ``scaled_by`` and ``scale`` in the category);
- a rule whose metric ``needs`` a count (``training.metrics.Metric``) earns nothing while that count is 0: a laser
  treatment that burned nothing has no grade mix, spacing or treatment time to credit (their values, 0, would
  otherwise read as perfect), so a barrage with no burns scores none of its categories;
- a category ``void_without`` another (the vitrectomy exercises' efficiency and tissue treatment, without their
  target achievement) earns nothing while that one earned nothing: a trainee who reached no target, peeled nothing
  and removed no gel made no progress on the task, and their short path, short time and untouched retina are no
  efficiency or care to credit (they scored 50 for doing nothing in the navigation exercise); the laser exercises'
  rules are void the same way without a burn (``needs``);
- an exercise that did not reach its end (``training.metrics.completion``: every target reached where the exercise
  ends so, else its whole ``duration_s``) is incomplete: the session never passes, and says why. Its rules are scored
  on their values as for a complete one (a rule on what only grows as a run goes on, ``Metric.accrues``, credits a
  short run's short time and path): voiding those was tried, and the scripted cohorts' runs, which end before their
  exercises do, then scored alike for experts and novices (``tests/training/test_cohorts.py``) — the exercises need an
  end of their own first (the peel done, the barrage placed);
- a penalty takes ``min(points * count, max_points)`` off;
- the score is ``clamp(sum(category points) - sum(penalties), 0, 100)``.

Each lost point is listed: per rule, the metric's value and the points it cost; per penalty, the count and points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from training.curriculum import Exercise
from training.metrics import METRICS, SessionData, completion, compute_metrics

__all__ = ["ScoreResult", "score_session"]


@dataclass
class ScoreResult:
    """A session's score.

    Attributes:
        exercise: its name. score: 0..100. passed: the exercise reached its end and the score ``[pass] score`` (and
            the task time its ``max_task_time_s``, where set). categories: name -> {"points", "max_points", "rules":
            [{"metric", "unit", "value", "points", "max_points", "lost"}, and "void" where the rule earned nothing
            whatever its value, saying why: ``"no laser_burns"``, ``"no target achievement"``]}. penalties:
            [{"complication", "metric", "count", "points"}] (only those that cost points). metrics: every metric the
            score read, name -> value (``exercise_completed`` among them: 1 or 0). ending: how the exercise ended or
            why it is incomplete (``training.metrics.completion``; not in the ``/scores`` message, which holds the
            metric).
    """

    exercise: str
    score: float
    passed: bool
    categories: dict = field(default_factory=dict)
    penalties: list = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    ending: str = ""

    @property
    def completed(self) -> bool | None:
        """Whether the exercise reached its end; None for a score recorded before completion was scored."""
        done = self.metrics.get("exercise_completed")
        return None if done is None else done >= 1.0

    def to_json(self) -> dict:
        """The ``/scores`` message (DESIGN.md): ``{"exercise", "score", "categories", "penalties", "metrics",
        "passed"}``."""
        return {"exercise": self.exercise, "score": self.score, "categories": self.categories,
                "penalties": self.penalties, "metrics": self.metrics, "passed": self.passed}

    def lost_points(self) -> list[tuple[str, float]]:
        """What cost points, largest first: (``category: metric = value unit`` or the complication, points)."""
        out = []
        for name, c in self.categories.items():
            for r in c["rules"]:
                if r["lost"] > 0:
                    why = f"({r['void']})" if r.get("void") else f"= {r['value']:.4g} {r['unit']}"
                    if not r.get("void") and r.get("scale", 1.0) < 1.0:
                        why += f" (x{r['scale']:.2f}: scaled by {c.get('scaled_by')})"
                    out.append((f"{name}: {r['metric']} {why}", r["lost"]))
        out += [(f"{p['complication']} x{p['count']:g}", p["points"]) for p in self.penalties]
        return sorted(out, key=lambda x: -x[1])


def score_session(exercise: Exercise, session: SessionData) -> ScoreResult:
    """The score of ``session`` for ``exercise`` (see the module's docstring for the arithmetic)."""
    names = exercise.metric_names()
    names += [n for n in dict.fromkeys(METRICS[m].needs for m in names) if n and n not in names]
    metrics = compute_metrics(session, exercise.context, names)
    completed, ending = completion(session, exercise.context)
    total_weight = sum(c.weight for c in exercise.categories)
    categories = {}
    # the categories that depend on none first: a scaled one reads the share its scaling category earned, a void one
    # whether the one it is void without earned anything
    for c in sorted(exercise.categories, key=lambda c: c.scaled_by is not None or c.void_without is not None):
        worth = 100.0 * c.weight / total_weight
        share = worth / len(c.rules)
        scale = None
        if c.scaled_by is not None:
            by = categories[c.scaled_by]
            scale = by["points"] / by["max_points"] if by["max_points"] > 0 else 0.0
        no_progress = c.void_without is not None and categories[c.void_without]["points"] <= 0
        rules, points = [], 0.0
        for r in c.rules:
            needs = METRICS[r.metric].needs
            void = f"no {needs}" if needs is not None and metrics[needs] <= 0 else None
            if void is None and no_progress:
                void = f"no {c.void_without}"
            got = 0.0 if void else share * r.fraction(metrics[r.metric])
            if scale is not None:
                got *= scale
            rule = {"metric": r.metric, "unit": METRICS[r.metric].unit, "value": metrics[r.metric], "points": got,
                    "max_points": share, "lost": share - got}
            if void:  # only then: a score that credited its rules reads as it did before rules could be void
                rule["void"] = void
            if scale is not None:  # likewise
                rule["scale"] = scale
            rules.append(rule)
            points += got
        categories[c.name] = {"points": points, "max_points": worth, "rules": rules, "source": c.source}
        if scale is not None:
            categories[c.name] |= {"scaled_by": c.scaled_by, "scale": scale}
    categories = {c.name: categories[c.name] for c in exercise.categories}  # in the exercise's order
    earned = sum(c["points"] for c in categories.values())
    penalties, off = [], 0.0
    for p in exercise.penalties:
        count = metrics[p.metric]
        if count <= 0:
            continue
        cost = min(p.points * count, p.max_points)
        penalties.append({"complication": p.complication, "metric": p.metric, "count": count, "points": cost,
                          "source": p.source})
        off += cost
    score = float(min(100.0, max(0.0, earned - off)))
    passed = completed and score >= exercise.pass_score and (exercise.max_task_time_s is None
                                                             or metrics["task_time_s"] <= exercise.max_task_time_s)
    return ScoreResult(exercise.name, score, bool(passed), categories, penalties, metrics, ending)
