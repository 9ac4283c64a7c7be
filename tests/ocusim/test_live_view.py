"""The live view's thread: at most the display rate, always the newest state, never queued, never waited for; its
priority lowered after the first frame; and the governor's verdict when even its lowest steps do not keep real time.

Real threads, real scheduling priorities (``/proc``, ``setpriority``), the real loop and governor; the drawing is a
stage that takes a known time.
"""

from __future__ import annotations

import os
import threading
import time

import pytest

from ocusim.latency import LatencyTracker
from ocusim.loop import Loop, Tick
from ocusim.pacing import Governor
from ocusim.stages.live_view import LiveViewStage, lower_priority
from ocusim.stages.tissue_rate import TissueRateStage
from ocusim.state import SimState

DRAW_S = 0.050  # a frame's draw: longer than a frame at 30 Hz, so the view cannot keep its rate


class _Drawing:
    """A render stage whose frame takes ``DRAW_S`` of wall time; keeps each frame's tick and wall start/end."""

    name = "render"
    overlay = ""

    def __init__(self):
        self.frames: list[tuple[float, float, float]] = []  # (tick.t, start, end)

    def open(self, sim):
        pass

    def run(self, tick, sim):
        start = time.perf_counter()
        time.sleep(DRAW_S)
        self.frames.append((tick.t, start, time.perf_counter()))

    def close(self):
        pass


def _paced_calls(view: LiveViewStage, seconds: float, hz: float,
                 latency: LatencyTracker) -> tuple[list[float], list[float]]:
    """Call the view at ``hz`` for ``seconds``, held to the wall clock, an input at every call; the walls at which
    each call began and returned (a frame handed over by a call starts between the two)."""
    sim = SimState()
    view.open(sim)
    t0 = time.perf_counter()
    walls, returned = [], []
    for k in range(int(seconds * hz)):
        while time.perf_counter() - t0 < k / hz:
            time.sleep(0.0005)
        latency.exposure(k)
        walls.append(time.perf_counter())
        view.run(Tick(index=k, t=k / hz, call=k, dt=1 / hz), sim)
        returned.append(time.perf_counter())
    return walls, returned


def test_a_slow_view_draws_the_newest_state_as_soon_as_it_is_free():
    inner, latency = _Drawing(), LatencyTracker()
    view = LiveViewStage(inner, latency, display_hz=30.0)
    walls, returned = _paced_calls(view, 1.0, 250.0, latency)
    view.shutdown()
    frames = inner.frames
    # slower than 30 Hz: each frame after the first starts at the first call after the last one ended (never
    # waiting for the next 30 Hz slot), and draws the state of that call, not an older queued one
    assert 12 <= len(frames) <= 21
    for (_, _, end), (t, start, _) in zip(frames, frames[1:], strict=False):
        k = round(t * 250)
        call_wall = walls[k]
        # the call it drew came after the last frame ended, and at most two calls after the first such call (the
        # thread's hand-back and wake-up, counted in calls, not milliseconds: on a loaded machine, another test's
        # worker beside it, a thread waits its turn for a few ms)
        assert end <= returned[k], (end, returned[k])  # the last frame had ended when the call handed this one over
        assert sum(end < w < call_wall for w in walls[max(k - 10, 0):k]) <= 2, (end, call_wall)
        assert start - call_wall <= 50e-3
    assert view.dropped >= len(frames) - 2  # almost every frame was due while the thread drew the last one
    # every input shown once, by the first frame after it: never more than two draws and a call late
    s = latency.summary()
    assert s["frames"] == len(frames) and s["max_ms"] <= 1000 * (2 * DRAW_S + 0.004) + 25.0


def test_a_fast_view_keeps_the_display_rate_and_the_governor_s_stride():
    class Quick(_Drawing):
        def run(self, tick, sim):
            self.frames.append((tick.t, time.perf_counter(), time.perf_counter()))

    inner = Quick()
    view = LiveViewStage(inner, None, display_hz=30.0)
    _paced_calls(view, 1.0, 250.0, LatencyTracker())
    ts = [t for t, _, _ in inner.frames]
    # never faster than the display rate (simulated time); on time, every 1/30 s at the first exposure at or after
    # it (a frame the thread was not yet free for, on a loaded machine, comes an exposure or two later)
    assert 27 <= len(ts) <= 30
    assert all(b - a > 1 / 30 - 1 / 250 - 1e-9 for a, b in zip(ts, ts[1:], strict=False))
    if view.dropped == 0:
        assert all(i / 30 - 1e-9 <= t < i / 30 + 1 / 250 for i, t in enumerate(ts))
    inner.frames.clear()
    view.stride = 4  # the governor's lowest view rate
    view.open(SimState())
    _paced_calls(view, 1.0, 250.0, LatencyTracker())
    view.shutdown()
    assert 7 <= len(inner.frames) <= 8 and view.rate_hz == 7.5


