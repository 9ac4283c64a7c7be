"""Bytes in, messages out: the host's parsing of the link, without a port or a thread.

:class:`LinkParser` cuts the bytes into frames (:class:`mechanical.link.framing.Deframer`: a corrupt frame is dropped
and counted, never delivered), classifies each by sequence number (:class:`mechanical.link.sequence.SequenceTracker`:
lost, repeated, out of order; a repeated or stale frame is not delivered again), decodes it, groups centroid packets
into exposures (:class:`mechanical.link.assembler.ExposureAssembler`) and converts sensor channels to physical units
(the :class:`mechanical.link.sensors.LinkDescription`). :class:`mechanical.link.reader.LinkReader` runs one in its
thread; the benchmark runs one on bytes in memory.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from mechanical.link.assembler import ExposureAssembler, LinkExposure
from mechanical.link.framing import VERSION, Deframer, RawFrame
from mechanical.link.protocol import Ack, CentroidPacket, Hello, MsgType, SensorPacket, decode
from mechanical.link.sensors import LinkDescription, SensorValue, switch_pending_cap
from mechanical.link.sequence import SequenceTracker

__all__ = ["CLOCK_WINDOW_S", "MAX_QUEUED", "CommandResult", "LinkEvent", "LinkParser", "LinkStats", "LinkUpdate"]

MAX_QUEUED = 100_000  # exposures waiting for a poll; beyond, the oldest are dropped (and counted)
CLOCK_WINDOW_S = 0.25
_TYPE_NAMES = {t.value: t.name.lower() for t in MsgType}


@dataclass(frozen=True)
class LinkEvent:
    """Something the session should record: ``kind`` (``input_lost``, ``input_recovered``, ``link_errors``,
    ``device_hello``), when (``arrival_s``, monotonic s), ``data`` (the data of the kind's schema in
    ``ocusim.events``)."""

    kind: str
    arrival_s: float
    data: dict


@dataclass(frozen=True)
class CommandResult:
    """The outcome of a command: ``status`` ``ok``, ``unknown``, ``bad_args``, ``refused`` (the device's answer) or
    ``timeout`` (no ack after every try); ``result`` the ack's bytes; ``round_trip_s`` from the first send."""

    command_id: int
    opcode: int
    status: str
    result: bytes
    round_trip_s: float


@dataclass
class LinkStats:
    """What the link met since it opened.

    Attributes:
        bytes: bytes read. frames_ok: distinct frames received intact. corrupt: chunks dropped (COBS, length, CRC,
        cut off by a closing port); corrupt_reasons: by reason. lost: sequence numbers never received. skipped:
        sequence numbers skipped at gaps (lost + those that came late). repeated, out_of_order, stale, resets: see
        :mod:`mechanical.link.sequence`. unsupported: intact frames of another protocol version. malformed: intact
        frames whose payload does not fit its type. by_type: intact frames by message type. exposures: exposures
        handed on; incomplete_exposures: of which some camera's packet was missing; missing_packets,
        late_packets, duplicate_packets, camera_out_of_range: see :class:`ExposureAssembler`. sensor_packets;
        unknown_channels: channels the device sends that no sensor of the description reads. dropped_unread:
        exposures dropped because nobody polled. switch_changes_unread: a switch's oldest changes dropped because
        nobody polled while more than ``mechanical.link.switch_pending_cap`` of them came (the newest kept).
        clock_ratio: device seconds of exposures per second of their arrival over the last :data:`CLOCK_WINDOW_S` or
        more (1: the device keeps its rate; 2: it sends twice as fast as its clock says; None before a window
        passed). opens: times the port was opened; lost_times: times
        the device was lost; lost_now. commands, acks, command_timeouts, retries: commands sent, answered, never
        answered, sent again.
    """

    bytes: int = 0
    frames_ok: int = 0
    corrupt: int = 0
    corrupt_reasons: dict[str, int] = field(default_factory=dict)
    lost: int = 0
    skipped: int = 0
    repeated: int = 0
    out_of_order: int = 0
    stale: int = 0
    resets: int = 0
    unsupported: int = 0
    malformed: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    exposures: int = 0
    incomplete_exposures: int = 0
    missing_packets: int = 0
    late_packets: int = 0
    duplicate_packets: int = 0
    camera_out_of_range: int = 0
    sensor_packets: int = 0
    unknown_channels: int = 0
    dropped_unread: int = 0
    switch_changes_unread: int = 0
    clock_ratio: float | None = None
    opens: int = 0
    lost_times: int = 0
    lost_now: bool = False
    commands: int = 0
    acks: int = 0
    command_timeouts: int = 0
    retries: int = 0

    def to_json(self) -> dict:
        """The statistics as plain JSON."""
        return asdict(self)


@dataclass
class LinkUpdate:
    """What arrived since the last poll: ``exposures`` in frame order, ``sensors`` the latest value of each sensor
    whose raw value changed (name -> value; every sensor at the first sample), ``switches`` every change of each
    ``switch`` sensor's value since the last poll (name -> its values in the device's sample order, the first sample's
    value first: a press and its release that both came between two polls are two values here, where ``sensors``
    holds the release only), ``switches_unread`` each switch's oldest changes dropped since the last poll because
    more than ``mechanical.link.switch_pending_cap`` came before it (name -> count; the newest kept, in
    ``switches``), ``events``, ``commands`` (results), ``hello`` (the device's last :class:`Hello`, when a new one
    came)."""

    exposures: list[LinkExposure] = field(default_factory=list)
    sensors: dict[str, SensorValue] = field(default_factory=dict)
    switches: dict[str, list[SensorValue]] = field(default_factory=dict)
    switches_unread: dict[str, int] = field(default_factory=dict)
    events: list[LinkEvent] = field(default_factory=list)
    commands: list[CommandResult] = field(default_factory=list)
    hello: Hello | None = None


class LinkParser:
    """Parses what a device sends (see the module's text); not thread-safe (the reader holds its lock).

    Args:
        description: the link's description (the sensors' calibration, the exposures' wait).
        n_cameras: the cameras whose packets make an exposure.

    Attributes:
        out: what :meth:`feed` produced since the last :meth:`take` (its ``sensors`` are filled by :meth:`take`).
        hello: the device's last :class:`Hello`. acks: acks received since the reader last took them,
        ``(ack, arrival_s)``.
    """

    def __init__(self, description: LinkDescription, n_cameras: int):
        self.description = description
        self.deframer = Deframer()
        self.sequence = SequenceTracker()
        self.assembler = ExposureAssembler(n_cameras, description.settings.assemble_wait_s)
        self.stats = LinkStats()
        self.out = LinkUpdate()
        self.hello: Hello | None = None
        self.acks: list[tuple[Ack, float]] = []
        self._queued = 0
        # channel -> (raw, device t, arrival) where its value last changed; the channels changed since the last take
        self._raw: dict[int, tuple[int, float, float]] = {}
        self._last_raw: dict[int, int] = {}
        self._changed: set[int] = set()
        self._unknown: set[int] = set()
        self._clock: tuple[float, float] | None = None  # (device t, arrival) where the clock window began
        self._values: dict[tuple[int, int], float | bool] = {}  # (channel, raw) -> physical, computed once
        # switch channels: the last value handed on, and each change since the last take ((raw, device t, arrival))
        self._switch_on: dict[int, bool] = {}
        self._edges: dict[int, list[tuple[int, float, float]]] = {}
        # at most a timeline's worth of them a switch between takes (a loop that stopped polling: the newest kept)
        self._edges_cap = switch_pending_cap(description.settings.sensor_hz)
        self._unread: dict[int, int] = {}  # the changes dropped so, a switch channel, since the last take

    def feed(self, data: bytes, now: float) -> int:
        """Parse ``data`` that arrived at ``now`` (monotonic s); the number of intact new frames it held (the
        device's sign of life)."""
        good = 0
        for f in self.deframer.feed(data):
            good += self._frame(f, now)
        return good

    def expire(self, now: float) -> None:
        """Hand on the exposures that have waited long enough for a missing camera."""
        if self.assembler.pending:
            self._push(self.assembler.expire(now))

    def flush(self, now: float, cut: bool = True) -> None:
        """Drop a partial frame (the port failed: counted ``cut`` when ``cut``) and hand on every pending
        exposure."""
        self.deframer.reset(cut)
        self._push(self.assembler.flush(now))

    def take(self) -> LinkUpdate:
        """What was produced since the last take; ``sensors`` holds each sensor whose raw value changed, ``switches``
        each switch's changes of value."""
        out, self.out, self._queued = self.out, LinkUpdate(), 0
        if self._changed:
            out.sensors = {v.name: v for v in (self._value(ch) for ch in sorted(self._changed)) if v is not None}
            self._changed = set()
        if self._edges:
            by = self.description.by_channel
            out.switches = {by[ch].name: [self._sample(ch, *e) for e in edges]
                            for ch, edges in sorted(self._edges.items())}
            self._edges = {}
        if self._unread:
            out.switches_unread = {self.description.by_channel[ch].name: n for ch, n in sorted(self._unread.items())}
            self._unread = {}
        return out

    def latest(self) -> dict[str, SensorValue]:
        """Every sensor's last value (name -> value)."""
        return {v.name: v for v in (self._value(ch) for ch in sorted(self._raw)) if v is not None}

    def _value(self, ch: int) -> SensorValue | None:
        if ch not in self.description.by_channel:
            return None
        return self._sample(ch, *self._raw[ch])

    def _sample(self, ch: int, raw: int, t: float, at: float) -> SensorValue:
        s = self.description.by_channel[ch]
        key = (ch, raw)
        v = self._values.get(key)
        if v is None:
            v = self._values[key] = s.to_physical(raw)
        return SensorValue(s.name, ch, raw, v, s.unit, s.control, t, at)

    def event(self, kind: str, now: float, **data) -> None:
        """Add an event to the output."""
        self.out.events.append(LinkEvent(kind, now, data))

    def snapshot(self) -> LinkStats:
        """The statistics, with the deframer's, the sequence's and the assembler's counts."""
        st = self.stats
        d, c, a = self.deframer.stats, self.sequence.counts, self.assembler
        return replace(st, bytes=d.bytes, corrupt=d.corrupt, corrupt_reasons=dict(d.reasons), frames_ok=c.ok,
                       lost=c.lost, skipped=c.skipped, repeated=c.repeated, out_of_order=c.out_of_order,
                       stale=c.stale, resets=c.resets, by_type=dict(st.by_type), missing_packets=a.missing,
                       late_packets=a.late, duplicate_packets=a.duplicate, camera_out_of_range=a.out_of_range,
                       unknown_channels=len(self._unknown))

    def _frame(self, f: RawFrame, now: float) -> int:
        st = self.stats
        if f.version != VERSION:
            st.unsupported += 1
            return 0
        verdict = self.sequence.accept(f.epoch, f.seq)
        if verdict == "repeat" or verdict == "stale":
            return 0
        if verdict == "reset":
            self._push(self.assembler.flush(now))
        msg = decode(f.type, f.payload)
        if isinstance(msg, str):
            st.malformed += 1
            return 0
        name = _TYPE_NAMES[f.type]
        st.by_type[name] = st.by_type.get(name, 0) + 1
        if isinstance(msg, CentroidPacket):
            self._push(self.assembler.add(msg, now))
        elif isinstance(msg, SensorPacket):
            if verdict != "late":  # a newer sample was handed on already
                self._sensors(msg, now)
        elif isinstance(msg, Ack):
            self.acks.append((msg, now))
        elif isinstance(msg, Hello):
            self.hello = self.out.hello = msg
            self.event("device_hello", now, name=msg.name, n_cameras=msg.n_cameras, camera_hz=msg.camera_hz,
                       sensor_hz=msg.sensor_hz, heartbeat_hz=msg.heartbeat_hz, n_channels=msg.n_channels)
        # a heartbeat only proves the device alive; a command is a host's (a loop:// port echoes the reader's own)
        return 1

    def _sensors(self, msg: SensorPacket, now: float) -> None:
        self.stats.sensor_packets += 1
        raw = msg.raw
        if raw == self._last_raw:
            return  # nothing changed (a device at rest sends the same values at its rate)
        last, known, changed, store = self._last_raw, self.description.by_channel, self._changed, self._raw
        t = msg.t
        for ch, v in raw.items():
            if last.get(ch) != v:
                if ch not in known:
                    self._unknown.add(ch)
                    continue
                store[ch] = (v, t, now)
                changed.add(ch)
                if known[ch].kind == "switch":
                    on = bool(self._sample(ch, v, t, now).value)
                    if self._switch_on.get(ch) is not on:
                        self._switch_on[ch] = on
                        edges = self._edges.setdefault(ch, [])
                        edges.append((v, t, now))
                        if len(edges) > self._edges_cap:
                            del edges[0]
                            self.stats.switch_changes_unread += 1
                            self._unread[ch] = self._unread.get(ch, 0) + 1
        self._last_raw = raw

    def _push(self, exposures: list[LinkExposure]) -> None:
        st = self.stats
        for e in exposures:
            st.exposures += 1
            if self._clock is None or e.t < self._clock[0]:
                self._clock = (e.t, e.arrival_s)
            elif e.arrival_s - self._clock[1] >= CLOCK_WINDOW_S:
                st.clock_ratio = (e.t - self._clock[0]) / (e.arrival_s - self._clock[1])
                self._clock = (e.t, e.arrival_s)
            if not e.complete:
                st.incomplete_exposures += 1
            if self._queued >= MAX_QUEUED:
                self.out.exposures.pop(0)
                st.dropped_unread += 1
            else:
                self._queued += 1
            self.out.exposures.append(e)
