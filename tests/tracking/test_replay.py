"""Replay regression over the recorded streams in tests/data, occlusion switching frame by frame, and damaged input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tracking.replay import replay
from tracking.stream import StreamError

DATA = Path(__file__).parent.parent / "data"
OCUSIM = [sys.executable, "-m", "ocusim"]


def _read(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _truth(stream: Path) -> dict[int, dict]:
    from tracking.stream import scan_stream

    return {m["frame"]: m for topic, _, m in scan_stream(stream) if topic == "/truth/leds"}


def _assert_same(got: list[dict], expected: list[dict]) -> None:
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert g["frame"] == e["frame"] and g["views"] == e["views"] and g["method"] == e["method"]
        for name, p in e["leds"].items():
            if p is None:
                assert g["leds"][name] is None
            else:
                np.testing.assert_allclose(g["leds"][name], p, atol=1e-6)
        np.testing.assert_allclose(g["eye_rotation"], e["eye_rotation"], atol=1e-8)


@pytest.mark.parametrize("name", ["peel_short", "dropout"])
def test_replay_matches_expected_output_and_truth(tmp_path, name):
    out = tmp_path / "out.jsonl"
    result = replay(DATA / f"{name}.mcap", out)
    assert result.frames == 100 and result.broken_at_byte is None
    got = _read(out)
    _assert_same(got, _read(DATA / f"{name}.expected.jsonl"))
    truth = _truth(DATA / f"{name}.mcap")
    for rec in got:
        for led, p in truth[rec["frame"]]["leds"].items():
            assert np.linalg.norm(np.array(rec["leds"][led]) - p) < 0.01, (rec["frame"], led)
    assert result.truth["all_tracked_share"] == 1.0


def test_occlusion_switching_frame_by_frame(tmp_path):
    """dropout.mcap: camera 1 silent for frames 30-49, camera 2 loses tool_tip 60-79, camera 0 loses eye_a 70-89."""
    result = replay(DATA / "dropout.mcap", tmp_path / "o.jsonl")
    assert result.frames == 100
    for rec in _read(tmp_path / "o.jsonl"):
        k, views = rec["frame"], rec["views"]
        expect_tool = {0, 1, 2} - ({1} if 30 <= k < 50 else set()) - ({2} if 60 <= k < 80 else set())
        expect_eye_a = {0, 1, 2} - ({1} if 30 <= k < 50 else set()) - ({0} if 70 <= k < 90 else set())
        assert set(views["tool_tip"]) == expect_tool, k
        assert set(views["eye_a"]) == expect_eye_a, k
        assert rec["missing_cameras"] == ([1] if 30 <= k < 50 else [])
        assert rec["rejected_spots"] == (2 if k == 5 else 0)
        assert all(rec["leds"][n] is not None for n in rec["leds"])


def test_cli_replay_to_mcap_and_jsonl(tmp_path):
    p = subprocess.run([*OCUSIM, "replay", str(DATA / "peel_short.mcap"), "--out", str(tmp_path / "o.mcap"),
                        "--json", "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["frames"] == 100 and summary["truth"]["leds"]["tool_tip"]["rms_inplane_mm"] < 0.005
    from mcap.reader import make_reader

    with open(tmp_path / "o.mcap", "rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    assert topics.count("/tracking/leds") == 100 and topics.count("/tracking/tools") == 100
    p = subprocess.run([*OCUSIM, "replay", str(DATA / "peel_short.mcap"), "--out", str(tmp_path / "o.jsonl")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "RMS in-plane" in p.stderr
    _assert_same(_read(tmp_path / "o.jsonl"), _read(DATA / "peel_short.expected.jsonl"))
    p = subprocess.run([*OCUSIM, "replay", str(DATA / "peel_short.mcap"), "--out", str(tmp_path / "o.txt")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "must end in .jsonl or .mcap" in p.stderr


def test_truncated_stream_replays_every_good_frame(tmp_path):
    data = (DATA / "peel_short.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    p = subprocess.run([*OCUSIM, "replay", str(cut), "--out", str(tmp_path / "o.jsonl"), "--json", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 1
    summary = json.loads(p.stdout)
    assert 0 < summary["frames"] < 100 and summary["broken_at_byte"] > 0 and not summary["finished"]
    (d,) = summary["damage"]
    assert d["what"] == "truncated" and d["start_byte"] == summary["broken_at_byte"] and d["end_byte"] == len(data) // 2
    assert f"1 damaged byte range (the first at byte {d['start_byte']})" in p.stderr
    assert f"the {summary['frames']} intact frames were replayed" in p.stderr
    got = _read(tmp_path / "o.jsonl")
    assert len(got) == summary["frames"]
    expected = _read(DATA / "peel_short.expected.jsonl")
    # Every frame before the break is replayed exactly; the last may have lost a camera's message to the cut.
    _assert_same(got[:-1], expected[: len(got) - 1])


def test_stream_without_models_asks_for_rig(tmp_path, rig):
    bare = _rewrite(tmp_path / "bare.mcap", attachments=False)
    with pytest.raises(StreamError, match="no rig.toml or camera models attached; pass --rig"):
        replay(bare, None)
    rig.save(tmp_path / "rig")
    result = replay(bare, tmp_path / "o.jsonl", rig_path=tmp_path / "rig" / "rig.toml")
    assert result.frames == 100
    _assert_same(_read(tmp_path / "o.jsonl"), _read(DATA / "peel_short.expected.jsonl"))


def test_corrupt_bytes_in_the_middle(tmp_path):
    data = bytearray((DATA / "peel_short.mcap").read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = b"\xff" * 64
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    result = replay(bad, tmp_path / "o.jsonl")
    assert result.broken_at_byte is not None and result.error
    assert 0 < result.frames < 100


def _rewrite(dst: Path, attachments: bool = True, edit_attachment=None, edit_message=None, limit=None) -> Path:
    """Copy peel_short.mcap to ``dst`` message by message, optionally without attachments or with edits."""
    from mcap.writer import Writer

    from tracking.stream import ScanResult, scan_stream

    src = ScanResult()
    msgs = list(scan_stream(DATA / "peel_short.mcap", src))[:limit]
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="ocusim")
        if attachments:
            for name, data in src.attachments.items():
                w.add_attachment(0, 0, name, "text/plain", edit_attachment(name, data) if edit_attachment else data)
        chans = {}
        for topic, _, msg in msgs:
            if topic not in chans:
                chans[topic] = w.register_channel(topic, "json", w.register_schema(topic, "jsonschema", b"{}"))
            text = json.dumps(msg)
            if edit_message is not None:
                text = edit_message(topic, msg, text)
            w.add_message(chans[topic], int(msg["t"] * 1e9), text.encode(), int(msg["t"] * 1e9))
        w.finish()
    return dst


def test_nan_and_out_of_image_centroids_are_rejected_with_a_count(tmp_path):
    """JSON streams from other tools may carry NaN tokens; they are refused and counted, the frame still tracked."""

    def poison(topic, msg, text):
        if topic == "/cameras/1/spots" and msg["frame"] in (10, 11):
            return text.replace('"spots": [', '"spots": [[NaN, 3.0, 10.0, 4.0], [1e9, 3.0, 10.0, 4.0], ', 1)
        return text

    bad = _rewrite(tmp_path / "nan.mcap", edit_message=poison)
    p = subprocess.run([*OCUSIM, "replay", str(bad), "--json", "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["rejected_spots"] == 4 and summary["frames"] == 100
    assert summary["truth"]["all_tracked_share"] == 1.0


def test_corrupt_camera_model_attachment(tmp_path):
    bad = _rewrite(tmp_path / "badmodel.mcap", limit=20,
                   edit_attachment=lambda name, data: b"{ 'lensmodel': 'LENS" if name == "cameras/1.cameramodel"
                   else data)
    p = subprocess.run([*OCUSIM, "replay", str(bad)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1
    assert "cameras/1.cameramodel" in p.stderr and "not a valid mrcal camera model" in p.stderr
    assert "pass --rig" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize(("options", "message"), [
    (["--smooth", "--smooth-cutoff", "0"], "--smooth-cutoff 0: out of range: must be in (0, inf) Hz"),
    (["--smooth", "--smooth-cutoff", "-1"], "--smooth-cutoff -1: out of range: must be in (0, inf) Hz"),
    (["--smooth", "--smooth-cutoff", "inf"], "--smooth-cutoff inf: must be finite, in (0, inf) Hz"),
    (["--smooth", "--smooth-beta", "nan"], "--smooth-beta nan: must be finite, in [0, inf) Hz per mm/s"),
    (["--smooth", "--smooth-beta", "-0.5"], "--smooth-beta -0.5: out of range: must be in [0, inf) Hz per mm/s"),
    # without --smooth they would be ignored without a word
    (["--smooth-cutoff", "-1"], "--smooth-cutoff: only with --smooth"),
    (["--smooth-beta", "0.2"], "--smooth-beta: only with --smooth"),
])
def test_cli_replay_refuses_bad_smoothing_before_writing(options, message, tmp_path, capsys):
    """One line naming the option, exit 2 (a command-line value), and no --out file (it was left empty before, after
    a traceback from the filter or from numpy's SVD)."""
    from ocusim.cli import main

    out = tmp_path / "o.jsonl"
    code = main(["replay", str(DATA / "peel_short.mcap"), "--out", str(out), "--quiet", *options])
    err = capsys.readouterr().err
    assert code == 2 and err == f"ocusim: error: {message}\n", err
    assert not out.exists()


def test_cli_replay_smooth_uses_the_filters_defaults(tmp_path, capsys):
    """``--smooth`` alone is the One-Euro filter at 5 Hz, beta 0.5 (README); a cutoff given is the one used."""
    from ocusim.cli import main

    for options, smoothing in (([], {"min_cutoff_hz": 5.0, "beta": 0.5}),
                               (["--smooth-cutoff", "1", "--smooth-beta", "0"], {"min_cutoff_hz": 1.0, "beta": 0.0})):
        out = tmp_path / f"cli{len(options)}.jsonl"
        assert main(["replay", str(DATA / "peel_short.mcap"), "--out", str(out), "--quiet", "--smooth", *options]) == 0
        replay(DATA / "peel_short.mcap", tmp_path / "lib.jsonl", smoothing=smoothing)
        _assert_same(_read(out), _read(tmp_path / "lib.jsonl"))
    capsys.readouterr()


def test_a_stream_cut_at_a_chunks_end_replays_everything_and_says_it_was_cut_off(tmp_path, capsys):
    """A recording killed between two chunks: every record intact, no summary or footer. The replay replays all of
    it, and, as ``stream info`` does, says the file was not finished and exits 1 (a damaged stream's rule)."""
    import struct

    from ocusim.cli import main

    data = (DATA / "peel_short.mcap").read_bytes()
    # the MCAP footer (opcode 0x02, length 20, summary_start, summary_offset_start, crc) before the closing magic:
    # cut where the summary starts, so that the data section is whole
    opcode, length, summary_start, _, _ = struct.unpack("<BQQQI", data[-8 - 29:-8])
    assert (opcode, length) == (2, 20) and 0 < summary_start < len(data)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:summary_start])
    expected = _read(DATA / "peel_short.expected.jsonl")
    assert main(["stream", "info", str(cut)]) == 1
    assert "the file was not finished (no footer)" in capsys.readouterr().err
    assert main(["replay", str(cut), "--out", str(tmp_path / "o.jsonl"), "--quiet", "--json"]) == 1
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["frames"] == len(expected) and summary["damage"] == [] and not summary["finished"]
    assert err.strip().splitlines() == [
        f"ocusim: error: {cut}: cut off: the file was not finished (no footer), though every record in it is intact; "
        f"the {len(expected)} frames it holds (up to frame {expected[-1]['frame']}) were replayed"]
    _assert_same(_read(tmp_path / "o.jsonl"), expected)
    assert main(["replay", str(DATA / "peel_short.mcap"), "--quiet"]) == 0
    assert "cut off" not in capsys.readouterr().err