def test_the_view_lowers_its_own_priority_and_its_rasteriser_threads_after_the_first_frame():
    if not os.path.isdir("/proc/self/task"):
        pytest.skip("no per-thread priorities here (Linux /proc)")
    raster = {}
    go = threading.Event()

    def rasteriser():  # a thread named as Mesa's llvmpipe names its own, as the GL context makes them
        tid = threading.get_native_id()
        with open(f"/proc/self/task/{tid}/comm", "w") as f:
            f.write("llvmpipe-7")
        raster["tid"] = tid  # only once named: the view, started when this is set, must find it by its name
        go.wait(10)

    other = threading.Thread(target=rasteriser)
    other.start()
    while "tid" not in raster:
        time.sleep(0.001)
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    class Recording(_Drawing):
        def run(self, tick, sim):
            self.tid = threading.get_native_id()
            self.prio = os.getpriority(os.PRIO_PROCESS, self.tid)

    inner = Recording()
    view = LiveViewStage(inner, None, display_hz=30.0, nice=min(before + 7, 19))
    view.open(SimState())
    view.run(Tick(0, 0.0, 0, 0.004), SimState())
    deadline = time.monotonic() + 5
    while not view.reniced and time.monotonic() < deadline:
        time.sleep(0.005)
    first = inner.prio
    raster_prio = os.getpriority(os.PRIO_PROCESS, raster["tid"])
    # the first frame done (the thread, at its lowered priority, may take its time to go idle on a loaded machine:
    # a fixed sleep here handed the next frame to a busy thread, dropped), then a display interval later
    assert view.wait_idle(5.0)
    view.run(Tick(9, 0.036, 9, 0.004), SimState())  # the next frame, drawn at the lowered priority
    assert view.handed == 2 and view.dropped == 0
    deadline = time.monotonic() + 5
    while view.drawn < 2 and time.monotonic() < deadline:
        time.sleep(0.005)
    go.set()
    other.join()
    view.shutdown()
    assert first == before  # the first frame at the loop's priority (the start is not slowed)
    # the view's thread and every rasteriser thread of the process: ours, and Mesa's own where an earlier test of
    # the same process made a GL context (they are llvmpipe's, and lowered too)
    assert {inner.tid, raster["tid"]} <= set(view.reniced)
    for tid in set(view.reniced) - {inner.tid, raster["tid"]}:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                assert f.read().startswith("llvmpipe"), tid
        except FileNotFoundError:  # a thread that has ended since
            pass
    assert inner.prio == raster_prio == min(before + 7, 19)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before  # the loop's thread untouched


def test_lower_priority_never_raises_a_thread_s_priority():
    out = {}

    def work():
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, 15)
        out["done"] = lower_priority(5)
        out["prio"] = os.getpriority(os.PRIO_PROCESS, tid)
        out["tid"] = tid

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert out["tid"] in out["done"] and out["prio"] == 15


def test_bad_view_settings_are_refused():
    with pytest.raises(ValueError, match="display_hz"):
        LiveViewStage(_Drawing(), display_hz=0.0)
    with pytest.raises(ValueError, match="nice"):
        LiveViewStage(_Drawing(), nice=20)
    with pytest.raises(ValueError, match="eager = True: needs a display rate"):
        LiveViewStage(_Drawing(), eager=True)


class _Quick(_Drawing):
    """A render stage whose frame takes ``QUICK_S``: far less than the display's interval (a GPU's draw)."""

    def run(self, tick, sim):
        start = time.perf_counter()
        time.sleep(QUICK_S)
        self.frames.append((tick.t, start, time.perf_counter()))


QUICK_S = 0.004


