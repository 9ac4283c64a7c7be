"""The hardware emulator: the rig's devices (the cameras' DSPs and the sensor card) as the link sees them.

A :class:`DeviceSource` says what the devices would send and when (device time): :func:`twin_source` runs the
virtual rig on a maneuver and its three virtual cameras' centroid view; :func:`frames_source` plays recorded
exposures (a recorded LED stream's frames, ``tracking.replay.read_frames``) with their controls. The
:class:`Emulator` sends it as the hardware would: a :class:`~mechanical.link.protocol.Hello` first, heartbeats at
``[link] heartbeat_hz``, every message numbered in one sequence of one epoch, at the real rate (paced to the wall
clock, ``rate`` times as fast with the ``rate`` fault), answering the host's commands, through a
:class:`~mechanical.link.faults.FaultInjector` when faults are asked for.

Ports (the device's end): :class:`PtyPort` (a fresh pseudo-terminal pair; the host opens its slave's path, or a
stable link to it that survives a disconnect), :class:`SocketServerPort` (listens on 127.0.0.1 unless told
otherwise; the host opens ``socket://host:port``), :class:`UrlPort` (any ``serial_for_url`` URL: a real port with a
null-modem cable to the host). :func:`start_emulator` runs one on a fresh pty in a thread and returns the URL to
open.
"""

from __future__ import annotations

import math
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mechanical.errors import MechanicalError
from mechanical.link.faults import Delivery, FaultInjector, FaultRecord, FaultSpec, Piece
from mechanical.link.framing import Deframer, encode_frame
from mechanical.link.protocol import (
    MAX_SPOTS,
    Ack,
    CentroidPacket,
    Command,
    Heartbeat,
    Hello,
    Message,
    MsgType,
    Opcode,
    SensorPacket,
    Status,
    decode,
    encode,
)
from mechanical.link.sensors import LinkDescription, load_link_description

__all__ = ["DeviceSource", "DeviceTick", "Emulator", "EmulatorError", "EmulatorHandle", "EmulatorReport",
           "MemoryPort", "PtyPort", "SocketServerPort", "UrlPort", "frames_source", "start_emulator", "twin_source"]

WRITE_WAIT_S = 0.05  # how long a write waits for room in the host's buffer before the rest of the frame is lost
_TYPE_NAMES: dict[int, str] = {}  # message type -> its name in the report's counts


class EmulatorError(MechanicalError):
    """The emulator cannot start or run (a port that cannot be made, a source without frames)."""


@dataclass(frozen=True)
class DeviceTick:
    """What the devices send at device time ``t_us`` (µs): centroid and sensor packets."""

    t_us: int
    messages: list[Message]


@dataclass
class DeviceSource:
    """What the devices send, in device-time order.

    Attributes:
        name: the device's name in its :class:`Hello`. n_cameras: cameras. camera_hz, sensor_hz: their rates, Hz.
        duration_s: device time the source covers, s (None: it runs until stopped). ticks: the ticks, in order.
    """

    name: str
    n_cameras: int
    camera_hz: float
    sensor_hz: float
    duration_s: float | None
    ticks: Iterable[DeviceTick] = field(repr=False)

    def prepare(self, progress: Callable[[float], None] | None = None) -> DeviceSource:
        """Compute every tick now (a source that cannot keep real time on a busy machine, the twin's cameras, then
        plays at its rate); ``progress`` is called with the device time reached. Only for a source with an end.

        Raises:
            EmulatorError: the source has no end (``duration_s`` None).
        """
        if self.duration_s is None:
            raise EmulatorError(f"{self.name}: a source without an end cannot be prepared")
        ticks = []
        for tick in self.ticks:
            ticks.append(tick)
            if progress is not None and len(ticks) % 250 == 0:
                progress(tick.t_us * 1e-6)
        self.ticks = ticks
        return self


def _timeline(camera_hz: float, sensor_hz: float, end_s: float | None,
              camera: Callable[[int, float], list[Message]],
              sensors: Callable[[float], list[Message]]) -> Iterator[DeviceTick]:
    """Camera exposures at k / camera_hz and sensor samples at j / sensor_hz, merged in time, up to ``end_s``."""
    k = j = 0
    end = math.inf if end_s is None else end_s + 1e-9
    while True:
        tc = k / camera_hz
        ts = j / sensor_hz if sensor_hz > 0 else math.inf
        t = min(tc, ts)
        if t > end:
            return
        msgs: list[Message] = []
        if tc == t:
            msgs += camera(k, tc)
            k += 1
        if ts == t:
            msgs += sensors(ts)
            j += 1
        yield DeviceTick(int(round(t * 1e6)), msgs)


