"""A tolerant MCAP reader: every intact record of a damaged file, and where and what the damage is.

An MCAP file is a sequence of records (opcode u8, length u64, body). Messages live in chunks, each compressed on its
own with a CRC of its uncompressed records, so one damaged chunk leaves the others readable (the layout that ``mcap
recover`` relies on). :func:`walk` reads the top-level records in order and:

- checks each chunk's CRC (and attachments' own CRCs); a chunk that fails is skipped whole and reported with its
  byte range and, from the message-index records that follow it (or the summary's chunk index), the channels and
  log times of the messages it held;
- where the framing itself is broken (a length that runs past the end, an unknown opcode), searches forward for the
  next record that proves itself (a chunk whose header is consistent and whose CRC checks out, an attachment whose
  CRC checks out, the summary named by the footer, or a record start the summary's indexes name) and reports the
  bytes in between;
- reads the summary section first when the footer names one and its CRC holds, so channels are known even when the
  chunk that defined them is lost.

It yields the records it could read; what it could not is in :class:`Damage` entries, never an exception (except a
file that is not MCAP at all). Records are parsed with the ``mcap`` package's own record readers.
"""

from __future__ import annotations

import heapq
import io
import mmap
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    ChunkIndex,
    Footer,
    MessageIndex,
    Metadata,
    Schema,
)

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_FOOTER_LEN = 9 + 8 + 8 + 4
_KNOWN = {int(op) for op in Opcode}
_COMPRESSIONS = ("", "zstd", "lz4")
_DATA_END_HEAD = bytes([Opcode.DATA_END]) + (4).to_bytes(8, "little")  # then its CRC (4 bytes)


@dataclass
class Damage:
    """A byte range of the file that could not be read.

    Attributes:
        start, end: the bytes ``[start, end)``.
        what: ``"chunk"``, ``"attachment"``, ``"records"`` (framing broken: the records in between are unknown),
            ``"truncated"`` (the file ends inside a record), ``"summary"`` (the index at the end; nothing lost),
            ``"repeated"`` (a chunk written twice: read once; nothing lost).
        reason: why, in words.
        lost: topic -> log times (s) of the messages lost there, where an index says; empty when unknown.
        known: whether ``lost`` is known (from a message index or the summary) or the contents are unknown.
        name: the attachment's name, for an attachment whose name could still be read.
    """

    start: int
    end: int
    what: str
    reason: str
    lost: dict[str, list[float]] = field(default_factory=dict)
    known: bool = False
    name: str | None = None

    def describe(self) -> str:
        """One line: the byte range, what it was and what was lost."""
        head = f"bytes {self.start}-{self.end} ({self.what}{' ' + self.name if self.name else ''}: {self.reason})"
        if self.what == "summary":
            return head + "; the index only, no message lost"
        if self.what == "repeated":
            return head + "; no message lost"
        if self.lost:
            n = sum(len(v) for v in self.lost.values())
            t0 = min(min(v) for v in self.lost.values() if v)
            t1 = max(max(v) for v in self.lost.values() if v)
            return head + (f"; {n} message{'s' if n != 1 else ''} lost on {len(self.lost)} "
                           f"channel{'s' if len(self.lost) != 1 else ''}, t = {t0:.4f}-{t1:.4f} s")
        if self.what == "chunk" and self.known:
            return head + "; it held no messages"
        return head + ("; contents unknown" if not self.known else "")


@dataclass
class RawMessage:
    """One message of an intact chunk (or a top-level message): its channel, times, sequence, data, and where."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes
    chunk_offset: int


@dataclass
class Walk:
    """What :func:`walk` found besides the messages it yielded."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    profile: str | None = None
    complete: bool = False  # a footer was reached (the writer finished the file)
    size: int = 0


def _parse(cls, body: bytes | memoryview):
    """A record of the official reader's class ``cls`` from its body; ValueError where the body does not hold one (the
    reader's own errors, a body cut short among them, are ``McapError``: the walk's damage handling takes
    ValueError)."""
    from mcap.exceptions import McapError

    try:
        return cls.read(ReadDataStream(io.BytesIO(bytes(body))))
    except McapError as e:
        raise ValueError(f"{cls.__name__.lower()} record: {type(e).__name__} {e}".strip()) from e