def test_an_eager_view_draws_as_soon_as_it_is_idle_and_an_input_waits():
    # at 10 Hz on its clock, an input waits up to the interval (100 ms) for its frame; eager, for the thread
    # and the draw only
    results = {}
    for eager in (False, True):
        inner, latency = _Quick(), LatencyTracker()
        view = LiveViewStage(inner, latency, display_hz=10.0, eager=eager)
        walls, returned = _paced_calls(view, 0.8, 250.0, latency)
        view.shutdown()
        results[eager] = (inner.frames, latency.summary(), view, (walls, returned))
    frames, s, view, _ = results[False]
    assert 7 <= len(frames) <= 8 and view.early == 0
    assert s["max_ms"] > 80.0  # an input just after a frame's start waits for the next slot
    frames, s, view, (walls, returned) = results[True]
    assert view.early == len(frames) - 1  # the first on its clock, every other before it was due
    assert len(frames) >= 40  # at most one a call; at least one a few calls (a loaded machine's thread wake-ups)
    for (_, _, end), (t, start, _) in zip(frames, frames[1:], strict=False):
        k = round(t * 250)
        assert end <= returned[k], (end, returned[k])  # a frame starts only once the last has ended: never queued
        assert sum(end < w < walls[k] for w in walls[max(k - 10, 0):k]) <= 2, (end, walls[k])
        assert start - walls[k] <= 50e-3
    # every input shown by the first frame the thread was free for: a draw, its wait for the thread, and a call
    assert s["frames"] == len(frames) and s["median_ms"] < 1000 * (2 * QUICK_S + 0.004) + 5.0
    assert s["max_ms"] < 60.0


def test_an_eager_view_keeps_its_clock_without_inputs_and_once_the_governor_lowered_it():
    sim = SimState()
    inner, latency = _Quick(), LatencyTracker()
    view = LiveViewStage(inner, latency, display_hz=10.0, eager=True)
    view.open(sim)
    t0 = time.perf_counter()
    for k in range(200):  # 0.8 s at 250 Hz, no input: nothing waits for a frame
        while time.perf_counter() - t0 < k / 250:
            time.sleep(0.0005)
        view.run(Tick(index=k, t=k / 250, call=k, dt=1 / 250), sim)
    assert view.early == 0 and 7 <= len(inner.frames) <= 8
    inner.frames.clear()
    view.stride = 2  # the governor's lower rate: 5 Hz, on the clock, though inputs wait
    view.open(sim)
    _paced_calls(view, 0.8, 250.0, latency)
    view.shutdown()
    assert view.early == 0 and 4 <= len(inner.frames) <= 5


class _Viewing(_Drawing):
    """A quick render stage that looks through a viewing system: each frame's tick with the system it drew through,
    and the thread each switch ran in."""

    def __init__(self):
        super().__init__()
        self.viewing = "pupil"
        self.drawn_through: list[tuple[float, str]] = []
        self.switch_threads: list[str] = []

    def set_viewing(self, viewing):
        self.switch_threads.append(threading.current_thread().name)
        self.viewing = viewing
        return viewing

    def run(self, tick, sim):
        self.drawn_through.append((tick.t, self.viewing))


def test_the_viewing_system_changes_from_the_tick_that_asked_and_the_status_line_names_it():
    inner = _Viewing()
    view = LiveViewStage(inner, None, display_hz=50.0)
    sim = SimState()
    view.open(sim)
    view.overlay = "behind real time (membrane): view at 15 Hz"  # the pacing's line, before any change
    assert inner.overlay == "behind real time (membrane): view at 15 Hz"
    change_t = None
    for k in range(250):  # 1 s at 250 Hz, a frame due every 20 ms: each waits for the thread to be free
        if k == 125:
            view.set_viewing("wide")
            change_t = k / 250
            assert view.viewing == "wide"
        view.run(Tick(index=k, t=k / 250, call=k, dt=1 / 250), sim)
        time.sleep(0.002)
    view.shutdown()
    through = inner.drawn_through
    assert any(t < change_t for t, _ in through) and any(t >= change_t for t, _ in through)
    for t, viewing in through:
        assert viewing == ("wide" if t >= change_t else "pupil"), (t, viewing)
    assert inner.switch_threads == ["ocusim-view"]  # switched once, in the view's own thread, never while it drew
    # the status line names the system beside the pacing's line, and keeps it when the pacing's line changes
    assert inner.overlay == "viewing: wide   behind real time (membrane): view at 15 Hz"
    view.overlay = ""
    assert inner.overlay == "viewing: wide" and view.overlay == ""
    with pytest.raises(ValueError, match="viewing = 'fisheye': one of pupil, wide, macular"):
        view.set_viewing("fisheye")