class _SensorCard:
    """The sensor card's samples: every channel's raw value from ``values`` (control name -> physical value) where a
    sensor drives that control, else the sensor's rest value. A channel's raw value is computed again only when its
    physical value changes (the calibration is a pure function, and most channels rest for a whole session)."""

    def __init__(self, description: LinkDescription):
        self.sensors = description.sensors
        # a sensor that drives no control sends its rest value's raw value, always: those once, in the card's channel
        # order (a packet's order), the others filled in at each sample
        self._rest = {s.channel: s.to_raw(s.rest) for s in self.sensors}
        self._driven = [s for s in self.sensors if s.control]
        self._last: list[tuple[Any, int] | None] = [None] * len(self._driven)

    def packet(self, t: float, values: dict[str, Any]) -> SensorPacket:
        """The sample at device time ``t`` (s)."""
        raw, last = self._rest.copy(), self._last
        for i, s in enumerate(self._driven):
            v = values.get(s.control, s.rest)
            m = last[i]
            if m is None or type(m[0]) is not type(v) or not m[0] == v:
                m = last[i] = (v, s.to_raw(v))
            raw[s.channel] = m[1]
        return SensorPacket(int(round(t * 1e6)), raw)


def twin_source(rig: Any, maneuver: Any, description: LinkDescription | None = None, sensor: Any = None,
                seed: int = 0, camera_hz: float | None = None, duration_s: float | None = None) -> DeviceSource:
    """The virtual rig running ``maneuver``, seen by its cameras' DSPs, with its hand controls on the sensor card.

    The twin is stepped once an exposure (its gimbal's step is exact under the held input), each camera sends the
    centroid view of :class:`mechanical.virtual_cameras.VirtualCameras` (the DSP's: spots in raster order, unlabelled);
    the forceps' jaw goes to the sensor that drives ``jaw``, every other sensor sends its rest value.

    Args:
        rig: a :class:`mechanical.rig.Rig`. maneuver: a :class:`mechanical.maneuvers.Maneuver`.
        description: the link's description (rates, sensors); default the built-in one.
        sensor: a :class:`mechanical.virtual_cameras.SensorSpec` (default: its defaults). seed: the cameras' noise.
        camera_hz: the exposure rate, Hz (default ``[link] camera_hz``).
        duration_s: device time to run, s (default: the maneuver's length).
    """
    from mechanical.twin import VirtualRig
    from mechanical.virtual_cameras import VirtualCameras

    description = description or load_link_description()
    cfg = description.settings
    hz = camera_hz or cfg.camera_hz
    vrig = VirtualRig(rig, maneuver)
    cams = VirtualCameras(rig, sensor, seed=seed)
    exposure_us = cfg.exposure_us
    state = {"jaw": 1.0}

    def camera(k: int, t: float) -> list[Message]:
        rs = vrig.state if k == 0 else vrig.step(t - vrig.t)
        tool = rs.instruments["tool"]
        state["jaw"] = tool.jaw_opening if tool.kind == "forceps" else 1.0
        return [CentroidPacket(c.camera, k, int(round(t * 1e6)), exposure_us, c.spots)
                for c in cams.observe(rs, k, t)]

    end = maneuver.duration_s if duration_s is None else duration_s
    card = _SensorCard(description)
    return DeviceSource(f"ocusim emulator: twin, {maneuver.name}", len(rig.cameras), hz, cfg.sensor_hz, end,
                        _timeline(hz, cfg.sensor_hz, end, camera, lambda t: [card.packet(t, state)]))


