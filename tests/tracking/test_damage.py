"""Damaged streams, as a user meets them: random bytes in an image chunk, a spots chunk or the attachments, malformed
messages, and ``ocusim stream recover``. Every check is against the clean stream's replay and the layout of its
chunks read independently with the official ``mcap`` package.

Issue 11's table, row by row: before, an image chunk's damage went unreported (CRCs never checked), a spots chunk's
damage dropped every later frame, attachment damage ended in a traceback, a malformed spots entry ended in a
traceback with an empty output, and a non-JSON message dropped every frame after it.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType, Writer

from ocusim.config import apply, load_config
from ocusim.demo import run_demo
from tracking.mcapscan import _DATA_END_HEAD
from tracking.replay import replay
from tracking.stream import recover_stream, stream_info

OCUSIM = [sys.executable, "-m", "ocusim"]


@dataclass
class Chunk:
    start: int
    end: int
    topics: set[str]
    frames: set[int]  # the frames of its spots messages
    held: set[int]  # the frames of all its messages that carry one (spots, truth)


@dataclass
class Clean:
    path: Path
    data: bytes
    records: dict[int, dict]  # the clean replay, frame -> record
    chunks: list[Chunk]
    spot_chunks: dict[int, set[int]]  # frame -> the chunks (indexes) that hold its spots messages
    attachments: dict[str, tuple[int, int]]  # name -> byte range


def _read_jsonl(path: Path) -> dict[int, dict]:
    out = {}
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        out[rec["frame"]] = rec
    return out


def _layout(path: Path) -> tuple[list[Chunk], dict[int, set[int]], dict[str, tuple[int, int]]]:
    """Each chunk's byte range, topics and spots frames, by the official reader (its summary and its own chunk
    decoder), independent of tracking.mcapscan."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message
    from mcap.records import Chunk as McapChunk
    from mcap.stream_reader import breakup_chunk

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    data = path.read_bytes()
    topics = {c.id: c.topic for c in summary.channels.values()}
    chunks, spot_chunks = [], {}
    for k, ci in enumerate(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)):
        import io

        body = data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        chunk = McapChunk.read(ReadDataStream(io.BytesIO(body)))
        seen, frames, held = set(), set(), set()
        for rec in breakup_chunk(chunk, validate_crc=True):
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            if isinstance(rec, Message):
                topic = topics[rec.channel_id]
                seen.add(topic)
                msg = json.loads(rec.data)
                if topic.endswith("/spots"):
                    frames.add(msg["frame"])
                    spot_chunks.setdefault(msg["frame"], set()).add(k)
                if topic.endswith("/spots") or topic == "/truth/leds":
                    held.add(msg["frame"])
        chunks.append(Chunk(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, seen, frames, held))
    atts = {a.name: (a.offset, a.offset + a.length) for a in summary.attachment_indexes}
    return chunks, spot_chunks, atts


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Clean:
    """A real session recording (1 s of the peel: 250 exposures of 3 cameras, raw frames every 0.25 s, truth,
    controls, events), and its clean replay."""
    out = tmp_path_factory.mktemp("clean")
    config = apply(load_config(None), {"demo": {"duration_s": 1.0, "images_every_s": 0.25, "seed": 5},
                                       "render": {"enabled": False}})
    result = run_demo(config, out, {"command": "test"}, membrane=False)
    r = replay(result.stream, out / "clean.jsonl")
    assert r.frames == 250 and r.intact
    chunks, spot_chunks, atts = _layout(result.stream)
    return Clean(result.stream, result.stream.read_bytes(), _read_jsonl(out / "clean.jsonl"), chunks, spot_chunks,
                 atts)


def _noise(rng: random.Random, n: int) -> bytes:
    return bytes(rng.randrange(256) for _ in range(n))


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _same(a: dict, b: dict, tol: float = 1e-6) -> bool:
    """Two replay records equal, numbers within ``tol``."""
    if type(a) is not type(b) and not (isinstance(a, int | float) and isinstance(b, int | float)):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y, tol) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return abs(a - b) <= tol
    return a == b


