"""The users' name keys in the database (``users.name_key``, unique; migration 0002): filled by the model, refusing a
lookalike that got past the check (two processes adding at the same moment: a real race on PostgreSQL) in the
check's own one line, and the upgrade of records from before, lookalike users in them included (all kept, named in
a note and the audit), in one transaction."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import create_engine, event, inspect, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from training.errors import RecordsError
from training.records import db, migrate, open_records
from training.records.models import User, name_key

LIKE = ("(the names differ only by case, Unicode form (NFKC) or spaces); choose a name of its own")


def _like(new: str, existing: str) -> str:
    return f"user {new!r}: looks like the existing user {existing!r} {LIKE}"


def _revision(engine) -> str:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as c:
        return MigrationContext.configure(c).get_current_revision()


def _keys(engine) -> dict[str, str]:
    with engine.connect() as c:
        return dict(c.execute(text("SELECT name, name_key FROM users")).all())


def test_the_key_is_filled_and_unique_in_the_database(db_url, user_env):
    r = open_records(db_url)
    assert _revision(r.engine) == "0002"
    [col] = [c for c in inspect(r.engine).get_columns("users") if c["name"] == "name_key"]
    assert col["nullable"] is False
    assert {(i["name"], tuple(i["column_names"]), bool(i["unique"])) for i in inspect(r.engine).get_indexes("users")
            } >= {("ix_users_name_key", ("name_key",), True)}
    u = r.add_user("Jos\u00e9.M\u00fcller", "admin", "h")
    assert u.name_key == "jos\u00e9.m\u00fcller" == name_key(u.name)
    with r.engine.begin() as c:  # an insert that names no key gets the name's (the column's default)
        c.execute(User.__table__.insert().values(name="\uff22ob", role="student", password_hash="h",
                                                 created=u.created))
    assert _keys(r.engine) == {"Jos\u00e9.M\u00fcller": "jos\u00e9.m\u00fcller", "\uff22ob": "bob"}
    # past the records' check, the database itself refuses a lookalike
    for lookalike in ("BOB", "JOS\u00c9.M\u00dcLLER", "jose\u0301.mu\u0308ller"):
        with pytest.raises(IntegrityError), Session(r.engine) as s, s.begin():
            s.add(User(name=lookalike, role="student", password_hash="h", created=u.created))
    with pytest.raises(IntegrityError), r.engine.begin() as c:
        c.execute(User.__table__.insert().values(name="bOb", role="student", password_hash="h", created=u.created))
    assert sorted(_keys(r.engine)) == ["Jos\u00e9.M\u00fcller", "\uff22ob"]
    with Session(r.engine) as s, s.begin():  # a name changed through the model takes its key with it
        s.scalar(select(User).where(User.name == "\uff22ob")).name = "Robert"
    assert _keys(r.engine)["Robert"] == "robert"
    r.close()


def _skipping_checks(monkeypatch, n: int) -> list[int]:
    """The next ``n`` checks of a new name pass unchecked, as when the lookalike was added by another process that
    had not committed yet; the calls counted."""
    real, calls = db._check_new_name, []

    def check(s, name):
        calls.append(1)
        if len(calls) > n:
            real(s, name)

    monkeypatch.setattr(db, "_check_new_name", check)
    return calls


@pytest.mark.parametrize(("existing", "new"), [("alice", "\uff21LICE"), ("alice", "alice"), ("Ward2", "ward\uff12")])
def test_a_lookalike_past_the_check_is_refused_in_the_check_s_words(db_url, user_env, monkeypatch, existing, new):
    r = open_records(db_url)
    r.add_user(existing, "admin", "h")
    calls = _skipping_checks(monkeypatch, 1)
    with pytest.raises(RecordsError) as e:
        r.add_user(new, "student", "h")
    assert str(e.value) == (f"user {new!r}: the name is taken" if new == existing else _like(new, existing))
    assert e.value.__cause__ is None and e.value.__context__ is None and len(calls) == 2  # no IntegrityError shown
    assert [u.name for u in r.users()] == [existing]
    r.add_user("bob", "student", "h")  # the records go on
    r.close()


def test_the_command_line_says_it_in_one_line(tmp_path, user_env, cli, monkeypatch):
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    assert cli("user", "add", "root", "--role", "admin", "--db", url, "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--db", url, "--password-stdin", stdin="rootpass1\n")[0] == 0
    _skipping_checks(monkeypatch, 2)  # the check before the password and the one in the adding transaction
    code, out, err = cli("user", "add", "ROOT", "--role", "student", "--db", url, "--password-stdin",
                         stdin="password1\n")
    assert (code, out, err) == (1, "", f"ocusim: error: {_like('ROOT', 'root')}\n")


@pytest.mark.parametrize(("first", "second"), [("alice", "ALICE"), ("alice", "\uff41lice"), ("alice", "alice")])
def test_two_processes_adding_lookalikes_at_once_on_postgresql(postgres_server, user_env, monkeypatch, first, second):
    """A real race: A has inserted its user and holds its transaction open; B's check then passes (it cannot see A's
    row), B inserts, A commits. Exactly one gets in; B gets the one-line refusal naming A's user."""
    import uuid

    admin = create_engine(postgres_server.format(db="postgres"), isolation_level="AUTOCOMMIT")
    dbname = f"race_{uuid.uuid4().hex[:12]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{dbname}"'))
    admin.dispose()
    url = postgres_server.format(db=dbname)
    ra, rb = open_records(url), open_records(url)  # two engines: two connections, two transactions
    a_inserted, b_checked, a_committing = threading.Event(), threading.Event(), threading.Event()
    real = db._check_new_name

    def check(s, name):
        real(s, name)
        if threading.current_thread().name == "B":
            b_checked.set()

    monkeypatch.setattr(db, "_check_new_name", check)

    @event.listens_for(ra._session, "before_commit")
    def hold(_s):  # A's row is in, uncommitted, until B's check has passed
        a_inserted.set()
        assert b_checked.wait(20), "B's check did not pass while A's transaction was open"
        time.sleep(0.3)  # B goes on to its insert, which waits on A's row in the unique index
        a_committing.set()

    results: dict[str, object] = {}

    def add(who, records, name, after=None):
        if after is not None:
            assert after.wait(20)
        try:
            results[who] = records.add_user(name, "student", "h").name
        except Exception as e:  # noqa: BLE001 - the test looks at what it was
            results[who] = e

    ta = threading.Thread(target=add, args=("A", ra, first), name="A")
    tb = threading.Thread(target=add, args=("B", rb, second, a_inserted), name="B")
    ta.start()
    tb.start()
    ta.join(30)
    tb.join(30)
    assert results["A"] == first and b_checked.is_set() and a_committing.is_set()
    assert isinstance(results["B"], RecordsError), results["B"]
    assert str(results["B"]) == (f"user {second!r}: the name is taken" if first == second else _like(second, first))
    assert _keys(ra.engine) == {first: name_key(first)}
    ra.close()
    rb.close()


