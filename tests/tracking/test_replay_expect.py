"""``ocusim replay --expect``: a recorded stream's replay compared with an expected replay output.

Each case perturbs a real expected output (tests/data's recorded streams and their expected replays, or a demo's
own poses) by a known amount and asserts that the comparison finds exactly that: the frame, the field and the size.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tracking.expect import Comparison, ExpectError, read_expected
from tracking.replay import replay

DATA = Path(__file__).parent.parent / "data"
ROOT = Path(__file__).parent.parent.parent
PEEL = DATA / "peel_short.mcap"
PEEL_EXPECTED = DATA / "peel_short.expected.jsonl"


def _ocusim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ocusim", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _write(path: Path, records: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def _compare(stream: Path, expected: Path, **tolerances) -> dict:
    cmp = Comparison(*read_expected(expected), str(expected), **tolerances)
    replay(stream, None, each=cmp.add)
    return cmp.finish().to_json()


def _rotate_z(q: list[float], deg: float) -> list[float]:
    """``q`` (w, x, y, z) followed by a rotation of ``deg`` about z."""
    h = math.radians(deg) / 2
    w1, x1, y1, z1 = math.cos(h), 0.0, 0.0, math.sin(h)
    w2, x2, y2, z2 = q
    return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


@pytest.mark.parametrize("name", ["peel_short", "dropout"])
def test_a_recorded_stream_replays_equal_to_its_expected_output(name):
    """dropout.mcap's occlusions (a camera silent, LEDs lost) included: views, methods and missing cameras agree."""
    got = _compare(DATA / f"{name}.mcap", DATA / f"{name}.expected.jsonl")
    assert got["equal"] and got["compared"] == 100 and got["by_field"] == {}, got
    assert got["worst_mm"] < 1e-6


def test_one_led_moved_by_a_known_distance_is_found_there_and_only_there(tmp_path):
    records = _records(PEEL_EXPECTED)
    records[37]["leds"]["tool_tip"][0] += 0.01
    expected = _write(tmp_path / "e.jsonl", records)
    got = _compare(PEEL, expected)
    assert not got["equal"] and got["differing_frames"] == 1 and got["first_differing_frame"] == 37
    assert got["by_field"] == {"leds": 1}
    (d,) = got["first"]
    assert d["what"] == "leds.tool_tip" and d["frame"] == 37
    assert got["worst_mm"] == pytest.approx(0.01, abs=1e-6)
    assert _compare(PEEL, expected, tolerance_mm=0.011)["equal"]  # within a looser tolerance it is equal


def test_a_rotation_and_an_axis_off_by_known_angles(tmp_path):
    records = _records(PEEL_EXPECTED)
    records[5]["eye_rotation"] = _rotate_z(records[5]["eye_rotation"], 0.01)
    records[5]["eye_rotation"] = [-v for v in records[5]["eye_rotation"]]  # -q is the same rotation
    records[80]["eye_rotation"] = [-v for v in records[80]["eye_rotation"]]
    axis = np.array(records[60]["tools"]["light"]["axis"])
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    turn = math.radians(0.05)
    records[60]["tools"]["light"]["axis"] = list(axis * math.cos(turn) + side * math.sin(turn))
    got = _compare(PEEL, _write(tmp_path / "e.jsonl", records))
    assert got["by_field"] == {"eye_rotation": 1, "tools.light.axis": 1}, got
    assert [(d["frame"], d["what"]) for d in got["first"]] == [(5, "eye_rotation"), (60, "tools.light.axis")]
    assert got["worst_deg"] == pytest.approx(0.05, abs=1e-6)
    assert float(got["first"][0]["detail"].split("°")[0]) == pytest.approx(0.01, abs=1e-6)


def test_methods_views_counts_and_placed_or_not_are_compared(tmp_path):
    records = _records(DATA / "dropout.expected.jsonl")
    records[10]["method"]["eye_a"] = "sphere" if records[10]["method"]["eye_a"] != "sphere" else "refined"
    records[40]["views"]["eye_b"] = records[40]["views"]["eye_b"][:1]
    records[50]["unmatched_spots"] += 1
    records[55]["missing_cameras"] = [2]
    placed = next(n for n, p in records[70]["leds"].items() if p is not None)
    records[70]["leds"][placed] = None
    got = _compare(DATA / "dropout.mcap", _write(tmp_path / "e.jsonl", records))
    assert sorted((d["frame"], d["what"]) for d in got["first"]) == [
        (10, "method.eye_a"), (40, "views.eye_b"), (50, "unmatched_spots"), (55, "missing_cameras"),
        (70, f"leds.{placed}")]
    assert "expected not placed" in got["first"][-1]["detail"]


