"""Accounts and logins through the real command line: deleting a user with records, names, a student's expert, the
password prompt with no password, logging out of the right records, the records a login names, rescore's scope and
scheduler, and the listings' one-line errors (a corrupt database, a closed stdout)."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
import termios
import time

import pytest

from training.auth import credential_path

PASSWORD = "password1"  # every user's, so that one argon2 hash serves all


@pytest.fixture(scope="module")
def password_hash():
    from training.auth import hash_password

    return hash_password(PASSWORD)


@pytest.fixture
def centre(user_env, password_hash, write_session):
    """``make(url)``: records at ``url`` with an admin (root), two experts (eve, tom) and a student of each (sam with
    eve, ann with tom), one recorded session each for sam and ann; the URL."""
    from training.curriculum import find_exercise
    from training.records import open_records, record_session
    from training.scoring import score_session
    from training.session_data import read_session

    def make(url: str) -> str:
        r = open_records(url)
        for name, role, expert in (("root", "admin", None), ("eve", "expert", None), ("tom", "expert", None),
                                   ("sam", "student", "eve"), ("ann", "student", "tom")):
            r.add_user(name, role, password_hash, expert)
        r.close()
        ex = find_exercise("navigation")
        for who in ("sam", "ann"):
            path = write_session(user_env / f"{who}.mcap",
                                 [(0.0, "exercise_start", {"exercise": "navigation", "targets": 4}),
                                  (1.0, "target_reached", {"target": 0,
                                                           "distance_mm": 0.1 if who == "sam" else 0.2}),
                                  (5.0, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0,
                                                         "targets_reached": 1})],
                                 [0.0, 1.0], [[0, 0, -11], [1, 0, -11]])
            record_session(url, who, path, "navigation", score_session(ex, read_session(path).data).to_json(), "w")
        return url

    return make


def login(cli, name, url):
    code, out, err = cli("login", name, "--db", url, "--password-stdin", stdin=PASSWORD + "\n")
    assert code == 0, err


def one_error(err: str) -> str:
    """The one line of an error, checked to be one ``ocusim: error:`` line."""
    assert err.startswith("ocusim: error: ") and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def ocusim(*argv, **kwargs) -> subprocess.CompletedProcess:
    """``python -m ocusim ARGV`` in a session of its own (no controlling terminal: getpass cannot open /dev/tty)."""
    if "stdout" not in kwargs:
        kwargs["capture_output"] = True
    return subprocess.run([sys.executable, "-m", "ocusim", *map(str, argv)], text=True, start_new_session=True,
                          timeout=120, **kwargs)


# -- 3: user delete keeps a training record unless told ------------------------------------------------------------
def test_delete_refuses_a_user_with_records(db_url, centre, cli):
    from training.records import open_records

    url = centre(db_url)
    login(cli, "root", url)
    code, out, err = cli("user", "delete", "sam", "--db", url)
    assert code == 1 and "sam has 1 recorded session(s) with 1 score(s); --with-records deletes them too" in \
        one_error(err)
    r = open_records(url)
    assert r.find_user("sam") is not None and len(r.sessions()) == 2
    code, out, err = cli("user", "delete", "sam", "--with-records", "--db", url)
    assert code == 0 and out == "deleted sam and their 1 recorded session(s) with 1 score(s) (the session files " \
        "stay on disk)\n", err
    assert r.find_user("sam") is None and [s.user.name for s in r.sessions()] == ["ann"]
    deletes = [(a.user, a.allowed, a.detail) for a in r.audit_log() if a.action == "user.delete"]
    assert deletes[0][:2] == ("root", False) and "1 recorded session(s)" in deletes[0][2]
    assert deletes[1] == ("root", True, "sam with 1 session(s), 1 score(s)")
    assert cli("user", "expert", "ann", "eve", "--db", url)[0] == 0  # tom's student moves first (test below)
    assert cli("user", "delete", "tom", "--db", url)[0] == 0  # no sessions of their own: no option needed
    r.close()


# -- an expert's students are never left without one, unsaid ---------------------------------------------------------
def test_delete_refuses_an_expert_who_has_students(db_url, centre, cli):
    """Deleting an expert who still has students is refused in one line naming them and how to move them (``user
    expert``); once moved (to another expert, or to none), the delete goes through and the students keep the expert
    they were given."""
    from training.records import open_records

    url = centre(db_url)
    login(cli, "root", url)
    assert cli("user", "add", "kim", "--role", "student", "--expert", "eve", "--db", url, "--password-stdin",
               stdin=PASSWORD + "\n")[0] == 0

    def experts() -> dict[str, str]:
        code, out, err = cli("user", "list", "--db", url)
        assert code == 0, err
        return {name: expert for name, _, expert in (line.split("\t") for line in out.splitlines())}

    assert {k for k, v in experts().items() if v == "eve"} == {"kim", "sam"}
    code, out, err = cli("user", "delete", "eve", "--db", url)
    assert code == 1 and out == "" and one_error(err) == (
        "ocusim: error: user delete eve: eve is the expert of 2 student(s) (kim, sam); give each another expert "
        "first: ocusim user expert STUDENT EXPERT (or --none)\n")
    assert experts() == {"root": "-", "eve": "-", "tom": "-", "sam": "eve", "ann": "tom", "kim": "eve"}  # unchanged
    r = open_records(url)
    refused = [a for a in r.audit_log() if a.action == "user.delete"][-1]
    assert (refused.user, refused.allowed) == ("root", False) and "(kim, sam)" in refused.detail
    code, out, err = cli("user", "expert", "sam", "tom", "--db", url)
    assert (code, out) == (0, "expert of sam: tom (was eve)\n"), err
    code, out, err = cli("user", "expert", "kim", "--none", "--db", url)
    assert (code, out) == (0, "expert of kim: none (was eve)\n"), err
    assert cli("user", "delete", "eve", "--db", url)[0] == 0
    assert experts() == {"root": "-", "tom": "-", "sam": "tom", "ann": "tom", "kim": "-"}
    assert r.user("sam").expert_id == r.user("tom").id and r.user("kim").expert_id is None
    assert [a.detail for a in r.audit_log() if a.action == "user.expert"] == ["sam: expert eve -> tom",
                                                                              "kim: expert eve -> -"]
    r.close()
    login(cli, "tom", url)  # tom's students now: ann and sam
    assert cli("user", "list", "--db", url)[1] == "ann\tstudent\ttom\nsam\tstudent\ttom\n"


def test_user_expert_is_refused_in_one_line(db_url, centre, cli):
    from training.errors import RecordsError
    from training.records import open_records

    url = centre(db_url)
    login(cli, "root", url)
    for argv, code, why in ((["sam"], 2, "user expert sam: name the new expert (ocusim user expert STUDENT EXPERT) "
                                         "or --none, not neither"),
                            (["sam", "tom", "--none"], 2, "or --none, not both"),
                            (["root", "tom"], 1, "user expert root: only a student has an expert, not an admin"),
                            (["sam", "root"], 1, "user expert sam root: root is an admin, not an expert"),
                            (["sam", "ann"], 1, "user expert sam ann: ann is a student, not an expert"),
                            (["sam", "nobody"], 1, "user expert sam nobody: nobody: no such user"),
                            (["nobody", "tom"], 1, "user 'nobody': no such user")):
        got, out, err = cli("user", "expert", *argv, "--db", url)
        assert got == code and out == "" and why in one_error(err), (argv, err)
    login(cli, "eve", url)
    got, _, err = cli("user", "expert", "sam", "tom", "--db", url)
    assert got == 1 and "user eve (expert): may not change the expert of sam (allowed: admin)" in one_error(err)
    r = open_records(url)
    assert r.user("sam").expert_id == r.user("eve").id  # nothing changed
    with pytest.raises(RecordsError, match=r"eve is the expert of 1 student\(s\) \(sam\)"):
        r.delete_user("eve", with_records=True)
    assert r.set_expert("sam", None) == "eve" and r.delete_user("eve") == (0, 0)
    r.close()


def test_delete_help_names_the_option(cli, capsys):
    with pytest.raises(SystemExit):
        cli("user", "delete", "--help")
    assert "--with-records" in capsys.readouterr().out


def test_records_delete_user_needs_with_records(tmp_path, user_env, centre):
    from training.errors import RecordsError
    from training.records import open_records

    r = open_records(centre(f"sqlite:///{tmp_path / 'r.sqlite'}"))
    with pytest.raises(RecordsError, match="ann has 1 recorded session"):
        r.delete_user("ann")
    assert r.delete_user("ann", with_records=True) == (1, 1) and r.delete_user("tom") == (0, 0)
    r.close()


# -- 5: logout revokes the token where it was issued, creates nothing ----------------------------------------------
def test_logout_uses_the_login_s_records(db_url, centre, cli, user_env):
    import hashlib

    from training.records import open_records

    url = centre(db_url)
    login(cli, "eve", url)
    token = json.loads(credential_path().read_text())["token"]
    sha = hashlib.sha256(token.encode()).hexdigest()
    r = open_records(url)
    assert r.token_user(sha) is not None
    code, out, err = cli("login", "--logout")  # no --db, no OCUSIM_DB: the login file's records
    assert (code, out) == (0, "logged out eve\n"), err
    assert r.token_user(sha) is None and not credential_path().exists()
    assert [a.user for a in r.audit_log() if a.action == "logout"] == ["eve"]
    r.close()
    assert not (user_env / "data").exists()  # no default database made on the way
    assert cli("login", "--logout")[:2] == (0, "not logged in\n")


def test_logout_of_records_that_are_gone(tmp_path, centre, cli, user_env):
    url = centre(f"sqlite:///{tmp_path / 'r.sqlite'}")
    login(cli, "eve", url)
    (tmp_path / "r.sqlite").unlink()
    assert cli("login", "--logout")[:2] == (0, "logged out eve\n")
    assert not (tmp_path / "r.sqlite").exists() and not (user_env / "data").exists()


def test_logout_takes_no_name(cli):
    code, _, err = cli("login", "eve", "--logout")
    assert code == 2 and "login --logout: takes no NAME" in one_error(err)


# -- 6: rescore covers what the actor may see ------------------------------------------------------------------------
def test_an_expert_rescores_their_students_only(db_url, centre, cli):
    from training.records import open_records

    url = centre(db_url)
    r = open_records(url)
    ids = {s.user.name: s.id for s in r.sessions()}
    login(cli, "eve", url)
    code, out, err = cli("rescore", "--serial", "--json", "--db", url)
    assert code == 0, err
    assert list(json.loads(out)["scores"]) == [str(ids["sam"])]
    assert {s.user.name: len(s.scores) for s in r.sessions()} == {"sam": 2, "ann": 1}
    code, out, _ = cli("rescore", "--serial", "--db", url)
    assert out == "rescored 1 of 1 session\n"
    login(cli, "root", url)
    code, out, _ = cli("rescore", "--serial", "--json", "--db", url)
    assert code == 0 and sorted(json.loads(out)["scores"]) == sorted(str(i) for i in ids.values())
    r.close()


def test_visible_users(tmp_path, centre):
    from training.records import open_records
    from training.roles import visible_users

    r = open_records(centre(f"sqlite:///{tmp_path / 'r.sqlite'}"))
    assert visible_users(r, r.user("root")) is None
    assert [u.name for u in visible_users(r, r.user("eve"))] == ["eve", "sam"]
    assert [u.name for u in visible_users(r, r.user("ann"))] == ["ann"]
    r.close()


# -- 8: user names ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "rule"), [
    ("", "user name '': empty"),
    (" root", "user name ' root': begins or ends with a space"),
    ("root ", "begins or ends with a space"),
    ("a\nroot\tadmin\t-", "holds a control character (U+000A)"),
    ("a\tb", "holds a control character (U+0009)"),
    ("a b", "only letters, digits and . _ - @, beginning with a letter or a digit"),
    (".x", "beginning with a letter or a digit"),
    ("x" * 65, "user name of 65 characters: longer than 64"),
])
def test_user_names_are_checked(tmp_path, centre, cli, name, rule):
    from training.errors import RecordsError
    from training.records import open_records

    url = centre(f"sqlite:///{tmp_path / 'r.sqlite'}")
    login(cli, "root", url)
    code, _, err = cli("user", "add", name, "--role", "student", "--db", url, "--password-stdin",
                       stdin=PASSWORD + "\n")
    assert code == 2 and rule in one_error(err) and err.startswith("ocusim: error: user add: user name ")
    code, _, err = cli("login", name, "--db", url, "--password-stdin", stdin=PASSWORD + "\n")
    assert code == 2 and rule in one_error(err)
    code, out, _ = cli("user", "list", "--db", url)
    assert [line.split("\t")[0] for line in out.splitlines()] == ["ann", "eve", "root", "sam", "tom"]
    r = open_records(url)
    with pytest.raises(RecordsError, match="user name"):
        r.add_user(name, "student", "h")
    r.close()


@pytest.mark.parametrize(("existing", "new"), [
    ("alice", "Alice"), ("alice", "ALICE"), ("Alice", "alice"),
    ("alice", "\uff41lice"),  # a fullwidth a: NFKC's a
    ("alice", "\uff21\uff2c\uff29\uff23\uff25"),  # ALICE in fullwidth
    ("fiona", "\ufb01ona"),  # the fi ligature
    ("ward2", "Ward\uff12"),  # a fullwidth 2
])
def test_a_name_like_an_existing_user_s_is_refused(db_url, centre, cli, existing, new):
    """A new name that differs from an existing one only by case or Unicode compatibility form (NFKC) is refused in
    one line naming the user it looks like; nothing is added."""
    import unicodedata

    from training.errors import RecordsError
    from training.records import open_records

    assert new != existing and unicodedata.normalize("NFKC", new).casefold() == existing.casefold()
    url = centre(db_url)
    login(cli, "root", url)
    assert cli("user", "add", existing, "--role", "student", "--db", url, "--password-stdin",
               stdin=PASSWORD + "\n")[0] == 0
    code, out, err = cli("user", "add", new, "--role", "expert", "--db", url, "--password-stdin",
                         stdin=PASSWORD + "\n")
    assert code == 1 and out == "" and one_error(err) == (
        f"ocusim: error: user {new!r}: looks like the existing user {existing!r} (the names differ only by case, "
        "Unicode form (NFKC) or spaces); choose a name of its own\n")
    code, out, _ = cli("user", "list", "--db", url)
    assert [line.split("\t")[0] for line in out.splitlines()] == sorted(["ann", "eve", "root", "sam", "tom", existing])
    r = open_records(url)
    with pytest.raises(RecordsError, match=f"looks like the existing user {existing!r}"):
        r.add_user(new, "student", "h")
    assert r.find_user(new) is None
    assert [(a.user, a.allowed) for a in r.audit_log() if a.action == "user.add"][-1] == ("root", False)
    r.close()


@pytest.mark.parametrize("name", ["alice ", " alice", "al ice", "alice\u3000"])
def test_a_name_like_another_but_for_spaces_is_refused(tmp_path, centre, cli, name):
    url = centre(f"sqlite:///{tmp_path / 'r.sqlite'}")
    login(cli, "root", url)
    assert cli("user", "add", "alice", "--role", "student", "--db", url, "--password-stdin",
               stdin=PASSWORD + "\n")[0] == 0
    code, _, err = cli("user", "add", name, "--role", "student", "--db", url, "--password-stdin",
                       stdin=PASSWORD + "\n")
    assert code == 2 and one_error(err).startswith(f"ocusim: error: user add: user name {name!r}: ")


def test_no_login_through_a_lookalike_name(db_url, centre, cli, password_hash):
    """A login is by the exact name: a lookalike of a user's name (case, NFKC) with that user's password logs no one
    in, also in records that hold two lookalike users from before they were refused (each logs in as themself
    only)."""
    from sqlalchemy.orm import Session

    from training.auth import hash_password
    from training.records import open_records
    from training.records.models import User

    url = centre(db_url)
    r = open_records(url)
    with Session(r.engine) as s, s.begin():  # records from before: two users told apart by case only
        s.add(User(name="Alice", role="student", password_hash=hash_password("alicepass1"),
                   created=r.user("root").created))
    r.add_user("bob", "student", password_hash)
    for name, password in (("ALICE", "alicepass1"), ("\uff21lice", "alicepass1"), ("BOB", PASSWORD),
                           ("\uff42ob", PASSWORD), ("Alice", PASSWORD)):
        credential_path().unlink(missing_ok=True)
        code, out, err = cli("login", name, "--db", url, "--password-stdin", stdin=password + "\n")
        assert code == 1 and out == "" and one_error(err) == (f"ocusim: error: login {name}: unknown user or wrong "
                                                              "password\n"), (name, err)
        assert not credential_path().exists()
    code, out, err = cli("login", "Alice", "--db", url, "--password-stdin", stdin="alicepass1\n")
    assert code == 0 and json.loads(credential_path().read_text())["user"] == "Alice", err
    r.close()


def test_good_names_pass(tmp_path, centre, cli):
    url = centre(f"sqlite:///{tmp_path / 'r.sqlite'}")
    login(cli, "root", url)
    for name in ("josé.müller", "a_b-c@ward3", "x" * 64):
        code, out, err = cli("user", "add", name, "--role", "student", "--db", url, "--password-stdin",
                             stdin=PASSWORD + "\n")
        assert code == 0 and out == f"added student {name}\n", err


# -- 9: only a student has an expert, and it is one ------------------------------------------------------------------
def test_only_a_student_takes_an_expert(db_url, centre, cli):
    from training.errors import RecordsError
    from training.records import open_records

    url = centre(db_url)
    login(cli, "root", url)
    for role, article in (("expert", "an expert"), ("admin", "an admin")):
        code, _, err = cli("user", "add", "bob", "--role", role, "--expert", "eve", "--db", url, "--password-stdin",
                           stdin=PASSWORD + "\n")
        assert code == 2 and f"--expert is for a student only (--role student), not {article}" in one_error(err)
    code, _, err = cli("user", "add", "bob", "--role", "student", "--expert", "root", "--db", url,
                       "--password-stdin", stdin=PASSWORD + "\n")
    assert code == 1 and "--expert root: is an admin, not an expert" in one_error(err)
    code, _, err = cli("user", "add", "bob", "--role", "student", "--expert", "nobody", "--db", url,
                       "--password-stdin", stdin=PASSWORD + "\n")
    assert code == 1 and "--expert nobody: no such user" in one_error(err)
    r = open_records(url)
    assert r.find_user("bob") is None
    with pytest.raises(RecordsError, match="--expert eve: only a student has an expert, not an expert"):
        r.add_user("bob", "expert", "h", expert="eve")
    r.close()
    login(cli, "eve", url)
    assert cli("user", "list", "--db", url)[1] == "sam\tstudent\teve\n"


# -- 10: no password at the prompt -----------------------------------------------------------------------------------
@pytest.fixture
def on_disk(tmp_path, centre):
    """The centre in an SQLite file, and the environment for a subprocess."""
    return centre(f"sqlite:///{tmp_path / 'r.sqlite'}")


@pytest.mark.parametrize("argv", [["login", "sam"], ["user", "passwd"]])
def test_no_password_from_dev_null(on_disk, cli, argv):
    login(cli, "root", on_disk)
    with open(os.devnull) as null:
        p = ocusim(*argv, "--db", on_disk, stdin=null)
    assert p.returncode == 1 and p.stdout == ""
    assert one_error(p.stderr) == "ocusim: error: no password given: no terminal to ask it at (pass it on stdin " \
        "with --password-stdin)\n"


def test_user_add_without_a_password(on_disk, cli):
    login(cli, "root", on_disk)
    with open(os.devnull) as null:
        p = ocusim("user", "add", "zed", "--role", "student", "--db", on_disk, stdin=null)
    assert p.returncode == 1 and "no password given" in one_error(p.stderr)


@pytest.mark.parametrize("argv", [["user", "add", "sp4", "--role", "student"], ["login", "sam"], ["user", "passwd"]])
def test_a_password_that_is_not_utf8(on_disk, cli, argv):
    """Bytes on --password-stdin that are not UTF-8 (Latin-1 é): one line, the commands' error exit, nothing changed."""
    from training.records import open_records

    login(cli, "root", on_disk)
    r = open_records(on_disk)
    before = {u.name: u.password_hash for u in r.users()}
    r.close()
    p = subprocess.run([sys.executable, "-m", "ocusim", *argv, "--db", on_disk, "--password-stdin"],
                       input=b"p\xe9ssw0rd1\n", capture_output=True, timeout=120, start_new_session=True)
    assert p.returncode == 1 and p.stdout == b""
    assert one_error(p.stderr.decode()) == "ocusim: error: password: not valid UTF-8\n"
    r = open_records(on_disk)
    assert {u.name: u.password_hash for u in r.users()} == before
    r.close()


