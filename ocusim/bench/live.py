"""``ocusim bench live``: a live run end to end, and the serial link's throughput.

A real ``ocusim run --emulate`` (``ocusim.live.run_live``): the emulator in its own process plays the virtual rig
running the peel maneuver over a pty pair at 250 exposures a second; the run reads it through the link's reader,
tracks, steps the membrane at 1 kHz, draws the stereo view headless (EGL) at the display rate, and writes its
session. Measured:

- input to frame, median and p99: from an exposure's arrival at the reader to the hand-over of the first frame that
  shows it (``ocusim.latency``), the figure of DESIGN.md's budget (p99 <= 50 ms on the CPU at 640x480, <= 10 ms on
  one H100 at 1280x1024); and its parts (``ocusim.latency.PARTS``: the link and the loop's lag, the tracking's
  delay, the wait for the view, the draw), each's median, p99 and mean over the slowest hundredth of the inputs;
- the loop's speed against real time (simulated over wall seconds, after the governor's degradation, which is
  listed), judged against the same stages on the same inputs run as fast as they go: the session replayed headless
  (``ocusim.session_replay.check_session``, which also proves the run deterministic), capped at real time. The ratio
  says what the live machinery (link, threads, pacing, view) costs on top of the bare loop, whatever the machine's
  speed; and the view's rate;
- the first frame's time from the start of the process that runs the bench (the run builds its scene, tissue,
  tracker and emulator afresh; the interpreter's start and imports are in it);
- each stage's wall seconds per simulated second (its share of real time: the stages' sum must stay under 1 for
  the loop to keep real time; a stage that waits, as pipelined tracking waits for its worker, counts its wait), and
  the CPU seconds per simulated second of this process (the loop, the view's thread, the software GL's threads) and
  of its children (the emulator, the tracking worker): on a machine of few cores their sum is what must fit;
- the CPU seconds per simulated second of each part while the loop ran (its start left out), read from ``/proc``
  (Linux) at the loop's first and last progress report: in this process the loop's thread, the view's thread, the
  software GL's threads, the link's reader; its children the emulator and the tracking worker. On a machine of few
  cores their sum is what must fit, and the largest says what to take off first;
- the load average before and after, in every row's detail (the machine is shared: a figure means little without it);
- the emulator alone (:func:`emulator_rows`): the virtual rig running the peel maneuver, its cameras and sensor card
  encoded and framed as ``ocusim hw emulate`` sends them, unpaced into memory: the emulator thread's CPU seconds per
  device second (what it costs a live run's machine at its real rate, the pty's writes aside), and the sha256 of its
  wire bytes (a fixed seed and duration: a change that must keep the outputs keeps this hash);
- the link's rows (``ocusim.bench.live_link``: centroid frames parsed per second in memory and over a pty, its
  latency).
"""

from __future__ import annotations

import os
import resource
import tempfile
from collections.abc import Callable
from pathlib import Path

from ocusim.bench.report import result, with_reference

__all__ = ["bench", "cpu_by_part", "emulator_rows", "live_rows"]


