"""The records' database: where it is, opening it (migrated to the latest schema by Alembic), and what a database that
is locked, full or gone does (a clear error; what was to be written waits in the pending queue).

Where: the ``--db`` option, else the ``OCUSIM_DB`` environment variable (an SQLAlchemy URL:
``postgresql+psycopg://user@host/db`` for a training centre), else SQLite in the user's data folder:
``$XDG_DATA_HOME/ocusim/records.sqlite`` (``~/.local/share/ocusim/records.sqlite``), nothing to set up.

The pending queue (``$XDG_DATA_HOME/ocusim/pending/*.json``, or beside an SQLite file named by URL): a session that
could not be recorded leaves a small JSON file naming its session file, user, exercise and score; the session file
itself keeps everything on disk. :meth:`Records.flush_pending` adds them once the database answers again (every
command that opens the records does it first).
"""

from __future__ import annotations

import json
import os
import uuid
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import create_engine, event, func, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from training.errors import DatabaseUnavailable, RecordsError
from training.records.models import (
    ROLES,
    Audit,
    ExerciseRecord,
    LoginToken,
    Score,
    SessionRecord,
    User,
    check_user_name,
    name_key,
)

__all__ = ["MIGRATIONS", "Records", "data_dir", "default_url", "migrate", "open_records", "pending_dir_for",
           "missing_sqlite", "queue_pending", "resolve_url", "shown_url", "sqlite_file"]

MIGRATIONS = Path(__file__).resolve().parents[1] / "migrations"
SQLITE_TIMEOUT_S = 2.0  # how long SQLite waits for a lock before saying the database is locked


def now() -> datetime:
    return datetime.now(UTC)


def data_dir() -> Path:
    """The user's data folder for ocusim: ``$XDG_DATA_HOME/ocusim`` (default ``~/.local/share/ocusim``)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "ocusim"


def default_url() -> str:
    """SQLite in the user's data folder."""
    return f"sqlite:///{data_dir() / 'records.sqlite'}"


def resolve_url(option: str | None = None) -> str:
    """The database URL: ``option`` (``--db``), else ``$OCUSIM_DB``, else :func:`default_url`. A plain path is taken as
    an SQLite file."""
    url = option or os.environ.get("OCUSIM_DB") or default_url()
    if "://" not in url:
        url = f"sqlite:///{Path(url).resolve()}"
    return url


def sqlite_file(url: str) -> Path | None:
    """The file of an SQLite URL (``sqlite:///PATH``), None for another database or an in-memory one."""
    if not url.startswith("sqlite"):
        return None
    path = url.split(":///", 1)[1] if ":///" in url else ""
    return Path(path) if path and path != ":memory:" else None


def shown_url(url: str) -> str:
    """The URL without its password, for messages."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - a URL SQLAlchemy cannot parse is shown as given
        return url


def _why(e: BaseException) -> str:
    text = str(getattr(e, "orig", e) or e).strip().splitlines()
    line = text[0] if text else type(e).__name__
    low = line.lower()
    if "locked" in low or "busy" in low:
        return f"locked ({line})"
    if "full" in low or "no space" in low:
        return f"full ({line})"
    if "malformed" in low or "not a database" in low:  # SQLite's words for a damaged file and for another kind
        return f"corrupt or not a database ({line})"
    return f"unreachable ({line})"


def _a(role: str) -> str:
    """``role`` with its article: an admin, an expert, a student."""
    return f"{'an' if role[0] in 'aeiou' else 'a'} {role}"


def migrate(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to ``revision`` with the Alembic migrations of ``training/migrations``, in one transaction: a
    migration that fails leaves the records as they were, also on SQLite (whose Python driver begins a transaction
    only before a row is written, so that a schema change before it was committed at once and the next opening would
    find the records half-way between two revisions). The notes a migration leaves (``notes`` in the Alembic
    config's attributes: what it did to records from before) are printed on stderr once it is committed."""
    import sys

    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    notes: list[str] = []
    cfg.attributes["notes"] = notes
    with engine.begin() as connection:
        if connection.dialect.name == "sqlite" and not connection.connection.dbapi_connection.in_transaction:
            connection.exec_driver_sql("BEGIN")  # the schema changes too, not only the rows (see above)
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, revision)
    for note in notes:
        print(f"ocusim: note: {note}", file=sys.stderr)


