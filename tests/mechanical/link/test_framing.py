"""Frames on the wire: every accepted frame is one that was sent, no corrupt frame is accepted, the reader finds the
next frame after any noise; the CRC is the ``crc`` package's CRC-32 and COBS the ``cobs`` package's reference."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest
from crc import Calculator, Crc32
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mechanical.link import protocol as P
from mechanical.link.framing import (
    MAX_FRAME_BYTES,
    MAX_WIRE_BYTES,
    Deframer,
    FrameError,
    RawFrame,
    decode_frame,
    encode_frame,
)

CRC32 = Calculator(Crc32.CRC32)  # the reference (slow: pure Python), against zlib's in the code


def _cobs_decode_reference(data: bytes) -> bytes:
    """COBS decoding by its definition (Cheshire & Baker 1999), written out here: a code byte c is followed by c - 1
    data bytes and, unless c is 0xff or the data ends, by an implicit zero."""
    out, i = bytearray(), 0
    while i < len(data):
        c = data[i]
        assert c != 0
        out += data[i + 1:i + c]
        i += c
        if c != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


frames_st = st.tuples(st.integers(0, 15), st.integers(0, 255), st.integers(0, 2**32 - 1),
                      st.binary(max_size=600))


@given(frames_st)
def test_a_frame_is_header_payload_crc32_cobs_between_zeros(f):
    msg_type, epoch, seq, payload = f
    wire = encode_frame(msg_type, epoch, seq, payload)
    body = struct.pack("<BBI", 1 << 4 | msg_type, epoch, seq) + payload
    body += struct.pack("<I", CRC32.checksum(body))
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert _cobs_decode_reference(wire[1:-1]) == body
    got = decode_frame(wire[1:-1])
    assert got == RawFrame(1, msg_type, epoch, seq, payload)


def test_crc_is_the_crc_package_crc32_on_the_check_string():
    body = b"123456789"
    assert CRC32.checksum(body) == 0xCBF43926  # CRC-32/ISO-HDLC's check value
    import zlib
    assert zlib.crc32(body) == CRC32.checksum(body)


def test_too_long_and_bad_fields_are_refused():
    with pytest.raises(FrameError, match="at most"):
        encode_frame(1, 0, 0, bytes(MAX_FRAME_BYTES))
    with pytest.raises(FrameError, match="out of range"):
        encode_frame(16, 0, 0, b"")
    with pytest.raises(FrameError, match="out of range"):
        encode_frame(1, 0, 2**32, b"")


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames_st, min_size=1, max_size=30), st.lists(st.binary(min_size=1, max_size=80), max_size=30),
       st.randoms(use_true_random=False), st.lists(st.integers(1, 97), max_size=12))
def test_noise_between_frames_damages_nothing_and_is_never_accepted(frames, noise, rnd, cuts):
    """Random bytes between frames (zeros included): every frame comes through, nothing else does, however the
    stream is cut into reads."""
    wires = [encode_frame(*f) for f in frames]
    stream = bytearray()
    for i, w in enumerate(wires):
        if i < len(noise):
            stream += noise[i]
        stream += w
    got = _feed(bytes(stream), cuts)
    assert [(g.type, g.epoch, g.seq, g.payload) for g in got] == [(t, e, s, p) for t, e, s, p in frames]


def _feed(stream: bytes, cuts: list[int]) -> list[RawFrame]:
    d = Deframer()
    got, pos = [], 0
    for c in cuts:
        got += d.feed(stream[pos:pos + c])
        pos += c
    got += d.feed(stream[pos:])
    assert d.stats.bytes == len(stream)
    return got


@settings(max_examples=300)
@given(frames_st, st.data())
def test_flipped_bits_are_never_accepted(f, data):
    """1 to 3 bits flipped anywhere in a frame's bytes (its delimiters too): the frame is refused (CRC-32's Hamming
    distance is 4 at these lengths), and the next frame still comes through."""
    wire = bytearray(encode_frame(*f))
    n = data.draw(st.integers(1, 3))
    bits = data.draw(st.lists(st.integers(0, 8 * len(wire) - 1), min_size=n, max_size=n, unique=True))
    for b in bits:
        wire[b // 8] ^= 1 << (b % 8)
    after = encode_frame(2, 7, 12345, b"next")
    d = Deframer()
    got = d.feed(bytes(wire) + after)
    assert got == [RawFrame(1, 2, 7, 12345, b"next")]
    assert d.stats.corrupt >= 1


@settings(max_examples=200)
@given(frames_st, st.data())
def test_truncated_frames_are_never_accepted(f, data):
    wire = encode_frame(*f)
    keep = data.draw(st.integers(2, len(wire) - 2))
    d = Deframer()
    got = d.feed(wire[:keep] + encode_frame(3, 1, 1, b"x"))
    assert got == [RawFrame(1, 3, 1, 1, b"x")]
    assert d.stats.corrupt == 1


@settings(max_examples=100)
@given(st.binary(min_size=0, max_size=3000))
def test_random_bytes_alone_give_nothing(noise):
    assert Deframer().feed(noise) == []


def test_random_megabytes_give_nothing():
    """A megabyte of random bytes (some 4000 chunks between zeros): not one frame accepted."""
    rng = random.Random(5)
    d = Deframer()
    for _ in range(16):
        assert d.feed(rng.randbytes(65536)) == []
    assert d.stats.corrupt > 3000


def test_a_run_without_delimiter_is_bounded_and_the_next_frame_comes():
    d = Deframer()
    assert d.feed(b"\x01" * (3 * MAX_WIRE_BYTES)) == []
    assert d.feed(b"\x02" * 10) == []
    assert len(d._rest) <= MAX_WIRE_BYTES
    got = d.feed(encode_frame(4, 0, 9, b"ok"))
    assert got == [RawFrame(1, 4, 0, 9, b"ok")] and d.stats.reasons["long"] == 1


def test_a_partial_frame_when_the_port_fails_is_counted_cut():
    d = Deframer()
    w = encode_frame(1, 0, 0, b"abc")
    assert d.feed(w[:5]) == []
    d.reset()
    assert d.stats.reasons["cut"] == 1 and d.stats.corrupt == 1
    assert d.feed(w) == [RawFrame(1, 1, 0, 0, b"abc")]
    d.feed(w[:5])
    d.reset(count=False)  # the reader closed the port itself
    assert d.stats.corrupt == 1


# --- messages --------------------------------------------------------------------------------------------------

finite32 = st.floats(-1e6, 1e6, width=32)
spots_st = st.lists(st.tuples(finite32, finite32, finite32, finite32), max_size=40)


@given(st.integers(0, 255), st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1),
       spots_st)
def test_centroid_packets_round_trip_exactly(camera, frame, t_us, exposure_us, spots):
    s = np.array(spots, dtype=np.float64).reshape(-1, 4)
    msg = P.CentroidPacket(camera, frame, t_us, exposure_us, s)
    t, payload = P.encode(msg)
    assert len(payload) == 18 + 16 * len(spots)
    back = P.decode(t, payload)
    assert back == msg
    assert back.to_message() == {"frame": frame, "t": t_us * 1e-6, "spots": s.tolist()}


def test_spots_travel_as_float32():
    s = np.array([[640.123456789, 480.987654321, 12345.678, 17.0]])
    back = P.decode(*P.encode(P.CentroidPacket(0, 1, 2, 3, s)))
    assert np.array_equal(back.spots, s.astype(np.float32).astype(np.float64))
    assert np.abs(back.spots - s)[0, :2].max() < 6.2e-5  # half a float32 step below 1024 px


@given(st.integers(0, 2**64 - 1), st.dictionaries(st.integers(0, 255), st.integers(0, 4095), max_size=40))
def test_sensor_packets_round_trip(t_us, raw):
    msg = P.SensorPacket(t_us, raw)
    assert P.decode(*P.encode(msg)) == msg


def test_other_messages_round_trip():
    for msg in (P.Hello("rig", 3, 250.0, 500.0, 20.0, 21), P.Heartbeat(123, True, 4, 5, 6),
                P.Command(65535, P.Opcode.SET_OUTPUT, b"\x01\x02\x03"), P.Ack(7, 6, P.Status.BAD_ARGS, b"xy")):
        assert P.decode(*P.encode(msg)) == msg


@pytest.mark.parametrize(("msg_type", "payload", "why"), [
    (P.MsgType.CENTROIDS, b"\x00" * 17, "too short"),
    (P.MsgType.CENTROIDS, struct.pack("<BIQIB", 0, 0, 0, 0, 2) + b"\x00" * 16, "for 2 spots"),
    (P.MsgType.SENSORS, struct.pack("<QB", 0, 1) + struct.pack("<BH", 3, 4096), "12 bits"),
    (P.MsgType.SENSORS, struct.pack("<QB", 0, 2) + struct.pack("<BH", 3, 1) * 2, "twice"),
    (P.MsgType.HEARTBEAT, b"\x00" * 5, "heartbeat of 5 bytes"),
    (P.MsgType.HELLO, struct.pack("<BfffBB", 3, float("nan"), 1, 1, 0, 0), "rates"),
    (P.MsgType.HELLO, struct.pack("<BfffBB", 3, 1, 1, 1, 0, 2) + b"\xff\xfe", "UTF-8"),
    (P.MsgType.ACK, b"\x00", "ack of 1 bytes"),
    (9, b"", "unknown message type 9"),
])
def test_payloads_that_do_not_fit_their_type_are_refused(msg_type, payload, why):
    got = P.decode(msg_type, payload)
    assert isinstance(got, str) and why in got


def test_encode_refuses_values_out_of_range():
    with pytest.raises(FrameError, match="12-bit"):
        P.encode(P.SensorPacket(0, {1: 4096}))
    with pytest.raises(FrameError, match="at most 255"):
        P.encode(P.CentroidPacket(0, 0, 0, 0, np.zeros((256, 4))))
    with pytest.raises(FrameError, match="out of range"):
        P.encode(P.CentroidPacket(256, 0, 0, 0, np.zeros((1, 4))))


def test_the_examples_of_protocol_md_are_what_the_code_sends():
    """Every ``wire:`` line of PROTOCOL.md decodes to the message its text describes, and that message encodes to
    those bytes (a document that cannot rot)."""
    from pathlib import Path

    from mechanical.link.sensors import load_link_description

    doc = (Path(P.__file__).parent / "PROTOCOL.md").read_text()
    wires = [bytes.fromhex(line.split(":", 1)[1]) for line in doc.splitlines() if line.startswith("wire:")]
    d = load_link_description()
    expected = [  # (epoch, seq, message), in the document's order
        (0x5A, 0, P.Hello("rig", 3, 250.0, 500.0, 20.0, len(d.sensors))),  # the built-in card's channels
        (0x5A, 7, P.Heartbeat(50000, True, 7, 1, 0)),
        (0x5A, 8, P.SensorPacket(2000, {0: 2048, 22: 200})),
        (0x5A, 9, P.CentroidPacket(1, 42, 168000, 1000, np.array([[640.5, 480.25, 12000.0, 9.0]]))),
        (0xC3, 0, P.Command(3, P.Opcode.SET_EXPOSURE, (777).to_bytes(4, "little"))),
        (0x5A, 10, P.Ack(3, P.Opcode.SET_EXPOSURE, P.Status.OK, (777).to_bytes(4, "little"))),
    ]
    assert len(wires) == len(expected)
    for wire, (epoch, seq, msg) in zip(wires, expected, strict=True):
        (f,) = Deframer().feed(wire)
        assert (f.version, f.epoch, f.seq) == (1, epoch, seq)
        assert P.decode(f.type, f.payload) == msg
        assert encode_frame(*P.encode(msg)[:1], epoch, seq, P.encode(msg)[1]) == wire
    assert d.by_channel[0].to_physical(2048) == pytest.approx(0.005, abs=1e-3)
    assert d.by_channel[22].to_physical(200) == 0.0
    # the line speed's figures: a sample of every channel of the built-in card, its size on the wire
    import re

    n, size = map(int, re.search(r"a sample of the built-in card's (\d+) channels\s+(\d+),", doc).groups())
    sample = P.SensorPacket(0, {s.channel: s.to_raw(s.rest) for s in d.sensors})
    assert n == len(d.sensors) and size == len(encode_frame(*P.encode(sample)[:1], 0x5A, 0, P.encode(sample)[1]))


def _sensor_payload(t_us: int, pairs: list[tuple[int, int]]) -> bytes:
    """PROTOCOL.md's sensor payload written out: u64 time, u8 count, then (u8 channel, u16 raw) in the packet's
    order."""
    return struct.pack("<QB", t_us, len(pairs)) + b"".join(struct.pack("<BH", ch, v) for ch, v in pairs)


@settings(max_examples=200, deadline=None)
@given(samples=st.lists(st.tuples(st.integers(0, 2**40),
                                  st.lists(st.tuples(st.integers(0, 255), st.integers(0, P.RAW_MAX)), max_size=6,
                                           unique_by=lambda x: x[0])), min_size=1, max_size=8),
       repeat=st.booleans(), shuffle=st.randoms(use_true_random=False))
def test_sensor_packets_in_a_row_are_each_their_own_bytes(samples, repeat, shuffle):
    """However packets follow each other (the same channels again, the same pairs in another order, new values), each
    one's payload is its own, written out from the protocol's text; the order of its channels is kept."""
    for t_us, pairs in samples:
        runs = [pairs, pairs] if repeat else [pairs]
        if len(pairs) > 1:
            other = pairs[:]
            shuffle.shuffle(other)
            runs.append(other)
        for run in runs:
            assert P.encode(P.SensorPacket(t_us, dict(run))) == (P.MsgType.SENSORS, _sensor_payload(t_us, run))


def test_a_sensor_value_equal_to_the_last_packet_s_is_still_checked():
    """After a good packet, one whose values compare equal but are not 16-bit integers (5.0 for 5) is refused as
    before, and one out of range after a run of good ones is refused too."""
    good = {0: 5, 1: 4095}
    assert P.encode(P.SensorPacket(1, good))[1] == _sensor_payload(1, [(0, 5), (1, 4095)])
    assert P.encode(P.SensorPacket(2, dict(good)))[1] == _sensor_payload(2, [(0, 5), (1, 4095)])
    with pytest.raises(FrameError, match="a field out of range"):
        P.encode(P.SensorPacket(3, {0: 5.0, 1: 4095}))
    with pytest.raises(FrameError, match="a field out of range"):
        P.encode(P.SensorPacket(3, {0.0: 5, 1: 4095}))
    with pytest.raises(FrameError, match="raw value 4096"):
        P.encode(P.SensorPacket(4, {0: 5, 1: 4096}))
    assert P.encode(P.SensorPacket(5, {0: True, 1: 4095}))[1] == _sensor_payload(5, [(0, 1), (1, 4095)])