def live_rows(quick: bool, device: str, log: Callable[[str], None], **options) -> list[dict]:
    """The end-to-end rows of one emulated live run; ``options``: more of ``ocusim.live.LiveOptions`` (its
    ``tracking_block``, ``eager_view``: the variants a latency study compares), named in the rows' detail."""
    from ocusim.config import apply, load_config
    from ocusim.live import LiveOptions, run_live

    cuda = device != "cpu"
    width, height = (1280, 1024) if cuda else ((320, 240) if quick else (640, 480))
    seconds = 2.0 if quick else 10.0
    config = apply(load_config(None), {"render": {"width": width, "height": height, "video": False,
                                                  "snapshots_at_s": []},
                                       "demo": {"images_every_s": 0.0}, "device": "cuda" if cuda else "cpu"},
                   "bench live")
    from ocusim.session_replay import check_session

    with tempfile.TemporaryDirectory(prefix="ocusim-bench-live-") as tmp:
        log(f"live: ocusim run --emulate, {seconds:g} s, {width}x{height} per eye, headless view")
        load_before = os.getloadavg()
        self0, kids0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        marks: list[tuple[float, dict[str, float]]] = []

        def progress(simulated: float, total: float) -> None:
            # the loop's first report and its latest (read every quarter of a simulated second, so that reading
            # /proc costs the loop little): what the parts spent while it ran, the start left out
            if not marks:
                marks.append((simulated, cpu_by_part()))
            elif simulated - marks[-1][0] >= 0.25:
                marks[1:] = [(simulated, cpu_by_part())]

        r = run_live(config, LiveOptions(session=Path(tmp) / "s.mcap", duration_s=seconds, source="emulate",
                                         **options), {"command": "ocusim bench live"}, progress=progress)
        self1, kids1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        load_after = os.getloadavg()
        log("live: the same session replayed headless, as fast as it goes (the reference)")
        replay = check_session(Path(tmp) / "s.mcap")
    case = f"emulator -> link -> tracking -> membrane 1 kHz -> stereo view {width}x{height} per eye"
    steps = [d for d in r.degraded if not d.startswith("SLOWER THAN REAL TIME")]
    set_backs = len(r.degraded) - len(steps)
    degraded = "; ".join(steps + ([f"then the clock set back {set_backs} times ({r.set_back_s:.1f} s)"]
                                  if set_backs else [])) or "none"
    lat = r.latency
    target = 10.0 if cuda else 50.0
    rows = []
    if lat["inputs"]:
        rows.append(result(case, "input_to_frame_ms_median", lat["median_ms"], "ms", None, "lower"))
        rows.append(result(case, "input_to_frame_ms_p99", lat["p99_ms"], "ms", target, "lower"))
        for row in rows:
            row["detail"] = {"inputs": lat["inputs"], "frames": lat["frames"], "degraded": degraded,
                             "parts": lat["parts"]}
        for part, v in (lat["parts"] or {}).items():  # where the time goes (ocusim.latency.PARTS)
            rows.append(result(f"{case}: input to frame, {part}", "ms_median", v["median_ms"], "ms", None, "lower"))
            rows[-1]["detail"] = {"p99_ms": round(v["p99_ms"], 3),
                                  "slowest_hundredth_mean_ms": round(v["slowest_ms"], 3)}
    bare = replay.simulated_s / replay.wall_s
    rows.append(with_reference(result(case, "real_time_ratio", r.real_time_ratio, "x", 1.0, "higher"),
                               "the same stages on the same inputs, unpaced, no view (session replay), at most 1",
                               min(1.0, bare), 0.8))
    rows[-1]["detail"] = {"replay_equal": replay.equal, "bare_loop_ratio": bare,
                          "simulated_s": r.simulated_s, "wall_s": r.wall_s, "set_back_s": r.set_back_s,
                          "degraded": degraded,
                          "stage_ms": {t.name: round(t.mean_ms, 4) for t in r.timings}}
    if r.view is not None and r.wall_s > 0:
        rows.append(result(case, "view_frames_per_s", r.view["drawn"] / r.wall_s, "1/s", 20.0, "higher"))
        rows[-1]["detail"] = dict(r.view)
    if r.first_frame_s is not None:
        rows.append(result("first frame, from the start of the process that runs the bench",
                           "first_frame_s", r.first_frame_s, "s", 5.0, "lower"))
        rows[-1]["detail"] = {k: round(v, 3) for k, v in r.start.items()}
    sim_s = max(r.simulated_s, 1e-9)
    for t in r.timings:
        rows.append(result(f"{case}: stage {t.name} at {t.rate_hz:g} Hz", "wall_s_per_simulated_s",
                           t.total_s / sim_s, "s/s", None, "lower"))
        rows[-1]["detail"] = {"calls": t.calls, "mean_ms": round(t.mean_ms, 4), "max_ms": round(1000 * t.max_s, 3)}

    def cpu(a, b) -> float:
        return (b.ru_utime - a.ru_utime) + (b.ru_stime - a.ru_stime)

    # the start (imports, scene, tissue) is in these: a run of 10 s makes it a small part
    for who, spent in (("this process: loop, view thread, software GL threads, link reader", cpu(self0, self1)),
                       ("child processes: the emulator, the tracking worker", cpu(kids0, kids1))):
        rows.append(result(f"{case}: CPU of {who}, start included", "cpu_s_per_simulated_s", spent / sim_s, "s/s",
                           None, "lower"))
        rows[-1]["detail"] = {"cores": os.cpu_count()}
    if len(marks) == 2 and marks[1][0] > marks[0][0]:
        (s0, c0), (s1, c1) = marks
        parts = {k: (c1[k] - c0.get(k, 0.0)) / (s1 - s0) for k in c1}
        for part, value in sorted(parts.items(), key=lambda kv: -kv[1]):
            rows.append(result(f"{case}: CPU of {part}, while the loop ran", "cpu_s_per_simulated_s", value, "s/s",
                               None, "lower"))
            rows[-1]["detail"] = {"cores": os.cpu_count(), "simulated_s": round(s1 - s0, 3),
                                  "all_parts_s_per_s": round(sum(parts.values()), 3)}
    load = {"load_before": [round(x, 2) for x in load_before], "load_after": [round(x, 2) for x in load_after]}
    if options:
        load["options"] = dict(options)
    for row in rows:
        row["detail"] = {**row.get("detail", {}), **load}
    return rows


