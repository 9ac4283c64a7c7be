"""The role check of every command for every role, through the real command line (``ocusim.cli.main``): what an
admin, an expert and a student may do, the refusals in one line, each logged in the audit."""

from __future__ import annotations

import json
import os
import stat

import pytest

from training.curriculum import CURRICULUM_DIR

PASSWORDS = {"root": "rootpass1", "eve": "evepass12", "ed": "edpass123", "sam": "sampass12", "sue": "suepass12"}


@pytest.fixture(scope="module")
def centre(tmp_path_factory, write_session):
    """Records with an admin (root), two experts (eve, ed) and a student of each (sam with eve, sue with ed), one
    recorded session each for sam and sue; the user's folders private to this module (made once: every password
    hash is an argon2 computation, a good part of a second on a loaded machine)."""
    tmp_path = tmp_path_factory.mktemp("centre")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
        mp.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
        mp.delenv("OCUSIM_DB", raising=False)
        records = _centre(tmp_path, write_session, mp)
        yield records
        records.close()


def _centre(tmp_path, write_session, mp):
    import io
    import sys

    from ocusim.cli import main
    from training.records import open_records, record_session
    from training.scoring import score_session
    from training.session_data import read_session

    def cli(*argv, stdin=""):
        mp.setattr(sys, "stdin", io.StringIO(stdin))
        return (main([str(a) for a in argv]),)

    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    for name, role, expert in (("eve", "expert", None), ("ed", "expert", None), ("sam", "student", "eve"),
                               ("sue", "student", "ed")):
        extra = ["--expert", expert] if expert else []
        code = cli("user", "add", name, "--role", role, *extra, "--password-stdin", stdin=PASSWORDS[name] + "\n")[0]
        assert code == 0
    from training.curriculum import find_exercise

    ex = find_exercise("navigation")
    for who in ("sam", "sue"):
        path = write_session(tmp_path / f"{who}.mcap",
                             [(0.0, "exercise_start", {"exercise": "navigation", "targets": 4}),
                              (1.0, "target_reached", {"target": 0, "distance_mm": 0.1 if who == "sam" else 0.2}),
                              (5.0, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0,
                                                     "targets_reached": 1})], [0.0, 1.0], [[0, 0, -11], [1, 0, -11]])
        score = score_session(ex, read_session(path).data).to_json()
        record_session(None, who, path, "navigation", score, "w")
    return open_records()


def as_user(cli, name):
    code, _, err = cli("login", name, "--password-stdin", stdin=PASSWORDS[name] + "\n")
    assert code == 0, err


# (argv, who may) for every command; {out} is a fresh folder
MATRIX = [
    (["user", "add", "new1", "--role", "student", "--password-stdin"], {"admin"}),
    (["user", "list"], {"admin", "expert"}),
    (["user", "passwd", "--password-stdin"], {"admin", "expert", "student"}),
    (["user", "passwd", "sue", "--password-stdin"], {"admin"}),
    (["exercise", "list"], {"admin", "expert", "student"}),
    (["exercise", "show", "navigation"], {"admin", "expert", "student"}),
    (["exercise", "check", str(CURRICULUM_DIR / "02_forceps.toml")], {"admin", "expert"}),
    (["exercise", "add", str(CURRICULUM_DIR / "02_forceps.toml")], {"admin", "expert"}),
    (["report", "--out", "{out}"], {"admin", "expert", "student"}),
    # the actors: root, eve (expert) and sam (student): sam is eve's student and himself; sue is neither
    (["report", "sam", "--out", "{out}"], {"admin", "expert", "student"}),
    (["report", "sue", "--out", "{out}"], {"admin"}),  # sue is ed's student, not eve's
    (["rescore", "--serial"], {"admin", "expert"}),
    (["user", "delete", "new1"], {"admin"}),
]
ACTORS = {"admin": "root", "expert": "eve", "student": "sam"}


@pytest.mark.parametrize("role", ["admin", "expert", "student"])
def test_every_command_checks_the_role(centre, cli, tmp_path, role):
    """Each command as each role: allowed ones succeed, the others are refused in one line and logged."""
    actor = ACTORS[role]
    def refused():
        return sum(not a.allowed and a.action != "login" for a in centre.audit_log())

    refused_before = refused()
    refusals = 0
    as_user(cli, actor)
    for i, (argv, allowed) in enumerate(MATRIX):
        argv = [a.replace("{out}", str(tmp_path / f"out{i}")) for a in argv]
        own_password = argv[:2] == ["user", "passwd"] and argv[2].startswith("--")
        code, out, err = cli(*argv, stdin="changed-pass1\n" if "passwd" in argv else "newpass123\n")
        if role in allowed:
            assert code == 0, (argv, err)
        else:
            refusals += 1
            assert code == 1, (argv, out, err)
            assert err.startswith(f"ocusim: error: user {actor} ({role}): ") and len(err.splitlines()) == 1, err
        if own_password:  # a new password ends every login of the user: the old one no longer logs in
            code, _, err = cli("login", actor, "--password-stdin", stdin=PASSWORDS[actor] + "\n")
            assert code == 1 and "wrong password" in err
            assert cli("login", actor, "--password-stdin", stdin="changed-pass1\n")[0] == 0
            PASSWORDS[actor] = "changed-pass1"
    assert refused() - refused_before == refusals