def test_exposures_expected_and_not_replayed_or_replayed_and_not_expected(tmp_path):
    records = _records(PEEL_EXPECTED)
    kept = records[:90] + [dict(records[-1], frame=100 + k, t=records[-1]["t"] + 0.004 * (k + 1)) for k in range(3)]
    got = _compare(PEEL, _write(tmp_path / "e.jsonl", kept))
    assert got["not_expected"] == "90-99" and got["not_replayed"] == "100-102"
    assert got["compared"] == 90 and got["differing_frames"] == 0 and not got["equal"]


def test_the_cli_exits_0_when_equal_and_1_naming_the_first_difference(tmp_path):
    ok = _ocusim("replay", str(PEEL), "--expect", str(PEEL_EXPECTED), "--quiet")
    assert ok.returncode == 0, ok.stderr
    assert "equal to" in ok.stderr and "100 exposures" in ok.stderr
    records = _records(PEEL_EXPECTED)
    records[12]["tools"]["tool"]["tip"][2] -= 0.5
    bad = _ocusim("replay", str(PEEL), "--expect", str(_write(tmp_path / "e.jsonl", records)), "--json", "--quiet")
    assert bad.returncode == 1
    summary = json.loads(bad.stdout.strip().splitlines()[-1])
    assert summary["expect"]["first_differing_frame"] == 12
    assert summary["expect"]["by_field"] == {"tools.tool.tip": 1}
    assert bad.stderr.strip().splitlines()[-1] == (f"ocusim: error: {PEEL}: the replay differs from "
                                                   f"{tmp_path / 'e.jsonl'}: 1 of 100 exposures differ, the first "
                                                   "at frame 12")


def test_the_mcap_form_of_the_output_is_an_expected_output_too(tmp_path):
    out = tmp_path / "o.mcap"
    assert replay(PEEL, out).frames == 100
    got = _compare(PEEL, out, tolerance_mm=0.0, tolerance_deg=0.0)  # the same code: to the bit
    assert got["equal"] and got["compared"] == 100, got
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size // 2])
    with pytest.raises(ExpectError, match=r"cut\.mcap: .*a comparison needs the whole expected output"):
        read_expected(cut)


def test_a_demo_tracked_live_replays_equal_to_its_poses_on_fast_moves(tmp_path):
    """The demo's loop tracks its exposures as they come; the replay tracks the stream in blocks: the brisk
    maneuver's fast, jerky moves give the same poses either way."""
    run = _ocusim("demo", "--maneuver", "brisk", "--duration", "1.5", "--no-render", "--out", str(tmp_path / "d"),
                  "--quiet")
    assert run.returncode == 0, run.stderr
    got = _compare(tmp_path / "d" / "stream.mcap", tmp_path / "d" / "poses.jsonl")
    assert got["equal"] and got["compared"] == 375, got


def _rec(frame: int = 3, **fields) -> str:
    """A replay record's line: every field a replay writes (no LED, no instrument), some replaced by ``fields``."""
    rec = {"frame": frame, "t": 0.1, "leds": {}, "views": {}, "method": {}, "eye_rotation": None, "tools": {}}
    return json.dumps(rec | fields) + "\n"


def _without(key: str) -> str:
    rec = json.loads(_rec())
    del rec[key]
    return json.dumps(rec) + "\n"