def frames_source(frames: Iterable[Any], n_cameras: int, camera_hz: float,
                  description: LinkDescription | None = None, controls: Iterable[dict] = (),
                  duration_s: float | None = None, name: str = "ocusim emulator: stream") -> DeviceSource:
    """Recorded exposures played as the cameras' DSPs sent them, with the recorded controls on the sensor card.

    Args:
        frames: exposures in order, each with ``frame`` (int), ``t`` (s) and ``spots`` (per camera an (N, 4) array, or
            None where that camera sent nothing: no packet is sent for it), e.g. ``tracking.replay.read_frames``.
        n_cameras: the cameras. camera_hz: the exposure rate, Hz (the stream's).
        description: the link's description; default the built-in one.
        controls: ``{"t": s, "values": {control: value}}`` changes in time order (a session's ``/controls``); each
            sensor driving a control sends its latest value, the others their rest values.
        duration_s: stop after this much device time, s (default: the last frame).
    """
    description = description or load_link_description()
    cfg = description.settings
    pending = iter(controls)
    nxt = next(pending, None)
    values: dict[str, Any] = {}
    card = _SensorCard(description)

    def sensors_at(t: float) -> list[Message]:
        nonlocal nxt
        while nxt is not None and float(nxt["t"]) <= t + 1e-9:
            values.update(nxt["values"])
            nxt = next(pending, None)
        return [card.packet(t, values)]

    def ticks() -> Iterator[DeviceTick]:
        j = 0
        for f in frames:
            t = float(f.t)
            if duration_s is not None and t > duration_s + 1e-9:
                return
            while cfg.sensor_hz > 0 and j / cfg.sensor_hz < t - 1e-9:
                ts = j / cfg.sensor_hz
                yield DeviceTick(int(round(ts * 1e6)), sensors_at(ts))
                j += 1
            t_us = int(round(t * 1e6))
            yield DeviceTick(t_us, [CentroidPacket(i, int(f.frame), t_us, cfg.exposure_us,
                                                   np.asarray(s, dtype=float).reshape(-1, 4))
                                    for i, s in enumerate(f.spots) if s is not None])

    return DeviceSource(name, n_cameras, camera_hz, cfg.sensor_hz, duration_s, ticks())


# --- ports: the device's end -------------------------------------------------------------------------------------

class DevicePort(Protocol):
    """The device's end of a link."""

    url: str

    def write(self, data: bytes) -> int | None: ...  # bytes written; None: no host there (nothing sent)

    def read(self) -> bytes: ...  # what the host sent (never blocks)

    def disconnect(self) -> None: ...

    def reconnect(self) -> None: ...

    def close(self) -> None: ...


