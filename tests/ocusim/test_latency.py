"""Input to frame split into its parts (``ocusim.latency.PARTS``): the link and the loop's lag, the tracking's delay,
the wait for the view, the draw. Checked against hand-worked clocks, and, over random runs of exposures and frames,
against the total each input is counted with (the parts add up to it) and against what the clocks allow (none
negative; the tracking part at most the loop's time between the two ticks)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocusim.latency import PARTS, LatencyTracker


def test_each_part_is_its_span_of_wall_time():
    lt = LatencyTracker()
    # tracking 4 base ticks behind: the exposure of tick 4 is applied at tick 8
    lt.exposure(8, 10.000, at_tick=4, now_s=10.003)
    lt.exposure(12, 10.004, at_tick=8, now_s=10.0075)  # the loop reached tick 8 at 10.0075
    lt.exposure(16, 10.008, at_tick=12, now_s=10.012)
    taken = lt.take(13, now_s=10.020)  # a frame at tick 13 shows what ticks 8 and 12 applied
    assert taken == [10.000, 10.004]
    lt.shown(0, 0.013, taken, at_s=10.050)
    s = lt.summary()
    assert s["inputs"] == 2 and s["max_ms"] == pytest.approx(50.0)
    parts = {name: np.asarray(v) for name, v in lt.parts_ms.items()}
    np.testing.assert_allclose(parts["link"], [3.0, 3.5])
    np.testing.assert_allclose(parts["tracking"], [4.5, 4.5])
    np.testing.assert_allclose(parts["view_wait"], [12.5, 8.0])
    np.testing.assert_allclose(parts["draw"], [30.0, 30.0])
    assert s["parts"]["draw"]["median_ms"] == pytest.approx(30.0)
    # the slowest hundredth (here the one slowest input, 50 ms) and what it was made of
    assert s["parts"]["view_wait"]["slowest_ms"] == pytest.approx(12.5)
    assert s["parts"]["link"]["slowest_ms"] == pytest.approx(3.0)


def test_a_device_move_counts_from_the_key_and_a_dropped_frame_s_inputs_wait_in_view_wait():
    lt = LatencyTracker()
    lt.device_input(20.000)  # a key, carried by the next exposure
    lt.exposure(4, 20.006, at_tick=4, now_s=20.007)  # tracking in the loop: applied at its own tick
    assert lt.take(3, now_s=20.008) == []  # a frame before it was applied shows nothing of it
    taken = lt.take(4, now_s=20.030)
    lt.shown(0, 0.004, taken, at_s=20.070)
    parts = {name: v[0] for name, v in lt.parts_ms.items()}
    assert parts == pytest.approx({"link": 7.0, "tracking": 0.0, "view_wait": 23.0, "draw": 40.0})
    assert sum(parts.values()) == pytest.approx(lt.all_ms[0]) == pytest.approx(70.0)


def test_inputs_taken_without_take_have_no_parts():
    lt = LatencyTracker()
    lt.shown(0, 0.0, [1.0, 1.5], at_s=2.0)  # the arrivals as a plain list (a caller of its own)
    s = lt.summary()
    assert s["inputs"] == 2 and s["median_ms"] == pytest.approx(750.0) and s["parts"] is None
    assert LatencyTracker().summary()["parts"] is None


@settings(max_examples=60, deadline=None)
@given(delay=st.integers(0, 8), steps=st.lists(st.tuples(st.floats(0.0, 0.02), st.floats(0.0, 0.01),
                                                          st.booleans(), st.floats(0.0, 0.05)),
                                                min_size=1, max_size=60))
def test_the_parts_add_up_to_each_input_s_total_and_none_is_negative(delay, steps):
    """A loop at 4 base ticks an exposure, tracking ``delay`` base ticks behind; each step: the wall time the tick
    takes, how long before it its exposure arrived, whether a frame starts there (if the view is free), how long
    that frame draws."""
    lt = LatencyTracker()
    now = 100.0
    reached: dict[int, float] = {}
    busy_until = None
    frame = None
    for k, (dt, age, frame_here, draw) in enumerate(steps):
        now += dt
        tick = 4 * k
        reached[tick] = now
        lt.exposure(tick + delay, now - age, at_tick=tick, now_s=now)
        if frame is not None and now >= busy_until:
            lt.shown(frame[0], 0.0, frame[1], at_s=busy_until)
            frame = None
        if frame_here and frame is None:
            frame = (lt.frames, lt.take(tick, now_s=now))
            busy_until = now + draw
    if frame is not None:
        lt.shown(frame[0], 0.0, frame[1], at_s=busy_until)
    parts = np.array([lt.parts_ms[name] for name in PARTS])
    assert parts.shape == (4, len(lt.all_ms))
    np.testing.assert_allclose(parts.sum(axis=0), lt.all_ms, atol=1e-6)
    assert (parts >= -1e-9).all()
    # the i-th input shown is the i-th exposure: its tracking part is the loop's wall time from its tick to the
    # first tick at or after its applying tick, and its link part its age
    for i in range(len(lt.all_ms)):
        applied = 4 * -(-(4 * i + delay) // 4)
        assert parts[1][i] == pytest.approx(1000.0 * (reached[applied] - reached[4 * i]), abs=1e-6)
        assert parts[0][i] == pytest.approx(1000.0 * steps[i][1], abs=1e-6)
    if delay == 0:
        np.testing.assert_allclose(parts[1], 0.0, atol=1e-9)
