"""The fault injector: what a bad cable, a noisy line or a misbehaving device does to the frames a device sends.

A spec (``--faults``) is a comma-separated list of ``key=value``:

- ``drop=P``: a frame is not sent (probability P per frame);
- ``dup=P``: a frame is sent twice in a row;
- ``flip=P[:BITS]``: 1 to BITS bits (default 3) of the frame's bytes on the wire flipped;
- ``truncate=P``: the frame cut short (the device stopped in the middle of it);
- ``garbage=P[:BYTES]``: 1 to BYTES random bytes (default 64) on the line before the frame;
- ``burst=P[:BYTES]``: a burst of BYTES bytes of noise (default 256) from a random place in the frame on, over the
  frames after it;
- ``reorder=P[:DEPTH]``: the frame held back and sent after the next 1 to DEPTH frames (default 3);
- ``rate=X``: the device runs X times as fast as it says (0.1..100; the emulator paces itself by it);
- ``silence=AT:FOR``: nothing at all is sent from device time AT s for FOR s (repeatable);
- ``disconnect=AT:FOR``: the port goes away at AT s and comes back FOR s later (repeatable).

Every decision is drawn from one seeded generator, so a spec and a seed give the same faults every time, and the
injector logs every fault with the frame's sequence number (:class:`FaultRecord`) and what it did to every frame
it let through (:attr:`FaultInjector.deliveries`), so that a test knows exactly what a reader should have seen. Its
counts hold the faults it injected and nothing else: a frame the port did not take (no host, a full buffer) is the
emulator's to count.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from mechanical.errors import MechanicalError
from mechanical.settings import show

__all__ = ["Delivery", "FaultInjector", "FaultRecord", "FaultSpec", "FaultSpecError", "Piece", "parse_faults"]

PROBABILITY_KEYS = ("drop", "dup", "flip", "truncate", "garbage", "burst", "reorder")
PARAM = {"flip": ("flip_bits", 1, 64), "garbage": ("garbage_bytes", 1, 100_000), "burst": ("burst_bytes", 1, 1_000_000),
         "reorder": ("reorder_depth", 1, 1000)}
MAX_AT_S = 86400.0


class FaultSpecError(MechanicalError, ValueError):
    """A ``--faults`` spec that cannot be used; the message names the item."""


@dataclass(frozen=True)
class FaultSpec:
    """The faults to inject (see the module's text); probabilities per frame in [0, 1]."""

    drop: float = 0.0
    dup: float = 0.0
    flip: float = 0.0
    flip_bits: int = 3
    truncate: float = 0.0
    garbage: float = 0.0
    garbage_bytes: int = 64
    burst: float = 0.0
    burst_bytes: int = 256
    reorder: float = 0.0
    reorder_depth: int = 3
    rate: float = 1.0
    silences: tuple[tuple[float, float], ...] = ()
    disconnects: tuple[tuple[float, float], ...] = ()

    @property
    def any_frame_faults(self) -> bool:
        """Whether any per-frame fault is on."""
        return any(getattr(self, k) > 0 for k in PROBABILITY_KEYS)

    def silent_at(self, t: float) -> bool:
        """Whether the device is silent at device time ``t`` (s)."""
        return any(at <= t < at + d for at, d in self.silences)


def parse_faults(spec: str, where: str = "--faults") -> FaultSpec:
    """A :class:`FaultSpec` from its text (``drop=0.01,flip=0.001:2,silence=2:0.5``; empty: none).

    Raises:
        FaultSpecError: an unknown key, a value that is not a number or out of its range; named with ``where``.
    """
    values: dict = {}
    silences, disconnects = [], []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise FaultSpecError(f"{where} {show(item)}: expected key=value (keys: {', '.join(_KEYS)})")
        if key not in _KEYS:
            raise FaultSpecError(f"{where} {show(item)}: unknown fault {show(key)} (known: {', '.join(_KEYS)})")
        parts = value.split(":")
        if key in ("silence", "disconnect"):
            if len(parts) != 2:
                raise FaultSpecError(f"{where} {show(item)}: expected {key}=AT:FOR (seconds of device time)")
            at, dur = (_number(where, item, p) for p in parts)
            if not 0.0 <= at <= MAX_AT_S or not 0.0 < dur <= MAX_AT_S:
                raise FaultSpecError(f"{where} {show(item)}: AT must be in [0, {MAX_AT_S:g}] s and FOR in "
                                     f"(0, {MAX_AT_S:g}] s")
            (silences if key == "silence" else disconnects).append((at, dur))
            continue
        if key in values:
            raise FaultSpecError(f"{where} {show(item)}: {key} given twice")
        if key == "rate":
            if len(parts) != 1:
                raise FaultSpecError(f"{where} {show(item)}: expected rate=X")
            x = _number(where, item, parts[0])
            if not 0.1 <= x <= 100.0:
                raise FaultSpecError(f"{where} {show(item)}: rate must be in [0.1, 100]")
            values["rate"] = x
            continue
        if len(parts) > (2 if key in PARAM else 1):
            form = f"{key}=P:{PARAM[key][0].split('_')[1].upper()}" if key in PARAM else f"{key}=P"
            raise FaultSpecError(f"{where} {show(item)}: expected {form}")
        p = _number(where, item, parts[0])
        if not 0.0 <= p <= 1.0:
            raise FaultSpecError(f"{where} {show(item)}: a probability must be in [0, 1]")
        values[key] = p
        if len(parts) == 2:
            name, lo, hi = PARAM[key]
            n = _number(where, item, parts[1])
            if n != int(n) or not lo <= n <= hi:
                raise FaultSpecError(f"{where} {show(item)}: {name.split('_')[1]} must be an integer in [{lo}, {hi}]")
            values[name] = int(n)
    return FaultSpec(**values, silences=tuple(silences), disconnects=tuple(disconnects))


_KEYS = (*PROBABILITY_KEYS, "rate", "silence", "disconnect")


def _number(where: str, item: str, text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise FaultSpecError(f"{where} {show(item)}: {show(text)} is not a number") from None
    if x != x or x in (float("inf"), float("-inf")):
        raise FaultSpecError(f"{where} {show(item)}: {show(text)} is not finite")
    return x


@dataclass(frozen=True)
class FaultRecord:
    """One fault injected: ``seq`` the frame's sequence number (None: not tied to a frame), ``kind`` (``drop``,
    ``dup``, ``flip``, ``truncate``, ``garbage``, ``burst``, ``reorder``; the emulator's ``silence`` and
    ``disconnect``, one a window, seq None, detail ``at_s`` and ``for_s``), ``detail`` (bits flipped, bytes kept,
    garbage length, frames held back...)."""

    seq: int | None
    kind: str
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Delivery:
    """One copy of a frame put on the wire: ``seq``, ``intact`` (its bytes exactly as encoded, delimiters
    included), ``wire`` (the bytes sent for it, after damage)."""

    seq: int
    intact: bool
    wire: bytes


class Piece(NamedTuple):
    """Bytes to put on the wire: ``seq`` the frame's sequence number (None: garbage between frames), ``tag`` what
    the caller gave with the frame (its type's name, say), ``wire`` the bytes, ``intact`` whether they are the
    frame's exactly as encoded."""

    seq: int | None
    tag: Any
    wire: bytes
    intact: bool


class FaultInjector:
    """Applies a :class:`FaultSpec` to a device's frames, seeded; logs every fault and delivery.

    Call :meth:`frame` for each encoded frame in order; it returns the byte strings to put on the wire now (none, one
    or several: held-back frames come out later). :meth:`flush` returns what is still held at the end.
    :meth:`pieces` and :meth:`flush_pieces` do the same and say which frame each byte string is.

    Args:
        spec: the faults. seed: seeds every decision.
        keep_log: keep :attr:`log` and :attr:`deliveries` (for tests; a long run keeps only :attr:`counts`).
        on_fault: called with each :class:`FaultRecord` as it is injected (a log written as the run goes).
    """

    def __init__(self, spec: FaultSpec, seed: int = 0, keep_log: bool = True,
                 on_fault: Callable[[FaultRecord], None] | None = None):
        self.spec, self.seed, self.keep_log, self.on_fault = spec, seed, keep_log, on_fault
        self._rng = random.Random(seed)
        self.log: list[FaultRecord] = []
        self.deliveries: list[Delivery] = []
        self.counts: dict[str, int] = {}
        self._held: list[list] = []  # [frames still to pass, seq, wire as sent, wire as encoded, tag]
        self._burst_left = 0

    def frame(self, seq: int, wire: bytes) -> list[bytes]:
        """The bytes to send now for the frame ``seq`` whose wire bytes are ``wire``."""
        return [p.wire for p in self.pieces(seq, wire)]

    def flush(self) -> list[bytes]:
        """What is still held back (sent at the end)."""
        return [p.wire for p in self.flush_pieces()]

    def pieces(self, seq: int, wire: bytes, tag: Any = None) -> list[Piece]:
        """:meth:`frame`'s bytes as :class:`Piece` s, each naming its frame (``tag`` goes with this one)."""
        s, rng = self.spec, self._rng
        out: list[tuple[int | None, bytes, bytes, Any]] = []
        if s.garbage and rng.random() < s.garbage:
            junk = rng.randbytes(rng.randint(1, s.garbage_bytes))
            self._note(seq, "garbage", bytes=len(junk))
            out.append((None, junk, junk, None))
        if s.drop and rng.random() < s.drop:
            self._note(seq, "drop")
        else:
            copies = 1
            if s.dup and rng.random() < s.dup:
                self._note(seq, "dup")
                copies = 2
            for _ in range(copies):
                w = self._damage(seq, wire)
                if s.reorder and rng.random() < s.reorder:
                    depth = rng.randint(1, s.reorder_depth)
                    self._note(seq, "reorder", after=depth)
                    self._held.append([depth, seq, w, wire, tag])
                else:
                    out.append((seq, w, wire, tag))
        # frames held back go out once enough later frames have passed
        for h in list(self._held):
            h[0] -= 1
            if h[0] < 0:
                self._held.remove(h)
                out.append((h[1], h[2], h[3], h[4]))
        return self._emit(out)

    def flush_pieces(self) -> list[Piece]:
        """:meth:`flush`'s bytes as :class:`Piece` s."""
        out = [(h[1], h[2], h[3], h[4]) for h in self._held]
        self._held = []
        return self._emit(out)

    def _note(self, seq: int | None, kind: str, **detail) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self.keep_log or self.on_fault is not None:
            record = FaultRecord(seq, kind, detail)
            if self.keep_log:
                self.log.append(record)
            if self.on_fault is not None:
                self.on_fault(record)

    def _damage(self, seq: int, wire: bytes) -> bytes:
        s, rng = self.spec, self._rng
        if s.truncate and rng.random() < s.truncate and len(wire) > 3:
            keep = rng.randint(2, len(wire) - 2)  # a body byte at least, and at least one missing
            self._note(seq, "truncate", kept=keep, of=len(wire))
            wire = wire[:keep]
        if s.flip and rng.random() < s.flip:
            b = bytearray(wire)
            bits = rng.sample(range(8 * len(b)), min(rng.randint(1, s.flip_bits), 8 * len(b)))
            for bit in bits:
                b[bit // 8] ^= 1 << (bit % 8)
            self._note(seq, "flip", bits=sorted(bits))
            wire = bytes(b)
        return wire

    def _emit(self, out: list[tuple[int | None, bytes, bytes, Any]]) -> list[Piece]:
        s, rng = self.spec, self._rng
        result = []
        for seq, w, encoded, tag in out:
            start = 0
            if seq is not None and not self._burst_left and s.burst and rng.random() < s.burst:
                self._burst_left = s.burst_bytes
                start = rng.randrange(len(w))
                self._note(seq, "burst", bytes=s.burst_bytes, offset=start)
            if self._burst_left and start < len(w):
                b = bytearray(w)
                end = min(len(b), start + self._burst_left)
                for i in range(start, end):
                    b[i] ^= rng.randint(1, 255)  # every byte of the burst changes
                self._burst_left -= end - start
                w = bytes(b)
            intact = w == encoded
            if seq is not None and self.keep_log:
                self.deliveries.append(Delivery(seq, intact, w))
            result.append(Piece(seq, tag, w, intact))
        return result