def test_a_finished_stream_without_exposures_is_an_error_that_says_so(tmp_path, capsys):
    """A stream whose cameras recorded nothing has nothing to track: the replay exits 1 and says so, not "replayed 0
    frames" with exit 0; stream info says the same beside its table (an LED stream of the vitrectomy mode here; the
    photocoagulation mode's recording is named as such: tests/ocusim/test_photocoagulation.py)."""
    from mechanical.rig import default_rig
    from ocusim.cli import main
    from tracking.stream import StreamWriter

    rig = default_rig()
    empty = tmp_path / "empty.mcap"
    StreamWriter(empty, rig.to_toml(), rig.camera_model_texts(), {"command": "test"}).close()
    assert main(["replay", str(empty), "--quiet"]) == 1
    _, err = capsys.readouterr()
    assert err.strip().splitlines()[-1] == (
        f"ocusim: error: {empty}: no camera exposure to track: its camera channels hold no message")
    assert err.count("ocusim: error:") == 1
    assert main(["stream", "info", str(empty)]) == 0
    assert "no camera exposure to track: its camera channels hold no message" in capsys.readouterr().out


def test_a_stream_cut_short_in_its_attachments_says_so_not_that_none_were_attached(tmp_path):
    # A recording killed while its rig and camera models were being written (or copied short) lost them with the
    # rest: the error says the file is cut short, where it used to say that no rig was attached, or that the rig's
    # camera model was not among the attached ones, as if the recording had been made without them.
    data = (DATA / "peel_short.mcap").read_bytes()
    said = []
    for n in range(100, 8000, 150):
        cut = tmp_path / f"cut{n}.mcap"
        cut.write_bytes(data[:n])
        try:
            replay(cut, None)
        except StreamError as e:
            if "camera model" in str(e) or "rig.toml" in str(e):
                said.append(str(e))
                assert "cut short" in str(e) and "truncated" in str(e), str(e)
                assert "inside a attachment" not in str(e)
    assert len(said) >= 5 and any("not among the attached" in s for s in said)