def test_what_each_role_sees(centre, cli, tmp_path):
    as_user(cli, "eve")
    code, out, _ = cli("user", "list")
    assert code == 0 and [line.split("\t")[0] for line in out.strip().splitlines()] == ["sam"]
    as_user(cli, "root")
    code, out, _ = cli("user", "list")
    assert [line.split("\t")[0] for line in out.strip().splitlines()] == ["ed", "eve", "root", "sam", "sue"]
    # an expert's own report covers their students; a student's, their own sessions only
    as_user(cli, "eve")
    assert cli("report", "--out", tmp_path / "r1")[0] == 0
    html = (tmp_path / "r1" / "index.html").read_text()
    assert 'data-user="sam"' in html and 'data-user="sue"' not in html
    as_user(cli, "sam")
    code, _, err = cli("report", "sue", "--out", tmp_path / "r2")
    assert code == 1 and err == "ocusim: error: user sam (student): may see only their own sessions, not sue's\n"
    assert not (tmp_path / "r2").exists()


def test_logins_refused(centre, cli, tmp_path):
    from training.auth import credential_path

    code, _, err = cli("login", "sam", "--password-stdin", stdin="wrong-password\n")
    assert code == 1 and err == "ocusim: error: login sam: unknown user or wrong password\n"
    code, _, err = cli("login", "nobody", "--password-stdin", stdin="whatever1\n")
    assert code == 1 and err == "ocusim: error: login nobody: unknown user or wrong password\n"
    assert [(a.user, a.allowed) for a in centre.audit_log() if a.action == "login"][-2:] == [("sam", False),
                                                                                           ("nobody", False)]
    as_user(cli, "sam")
    path = credential_path()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    os.chmod(path, 0o644)
    code, _, err = cli("exercise", "list")
    assert code == 1 and "readable by others (mode 644); it must be 0600" in err
    as_user(cli, "sam")
    doc = json.loads(path.read_text())
    doc["token"] = "forged"
    path.write_text(json.dumps(doc))
    os.chmod(path, 0o600)
    code, _, err = cli("exercise", "list")
    assert code == 1 and "the login of sam is not known to the database" in err
    assert cli("login", "--logout")[0] == 0
    code, _, err = cli("report", "--out", tmp_path / "r")
    assert code == 1 and "not logged in" in err and "ocusim login NAME" in err
    # a second admin-less bootstrap is refused: the records are not empty
    code, _, err = cli("user", "add", "x", "--role", "admin", "--password-stdin", stdin="xpass1234\n")
    assert code == 1 and "not logged in" in err
    # the first user of empty records must be an admin
    code, _, err = cli("user", "add", "y", "--role", "student", "--db", tmp_path / "empty.sqlite",
                       "--password-stdin", stdin="ypass1234\n")
    assert code == 1 and "the first user must be an admin" in err


def test_a_command_that_needs_a_login_creates_no_database(centre, cli, tmp_path):
    # A login names its records; an SQLite file that does not exist holds none, and is not created on the way to
    # saying so (a typo in --db made an empty database before). Nobody logged in: refused before any database too.
    new = tmp_path / "new" / "records.db"
    as_user(cli, "sam")
    for argv in (["exercise", "list"], ["report", "--out", tmp_path / "r"],
                 ["run", "--exercise", "navigation", "--maneuver", "navigate", "--no-render", "--duration", "0.1",
                  "--session", tmp_path / "s.mcap"]):
        code, _, err = cli(*argv, "--db", new)
        assert code == 1 and f"the login of sam is not known to the database sqlite:///{new}: it does not exist" \
            in err and f"ocusim user add NAME --role admin --db {new}" in err, (argv, err)
        assert not new.parent.exists() and not (tmp_path / "s.mcap").exists()
    assert cli("exercise", "list")[0] == 0  # the records logged into are still there
    assert cli("login", "--logout")[0] == 0
    code, _, err = cli("run", "--exercise", "navigation", "--maneuver", "navigate", "--no-render", "--duration", "0.1",
                       "--db", new)
    assert code == 1 and "not logged in" in err and not new.parent.exists()


def test_passwords_are_argon2_hashes(centre):
    from training.auth import verify_password

    u = centre.user("sam")
    assert u.password_hash.startswith("$argon2id$") and PASSWORDS["sam"] not in u.password_hash
    assert verify_password(u.password_hash, PASSWORDS["sam"]) and not verify_password(u.password_hash, "sampass13")
