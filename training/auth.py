"""Passwords and logins: argon2 hashes (argon2-cffi), login tokens, and the credential file.

``ocusim login`` checks the password, makes a random token, stores its SHA-256 in the records (never the token) and
writes the token with the user's name and the database's URL to ``$XDG_CONFIG_HOME/ocusim/login.json``
(``~/.config/ocusim/login.json``), permissions 0600. Every later command reads it (:func:`current_user`); a file
readable by others is refused, as is a token the records do not know or one that expired. A command given neither
``--db`` nor ``$OCUSIM_DB`` works on the records its login was made against (:func:`records_url`).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import stat
from datetime import UTC, datetime, timedelta
from pathlib import Path

from training.errors import LoginError

__all__ = ["LOGIN_DAYS", "MIN_PASSWORD", "check_password", "credential_path", "current_user", "hash_password",
           "logged_in", "login", "logout", "read_password", "records_url", "verify_password"]

LOGIN_DAYS = 7  # a login lasts a week (a training rotation's working week), then the password is asked again
MIN_PASSWORD = 8


def credential_path() -> Path:
    """``$XDG_CONFIG_HOME/ocusim/login.json`` (default ``~/.config/ocusim/login.json``)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "ocusim" / "login.json"


def check_password(password: str) -> None:
    """Refuse a password shorter than :data:`MIN_PASSWORD` characters (``LoginError``)."""
    if len(password) < MIN_PASSWORD:
        raise LoginError(f"password: at least {MIN_PASSWORD} characters")


def hash_password(password: str) -> str:
    """The argon2id hash of ``password`` (argon2-cffi's defaults, RFC 9106's second recommended option)."""
    from argon2 import PasswordHasher

    return PasswordHasher().hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    """Whether ``password`` matches ``password_hash``."""
    from argon2 import PasswordHasher
    from argon2.exceptions import InvalidHashError, VerificationError

    try:
        return PasswordHasher().verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def _sha(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def login(records, name: str, password: str) -> Path:
    """Check ``name``'s password and write the credential file; its path.

    Raises:
        RecordsError: a name no user can have (:func:`~training.records.models.check_user_name`).
        LoginError: an unknown user or a wrong password (the same message for both: a login does not tell which
            names exist), logged in the audit.
    """
    from training.records.models import check_user_name

    check_user_name(name)
    user = records.find_user(name)
    if user is None or not verify_password(user.password_hash, password):
        records.audit(name, "login", False, "unknown user or wrong password")
        raise LoginError(f"login {name}: unknown user or wrong password")
    token = secrets.token_urlsafe(32)
    records.add_token(user, _sha(token), datetime.now(UTC) + timedelta(days=LOGIN_DAYS))
    records.audit(name, "login", True, "")
    path = credential_path()
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump({"user": name, "token": token, "db": records.url}, f)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)
    return path


def _read_credentials(private: bool = True) -> dict:
    """The credential file's ``user``, ``token`` and ``db``; ``private``: refuse a file readable by others."""
    path = credential_path()
    if not path.is_file():
        raise LoginError(f"not logged in ({path} does not exist): run `ocusim login NAME`")
    mode = stat.S_IMODE(path.stat().st_mode)
    if private and mode & 0o077:
        raise LoginError(f"{path}: readable by others (mode {mode:o}); it must be 0600: log in again")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        return {"user": str(doc["user"]), "token": str(doc["token"]), "db": str(doc.get("db", ""))}
    except (ValueError, KeyError, TypeError) as e:
        raise LoginError(f"{path}: not a login file ({e}); log in again") from e


def current_user(records):
    """The logged-in user (``training.records.models.User``) from the credential file, checked against the records.

    Raises:
        LoginError: no login, a file readable by others, a token unknown to these records, or expired.
    """
    doc = _read_credentials()
    found = records.token_user(_sha(doc["token"]))
    if found is None or found[0].name != doc["user"]:
        from training.records.db import shown_url

        elsewhere = (f" (your login is for {shown_url(doc['db'])}: pass --db {shown_url(doc['db'])} or set OCUSIM_DB "
                     "to it)" if doc["db"] and doc["db"] != records.url else "")
        raise LoginError(f"the login of {doc['user']} is not known to the database {shown_url(records.url)}: log in "
                         f"again{elsewhere}")
    user, expires = found
    if expires.tzinfo is None:  # SQLite gives back naive times (stored as UTC)
        expires = expires.replace(tzinfo=UTC)
    if expires < datetime.now(UTC):
        raise LoginError(f"the login of {user.name} expired on {expires:%Y-%m-%d %H:%M} UTC: log in again")
    return user


