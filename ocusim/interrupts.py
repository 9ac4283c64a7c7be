"""Ctrl-C, SIGTERM and SIGHUP that always reach Python, with their sender, even while native code has reset
SIGINT's disposition.

mrcal's numpysane-generated wrappers (``mrcal.project``, ``unproject``, ``transform_point_rt``, the triangulation
routines...) set SIGINT to ``SIG_DFL`` for the length of every call, so that Ctrl-C can end a long solve, and put
Python's handler back when the call returns (``pywrap-templates/pywrap_module_header.c``, ``SET_SIGINT``). A run
makes thousands of these calls a simulated second (the tracker's projections, the virtual cameras), so a SIGINT
that lands inside one kills the process outright: exit status -2, nothing printed, the recording not finished,
where the run should have stopped at a tick's end with complete files and exit 130.

:class:`relay_sigint` closes that window without touching the calls: SIGINT, SIGTERM and SIGHUP (:data:`RELAYED`)
are blocked in the main thread, so in every thread started after it (a thread inherits its creator's mask), native
ones included, and a thread of its own takes them with ``sigtimedwait``. A blocked signal is never delivered,
whatever its disposition at that moment, so the reset does no harm; and ``sigtimedwait`` gives the signal's
``siginfo``, so the relay knows who sent it (:func:`describe_sender`, :func:`sender_of`), which a Python handler
never learns. The relay hands each signal to the main thread's Python handler (``_thread.interrupt_main``):
``KeyboardInterrupt`` for SIGINT by default, :class:`StopSignal` for SIGTERM and SIGHUP under the command line
(``ocusim.cli``), a run's stop request inside :class:`ocusim.session.Session`. A Python handler of ``SIG_IGN`` drops
it; ``SIG_DFL`` (or a handler that Python did not install) gets the signal raised again in the relay's thread,
unblocked, so it does what it would have done.

Enter it first thing in a command, before anything heavy is imported: threads that already exist (numpy's BLAS workers
start at ``import numpy``) keep the signals unblocked and could still take one (``unguarded`` counts them). A thread
that unblocks them itself would let them in again: multiprocessing's resource tracker, started with the first process of
the ``spawn`` context or shared memory, unblocks SIGINT and SIGTERM in the thread that starts it (CPython 3.12's
``resource_tracker.ensure_running``), so while the relay is active that start keeps its caller's mask. A
``KeyboardInterrupt`` handed on while the run is built can be swallowed by a bare ``except:``, and the run then go on to
its end: the imports known to do that (:data:`SWALLOWING_IMPORTS`) run with the signals held, and one swallowed anywhere
else is handed to the run's own handlers as they are installed (:func:`catch_signals`), a stop at its first tick's end.
One raised inside a callback Python runs between two steps of the program (importlib's module-lock clean-up, a
weakref's), where no exception can propagate, is handed on again once the callback is over
(``relay_sigint._unraisable``), not printed as "Exception ignored". Children started inside inherit the blocked signals:
ocusim's own (the tracking worker, the link emulator, the viewer) ignore SIGINT anyway and end when the parent ends them
(their stdin or pipe closed, or killed), so a signal sent to the whole process group (a terminal's Ctrl-C or hang-up)
reaches the parent, which stops them in order. A signal that comes while the main thread sits in a blocking call (a
sleep, a wait) takes effect when the call returns, as for a signal taken by another thread. Linux only
(``sigtimedwait``, ``/proc/self/task``).
"""

from __future__ import annotations

import _thread
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["RELAYED", "SWALLOWING_IMPORTS", "StopSignal", "catch_signals", "describe_sender", "raise_stop",
           "relay_sigint", "restore_signals", "sender_of", "sigint_held", "stop_line", "stop_phrase"]