def _in_a_terminal(argv: list[str], keys: bytes) -> tuple[int, str]:
    """Run ocusim with a pseudo-terminal as its controlling terminal and stdio; ``keys`` typed at the password
    prompt. Its exit code and what the terminal showed."""
    main_fd, sub_fd = os.openpty()

    def controlling():
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    p = subprocess.Popen([sys.executable, "-m", "ocusim", *argv], stdin=sub_fd, stdout=sub_fd, stderr=sub_fd,
                         start_new_session=True, preexec_fn=controlling)
    os.close(sub_fd)
    shown, t0 = b"", time.monotonic()
    while b"password" not in shown and time.monotonic() - t0 < 60:
        shown += os.read(main_fd, 1024)
    time.sleep(0.2)  # echo off before the key
    os.write(main_fd, keys)
    try:
        while chunk := os.read(main_fd, 4096):
            shown += chunk
    except OSError:  # EIO: the terminal's last user is gone
        pass
    os.close(main_fd)
    return p.wait(timeout=60), shown.decode(errors="replace")


def test_end_of_input_at_the_prompt(on_disk):
    code, shown = _in_a_terminal(["login", "sam", "--db", on_disk], b"\x04")  # Ctrl-D
    assert code == 1 and "Traceback" not in shown and "EOFError" not in shown
    assert shown.endswith("ocusim: error: no password given (end of input at the prompt)\r\n"), shown


