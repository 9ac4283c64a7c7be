"""The records on SQLite and on a real PostgreSQL server: the schema from the Alembic migrations, users and sessions,
SHA-256 of session files (a tampered file refused), and a database that is locked, full or gone: a clear error, the
session kept on disk and in the pending queue, added when the database answers again."""

from __future__ import annotations

import sqlite3

import pytest
from sqlalchemy import inspect

from training.errors import DatabaseUnavailable, RecordsError
from training.records import open_records, record_session

SCORE = {"exercise": "navigation", "score": 71.5, "passed": True, "categories": {"efficiency": {"points": 20.0}},
         "penalties": [{"complication": "retina touched", "points": 5.0}], "metrics": {"task_time_s": 3.0}}


def _session(write_session, path, n=1):
    return write_session(path, [(0.0, "exercise_start", {"exercise": "navigation", "targets": 4}),
                                (float(n), "target_reached", {"target": 0, "distance_mm": 0.1}),
                                (5.0, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0,
                                                       "targets_reached": 1})],
                         [0.0, 1.0], [[0, 0, -11], [n, 0, -11]])


def test_schema_users_sessions(db_url, tmp_path, user_env, write_session):
    from alembic.runtime.migration import MigrationContext

    r = open_records(db_url)
    with r.engine.connect() as c:
        assert MigrationContext.configure(c).get_current_revision() == "0002"
    assert set(inspect(r.engine).get_table_names()) >= {"users", "login_tokens", "exercises", "sessions", "scores",
                                                        "audit", "alembic_version"}
    r.add_user("eve", "expert", "h1")
    sam = r.add_user("sam", "student", "h2", expert="eve")
    with pytest.raises(RecordsError, match="user 'sam': the name is taken"):
        r.add_user("sam", "student", "h3")
    with pytest.raises(RecordsError, match="--expert sam: is a student, not an expert"):
        r.add_user("tom", "student", "h3", expert="sam")
    with pytest.raises(RecordsError, match="role 'nurse': must be one of admin, expert, student"):
        r.add_user("tom", "nurse", "h3")
    path = _session(write_session, tmp_path / "a.mcap")
    sid = record_session(db_url, "sam", path, "navigation", SCORE, "w1")
    with pytest.raises(RecordsError, match="already recorded"):
        record_session(db_url, "sam", path, "navigation", SCORE, "w1")
    from training.session_data import file_sha256

    [s] = r.sessions([sam])
    assert (s.id, s.sha256, s.size, s.user.name) == (sid, file_sha256(path), path.stat().st_size, "sam")
    assert s.scores[0].score == 71.5 and s.scores[0].categories == SCORE["categories"]
    assert r.students_of(r.user("eve"))[0].name == "sam"
    r.close()
    # opening again migrates nothing and keeps everything
    r = open_records(db_url)
    assert [u.name for u in r.users()] == ["eve", "sam"]
    with pytest.raises(RecordsError, match="sam has 1 recorded session"):
        r.delete_user("sam")  # a training record is not lost by a delete that did not ask for it
    assert r.delete_user("sam", with_records=True) == (1, 1)
    assert r.sessions() == []  # a user's sessions go with them (ON DELETE CASCADE)
    r.close()