# how often the relay looks whether it should end (the longest a command's end waits for it), s: a signal is taken
# the moment it comes, this is only the stop's latency
POLL_S = 0.05
# siginfo's si_code (<asm-generic/siginfo.h>): a signal sent by kill(2), by sigqueue(3), by tgkill(2) (a thread's
# pthread_kill); each carries the sender's pid, 0 where the sender is outside this process's PID namespace
SI_USER, SI_QUEUE, SI_TKILL = 0, -1, -6
# the signals the relay takes: those that stop a command (exit 128 + the signal's number)
RELAYED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# how the one line a stopped command prints says each (``ocusim: interrupted``, ...)
STOPPED = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hung up"}
_active: relay_sigint | None = None


class StopSignal(BaseException):  # noqa: N818 - a stop, as KeyboardInterrupt is, not an error
    """SIGTERM or SIGHUP before a run's own handlers take it (the command line's, :func:`raise_stop`): unwinds the
    command as ``KeyboardInterrupt`` does for SIGINT (every ``finally`` runs, a file being started is deleted), and
    the command exits with 128 + ``signum`` after one line (:func:`stop_line`).

    Attributes:
        signum: the signal. sender: who sent it (:func:`describe_sender`), None where unknown.
    """

    def __init__(self, signum: int, sender: str | None = None):
        super().__init__(signum, sender)
        self.signum, self.sender = int(signum), sender

    def __str__(self) -> str:
        return stop_line(self.signum, self.sender)