def test_a_password_typed_at_the_prompt(on_disk):
    code, shown = _in_a_terminal(["login", "sam", "--db", on_disk], PASSWORD.encode() + b"\n")
    assert code == 0 and "logged in as sam" in shown and PASSWORD not in shown, shown


# -- 11: the scheduler's address -------------------------------------------------------------------------------------
@pytest.mark.parametrize(("address", "why"), [("tcp://127.0.0.1", "no port"), ("nonsense", "no port"),
                                             ("", "empty"), ("http://h:1", "unknown protocol 'http'"),
                                             ("tcp://h:99999", "not HOST:PORT"), ("tcp://h:1/x", "not HOST:PORT")])
def test_a_scheduler_address_that_is_not_one(on_disk, cli, address, why):
    login(cli, "root", on_disk)
    code, out, err = cli("rescore", "--scheduler", address, "--db", on_disk)
    assert code == 2 and out == "" and one_error(err).startswith("ocusim: error: --scheduler ") and why in err
    assert "tcp://HOST:PORT" in err


def test_scheduler_addresses_that_are():
    from training.rescore import check_scheduler

    for address in ("tcp://10.0.0.5:8786", "10.0.0.5:8786", "tls://host.example:8786", "tcp://[::1]:8786"):
        check_scheduler(address)


