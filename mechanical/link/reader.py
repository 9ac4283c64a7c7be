"""The host's side of the link: a thread reads the port, the run loop polls without blocking.

:class:`LinkReader` opens any pyserial ``serial_for_url`` URL (a port, a pty's path, ``socket://host:port``,
``loop://``) and feeds what arrives to a :class:`mechanical.link.parser.LinkParser` (frames, sequence, exposures,
sensors in physical units). Each :meth:`LinkReader.poll` hands over what arrived since the last one: exposures, the
latest value of each sensor that changed, command results and events.

A device that sends nothing intact for ``[link] lost_after_s`` (or whose port fails) is lost: an ``input_lost``
event, every sensor value held and flagged; its next intact frame is ``input_recovered`` (with how long it was
lost). A port that vanished is opened again every ``[link] reconnect_s``, except a pseudo-terminal's slave opened by
its own name (``/dev/pts/N``): a pty that closed never comes back, and the next one made at that number is another
program's (a terminal, another emulator's link), whose bytes the reader would take from its owner; such a link stays
lost (a stable link to the pty, :class:`mechanical.link.emulator.PtyPort`'s ``link``, is followed again). A port is
opened with an exclusive lock (``flock``), so that two readers never share one port and split its bytes. Losses are
also summed into a ``link_errors`` event at most once a second while they grow.
"""

from __future__ import annotations

import math
import os
import stat
import threading
import time
from dataclasses import dataclass, replace

from mechanical.errors import MechanicalError
from mechanical.link.framing import encode_frame
from mechanical.link.parser import CommandResult, LinkParser, LinkStats, LinkUpdate
from mechanical.link.protocol import ACK_STATUS, Command, Hello, Opcode, encode
from mechanical.link.sensors import LinkDescription, SensorValue, load_link_description

__all__ = ["LinkError", "LinkReader", "description_notes"]

READ_TIMEOUT_S = 0.01  # the longest a read blocks: the silence check's and the exposures' wait granularity
ERRORS_EVERY_S = 1.0
PTY_SLAVE_MAJORS = range(136, 144)  # Linux's UNIX98 pseudo-terminal slaves (/dev/pts/N)
ERROR_KEYS = ("corrupt", "skipped", "repeated", "out_of_order", "stale", "malformed", "resets", "unsupported")


class LinkError(MechanicalError):
    """The link cannot be opened or used; the message names the URL."""


def description_notes(hello: Hello | None, description: LinkDescription, n_cameras: int | None,
                      unknown_channels: int = 0, cameras_from: str = "the rig's") -> list[str]:
    """Where the device and the host's link description disagree, a line each (none where they agree): the rates
    and the cameras its hello gave against the description's (``n_cameras``: the cameras the host makes an exposure
    of, named as ``cameras_from``; None where the host reads no cameras, as the slit lamp's mode), and
    ``unknown_channels``, the channels it sent that no sensor of the description reads. A description that is not
    the device's reads its channels wrongly or not at all, with no error of the link's own: these lines are how a
    run says so."""
    cfg, source = description.settings, description.source
    notes = []
    if hello is not None:
        theirs, ours = [], []
        if n_cameras is not None and hello.n_cameras != n_cameras:
            theirs.append(f"{hello.n_cameras} cameras")
            ours.append(f"{n_cameras} cameras ({cameras_from})")
        if n_cameras is not None and hello.n_cameras and not math.isclose(hello.camera_hz, cfg.camera_hz,
                                                                          rel_tol=1e-6):
            theirs.append(f"cameras at {hello.camera_hz:g} Hz")
            ours.append(f"camera_hz = {cfg.camera_hz:g}")
        if hello.sensor_hz and not math.isclose(hello.sensor_hz, cfg.sensor_hz, rel_tol=1e-6):
            theirs.append(f"a sensor card at {hello.sensor_hz:g} Hz")
            ours.append(f"sensor_hz = {cfg.sensor_hz:g}")
        if theirs:
            notes.append(f"the device {hello.name!r} says {', '.join(theirs)}; the link description {source} has "
                         f"{', '.join(ours)}: is it the device's? (--link-config)")
    if unknown_channels:
        notes.append(f"the device sent {unknown_channels} sensor channel(s) that no sensor of the link description "
                     f"{source} reads (ocusim hw monitor lists what came): is it the device's? (--link-config)")
    return notes


@dataclass
class _Pending:
    command: Command
    first_s: float
    last_s: float
    tries: int


