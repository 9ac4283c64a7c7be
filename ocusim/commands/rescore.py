"""``ocusim rescore``: every recorded session scored again with the exercises' current weights, on Dask."""

from __future__ import annotations

import argparse

from mechanical.settings import plural

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim rescore``."""
    p = sub.add_parser("rescore", help="recompute every recorded session's score (after a change of weights)",
                       description="Score every recorded session again with its exercise's current file, on Dask: "
                                   "a local cluster of --workers processes, or a centre's cluster at --scheduler. "
                                   "Each file's SHA-256 is checked; a tampered one is refused and named (exit 1). "
                                   "A new score unlike the one its session file recorded (/scores) is named in a "
                                   "note with both. Experts (their students' sessions) and admins (everyone's).")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="a Dask scheduler, tcp://HOST:PORT (tcp://host:8786); default: a local cluster")
    p.add_argument("--workers", type=int, metavar="N", help="local cluster processes (default 2)")
    p.add_argument("--serial", action="store_true", help="score in this process, without Dask")
    p.add_argument("--json", action="store_true",
                   help="print the new scores as JSON (with differ_from_file: session id -> the file's and the new)")
    p.add_argument("--db", metavar="URL",
                   help="database URL or SQLite file (default: $OCUSIM_DB, else the data folder's)")


def _figures(a: float, b: float) -> tuple[str, str]:
    """``a`` and ``b`` with one decimal, or as many more as it takes to tell them apart (their shortest round-trip
    forms where even 15 do not: two scores said to differ never print the same)."""
    for digits in range(1, 16):
        if f"{a:.{digits}f}" != f"{b:.{digits}f}":
            return f"{a:.{digits}f}", f"{b:.{digits}f}"
    return repr(a), repr(b)


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim rescore``; 1 when a session could not be scored (tampered, missing)."""
    import json
    import sys

    from ocusim.commands.common import EXIT_USAGE, CliError
    from training.auth import logged_in
    from training.curriculum import curriculum_with
    from training.errors import TrainingError
    from training.rescore import check_scheduler, rescore, rescore_serial
    from training.roles import require, visible_users

    if args.serial:  # scored in this process: an option for Dask's cluster would be ignored, so it is refused
        for option, value in (("--workers", args.workers), ("--scheduler", args.scheduler)):
            if value is not None:
                raise CliError(f"{option}: not with --serial (which scores in this process, without Dask)", EXIT_USAGE)
    if args.workers is not None and args.scheduler is not None:
        raise CliError("--workers: not with --scheduler (the centre's cluster has its own workers)", EXIT_USAGE)
    workers = 2 if args.workers is None else args.workers
    if not 1 <= workers <= 256:
        raise CliError(f"--workers {workers}: out of range: must be in [1, 256]", EXIT_USAGE)
    if args.scheduler is not None:
        try:
            check_scheduler(args.scheduler)
        except TrainingError as e:
            raise CliError(str(e), EXIT_USAGE) from e
    records, actor = logged_in(args.db)
    try:
        require(records, actor, "rescore", what="rescore sessions")
        curriculum = curriculum_with(records.exercise_texts())
        users = visible_users(records, actor)  # an expert rescores (and sees) their students' sessions only
        sessions = records.sessions(users)
        jobs, skipped = [], []
        for s in sessions:
            ex = curriculum.get(s.exercise)
            if s.exercise in curriculum.broken:
                skipped.append(f"session {s.id}: {curriculum.broken[s.exercise]}")
                continue
            if ex is None:
                skipped.append(f"session {s.id}: exercise {s.exercise!r} is no longer in the curriculum")
                continue
            jobs.append((s.id, s.path, s.sha256, ex.text, ex.source))
        results = rescore_serial(jobs) if args.serial else rescore(jobs, args.scheduler, workers)
        failed = skipped + [r.error for r in results if r.error]
        for r in results:
            if r.score is not None:
                records.add_score(r.session_id, r.score, r.weights_sha256)
            else:
                records.audit(actor.name, "rescore", False, f"session {r.session_id}: {r.error}")
        whose = "everyone's sessions" if users is None else f"the sessions of {', '.join(u.name for u in users)}"
        records.audit(actor.name, "rescore", True,
                      f"{len(results) - len(failed)} scored, {len(failed)} refused, of {whose}")
        # a new score unlike the one the session file recorded at its end: expected under new rules, so a note
        paths = {s.id: s.path for s in sessions}
        differ = [r for r in results if r.differs]
        for r in differ:
            old, new = _figures(r.file_score, r.score["score"])
            print(f"ocusim: note: session {r.session_id} ({paths[r.session_id]}): rescored {new}, its file's /scores "
                  f"says {old}", file=sys.stderr)
        if args.json:
            print(json.dumps({"scores": {r.session_id: r.score["score"] for r in results if r.score},
                              "differ_from_file": {r.session_id: {"file": r.file_score, "rescored": r.score["score"]}
                                                   for r in differ},
                              "refused": failed}))
        else:
            print(f"rescored {sum(r.score is not None for r in results)} of {plural(len(sessions), 'session')}"
                  + (f" ({len(differ)} unlike the score in their session file: named above)" if differ else ""))
        for line in failed:
            print(f"ocusim: error: {line}", file=sys.stderr)
        return 1 if failed else 0
    finally:
        records.close()