# -- 12, 13: the records a login names -------------------------------------------------------------------------------
def test_login_to_records_that_do_not_exist(on_disk, cli, tmp_path, user_env):
    typo = tmp_path / "typo" / "recs.db"
    code, _, err = cli("login", "root", "--db", typo, "--password-stdin", stdin=PASSWORD + "\n")
    assert code == 1 and f"database sqlite:///{typo}: does not exist" in one_error(err)
    assert not typo.parent.exists()
    code, _, err = cli("login", "root", "--password-stdin", stdin=PASSWORD + "\n")  # the default: none yet
    assert code == 1 and "does not exist" in one_error(err) and not (user_env / "data").exists()


def test_commands_use_the_records_of_the_login(on_disk, cli, tmp_path, user_env, monkeypatch, write_session):
    from training.records import open_records, record_session

    login(cli, "root", on_disk)  # neither --db nor OCUSIM_DB from here on
    code, out, err = cli("user", "list")
    assert code == 0 and "root\tadmin\t-" in out, err
    assert cli("exercise", "list")[0] == 0
    code, out, err = cli("user", "add", "zed", "--role", "student", "--password-stdin", stdin=PASSWORD + "\n")
    assert code == 0, err
    path = write_session(tmp_path / "z.mcap", [(0.0, "exercise_start", {"exercise": "navigation", "targets": 4})])
    record_session(None, "zed", path, "navigation", {"score": 1.0, "passed": False, "categories": {},
                                                      "penalties": [], "metrics": {}}, "w")  # as `ocusim run` does
    r = open_records(on_disk)
    assert r.find_user("zed") is not None and "zed" in [s.user.name for s in r.sessions()]
    r.close()
    assert not (user_env / "data").exists()
    # $OCUSIM_DB still comes first, and a login for other records says which
    other = tmp_path / "other.sqlite"
    open_records(f"sqlite:///{other}").close()
    monkeypatch.setenv("OCUSIM_DB", str(other))
    code, _, err = cli("user", "list")
    assert code == 1 and f"your login is for {on_disk}: pass --db {on_disk} or set OCUSIM_DB to it" in one_error(err)