@pytest.mark.parametrize(("text", "match"), [
    (_rec(0) + "not json\n", r"e\.jsonl, line 2: not JSON"),
    (_rec(0) + _rec(0), r"line 2: frame 0 again \(first on line 1\)"),
    ('{"frame": 0, "t": 0.0}\n', r"line 1: frame 0: no leds \(not a replay record\?\)"),
    (_rec(-1), r"line 1: frame -1: must be a whole number"),
    (_rec(t=math.nan), r"line 1: frame 3: t nan: must be a finite number"),
    (_rec(leds={"tool_tip": [1, 2]}), r"leds\.tool_tip \[1, 2\]: must be null or"),
    (_rec(tools={"tool": {"tip": [0, 0, 0]}}), r"tools\.tool: must be null"),
    ("\n\n", r"holds no replay record"),
    (b"\xff\xfe{}\n", r"line 1: not UTF-8 text"),
    # a rotation or an axis of no length would be equal to any (atan2(0, 0) = 0): refused, as one not of length 1
    (_rec(eye_rotation=[0, 0, 0, 0]), r"frame 3: eye_rotation \[0, 0, 0, 0\]: must be null or a unit quaternion"),
    (_rec(eye_rotation=[2, 0, 0, 0]), r"eye_rotation \[2, 0, 0, 0\]: must be null or a unit quaternion"),
    (_rec(tools={"light": {"tip": [0, 0, 0], "axis": [0, 0, 0], "depth_mm": 1.0}}),
     r"frame 3: tools\.light\.axis \[0, 0, 0\]: must be a unit vector"),
    (_rec(tools={"light": {"tip": [0, 0, 0], "axis": [1e-320, 0, 0], "depth_mm": None}}),
     r"tools\.light\.axis \[1e-320, 0, 0\]: must be a unit vector"),
    # booleans are numbers to Python (True == 1): refused where a count or a camera goes, as other non-counts
    (_rec(rejected_spots=True), r"frame 3: rejected_spots True: must be a whole number >= 0"),
    (_rec(views={"eye_a": [0, True]}), r"frame 3: views\.eye_a \[0, True\]: must be a list of camera numbers"),
    (_rec(missing_cameras=[1.5]), r"missing_cameras \[1\.5\]: must be a list of camera numbers"),
    (_rec(doubtful=["tool_tip", None]), r"doubtful \['tool_tip', None\]: must be a list of LED names"),
    (_rec(method={"eye_a": 3}), r"method\.eye_a 3: must be a string or null"),
    # a record without a field every replay record holds would leave that field uncompared without a word
    (_without("tools"), r"line 1: frame 3: no tools \(not a replay record\?\)"),
    (_without("eye_rotation"), r"frame 3: no eye_rotation"),
    (_without("views"), r"frame 3: no views"),
    (_without("method"), r"frame 3: no method"),
    # a demo or a replay interrupted mid-line: the last line says so
    (_rec(3) + '{"frame": 4, "t": 0.2, "le',
     r"line 2: not JSON \(.*\); the file ends in the middle of this line, without its newline: cut off"),
])


def test_an_expected_output_that_is_not_one_is_named_with_its_line(tmp_path, text, match):
    path = tmp_path / "e.jsonl"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ExpectError, match=match):
        read_expected(path)


def test_bad_options_and_files_are_refused_before_the_replay(tmp_path):
    only = _ocusim("replay", str(PEEL), "--tolerance-mm", "0.1")
    assert only.returncode == 2 and "--tolerance-mm: only with --expect" in only.stderr
    neg = _ocusim("replay", str(PEEL), "--expect", str(PEEL_EXPECTED), "--tolerance-deg", "-1")
    assert neg.returncode == 2 and "--tolerance-deg -1" in neg.stderr
    missing = _ocusim("replay", str(PEEL), "--expect", str(tmp_path / "none.jsonl"))
    assert missing.returncode == 1 and "none.jsonl: cannot be read" in missing.stderr
    assert "Traceback" not in missing.stderr
    suffix = _ocusim("replay", str(PEEL), "--expect", str(PEEL))
    assert suffix.returncode == 1 and "must be replay output, .jsonl or .mcap" not in suffix.stderr  # .mcap: read
    assert "no replay record" in suffix.stderr
    copy = _write(tmp_path / "e.jsonl", _records(PEEL_EXPECTED))
    before = copy.read_bytes()
    onto = _ocusim("replay", str(PEEL), "--expect", str(copy), "--out", str(copy), "--force")
    assert onto.returncode != 0 and "--expect" in onto.stderr
    assert copy.read_bytes() == before, "the expected output was kept"


def test_leds_and_instruments_named_in_one_output_only_differ_saying_so(tmp_path):
    """An LED the expected output names and the replay does not (another rig), even an unplaced one, differs; one
    the expected output lacks is not reported as 'expected not placed'."""
    records = _records(PEEL_EXPECTED)
    records[3]["leds"]["extra"] = None
    del records[4]["leds"]["eye_a"]
    del records[5]["tools"]["light"]
    got = _compare(PEEL, _write(tmp_path / "e.jsonl", records))
    assert got["by_field"] == {"leds": 2, "tools.light": 1}, got
    assert [(d["frame"], d["what"], d["detail"]) for d in got["first"]] == [
        (3, "leds.extra", "in the expected output, not in the replay's (another rig?)"),
        (4, "leds.eye_a", "in the replay's output, not in the expected (another rig?)"),
        (5, "tools.light", "in the replay's output, not in the expected (another rig?)")]


