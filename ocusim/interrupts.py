"""Ctrl-C that always reaches Python, even while native code has reset SIGINT's disposition.

mrcal's numpysane-generated wrappers (``mrcal.project``, ``unproject``, ``transform_point_rt``, the triangulation
routines...) set SIGINT to ``SIG_DFL`` for the length of every call, so that Ctrl-C can end a long solve, and put
Python's handler back when the call returns (``pywrap-templates/pywrap_module_header.c``, ``SET_SIGINT``). A run
makes thousands of these calls a simulated second (the tracker's projections, the virtual cameras), so a SIGINT
that lands inside one kills the process outright: exit status -2, nothing printed, the recording not finished,
where the run should have stopped at a tick's end with complete files and exit 130.

:class:`relay_sigint` closes that window without touching the calls: SIGINT is blocked in the main thread, so in
every thread started after it (a thread inherits its creator's mask), native ones included, and a thread of its
own takes it with ``sigtimedwait``. A blocked signal is never delivered, whatever its disposition at that moment,
so the reset does no harm; the relay hands each SIGINT to the main thread's Python handler
(``_thread.interrupt_main``): ``KeyboardInterrupt`` by default, a run's stop request inside
:class:`ocusim.session.Session`. A Python handler of ``SIG_IGN`` drops it; ``SIG_DFL`` (or a handler that Python did
not install) gets the signal raised again in the relay's thread, unblocked, so it does what it would have done.

Enter it first thing in a command, before anything heavy is imported: threads that already exist (numpy's BLAS
workers start at ``import numpy``) keep SIGINT unblocked and could still take it during a reset (``unguarded``
counts them). Children started inside inherit the blocked SIGINT: ocusim's own (the tracking worker, the link
emulator, the viewer) ignore SIGINT anyway, the parent ending them. A SIGINT that comes while the main thread sits
in a blocking call (a sleep, a wait) takes effect when the call returns, as for a signal taken by another thread.
Linux only (``sigtimedwait``, ``/proc/self/task``).
"""

from __future__ import annotations

import _thread
import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["catch_signals", "describe_sender", "relay_sigint", "restore_signals", "sigint_held"]

# how often the relay looks whether it should end (the longest a command's end waits for it), s: a signal is taken
# the moment it comes, this is only the stop's latency
POLL_S = 0.05
# siginfo's si_code (<asm-generic/siginfo.h>): a signal sent by kill(2), by sigqueue(3), by tgkill(2) (a thread's
# pthread_kill); each carries the sender's pid, 0 where the sender is outside this process's PID namespace
SI_USER, SI_QUEUE, SI_TKILL = 0, -1, -6
_active: relay_sigint | None = None


class relay_sigint:  # noqa: N801 - used as a context manager, named like one
    """While active, SIGINT is blocked in the main thread and in every thread started meanwhile, and a relay thread
    hands each SIGINT to the main thread's Python handler (see the module docstring).

    In a thread other than the main one, or inside another ``relay_sigint``, it does nothing (``active`` False).

    Attributes:
        active: whether this one blocked SIGINT and runs the relay.
        unguarded: threads of the process, other than the main one, that existed on entry and so keep SIGINT
            unblocked (0 when entered first thing in a command).
        relayed: SIGINTs handed on so far.
        sender: the process that sent the last one (:func:`describe_sender`), or None (none yet, or the kernel's:
            a terminal's Ctrl-C).
    """

    def __init__(self) -> None:
        self.active = False
        self.unguarded = 0
        self.sender: str | None = None
        self.relayed = 0
        self._old_mask: set[signal.Signals] = set()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._holds = 0
        self._held = 0

    def __enter__(self) -> relay_sigint:
        global _active
        if _active is not None or threading.current_thread() is not threading.main_thread():
            return self
        self.unguarded = len(os.listdir("/proc/self/task")) - 1
        self._old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        self._thread = threading.Thread(target=self._relay, name="ocusim-sigint-relay", daemon=True)
        self._thread.start()
        self.active, _active = True, self
        return self

    def __exit__(self, *exc: object) -> None:
        global _active
        if not self.active:
            return
        self._stopping.set()
        try:
            self._thread.join()
        finally:
            # Unblocked only once the relay is gone (or a relayed KeyboardInterrupt cut the wait short): a SIGINT
            # still pending is delivered to the main thread now, as usual.
            signal.pthread_sigmask(signal.SIG_SETMASK, self._old_mask)
            self.active, _active = False, None

    def _relay(self) -> None:
        while not self._stopping.is_set():
            info = signal.sigtimedwait({signal.SIGINT}, POLL_S)
            if info is None:
                continue
            self.sender = describe_sender(info.si_pid, info.si_code)
            with self._lock:
                if self._holds:
                    self._held += 1
                    continue
            self._forward()

    def _forward(self) -> None:
        self.relayed += 1
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler):
            _thread.interrupt_main(signal.SIGINT)
        elif handler != signal.SIG_IGN:
            # SIG_DFL, or a handler installed outside Python: what the signal would have done (for SIG_DFL, the end
            # of the process by SIGINT)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
            signal.pthread_kill(threading.get_ident(), signal.SIGINT)
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})


def describe_sender(pid: int, code: int) -> str | None:
    """Who sent a signal, from its ``siginfo`` (pid, code): ``"process 1234 (python -m pytest)"`` for a process's
    ``kill`` (its command line where it is still there to read), ``"a process outside this one's PID namespace"``
    where the kernel gave no pid (a container's host, its runtime), None for the kernel's own (a terminal's Ctrl-C).
    An interrupt nobody at the keyboard asked for is then traced to what sent it."""
    if code not in (SI_USER, SI_QUEUE, SI_TKILL):
        return None
    if pid <= 0:
        return "a process outside this one's PID namespace"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode("utf-8", "replace").strip()
    except OSError:
        cmd = ""
    return f"process {pid}" + (f" ({cmd[:160]})" if cmd else " (gone)")


def catch_signals(handlers: dict[int, Callable]) -> dict[int, object]:
    """Install ``handlers`` (signal -> handler), except for a signal that is ignored: a process started with one
    ignored (SIGHUP under ``nohup``, SIGINT for a background job of a script) keeps ignoring it, as Unix programs
    that catch signals do, so that a Ctrl-C meant for the foreground does not stop it. Main thread only (Python's
    rule). Returns the previous handler of each signal installed, for :func:`restore_signals`."""
    old = {}
    for sig, handler in handlers.items():
        if signal.getsignal(sig) != signal.SIG_IGN:
            old[sig] = signal.signal(sig, handler)
    return old


def restore_signals(old: dict[int, object]) -> None:
    """Put back the handlers :func:`catch_signals` replaced."""
    for sig, handler in old.items():
        signal.signal(sig, handler)


@contextmanager
def sigint_held() -> Iterator[None]:
    """A block that SIGINT does not cut short: one that comes meanwhile is handed on as the block ends (so a
    ``KeyboardInterrupt`` comes after it, never from inside). For short steps that must be whole, such as creating a
    file and writing its header. Only inside an active :class:`relay_sigint`, in the main thread; elsewhere it holds
    nothing."""
    relay = _active
    if relay is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    with relay._lock:
        relay._holds += 1
    try:
        yield
    finally:
        with relay._lock:
            relay._holds -= 1
            held, relay._held = (relay._held, 0) if relay._holds == 0 else (0, relay._held)
        if held:
            relay._forward()