# -- 15: one-line errors -----------------------------------------------------------------------------------------------
def test_a_corrupt_database(on_disk, cli, tmp_path):
    login(cli, "root", on_disk)
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"this is not SQLite" * 100)
    code, _, err = cli("user", "list", "--db", bad)
    assert code == 1 and err == f"ocusim: error: database sqlite:///{bad}: corrupt or not a database (file is not " \
        "a database)\n"
    good = (tmp_path / "r.sqlite").read_bytes()
    (tmp_path / "broken.sqlite").write_bytes(good[:4096] + b"\x00" * 100 + good[4196:])
    code, _, err = cli("user", "list", "--db", tmp_path / "broken.sqlite")
    assert code == 1 and "corrupt or not a database" in one_error(err)


def test_exercise_files_named_with_their_article(on_disk, cli, tmp_path):
    login(cli, "root", on_disk)
    code, _, err = cli("exercise", "check", tmp_path)
    assert code == 1 and err == f"ocusim: error: {tmp_path}: a folder, not an exercise file (TOML)\n"
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe")
    code, _, err = cli("exercise", "check", tmp_path / "bin.toml")
    assert code == 1 and "not a text file (an exercise file is TOML)" in one_error(err)
    code, _, err = cli("exercise", "check", tmp_path / "none.toml")
    assert code == 1 and err == f"ocusim: error: {tmp_path / 'none.toml'}: no such exercise file\n"