class _Hopeless:
    """A tissue that takes 6 ms a step at any rate: not even 250 Hz keeps real time."""

    name = "membrane"

    def open(self, sim):
        pass

    def run(self, tick, sim):
        time.sleep(0.006)

    def close(self):
        pass


def _hopeless_run(ticks: int, dropped: int, say=None):
    """A 1 kHz loop whose tissue (:class:`_Hopeless`) never keeps real time, run ``ticks`` ticks under a governor
    with a 30 Hz view that had dropped ``dropped`` frames: (loop, sim, governor, wall s)."""
    loop = Loop(1000)
    sim = SimState()
    tissue = TissueRateStage(_Hopeless(), 1000, implicit=True)
    loop.add(tissue, 1000)

    class View:
        stride, skipped, overlay = 1, 0, ""

    view = View()
    view.dropped = dropped
    gov = Governor(loop, sim, view, tissue, view_hz=30.0, say=say)
    gov.begin()
    start = time.perf_counter()
    loop.run(ticks, sim, gov)
    return loop, sim, gov, time.perf_counter() - start


def test_when_even_the_lowest_steps_fall_behind_the_governor_says_so():
    said: list[str] = []
    loop, sim, gov, wall = _hopeless_run(2000, 3, said.append)
    kinds = [e.kind for e in sim.events.events]
    # every step first, in order, then the clock given up, each an event and a line
    assert kinds[:5] == ["view_degraded"] * 3 + ["tissue_rate"] * 2  # the view at 20, 15, 7.5 Hz
    assert "behind_real_time" in kinds[5:] and len(said) == len(kinds)
    assert sim.events.events[0].data["dropped"] == 3
    verdict = gov.verdict(loop.t, wall)
    assert verdict is not None and "the view at 7.5 Hz and the tissue at 250 Hz" in verdict
    assert f"{wall:.2f} s of wall clock ({loop.t / wall:.2f} of real time" in verdict
    # what was given up is the lag beyond the steps: most of the wall time past the simulated (the last window's lag
    # is not given up yet)
    assert 0.5 < gov.set_back_s <= wall - loop.t
    # one that kept real time gets no verdict
    assert Governor(loop, sim, None, None).verdict(1.0, 1.0) is None


def test_a_run_that_ended_behind_before_its_lowest_steps_says_so():
    """A run too short for the governor to shed every step (one a wall-clock second) and give time up, that still
    ended well behind the wall clock, is told it did not keep real time, with the steps it had reached (it said
    nothing but its ratio before); one that ended within BEHIND_S of it is told nothing."""
    from ocusim.pacing import BEHIND_S

    loop, sim, gov, wall = _hopeless_run(300, 0)  # 0.3 s simulated, about 1.8 s of wall clock
    assert gov.set_back_s == 0.0 and "behind_real_time" not in [e.kind for e in sim.events.events]
    verdict = gov.verdict(loop.t, wall)
    assert verdict is not None and verdict.startswith("this machine did not keep real time: ")
    assert gov.last_lag_s == pytest.approx(wall - loop.t, abs=0.05)
    assert f"({loop.t / wall:.2f} of real time), {gov.last_lag_s:.2f} s behind at the end, with the view at" in verdict
    # a loop that kept up is told nothing, whatever its stages' close added to the wall time after its last tick
    kept = Governor(loop, sim, None, None)
    kept.last_lag_s = 0.9 * BEHIND_S
    assert kept.verdict(1.0, 1.5) is None


def test_imports_without_a_bytecode_cache_are_named(tmp_path):
    """A start that compiles the heavy packages from source is said; once a cache is written, it is not."""
    import subprocess
    import sys

    code = ("import json, ocusim.live as live; "
            "print(','.join(live.uncached_imports(('json', 'ocusim.live') + live.HEAVY_IMPORTS)))")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env["PYTHONPYCACHEPREFIX"] = str(tmp_path / "pyc")  # an empty cache: nothing compiled yet
    cold = subprocess.run([sys.executable, "-B", "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert cold.returncode == 0, cold.stderr
    assert {"json", "ocusim.live"} <= set(cold.stdout.strip().split(","))
    subprocess.run([sys.executable, "-c", "import json, ocusim.live"], env=env, check=True, timeout=120)  # cached
    warm = subprocess.run([sys.executable, "-B", "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert warm.returncode == 0 and not {"json", "ocusim.live"} & set(warm.stdout.strip().split(","))
