"""The records' tables (SQLAlchemy 2 declarative models); the schema itself is made by the Alembic migrations in
``training/migrations`` (``training.records.db.migrate``), never by ``create_all``.

- ``users``: name, role (admin, expert, student), the argon2 hash of the password, the expert a student trains
  with (``expert_id``), when made, and the name's :func:`name_key` (``name_key``, unique: the database itself refuses
  a second user whose name looks like another's, also one added at the same moment by another process).
- ``login_tokens``: the SHA-256 of each login token (the token itself lives only in the user's credential file),
  its user and expiry.
- ``exercises``: exercises authored into the records (name, the TOML text, its SHA-256, the author).
- ``sessions``: a session file: its path, SHA-256, size, the user, the exercise, when it was recorded.
- ``scores``: a session's score under the exercise's weights of the time (the weights' SHA-256), with its categories
  and penalties (JSON) and whether it passed.
- ``audit``: every refusal and every change (who, what, allowed or not, why).
"""

from __future__ import annotations

import re
import unicodedata
from datetime import datetime

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Integer, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, validates

from training.errors import RecordsError

__all__ = ["Audit", "Base", "ExerciseRecord", "KEY_MAX", "LoginToken", "NAME_MAX", "ROLES", "Score", "SessionRecord",
           "User", "check_user_name", "name_key"]

ROLES = ("admin", "expert", "student")
NAME_MAX = 64  # the users.name column's length
# the users.name_key column's length: NFKC and case folding make at most 15 characters of one (U+FDFA), so a key of
# NAME_MAX characters fits with room for the suffix that tells apart lookalikes from before the column (0002)
KEY_MAX = 1024
NAME_CHARS = "letters, digits and . _ - @, beginning with a letter or a digit"
_NAME = re.compile(r"[^\W_][\w.@-]*")  # \w: Unicode letters and digits (and _), so that josé and Müller log in


def check_user_name(name: str) -> None:
    """Refuse a user name that could not be told apart or would forge a line in a listing: empty, longer than
    :data:`NAME_MAX`, beginning or ending with a space, holding a control character, or of other characters than
    :data:`NAME_CHARS` (``RecordsError`` naming the rule).
    """
    shown = f"user name {name!r}"
    if not name:
        raise RecordsError(f"{shown}: empty")
    if len(name) > NAME_MAX:
        raise RecordsError(f"user name of {len(name)} characters: longer than {NAME_MAX}")
    if bad := next((c for c in name if unicodedata.category(c)[0] == "C"), None):
        raise RecordsError(f"{shown}: holds a control character (U+{ord(bad):04X})")
    if name != name.strip():
        raise RecordsError(f"{shown}: begins or ends with a space")
    if not _NAME.fullmatch(name):
        raise RecordsError(f"{shown}: only {NAME_CHARS}")


def name_key(name: str) -> str:
    """What a user name looks like to a person: NFKC-normalised (``ａlice`` is ``alice``, ``ﬁ`` is ``fi``), case
    folded (``Alice``, ``ALICE``) and without whitespace. Two users whose names share it could be taken for each
    other in a listing, a report or an audit line, so the records refuse the second (``Records.add_user``)."""
    folded = unicodedata.normalize("NFKC", unicodedata.normalize("NFKC", name).casefold())
    return "".join(folded.split())


class Base(DeclarativeBase):
    """The records' declarative base."""


class User(Base):
    __tablename__ = "users"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    # name_key(name), set with the name (below) or by an insert that names none; unique (ix_users_name_key)
    name_key: Mapped[str] = mapped_column(
        String(KEY_MAX), unique=True, index=True, default=lambda ctx: name_key(ctx.get_current_parameters()["name"]))
    role: Mapped[str] = mapped_column(String(16))
    password_hash: Mapped[str] = mapped_column(String(255))
    expert_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    expert: Mapped[User | None] = relationship(remote_side=[id])

    @validates("name")
    def _keep_key(self, _key: str, name: str) -> str:
        """A name given (a new user, or a renamed one) sets its :func:`name_key` with it, so the two never differ."""
        self.name_key = name_key(name)
        return name


class LoginToken(Base):
    __tablename__ = "login_tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"))
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    expires: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class ExerciseRecord(Base):
    __tablename__ = "exercises"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    text: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64))
    author_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class SessionRecord(Base):
    __tablename__ = "sessions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"))
    exercise: Mapped[str] = mapped_column(String(64))
    path: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    size: Mapped[int] = mapped_column(Integer)
    recorded: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    user: Mapped[User] = relationship()
    scores: Mapped[list[Score]] = relationship(back_populates="session", order_by="Score.id")


class Score(Base):
    __tablename__ = "scores"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"))
    weights_sha256: Mapped[str] = mapped_column(String(64))
    score: Mapped[float] = mapped_column(Float)
    passed: Mapped[bool] = mapped_column(Boolean)
    categories: Mapped[dict] = mapped_column(JSON)
    penalties: Mapped[list] = mapped_column(JSON)
    metrics: Mapped[dict] = mapped_column(JSON)
    computed: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    session: Mapped[SessionRecord] = relationship(back_populates="scores")


class Audit(Base):
    __tablename__ = "audit"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    t: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    user: Mapped[str | None] = mapped_column(String(64), nullable=True)
    action: Mapped[str] = mapped_column(String(64))
    allowed: Mapped[bool] = mapped_column(Boolean)
    detail: Mapped[str] = mapped_column(Text)