def _chunk_records(view: memoryview, pos: int, length: int) -> tuple[int, int, bytes] | None:
    """The chunk at ``pos`` decompressed and CRC-checked: (start_time, end_time, records), or None with the reason
    raised as ValueError."""
    body = view[pos + 9: pos + 9 + length]
    if length < _CHUNK_HEAD.size:
        raise ValueError("chunk header cut short")
    t0, t1, size, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    p = _CHUNK_HEAD.size
    if clen > 8:
        raise ValueError(f"compression name of {clen} bytes")
    compression = bytes(body[p:p + clen]).decode("ascii", "replace")
    p += clen
    if compression not in _COMPRESSIONS:
        raise ValueError(f"unknown compression {compression!r}")
    (n,) = struct.unpack_from("<Q", body, p)
    p += 8
    if p + n != length:
        raise ValueError(f"records of {n} bytes in a chunk of {length}")
    data = body[p:p + n]
    if compression == "zstd":
        import zstandard

        try:
            records = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
        except zstandard.ZstdError as e:
            raise ValueError(f"zstd: {e}") from e
    elif compression == "lz4":
        import lz4.frame

        try:
            records = lz4.frame.decompress(bytes(data))
        except RuntimeError as e:
            raise ValueError(f"lz4: {e}") from e
    else:
        records = bytes(data)
    if len(records) != size:
        raise ValueError(f"{len(records)} bytes uncompressed, the header says {size}")
    if crc != 0 and zlib.crc32(records) != crc:
        raise ValueError("CRC mismatch")
    return t0, t1, records


def _attachment_ok(view: memoryview, pos: int, length: int) -> bool:
    body = view[pos + 9: pos + 9 + length]
    if length < 4:
        return False
    (crc,) = struct.unpack_from("<I", body, length - 4)
    return crc == 0 or zlib.crc32(body[:length - 4]) == crc


def _attachment_name(view: memoryview, pos: int, length: int) -> str | None:
    try:
        body = bytes(view[pos + 9: pos + 9 + min(length, 16 + 4 + 256)])
        (n,) = struct.unpack_from("<I", body, 16)
        name = body[20:20 + n]
        return name.decode() if 0 < n <= 256 and len(name) == n and name.isascii() else None
    except (struct.error, UnicodeDecodeError):
        return None


def walk(path: str | Path, found: Walk | None = None) -> Iterator[RawMessage]:
    """Yield every message of every intact chunk of the MCAP file ``path``, in file order; see the module's text.

    Raises:
        ValueError: the file is not MCAP at all (no magic and no chunk that proves itself), with the reason.
        OSError: the file cannot be opened.
    """
    found = found if found is not None else Walk()
    with open(path, "rb") as f:
        size = found.size = f.seek(0, io.SEEK_END)
        if size == 0:
            raise ValueError("the file is empty")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        view = memoryview(mm)
        try:
            yield from _walk(view, mm, size, found)
        finally:
            try:
                view.release()
                mm.close()
            except BufferError:  # a slice still referenced (by a traceback): the map closes when it is collected
                pass