class relay_sigint:  # noqa: N801 - used as a context manager, named like one
    """While active, SIGINT, SIGTERM and SIGHUP (:data:`RELAYED`) are blocked in the main thread and in every thread
    started meanwhile, and a relay thread hands each to the main thread's Python handler (see the module docstring).

    In a thread other than the main one, or inside another ``relay_sigint``, it does nothing (``active`` False).

    Attributes:
        active: whether this one blocked the signals and runs the relay.
        unguarded: threads of the process, other than the main one, that existed on entry and so keep the signals
            unblocked (0 when entered first thing in a command).
        relayed: signals handed on so far.
        sender: the process that sent the last one (:func:`describe_sender`), or None (none yet, or the kernel's:
            a terminal's Ctrl-C). senders: the same, by signal (:func:`sender_of`).
    """

    def __init__(self) -> None:
        self.active = False
        self.unguarded = 0
        self.sender: str | None = None
        self.senders: dict[int, str | None] = {}
        self.relayed = 0
        self._old_mask: set[signal.Signals] = set()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._holds = 0
        self._held: list[int] = []
        self._raised: list[int] = []
        self._unguard = None
        self._old_unraisable = None
        self._reraised = 0

    @property
    def held(self) -> int:
        """Signals taken while held (:func:`sigint_held`), to be handed on as the hold ends."""
        with self._lock:
            return len(self._held)

    def __enter__(self) -> relay_sigint:
        global _active
        if _active is not None or threading.current_thread() is not threading.main_thread():
            return self
        self.unguarded = len(os.listdir("/proc/self/task")) - 1
        self._old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(RELAYED))
        try:
            self._unguard = _install_import_hooks()
            self._old_unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable
            self._thread = threading.Thread(target=self._relay, name="ocusim-signal-relay", daemon=True)
            self._thread.start()
        except BaseException:
            self._restore()
            raise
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
            # Unblocked only once the relay is gone (or a relayed KeyboardInterrupt cut the wait short): a signal
            # still pending is delivered to the main thread now, as usual.
            self.active, _active = False, None
            self._restore()

    def _restore(self) -> None:
        if self._unguard is not None:
            self._unguard()
            self._unguard = None
        if self._old_unraisable is not None:
            if sys.unraisablehook == self._unraisable:  # not one installed since (a test runner's) taken away
                sys.unraisablehook = self._old_unraisable
            self._old_unraisable = None
        signal.pthread_sigmask(signal.SIG_SETMASK, self._old_mask)

    def _relay(self) -> None:
        while not self._stopping.is_set():
            info = signal.sigtimedwait(RELAYED, POLL_S)
            if info is None:
                continue
            sig = info.si_signo
            if sig not in RELAYED:
                # one of the relayed signals was taken, yet its number reads out of range (seen once under load in
                # CI: the relay's thread died of the ValueError, and every later Ctrl-C was lost with it): handed on
                # as a Ctrl-C, which stops the run as any of them does
                sig = signal.SIGINT
            # before it is handed on: the handler reads it (sender_of)
            self.sender = self.senders[sig] = describe_sender(info.si_pid, info.si_code)
            with self._lock:
                if self._holds:
                    self._held.append(sig)
                    continue
            try:
                self._forward(sig)
            except Exception as e:  # noqa: BLE001 - the relay must outlive one signal it could not hand on
                print(f"ocusim: the signal relay could not hand on {signal.Signals(sig).name} ({e})", file=sys.stderr)

    def _unraisable(self, u) -> None:
        """``sys.unraisablehook`` while active. A stop the relay handed on (``KeyboardInterrupt``, :class:`StopSignal`)
        that Python could not raise where the main thread was (a callback it runs between two of the program's steps:
        importlib's module-lock clean-up, a weakref's or a finalizer's) was printed as "Exception ignored in ..." with
        its traceback, and lost: the command went on being built and started the run. It is handed on again, from
        another thread a moment later (from this one it would be raised inside this hook, as unraisable again), to
        be raised at the main thread's next step once the callback is over (a few times at most); anything else goes
        to the hook before."""
        exc = u.exc_value
        sig = exc.signum if isinstance(exc, StopSignal) else signal.SIGINT if isinstance(exc, KeyboardInterrupt) \
            else None
        if sig is None or sig not in self._raised or self._reraised >= 3:
            (self._old_unraisable or sys.__unraisablehook__)(u)
            return
        self._reraised += 1
        rearm = getattr(signal.getsignal(sig), "rearm", None)
        if rearm is not None:
            rearm()  # raise_stop's handler raises once: this once did not take

        def again() -> None:
            time.sleep(0.005)
            _thread.interrupt_main(sig)

        threading.Thread(target=again, name="ocusim-signal-again", daemon=True).start()

    def _forward(self, sig: int = signal.SIGINT) -> None:
        self.relayed += 1
        handler = signal.getsignal(sig)
        if callable(handler):
            if handler is signal.default_int_handler or getattr(handler, "raises", False):
                self._raised.append(sig)  # until a run's handlers come, the sign that it was swallowed
            _thread.interrupt_main(sig)
        elif handler != signal.SIG_IGN:
            # SIG_DFL, or a handler installed outside Python: what the signal would have done (for SIG_DFL, the end
            # of the process by that signal)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {sig})
            signal.pthread_kill(threading.get_ident(), sig)
            signal.pthread_sigmask(signal.SIG_BLOCK, {sig})


RESOURCE_TRACKER = "multiprocessing.resource_tracker"
# Modules whose import swallows a KeyboardInterrupt: a bare ``except:`` around an import of their own (numpysane's
# ``from distutils.version import StrictVersion``, slow where setuptools' distutils shim serves it; mrcal.utils'
# ``import pipes``). A SIGINT relayed while one runs raised its KeyboardInterrupt inside that ``try``, and the
# command went on to run to its end (exit 0), the Ctrl-C lost; they are imported with the signals held
# (:func:`sigint_held`), one that came meanwhile handed on as the import ends.
SWALLOWING_IMPORTS = ("numpysane", "mrcal.utils")


