"""Tracking beside the physics: the tracker in a process of its own, a fixed number of exposures behind the loop.

:class:`PipelinedTracker` has the tracker's ``track(frame, t, spots)``: it hands the exposures to a worker process
(``tracking.Tracker`` there, the same exposures in the same order) in blocks of :attr:`PipelinedTracker.block`, which
the worker tracks together through the batched path (``Tracker.track_many``: a block's triangulation vectorised, its
steady frames matched by their images' motion, any frame that needs care tracked alone), and returns the worker's
result for the exposure ``block`` calls before, so the loop steps the tissue while the worker tracks. The first
exposure is a block of its own and waits for its result, which stands for every exposure until the delay is filled.

Why blocks: a frame tracked alone costs about 1.8 ms of CPU at 250 Hz (0.45 of a core), most of it the call's fixed
cost; four frames together cost 0.56 ms a frame (0.14 of a core) for 12 ms more delay at 250 Hz (measured on the
2-core machine: peel, 1,500 exposures, the same positions bit for bit). ``block = 1`` is the tracker frame by frame,
one exposure behind.

The delay is fixed in exposures, never in wall time, so a run and its replay, both pipelined with the same block,
compute the same thing bit for bit; a worker that is slower than its blocks makes the loop wait, it never skips.

The worker is a fresh interpreter (``spawn``: the parent holds Warp, GL and threads, which a fork would copy
half-made). A worker that dies is an error naming its exit code. The parent decides when it ends: it ignores SIGINT
(and inherits the parent's blocked SIGTERM and SIGHUP, ``ocusim.interrupts``), ends when told or when its pipe
closes, and a parent gone before it (the pipe broken while it answers) ends it quietly, without a traceback. A worker
closed before it said it was ready (a run stopped while starting) has nothing to finish and is killed at once.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from typing import Any

from ocusim.errors import StageError

__all__ = ["BLOCK", "PipelinedTracker"]

BLOCK = 4  # exposures a block: 16 ms of delay at 250 Hz, 0.14 of a core instead of 0.45 (see the module docstring)


def _work(rig, conn) -> None:
    import signal

    from tracking.tracker import Tracker

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the run ends
    try:
        _serve(rig, conn, Tracker)
    except OSError:  # the pipe broken (EPIPE, ECONNRESET): the parent went away or closed it; nobody to answer
        return


def _serve(rig, conn, tracker_class) -> None:
    try:
        tracker = tracker_class(rig)
    except Exception as e:  # noqa: BLE001 - handed to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", None))
    while True:
        try:
            jobs = conn.recv()
        except EOFError:
            return
        if jobs is None:
            return
        try:
            out = [tracker.track(*jobs[0])] if len(jobs) == 1 else tracker.track_many(jobs, block=len(jobs))
            conn.send(("ok", out))
        except OSError:
            raise
        except Exception as e:  # noqa: BLE001 - handed to the parent, which raises it with the frame
            conn.send(("error", f"{type(e).__name__}: {e}"))


class PipelinedTracker:
    """A tracker in a worker process, ``block`` exposures behind (see the module docstring).

    Args:
        rig: the rig (pickled to the worker).
        timeout_s: the longest wait for a result before the worker is declared stuck.
        block: exposures tracked together, and the delay in exposures (>= 1).

    Attributes:
        delay: the exposures between one's arrival and the call that returns its result (``block``).
    """

    def __init__(self, rig: Any, timeout_s: float = 30.0, block: int = BLOCK):
        if int(block) != block or block < 1:
            raise ValueError(f"block = {block!r}: a whole number of exposures >= 1")
        self.block = self.delay = int(block)
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_work, args=(rig, child), name="ocusim tracking", daemon=True)
        self._proc.start()
        child.close()
        self.timeout_s = timeout_s
        self._calls = 0
        self._pending: list = []  # exposures of the block being filled
        self._results: deque = deque()  # results received, the first for exposure self._first
        self._first = 0
        self._received = 0  # results received in all
        self._ready = False

    def wait_ready(self) -> None:
        """Wait until the worker has built its tracker (a fresh interpreter's imports: a second or more on a
        loaded machine). A live run calls it before its clock starts, so that its first exposure does not wait for
        the worker's start (1.1 s, counted as the loop falling behind, before this wait).

        Raises:
            StageError: the worker did not start within ``timeout_s``, ended, or could not build its tracker.
        """
        if self._ready:
            return
        if not self._conn.poll(self.timeout_s):
            code = self._proc.exitcode
            raise StageError("tracking: the tracking process " + ("did not start" if code is None else
                                                                  f"ended with code {code} as it started"))
        try:
            status, value = self._conn.recv()
        except EOFError:
            self._proc.join(1.0)
            raise StageError(f"tracking: the tracking process ended with code {self._proc.exitcode} as it "
                             f"started") from None
        if status != "ready":
            raise StageError(f"tracking: the tracking process could not start: {value}")
        self._ready = True

    def _said_ready(self) -> bool:
        """Whether the worker has answered (its ready line waits in the pipe)."""
        try:
            return self._conn.poll(0)
        except OSError:
            return False

    def _dead(self, frame: int) -> StageError:
        self._proc.join(1.0)
        return StageError(f"tracking at frame {frame}: the tracking process ended with code {self._proc.exitcode}")

    def _receive(self, frame: int) -> None:
        self.wait_ready()
        if not self._conn.poll(self.timeout_s):
            code = self._proc.exitcode
            raise StageError(f"tracking at frame {frame}: the tracking process "
                             + ("did not answer" if code is None else f"ended with code {code}"))
        try:
            status, value = self._conn.recv()
        except EOFError:
            raise self._dead(frame) from None
        if status != "ok":
            raise StageError(f"tracking at frame {frame}: {value}")
        self._results.extend(value)
        self._received += len(value)

    def track(self, frame: int, t: float, spots: list):
        """Hand this exposure on; the result of the one ``block`` calls before (of the first exposure, until then)."""
        i = self._calls
        self._calls += 1
        self._pending.append((frame, t, spots))
        if i == 0 or len(self._pending) == self.block:
            try:
                self._conn.send(self._pending)
            except OSError:
                raise self._dead(frame) from None
            self._pending = []
        want = max(0, i - self.block)
        while self._received <= want:
            self._receive(frame)
        while self._first < want:  # the results before the one wanted are never asked for again
            self._results.popleft()
            self._first += 1
        return self._results[0]

    def close(self) -> None:
        """Stop the worker (after what it is tracking); one that has not said it is ready is killed at once (a run
        stopped while starting: its tracker, half built, has tracked nothing)."""
        if not self._ready and self._proc.is_alive() and not self._said_ready():
            self._proc.kill()
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5.0)
        self._conn.close()