def test_exposures_only_one_side_holds_are_ranges_and_crowd_out_no_difference(tmp_path):
    """60 exposures not expected come before the one that differs: that one is still among the first kept, and the
    ranges are not counted as differences by field."""
    records = _records(PEEL_EXPECTED)[60:]
    records[10]["leds"]["tool_tip"][1] += 0.5  # frame 70
    got = _compare(PEEL, _write(tmp_path / "e.jsonl", records))
    assert got["not_expected"] == "0-59" and got["compared"] == 40 and got["differing_frames"] == 1
    assert got["by_field"] == {"leds": 1}, got
    assert [(d["frame"], d["what"]) for d in got["first"]] == [(70, "leds.tool_tip")]


def test_a_replayed_figure_that_is_not_a_number_differs_and_the_result_is_strict_json():
    rec = json.loads(_rec(0, leds={"tool_tip": [1.0, 2.0, 3.0]}, eye_rotation=[1.0, 0.0, 0.0, 0.0],
                          tools={"tool": {"tip": [1.0, 2.0, 3.0], "axis": [0.0, 0.0, 1.0], "depth_mm": 4.0}}))
    for change in ({"leds": {"tool_tip": [math.nan, 2.0, 3.0]}}, {"eye_rotation": [math.nan, 0.0, 0.0, 0.0]},
                   {"tools": {"tool": {"tip": [1.0, 2.0, 3.0], "axis": [0.0, math.nan, 1.0], "depth_mm": 4.0}}},
                   {"tools": {"tool": {"tip": [1.0, 2.0, 3.0], "axis": [0.0, 0.0, 1.0], "depth_mm": math.nan}}}):
        cmp = Comparison({0: rec}, None, "e.jsonl")
        cmp.add(rec | change)
        got = cmp.finish()
        assert not got.equal and got.differing_frames == [0], change
        json.dumps(got.to_json(), allow_nan=False)  # no NaN in the worst figures


def test_an_expected_output_is_kept_compactly(tmp_path):
    """A 10-minute stream at 250 Hz has 150,000 exposures: the expected output is kept as its records' text, not as
    parsed records (about 5 kB each: 800 MB for those)."""
    import tracemalloc

    lines = PEEL_EXPECTED.read_text().splitlines()
    n = 5000
    path = tmp_path / "big.jsonl"
    path.write_text("".join(json.dumps(json.loads(lines[i % 100]) | {"frame": i, "t": i * 0.004},
                                       separators=(",", ":")) + "\n" for i in range(n)))
    tracemalloc.start()
    try:
        expected, _ = read_expected(path)
        held, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(expected) == n
    assert held / n < 1.5 * path.stat().st_size / n, f"{held / n:.0f} bytes a record"
    cmp = Comparison(expected, None, str(path))
    cmp.add(json.loads(lines[0]))
    assert cmp.result.compared == 1 and not cmp.result.differing_frames


def test_an_expected_mcap_that_is_no_replay_output_is_named_in_a_line(tmp_path):
    from mcap.writer import Writer

    stream = _ocusim("replay", str(PEEL), "--expect", str(PEEL), "--quiet")
    assert stream.returncode == 1 and "Traceback" not in stream.stderr
    assert (f"--expect {PEEL}: holds no replay record (no message on /tracking/leds, /tracking/eye, "
            "/tracking/tools: a recorded stream, not a replay's --out?)") in stream.stderr
    path = tmp_path / "e.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ocusim", library="test")
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/tracking/leds", "json", sid)
        w.add_message(ch, 0, json.dumps({"t": 0.0, "leds": {}}).encode(), 0, 0)
        w.finish()
    with pytest.raises(ExpectError, match=r"e\.mcap: /tracking/leds: a message with frame None: must be a whole"):
        read_expected(path)


def test_frame_ranges_lists_a_frame_once():
    from tracking.expect import frame_ranges

    assert frame_ranges([3, 1, 1, 2, 7, 7]) == "1-3, 7"


def test_rotations_of_known_angles_the_shorter_way():
    from tracking.expect import _rotation_deg

    q = [1.0, 0.0, 0.0, 0.0]
    for deg, want in ((0.0, 0.0), (1e-6, 1e-6), (120.0, 120.0), (180.0, 180.0), (200.0, 160.0), (360.0, 0.0)):
        assert _rotation_deg(_rotate_z(q, deg), q) == pytest.approx(want, abs=1e-9), deg
        assert _rotation_deg([-v for v in _rotate_z(q, deg)], q) == pytest.approx(want, abs=1e-9), deg


