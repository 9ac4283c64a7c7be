"""``ocusim user add|list|passwd|expert|delete``: the records' users (admins manage them; anyone changes their own
password)."""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim user``."""
    p = sub.add_parser("user", help="users of the training records (add, list, passwd, expert, delete)",
                       description="Users of the training records: admin (manages users), expert (authors exercises, "
                                   "evaluates their students), student (trains). The first user added to empty "
                                   "records must be an admin and needs no login; after that, log in (ocusim login).")
    db = argparse.ArgumentParser(add_help=False)
    db.add_argument("--db", metavar="URL",
                    help="database URL or SQLite file (default: $OCUSIM_DB, else the data folder's)")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="add|list|passwd|expert|delete")
    add = verbs.add_parser("add", parents=[db], help="add a user (admin)",
                           description="Add a user to the records (admins only; the first user of empty records, "
                                       "an admin, needs no login). The password is asked at the terminal, or read "
                                       "from stdin with --password-stdin.")
    add.add_argument("name", help="the new user's login name: at most 64 letters, digits and . _ - @, beginning with "
                                  "a letter or a digit")
    add.add_argument("--role", required=True, choices=("admin", "expert", "student"),
                     help="admin (manages users), expert (authors exercises, evaluates their students) or student "
                          "(trains); the first user of empty records must be an admin")
    add.add_argument("--expert", metavar="NAME", help="a student's expert (their evaluator); students only")
    add.add_argument("--password-stdin", action="store_true",
                     help="read the password from stdin's first line (default: asked at the terminal, not echoed)")
    verbs.add_parser("list", parents=[db], help="list users (admin: all; expert: their students)",
                     description="List the users, one a line: name, role, expert (an admin sees all, an expert "
                                 "their students).")
    pw = verbs.add_parser("passwd", parents=[db], help="change a password (your own; an admin: anyone's)",
                          description="Change a password: your own, or an admin anyone's. The new password is asked "
                                      "at the terminal, or read from stdin with --password-stdin.")
    pw.add_argument("name", nargs="?", help="whose password (default: your own; another's: admins only)")
    pw.add_argument("--password-stdin", action="store_true",
                    help="read the new password from stdin's first line (default: asked at the terminal, not "
                         "echoed)")
    ex = verbs.add_parser("expert", parents=[db], help="give a student another expert, or none (admin)",
                          description="Make EXPERT the expert (evaluator) of the student STUDENT, or nobody with "
                                      "--none (admins only): user add --expert's counterpart for an existing "
                                      "student, and how an expert's students are moved before the expert is "
                                      "deleted.")
    ex.add_argument("student", metavar="STUDENT", help="the student")
    ex.add_argument("expert", metavar="EXPERT", nargs="?", help="their new expert (an expert); not with --none")
    ex.add_argument("--none", action="store_true", help="leave the student with no expert")
    rm = verbs.add_parser("delete", parents=[db], help="delete a user (admin)",
                          description="Delete a user from the records (admins only; not yourself). An expert who "
                                      "still has students is refused, naming them (ocusim user expert moves them "
                                      "first). A user with recorded sessions is refused unless --with-records "
                                      "deletes their sessions and scores too.")
    rm.add_argument("name", help="the user to delete (not yourself)")
    rm.add_argument("--with-records", action="store_true",
                    help="also delete the user's recorded sessions and their scores (the session files stay on disk)")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim user``."""
    from ocusim.commands.common import EXIT_USAGE, CliError, print_lines
    from training.auth import check_password, hash_password, logged_in, read_password, records_url
    from training.errors import RecordsError
    from training.records.db import missing_sqlite, open_records, shown_url
    from training.records.models import check_user_name
    from training.roles import require

    if args.verb == "expert" and (args.expert is None) == (not args.none):
        raise CliError(f"user expert {args.student}: name the new expert (ocusim user expert STUDENT EXPERT) or "
                       f"--none, not {'both' if args.none else 'neither'}", EXIT_USAGE)
    if args.verb == "add":
        try:
            check_user_name(args.name)
        except RecordsError as e:
            raise CliError(f"user add: {e}", EXIT_USAGE) from e
        if args.expert is not None and args.role != "student":
            raise CliError(f"user add {args.name}: --expert is for a student only (--role student), not "
                           f"{'an' if args.role[0] in 'aeiou' else 'a'} {args.role}", EXIT_USAGE)
        # the one command that may create records: their first user; the same records as a logged-in command's
        url = records_url(args.db)
        first = (f"user add {args.name}: the records are empty: the first user must be an admin (--role admin)")
        password = None
        if missing_sqlite(url) is not None:  # new records: refused or asked for before the file is made, not after
            if args.role != "admin":
                raise CliError(first)
            password = read_password(args.password_stdin, f"password for {args.name}: ")
            check_password(password)
        records = open_records(url)
        try:
            if records.user_count() == 0:  # empty records: the first user, an admin, needs no login
                if args.role != "admin":
                    raise CliError(first)
                actor = None
            else:
                records.close()
                records, actor = logged_in(url)
                require(records, actor, "user.add")
                try:  # taken, or like another's: said before the password is asked for
                    records.check_new_name(args.name)
                except RecordsError as e:
                    records.audit(actor.name, "user.add", False, str(e))
                    raise
            if password is None:
                password = read_password(args.password_stdin, f"password for {args.name}: ")
                check_password(password)
            records.add_user(args.name, args.role, hash_password(password), args.expert)
            records.audit(actor.name if actor else None, "user.add", True, f"{args.name} ({args.role})")
            print(f"added {args.role} {args.name}" + ("" if actor else f" (the first user of {shown_url(url)})"))
            return 0
        finally:
            records.close()
    records, actor = logged_in(args.db)
    try:
        if args.verb == "list":
            require(records, actor, "user.list")
            users = records.users() if actor.role == "admin" else records.students_of(actor)
            names = {u.id: u.name for u in records.users()}
            return print_lines(f"{u.name}\t{u.role}\t{names.get(u.expert_id, '-') if u.expert_id else '-'}"
                               for u in users)
        if args.verb == "passwd":
            name = args.name or actor.name
            require(records, actor, "user.passwd.self" if name == actor.name else "user.passwd.other",
                    what=f"change the password of {name}")
            password = read_password(args.password_stdin, f"new password for {name}: ")
            check_password(password)
            records.set_password(name, hash_password(password))
            records.audit(actor.name, "user.passwd", True, name)
            print(f"password of {name} changed")
            return 0
        if args.verb == "expert":
            require(records, actor, "user.expert", what=f"change the expert of {args.student}")
            try:
                before = records.set_expert(args.student, args.expert)
            except RecordsError as e:
                records.audit(actor.name, "user.expert", False, str(e))
                raise
            change = f"{args.student}: expert {before or '-'} -> {args.expert or '-'}"
            records.audit(actor.name, "user.expert", True, change)
            print(f"expert of {args.student}: {args.expert or 'none'} (was {before or 'none'})")
            return 0
        require(records, actor, "user.delete", what=f"delete user {args.name}")
        if args.name == actor.name:
            raise CliError(f"user delete {args.name}: you cannot delete yourself")
        try:
            sessions, scores = records.delete_user(args.name, with_records=args.with_records)
        except RecordsError as e:
            records.audit(actor.name, "user.delete", False, str(e))
            raise
        records.audit(actor.name, "user.delete", True,
                      f"{args.name}" + (f" with {sessions} session(s), {scores} score(s)" if sessions else ""))
        print(f"deleted {args.name}" + (f" and their {sessions} recorded session(s) with {scores} score(s) (the "
                                        "session files stay on disk)" if sessions else ""))
        return 0
    finally:
        records.close()