def pending_dir_for(url: str) -> Path:
    """The pending queue of the database at ``url``: beside an SQLite file named by URL, else in the data folder."""
    if url.startswith("sqlite:///") and url != default_url():
        return Path(url.split(":///", 1)[1]).with_suffix(".pending")
    return data_dir() / "pending"


def queue_pending(folder: Path, entry: dict) -> Path:
    """Keep ``entry`` (a session to record: ``user``, ``path``, ``exercise``, ``sha256``, ``size``, ``score``,
    ``weights_sha256``, ``recorded``) in the pending queue ``folder``; the entry's file (written whole, then
    renamed)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{entry['sha256'][:16]}-{uuid.uuid4().hex[:8]}.json"
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(entry), encoding="utf-8")
    os.replace(tmp, out)
    return out


def missing_sqlite(url: str) -> str | None:
    """Why the records at ``url`` cannot be opened without creating them: the SQLite file it names does not exist
    (what to run to make one); None for one that exists, or a server's URL."""
    path = sqlite_file(url)
    if path is None or path.exists():
        return None
    return f"does not exist (a new one has its first user added with `ocusim user add NAME --role admin --db {path}`)"


def open_records(url: str | None = None, pending: Path | None = None, create: bool = True) -> Records:
    """The records at ``url`` (see :func:`resolve_url`), migrated to the latest schema; pending entries added.
    ``create``: make an SQLite file (and its folder) that does not exist yet; without it, such a file is refused
    (only ``ocusim user add`` makes new records: any other command would hold an empty database it cannot use).

    Raises:
        DatabaseUnavailable: the database is locked, full or cannot be reached (one line naming the URL).
        RecordsError: the URL is not one SQLAlchemy knows; an SQLite file that does not exist, without ``create``;
            an SQLite "file" that is a folder.
    """
    url = resolve_url(url)
    kwargs: dict = {}
    if url.startswith("sqlite"):
        if not create and (why := missing_sqlite(url)) is not None:
            raise RecordsError(f"database {url}: {why}")
        if (path := sqlite_file(url)) is not None:
            if path.is_dir():  # SQLite says only "unable to open database file"
                raise RecordsError(f"database {url}: {path} is a folder, not an SQLite file (name a file, e.g. "
                                   f"{path / 'records.sqlite'})")
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise DatabaseUnavailable(f"database {url}: cannot create {path.parent} "
                                          f"({e.strerror or e})") from e
        kwargs["connect_args"] = {"timeout": SQLITE_TIMEOUT_S}
    else:
        kwargs["connect_args"] = {"connect_timeout": 5} if url.startswith("postgresql") else {}
    try:
        engine = create_engine(url, **kwargs)
    except Exception as e:  # noqa: BLE001 - ArgumentError, a missing driver: one line naming the URL
        raise RecordsError(f"database {shown_url(url)}: not a usable URL ({e})") from e
    if url.startswith("sqlite"):
        @event.listens_for(engine, "connect")
        def _fk(dbapi_connection, _record):  # SQLite checks foreign keys only when asked, per connection
            dbapi_connection.execute("PRAGMA foreign_keys = ON")
    records = Records(engine, url, pending)
    try:
        migrate(engine)
    except (OperationalError, DBAPIError) as e:
        engine.dispose()
        raise DatabaseUnavailable(f"database {shown_url(url)}: {_why(e)}") from e
    records.flush_pending()
    return records


def _check_new_name(s: Session, name: str) -> None:
    """``Records.check_new_name`` in the session ``s``: the name taken, or like an existing user's."""
    key = name_key(name)
    for other in s.scalars(select(User.name).order_by(User.name)):
        if other == name:
            raise RecordsError(f"user {name!r}: the name is taken")
        if name_key(other) == key:
            raise RecordsError(f"user {name!r}: looks like the existing user {other!r} (the names differ only by "
                               "case, Unicode form (NFKC) or spaces); choose a name of its own")