class PtyPort:
    """A pseudo-terminal pair: the emulator writes the master, the host opens :attr:`url` (the slave's path, or
    ``link``: a symbolic link to it kept at one path across :meth:`disconnect` and :meth:`reconnect`, as a USB serial
    adapter plugged in again comes back at its old name).

    The slave is put in raw mode before anyone opens it (no echo, no line editing: the bytes pass as they are), and
    the emulator keeps it open, so what it sends while no host reads stays in the pty's buffer until that is full
    (then the rest of a frame is lost, as a UART's bytes are when nobody takes them).
    """

    def __init__(self, link: str | Path | None = None, write_wait_s: float = WRITE_WAIT_S):
        self._link = None if link is None else Path(link)
        self.write_wait_s = write_wait_s
        self._overflowing = False
        self.master = self.slave = -1
        self._open()

    def _open(self) -> None:
        import tty

        try:
            m, s = os.openpty()
        except OSError as e:
            raise EmulatorError(f"cannot make a pseudo-terminal pair: {e.strerror or e}") from e
        tty.setraw(s)
        os.set_blocking(m, False)
        self.master, self.slave = m, s
        name = os.ttyname(s)
        if self._link is not None:
            tmp = self._link.with_name(self._link.name + f".{os.getpid()}.tmp")
            try:
                if tmp.is_symlink():
                    tmp.unlink()
                os.symlink(name, tmp)
                os.replace(tmp, self._link)
            except OSError as e:
                self._close_fds()
                raise EmulatorError(f"pty:{self._link}: cannot make the link to {name}: {e.strerror or e}") from e
        self.url = str(self._link) if self._link is not None else name
        self.tty = name

    def write(self, data: bytes) -> int | None:
        if self.master < 0:
            return None
        # Wait for room only while the host keeps up: once a write found the buffer full for write_wait_s, the
        # next ones do not wait (a UART's bytes are lost when nobody takes them) until one goes through whole.
        wait = 0.0 if self._overflowing else self.write_wait_s
        done, deadline = 0, time.monotonic() + wait
        view = memoryview(data)
        while done < len(data):
            try:
                done += os.write(self.master, view[done:])
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                select.select([], [self.master], [], min(left, 0.005))
            except OSError:
                break
        self._overflowing = done < len(data)
        return done

    def read(self) -> bytes:
        if self.master < 0:
            return b""
        try:
            return os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return b""

    def disconnect(self) -> None:
        """The port goes away: the host's reads fail; a link path points nowhere."""
        if self._link is not None:  # first: a host following the link must not reach the pty's number once freed
            try:
                self._link.unlink()
            except OSError:
                pass
        self._close_fds()

    def reconnect(self) -> None:
        """A fresh pair, at the same link path (when there is one)."""
        if self.master < 0:
            self._open()

    def _close_fds(self) -> None:
        for fd in (self.master, self.slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = -1

    def drain(self, timeout_s: float = 1.0) -> bool:
        """Wait until the host has read what was sent (or ``timeout_s``): closing the master discards what the
        slave has not read yet. Whether it was all read."""
        import fcntl
        import termios

        deadline = time.monotonic() + timeout_s
        empty = 0
        while self.slave >= 0:
            time.sleep(0.01)
            try:
                waiting = struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"))[0]
            except OSError:
                return False
            # bytes written may still be on their way to the slave's queue (the tty's buffers are flushed by the
            # kernel's work queue): empty twice, 10 ms apart, counts as read
            empty = empty + 1 if waiting == 0 else 0
            if empty >= 2:
                return True
            if time.monotonic() > deadline:
                return False
        return False

    def close(self) -> None:
        """Close the pair once the host has read what was sent (up to a second)."""
        self.drain()
        self.disconnect()


class SocketServerPort:
    """A TCP server for one host at a time: the host opens ``socket://HOST:PORT`` (:attr:`url`).

    Listens on 127.0.0.1 unless ``host`` says otherwise (the protocol authenticates no one). While no host is
    connected, what the device sends goes nowhere (``write`` returns None).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        try:
            self.server = socket.create_server((host, port))
        except OSError as e:
            raise EmulatorError(f"socket://{host}:{port}: cannot listen: {e.strerror or e}") from e
        self.server.setblocking(False)
        self.host, self.port = host, self.server.getsockname()[1]
        self.url = f"socket://{host}:{self.port}"
        self.client: socket.socket | None = None
        self._refusing = False

    def _accept(self) -> None:
        if self.client is not None or self._refusing:
            return
        try:
            c, _ = self.server.accept()
        except (BlockingIOError, OSError):
            return
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client = c

    def write(self, data: bytes) -> int | None:
        self._accept()
        if self.client is None:
            return None
        done, deadline = 0, time.monotonic() + WRITE_WAIT_S
        while done < len(data):
            try:
                done += self.client.send(data[done:])
            except BlockingIOError:
                if time.monotonic() > deadline:
                    break
                select.select([], [self.client], [], 0.005)
            except OSError:
                self._drop()
                break
        return done

    def read(self) -> bytes:
        self._accept()
        if self.client is None:
            return b""
        try:
            data = self.client.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            self._drop()
            return b""
        if not data:
            self._drop()  # the host hung up; the next one may connect
        return data

    def _drop(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def disconnect(self) -> None:
        self._drop()
        self._refusing = True

    def reconnect(self) -> None:
        self._refusing = False

    def close(self) -> None:
        """Close after what was sent: the host's unread bytes are taken first (a socket closed with data unread
        resets the connection, and the host may lose the last frames in flight)."""
        c = self.client
        if c is not None:
            try:
                while c.recv(65536):
                    pass
            except OSError:
                pass
            try:
                c.shutdown(socket.SHUT_WR)
            except OSError:
                pass
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                try:
                    if c.recv(65536) == b"":
                        break
                except BlockingIOError:
                    time.sleep(0.005)
                except OSError:
                    break
        self._drop()
        self.server.close()


class MemoryPort:
    """A port in memory: what the device writes collects in :attr:`data`; :meth:`host_write` queues what a host
    would send (benchmarks, tests of what a source puts on the wire)."""

    url = "memory"

    def __init__(self) -> None:
        self.data = bytearray()
        self._incoming = bytearray()

    def host_write(self, data: bytes) -> None:
        """Queue bytes as if the host had sent them."""
        self._incoming += data

    def write(self, data: bytes) -> int | None:
        self.data += data
        return len(data)

    def read(self) -> bytes:
        out, self._incoming = bytes(self._incoming), bytearray()
        return out

    def disconnect(self) -> None:
        pass

    def reconnect(self) -> None:
        pass

    def close(self) -> None:
        pass


class UrlPort:
    """Any ``serial.serial_for_url`` URL as the device's end (a real serial port wired to the host's)."""

    def __init__(self, url: str, baudrate: int = 3_000_000):
        self.url, self.baudrate = url, baudrate
        self._port = None
        self.reconnect()
        if self._port is None:
            raise EmulatorError(f"{url}: cannot open the device's end of the link ({self._why})")

    def write(self, data: bytes) -> int | None:
        if self._port is None:
            return None
        try:
            return self._port.write(data)
        except Exception:  # noqa: BLE001 - pyserial raises its own and OSError; the frame is lost either way
            return 0

    def read(self) -> bytes:
        if self._port is None:
            return b""
        try:
            return self._port.read(self._port.in_waiting or 0)
        except Exception:  # noqa: BLE001
            return b""

    def disconnect(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    def reconnect(self) -> None:
        import serial

        if self._port is not None:
            return
        try:
            self._port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0, write_timeout=WRITE_WAIT_S)
        except (serial.SerialException, OSError, ValueError) as e:
            self._why = str(e).splitlines()[0] if str(e) else type(e).__name__

    def close(self) -> None:
        self.disconnect()


# --- the emulator ------------------------------------------------------------------------------------------------

@dataclass
class EmulatorReport:
    """What an emulator run did.

    Attributes:
        sent: frames the port took whole, by message type (``centroids``, ``sensors``, ``heartbeat``, ``hello``,
        ``ack``): a frame duplicated by a fault counts twice, one damaged or cut short by a fault counts (its bytes
        went out).
        frames: frames numbered in all (the next sequence number). bytes: bytes written.
        not_sent: frames numbered but not put on the line whole, by why: ``no_host`` (no host connected: the port
        took nothing), ``overflow`` (the host's buffer full: the frame lost, or the rest of it), ``silence`` and
        ``disconnect`` (withheld by those injected faults); and ``stopped``: frames not streamed (nor numbered)
        while a command had stopped streaming.
        faults: faults injected, by kind: per-frame faults a frame each (``drop``, ``dup``, ...), ``silence`` and
        ``disconnect`` a window each (the frames they withheld are in ``not_sent``); nothing else.
        commands: commands taken, by opcode name. rx_corrupt: host chunks refused.
        device_s: device time played, s. wall_s: wall time, s. behind_s: the most the emulator fell behind its
        schedule, s. epoch: its epoch. spots_dropped: spots beyond the 255 a packet holds (the faintest).
    """

    sent: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    bytes: int = 0
    not_sent: dict[str, int] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    commands: dict[str, int] = field(default_factory=dict)
    rx_corrupt: int = 0
    device_s: float = 0.0
    wall_s: float = 0.0
    behind_s: float = 0.0
    epoch: int = 0
    spots_dropped: int = 0

    def to_json(self) -> dict:
        """The report as plain JSON."""
        from dataclasses import asdict

        return asdict(self)


class Emulator:
    """Plays a :class:`DeviceSource` over a port as the hardware would (see the module's text).

    Args:
        source: what to send. port: the device's end (:class:`PtyPort`, :class:`SocketServerPort`, :class:`UrlPort`).
        description: the link's description (heartbeat rate); default the built-in one.
        faults: faults to inject (None: none). seed: the injector's seed (and the epoch's, unless ``epoch``).
        realtime: pace to the wall clock (False: as fast as the port takes it).
        keep_log: keep the injector's full log, every message numbered (:attr:`sent_log`) and every byte written
            (:attr:`wire`), for tests.
        on_record: called as the run goes with each fault injected (a :class:`FaultRecord`) and each frame put on
            the line (a :class:`Delivery`: its bytes as written; not intact when a fault damaged it or the port took
            only part of it); nothing is kept for it (a long run's log, written as it comes).
        epoch: the device's epoch byte (default: drawn from ``seed``).
        wait_for_start: power up stopped: send only the hello, heartbeats and acks until the host sends ``START``;
            the source's time starts then.
    """

    def __init__(self, source: DeviceSource, port: DevicePort, description: LinkDescription | None = None,
                 faults: FaultSpec | None = None, seed: int = 0, realtime: bool = True, keep_log: bool = False,
                 epoch: int | None = None, wait_for_start: bool = False,
                 on_record: Callable[[FaultRecord | Delivery], None] | None = None):
        self.source, self.port = source, port
        self.description = description or load_link_description()
        self.faults = faults or FaultSpec()
        self.on_record = on_record
        self.injector = (FaultInjector(self.faults, seed, keep_log, on_record) if self.faults.any_frame_faults
                         else None)
        self.realtime = realtime
        self.epoch = (seed * 2654435761 + 97) % 256 if epoch is None else epoch
        self.report = EmulatorReport(epoch=self.epoch)
        self.seq = 0
        self.streaming = not wait_for_start
        # with wait_for_start: the wall time it waited, powered up stopped, s, and whether the host's START came
        # then (a later STOP sets ``streaming`` back: it says nothing of the wait)
        self.waited_s = 0.0
        self.start_came: bool | None = None
        self.exposure_us = self.description.settings.exposure_us
        self.outputs: dict[int, int] = {}
        self.wire: bytearray | None = bytearray() if keep_log else None  # every byte written, for tests
        self.sent_log: list[tuple[int, Message]] | None = [] if keep_log else None  # (seq, message) numbered
        self._deframer = Deframer()
        self._host_epoch: int | None = None
        self._acked: dict[int, Ack] = {}
        self._rx_ok = 0
        self._disconnected = False
        self._silence: tuple[float, float] | None = None  # the silence window last counted
        self._batch: list[Piece] | None = None

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None,
            progress: Callable[[float], None] | None = None) -> EmulatorReport:
        """Send the source until its end, ``duration_s`` of device time, or ``stop`` is set; the report."""
        stop = stop or threading.Event()
        src, rate = self.source, self.faults.rate
        hb_hz = self.description.settings.heartbeat_hz
        next_hb = 0
        end = duration_s if duration_s is not None else src.duration_s
        last_progress = 0.0
        self._send(self._hello())
        if not self.streaming:
            self._armed(stop, hb_hz)
        t0 = time.monotonic()
        try:
            for tick in src.ticks:
                t = tick.t_us * 1e-6
                if end is not None and t > end + 1e-9 or stop.is_set():
                    break
                if self.realtime:
                    delay = t0 + t / rate - time.monotonic()
                    if delay > 0:
                        if stop.wait(delay):
                            break
                    else:
                        self.report.behind_s = max(self.report.behind_s, -delay)
                self.report.device_s = t
                self._connection(t)
                self._batch = []
                self._commands()
                while next_hb / hb_hz <= t + 1e-9:
                    self._send(self._heartbeat(next_hb / hb_hz))
                    next_hb += 1
                for msg in tick.messages:
                    if isinstance(msg, CentroidPacket):
                        msg = self._as_dsp(msg)
                    self._send(msg, streamed=True)
                self._flush()
                if progress is not None and time.monotonic() - last_progress > 0.2:
                    last_progress = time.monotonic()
                    progress(t)
        finally:
            self._batch = None
            if self.injector is not None:
                self._write(self.injector.flush_pieces())
            self.report.wall_s = time.monotonic() - t0
            if self.injector is not None:
                self.report.faults.update(self.injector.counts)  # its kinds are not the windows' kinds
        return self.report

    def _as_dsp(self, p: CentroidPacket) -> CentroidPacket:
        """The packet as the DSP sends it: at the exposure time set by command, at most :data:`MAX_SPOTS` spots
        (the brightest, in their order; the rest counted in ``report.spots_dropped``)."""
        spots = p.spots
        if len(spots) > MAX_SPOTS:
            keep = np.sort(np.argsort(-spots[:, 2], kind="stable")[:MAX_SPOTS])
            self.report.spots_dropped += len(spots) - MAX_SPOTS
            spots = spots[keep]
        if spots is p.spots and p.exposure_us == self.exposure_us:
            return p
        return CentroidPacket(p.camera, p.frame, p.t_us, self.exposure_us, spots)

    def _armed(self, stop: threading.Event, hb_hz: float) -> None:
        """Stopped at power-up: heartbeats (device time 0) and commands only, until a ``START`` (or ``stop``)."""
        t0 = began = time.monotonic()
        while not self.streaming and not stop.is_set():
            self._commands()
            if time.monotonic() - t0 >= 1.0 / hb_hz:
                t0 = time.monotonic()
                self._send(self._heartbeat(0.0))
            stop.wait(0.002)
        self.waited_s = time.monotonic() - began
        self.start_came = self.streaming

    def _connection(self, t: float) -> None:
        window = next(((at, d) for at, d in self.faults.disconnects if at <= t < at + d), None)
        down = window is not None
        if down and not self._disconnected:
            self.port.disconnect()
            self._disconnected = True
            self._deframer.reset()
            self._window("disconnect", window)
        elif not down and self._disconnected:
            self.port.reconnect()
            self._disconnected = False

    def _commands(self) -> None:
        data = self.port.read()
        if not data:
            return
        before = self._deframer.stats.corrupt
        for f in self._deframer.feed(data):
            msg = decode(f.type, f.payload)
            if f.type != MsgType.COMMAND or not isinstance(msg, Command):
                self.report.rx_corrupt += 1
                continue
            self._rx_ok += 1
            if f.epoch != self._host_epoch:  # a new host: its command ids start again
                self._host_epoch = f.epoch
                self._acked.clear()
            self._send(self._execute(msg))
        self.report.rx_corrupt += self._deframer.stats.corrupt - before

    def _execute(self, cmd: Command) -> Ack:
        name = Opcode(cmd.opcode).name if cmd.opcode in Opcode._value2member_map_ else f"opcode {cmd.opcode}"
        self._count(self.report.commands, name)
        if cmd.opcode == Opcode.IDENTIFY:
            self._send(self._hello())
            return Ack(cmd.command_id, cmd.opcode, Status.OK)
        done = self._acked.get(cmd.command_id)
        if done is not None and done.opcode == cmd.opcode:
            return done  # sent again because the ack was lost: answered again, not done twice
        ack = self._do(cmd)
        self._acked[cmd.command_id] = ack
        if len(self._acked) > 1024:
            self._acked.pop(next(iter(self._acked)))
        return ack

    def _do(self, cmd: Command) -> Ack:
        op, args, cid = cmd.opcode, cmd.args, cmd.command_id
        if op == Opcode.PING:
            return Ack(cid, op, Status.OK if not args else Status.BAD_ARGS)
        if op in (Opcode.START, Opcode.STOP):
            if args:
                return Ack(cid, op, Status.BAD_ARGS)
            self.streaming = op == Opcode.START
            return Ack(cid, op, Status.OK)
        if op == Opcode.SET_EXPOSURE:
            if len(args) != 4:
                return Ack(cid, op, Status.BAD_ARGS)
            (us,) = struct.unpack("<I", args)
            if not 1 <= us <= 1_000_000:
                return Ack(cid, op, Status.BAD_ARGS)
            self.exposure_us = us
            return Ack(cid, op, Status.OK, args)
        if op == Opcode.SET_OUTPUT:
            if len(args) != 3:
                return Ack(cid, op, Status.BAD_ARGS)
            ch, value = struct.unpack("<BH", args)
            if value > 4095:
                return Ack(cid, op, Status.BAD_ARGS)
            self.outputs[ch] = value
            return Ack(cid, op, Status.OK, args)
        return Ack(cid, op, Status.UNKNOWN)

    def _hello(self) -> Hello:
        s = self.source
        return Hello(s.name[:60], s.n_cameras, s.camera_hz, s.sensor_hz, self.description.settings.heartbeat_hz,
                     len(self.description.sensors))

    def _heartbeat(self, t: float) -> Heartbeat:
        return Heartbeat(int(round(t * 1e6)), self.streaming, self.seq, self._rx_ok, self.report.rx_corrupt)

    def _window(self, kind: str, window: tuple[float, float]) -> None:
        """A ``silence`` or ``disconnect`` window begun: one fault injected."""
        self._count(self.report.faults, kind)
        if self.on_record is not None:
            self.on_record(FaultRecord(None, kind, {"at_s": window[0], "for_s": window[1]}))

    def _send(self, msg: Message, streamed: bool = False) -> None:
        """Number ``msg`` and put it on the line (or log why not)."""
        if streamed and not self.streaming:
            self._count(self.report.not_sent, "stopped")
            return  # not numbered: a stopped device sends nothing
        msg_type, payload = encode(msg)
        seq = self.seq
        self.seq = (self.seq + 1) % 2**32
        self.report.frames += 1
        name = _TYPE_NAMES.get(msg_type)
        if name is None:
            name = _TYPE_NAMES[msg_type] = MsgType(msg_type).name.lower()
        if self.sent_log is not None:
            self.sent_log.append((seq, msg))
        wire = encode_frame(msg_type, self.epoch, seq, payload)
        t = self.report.device_s
        if self.faults.silences and self.faults.silent_at(t):
            window = next((at, d) for at, d in self.faults.silences if at <= t < at + d)
            if window != self._silence:
                self._silence = window
                self._window("silence", window)
            self._not_sent("silence")
            return
        if self._disconnected:
            self._not_sent("disconnect")
            return
        if self.injector is not None:
            self._write(self.injector.pieces(seq, wire, name))
        else:
            self._write([Piece(seq, name, wire, True)])

    def _write(self, pieces: list[Piece]) -> None:
        if not pieces:
            return
        if self._batch is not None:
            self._batch.extend(pieces)
            return
        self._put(pieces)

    def _flush(self) -> None:
        """Write the tick's frames at once (a device sends an exposure's packets in one burst)."""
        batch, self._batch = self._batch, None
        if batch:
            self._put(batch)

    def _put(self, pieces: list[Piece]) -> None:
        """Write ``pieces`` at once; count each frame the port took whole as sent, the others as not sent."""
        data = pieces[0].wire if len(pieces) == 1 else b"".join(p.wire for p in pieces)
        n = self.port.write(data)
        if n is None:
            for p in pieces:
                if p.seq is not None:
                    self._not_sent("no_host")
            return
        self.report.bytes += n
        if self.wire is not None:
            self.wire += data[:n]
        sent, record, end = self.report.sent, self.on_record, 0
        for p in pieces:
            start, end = end, end + len(p.wire)
            if p.seq is None:
                continue
            if end <= n:
                sent[p.tag] = sent.get(p.tag, 0) + 1
                if record is not None:
                    record(Delivery(p.seq, p.intact, p.wire))
                continue
            self._not_sent("overflow")
            if record is not None and start < n:  # the start of it went: a frame cut short on the line
                record(Delivery(p.seq, False, p.wire[:n - start]))

    def _not_sent(self, why: str) -> None:
        self._count(self.report.not_sent, why)

    @staticmethod
    def _count(d: dict[str, int], key: str) -> None:
        d[key] = d.get(key, 0) + 1


@dataclass
class EmulatorHandle:
    """A running emulator: :attr:`url` for the reader; :meth:`stop` ends it (and returns its report)."""

    url: str
    emulator: Emulator
    thread: threading.Thread
    stop_event: threading.Event
    port: Any

    def stop(self, timeout_s: float = 5.0) -> EmulatorReport:
        """Stop sending, close the port; the report."""
        self.stop_event.set()
        self.thread.join(timeout_s)
        self.port.close()
        return self.emulator.report

    @property
    def running(self) -> bool:
        """Whether it is still sending."""
        return self.thread.is_alive()


def start_emulator(source: DeviceSource, faults: FaultSpec | None = None, seed: int = 0,
                   description: LinkDescription | None = None, link: str | Path | None = None,
                   duration_s: float | None = None, realtime: bool = True, keep_log: bool = False,
                   port: Any = None) -> EmulatorHandle:
    """An emulator sending ``source`` on a fresh pty pair (or ``port``), in a thread: open ``handle.url``.

    Args:
        source: what to send (:func:`twin_source`, :func:`frames_source`).
        faults, seed, description, realtime, keep_log: see :class:`Emulator`.
        link: a path for a stable link to the pty's slave (survives a ``disconnect`` fault).
        duration_s: device time to run, s (default: the source's).
        port: another device port instead of a pty (:class:`SocketServerPort`, :class:`UrlPort`).
    """
    port = port if port is not None else PtyPort(link)
    emu = Emulator(source, port, description, faults, seed, realtime, keep_log)
    stop = threading.Event()
    thread = threading.Thread(target=emu.run, args=(duration_s, stop), name="link emulator", daemon=True)
    thread.start()
    return EmulatorHandle(port.url, emu, thread, stop, port)