def _summary(view: memoryview, mm: mmap.mmap, size: int, found: Walk) -> tuple[int | None, list[ChunkIndex], set[int]]:
    """Read the summary section named by the footer: (summary start, chunk indexes, record starts it names)."""
    starts: set[int] = set()
    if size < len(MAGIC) * 2 + _FOOTER_LEN or bytes(view[size - 8:size]) != MAGIC:
        return None, [], starts
    fpos = size - 8 - _FOOTER_LEN
    op, length = _REC.unpack_from(view, fpos)
    if op != Opcode.FOOTER or length != _FOOTER_LEN - 9:
        return None, [], starts
    footer = _parse(Footer, view[fpos + 9: fpos + 9 + length])
    s = footer.summary_start
    if s == 0:
        return None, [], starts

    def crc_ok(start: int) -> bool:
        return footer.summary_crc == 0 or zlib.crc32(view[start:fpos + 9 + 8 + 8]) == footer.summary_crc

    shifted = False
    if not (8 <= s <= fpos and crc_ok(s)):
        # Bytes removed or added before the summary move it: it starts right after the data-end record.
        s_named, s = s, None
        lo = max(0, fpos - (64 << 20))
        at = mm.rfind(_DATA_END_HEAD, lo, fpos)
        while at >= 0:
            if crc_ok(at + 13):
                s, shifted = at + 13, True
                break
            at = mm.rfind(_DATA_END_HEAD, lo, at)
        if s is None:
            # The summary itself is damaged. It starts right after the data-end record: where the footer names it
            # if that record is there, else after the last one (bytes added or removed before it moved it too, and
            # a summary start taken from the footer would cut the last chunks short); else unknown (the walk goes
            # to the footer, reading what it can).
            named = 8 <= s_named <= fpos
            if named and bytes(view[s_named - 13:s_named - 4]) == _DATA_END_HEAD:
                start = s_named
            else:
                at = mm.rfind(_DATA_END_HEAD, lo, fpos)
                start = at + 13 if at >= 0 else None
            found.damage.append(Damage(start if start is not None else (min(s_named, fpos) if named else fpos),
                                       size, "summary", "CRC mismatch" if named else
                                       f"the footer names a summary at byte {s_named}"))
            return start, [], starts
        found.damage.append(Damage(s, s, "summary", f"found at byte {s}, not at byte {s_named} where the footer "
                                                    "names it: bytes before it were lost or added"))
    indexes = []
    pos = s
    try:
        while pos < fpos:
            op, length = _REC.unpack_from(view, pos)
            body = view[pos + 9: pos + 9 + length]
            if op == Opcode.SCHEMA:
                sc = _parse(Schema, body)
                found.schemas.setdefault(sc.id, sc)
            elif op == Opcode.CHANNEL:
                ch = _parse(Channel, body)
                found.channels.setdefault(ch.id, ch)
            elif op == Opcode.CHUNK_INDEX and not shifted:  # (moved: its offsets no longer hold)
                ci = _parse(ChunkIndex, body)
                indexes.append(ci)
                starts.add(ci.chunk_start_offset)
            elif op in (Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX) and not shifted:
                (offset,) = struct.unpack_from("<Q", body, 0)
                starts.add(offset)
            pos += 9 + length
    except (struct.error, ValueError, UnicodeDecodeError) as e:
        found.damage.append(Damage(pos, size, "summary", f"unreadable ({e})"))
    return s, indexes, starts


def _lost_from_indexes(view: memoryview, index: ChunkIndex, size: int, found: Walk) -> dict[str, list[float]] | None:
    lost: dict[str, list[float]] = {}
    for cid, off in index.message_index_offsets.items():
        try:
            op, length = _REC.unpack_from(view, off)
            if op != Opcode.MESSAGE_INDEX or off + 9 + length > size:
                return None
            mi = _parse(MessageIndex, view[off + 9: off + 9 + length])
        except (struct.error, ValueError):
            return None
        _add_lost(lost, found, cid, [t for t, _ in mi.records])
    return lost


def _add_lost(lost: dict[str, list[float]], found: Walk, channel_id: int, times_ns: list[int]) -> None:
    ch = found.channels.get(channel_id)
    topic = ch.topic if ch is not None else f"channel {channel_id}"
    lost.setdefault(topic, []).extend(t / 1e9 for t in times_ns)


def _proves_itself(view: memoryview, pos: int, end: int, starts: set[int]) -> bool:
    """Whether a record that can be trusted starts at ``pos`` (used to find the way back after broken framing)."""
    if end - pos < 9:
        return False
    op, length = _REC.unpack_from(view, pos)
    if op not in _KNOWN or pos + 9 + length > end:
        return False
    if pos in starts:
        return True
    if op == Opcode.CHUNK:
        try:
            _chunk_records(view, pos, length)
            return True
        except (ValueError, struct.error):
            return False
    if op == Opcode.ATTACHMENT:
        body = view[pos + 9: pos + 9 + length]
        return length >= 4 and struct.unpack_from("<I", body, length - 4)[0] != 0 and _attachment_ok(view, pos,
                                                                                                      length)
    return False


