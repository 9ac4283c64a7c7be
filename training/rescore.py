"""Re-scoring every recorded session after a change of weights, through Dask (``dask.distributed``): a
``LocalCluster`` on this machine by default, or a training centre's scheduler by address. Each task reads one session
file, checks its SHA-256 against the records and scores it with the exercise's current file; the results come back
in the sessions' order, equal to :func:`rescore_serial`'s."""

from __future__ import annotations

from dataclasses import dataclass

from training.errors import TamperedSession, TrainingError

__all__ = ["SAME_SCORE", "SCHEDULER_SCHEMES", "Rescored", "check_scheduler", "rescore", "rescore_one", "rescore_serial"]

SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")  # dask.distributed's comm protocols that reach a scheduler
SAME_SCORE = 1e-9  # points: a new score this close to the file's is the same (the scores are floats, 0..100)


@dataclass(frozen=True)
class Rescored:
    """One session's new score: its record's id, the score message (``ScoreResult.to_json()``) or the reason it could
    not be scored (``error``: a tampered or missing file), the weights' SHA-256, and the score the session file
    recorded at its end (``file_score``: its last ``/scores`` message's, None where it holds none)."""

    session_id: int
    score: dict | None
    error: str | None
    weights_sha256: str
    file_score: float | None = None

    @property
    def differs(self) -> bool:
        """Whether the new score differs from the one the session file recorded (expected after a change of the
        exercise's rules: information, not an error)."""
        return (self.score is not None and self.file_score is not None
                and abs(float(self.score["score"]) - self.file_score) > SAME_SCORE)


def rescore_one(session_id: int, path: str, sha256: str, exercise_text: str, exercise_source: str) -> Rescored:
    """Score one session file with the exercise ``exercise_text`` (a pure function of its arguments: what a worker
    runs)."""
    import hashlib

    from training.curriculum import parse_exercise
    from training.scoring import score_session
    from training.session_data import file_sha256, read_session

    weights = hashlib.sha256(exercise_text.encode()).hexdigest()
    try:
        actual = file_sha256(path)
    except OSError as e:
        return Rescored(session_id, None, f"{path}: cannot be read ({e.strerror or e})", weights)
    if actual != sha256:
        return Rescored(session_id, None, str(TamperedSession(f"{path}: SHA-256 {actual[:12]}... differs from the "
                                                              f"recorded {sha256[:12]}...: tampered, refused")),
                        weights)
    try:
        exercise = parse_exercise(exercise_text, exercise_source)
        session = read_session(path)
        last = session.scores[-1] if session.scores else None
        recorded = last.get("score") if isinstance(last, dict) else None
        recorded = float(recorded) if isinstance(recorded, int | float) and not isinstance(recorded, bool) else None
        return Rescored(session_id, score_session(exercise, session.data).to_json(), None, weights, recorded)
    except TrainingError as e:
        return Rescored(session_id, None, str(e), weights)


def check_scheduler(address: str) -> None:
    """Refuse a centre's Dask scheduler address that is not ``PROTOCOL://HOST:PORT`` (``tcp://10.0.0.5:8786``;
    ``HOST:PORT`` is taken as tcp), before any cluster is tried (``TrainingError`` naming ``--scheduler``)."""
    from urllib.parse import urlsplit

    form = "a Dask scheduler's address is tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786"
    if not address.strip():
        raise TrainingError(f"--scheduler {address!r}: empty ({form})")
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in SCHEDULER_SCHEMES:
        raise TrainingError(f"--scheduler {address}: unknown protocol {parts.scheme!r} (one of "
                            f"{', '.join(SCHEDULER_SCHEMES)}; {form})")
    try:
        port = parts.port
    except ValueError:
        port = -1
    if not parts.hostname or port == -1 or parts.path not in ("", "/") or parts.query or parts.fragment:
        raise TrainingError(f"--scheduler {address}: not HOST:PORT ({form})")
    if port is None:
        raise TrainingError(f"--scheduler {address}: no port ({form})")


def rescore_serial(jobs: list[tuple]) -> list[Rescored]:
    """:func:`rescore_one` over ``jobs`` (its argument tuples) in this process, in order."""
    return [rescore_one(*job) for job in jobs]


def rescore(jobs: list[tuple], scheduler: str | None = None, workers: int = 2, progress=None,
            timeout_s: float = 10.0) -> list[Rescored]:
    """:func:`rescore_one` over ``jobs`` on a Dask cluster: ``scheduler`` (an address, ``tcp://host:8786``) or a
    ``LocalCluster`` of ``workers`` processes made for the call; results in the jobs' order. ``timeout_s``: how long to
    try to reach the scheduler.

    Raises:
        TrainingError: the scheduler cannot be reached, or its address is not one (named; the command line checks it
            first with :func:`check_scheduler`).
    """
    from dask.distributed import Client, LocalCluster, as_completed

    if not jobs:
        return []
    cluster = None
    try:
        if scheduler is None:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=timeout_s)
            except (OSError, TimeoutError, ValueError) as e:
                raise TrainingError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({e})") from e
        with client:
            futures = client.map(rescore_one, *(list(column) for column in zip(*jobs, strict=True)), pure=False)
            if progress is not None:
                for n, _ in enumerate(as_completed(futures), 1):
                    progress(n, len(jobs))
            return client.gather(futures)
    finally:
        if cluster is not None:
            cluster.close()