class Records:
    """The records: users, tokens, exercises, sessions, scores, audit (each method one transaction).

    Every database failure that is not the caller's (locked, full, gone) raises :class:`DatabaseUnavailable`.
    """

    def __init__(self, engine: Engine, url: str, pending: Path | None = None):
        self.engine, self.url = engine, url
        self._session = sessionmaker(engine, expire_on_commit=False)
        self.pending_dir = pending or pending_dir_for(url)

    def close(self) -> None:
        self.engine.dispose()

    # -- plumbing ------------------------------------------------------------------------------------------------
    def _run(self, fn):
        try:
            with self._session.begin() as s:
                return fn(s)
        except IntegrityError:
            raise
        except (OperationalError, DBAPIError) as e:
            raise DatabaseUnavailable(f"database {shown_url(self.url)}: {_why(e)}") from e

    # -- users ---------------------------------------------------------------------------------------------------
    def user(self, name: str) -> User:
        """The user ``name``. Raises RecordsError: no such user."""
        u = self._run(lambda s: s.scalar(select(User).where(User.name == name)))
        if u is None:
            raise RecordsError(f"user {name!r}: no such user")
        return u

    def find_user(self, name: str) -> User | None:
        return self._run(lambda s: s.scalar(select(User).where(User.name == name)))

    def users(self) -> list[User]:
        return self._run(lambda s: list(s.scalars(select(User).order_by(User.name))))

    def user_count(self) -> int:
        return len(self.users())

    def check_new_name(self, name: str) -> None:
        """Refuse ``name`` for a new user: one :func:`~training.records.models.check_user_name` refuses, one taken,
        or one that looks like an existing user's (the same :func:`~training.records.models.name_key`: differing
        only by case, Unicode compatibility form or whitespace), naming that user (``RecordsError``)."""
        check_user_name(name)
        self._run(lambda s: _check_new_name(s, name))

    def add_user(self, name: str, role: str, password_hash: str, expert: str | None = None) -> User:
        """Add a user; ``expert``: a student's expert, by name.

        Raises:
            RecordsError: a name :func:`~training.records.models.check_user_name` refuses, a role not among ROLES, a
                name taken or one like an existing user's (:meth:`check_new_name`), an expert for a user who is not
                a student, an expert unknown or who is not one. A name taken, or one like it, by another process
                between the check and the commit (the database's unique ``users.name_key`` refuses it) is refused
                in the same words, naming that user.
        """
        check_user_name(name)
        if role not in ROLES:
            raise RecordsError(f"role {role!r}: must be one of {', '.join(ROLES)}")
        expert_id = None
        if expert is not None:
            if role != "student":
                raise RecordsError(f"--expert {expert}: only a student has an expert, not {_a(role)}")
            e = self.find_user(expert)
            if e is None:
                raise RecordsError(f"--expert {expert}: no such user")
            if e.role != "expert":
                raise RecordsError(f"--expert {expert}: is {_a(e.role)}, not an expert")
            expert_id = e.id

        def add(s: Session) -> User:
            _check_new_name(s, name)  # in the transaction that adds it
            u = User(name=name, role=role, password_hash=password_hash, expert_id=expert_id, created=now())
            s.add(u)
            s.flush()
            return u

        try:
            return self._run(add)
        except IntegrityError as e:  # added since the check, by another process: users.name (taken), users.name_key
            why = (str(e.orig).strip().splitlines() or [type(e.orig).__name__])[0]
        self._run(lambda s: _check_new_name(s, name))  # the user it is like, named as the check names them
        if expert is not None and self.find_user(expert) is None:
            raise RecordsError(f"--expert {expert}: no such user")
        raise RecordsError(f"user {name!r}: not added: the records refused it ({why})")

    def set_password(self, name: str, password_hash: str) -> None:
        def change(s: Session) -> None:
            u = s.scalar(select(User).where(User.name == name))
            if u is None:
                raise RecordsError(f"user {name!r}: no such user")
            u.password_hash = password_hash
            s.query(LoginToken).filter(LoginToken.user_id == u.id).delete()  # a new password ends every login

        self._run(change)

    def delete_user(self, name: str, with_records: bool = False) -> tuple[int, int]:
        """Delete the user ``name``; ``with_records``: their recorded sessions and scores go too (the database
        deletes them with the user). How many sessions and scores went, ``(sessions, scores)``.

        Raises:
            RecordsError: no such user; an expert who still has students (named: :meth:`set_expert` gives them
                another first); a user with recorded sessions, without ``with_records`` (a training record is not lost
                by a delete that did not ask for it).
        """
        def delete(s: Session) -> tuple[int, int]:
            u = s.scalar(select(User).where(User.name == name))
            if u is None:
                raise RecordsError(f"user {name!r}: no such user")
            students = list(s.scalars(select(User.name).where(User.expert_id == u.id).order_by(User.name)))
            if students:  # they would be left with no expert, and no one told
                shown = ", ".join(students[:10]) + (f" and {len(students) - 10} more" if len(students) > 10 else "")
                raise RecordsError(f"user delete {name}: {name} is the expert of {len(students)} student(s) ({shown}); "
                                   "give each another expert first: ocusim user expert STUDENT EXPERT (or --none)")
            ids = select(SessionRecord.id).where(SessionRecord.user_id == u.id)
            sessions = s.scalar(select(func.count()).select_from(ids.subquery()))
            scores = s.scalar(select(func.count(Score.id)).where(Score.session_id.in_(ids)))
            if sessions and not with_records:
                raise RecordsError(f"user delete {name}: {name} has {sessions} recorded session(s) with {scores} "
                                   "score(s); --with-records deletes them too")
            s.delete(u)
            return sessions, scores

        return self._run(delete)

    def set_expert(self, student: str, expert: str | None) -> str | None:
        """Make ``expert`` (None: nobody) the expert of the student ``student``; the name of their expert before
        (None: they had none).

        Raises:
            RecordsError: no such user, or one who is not a student; an expert unknown or who is not one.
        """
        def change(s: Session) -> str | None:
            u = s.scalar(select(User).where(User.name == student))
            if u is None:
                raise RecordsError(f"user {student!r}: no such user")
            if u.role != "student":
                raise RecordsError(f"user expert {student}: only a student has an expert, not {_a(u.role)}")
            e = None
            if expert is not None:
                e = s.scalar(select(User).where(User.name == expert))
                if e is None:
                    raise RecordsError(f"user expert {student} {expert}: {expert}: no such user")
                if e.role != "expert":
                    raise RecordsError(f"user expert {student} {expert}: {expert} is {_a(e.role)}, not an expert")
            before = None if u.expert_id is None else s.scalar(select(User.name).where(User.id == u.expert_id))
            u.expert_id = None if e is None else e.id
            return before

        return self._run(change)

    def students_of(self, expert: User) -> list[User]:
        return self._run(lambda s: list(s.scalars(select(User).where(User.expert_id == expert.id)
                                                  .order_by(User.name))))

    # -- tokens --------------------------------------------------------------------------------------------------
    def add_token(self, user: User, token_sha256: str, expires: datetime) -> None:
        self._run(lambda s: s.add(LoginToken(user_id=user.id, token_sha256=token_sha256, expires=expires)))

    def token_user(self, token_sha256: str) -> tuple[User, datetime] | None:
        def find(s: Session):
            row = s.execute(select(User, LoginToken.expires).join(LoginToken, LoginToken.user_id == User.id)
                            .where(LoginToken.token_sha256 == token_sha256)).first()
            return None if row is None else (row[0], row[1])

        return self._run(find)

    def drop_token(self, token_sha256: str) -> None:
        self._run(lambda s: s.query(LoginToken).filter(LoginToken.token_sha256 == token_sha256).delete())

    # -- exercises -----------------------------------------------------------------------------------------------
    def put_exercise(self, name: str, text: str, sha256: str, author: User) -> None:
        def put(s: Session) -> None:
            e = s.scalar(select(ExerciseRecord).where(ExerciseRecord.name == name))
            if e is None:
                s.add(ExerciseRecord(name=name, text=text, sha256=sha256, author_id=author.id, created=now()))
            else:
                e.text, e.sha256, e.author_id = text, sha256, author.id

        self._run(put)

    def exercise_texts(self) -> dict[str, str]:
        """Authored exercises: name -> TOML text."""
        return self._run(lambda s: {e.name: e.text for e in s.scalars(select(ExerciseRecord))})

    # -- sessions and scores -------------------------------------------------------------------------------------
    def add_session(self, user: User, path: Path, sha256: str, size: int, exercise: str, score: dict,
                    weights_sha256: str, recorded: datetime | None = None) -> SessionRecord:
        """Record a session file and its score (``score``: a ``training.scoring.ScoreResult.to_json()``).

        Raises:
            RecordsError: the same file (by SHA-256) is already recorded.
        """
        def add(s: Session) -> SessionRecord:
            rec = SessionRecord(user_id=user.id, exercise=exercise, path=str(Path(path).resolve()), sha256=sha256,
                                size=size, recorded=recorded or now())
            s.add(rec)
            s.flush()
            s.add(Score(session_id=rec.id, weights_sha256=weights_sha256, score=score["score"],
                        passed=score["passed"], categories=score["categories"], penalties=score["penalties"],
                        metrics=score["metrics"], computed=now()))
            return rec

        try:
            return self._run(add)
        except IntegrityError:
            raise RecordsError(f"{path}: this session file (SHA-256 {sha256[:12]}...) is already recorded") from None

    def sessions(self, users: list[User] | None = None) -> list[SessionRecord]:
        """Sessions of ``users`` (None: everyone's), oldest first, with their user and scores loaded."""
        from sqlalchemy.orm import selectinload

        def get(s: Session):
            q = select(SessionRecord).options(selectinload(SessionRecord.user), selectinload(SessionRecord.scores))
            if users is not None:
                q = q.where(SessionRecord.user_id.in_([u.id for u in users]))
            return list(s.scalars(q.order_by(SessionRecord.recorded, SessionRecord.id)))

        return self._run(get)

    def add_score(self, session_id: int, score: dict, weights_sha256: str) -> None:
        self._run(lambda s: s.add(Score(session_id=session_id, weights_sha256=weights_sha256, score=score["score"],
                                        passed=score["passed"], categories=score["categories"],
                                        penalties=score["penalties"], metrics=score["metrics"], computed=now())))

    # -- audit ---------------------------------------------------------------------------------------------------
    def audit(self, user: str | None, action: str, allowed: bool, detail: str) -> None:
        """Log an action or a refusal (a database that cannot take it is not a reason to hide the refusal)."""
        try:
            self._run(lambda s: s.add(Audit(t=now(), user=user, action=action, allowed=allowed, detail=detail)))
        except DatabaseUnavailable:
            pass

    def audit_log(self) -> list[Audit]:
        return self._run(lambda s: list(s.scalars(select(Audit).order_by(Audit.id))))

    # -- the pending queue ---------------------------------------------------------------------------------------
    def pending(self) -> list[Path]:
        return sorted(self.pending_dir.glob("*.json")) if self.pending_dir.is_dir() else []

    def flush_pending(self) -> int:
        """Add the pending sessions (each checked against its file's SHA-256 again); how many were added. An entry
        the database refuses for good (a user gone, already recorded) stays, renamed ``.refused``, with why."""
        from training.session_data import file_sha256

        added = 0
        for f in self.pending():
            entry = json.loads(f.read_text(encoding="utf-8"))
            try:
                path = Path(entry["path"])
                if not path.is_file() or file_sha256(path) != entry["sha256"]:
                    raise RecordsError(f"{path}: missing or changed since it was queued")
                self.add_session(self.user(entry["user"]), path, entry["sha256"], entry["size"], entry["exercise"],
                                 entry["score"], entry["weights_sha256"],
                                 datetime.fromisoformat(entry["recorded"]))
            except DatabaseUnavailable:
                raise
            except RecordsError as e:
                f.with_suffix(".refused").write_text(json.dumps({**entry, "refused": str(e)}), encoding="utf-8")
                f.unlink()
                continue
            f.unlink()
            added += 1
        return added