def _resync(view: memoryview, mm: mmap.mmap, pos: int, end: int, starts: set[int], summary_start: int | None,
            proof_end: int | None = None) -> int:
    """The first offset after ``pos`` and before ``end`` where a trustworthy record starts, or ``end``. The record may
    run on to ``proof_end`` (default ``end``): inside a damaged record whose length survived but whose body lost
    bytes, the next record starts before that length's end and runs past it."""
    named = sorted(s for s in starts | ({summary_start} if summary_start else set()) if pos < s < end)
    limit = named[0] if named else end
    q = pos + 1
    while q < limit:
        a = mm.find(b"\x06", q, limit)
        b = mm.find(b"\x09", q, limit)
        hits = [h for h in (a, b) if h >= 0]
        if not hits:
            break
        q = min(hits)
        if _proves_itself(view, q, end if proof_end is None else proof_end, starts):
            return q
        q += 1
    return limit


def _walk(view: memoryview, mm: mmap.mmap, size: int, found: Walk) -> Iterator[RawMessage]:
    summary_start, indexes, starts = _summary(view, mm, size, found)
    by_start = {ci.chunk_start_offset: ci for ci in indexes}
    end = summary_start if summary_start is not None else size
    if bytes(view[:8]) == MAGIC:
        pos = 8
    else:
        pos = _resync(view, mm, 0, end, starts, summary_start)
        if pos >= end:
            raise ValueError("no MCAP magic and no readable chunk")
        found.damage.append(Damage(0, pos, "records", "the file does not start with the MCAP magic"))
    last_damaged_chunk: Damage | None = None
    deferred: list[tuple[int, int, int]] = []  # (start time, position, length) of chunks read later
    state = _Chunks(view, mm, size, found, by_start, starts, summary_start)
    while pos < end:
        if end - pos < 9:
            found.damage.append(Damage(pos, end, "truncated", "the file ends inside a record header"))
            break
        op, length = _REC.unpack_from(view, pos)
        if op not in _KNOWN or pos + 9 + length > end:
            if op in _KNOWN and summary_start is None and pos + 9 + length > size:
                what = "truncated"
                kind = Opcode(op).name.lower()
                article = "an" if kind[0] in "aeiou" else "a"
                reason = f"the file ends inside {article} {kind} record ({size - pos} of {9 + length} bytes)"
            else:
                what, reason = "records", (f"unknown record opcode 0x{op:02x}" if op not in _KNOWN else
                                           f"a {Opcode(op).name.lower()} record of {length} bytes runs past the end")
            q = _resync(view, mm, pos, end, starts, summary_start)
            d = Damage(pos, q, what, reason)
            _account(d, by_start, view, size, found)
            found.damage.append(d)
            pos = q
            last_damaged_chunk = None
            continue
        rec_end = pos + 9 + length
        body = view[pos + 9: rec_end]
        try:
            if op == Opcode.CHUNK:
                last_damaged_chunk = None
                t0 = _chunk_start_time(view, pos, length)
                # a deferred chunk is read before the first chunk that starts after it: a chunk that starts at the
                # same time comes first (a copy's original may be the one written before it, whose messages the copy's
                # later sequence numbers would otherwise refuse)
                while deferred and (t0 is None or deferred[0][0] < t0):
                    _, dpos, dlen = heapq.heappop(deferred)
                    yield from state.chunk(dpos, dlen)
                nxt = _next_chunk(view, pos + 9 + length, end, state.heads)
                if t0 is not None and nxt is not None and _ahead(view, pos, length, t0, *nxt):
                    # ahead of its time (a chunk written again out of place): read when the file's time reaches it
                    heapq.heappush(deferred, (t0, pos, length))
                else:
                    q = yield from state.chunk(pos, length)
                    if q is not None:
                        rec_end = q
                    last_damaged_chunk = state.last_damaged
            elif op == Opcode.MESSAGE_INDEX:
                if last_damaged_chunk is not None:
                    mi = _parse(MessageIndex, body)
                    _add_lost(last_damaged_chunk.lost, found, mi.channel_id, [t for t, _ in mi.records])
                    last_damaged_chunk.known = True
            else:
                last_damaged_chunk = None
                if op == Opcode.HEADER:
                    (n,) = struct.unpack_from("<I", body, 0)
                    found.profile = bytes(body[4:4 + n]).decode("utf-8", "replace")
                elif op == Opcode.ATTACHMENT:
                    if not _attachment_ok(view, pos, length):
                        q = _resync(view, mm, pos, rec_end, starts, summary_start, proof_end=end)
                        found.damage.append(Damage(pos, q, "attachment", "CRC mismatch",
                                                   name=_attachment_name(view, pos, length), known=q == rec_end))
                        rec_end = q
                    else:
                        found.attachments.append(_parse(Attachment, body))
                elif op == Opcode.METADATA:
                    found.metadata.append(_parse(Metadata, body))
                elif op == Opcode.SCHEMA:
                    sc = _parse(Schema, body)
                    found.schemas[sc.id] = sc
                elif op == Opcode.CHANNEL:
                    ch = _parse(Channel, body)
                    found.channels[ch.id] = ch
                elif op == Opcode.MESSAGE:
                    cid, seq, lt, pt = _MSG.unpack_from(body, 0)
                    yield RawMessage(cid, seq, lt, pt, bytes(body[_MSG.size:]), pos)
                elif op == Opcode.DATA_END:
                    if summary_start is None:
                        end = min(end, rec_end)  # what follows is the summary (or the footer of a summary-less file)
                elif op == Opcode.FOOTER:
                    found.complete = True
                    break
        except (struct.error, ValueError, UnicodeDecodeError) as e:
            what = "attachment" if op == Opcode.ATTACHMENT else "records"
            found.damage.append(Damage(pos, rec_end, what, f"a {Opcode(op).name.lower()} record that does not parse "
                                                           f"({e})"))
        pos = rec_end
    while deferred:
        _, dpos, dlen = heapq.heappop(deferred)
        yield from state.chunk(dpos, dlen)
    if summary_start is not None:
        found.complete = True
    elif pos >= end and end < size and not found.complete:
        found.complete = _footer_at(view, end, size)


