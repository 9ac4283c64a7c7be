"""The link as the run's source when the loop is behind the device: over a real pseudo-terminal pair, the camera
stage takes the newest exposure and drops the stale ones (counted, one note an episode), so that an input waits at
most one of the loop's camera ticks; a run whose loop is artificially slow replays equal from its session file."""

from __future__ import annotations

import re
import time
from types import SimpleNamespace

import numpy as np

from mechanical.link import frames_source, start_emulator
from mechanical.rig import default_rig
from ocusim.config import apply, load_config
from ocusim.live import LiveOptions, run_live
from ocusim.loop import Tick
from ocusim.session_replay import check_session
from ocusim.stages.link import MAX_EPISODE_NOTES, LinkSource
from ocusim.state import SimState

CAMERA_HZ = 250.0


def _frames(n: int, seed: int = 3) -> list:
    """``n`` exposures of three cameras, each spot's u the exposure number (so a delivered one names itself)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        spots = []
        for _ in range(3):
            m = int(rng.integers(1, 5))
            spots.append(np.column_stack([np.full(m, float(k)), rng.uniform(0, 1023, m),
                                          rng.uniform(100, 60000, m), rng.integers(1, 40, m)]))
        out.append(SimpleNamespace(frame=k, t=k / CAMERA_HZ, spots=spots))
    return out


def _config():
    return apply(load_config(None), {"demo": {"images_every_s": 0.0}, "render": {"enabled": False}}, "test")


def test_a_loop_behind_the_device_takes_the_newest_exposure_and_drops_the_stale_ones():
    frames = _frames(500)  # 2 s of device time
    rig = default_rig()
    handle = start_emulator(frames_source(frames, 3, CAMERA_HZ), seed=1)
    src = LinkSource(rig, _config(), url=handle.url)
    controls, cameras = src.stages()
    sim = SimState()
    loop_period_s = 3.0 / CAMERA_HZ  # the loop's camera tick takes three of the device's exposures
    delivered, ages, dropped_by_hand, first_seen = [], [], 0, None
    try:
        controls.open(sim)
        cameras.open(sim)
        last_poll = time.perf_counter()
        k = 0
        quiet = 0  # ticks with nothing new since the emulator ended: its last bytes may still be on their way
        while handle.running or src.queue or k == 0 or quiet < 20:
            if not handle.running and not src.queue:
                quiet += 1
            time.sleep(loop_period_s)
            tick = Tick(index=k * 4, t=k * 4e-3, call=k, dt=4e-3)
            controls.run(tick, sim)
            poll = time.perf_counter()
            queued = [e.frame for e in src.queue]
            cameras.run(tick, sim)
            now = time.perf_counter()
            assert not src.queue  # nothing left queued for a later tick to work through
            if queued:
                quiet = 0
                first_seen = queued[0] if first_seen is None else first_seen
                dropped_by_hand += len(queued) - 1
                assert cameras.fresh
                # the exposure the tick applies is the newest that came, whole: its spots are the ones sent
                got = int(sim.exposure.spots[0][0, 0])
                assert got == max(queued)
                want = frames[got].spots
                for s, w in zip(sim.exposure.spots, want, strict=True):
                    np.testing.assert_allclose(s, w, rtol=1e-6, atol=1e-3)
                # every exposure queued at this tick came after the last poll: it waited at most one tick (its
                # arrival is stamped as its bytes are read, and the reader may lose the GIL or the CPU before it
                # queues them: up to a tick more)
                assert last_poll - loop_period_s <= cameras.arrival_s <= poll
                delivered.append(got)
                ages.append(now - cameras.arrival_s)
            else:
                assert not cameras.fresh
            last_poll = poll
            k += 1
            if k > 5000:
                raise AssertionError("the emulator did not end")
    finally:
        cameras.close()
        controls.close()
        handle.stop()
    assert delivered == sorted(set(delivered)) and delivered[-1] == len(frames) - 1
    assert src.dropped == dropped_by_hand >= len(frames) // 3  # at a third of the device's rate, most dropped
    # every exposure the device sent from the first the reader saw (those before it opened were not read) was
    # either applied or counted as dropped
    assert handle.emulator.report.not_sent == {}
    assert len(delivered) + src.dropped == len(frames) - first_seen
    assert max(ages) < 4 * loop_period_s  # bounded: one tick, with room for a loaded machine's sleeps
    episodes = [n for n in src.notes if re.search(r"stale exposures? dropped, the newest taken", n)]
    assert 1 <= len(episodes) == min(src.episodes, MAX_EPISODE_NOTES)
    total = sum(int(re.search(r" s: (\d+) stale", n).group(1)) for n in episodes)
    assert total == src.dropped or src.episodes > MAX_EPISODE_NOTES
    assert f"{src.dropped} exposures dropped behind in {src.episodes} episodes" in src.notes[-1]


def test_a_run_with_a_slow_loop_drops_stale_exposures_and_replays_equal(tmp_path):
    class Slow:
        """A stage that takes two of the device's exposure periods a camera tick: the loop falls behind."""

        name = "slow"

        def open(self, sim):
            pass

        def run(self, tick, sim):
            time.sleep(2.0 / CAMERA_HZ)

        def close(self):
            pass

    path = tmp_path / "slow.mcap"
    result = run_live(_config(), LiveOptions(session=path, duration_s=1.5, source="emulate", maneuver="peel"),
                      {"command": "test"}, extra_stages=lambda rig, writer, hz: [(Slow(), hz)])
    assert result.stopped_by is None
    summary = [n for n in result.notes if "exposures dropped behind in" in n]
    assert len(summary) == 1
    dropped = int(summary[0].split("; ")[1].split()[0])
    assert dropped > 0, result.notes
    assert any(re.search(r"stale exposures? dropped, the newest taken", n) for n in result.notes)
    res = check_session(path)
    assert res.equal, res.difference