def _old_records(url: str) -> None:
    """Records made before 0002: users from before the lookalike check (``alice``, ``Alice``, ``ａlice``; ``Bob``,
    ``bob``), a student with an expert, sessions with scores, logins, an exercise authored by one of them."""
    engine = create_engine(url)
    migrate(engine, "0001")
    t = "2026-01-01 00:00:00+00:00"
    from training.auth import hash_password

    pw = hash_password("password1")
    users = [(1, "root", "admin", None), (2, "eve", "expert", None), (3, "sam", "student", 2),
             (4, "alice", "student", 2), (5, "Alice", "expert", None), (6, "\uff41lice", "student", 5),
             (7, "Bob", "student", None), (8, "bob", "student", None)]
    with engine.begin() as c:
        for uid, name, role, expert in users:
            c.execute(text("INSERT INTO users (id, name, role, password_hash, expert_id, created) "
                           "VALUES (:i, :n, :r, :p, :e, :t)"), {"i": uid, "n": name, "r": role, "p": pw, "e": expert,
                                                               "t": t})
        for sid, uid in ((1, 5), (2, 6), (3, 3)):
            c.execute(text("INSERT INTO sessions (id, user_id, exercise, path, sha256, size, recorded) "
                           "VALUES (:i, :u, 'navigation', '/s.mcap', :h, 10, :t)"), {"i": sid, "u": uid,
                                                                                     "h": f"{sid:064x}", "t": t})
            c.execute(text("INSERT INTO scores (session_id, weights_sha256, score, passed, categories, penalties, "
                           "metrics, computed) VALUES (:s, 'w', 70.0, true, '{}', '[]', '{}', :t)"), {"s": sid, "t": t})
        c.execute(text("INSERT INTO login_tokens (user_id, token_sha256, expires) VALUES (5, :h, :t)"),
                  {"h": "a" * 64, "t": "2099-01-01 00:00:00+00:00"})
        c.execute(text("INSERT INTO exercises (name, text, sha256, author_id, created) VALUES ('x', '', 'h', 5, :t)"),
                  {"t": t})
        if url.startswith("postgresql"):
            c.execute(text("SELECT setval('users_id_seq', 8)"))
    engine.dispose()


