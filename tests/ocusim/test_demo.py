"""The demo end to end in-process: tracked instruments drive the membrane, and the forceps peel it; a live session
as its source."""

from __future__ import annotations

import json

import pytest

from ocusim.cli import main
from ocusim.config import apply, load_config
from ocusim.demo import run_demo


def test_demo_peels_the_membrane(tmp_path):
    config = apply(load_config(None), {"demo": {"duration_s": 3.4, "images_every_s": 0.0},
                                       "render": {"enabled": False}})
    result = run_demo(config, tmp_path, {"command": "test"})
    assert [t.name for t in result.timings] == ["rig", "cameras", "tracking", "truth", "instruments", "poses",
                                                "membrane", "recorder"]
    assert result.tracking["all_tracked_share"] == 1.0
    tissue = result.tissue
    assert tissue is not None and tissue["nodes"] > 1000
    # The forceps closed on the membrane at 2.2-2.6 s and have pulled since: nodes held, some of it off the retina.
    assert tissue["grasped_nodes"] > 0
    assert tissue["detached_share"] > 0.0


@pytest.fixture(scope="module")
def emulated_session(tmp_path_factory):
    """``ocusim run --emulate --duration 0.4 --no-window --no-render``: a live session over the link's emulator, whose
    cameras send their first exposure a tick after the run starts (no exposure at frame 0)."""
    path = tmp_path_factory.mktemp("emulate") / "s.mcap"
    assert main(["run", "--emulate", "--duration", "0.4", "--no-window", "--no-render", "--quiet", "--session",
                 str(path)]) == 0
    return path


def _spot_frames(path) -> list[int]:
    """The frame numbers of camera 0's exposures, read with the mcap library itself."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [json.loads(m.data)["frame"] for _, _, m in make_reader(f).iter_messages(topics=["/cameras/0/spots"])]


def test_a_live_session_is_a_source(emulated_session, tmp_path, capsys):
    """A frame of the session with no exposure (its first) tracks nothing; every exposure it holds is tracked, once,
    in its order (it crashed on the first: ``'NoneType' object has no attribute 'frame'``)."""
    frames = _spot_frames(emulated_session)
    assert frames[0] > 0  # what the case is about: the session's first frame holds no exposure
    out = tmp_path / "d"
    code = main(["demo", "--source", str(emulated_session), "--duration", "0.2", "--no-render", "--quiet", "--json",
                 "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["stopped_by"] is None and summary["simulated_s"] == pytest.approx(0.2)
    poses = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert [p["frame"] for p in poses] == [f for f in frames if f < 50]  # 0.2 s at 250 Hz
    assert all(p["leds"]["eye_a"] is not None for p in poses)
    # the session records no truth (the host of a live rig has none): no error against it is claimed
    assert summary["tracking"] is None