def _task_cpu_s(stat_path: str) -> tuple[str, float]:
    """A thread's or a process's ``comm`` and its user + system CPU seconds, from its ``/proc`` ``stat``."""
    with open(stat_path) as f:
        text = f.read()
    comm = text[text.index("(") + 1:text.rindex(")")]
    fields = text[text.rindex(")") + 2:].split()
    return comm, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_by_part() -> dict[str, float]:
    """CPU seconds so far of each part of a live run (Linux ``/proc``; empty elsewhere): this process's threads by
    what they are (``loop`` the main thread, ``view`` the view's thread, ``software GL`` the rasteriser's threads,
    ``link reader``, ``other threads``), and its live children (``emulator``, ``tracking worker``, any other as
    ``child`` and its command's first words)."""
    import threading

    if not os.path.isdir("/proc/self/task"):
        return {}
    names = {t.native_id: t.name for t in threading.enumerate()}
    main = threading.main_thread().native_id
    out: dict[str, float] = {}
    children: list[str] = []
    for tid in os.listdir("/proc/self/task"):
        try:
            comm, spent = _task_cpu_s(f"/proc/self/task/{tid}/stat")
            with open(f"/proc/self/task/{tid}/children") as f:
                children += f.read().split()
        except (OSError, ValueError):  # a thread that ended meanwhile
            continue
        name = names.get(int(tid), "")
        part = ("loop" if int(tid) == main else "view" if name == "ocusim-view"
                else "software GL" if comm.startswith(("llvmpipe", "softpipe", "lp:"))
                else "link reader" if name.startswith("link ") else "other threads")
        out[part] = out.get(part, 0.0) + spent
    for pid in children:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            _, spent = _task_cpu_s(f"/proc/{pid}/stat")
        except (OSError, ValueError):
            continue
        if cmd:
            _CHILD_PARTS[pid] = ("emulator" if "ocusim.link_emulator" in cmd else "tracking worker"
                                 if "spawn_main" in cmd else "child " + " ".join(os.path.basename(w)
                                                                                   for w in cmd.split()[:4]))
        # a child that ended and is not yet reaped (the emulator, done sending, while the loop catches up) has no
        # command line any more, and all its CPU still: named as it was when it lived
        part = _CHILD_PARTS.get(pid, "child (ended)")
        out[part] = out.get(part, 0.0) + spent
    return out


_CHILD_PARTS: dict[str, str] = {}  # child pid -> its part, as named while it lived


def emulator_rows(quick: bool, log: Callable[[str], None] = lambda m: None, seed: int = 0) -> list[dict]:
    """The emulator alone (see the module docstring): CPU seconds of its thread per device second, the wire's
    sha256 in the row's detail."""
    import hashlib
    import time

    from mechanical.link import twin_source
    from mechanical.link.emulator import Emulator, MemoryPort
    from mechanical.maneuvers import load_maneuver
    from mechanical.rig import default_rig

    seconds = 1.0 if quick else 4.0
    log(f"live: the emulator alone, peel, {seconds:g} s of device time, unpaced into memory")
    rig = default_rig()
    source = twin_source(rig, load_maneuver("peel", rig.eye_radius_mm, seed=seed), seed=seed, duration_s=seconds)
    port = MemoryPort()
    load_before = os.getloadavg()
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    report = Emulator(source, port, seed=seed, realtime=False).run()
    cpu, wall = time.thread_time() - cpu0, time.perf_counter() - wall0
    case = f"ocusim hw emulate: the twin (peel, seed {seed}), 3 cameras at 250 Hz, sensors at 500 Hz, unpaced"
    row = result(case, "cpu_s_per_device_s", cpu / report.device_s, "s/s", None, "lower")
    row["detail"] = {"wall_s_per_device_s": round(wall / report.device_s, 4), "device_s": report.device_s,
                     "frames": report.frames, "bytes": len(port.data),
                     "wire_sha256": hashlib.sha256(bytes(port.data)).hexdigest(),
                     "load_before": [round(x, 2) for x in load_before],
                     "load_after": [round(x, 2) for x in os.getloadavg()]}
    return [row]


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The live rows, the emulator's alone, then the link's (``ocusim.bench.live_link``)."""
    from ocusim.bench import live_link

    return live_rows(quick, device, log) + emulator_rows(quick, log) + live_link.bench(quick, device, log)
