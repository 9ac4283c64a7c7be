"""The demo end to end in-process: tracked instruments drive the membrane, and the forceps peel it."""

from __future__ import annotations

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
