"""The link end to end over a real pseudo-terminal pair (os.openpty), with the fault injector: every accepted frame
is one that was sent, no corrupt frame is accepted, losses are counted exactly (against the injector's log), a
silent device is lost and recovered, a port that vanishes comes back, a device that restarts or runs at twice its
rate, commands and their acks."""

from __future__ import annotations

import struct
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mechanical.link import (
    CentroidPacket,
    Emulator,
    LinkError,
    LinkReader,
    Opcode,
    PtyPort,
    SensorPacket,
    frames_source,
    load_link_description,
    parse_faults,
    start_emulator,
)
from mechanical.link.sensors import parse_link_description

from .test_sequence import expected

N_CAMERAS = 3


def synthetic_frames(n: int, camera_hz: float, seed: int, drop_camera: float = 0.0):
    """``n`` exposures of random spots (0..6 a camera), as a recorded stream's frames."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        spots = []
        for _ in range(N_CAMERAS):
            if rng.random() < drop_camera:
                spots.append(None)
                continue
            m = int(rng.integers(0, 7))
            spots.append(np.column_stack([rng.uniform(0, 1279, m), rng.uniform(0, 1023, m),
                                          rng.uniform(100, 60000, m), rng.integers(1, 40, m)]))
        out.append(SimpleNamespace(frame=k, t=k / camera_hz, spots=spots))
    return out


def description(**link) -> object:
    text = "[link]\n" + "".join(f"{k} = {v!r}\n" for k, v in link.items())
    base = load_link_description()
    sensors = "".join(_sensor_toml(s) for s in base.sensors)
    return parse_link_description(text + sensors, "test")


def _sensor_toml(s) -> str:
    lines = ["[[sensors]]", f"name = {s.name!r}", f"channel = {s.channel}", f"kind = {s.kind!r}",
             f"raw = [{s.raw[0]}, {s.raw[1]}]"]
    if s.kind == "selector":
        lines.append(f"positions = {list(s.positions)}")
    elif s.kind != "switch":
        lines.append(f"range = {list(s.range)}")
    if s.control:
        lines.append(f"control = {s.control!r}")
    if s.deadband:
        lines.append(f"deadband = {s.deadband}")
    return "\n".join(lines) + "\n"


def drain(reader: LinkReader, until, timeout_s: float = 10.0):
    """Poll until ``until(updates)`` or the timeout; every update."""
    ups = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        ups.append(reader.poll())
        if until(ups):
            break
        time.sleep(0.005)
    return ups


def expected_counts(order: list[int]) -> dict:
    """What the reader should count for the sequence numbers delivered intact, in wire order (sets, not the code):
    ``test_sequence.expected``'s counts under the reader's names."""
    counts = expected(order)
    return {"frames_ok": counts.pop("ok"), **counts}


def read_until_stopped(reader: LinkReader, handle, timeout_s: float, settle_s: float):
    """Poll ``reader`` every 10 ms while the emulator ``handle`` runs (``timeout_s`` at most), once more
    ``settle_s`` after; then the emulator stopped, the reader closed and the exposure it hands on at close taken.

    Returns:
        (exposures, events, the emulator's report).
    """
    exposures, events = [], []
    t0 = time.monotonic()
    while handle.running and time.monotonic() - t0 < timeout_s:
        u = reader.poll()
        events += u.events
        exposures += u.exposures
        time.sleep(0.01)
    time.sleep(settle_s)
    u = reader.poll()
    events += u.events
    exposures += u.exposures
    report = handle.stop()
    reader.close()
    exposures += reader.poll().exposures
    return exposures, events, report


def run_through_pty(faults: str, seed: int, n_frames: int = 400, realtime: bool = True, camera_hz: float = 1000.0):
    desc = description(camera_hz=camera_hz, sensor_hz=250.0, assemble_wait_s=0.05, lost_after_s=5.0)
    port = PtyPort(write_wait_s=10.0)  # never overflow: the accounting below is exact
    reader = LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()  # before the first byte: none is flushed
    frames = synthetic_frames(n_frames, camera_hz, seed)
    src = frames_source(frames, N_CAMERAS, camera_hz, desc)
    emu = Emulator(src, port, desc, parse_faults(faults), seed=seed, realtime=realtime, keep_log=True)
    time.sleep(0.05)  # the reader's IDENTIFY is in the pty before the first tick reads commands
    report = emu.run()
    ups = drain(reader, lambda u: reader.stats.bytes >= len(emu.wire))
    time.sleep(0.1)
    ups.append(reader.poll())
    reader.close()
    ups.append(reader.poll())
    port.close()
    return emu, report, reader, ups, frames


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31), st.sampled_from([
    "drop=0.05,dup=0.05,flip=0.05,truncate=0.03,garbage=0.05,reorder=0.05,burst=0.005:300",
    "flip=0.2:3", "garbage=0.3:200,burst=0.02:64", "reorder=0.3:5,dup=0.2", "drop=0.3,truncate=0.1",
]))
def test_faults_over_a_pty_are_counted_exactly(seed, faults):
    emu, report, reader, ups, frames = run_through_pty(faults, seed)
    st_ = reader.stats
    assert "overflow" not in report.not_sent
    assert st_.bytes == len(emu.wire) == report.bytes
    inj = emu.injector
    order = [d.seq for d in inj.deliveries if d.intact]
    exp = expected_counts(order)
    assert {k: getattr(st_, k) for k in exp} == exp, inj.counts
    # every nonempty chunk between zeros that is not an intact frame was counted corrupt; nothing else was
    pieces = bytes(emu.wire).split(b"\x00")
    if pieces[-1]:
        pieces.pop()  # a frame cut short at the very end: the reader's own close cut it, not counted
    chunks = sum(1 for c in pieces if c)
    assert st_.corrupt == chunks - len(order)
    assert st_.malformed == st_.unsupported == 0
    # every exposure handed on holds exactly what was sent for it, camera by camera; nothing else got through
    by_seq = dict(emu.sent_log)
    intact_packets = {(m.camera, m.frame) for s in set(order) if isinstance(m := by_seq[s], CentroidPacket)}
    delivered = set()
    for u in ups:
        for e in u.exposures:
            f = frames[e.frame]
            assert e.t == pytest.approx(f.t, abs=1e-6)
            for cam, spots in enumerate(e.spots):
                if spots is None:
                    assert (cam, e.frame) not in intact_packets or st_.late_packets > 0
                    continue
                delivered.add((cam, e.frame))
                assert np.array_equal(spots, f.spots[cam].astype(np.float32).astype(np.float64))
    assert delivered <= intact_packets
    assert len(intact_packets - delivered) == st_.late_packets
    frames_out = [e.frame for u in ups for e in u.exposures]
    assert frames_out == sorted(set(frames_out))  # in order, each once


def test_a_clean_link_delivers_every_exposure_and_sensor_sample():
    emu, report, reader, ups, frames = run_through_pty("", 1, n_frames=300)
    st_ = reader.stats
    assert (st_.lost, st_.corrupt, st_.repeated, st_.out_of_order) == (0, 0, 0, 0)
    assert st_.exposures == 300 and st_.incomplete_exposures == 0
    assert st_.frames_ok == report.frames
    assert st_.sensor_packets == report.sent["sensors"]
    sensors = reader.sensors()
    d = reader.description
    for s in d.sensors:  # no control drives them in this source: each reads its rest value, to a count
        assert sensors[s.name].raw == s.to_raw(s.rest)
        assert not sensors[s.name].held


def test_silence_is_lost_then_recovered_and_values_are_held():
    desc = description(camera_hz=200.0, sensor_hz=200.0, lost_after_s=0.15, heartbeat_hz=20.0)
    port = PtyPort()
    reader = LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()
    src = frames_source(synthetic_frames(240, 200.0, 3), N_CAMERAS, 200.0, desc)
    handle = start_emulator(src, parse_faults("silence=0.4:0.5"), description=desc, port=port)
    events, held_seen = [], []
    t0 = time.monotonic()
    while handle.running and time.monotonic() - t0 < 5:
        u = reader.poll()
        events += u.events
        if any(e.kind == "input_lost" for e in events) and not any(e.kind == "input_recovered" for e in events):
            held_seen.append(all(v.held for v in reader.sensors().values()) and reader.lost)
        time.sleep(0.01)
    report = handle.stop()
    reader.close()
    kinds = [e.kind for e in events if e.kind.startswith("input_")]
    assert kinds == ["input_lost", "input_recovered"], events
    lost, rec = (e for e in events if e.kind.startswith("input_"))
    assert lost.data["source"] == "link" and "nothing intact" in lost.data["reason"]
    # silent for 0.5 s, lost after 0.15 s of it: lost some 0.35 s (the scheduler's slack aside)
    assert 0.2 < rec.data["lost_s"] < 0.6
    assert held_seen and all(held_seen)
    assert report.not_sent["silence"] > 0
    st_ = reader.stats
    assert 0.8 < st_.clock_ratio < 1.25
    # the device kept numbering through the silence: the frames it did not send are lost, exactly
    assert st_.lost == report.not_sent["silence"] and st_.resets == 0


def test_a_port_that_disappears_and_comes_back(tmp_path):
    desc = description(camera_hz=200.0, sensor_hz=100.0, lost_after_s=0.2, reconnect_s=0.05)
    link = tmp_path / "ttyOCUSIM"
    port = PtyPort(link)
    reader = LinkReader(str(link), desc, n_cameras=N_CAMERAS).open()
    src = frames_source(synthetic_frames(300, 200.0, 4), N_CAMERAS, 200.0, desc)
    handle = start_emulator(src, parse_faults("disconnect=0.5:0.4"), description=desc, port=port)
    exposures, events, report = read_until_stopped(reader, handle, 6.0, 0.3)
    ins = [e for e in events if e.kind.startswith("input_")]
    # a loaded machine's scheduler may hold the emulator's start or the reader's thread past lost_after_s (0.2 s):
    # a silence lost and recovered at once ("no frame since the link opened", "nothing intact"), which is not this
    # test's business; such pairs are set aside (and each is a short one)
    stalls = [i for i in range(len(ins) - 1) if ins[i].kind == "input_lost" and not ins[i].data["reason"].startswith(
              "port failed") and ins[i + 1].kind == "input_recovered"]
    assert all(ins[i + 1].data["lost_s"] < 1.0 for i in stalls), events
    ins = [e for i, e in enumerate(ins) if i not in stalls and i - 1 not in stalls]
    # lost when the port went, back when it came; lost again once the source ended and the device fell silent
    assert [e.kind for e in ins] == ["input_lost", "input_recovered", "input_lost"], events
    assert ins[0].data["reason"].startswith("port failed")
    assert 0.3 < ins[1].data["lost_s"] < 0.7 and "nothing intact" in ins[2].data["reason"]
    st_ = reader.stats
    assert st_.opens == 2 and st_.resets == 0
    assert report.not_sent["disconnect"] > 0
    # what the device numbered while the port was away is lost, and so is what sat unread in the old pty
    assert st_.lost >= report.not_sent["disconnect"]
    assert st_.frames_ok + st_.lost == report.frames  # the reader opened before the device sent anything
    frames = [e.frame for e in exposures]
    assert frames == sorted(set(frames)) and frames[-1] == 299


def test_a_device_that_restarts_is_a_reset_not_a_loss(tmp_path):
    desc = description(camera_hz=500.0, sensor_hz=0.0, reconnect_s=0.05)
    link = tmp_path / "tty"
    port = PtyPort(link)
    reader = LinkReader(str(link), desc, n_cameras=N_CAMERAS).open()
    first = Emulator(frames_source(synthetic_frames(50, 500.0, 1), N_CAMERAS, 500.0, desc), port, desc,
                     realtime=False, epoch=1)
    time.sleep(0.05)
    first.run()
    drain(reader, lambda u: reader.stats.exposures >= 50, 3)
    second = Emulator(frames_source(synthetic_frames(50, 500.0, 2), N_CAMERAS, 500.0, desc), port, desc,
                      realtime=False, epoch=2)
    second.run()
    drain(reader, lambda u: reader.stats.exposures >= 100, 3)
    reader.close()
    port.close()
    st_ = reader.stats
    assert st_.resets == 1 and st_.lost == 0 and st_.out_of_order == 0 and st_.exposures == 100


def test_twice_the_rate_is_taken_and_seen():
    desc = description(camera_hz=100.0, sensor_hz=0.0)
    port = PtyPort()
    reader = LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()
    src = frames_source(synthetic_frames(100, 100.0, 5), N_CAMERAS, 100.0, desc)
    t0 = time.monotonic()
    report = Emulator(src, port, desc, parse_faults("rate=2"), realtime=True).run()
    wall = time.monotonic() - t0
    ups = drain(reader, lambda u: reader.stats.exposures >= 100, 3)
    reader.close()
    port.close()
    ex = [e for u in ups for e in u.exposures]
    assert len(ex) == 100 and reader.stats.lost == 0
    # 0.99 s of device time in about half a second of wall time
    assert ex[-1].t - ex[0].t == pytest.approx(0.99, abs=1e-6)
    assert 0.45 < wall < 0.8
    arrival = ex[-1].arrival_s - ex[0].arrival_s
    assert arrival < 0.75 * (ex[-1].t - ex[0].t)
    assert 1.6 < reader.stats.clock_ratio < 2.4  # the reader sees the device's clock run twice as fast
    assert report.behind_s < 0.2


def test_commands_are_acknowledged():
    desc = description(camera_hz=200.0, sensor_hz=0.0)
    port = PtyPort()
    reader = LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()
    handle = start_emulator(frames_source(synthetic_frames(400, 200.0, 6), N_CAMERAS, 200.0, desc),
                            description=desc, port=port)
    time.sleep(0.2)
    ids = {
        reader.command(Opcode.PING): "ok",
        reader.command(Opcode.SET_EXPOSURE, struct.pack("<I", 777)): "ok",
        reader.command(Opcode.SET_EXPOSURE, struct.pack("<I", 0)): "bad_args",
        reader.command(Opcode.SET_OUTPUT, struct.pack("<BH", 2, 4000)): "ok",
        reader.command(200): "unknown",
    }
    ups = drain(reader, lambda u: sum(len(x.commands) for x in u) >= len(ids), 3)
    results = {c.command_id: c for u in ups for c in u.commands}
    assert {cid: results[cid].status for cid in ids} == ids
    assert results[list(ids)[3]].result == struct.pack("<BH", 2, 4000)
    time.sleep(0.1)
    later = [e for u in drain(reader, lambda u: len(u) > 20, 1) for e in u.exposures]
    assert later and all(e.exposure_s == pytest.approx(777e-6) for e in later)
    stop = reader.command(Opcode.STOP)
    drain(reader, lambda u: any(c.command_id == stop for x in u for c in x.commands), 2)
    time.sleep(0.05)
    reader.poll()
    quiet = drain(reader, lambda u: False, 0.3)
    assert not any(u.exposures for u in quiet) and not reader.lost  # heartbeats go on
    handle.stop()
    reader.close()
    assert handle.emulator.outputs == {2: 4000}


def test_an_unanswered_command_times_out():
    port = PtyPort()
    reader = LinkReader(port.url, n_cameras=N_CAMERAS, ack_timeout_s=0.05, retries=2).open()
    cid = reader.command(Opcode.PING)
    ups = drain(reader, lambda u: any(x.commands for x in u), 2)
    reader.close()
    port.close()
    (res,) = [c for u in ups for c in u.commands]
    assert (res.command_id, res.status) == (cid, "timeout")
    assert reader.stats.retries == 2 and reader.stats.command_timeouts == 1
    assert 0.1 <= res.round_trip_s < 1.0


def test_a_command_sent_again_is_done_once():
    desc = load_link_description()
    port = PtyPort()
    emu = Emulator(frames_source([], N_CAMERAS, 100.0, desc), port, desc)
    from mechanical.link.protocol import Command
    a = emu._execute(Command(5, Opcode.SET_OUTPUT, struct.pack("<BH", 1, 10)))
    emu.outputs[1] = 99  # changed since: a second execution would set it back
    b = emu._execute(Command(5, Opcode.SET_OUTPUT, struct.pack("<BH", 1, 10)))
    port.close()
    assert a == b and emu.outputs[1] == 99


def test_a_silent_port_from_the_start_is_lost():
    port = PtyPort()
    reader = LinkReader(port.url, description(lost_after_s=0.05)).open()
    ups = drain(reader, lambda u: any(x.events for x in u), 2)
    reader.close()
    port.close()
    (e,) = [e for u in ups for e in u.events]
    assert e.kind == "input_lost" and "no frame since the link opened" in e.data["reason"]


def test_a_missing_port_is_a_clear_error_or_is_waited_for(tmp_path):
    path = tmp_path / "nothing"
    with pytest.raises(LinkError, match=f"{path}: cannot open the link"):
        LinkReader(str(path)).open()
    with pytest.raises(LinkError, match="cannot open the link"):
        LinkReader("nosuchscheme://x").open()
    reader = LinkReader(str(path), description(reconnect_s=0.02, lost_after_s=5.0), n_cameras=N_CAMERAS,
                        wait_for_port=True).open()
    time.sleep(0.1)
    port = PtyPort(path)
    desc = reader.description
    handle = start_emulator(frames_source(synthetic_frames(40, 200.0, 7), N_CAMERAS, 200.0, desc),
                            description=desc, port=port)
    drain(reader, lambda u: reader.stats.exposures >= 30, 3)
    handle.stop()
    reader.close()
    assert reader.stats.exposures >= 30


def test_a_newer_protocol_version_and_a_malformed_payload_are_counted_not_taken():
    from mechanical.link.framing import encode_frame
    from mechanical.link.protocol import MsgType, encode
    port = PtyPort()
    reader = LinkReader(port.url, n_cameras=1).open()
    t, p = encode(SensorPacket(5, {0: 100}))
    good = encode_frame(t, 1, 0, p)
    newer = encode_frame(t, 1, 1, p, version=2)
    malformed = encode_frame(MsgType.SENSORS, 1, 2, p[:-1])
    good2 = encode_frame(t, 1, 3, encode(SensorPacket(6, {0: 200}))[1])
    import os
    os.write(port.master, good + newer + malformed + good2)
    ups = drain(reader, lambda u: reader.stats.sensor_packets >= 2, 2)
    reader.close()
    port.close()
    st_ = reader.stats
    assert (st_.unsupported, st_.malformed, st_.sensor_packets) == (1, 1, 2)
    assert [u.sensors["slit_lamp_x_mm"].raw for u in ups if u.sensors] in ([100, 200], [200])


def test_loop_url_opens():
    """pyserial's loop:// (what is written comes back): the reader's own IDENTIFY returns as a command frame."""
    reader = LinkReader("loop://", description(lost_after_s=5.0)).open()
    drain(reader, lambda u: reader.stats.frames_ok >= 1, 2)
    reader.close()
    assert reader.stats.by_type == {"command": 1} and reader.stats.corrupt == 0


def test_a_reader_whose_pty_closed_does_not_take_the_next_pty_made_at_its_number():
    """A pty's number is free again once it closes, and the next pty made (by any program) gets the lowest free
    one: a reader left reading a closed /dev/pts/N must not open the new /dev/pts/N and take its owner's bytes (a
    reader that did flushed and split another test's link: its reader counted fewer bytes than were written)."""
    import os

    desc = description(reconnect_s=0.01, lost_after_s=5.0)
    first = PtyPort()
    old = LinkReader(first.url, desc, n_cameras=N_CAMERAS).open()
    first.close()
    events = [e for u in drain(old, lambda u: old.lost, 5) for e in u.events]
    made = []  # ptys until one is at the old reader's number: ours, or another program's that took it first
    while not os.path.exists(first.url) and len(made) < 64:
        made.append(PtyPort())
    try:
        assert os.path.exists(first.url)
        ours = next((p for p in made if p.url == first.url), None)
        new = None
        wire = b"\x00" + bytes(range(1, 256)) * 100 + b"\x00"  # 25,500 bytes: more than a tty's 4 KiB buffer
        if ours is not None:
            new = LinkReader(ours.url, desc, n_cameras=N_CAMERAS).open()
            assert ours.write(wire) == len(wire)
            drain(new, lambda u: new.stats.bytes >= len(wire), 5)
        time.sleep(50 * desc.settings.reconnect_s)  # fifty of the old reader's chances to open it again
        assert old.stats.opens == 1 and old.stats.bytes == 0 and old.lost
        if new is not None:
            new.close()
            assert new.stats.bytes == len(wire) and new.stats.opens == 1
    finally:
        old.close()
        for p in made:
            p.close()
    (lost,) = [e for e in events if e.kind == "input_lost"]
    assert lost.data["reason"].startswith("port failed") and "not opened again" in lost.data["reason"]
    assert old.gone is not None and first.url in old.gone


def test_two_readers_never_share_a_port():
    """A port is opened with an exclusive lock: a second reader is refused in one line while the first holds it
    (two readers would each take a part of its bytes), or, waiting for the port, opens it once the first closed."""
    port = PtyPort()
    desc = description(reconnect_s=0.01, lost_after_s=5.0)
    first = LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()
    try:
        with pytest.raises(LinkError, match=f"^{port.url}: cannot open the link \\(.*lock") as e:
            LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()
        assert "\n" not in str(e.value)
        waiting = LinkReader(port.url, desc, n_cameras=N_CAMERAS, wait_for_port=True).open()
        time.sleep(0.1)
        assert waiting.stats.opens == 0 and "lock" in waiting.open_error
        first.close()
        drain(waiting, lambda u: waiting.stats.opens == 1, 5)
        port.write(encode_sensors_frame())
        drain(waiting, lambda u: waiting.stats.sensor_packets == 1, 5)
        waiting.close()
        assert waiting.stats.opens == 1 and waiting.stats.sensor_packets == 1
    finally:
        first.close()
        port.close()


def encode_sensors_frame() -> bytes:
    """One intact sensor frame (epoch 1, sequence 0)."""
    from mechanical.link.framing import encode_frame
    from mechanical.link.protocol import encode

    t, p = encode(SensorPacket(5, {0: 100}))
    return encode_frame(t, 1, 0, p)