def _install_import_hooks() -> Callable[[], None]:
    """Hook the imports the relay must see to, until the returned function is called: :data:`SWALLOWING_IMPORTS`
    run with the signals held, and multiprocessing's resource tracker keeps its caller's signal mask when it starts.

    ``ResourceTracker.ensure_running`` blocks SIGINT and SIGTERM while it spawns the tracker's process, then
    *unblocks* them, whatever they were before: in the thread that started the first ``spawn`` process (the
    tracking worker) or made the first shared memory (the window's frames), the relayed signals came through again,
    delivered there with no sender known, and a SIGINT inside one of mrcal's calls killed the process. Wrapped, the
    caller's mask is put back after it (the tracker's process blocks them as it meant to, and ignores them itself).
    A module already imported is wrapped at once, or needs nothing (most commands never import the tracker: no
    import here for them)."""
    hooks: dict[str, Callable] = {name: _held_import for name in SWALLOWING_IMPORTS if name not in sys.modules}
    unwraps: list[Callable[[], None]] = []
    module = sys.modules.get(RESOURCE_TRACKER)
    if module is not None:
        unwraps.append(_wrap_ensure_running(module))
    else:
        def tracker_imported(run: Callable, module) -> None:
            run(module)
            unwraps.append(_wrap_ensure_running(module))

        hooks[RESOURCE_TRACKER] = tracker_imported
    hook = _OnImport(hooks)
    if hooks:
        sys.meta_path.insert(0, hook)

    def unhook() -> None:
        if hook in sys.meta_path:
            sys.meta_path.remove(hook)
        while unwraps:
            unwraps.pop()()

    return unhook


def _held_import(run: Callable, module) -> None:
    with sigint_held():
        run(module)


class _OnImport:
    """A ``sys.meta_path`` finder that finds nothing itself: as a module named in ``hooks`` (name -> hook) is
    imported, its loader runs it through the hook, ``hook(run, module)`` (``run`` the loader's own
    ``exec_module``), once; the finder leaves the path once every hook has been used."""

    def __init__(self, hooks: dict[str, Callable]) -> None:
        self.hooks = hooks

    def find_spec(self, name: str, path=None, target=None):
        hook = self.hooks.pop(name, None)
        if hook is None:
            return None
        if not self.hooks and self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = None
        for finder in list(sys.meta_path):
            find = getattr(finder, "find_spec", None)
            if finder is self or find is None:
                continue
            spec = find(name, path, target)
            if spec is not None:
                break
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        run = loader.exec_module

        def exec_module(module) -> None:
            hook(run, module)

        loader.exec_module = exec_module  # this module's own loader
        return spec


def _wrap_ensure_running(resource_tracker) -> Callable[[], None]:
    """Wrap the resource tracker's ``ensure_running`` to keep the caller's signal mask; the unwrapping function."""
    tracker = getattr(resource_tracker, "_resource_tracker", None)
    ensure = getattr(tracker, "ensure_running", None)
    if ensure is None or getattr(ensure, "keeps_mask", False):
        return lambda: None
    module_ensure = getattr(resource_tracker, "ensure_running", None)

    def ensure_running() -> None:
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, ())
        try:
            return ensure()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)

    ensure_running.keeps_mask = True
    # the instance's: getfd() and register() call self.ensure_running(); the module's name is a bound method of it
    tracker.ensure_running = ensure_running
    resource_tracker.ensure_running = ensure_running

    def unwrap() -> None:
        if tracker.__dict__.get("ensure_running") is ensure_running:
            del tracker.ensure_running
        if getattr(resource_tracker, "ensure_running", None) is ensure_running:
            resource_tracker.ensure_running = module_ensure

    return unwrap


def sender_of(signum: int) -> str | None:
    """Who sent the last ``signum`` the active relay took (:func:`describe_sender`), None where no relay is active,
    it took none, or the kernel sent it (a terminal's Ctrl-C). For a handler, which is not told."""
    relay = _active
    return None if relay is None else relay.senders.get(int(signum))


def stop_line(signum: int, sender: str | None = None) -> str:
    """The one line of a command stopped by ``signum``: ``ocusim: interrupted``, ``ocusim: terminated (SIGTERM from
    process 1234 (kill 1234))``, ``ocusim: hung up``..."""
    name = signal.Signals(signum).name
    return f"ocusim: {STOPPED.get(signum, f'stopped by {name}')}" + (f" ({name} from {sender})" if sender else "")