class _Chunks:
    """Reads chunks for :func:`_walk`: CRC checked, a repeat of one already read skipped, damage noted."""

    def __init__(self, view, mm, size, found: Walk, by_start, starts, summary_start):
        self.view, self.mm, self.size, self.found = view, mm, size, found
        self.by_start, self.starts, self.summary_start = by_start, starts, summary_start
        self.seen: dict[tuple, int] = {}
        self.heads: set[bytes] = set()  # the headers of the chunks read (_chunk_head)
        self.last_damaged: Damage | None = None

    def chunk(self, pos: int, length: int):
        """Yield the chunk's messages; returns where its damage ends if a record inside it proves itself (its length
        was the damage), else None."""
        view, found = self.view, self.found
        rec_end = pos + 9 + length
        self.last_damaged = None
        try:
            t0, t1, records = _chunk_records(view, pos, length)
        except ValueError as e:
            # Its length may be the damage: a record that proves itself inside it ends the damage there.
            q = _resync(view, self.mm, pos, rec_end, self.starts, self.summary_start, proof_end=self.size)
            d = Damage(pos, q, "chunk", str(e))
            found.damage.append(d)
            if pos in self.by_start and q == rec_end:
                _account(d, self.by_start, view, self.size, found)
            elif q == rec_end:  # the message-index records that follow it say what it held
                self.last_damaged = d
            return q if q != rec_end else None
        key = (zlib.crc32(records), len(records), t0, t1)
        first = self.seen.get(key)
        if first is not None:
            found.damage.append(Damage(pos, rec_end, "repeated", f"a copy of the chunk at byte {first}, read once",
                                       known=True))
            return None
        self.seen[key] = pos
        self.heads.add(_chunk_head(view, pos, length))
        yield from _inner(records, pos, found, rec_end)
        return None


def _chunk_start_time(view: memoryview, pos: int, length: int) -> int | None:
    if length < _CHUNK_HEAD.size:
        return None
    return struct.unpack_from("<Q", view, pos + 9)[0]


def _chunk_head(view: memoryview, pos: int, length: int) -> bytes:
    """A chunk's length and header (start and end times, uncompressed size and CRC, compressed size): the same for
    a copy of a chunk, read without decompressing it."""
    return bytes(view[pos + 1: pos + 9 + min(length, _CHUNK_HEAD.size)])


def _next_chunk(view: memoryview, pos: int, end: int, read: set[bytes] = frozenset(),
                look: int = 64) -> tuple[int, int] | None:
    """The (position, length) of the next chunk after ``pos`` (past its message indexes), if the records up to it
    are whole; None if there is none near or the way there is broken. A copy of a chunk already ``read`` (headers,
    :func:`_chunk_head`) is looked past: a chunk written again after its time makes the chunk before it look ahead
    of its own, which it is not."""
    for _ in range(look):
        if end - pos < 9:
            return None
        op, length = _REC.unpack_from(view, pos)
        if op not in _KNOWN or pos + 9 + length > end:
            return None
        if op == Opcode.CHUNK and length >= _CHUNK_HEAD.size and _chunk_head(view, pos, length) not in read:
            return pos, length
        pos += 9 + length
    return None


