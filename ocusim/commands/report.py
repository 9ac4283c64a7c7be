"""``ocusim report [USER] --out DIR``: the HTML progress report (an expert's covers their students), with xAPI."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim report``."""
    p = sub.add_parser("report", help="the HTML progress report of a trainee (or an expert's students)",
                       description="Write DIR/index.html: the curriculum's progress, scores over time per exercise "
                                   "(plots), every session with what cost its points, the last sessions' key moments. "
                                   "Without USER: your own report, or for an expert their students'. --xapi adds "
                                   "DIR/xapi.json (xAPI 1.0.3 statements for a learning record store).")
    p.add_argument("user", nargs="?", metavar="USER",
                   help="whose report (default: your own, or for an expert their students'); another's needs the "
                        "right to see their sessions")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="the folder to write index.html into (new or empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty --out")
    p.add_argument("--xapi", action="store_true", help="also write the results as xAPI statements")
    p.add_argument("--db", metavar="URL",
                   help="database URL or SQLite file (default: $OCUSIM_DB, else the data folder's)")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim report``."""
    import sys

    from ocusim.commands.common import check_output
    from training.auth import logged_in
    from training.curriculum import curriculum_with
    from training.reports import write_report
    from training.roles import require

    records, actor = logged_in(args.db)
    try:
        if args.user is None or args.user == actor.name:
            require(records, actor, "report.self")
            users = records.students_of(actor) if actor.role == "expert" and args.user is None else [actor]
            if not users:
                users = [actor]
        else:
            target = records.find_user(args.user)
            if target is None:
                records.audit(actor.name, "report.other", False, f"{args.user}: no such user")
                from training.errors import RecordsError

                raise RecordsError(f"user {args.user!r}: no such user")
            require(records, actor, "report.other", target, what="see the sessions")
            users = [target]
        check_output(args.out, args.force, folder=True)
        curriculum = curriculum_with(records.exercise_texts())
        for note in curriculum.notes():  # one exercise that cannot be loaded never takes the report down
            print(f"ocusim: note: {note}", file=sys.stderr)
        report = write_report(records, actor, users, args.out, curriculum, args.xapi)
        records.audit(actor.name, "report", True, ", ".join(u.name for u in users))
        bad = len(report.tampered) + len(report.missing)
        checked = (f"{report.checked} session files checked, all intact" if not bad else
                   f"{bad} of {report.checked} session files fail their SHA-256 check: {len(report.tampered)} "
                   f"tampered, {len(report.missing)} missing or unreadable (named in the report)")
        print(f"report of {', '.join(u.name for u in users)} -> {report.page} ({checked})")
        if actor.role == "admin" and args.user is None:
            print(f"ocusim: note: the report of {actor.name} alone (an admin trains no one): `ocusim report USER` "
                  "reports a trainee, `ocusim user list` lists them", file=sys.stderr)
        return 0
    finally:
        records.close()
