"""The users' name keys: ``users.name_key``, the name's ``training.records.models.name_key`` (NFKC, case folded,
without whitespace), not null, with a unique index, so that the database itself refuses a second user whose name
looks like another's, also one added by another process at the same moment (each checking before the other commits).

Records from before may already hold lookalike users (added before ``Records.add_user`` refused them, or in that
race): none is lost or renamed. The earliest of them (lowest id) keeps the plain key; each other one gets the key
with ``#ID`` after it (``#`` is in the key of no name the rules allow), so that all of them still log in by their
exact names and a new name like theirs is still refused. Each such group is named in the audit (``records.migrate``,
by nobody) and, once the upgrade is committed, in a note on stderr (``training.records.db.migrate``).

SQLite makes an existing table's column NOT NULL only by rebuilding the table, and rebuilding ``users`` with the
foreign keys on would cascade its users' sessions and logins away: there the column is added NOT NULL with an empty
default, and every row holds its key before the unique index is made. PostgreSQL: added, filled, then NOT NULL.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-18
"""

import unicodedata
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import context, op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

KEY_MAX = 1024  # training.records.models.KEY_MAX when this was written


def name_key(name: str) -> str:
    """``training.records.models.name_key`` as it was when this was written (a test holds the two equal while the
    model's stays so): a migration's result must not change with later code, or records upgraded at different times
    would disagree."""
    folded = unicodedata.normalize("NFKC", unicodedata.normalize("NFKC", name).casefold())
    return "".join(folded.split())


def upgrade() -> None:
    bind = op.get_bind()
    sqlite = bind.dialect.name == "sqlite"
    op.add_column("users", sa.Column("name_key", sa.String(KEY_MAX), nullable=not sqlite,
                                     server_default="" if sqlite else None))
    users = sa.table("users", sa.column("id", sa.Integer()), sa.column("name", sa.String()),
                     sa.column("name_key", sa.String()))
    groups: dict[str, list[tuple[int, str]]] = {}
    for uid, name in bind.execute(sa.select(users.c.id, users.c.name).order_by(users.c.id)):
        groups.setdefault(name_key(name), []).append((uid, name))
    used = set(groups)
    keys = []
    for key, members in groups.items():
        keys.append({"uid": members[0][0], "k": key})
        for uid, _name in members[1:]:
            k = f"{key}#{uid}"
            while k in used:  # a name from before the rules that holds '#' itself
                k += "#"
            used.add(k)
            keys.append({"uid": uid, "k": k})
    if keys:
        bind.execute(users.update().where(users.c.id == sa.bindparam("uid")).values(name_key=sa.bindparam("k")), keys)
    if not sqlite:
        op.alter_column("users", "name_key", existing_type=sa.String(KEY_MAX), nullable=False)
    op.create_index("ix_users_name_key", "users", ["name_key"], unique=True)

    audit = sa.table("audit", sa.column("t", sa.DateTime(timezone=True)), sa.column("user", sa.String()),
                     sa.column("action", sa.String()), sa.column("allowed", sa.Boolean()),
                     sa.column("detail", sa.Text()))
    for members in groups.values():
        if len(members) < 2:
            continue
        names = ", ".join(repr(name) for _uid, name in members)
        line = (f"users {names} look alike (the names differ only by case, Unicode form (NFKC) or spaces), from "
                "before the records refused that: all kept, each logging in by their exact name; a new name like "
                "theirs is refused")
        bind.execute(audit.insert().values(t=datetime.now(UTC), user=None, action="records.migrate", allowed=True,
                                           detail=line))
        context.config.attributes.setdefault("notes", []).append(f"records upgraded (users' name keys): {line}")


def downgrade() -> None:
    op.drop_index("ix_users_name_key", "users")
    op.drop_column("users", "name_key")