def stop_phrase(signum: int, sender: str | None = None) -> str:
    """How the line of a run that ``signum`` stopped mid-run says it, as ``ocusim run``'s does: ``interrupted
    (SIGINT)``, ``interrupted (SIGINT from process 1234 (kill -INT 1234))``, ``stopped by SIGTERM``, ``stopped by
    SIGHUP from process 1234 (…)``; the caller adds where (``at t = … s``)."""
    name = signal.Signals(signum).name
    if signum == signal.SIGINT:
        return f"interrupted ({name}" + (f" from {sender})" if sender else ")")
    return f"stopped by {name}" + (f" from {sender}" if sender else "")


def raise_stop() -> Callable[[int, object], None]:
    """A signal handler that raises :class:`StopSignal` for its signal, with its sender, once (the command line's
    SIGTERM and SIGHUP, until a run's own handlers take over): a second signal while the first unwinds the command is
    dropped, so that it cannot cut short the clean-up the first started (a session file being deleted, the children
    being stopped)."""
    raised: list[int] = []

    def handler(signum: int, frame: object = None) -> None:
        if not raised:
            raised.append(signum)
            raise StopSignal(signum, sender_of(signum))

    handler.raises = True  # for the relay: a signal handed to it ends the command (catch_signals)
    handler.rearm = raised.clear  # for the relay: its stop was raised where Python could not raise it (see there)
    return handler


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
            # on one line: an argument's newlines (``python -c`` code) would break the command's one line
            cmd = " ".join(f.read().replace(b"\0", b" ").decode("utf-8", "replace").split())
    except OSError:
        cmd = ""
    return f"process {pid}" + (f" ({cmd[:160]})" if cmd else " (gone)")


def catch_signals(handlers: dict[int, Callable]) -> dict[int, object]:
    """Install ``handlers`` (signal -> handler), except for a signal that is ignored: a process started with one
    ignored (SIGHUP under ``nohup``, SIGINT for a background job of a script) keeps ignoring it, as Unix programs
    that catch signals do, so that a Ctrl-C meant for the foreground does not stop it. Main thread only (Python's
    rule). A signal the active relay handed on as an exception that never ended the command (swallowed by a bare
    ``except:``) is handed to the new handlers at once. Returns the previous handler of each signal installed, for
    :func:`restore_signals`."""
    old = {}
    for sig, handler in handlers.items():
        if signal.getsignal(sig) != signal.SIG_IGN:
            old[sig] = signal.signal(sig, handler)
    relay = _active
    if relay is not None and relay._raised:
        # A signal the relay handed on as an exception (KeyboardInterrupt, StopSignal) while the run was built, and
        # yet the run goes on to install its own handlers: a bare ``except:`` somewhere swallowed it. Handed to
        # these handlers instead (a run's stop request at its first tick's end), it is not lost.
        lost, relay._raised = relay._raised, []
        for sig in dict.fromkeys(lost):
            if sig in old:
                _thread.interrupt_main(sig)
    return old


def restore_signals(old: dict[int, object]) -> None:
    """Put back the handlers :func:`catch_signals` replaced."""
    for sig, handler in old.items():
        signal.signal(sig, handler)


@contextmanager
def sigint_held() -> Iterator[None]:
    """A block that SIGINT (nor SIGTERM, SIGHUP) does not cut short: one that comes meanwhile is handed on as the block
    ends (so a ``KeyboardInterrupt`` or :class:`StopSignal` comes after it, never from inside). For short steps that
    must be whole, such as creating a file and writing its header. Only inside an active :class:`relay_sigint`, in
    the main thread; elsewhere it holds nothing."""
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
            held, relay._held = (relay._held, []) if relay._holds == 0 else ([], relay._held)
        for sig in dict.fromkeys(held):  # each signal once, in the order they came
            relay._forward(sig)