def test_a_tampered_session_file_is_refused(db_url, tmp_path, user_env, write_session, cli):
    from training.auth import hash_password

    r = open_records(db_url)
    r.add_user("root", "admin", hash_password("rootpass1"))
    r.add_user("sam", "student", "x")
    paths = [_session(write_session, tmp_path / f"s{i}.mcap", i + 1) for i in range(2)]
    for p in paths:
        from training.curriculum import find_exercise
        from training.scoring import score_session
        from training.session_data import read_session

        record_session(db_url, "sam", p, "navigation",
                       score_session(find_exercise("navigation"), read_session(p).data).to_json(), "w")
    data = bytearray(paths[1].read_bytes())
    data[len(data) // 2] ^= 0x01
    paths[1].write_bytes(bytes(data))
    assert cli("login", "root", "--db", db_url, "--password-stdin", stdin="rootpass1\n")[0] == 0
    code, out, err = cli("rescore", "--serial", "--db", db_url)
    assert code == 1
    assert f"{paths[1]}: SHA-256 " in err and "differs from the recorded" in err and "tampered, refused" in err
    assert "rescored 1 of 2 sessions" in out
    s0, s1 = r.sessions()
    assert len(s0.scores) == 2 and len(s1.scores) == 1  # the tampered one keeps its old score only
    [logged] = [a for a in r.audit_log() if a.action == "rescore" and not a.allowed]
    assert logged.user == "root" and str(paths[1]) in logged.detail and "tampered" in logged.detail
    r.close()


def test_sqlite_locked_then_back(tmp_path, user_env, write_session):
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    r = open_records(url)
    r.add_user("sam", "student", "x")
    path = _session(write_session, tmp_path / "a.mcap")
    blocker = sqlite3.connect(tmp_path / "r.sqlite", timeout=0)
    blocker.execute("BEGIN EXCLUSIVE")
    with pytest.raises(DatabaseUnavailable) as e:
        record_session(url, "sam", path, "navigation", SCORE, "w")
    msg = str(e.value)
    assert msg.startswith(f"database {url}: locked (database is locked); the session {path} is kept on disk and "
                          "waits in ") and "\n" not in msg
    assert len(r.pending()) == 1 and path.exists()
    blocker.rollback()
    blocker.close()
    r2 = open_records(url)  # any opening adds what waits
    assert r2.pending() == [] and [s.sha256 for s in r2.sessions()] == [__import__(
        "training.session_data", fromlist=["x"]).file_sha256(path)]
    r.close()
    r2.close()


def test_sqlite_full(tmp_path, user_env, write_session):
    from sqlalchemy import event

    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    r = open_records(url)
    r.add_user("sam", "student", "x")
    pages = r.engine.connect().exec_driver_sql("PRAGMA page_count").scalar()
    r.engine.dispose()

    @event.listens_for(r.engine, "connect")
    def _cap(dbapi_connection, _):  # the file may not grow: SQLite's own "database or disk is full"
        dbapi_connection.execute(f"PRAGMA max_page_count = {pages}")

    path = _session(write_session, tmp_path / "a.mcap")
    big = {**SCORE, "metrics": {f"m{i}": float(i) for i in range(5000)}}
    with pytest.raises(DatabaseUnavailable, match=r"^database .*: full \(database or disk is full\); the session "):
        record_session(url, "sam", path, "navigation", big, "w", records=r)
    assert len(r.pending()) == 1
    r.close()
    r2 = open_records(url)  # room again (a fresh engine, no cap): the pending session is added
    assert len(r2.sessions()) == 1 and r2.pending() == []
    r2.close()


def test_postgres_gone_then_back(tmp_path, user_env, write_session, postgres_server):
    from sqlalchemy import create_engine, text

    admin = create_engine(postgres_server.format(db="postgres"), isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text('CREATE DATABASE "gone_then_back"'))
    admin.dispose()
    url = postgres_server.format(db="gone_then_back")
    r = open_records(url)
    r.add_user("sam", "student", "x")
    r.close()
    path = _session(write_session, tmp_path / "a.mcap")
    missing = url.replace("gone_then_back", "no_such_database")
    with pytest.raises(DatabaseUnavailable) as e:
        record_session(missing, "sam", path, "navigation", SCORE, "w")
    assert str(e.value).startswith("database postgresql+psycopg://postgres@/no_such_database") and "unreachable" in \
        str(e.value) and "waits in" in str(e.value)
    r = open_records(url)
    assert len(r.sessions()) == 1 and r.pending() == []
    r.close()


def test_default_location_and_urls(user_env, monkeypatch, tmp_path):
    from training.records import default_url, resolve_url

    assert default_url() == f"sqlite:///{tmp_path / 'data' / 'ocusim' / 'records.sqlite'}"
    assert resolve_url(None) == default_url()
    monkeypatch.setenv("OCUSIM_DB", "sqlite:///elsewhere.sqlite")
    assert resolve_url(None) == "sqlite:///elsewhere.sqlite"
    assert resolve_url("my.sqlite") == f"sqlite:///{(tmp_path / 'x').parent.cwd() / 'my.sqlite'}"
    monkeypatch.delenv("OCUSIM_DB")
    r = open_records()
    assert (tmp_path / "data" / "ocusim" / "records.sqlite").is_file()
    r.close()
    with pytest.raises(RecordsError, match="database nosuch://x: not a usable URL"):
        open_records("nosuch://x")
