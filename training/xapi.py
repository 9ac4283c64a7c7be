"""Results as xAPI statements (the Experience API 1.0.3, ADL) for a learning record store: one statement a scored
session, actor by account on this simulator, verb ``passed`` or ``failed`` (ADL's vocabulary), the exercise as a
simulation activity, the result's score scaled to 0..1 with the raw 0-100, ``completion`` whether the exercise
reached its end (its ``exercise_completed`` metric; left out for a score recorded before completion was scored), and
the categories and penalties as result extensions. An incomplete session is ``failed``, never ``passed``."""

from __future__ import annotations

import uuid

__all__ = ["HOMEPAGE", "VERBS", "statement", "statements"]

HOMEPAGE = "https://ocusim.org"
VERBS = {True: ("http://adlnet.gov/expapi/verbs/passed", "passed"),
         False: ("http://adlnet.gov/expapi/verbs/failed", "failed")}
_SIM = "http://adlnet.gov/expapi/activities/simulation"


def _duration(seconds: float) -> str:
    """ISO 8601 duration, as xAPI's result.duration wants (``PT12.34S``)."""
    return f"PT{seconds:.2f}S"


def statement(user: str, exercise: str, title: str, score: dict, recorded, session_sha256: str) -> dict:
    """The statement of one scored session (``score``: a ``/scores`` message; ``recorded``: an aware datetime)."""
    done = score["metrics"].get("exercise_completed")
    passed = bool(score["passed"])  # the scoring never passes an incomplete session
    verb, shown = VERBS[passed]
    ts = recorded.isoformat() if recorded.tzinfo else recorded.isoformat() + "+00:00"
    result = {"score": {"scaled": round(score["score"] / 100.0, 6), "raw": score["score"], "min": 0, "max": 100},
              "success": passed}
    if done is not None:
        result["completion"] = done >= 1.0
    result.update({
        "duration": _duration(score["metrics"].get("task_time_s", 0.0)),
        "extensions": {f"{HOMEPAGE}/xapi/categories": {k: round(v["points"], 3)
                                                      for k, v in score["categories"].items()},
                       f"{HOMEPAGE}/xapi/penalties": [{"complication": p["complication"], "points": p["points"]}
                                                      for p in score["penalties"]],
                       f"{HOMEPAGE}/xapi/session-sha256": session_sha256}})
    return {
        "id": str(uuid.uuid5(uuid.NAMESPACE_URL, f"{HOMEPAGE}/sessions/{session_sha256}")),
        "actor": {"objectType": "Agent", "account": {"homePage": HOMEPAGE, "name": user}},
        "verb": {"id": verb, "display": {"en-US": shown}},
        "object": {"objectType": "Activity", "id": f"{HOMEPAGE}/exercises/{exercise}",
                   "definition": {"name": {"en-US": title}, "type": _SIM}},
        "result": result,
        "timestamp": ts,
        "version": "1.0.3",
    }


def statements(sessions, titles: dict[str, str]) -> list[dict]:
    """The statements of recorded sessions (``training.records`` ``SessionRecord`` rows, their last score each)."""
    out = []
    for s in sessions:
        if s.scores:
            out.append(statement(s.user.name, s.exercise, titles.get(s.exercise, s.exercise), _score(s.scores[-1]),
                                 s.recorded, s.sha256))
    return out


def _score(row) -> dict:
    return {"score": row.score, "passed": row.passed, "categories": row.categories, "penalties": row.penalties,
            "metrics": row.metrics}
