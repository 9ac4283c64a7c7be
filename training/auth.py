"""Passwords and logins: argon2 hashes (argon2-cffi), login tokens, and the credential file.

``ocusim login`` checks the password, makes a random token, stores its SHA-256 in the records (never the token) and
writes the token with the user's name and the database's URL to ``$XDG_CONFIG_HOME/ocusim/login.json``
(``~/.config/ocusim/login.json``), permissions 0600. Every later command reads it (:func:`current_user`); a file
readable by others is refused, as is a token the records do not know or one that expired.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import stat
from datetime import UTC, datetime, timedelta
from pathlib import Path

from training.errors import LoginError, RecordsError

__all__ = ["LOGIN_DAYS", "MIN_PASSWORD", "check_password", "credential_path", "current_user", "hash_password",
           "logged_in", "login", "logout", "read_password", "verify_password"]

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
        LoginError: an unknown user or a wrong password (the same message for both: a login does not tell which
            names exist), logged in the audit.
    """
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


def _read_credentials() -> dict:
    path = credential_path()
    if not path.is_file():
        raise LoginError(f"not logged in ({path} does not exist): run `ocusim login NAME`")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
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
        raise LoginError(f"the login of {doc['user']} is not known to the database {records.url}: log in again")
    user, expires = found
    if expires.tzinfo is None:  # SQLite gives back naive times (stored as UTC)
        expires = expires.replace(tzinfo=UTC)
    if expires < datetime.now(UTC):
        raise LoginError(f"the login of {user.name} expired on {expires:%Y-%m-%d %H:%M} UTC: log in again")
    return user


def logout(records) -> None:
    """End the login: forget its token in the records and remove the credential file."""
    try:
        doc = _read_credentials()
    except LoginError:
        return
    try:
        records.drop_token(_sha(doc["token"]))
    except RecordsError:
        pass
    credential_path().unlink(missing_ok=True)


def logged_in(db: str | None = None):
    """The records (``--db``, else ``$OCUSIM_DB``, else the default SQLite file) and the logged-in user in them.

    Raises:
        DatabaseUnavailable: the database is locked, full or gone. LoginError: no valid login.
    """
    from training.records.db import open_records, resolve_url, sqlite_file

    # the login first, and records that exist: a command that needs a login creates no database on its way to
    # saying there is none (an SQLite file does not hold a login before it exists)
    doc = _read_credentials()
    url = resolve_url(db)
    path = sqlite_file(url)
    if path is not None and not path.exists():
        raise LoginError(f"the login of {doc['user']} is not known to the database {url}: it does not exist "
                         f"(a new one has its first user added with `ocusim user add NAME --role admin --db {path}`)")
    records = open_records(db)
    try:
        return records, current_user(records)
    except BaseException:
        records.close()
        raise


def read_password(from_stdin: bool, prompt: str = "password: ") -> str:
    """A password from the first line of stdin (``--password-stdin``) or asked at the terminal (not echoed)."""
    import sys

    if from_stdin:
        line = sys.stdin.readline()
        if not line:
            raise LoginError("--password-stdin: nothing on stdin")
        return line.rstrip("\r\n")
    import getpass

    return getpass.getpass(prompt)
