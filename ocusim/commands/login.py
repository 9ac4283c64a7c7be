"""``ocusim login NAME``: check the password and keep a login token in the user's config folder (0600)."""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim login``."""
    p = sub.add_parser("login", help="log in to the training records",
                       description="Check NAME's password and write a login token to "
                                   "$XDG_CONFIG_HOME/ocusim/login.json (permissions 0600), valid a week; "
                                   "--logout ends it.")
    p.add_argument("name", nargs="?", metavar="NAME", help="the user to log in as (not with --logout)")
    p.add_argument("--db", metavar="URL",
                   help="database URL or SQLite file (default: $OCUSIM_DB, else the data folder's); it must exist")
    p.add_argument("--password-stdin", action="store_true", help="read the password from stdin's first line")
    p.add_argument("--logout", action="store_true",
                   help="end the current login: its token is revoked in the records it was made against (or --db's)")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim login``."""
    from ocusim.commands.common import EXIT_USAGE, CliError
    from training.auth import login, logout, read_password
    from training.errors import RecordsError
    from training.records.db import open_records
    from training.records.models import check_user_name

    if args.logout:
        if args.name is not None:
            raise CliError(f"login --logout: takes no NAME (ends the current login, whoever's); not {args.name!r}",
                           EXIT_USAGE)
        who = logout(args.db)
        print("not logged in" if who is None else f"logged out {who}")
        return 0
    if args.name is None:
        raise CliError("login: name a user (ocusim login NAME)", EXIT_USAGE)
    try:
        check_user_name(args.name)
    except RecordsError as e:
        raise CliError(f"login: {e}", EXIT_USAGE) from e
    # records that do not exist hold no user: a mistyped --db is said, not made into an empty database
    records = open_records(args.db, create=False)
    try:
        path = login(records, args.name, read_password(args.password_stdin, f"password for {args.name}: "))
        print(f"logged in as {args.name} ({path})")
        return 0
    finally:
        records.close()
