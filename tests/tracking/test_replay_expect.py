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
                                                   f"{tmp_path / 'e.jsonl'} from frame 12 on")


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


@pytest.mark.parametrize(("text", "match"), [
    ('{"frame": 0, "t": 0.0, "leds": {}}\nnot json\n', r"e\.jsonl, line 2: not JSON"),
    ('{"frame": 0, "t": 0.0, "leds": {}}\n{"frame": 0, "t": 0.0, "leds": {}}\n',
     r"line 2: frame 0 again \(first on line 1\)"),
    ('{"frame": 0, "t": 0.0}\n', r"line 1: frame 0: no leds object"),
    ('{"frame": -1, "t": 0.0, "leds": {}}\n', r"line 1: frame -1: must be a whole number"),
    ('{"frame": 3, "t": NaN, "leds": {}}\n', r"line 1: frame 3: t nan: must be a finite number"),
    ('{"frame": 3, "t": 0.1, "leds": {"tool_tip": [1, 2]}}\n', r"leds\.tool_tip \[1, 2\]: must be null or"),
    ('{"frame": 3, "t": 0.1, "leds": {}, "tools": {"tool": {"tip": [0, 0, 0]}}}\n', r"tools\.tool: must be null"),
    ("\n\n", r"holds no replay record"),
    (b"\xff\xfe{}\n", r"line 1: not UTF-8 text"),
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
