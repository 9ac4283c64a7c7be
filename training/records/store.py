"""Recording a scored session: the file's SHA-256 and size with its score, or, when the database is locked, full or
gone, an entry in the pending queue (the session file keeps the record on disk) and a clear error."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

from training.errors import DatabaseUnavailable
from training.records.db import open_records, pending_dir_for, queue_pending

__all__ = ["record_session"]


def record_session(url: str | None, user: str, path: Path, exercise: str, score: dict, weights_sha256: str,
                   records=None) -> int:
    """Record the session file ``path`` of ``user`` with its ``score`` (a ``/scores`` message); its record's id.
    ``url`` None: the records a logged-in command works on (``training.auth.records_url``: ``$OCUSIM_DB``, else
    those of the login, else the default), so that a run records where its login was checked.

    Raises:
        DatabaseUnavailable: the database did not take it; the message says where the pending entry waits (it is
            added when the database answers again: ``Records.flush_pending``, run by every command that opens it).
        RecordsError: an unknown user, a file already recorded.
    """
    from training.session_data import file_sha256

    path = Path(path)
    sha, size = file_sha256(path), path.stat().st_size
    recorded = datetime.now(UTC)
    from training.auth import records_url

    url = records_url(url) if records is None else records.url
    try:
        own = records is None
        records = records or open_records(url)
        try:
            return records.add_session(records.user(user), path, sha, size, exercise, score, weights_sha256,
                                       recorded).id
        finally:
            if own:
                records.close()
    except DatabaseUnavailable as e:
        entry = {"user": user, "path": str(path.resolve()), "exercise": exercise, "sha256": sha, "size": size,
                 "score": score, "weights_sha256": weights_sha256, "recorded": recorded.isoformat()}
        queued = queue_pending(pending_dir_for(url), entry)
        raise DatabaseUnavailable(f"{e}; the session {path} is kept on disk and waits in {queued}, to be recorded "
                                  "when the database answers again") from e