def logout(db: str | None = None) -> str | None:
    """End the login: forget its token in the records it was made against (``db``, ``--db``, if given) and remove the
    credential file (also when the records cannot be reached: the token then lives on only in them). The name of
    the user logged out, None when nobody was (no credential file, or one that is not a login). Creates no database.

    Raises:
        DatabaseUnavailable: the records could not forget the token (the credential file is removed all the same).
    """
    from training.errors import DatabaseUnavailable
    from training.records.db import open_records, resolve_url, sqlite_file

    path = credential_path()
    if not path.is_file():
        return None
    try:  # a login readable by others is ended too, and most of all (its token may have been copied)
        doc = _read_credentials(private=False)
    except LoginError:  # not a login file: no token to revoke
        path.unlink(missing_ok=True)
        return None
    url = resolve_url(db or doc["db"] or None)
    file = sqlite_file(url)
    try:
        if file is None or file.exists():  # records that do not exist hold no token
            records = open_records(url, create=False)
            try:
                records.drop_token(_sha(doc["token"]))
                records.audit(doc["user"], "logout", True, "")
            finally:
                records.close()
    except DatabaseUnavailable as e:
        raise DatabaseUnavailable(f"{e}: logged out here, but the token of {doc['user']} stays valid in those "
                                  f"records until it expires ({LOGIN_DAYS} days after the login)") from e
    finally:
        path.unlink(missing_ok=True)
    return doc["user"]


def records_url(db: str | None = None) -> str:
    """The URL of the records a command works on: ``db`` (``--db``), else ``$OCUSIM_DB``, else those the current login
    was made against (the credential file's ``db``), else the default SQLite file
    (``training.records.db.resolve_url``)."""
    from training.records.db import resolve_url

    if db is None and not os.environ.get("OCUSIM_DB"):
        try:
            db = _read_credentials(private=False)["db"] or None
        except LoginError:
            pass
    return resolve_url(db)


def logged_in(db: str | None = None):
    """The records (:func:`records_url`: ``--db``, else ``$OCUSIM_DB``, else the login's, else the default SQLite
    file) and the logged-in user in them.

    Raises:
        DatabaseUnavailable: the database is locked, full or gone. LoginError: no valid login.
    """
    from training.records.db import missing_sqlite, open_records

    # the login first, and records that exist: a command that needs a login creates no database on its way to
    # saying there is none (an SQLite file does not hold a login before it exists)
    doc = _read_credentials()
    url = records_url(db)
    if (why := missing_sqlite(url)) is not None:
        raise LoginError(f"the login of {doc['user']} is not known to the database {url}: it {why}")
    records = open_records(url, create=False)
    try:
        return records, current_user(records)
    except BaseException:
        records.close()
        raise


def read_password(from_stdin: bool, prompt: str = "password: ") -> str:
    """A password from the first line of stdin (``--password-stdin``) or asked at the terminal (not echoed).

    Raises:
        LoginError: nothing on stdin; no terminal to ask at (getpass would read stdin, echoed); end of input at the
            prompt (Ctrl-D); a password that is not valid UTF-8 (its hash, and a login on another machine, need
            the same characters: bytes Python could only keep as surrogates are none).
    """
    import sys

    if from_stdin:
        try:
            line = sys.stdin.readline()
        except UnicodeDecodeError:  # a stdin decoded strictly
            raise LoginError("password: not valid UTF-8") from None
        if not line:
            raise LoginError("--password-stdin: nothing on stdin")
        return _utf8(line.rstrip("\r\n"))
    return _utf8(_ask(prompt))


def _utf8(password: str) -> str:
    """``password``, refused where it holds bytes that were not UTF-8 (decoded as lone surrogates)."""
    try:
        password.encode("utf-8")
    except UnicodeEncodeError:
        raise LoginError("password: not valid UTF-8") from None
    return password


def _ask(prompt: str) -> str:
    """A password asked at the terminal (``read_password``)."""
    import getpass
    import warnings

    with warnings.catch_warnings():
        # getpass warns and reads stdin, echoed, where there is no terminal: a password is not taken that way
        warnings.simplefilter("error", getpass.GetPassWarning)
        try:
            return getpass.getpass(prompt)
        except UnicodeDecodeError:
            raise LoginError("password: not valid UTF-8") from None
        except getpass.GetPassWarning:
            raise LoginError("no password given: no terminal to ask it at (pass it on stdin with --password-stdin)"
                             ) from None
        except EOFError:
            raise LoginError("no password given (end of input at the prompt)") from None