def test_the_cli_prints_each_difference_on_one_line_and_names_another_stream(tmp_path):
    """Another stream's output (its times 1 s later): one verdict line that says so, each difference a line however
    narrow the console, and the last line with the counts; an --expect that is no replay output by its name is a
    usage error (2), as --out's."""
    records = [r | {"t": r["t"] + 1.0} for r in _records(PEEL_EXPECTED)]
    records[7]["leds"]["eye_a"][0] += 0.25
    expected = _write(tmp_path / "expected-output-of-another-recording.jsonl", records)
    run = subprocess.run([sys.executable, "-m", "ocusim", "replay", str(PEEL), "--expect", str(expected), "--quiet"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env={**__import__("os").environ,
                                                                                      "COLUMNS": "40"})
    assert run.returncode == 1, run.stderr
    lines = run.stderr.splitlines()
    (i,) = [k for k, line in enumerate(lines) if line.startswith("differs from ")]
    assert "the time differs at every exposure compared: the expected output of another stream?" in lines[i]
    shown = lines[i + 1: i + 11]
    assert all(line.startswith("  frame ") for line in shown), shown
    assert shown[0].startswith("  frame 0: t: 0.0 s, expected 1.0 s (another stream?)")
    assert lines[i + 11] == "  ... 91 more (--json lists the first 50)"
    assert lines[-1] == (f"ocusim: error: {PEEL}: the replay differs from {expected}: 100 of 100 exposures differ, "
                         "the first at frame 0")
    null = _ocusim("replay", str(PEEL), "--expect", "/dev/null")
    assert null.returncode == 2 and null.stderr.strip() == ("ocusim: error: --expect /dev/null: must be replay "
                                                            "output, .jsonl or .mcap")


def test_an_expected_output_with_no_exposure_in_common_says_so(tmp_path):
    records = [r | {"frame": r["frame"] + 1000} for r in _records(PEEL_EXPECTED)]
    cmp = Comparison(*read_expected(_write(tmp_path / "e.jsonl", records)), "e.jsonl")
    replay(PEEL, None, each=cmp.add)
    (line,) = cmp.finish().lines()
    assert line.endswith("100 expected exposures not replayed (frames 1000-1099); 100 replayed exposures not "
                         "expected (frames 0-99); no exposure in common: the expected output of another stream?")


def test_the_command_s_defaults_are_the_library_s_and_its_parser_imports_no_numpy():
    """ocusim/commands/replay.py keeps its own copy of the defaults so that building the parser imports no numpy (its
    threads, started before the signal relay blocks signals, took a Ctrl-C without its sender: CI's
    test_session_check_interrupted): the copy must be the library's, and the parser must stay light."""
    import tracking.expect as lib
    from ocusim.commands import replay as cmd

    assert (cmd.DEFAULT_TOLERANCE_MM, cmd.DEFAULT_TOLERANCE_DEG) == (lib.DEFAULT_TOLERANCE_MM,
                                                                    lib.DEFAULT_TOLERANCE_DEG)
    code = ("import sys, argparse; from ocusim.commands import replay; "
            "replay.add_parser(argparse.ArgumentParser().add_subparsers()); print('numpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_an_expected_mcap_whose_channels_disagree_on_an_exposure_s_time_is_refused(tmp_path):
    """The review's case: the MCAP form's three messages of a frame at different times were merged, the last one's
    time kept. Made from a real replay's --out with one /tracking/eye message's time moved."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    out = tmp_path / "o.mcap"
    assert replay(PEEL, out).frames == 100
    moved = tmp_path / "moved.mcap"
    with out.open("rb") as f, moved.open("wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="ocusim", library="test")
        ids: dict[int, int] = {}
        for schema, channel, message in r.iter_messages():
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            body = json.loads(message.data)
            if channel.topic == "/tracking/eye" and body["frame"] == 42:
                body["t"] += 0.5
            w.add_message(ids[channel.id], message.log_time, json.dumps(body).encode(), message.publish_time,
                          message.sequence)
        w.finish()
    with pytest.raises(ExpectError, match=r"moved\.mcap: /tracking/(eye|tools): frame 42 at t = .* its other "
                                          r"channels' at"):
        read_expected(moved)