@pytest.mark.parametrize("argv", [["exercise", "list"], ["exercise", "show", "navigation"], ["user", "list"]])
def test_a_listing_into_a_closed_pipe(on_disk, cli, argv):
    login(cli, "root", on_disk)
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the first line (`| head -0`)
    try:
        p = ocusim(*argv, "--db", on_disk, stdout=write_end, stderr=subprocess.PIPE)
    finally:
        os.close(write_end)
    assert p.returncode == 1 and p.stderr == ""


def test_a_database_that_is_a_folder(on_disk, cli, tmp_path):
    login(cli, "root", on_disk)
    folder = tmp_path / "records.d"
    folder.mkdir()
    code, _, err = cli("user", "list", "--db", folder)
    assert code == 1 and one_error(err) == (f"ocusim: error: database sqlite:///{folder}: {folder} is a folder, not "
                                            f"an SQLite file (name a file, e.g. {folder / 'records.sqlite'})\n")
    assert list(folder.iterdir()) == []


@pytest.mark.parametrize("extra", [["--workers", "3"], ["--scheduler", "tcp://127.0.0.1:8786"], ["--workers", "2"]])
def test_rescore_serial_refuses_the_cluster_s_options(on_disk, cli, extra):
    login(cli, "root", on_disk)
    code, out, err = cli("rescore", "--serial", *extra, "--db", on_disk)
    assert code == 2 and out == "" and one_error(err) == (f"ocusim: error: {extra[0]}: not with --serial (which "
                                                          "scores in this process, without Dask)\n")
    assert cli("rescore", "--serial", "--db", on_disk)[0] == 0


def test_a_refused_first_user_leaves_no_database(user_env, cli, tmp_path):
    fresh = tmp_path / "new" / "fresh.db"
    code, _, err = cli("user", "add", "s1", "--role", "student", "--password-stdin", "--db", fresh,
                       stdin=PASSWORD + "\n")
    assert code == 1 and "the first user must be an admin (--role admin)" in one_error(err)
    assert not fresh.exists() and not fresh.parent.exists()
    code, _, err = cli("user", "add", "a1", "--role", "admin", "--password-stdin", "--db", fresh, stdin="short\n")
    assert code == 1 and "password: at least 8 characters" in one_error(err) and not fresh.parent.exists()
    code, out, err = cli("user", "add", "a1", "--role", "admin", "--password-stdin", "--db", fresh,
                         stdin=PASSWORD + "\n")
    assert code == 0 and fresh.is_file(), err