def _ahead(view: memoryview, pos: int, length: int, t0: int, npos: int, nlen: int) -> bool:
    """Whether the chunk at ``pos`` (starting at ``t0``) is ahead of its place, before the chunk at ``npos``, which
    starts before this one ends: where they hold messages of one channel, when that one's sequence numbers there are
    not after this one's (a copy of a later chunk written out of place; its start time alone cannot tell); where
    they share none, when that one starts earlier. A writer's chunks that overlap in time keep their sequence order:
    a session's next chunk may well start earlier than a short one before it (an event stamped at the exposure it
    came from, some ticks back), and was taken for a sign that the short one was out of place, which was read after
    it, its messages' sequences going back (``ocusim run --emulate`` under load, once)."""
    nt0, _ = struct.unpack_from("<QQ", view, npos + 9)
    (t1,) = struct.unpack_from("<Q", view, pos + 9 + 8)
    if nt0 >= t1 and nt0 >= t0:
        return False
    mine, theirs = _sequences(view, pos, length), _sequences(view, npos, nlen)
    shared = mine.keys() & theirs.keys()
    if shared:
        return any(theirs[c][0] <= mine[c][1] for c in shared)
    return nt0 < t0


def _sequences(view: memoryview, pos: int, length: int) -> dict[int, tuple[int, int]]:
    """Per channel, the smallest and largest sequence numbers of the messages of the chunk at ``pos`` (empty when it
    does not read)."""
    try:
        _, _, records = _chunk_records(view, pos, length)
    except ValueError:
        return {}
    out: dict[int, tuple[int, int]] = {}
    for m in _inner(records, pos, Walk(), pos + 9 + length):  # its own Walk: the real walk reads the chunk later
        lo, hi = out.get(m.channel_id, (m.sequence, m.sequence))
        out[m.channel_id] = (min(lo, m.sequence), max(hi, m.sequence))
    return out


def _footer_at(view: memoryview, pos: int, size: int) -> bool:
    try:
        op, length = _REC.unpack_from(view, pos)
    except struct.error:
        return False
    return op == Opcode.FOOTER and bytes(view[size - 8:size]) == MAGIC


def _account(d: Damage, by_start: dict[int, ChunkIndex], view: memoryview, size: int, found: Walk) -> None:
    """What the summary says the damaged range ``d`` held (the chunks whose starts lie in it)."""
    inside = [ci for s, ci in by_start.items() if d.start <= s < d.end]
    if not inside:
        return
    d.known = True
    for ci in inside:
        lost = _lost_from_indexes(view, ci, size, found)
        if lost is None:
            d.known = False
            continue
        for topic, times in lost.items():
            d.lost.setdefault(topic, []).extend(times)


def _inner(records: bytes, chunk_pos: int, found: Walk, chunk_end: int) -> Iterator[RawMessage]:
    """The records of an intact chunk: schemas and channels noted, messages yielded."""
    view = memoryview(records)
    pos, n = 0, len(records)
    while pos < n:
        try:
            op, length = _REC.unpack_from(view, pos)
            if pos + 9 + length > n:
                raise ValueError(f"a record of {length} bytes runs past the chunk's end")
            body = view[pos + 9: pos + 9 + length]
            if op == Opcode.MESSAGE:
                cid, seq, lt, pt = _MSG.unpack_from(body, 0)
                yield RawMessage(cid, seq, lt, pt, bytes(body[_MSG.size:]), chunk_pos)
            elif op == Opcode.CHANNEL:
                ch = _parse(Channel, body)
                found.channels[ch.id] = ch
            elif op == Opcode.SCHEMA:
                sc = _parse(Schema, body)
                found.schemas[sc.id] = sc
        except (struct.error, ValueError, UnicodeDecodeError) as e:
            found.damage.append(Damage(chunk_pos, chunk_end, "chunk", f"its records do not parse at {pos} ({e})"))
            return
        pos += 9 + length