def _counts(engine) -> dict:
    with engine.connect() as c:
        return {t: c.execute(text(f"SELECT count(*) FROM {t}")).scalar() for t in
                ("users", "sessions", "scores", "login_tokens", "exercises")} | {
            "users_rows": c.execute(text("SELECT id, name, role, expert_id FROM users ORDER BY id")).all(),
            "session_users": c.execute(text("SELECT id, user_id FROM sessions ORDER BY id")).all(),
            "author": c.execute(text("SELECT author_id FROM exercises")).scalar()}


def test_upgrading_records_with_lookalike_users_keeps_them_all(db_url, user_env, capsys, cli):
    _old_records(db_url)
    engine = create_engine(db_url)
    before = _counts(engine)
    capsys.readouterr()
    r = open_records(db_url)  # migrated, on SQLite with the foreign keys on
    err = capsys.readouterr().err
    note = ("ocusim: note: records upgraded (users' name keys): users {} look alike (the names differ only by case, "
            "Unicode form (NFKC) or spaces), from before the records refused that: all kept, each logging in by their "
            "exact name; a new name like theirs is refused")
    assert err.splitlines() == [note.format("'alice', 'Alice', '\uff41lice'"), note.format("'Bob', 'bob'")]
    assert _revision(r.engine) == "0002" and _counts(engine) == before  # nobody, no session, no login lost
    assert _keys(r.engine) == {"root": "root", "eve": "eve", "sam": "sam", "alice": "alice", "Alice": "alice#5",
                               "\uff41lice": "alice#6", "Bob": "bob", "bob": "bob#8"}
    assert [(a.user, a.action, a.allowed, f"ocusim: note: records upgraded (users' name keys): {a.detail}")
            for a in r.audit_log()] == [(None, "records.migrate", True, line) for line in err.splitlines()]
    with pytest.raises(RecordsError) as e:
        r.add_user("ALICE", "student", "h")
    assert str(e.value) == _like("ALICE", "Alice")  # the first of them in name order, as the check goes
    with pytest.raises(RecordsError, match="looks like the existing user 'Bob'"):
        r.add_user("\uff42ob", "student", "h")
    assert r.add_user("carol", "student", "h").name_key == "carol"
    for name in ("Alice", "\uff41lice"):  # each logs in as themself
        code, _, err = cli("login", name, "--db", db_url, "--password-stdin", stdin="password1\n")
        assert code == 0, err
    r.close()
    r = open_records(db_url)  # opening again migrates nothing and says nothing
    assert capsys.readouterr().err == "" and [a.action for a in r.audit_log()].count("records.migrate") == 2
    r.close()
    engine.dispose()


def test_upgrading_with_no_lookalikes_says_nothing(db_url, user_env, capsys):
    engine = create_engine(db_url)
    migrate(engine, "0001")
    with engine.begin() as c:
        c.execute(text("INSERT INTO users (name, role, password_hash, created) VALUES "
                       "('root', 'admin', 'h', '2026-01-01 00:00:00+00:00')"))
    capsys.readouterr()
    r = open_records(db_url)
    assert capsys.readouterr().err == "" and _keys(r.engine) == {"root": "root"} and r.audit_log() == []
    r.close()
    engine.dispose()


def test_a_failed_upgrade_leaves_the_records_as_they_were(db_url, user_env, monkeypatch):
    """The upgrade is one transaction, also on SQLite: failing after the column was added, it leaves schema 0001
    and the next opening upgrades."""
    import unicodedata

    _old_records(db_url)
    engine = create_engine(db_url)
    before = _counts(engine)

    def fails(form, text):
        raise RuntimeError("the key of a name failed")

    monkeypatch.setattr(unicodedata, "normalize", fails)  # the migration's own name_key (frozen in it) calls it
    with pytest.raises(RuntimeError, match="the key of a name failed"):
        open_records(db_url)
    monkeypatch.undo()
    assert _revision(engine) == "0001" and _counts(engine) == before
    assert "name_key" not in {c["name"] for c in inspect(engine).get_columns("users")}
    r = open_records(db_url)
    assert _revision(r.engine) == "0002" and _keys(r.engine)["Alice"] == "alice#5"
    r.close()
    engine.dispose()


def test_the_migration_s_frozen_key_is_the_model_s():
    """0002 holds its own copy of ``name_key`` (a migration's result must not change with later code): while the
    model's is unchanged, the two agree, lookalikes and all."""
    import importlib.util

    path = db.MIGRATIONS / "versions" / "0002_user_name_key.py"
    spec = importlib.util.spec_from_file_location("migration_0002", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name in ("alice", "Alice", "ＡＬＩＣＥ", "ﬁona", "Straße", "STRASSE", "josé", "jose\u0301", "Müller", "ǅemal",
                 "a.b-c@d", "İstanbul", "ΣΊΣΥΦΟΣ"):
        assert mod.name_key(name) == name_key(name), name