def _run(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([*OCUSIM, *args], capture_output=True, text=True, timeout=300)


def _one_error_line(p: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("ocusim: error:")]
    assert len(lines) == 1, p.stderr
    return lines[0]


def test_random_bytes_in_an_image_chunk_are_found_and_cost_no_frame(clean, tmp_path):
    image = next(c for c in clean.chunks if c.topics and all(t.endswith("/image") for t in c.topics))
    rng = random.Random(11)
    mid = (image.start + image.end) // 2
    data = bytearray(clean.data)
    data[mid:mid + 1024] = _noise(rng, 1024)
    bad = _write(tmp_path, "image.mcap", bytes(data))
    with open(bad, "rb") as f, pytest.raises(CRCValidationError):  # the damage is real: the official reader refuses it
        for _ in make_reader(f, validate_crcs=True).iter_messages():
            pass
    info = stream_info(bad)
    (d,) = info["damage"]
    assert (d["start_byte"], d["end_byte"], d["what"], d["reason"]) == (image.start, image.end, "chunk", "CRC mismatch")
    assert set(d["lost"]) == image.topics and d["contents_known"]
    p = _run(["stream", "info", str(bad)])
    assert p.returncode == 1 and f"the first at byte {image.start}" in _one_error_line(p)
    assert f"bytes {image.start}-{image.end} (chunk: CRC mismatch)" in p.stdout
    r = replay(bad, tmp_path / "out.jsonl")
    assert r.frames == 250 and r.damage and not r.intact
    got = _read_jsonl(tmp_path / "out.jsonl")
    assert all(_same(got[f], clean.records[f]) for f in clean.records) and got.keys() == clean.records.keys()


def test_a_hole_at_the_head_of_an_image_chunk_costs_no_frame_of_the_chunk_after_it(clean, tmp_path):
    """1,000 bytes cut right after an image chunk's record header: its length survives, its body lost its head, so
    the next chunk (spots) now starts inside the length it claims and runs past it. The scan found nothing there that
    fits in the damaged chunk's claimed span, skipped to that span's end (inside the next chunk) and lost every frame
    of the next chunk with it (the fuzz test found it: 23 frames of 250). A record that proves itself may start inside
    the span and run past it."""
    k = next(i for i, c in enumerate(clean.chunks[:-1]) if c.topics and all(t.endswith("/image") for t in c.topics)
             and clean.chunks[i + 1].frames)
    image, after = clean.chunks[k], clean.chunks[k + 1]
    assert after.start - image.end < 1000  # the next chunk begins within what the hole takes off the claimed span
    data = clean.data[:image.start + 9] + clean.data[image.start + 9 + 1000:]
    bad = _write(tmp_path, "hole.mcap", data)
    r = replay(bad, tmp_path / "out.jsonl")
    got = _read_jsonl(tmp_path / "out.jsonl")
    assert after.frames and after.frames <= got.keys(), sorted(after.frames - got.keys())
    assert all(_same(got[f], clean.records[f]) for f in after.frames)
    assert r.damage and not r.intact


def test_random_bytes_in_a_spots_chunk_cost_that_chunk_only(clean, tmp_path):
    spots = [k for k, c in enumerate(clean.chunks) if c.frames and not any(t.endswith("/image") for t in c.topics)]
    k = spots[len(spots) // 2]
    chunk = clean.chunks[k]
    data = bytearray(clean.data)
    at = chunk.start + 100
    data[at:at + 1024] = _noise(random.Random(12), 1024)
    bad = _write(tmp_path, "spots.mcap", bytes(data))
    p = _run(["replay", str(bad), "--out", str(tmp_path / "out.jsonl"), "--json", "--quiet"])
    assert p.returncode == 1 and "intact frames were replayed" in _one_error_line(p)
    summary = json.loads(p.stdout)
    (d,) = summary["damage"]
    assert (d["start_byte"], d["end_byte"]) == (chunk.start, chunk.end)
    # the frames the report names are the frames the chunk held (read independently by the official reader)
    assert d["frames"] == [min(chunk.held), max(chunk.held)]
    got = _read_jsonl(tmp_path / "out.jsonl")
    wholly_lost = {f for f, ks in clean.spot_chunks.items() if ks == {k}}
    assert set(clean.records) - set(got) == wholly_lost and wholly_lost
    assert max(got) == 249  # every frame after the damage too
    after = max(chunk.frames) + 1
    for f, rec in got.items():
        if clean.spot_chunks[f].isdisjoint({k}) and f != after:
            assert _same(rec, clean.records[f]), f
    # the first frame after the gap is acquired afresh, without a history: the same LEDs, within 0.05 mm (a camera
    # whose spot lies off the pair's epipolar projection may not join at once), and the next frame is the same again
    for name, p in clean.records[after]["leds"].items():
        assert np.linalg.norm(np.subtract(got[after]["leds"][name], p)) < 0.05, name
    assert _same(got[after + 1], clean.records[after + 1])


def test_damaged_rig_attachment_names_it_and_a_rig_replays_everything(clean, tmp_path):
    a, b = clean.attachments["rig.toml"]
    data = bytearray(clean.data)
    data[a + 60:a + 60 + 400] = _noise(random.Random(13), 400)
    bad = _write(tmp_path, "att.mcap", bytes(data))
    info = stream_info(bad)
    assert info["damaged_attachments"] == ["rig.toml"] and info["frames"] == 250
    p = _run(["stream", "info", str(bad)])
    assert p.returncode == 1 and "attachment rig.toml: CRC mismatch" in p.stdout
    _one_error_line(p)
    p = _run(["replay", str(bad), "--quiet"])
    assert p.returncode == 1 and "rig.toml attachment is damaged" in _one_error_line(p) and "--rig" in p.stderr
    rig_dir = tmp_path / "rig"
    assert _run(["rig", "export", str(rig_dir)]).returncode == 0
    r = replay(bad, tmp_path / "out.jsonl", rig_dir / "rig.toml")
    assert r.frames == 250
    got = _read_jsonl(tmp_path / "out.jsonl")
    assert all(_same(got[f], clean.records[f]) for f in clean.records)


def _rewrite(src: Path, dst: Path, replace: dict[tuple[str, int], bytes]) -> None:
    """Copy ``src`` with the official writer, the message (topic, frame) replaced by the given bytes."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD, chunk_size=32 * 1024)
        w.start(profile="ocusim")
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        ids: dict[int, int] = {}
        for schema, channel, m in r.iter_messages(log_time_order=False):
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            data = m.data
            frame = json.loads(data).get("frame")
            data = replace.get((channel.topic, frame), data)
            w.add_message(ids[channel.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


MALFORMED = {
    ("/cameras/0/spots", 40): b'{"frame":40,"t":0.16,"spots":[["a","b",1,2]]}',
    ("/cameras/1/spots", 41): b'{"frame":41,"t":0.164,"spots":[[1.0,2.0]]}',
    ("/cameras/2/spots", 42): b'{"frame":42,"t":0.168}',
    ("/cameras/0/spots", 43): b'{"frame":-5,"t":0.172,"spots":[]}',
    ("/cameras/1/spots", 99): b'{"frame":99, this is not JSON',
    ("/truth/leds", 120): b'{"frame":120,"t":0.48,"leds":{"eye_a":"here"}}',
}


def test_malformed_messages_are_skipped_counted_and_named(clean, tmp_path):
    bad = tmp_path / "malformed.mcap"
    _rewrite(clean.path, bad, MALFORMED)
    p = _run(["replay", str(bad), "--out", str(tmp_path / "out.jsonl"), "--json", "--quiet"])
    assert p.returncode == 1 and "6 malformed messages skipped" in _one_error_line(p)
    summary = json.loads(p.stdout)
    assert summary["frames"] == 250 and not summary["damage"]
    named = {(b["topic"], b["frame"]) for b in summary["bad_messages"]}
    assert named == {("/cameras/0/spots", 40), ("/cameras/1/spots", 41), ("/cameras/2/spots", 42),
                     ("/cameras/0/spots", -5), ("/cameras/1/spots", None), ("/truth/leds", 120)}
    reasons = " | ".join(b["reason"] for b in summary["bad_messages"])
    assert "spot 0 is ['a', 'b', 1, 2]" in reasons and "frame -5 is negative" in reasons and "not JSON" in reasons
    got = _read_jsonl(tmp_path / "out.jsonl")
    assert got.keys() == clean.records.keys()  # nothing dropped after a bad message
    # the camera whose message was skipped is missing from that frame, and only from that frame
    assert got[40]["missing_cameras"] == [0] and got[41]["missing_cameras"] == [1] and got[99]["missing_cameras"] == [1]
    for f in set(clean.records) - {40, 41, 42, 43, 99}:
        assert _same(got[f], clean.records[f]), f


def test_recover_writes_a_file_the_official_reader_validates_and_replays_the_same(clean, tmp_path):
    data = bytearray(clean.data)
    rng = random.Random(14)
    # spots chunks that hold the kilobyte of noise: a recording's chunks follow the wall clock, and on a loaded machine
    # one may be shorter (966-1,231 bytes seen), so that the noise ran into the next chunk, a fourth damaged range
    spots = [c for c in clean.chunks if c.frames and not any(t.endswith("/image") for t in c.topics)
             and c.end - c.start > 50 + 1024 + 64]
    for c in (spots[1], spots[-2]):
        at = c.start + 50
        data[at:at + 1024] = _noise(rng, 1024)
    images = [c for c in clean.chunks if any(t.endswith("/image") for t in c.topics)]
    data[images[1].start + 9:images[1].start + 9 + 8] = b"\xff" * 8  # a header's time field, outside the CRC
    data[images[2].start + 1:images[2].start + 9] = (10 ** 12).to_bytes(8, "little")  # a length that runs off
    bad = _write(tmp_path, "bad.mcap", bytes(data))
    out = tmp_path / "recovered.mcap"
    p = _run(["stream", "recover", str(bad), str(out)])
    assert p.returncode == 0, p.stderr
    assert "left out 3 damaged byte ranges" in p.stdout
    with open(out, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        n = sum(1 for _ in r.iter_messages())
        assert {a.name for a in r.iter_attachments()} == set(clean.attachments)
    assert n > 0
    p = _run(["stream", "info", str(out)])
    assert p.returncode == 0, p.stderr
    broken = replay(bad, tmp_path / "broken.jsonl")
    fixed = replay(out, tmp_path / "fixed.jsonl")
    assert len(broken.damage) == 3 and fixed.intact and fixed.frames == broken.frames < 250
    assert (tmp_path / "broken.jsonl").read_text() == (tmp_path / "fixed.jsonl").read_text()
    p = _run(["stream", "recover", str(bad), str(out)])
    assert p.returncode == 1 and "exists; pass --force" in _one_error_line(p)


def _chunk_reads(path: Path, chunks: list[Chunk]) -> list[bool]:
    """Whether each of ``chunks`` (the clean layout's) still decodes, CRC checked, by the official reader's decoder."""
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk as McapChunk
    from mcap.stream_reader import breakup_chunk

    data = path.read_bytes()
    ok = []
    for c in chunks:
        try:
            chunk = McapChunk.read(ReadDataStream(io.BytesIO(data[c.start + 9:c.end])))
            list(breakup_chunk(chunk, validate_crc=True))
            ok.append(True)
        except Exception:  # noqa: BLE001 - any failure to decode is a chunk lost
            ok.append(False)
    return ok


def test_a_recovery_that_saves_no_message_says_so_leaves_no_file_and_keeps_an_old_one(clean, tmp_path):
    """Every chunk's records overwritten (each chunk's CRC fails by the official reader): nothing can be copied, so
    the recovery says so, exits 1 and leaves no output (nor a part file); an existing output (--force) stays as it
    was. Before, it wrote an empty copy and exited 0."""
    data = bytearray(clean.data)
    rng = random.Random(21)
    for c in clean.chunks:
        data[c.start + 50:c.end] = _noise(rng, c.end - c.start - 50)
    bad = _write(tmp_path, "bad.mcap", bytes(data))
    assert not any(_chunk_reads(bad, clean.chunks))  # the official reader decodes none of them
    folder = tmp_path / "out"
    folder.mkdir()
    out = folder / "recovered.mcap"
    p = _run(["stream", "recover", str(bad), str(out)])
    line = _one_error_line(p)
    assert p.returncode == 1, p.stderr
    assert line.startswith(f"ocusim: error: {bad}: no intact message to copy (") and str(out) in line, line
    assert list(folder.iterdir()) == []
    out.write_bytes(b"an earlier copy")
    p = _run(["stream", "recover", str(bad), str(out), "--force", "--json"])
    assert p.returncode == 1 and "no intact message to copy" in _one_error_line(p)
    assert json.loads(p.stdout)["messages"] == 0 and json.loads(p.stdout)["output"] is None
    assert out.read_bytes() == b"an earlier copy" and [q.name for q in folder.iterdir()] == ["recovered.mcap"]


def test_a_stream_without_messages_recovers_to_nothing(tmp_path):
    """An intact MCAP file of the official writer with a channel and no message: nothing to save, exit 1, no file."""
    src = tmp_path / "empty.mcap"
    with open(src, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        w.register_channel("/cameras/0/spots", "json", 0)
        w.finish()
    with open(src, "rb") as f:
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) == 0
    out = tmp_path / "copy.mcap"
    p = _run(["stream", "recover", str(src), str(out)])
    assert p.returncode == 1 and f"{src}: no intact message to copy" in _one_error_line(p)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["empty.mcap"]


def test_one_damaged_range_is_said_in_the_singular(clean, tmp_path):
    """One spots chunk with noise in it (the official reader fails that chunk alone): the recovery's line says
    ``1 damaged byte range``, not ``1 damaged byte ranges``."""
    data = bytearray(clean.data)
    spots = [c for c in clean.chunks if c.frames and not any(t.endswith("/image") for t in c.topics)
             and c.end - c.start > 50 + 256 + 64]
    target = spots[len(spots) // 2]
    data[target.start + 50:target.start + 50 + 256] = _noise(random.Random(8), 256)
    bad = _write(tmp_path, "bad.mcap", bytes(data))
    reads = _chunk_reads(bad, clean.chunks)
    assert reads.count(False) == 1 and not reads[clean.chunks.index(target)]
    p = _run(["stream", "recover", str(bad), str(tmp_path / "copy.mcap")])
    assert p.returncode == 0, p.stderr
    assert "left out 1 damaged byte range and 0 malformed messages" in p.stdout, p.stdout


def test_recover_refuses_to_overwrite_its_input(clean, tmp_path):
    src = _write(tmp_path, "s.mcap", clean.data)
    p = _run(["stream", "recover", str(src), str(src), "--force"])
    assert p.returncode == 1 and "another file" in _one_error_line(p)
    assert src.read_bytes() == clean.data


def test_not_mcap_and_empty_and_a_folder(tmp_path):
    for name, data in (("empty.mcap", b""), ("text.mcap", b"hello, this is text" * 50),
                       ("random.mcap", _noise(random.Random(3), 5000))):
        p = _run(["stream", "info", str(_write(tmp_path, name, data))])
        assert p.returncode == 1 and "not an MCAP file" in _one_error_line(p), name
    p = _run(["replay", str(tmp_path)])
    assert p.returncode == 1 and "is a folder" in _one_error_line(p)


def test_frames_of_the_recording_match_the_layout(clean):
    """The fixture's own check: the layout reader and the clean replay agree (every frame in some chunk)."""
    assert set(clean.spot_chunks) == set(clean.records) == set(range(250))
    assert np.all(np.diff([c.start for c in clean.chunks]) > 0)


# ---------------------------------------------------------------------------------------------------------------------
# The fuzz suite: random damage of every kind, and the properties that must hold whatever the damage.

import os  # noqa: E402
import tempfile  # noqa: E402

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tracking.stream import StreamError  # noqa: E402

# OCUSIM_FUZZ_EXAMPLES=2000 for a long run (random seeds); the default run is short and reproducible.
FUZZ_EXAMPLES = int(os.environ.get("OCUSIM_FUZZ_EXAMPLES", "0"))
FUZZ = settings(max_examples=FUZZ_EXAMPLES or 25, deadline=None, database=None, derandomize=not FUZZ_EXAMPLES,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@st.composite
def damage(draw, n: int, chunk_starts: list[int]):
    """One mutation of a file of ``n`` bytes: random bytes, a hole, a repeated chunk, a truncation, a splice."""
    kind = draw(st.sampled_from(["noise", "noise", "hole", "repeat", "truncate", "splice"]))
    if kind == "noise":
        return kind, draw(st.integers(0, n - 1)), draw(st.integers(1, 4096)), draw(st.integers(0, 2**32))
    if kind == "hole":
        return kind, draw(st.integers(0, n - 1)), draw(st.integers(1000, 40000)), 0
    if kind == "repeat":
        k = draw(st.integers(0, len(chunk_starts) - 1))
        j = draw(st.integers(0, len(chunk_starts) - 1))
        return kind, k, j, 0
    if kind == "truncate":
        return kind, draw(st.integers(1, n - 1)), 0, 0
    a = draw(st.integers(0, n - 1))
    return kind, a, draw(st.integers(a, n)), 0


def _apply(clean: Clean, data: bytes, mutation) -> bytes:
    kind, a, b, seed = mutation
    if kind == "noise":
        return data[:a] + _noise(random.Random(seed), min(b, len(data) - a)) + data[a + b:]
    if kind == "hole":
        return data[:a] + data[a + b:]
    if kind == "repeat":  # chunk a's record written again before chunk b (offsets in the clean file)
        c, at = clean.chunks[a], clean.chunks[b].start
        if len(data) != len(clean.data):
            return data
        return data[:at] + clean.data[c.start:c.end] + data[at:]
    if kind == "truncate":
        return data[:a]
    return data[:a] + data[b:]  # splice: the part before a joined to the part after b


def _covered(f: int, report: list[dict], bad_frames: set[int]) -> bool:
    if f in bad_frames:
        return True
    return any(d["frames"] and d["frames"][0] <= f <= d["frames"][1] for d in report) or \
        any(not d["contents_known"] for d in report)


def _check_damaged(clean: Clean, data: bytes, tmp: Path, recover: bool, rig_path: Path | None = None) -> None:
    bad = _write(tmp, "fuzz.mcap", data)
    try:
        r = replay(bad, tmp / "out.jsonl", rig_path)
    except StreamError as e:
        assert rig_path is None, str(e)  # given a rig, only a file that is no MCAP at all may refuse, and none here is
        # only a file whose start (magic, header, attachments) is gone has no rig or is no MCAP at all
        first_chunk = clean.chunks[0].start
        assert data[:first_chunk] != clean.data[:first_chunk], str(e)
        assert "not an MCAP file" in str(e) or "rig" in str(e), str(e)
        return
    got = _read_jsonl(tmp / "out.jsonl") if (tmp / "out.jsonl").exists() else {}
    assert set(got) <= set(clean.records)  # nothing invented, no frame twice (the file is keyed by frame)
    assert len(got) == r.frames
    intact = [data.find(clean.data[c.start:c.end]) >= 0 for c in clean.chunks]
    times = {f: rec["t"] for f, rec in clean.records.items()}
    bad_frames = {b.frame for b in r.bad_messages if b.frame is not None}
    by_t = {round(t, 6): f for f, t in times.items()}
    bad_frames |= {by_t.get(round(b.t, 6)) for b in r.bad_messages if b.frame is None}
    undefined = any("never defined" in b.reason for b in r.bad_messages)
    for f, chunks in clean.spot_chunks.items():
        whole = all(intact[k] for k in chunks)
        if whole and not undefined:
            # every frame of the intact chunks is replayed...
            assert f in got, (f, r.error)
            # ...with the clean stream's output, unless the damage took the frame before it (a fresh acquisition)
            if f - 1 in got and _same(got[f - 1], clean.records.get(f - 1, {})):
                assert _same(got[f], clean.records[f]), f
        if f not in got or not _same(got[f], clean.records[f]):
            # a frame lost or changed is one the report names
            assert not whole or undefined or _covered(f, r.damage_report, bad_frames) or f - 1 not in got or \
                not _same(got[f - 1], clean.records.get(f - 1, {})), (f, r.damage_report)
    if data != clean.data and not r.intact:
        assert r.damage_report or r.bad_messages
    if recover:
        out = tmp / "recovered.mcap"
        recover_stream(bad, out)
        with open(out, "rb") as f:
            for _ in make_reader(f, validate_crcs=True).iter_messages():
                pass
        r2 = replay(out, tmp / "recovered.jsonl", rig_path)
        assert r2.intact and r2.frames == r.frames
        assert (tmp / "recovered.jsonl").read_text() == (tmp / "out.jsonl").read_text()


@pytest.fixture(scope="module")
def chunk_starts(clean):
    return [c.start for c in clean.chunks]


def test_fuzz_damaged_streams(clean, chunk_starts):
    """Random damage of every kind, one to three at once: never a traceback; every frame of every intact chunk
    replayed, with the clean stream's output; every frame lost or changed named by the report; and ``recover``'s copy
    valid for the official reader and replaying to the same output."""
    n = len(clean.data)

    @FUZZ
    @given(st.lists(damage(n, chunk_starts), min_size=1, max_size=3), st.booleans())
    def run(mutations, recover):
        data = clean.data
        for m in mutations:
            data = _apply(clean, data, m)
            if not data:
                return
        with tempfile.TemporaryDirectory() as tmp:
            _check_damaged(clean, data, Path(tmp), recover)

    run()


def test_every_chunk_repeated_at_the_start(clean, tmp_path):
    """Each chunk written again before the first one, in turn: nothing lost, every frame as the clean replay.

    The chunk layout depends on the recording's timing. CI met one where the copy of a spots chunk starts at the same
    time as the image chunk before it, which holds the two other cameras' spots of the frame before: the copy, read
    first, made those spots look repeated and the frame was tracked from one camera. Every chunk is tried in turn, so
    the tie is covered wherever this run's layout puts it."""
    with open(clean.path, "rb") as f:
        starts = [ci.message_start_time for ci in make_reader(f).get_summary().chunk_indexes]
    assert len(set(starts)) < len(starts), "no two chunks start at the same time: the case this test is for is gone"
    for k in range(len(clean.chunks)):
        out = tmp_path / f"copy_of_{k}"
        out.mkdir()
        _check_damaged(clean, _apply(clean, clean.data, ("repeat", k, 0, 0)), out, recover=False)


SPLIT_FRAMES = range(12, 250, 25)  # the exposures whose messages the re-chunked stream splits across three chunks


@pytest.fixture(scope="module")
def rechunked(clean, tmp_path_factory) -> Clean:
    """The clean stream's records copied in order into chunks cut where a recording's timing may cut them, but
    fixed: for each of SPLIT_FRAMES, one chunk ends with camera 0's spots, the next holds cameras 1 and 2's alone
    (all at that exposure's time) and the one after starts with its truth, at the same time, and runs on over later
    exposures (besides, a chunk ends after every 25th exposure's truth). Its replay is the clean stream's."""
    out = tmp_path_factory.mktemp("rechunked") / "stream.mcap"
    with open(clean.path, "rb") as src, open(out, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst, chunk_size=1 << 26, compression=CompressionType.ZSTD)
        summary = reader.get_summary()
        w.start(profile=reader.get_header().profile, library="ocusim tests")
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schemas = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in summary.schemas.items()}
        channels = {cid: w.register_channel(ch.topic, ch.message_encoding, schemas[ch.schema_id], ch.metadata)
                    for cid, ch in summary.channels.items()}
        for _, ch, m in reader.iter_messages(log_time_order=False):
            w.add_message(channels[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
            frame = json.loads(m.data).get("frame")
            if frame in SPLIT_FRAMES and ch.topic in ("/cameras/0/spots", "/cameras/2/spots"):
                w.flush()
            elif ch.topic == "/truth/leds" and frame is not None and frame % 25 == 0:
                w.flush()
        w.finish()
    r = replay(out, out.with_suffix(".jsonl"))
    assert r.frames == 250 and r.intact
    records = _read_jsonl(out.with_suffix(".jsonl"))
    assert all(_same(records[f], clean.records[f]) for f in clean.records)
    chunks, spot_chunks, atts = _layout(out)
    return Clean(out, out.read_bytes(), records, chunks, spot_chunks, atts)


def test_copies_of_chunks_out_of_place_where_start_times_tie(rechunked, tmp_path):
    """Where an exposure's messages are split across chunks (as a recording's flush once a second may split them),
    two chunks start at the same time. A copy of the later one written before the earlier one is ahead of its place,
    which its start time cannot tell: read first, its sequence numbers refused the earlier one's spots of cameras 1
    and 2 (the exposure tracked from one camera). A copy of the first chunk written before the later one made the
    chunk before it look ahead of its own, deferred behind the later one and refused likewise. Both seen in CI on
    the recording's own (timing-dependent) layout: nothing lost now, every frame as the clean replay."""
    cases = []
    for f in SPLIT_FRAMES:
        (mid,) = [k for k, c in enumerate(rechunked.chunks) if c.topics == {"/cameras/1/spots", "/cameras/2/spots"}
                  and c.frames == {f}]
        cases += [("ahead", mid + 1, mid), ("behind", 0, mid + 1)]
    for what, k, j in cases:
        out = tmp_path / f"{what}_{k}_{j}"
        out.mkdir()
        _check_damaged(rechunked, _apply(rechunked, rechunked.data, ("repeat", k, j, 0)), out, recover=False)


@pytest.mark.parametrize("copied", [3, "middle"])
def test_a_damaged_summary_after_bytes_added_before_it_cuts_no_chunk_short(clean, tmp_path, copied):
    """A chunk copied to the start (bytes added before the summary) and a hole in the summary (its CRC fails, so it
    cannot be found where it moved): the summary's start named by the footer lies inside the last chunks, which
    were cut short there (the last exposure lost). The summary starts after the data-end record: found so, the
    last chunks are whole. Found by fuzzing with random examples."""
    k = len(clean.chunks) // 2 if copied == "middle" else copied
    data = _apply(clean, clean.data, ("repeat", k, 0, 0))
    summary = data.rfind(_DATA_END_HEAD) + 13
    assert summary > clean.chunks[-1].end + (len(data) - len(clean.data))
    data = data[:summary + 200] + data[summary + 1200:]
    _check_damaged(clean, data, tmp_path, recover=False)


def test_a_hole_across_the_stamp_cuts_a_record_short_without_a_traceback(clean, tmp_path):
    """1,000 bytes lost from inside the ``ocusim`` metadata record that follows the header: what is left there reads
    as a record whose body is cut short, and the official reader's record parser raised its own EndOfFile through
    the walk, a traceback. Now it is damage like any other: every frame replayed as the clean stream's. Found
    fuzzing with 1,500 random examples.

    The hole also takes the ``rig.toml`` attachment (it starts right after the metadata record): without a rig the
    replay refuses with the one error that asks for ``--rig``; with the default rig (the one the demo recorded with)
    every frame is replayed as the clean stream's."""
    import struct

    from mechanical.rig import default_rig

    (header,) = struct.unpack_from("<Q", clean.data, 9)
    meta = 8 + 9 + header
    op, length = struct.unpack_from("<BQ", clean.data, meta)
    assert op == 0x0C and length > 20  # the metadata record
    rig_start, _ = clean.attachments["rig.toml"]
    assert meta + 9 + 20 < rig_start and meta + 9 + 1000 > rig_start  # every hole below runs into the rig attachment
    rig_toml = default_rig().save(tmp_path / "rig")
    for a in range(meta + 9, meta + 9 + 20, 2):
        out = tmp_path / str(a)
        out.mkdir()
        data = _apply(clean, clean.data, ("hole", a, 1000, 0))
        bad = _write(out, "hole.mcap", data)
        with pytest.raises(StreamError) as e:
            replay(bad, out / "no_rig.jsonl")
        # and says that the file is damaged, which is why (before, as if the recording had been made without one)
        said = str(e.value)
        assert said.startswith(f"{bad}: the stream has no rig.toml or camera models attached (the file is damaged "
                               "or cut short: bytes ") and said.endswith("; pass --rig RIG.toml"), said
        if a == meta + 9:  # the command line says the same in one line, no traceback
            p = _run(["replay", str(bad), "--quiet"])
            assert p.returncode == 1 and "no rig.toml or camera models attached" in _one_error_line(p)
        _check_damaged(clean, data, out, recover=False, rig_path=rig_toml)
        got = _read_jsonl(out / "out.jsonl")
        assert got.keys() == clean.records.keys(), sorted(clean.records.keys() - got.keys())
        assert all(_same(got[f], clean.records[f]) for f in clean.records), a


def test_a_short_chunk_before_one_that_starts_earlier_is_read_in_its_place(tmp_path):
    """A session's chunks overlap in time: an event is stamped at the exposure it came from, some ticks back, so the
    chunk after a short one (flushed a second after the last) may start before it. The walk took that for a chunk
    written out of place and read the short one after the next, its spots' sequence going back ("1 malformed
    message ... sequence 1260 repeats or goes back (last 1294): a repeated chunk?", an ``ocusim run --emulate`` under
    load in CI). The writer's sequence numbers on the channels both chunks hold say it is in its place."""
    from tracking.stream import ScanResult, scan_stream

    path = tmp_path / "overlap.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ocusim", library="test")
        schema = w.register_schema("x", "jsonschema", b"{}")
        spots = w.register_channel("/cameras/1/spots", "json", schema)
        events = w.register_channel("/events", "json", schema)

        def spot(seq: int, frame: int) -> None:
            t = frame / 250.0
            w.add_message(spots, int(t * 1e9), json.dumps({"frame": frame, "t": t, "spots": []}).encode(),
                          int(t * 1e9), seq)

        for k in range(1260):
            spot(k, k)
        w.flush()
        spot(1260, 1261)  # the short chunk: one exposure, at 5.044 s
        w.flush()
        t_event = 1257 / 250.0  # an event of an exposure four ticks back, written after it
        w.add_message(events, int(t_event * 1e9), json.dumps({"t": t_event, "kind": "grasp", "data": {}}).encode(),
                      int(t_event * 1e9), 0)
        for k in range(1261, 1300):
            spot(k, k + 1)
        w.finish()
    result = ScanResult()
    seqs = [m["frame"] for topic, _, m in scan_stream(path, result) if topic == "/cameras/1/spots"]
    assert result.bad_messages == [] and result.damage == []
    assert seqs == sorted(seqs) and len(seqs) == 1300