class LinkReader:
    """Reads a device over a serial link in a thread; :meth:`poll` it each tick.

    Args:
        url: any ``serial.serial_for_url`` URL.
        description: the link's description (sensors, rates, timeouts); default the built-in one.
        n_cameras: the cameras whose packets make an exposure (the rig's).
        source: the name events carry (``input_lost`` ``source``).
        wait_for_port: keep trying to open a port that is not there yet instead of failing at :meth:`open`.
        ack_timeout_s: how long a command waits for its ack before it is sent again, s. retries: how many times.
    """

    def __init__(self, url: str, description: LinkDescription | None = None, n_cameras: int = 3,
                 source: str = "link", wait_for_port: bool = False, ack_timeout_s: float = 0.1, retries: int = 3):
        self.url, self.source = url, source
        self.description = description or load_link_description()
        cfg = self.description.settings
        self.lost_after_s, self.reconnect_s = cfg.lost_after_s, cfg.reconnect_s
        self.n_cameras = n_cameras
        self.wait_for_port, self.ack_timeout_s, self.retries = wait_for_port, ack_timeout_s, retries
        self.parser = LinkParser(self.description, n_cameras)
        self._stats = self.parser.stats
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._port = None
        self._fd: int | None = None
        self._last_good: float | None = None
        self._opened_s = 0.0
        self._lost_since: float | None = None
        self._errors_at = 0.0
        self._errors_last: dict[str, int] = {}
        self._pending: dict[int, _Pending] = {}
        self._next_id = 0
        self._epoch = os.urandom(1)[0]
        self._tx_seq = 0
        self._pty_by_name = False  # the port is a pty's slave opened by its own name: never opened again
        self.gone: str | None = None  # why the port is not opened again (None: it is, every reconnect_s)
        self.open_error: str | None = None

    # --- lifecycle ----------------------------------------------------------------------------------------------

    def open(self) -> LinkReader:
        """Open the port and start reading.

        Raises:
            LinkError: the URL is not one pyserial opens, or the port cannot be opened (unless ``wait_for_port``).
        """
        if self._thread is not None:
            return self
        if not self._open_port():
            if not self.wait_for_port:
                raise LinkError(f"{self.url}: cannot open the link ({self.open_error})")
        self._opened_s = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"link {self.url}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop reading and close the port (pending exposures are handed to the last poll)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self._close_port()
        with self._lock:
            self.parser.flush(time.monotonic(), cut=False)  # a frame we cut by closing is not the device's fault

    def __enter__(self) -> LinkReader:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what the run loop calls ----------------------------------------------------------------------------------

    def poll(self) -> LinkUpdate:
        """Everything that arrived since the last poll (never blocks)."""
        with self._lock:
            return self.parser.take()

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the link's statistics."""
        with self._lock:
            return self._snapshot()

    @property
    def lost(self) -> bool:
        """Whether the device is lost now."""
        return self._lost_since is not None

    @property
    def hello(self) -> Hello | None:
        """The device's last :class:`Hello` (None before one came)."""
        return self.parser.hello

    def sensors(self) -> dict[str, SensorValue]:
        """The last good value of every sensor that reported, flagged ``held`` while the device is lost."""
        with self._lock:
            held = self._lost_since is not None
            return {k: replace(v, held=True) if held else v for k, v in self.parser.latest().items()}

    def command(self, opcode: int, args: bytes = b"") -> int:
        """Send a command (:class:`mechanical.link.protocol.Opcode`); its result comes in a later poll's
        ``commands`` (sent again every ``ack_timeout_s`` up to ``retries`` times). Returns the command's id.

        Raises:
            mechanical.link.framing.FrameError: arguments too long.
        """
        with self._lock:
            cid = self._next_id
            self._next_id = (self._next_id + 1) % 65536
            cmd = Command(cid, int(opcode), bytes(args))
            now = time.monotonic()
            self._pending[cid] = _Pending(cmd, now, now, 1)
            self._stats.commands += 1
        self._send(cmd)
        return cid

    # --- the thread -----------------------------------------------------------------------------------------------

    def _open_port(self) -> bool:
        import serial

        try:  # exclusive: a second reader of this port (a leftover one, another process's) fails to open it
            port = serial.serial_for_url(self.url, baudrate=self.description.settings.baudrate,
                                         timeout=0, write_timeout=0.5, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            self.open_error = str(e).splitlines()[0] if str(e) else type(e).__name__
            return False
        self._port = port
        try:  # a port with a file descriptor (a tty, a socket) is waited on with select; others are polled
            self._fd = port.fileno()
        except Exception:  # noqa: BLE001 - pyserial's URL handlers raise their own or none at all
            self._fd = None
        self._pty_by_name = self._fd is not None and _is_pty_slave(self._fd) and not os.path.islink(self.url)
        with self._lock:
            self._stats.opens += 1
        self._send(Command(0xFFFF, Opcode.IDENTIFY))  # who is there (answered by a Hello; not tracked)
        return True

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001 - a port that failed may fail to close too; it is gone either way
                pass

    def _send(self, cmd: Command) -> None:
        port = self._port
        if port is None:
            return
        t, payload = encode(cmd)
        with self._write_lock:
            wire = encode_frame(t, self._epoch, self._tx_seq, payload)
            self._tx_seq = (self._tx_seq + 1) % 2**32
            try:
                port.write(wire)
            except Exception:  # noqa: BLE001 - the read side notices a dead port and reopens it
                pass

    def _run(self) -> None:
        import serial

        while not self._stop.is_set():
            now = time.monotonic()
            if self._port is None:
                if self.gone is not None or not self._open_port():
                    self._check(now)
                    self._stop.wait(self.reconnect_s)
                    continue
            port = self._port
            try:
                data = self._read(port)
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                self._port_failed(str(e).splitlines()[0] if str(e) else type(e).__name__)
                continue
            now = time.monotonic()
            if data:
                self._take(data, now)
            self._check(now)

    def _read(self, port) -> bytes:
        """What is there to read, waiting up to READ_TIMEOUT_S for the first byte (never a byte at a time: a
        socket's ``in_waiting`` says only whether something is there)."""
        import select

        if self._fd is not None:
            ready, _, _ = select.select([self._fd], [], [], READ_TIMEOUT_S)
            return port.read(65536) if ready else b""  # a port that closed reads as an error here
        n = port.in_waiting
        if n:
            return port.read(n)
        time.sleep(0.001)
        return b""

    def _port_failed(self, why: str) -> None:
        now = time.monotonic()
        if self._pty_by_name:
            self.gone = (f"{self.url} is a pseudo-terminal that closed: not opened again (a new one at that name is "
                         "another program's)")
        with self._lock:
            self.parser.flush(now)
            if self._lost_since is None:
                self._set_lost(now, f"port failed: {why}" + (f"; {self.gone}" if self.gone else ""))
        self._close_port()  # after the event: pyserial's socket close sleeps 0.3 s

    def _take(self, data: bytes, now: float) -> None:
        with self._lock:
            good = self.parser.feed(data, now)
            if good:
                self._last_good = now
                if self._lost_since is not None:
                    lost_s = now - self._lost_since
                    self._lost_since = None
                    self.parser.event("input_recovered", now, source=self.source, lost_s=lost_s)
            acks, self.parser.acks = self.parser.acks, []
            for ack, at in acks:
                p = self._pending.pop(ack.command_id, None)
                if p is None:
                    continue  # the ack of a command sent again, or of the IDENTIFY sent at open
                self._stats.acks += 1
                self.parser.out.commands.append(CommandResult(ack.command_id, ack.opcode,
                                                              ACK_STATUS.get(ack.status, "unknown"), ack.result,
                                                              at - p.first_s))

    def _set_lost(self, now: float, reason: str) -> None:
        self._lost_since = now
        self._stats.lost_times += 1
        self.parser.event("input_lost", now, source=self.source, reason=reason)

    def _check(self, now: float) -> None:
        with self._lock:
            self.parser.expire(now)
            if self._lost_since is None:
                since = self._last_good if self._last_good is not None else self._opened_s
                if now - since > self.lost_after_s:
                    what = "nothing intact" if self._last_good is not None else "no frame since the link opened"
                    self._set_lost(now, f"{what} for {now - since:.3f} s (lost after {self.lost_after_s:g} s)")
            resend = []
            for cid, p in list(self._pending.items()):
                if now - p.last_s >= self.ack_timeout_s:
                    if p.tries > self.retries:
                        del self._pending[cid]
                        self._stats.command_timeouts += 1
                        self.parser.out.commands.append(CommandResult(cid, p.command.opcode, "timeout", b"",
                                                                      now - p.first_s))
                    else:
                        p.tries += 1
                        p.last_s = now
                        self._stats.retries += 1
                        resend.append(p.command)
            if now - self._errors_at >= ERRORS_EVERY_S:
                self._errors_at = now
                snap = self._snapshot()
                counts = {k: getattr(snap, k) for k in ERROR_KEYS}
                delta = {k: v - self._errors_last.get(k, 0) for k, v in counts.items()}
                if any(delta.values()):
                    self._errors_last = counts
                    self.parser.event("link_errors", now, source=self.source, **delta)
        for cmd in resend:
            self._send(cmd)

    def _snapshot(self) -> LinkStats:
        return replace(self.parser.snapshot(), lost_now=self._lost_since is not None)


def _is_pty_slave(fd: int) -> bool:
    """Whether ``fd`` is a pseudo-terminal's slave (Linux's /dev/pts/N: a character device of major 136..143)."""
    try:
        st = os.fstat(fd)
    except OSError:
        return False
    return stat.S_ISCHR(st.st_mode) and os.major(st.st_rdev) in PTY_SLAVE_MAJORS
