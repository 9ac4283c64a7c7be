"""``ocusim exercise list|show|check|add``: the curriculum (the shipped exercises and those experts authored)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mechanical.settings import plural

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim exercise``."""
    p = sub.add_parser("exercise", help="the curriculum's exercises (list, show, check, add)",
                       description="The curriculum: list its exercises (those whose mode is not built yet are "
                                   "listed as not available), show one, check an exercise file (every key, the "
                                   "targets' reach, the metrics), or add one to the records (experts).")
    db = argparse.ArgumentParser(add_help=False)
    db.add_argument("--db", metavar="URL",
                    help="database URL or SQLite file (default: $OCUSIM_DB, else the data folder's)")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="list|show|check|add")
    verbs.add_parser("list", parents=[db], help="list the exercises",
                     description="List the curriculum's exercises, one a line: name, mode, whether it is available "
                                 "yet, title.")
    show = verbs.add_parser("show", parents=[db], help="show an exercise: targets, categories, weights, penalties",
                            description="Show an exercise: its title, mode, whether it is available, its targets, "
                                        "score categories with their weights and rules, penalties and pass mark.")
    show.add_argument("name", help="the exercise's name (as `ocusim exercise list` prints it)")
    check = verbs.add_parser("check", parents=[db], help="check an exercise file",
                             description="Check an exercise file (every key, the targets' reach, the metrics) "
                                         "without adding it.")
    check.add_argument("file", type=Path, metavar="EXERCISE.toml", help="the exercise file to check")
    add = verbs.add_parser("add", parents=[db], help="check an exercise file and add it to the records (experts)",
                           description="Check an exercise file and add it to the records (experts), so that "
                                       "it joins the curriculum.")
    add.add_argument("file", type=Path, metavar="EXERCISE.toml",
                     help="the exercise file to check and add, under the name it declares (replacing an "
                          "exercise of that name in the records)")


def _asks(ex) -> str:
    """What the exercise asks for, for ``check``'s line: its point targets, or its laser exercise file's targets
    (a laser exercise has no point targets: its laser file's barrage ring or panretinal sector)."""
    from training.curriculum import laser_asks

    targets, spare = laser_asks(ex)
    if not targets:
        return plural(len(ex.targets), "target")
    point = f"{plural(len(ex.targets), 'target')}, " if ex.targets else ""
    return (f"{point}{plural(len(targets), 'laser target')} ({'; '.join(targets)}), {spare}, "
            f"{ex.context.duration_s:g} s a run")


def _show(ex) -> list[str]:
    """``exercise show``'s lines."""
    from training.curriculum import check_available, laser_asks

    lines = [f"{ex.name}: {ex.title} ({ex.mode}; {ex.source})", f"  {ex.description}"]
    try:
        check_available(ex)
        lines.append("  available")
    except Exception as e:  # noqa: BLE001 - shown, not raised: `show` describes, `run` refuses
        lines.append(f"  {e}")
    for i, t in enumerate(ex.targets):
        lines.append(f"  target {i}: {t.polar_deg:g} deg from the pole, azimuth {t.azimuth_deg:g} deg, "
                     f"{t.height_mm:g} mm above the retina, within {t.radius_mm:g} mm")
    laser, spare = laser_asks(ex)
    lines += [f"  laser target {t}" for t in laser]
    lines += [f"  laser: {spare}, {ex.context.duration_s:g} s a run"] if spare else []
    total = sum(c.weight for c in ex.categories)
    for c in ex.categories:
        scaled = f", times the share earned of {c.scaled_by}" if c.scaled_by else ""
        scaled += f", nothing while {c.void_without} earned nothing" if c.void_without else ""
        lines.append(f"  {c.name}: {100 * c.weight / total:.1f} points{scaled} ({c.source})")
        lines += [f"    {r.metric}: all points at {r.full:g}, none at {r.zero:g}" for r in c.rules]
    lines += [f"  penalty {p.complication}: -{p.points:g} per {p.metric}, at most -{p.max_points:g} ({p.source})"
              for p in ex.penalties]
    lines.append(f"  pass: {ex.pass_score:g}"
                 + (f", task time <= {ex.max_task_time_s:g} s" if ex.max_task_time_s else ""))
    return lines


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim exercise``."""
    import sys

    from ocusim.commands.common import print_lines
    from training.auth import logged_in
    from training.curriculum import (
        available,
        curriculum_with,
        exercise_sha256,
        load_exercise,
        parse_exercise,
        self_contained,
    )
    from training.errors import CurriculumError
    from training.roles import require

    records, actor = logged_in(args.db)
    try:
        require(records, actor, f"exercise.{args.verb}")
        if args.verb in ("check", "add"):
            try:
                ex = load_exercise(args.file)
                if args.verb == "add":
                    # what check validated, its laser exercise file's text held in it: the records' exercise needs no
                    # file beside it and is the same on every machine sharing them; read back as they will read it
                    text = self_contained(ex)
                    held = parse_exercise(text, f"records: exercise {ex.name}")
            except CurriculumError as e:
                records.audit(actor.name, f"exercise.{args.verb}", False, str(e))
                raise
            if args.verb == "add":
                records.put_exercise(ex.name, text, exercise_sha256(held), actor)
                records.audit(actor.name, "exercise.add", True, ex.name)
            state = "available" if available(ex) else "not available yet"
            print(f"{args.file}: exercise {ex.name} ({ex.mode}, {_asks(ex)}, "
                  f"{plural(len(ex.categories), 'category', 'categories')}, "
                  f"{plural(len(ex.penalties), 'penalty', 'penalties')}): ok, {state}"
                  + (": added to the records" if args.verb == "add" else ""))
            return 0
        curriculum = curriculum_with(records.exercise_texts())
        if args.verb == "show" and args.name in curriculum.broken:
            raise CurriculumError(curriculum.broken[args.name])
        for note in curriculum.notes():  # one exercise that cannot be loaded never takes the others down
            print(f"ocusim: note: {note}", file=sys.stderr)
        if args.verb == "list":
            return print_lines(f"{name}\t{ex.mode}\t{'available' if available(ex) else 'not available yet'}\t"
                               f"{ex.title}" for name, ex in curriculum.items())
        from training.curriculum import find_exercise

        return print_lines(_show(find_exercise(args.name, curriculum)))
    finally:
        records.close()
