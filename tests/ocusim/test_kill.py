"""Outputs written as they go: a run killed with SIGKILL leaves ``poses.jsonl``, ``stereo.mkv`` and ``stream.mcap``
readable up to its last second; a run stopped with SIGTERM leaves them complete. Real processes, real signals.

The video writer is tested alone first (a process writing known frames, killed), then the demo: two runs at once
(one killed, one stopped), each watched through its ``poses.jsonl`` as it grows.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from ocusim.stages.recorder import FLUSH_S
from tracking.stream import stream_info

ROOT = Path(__file__).resolve().parents[2]
CAMERA_HZ = 250.0  # the demo's exposure rate (poses.jsonl: one line an exposure)
VIEW_HZ = 30.0  # the view's rate (stereo.mkv: one frame a view)
SLACK_S = 0.75  # wall-clock allowance on top of FLUSH_S: a tick in progress, the 20 ms polling, a loaded machine
REPLAY_KEYS = {"frame", "t", "leds", "views", "eye_rotation", "tools"}

# The writer's frames, known to the test: a gradient whose red level and a bright square's place follow the index.
FRAME_CODE = """
import numpy as np
def frame(i, h=96, w=128):
    y, x = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (40 + 3 * (i % 60)) * np.ones_like(x)
    img[..., 1] = (x * 200 // w).astype(np.uint8)
    img[..., 2] = (y * 200 // h).astype(np.uint8)
    c = 4 + (5 * i) % (w - 24)
    img[30:50, c:c + 16] = 250
    return img
"""
WRITER_CODE = FRAME_CODE + """
import sys, time
from render.sinks import VideoWriter
w = VideoWriter(sys.argv[1], 30.0)
i = 0
while True:
    w.write({"left": frame(i), "right": frame(i)[::-1].copy()})
    print(i, flush=True)  # frame i is written: its write() returned
    i += 1
    time.sleep(0.005)
"""


def _frame():
    scope: dict = {}
    exec(FRAME_CODE, scope)
    return scope["frame"]


def _read_video(path: Path) -> tuple[list[np.ndarray], float]:
    """Every frame cv2.VideoCapture (FFmpeg) reads, as RGB, and the frame count the file reports."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), f"{path}: cv2.VideoCapture cannot open it"
    reported = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img[:, :, ::-1])
    cap.release()
    return frames, reported


def test_a_killed_video_writer_leaves_every_written_frame_readable(tmp_path):
    path = tmp_path / "k.mkv"
    proc = subprocess.Popen([sys.executable, "-c", WRITER_CODE, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    written = -1
    try:
        while written < 45:
            line = proc.stdout.readline()
            assert line, f"the writer ended early ({proc.wait()})"
            written = int(line)
    finally:
        proc.kill()
        proc.wait(10)
        proc.stdout.close()
    frames, _ = _read_video(path)
    # Every frame whose write() had returned is there; at most the few written since (the last maybe cut off).
    assert written + 1 <= len(frames) <= written + 10
    frame = _frame()
    for k in range(written + 1):
        img = frames[k].astype(float)
        want = np.concatenate([frame(k), frame(k)[::-1]], axis=1).astype(float)
        assert img.shape == want.shape
        err = np.abs(img - want).mean()
        assert err < 2.5, f"frame {k}: mean error {err:.2f} against what was written"
        # and it is that frame, not a neighbour
        for other in (k - 1, k + 1):
            near = np.concatenate([frame(other), frame(other)[::-1]], axis=1).astype(float)
            assert np.abs(img - near).mean() > 2 * err


def test_a_closed_video_reports_its_frames_and_seeks(tmp_path):
    import cv2

    from render import SceneError, VideoWriter

    frame = _frame()
    path = tmp_path / "v.mkv"
    w = VideoWriter(path, 30.0)
    odd = [frame(i)[:33, :51] for i in range(37)]  # odd sizes: JPEG keeps them, the reader must too
    for img in odd:
        w.write({"left": img, "right": img})
    with pytest.raises(SceneError, match="differs from the first"):
        w.write({"left": frame(0), "right": frame(0)})
    w.close()
    frames, reported = _read_video(path)
    assert reported == 37 and len(frames) == 37 and frames[0].shape == (33, 102, 3)
    cap = cv2.VideoCapture(str(path))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0, rel=1e-6)
    cap.set(cv2.CAP_PROP_POS_FRAMES, 23)  # through the cues written on close
    ok, img = cap.read()
    cap.release()
    want = np.concatenate([odd[23], odd[23]], axis=1).astype(float)
    assert ok and np.abs(img[:, :, ::-1] - want).mean() < 3.0
    for bad, match in (({"path": tmp_path / "v.mp4", "fps": 30.0}, r"must be \.mkv"),
                       ({"path": path, "fps": 0.0}, "fps = 0.0, must be positive"),
                       ({"path": path, "fps": 30.0, "quality": 0}, "quality = 0, must be 1 to 100")):
        with pytest.raises(SceneError, match=match):
            VideoWriter(**bad)


def test_a_video_that_cannot_be_written_is_one_clear_error(tmp_path):
    from render import VideoWriter

    full = tmp_path / "full.mkv"
    full.symlink_to("/dev/full")  # every write: no space left on device
    w = VideoWriter(full, 30.0)
    img = _frame()(0)
    with pytest.raises(OSError, match=r"full\.mkv: could not write the video \(No space left on device\)"):
        w.write({"left": img, "right": img})
    w.close()  # only closes: nothing to finish after a failed write
    (tmp_path / "no").write_text("a file where the folder should be")
    with pytest.raises(OSError, match=r"File exists: .*/no'"):
        VideoWriter(tmp_path / "no" / "v.mkv", 30.0).write({"left": img, "right": img})


@dataclass
class Run:
    """A demo process and what the test saw of its ``poses.jsonl`` as it grew."""

    out: Path
    proc: subprocess.Popen
    sig: int
    at_s: float  # the signal goes when poses.jsonl reaches this simulated time ...
    after_s: float  # ... and this many wall seconds more (a kill out of step with the writes)
    grew: list[tuple[float, float]] = field(default_factory=list)  # (wall s, last line's t) at each growth seen
    due: float | None = None
    signalled_at: float | None = None
    size: int = 0


def _last_t(data: bytes) -> float | None:
    end = data.rfind(b"\n")
    if end < 0:
        return None
    return json.loads(data[data.rfind(b"\n", 0, end) + 1:end])["t"]


def _poses(path: Path) -> tuple[list[dict], bytes]:
    """The whole lines of poses.jsonl, parsed, and what follows the last newline (a line cut by the kill)."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    return [json.loads(line) for line in data[:end].splitlines()], data[end:]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two demos at once: one killed (SIGKILL) half a second after its poses reach 1 s simulated (and grew three
    times, for the pace and the flushes to be seen), one stopped
    (SIGTERM) once its poses reach 1.6 s and go past the killed run's video (the stopped run's frames are the
    reference for the killed run's)."""
    base = tmp_path_factory.mktemp("kill")
    cfg = base / "small.toml"
    cfg.write_text("[render]\nwidth = 160\nheight = 120\nsnapshots_at_s = []\n")
    # No raw camera frames (--images-every 0): their ticks (three images drawn and compressed) can outlast a second
    # on a loaded machine, and a write waits for the tick's end.
    started = {}
    for name, sig, at_s, after_s in (("killed", signal.SIGKILL, 1.0, 0.5), ("stopped", signal.SIGTERM, 1.6, 0.0)):
        out = base / name
        log = open(base / f"{name}.log", "w")  # noqa: SIM115 - the process's stdout and stderr, read on failure
        proc = subprocess.Popen([sys.executable, "-m", "ocusim.cli", "demo", "--out", str(out), "--quiet",
                                 "--maneuver", "peel", "--duration", "30", "--images-every", "0", "--config", str(cfg)],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        started[name] = Run(out, proc, sig, at_s, after_s)
        log.close()
    killed, stopped = started["killed"], started["stopped"]
    try:
        deadline = time.monotonic() + 150
        while any(r.signalled_at is None for r in started.values()):
            if time.monotonic() > deadline or any(r.proc.poll() is not None and r.signalled_at is None
                                                  for r in started.values()):
                pytest.fail("a demo ended early or never got there:\n" + "\n".join(
                    (base / f"{n}.log").read_text()[-2000:] for n in started))
            for r in started.values():
                poses = r.out / "poses.jsonl"
                if r.signalled_at is not None or not poses.exists():
                    continue
                data = poses.read_bytes()
                if len(data) > r.size and (t := _last_t(data)) is not None:
                    r.size = len(data)
                    r.grew.append((time.monotonic(), t))
                ready = r is killed or killed.signalled_at is not None
                if r.due is None and ready and len(r.grew) >= 3 and r.grew[-1][1] >= r.at_s:
                    r.due = time.monotonic() + r.after_s
                if r.due is not None and time.monotonic() >= r.due:
                    r.proc.send_signal(r.sig)
                    r.signalled_at = time.monotonic()
                    if r is killed:
                        killed.proc.wait(60)
                        frames, _ = _read_video(killed.out / "stereo.mkv")
                        stopped.at_s = max(stopped.at_s, len(frames) / VIEW_HZ + 0.1)
            time.sleep(0.02)
        for r in started.values():
            r.proc.wait(60)
    finally:
        for r in started.values():
            if r.proc.poll() is None:
                r.proc.kill()
                r.proc.wait(10)
    return started


def _rate(run: Run) -> float:
    """Simulated seconds per wall second over the last growths seen (the run's pace near the signal)."""
    (w0, t0), (w1, t1) = run.grew[max(0, len(run.grew) - 4)], run.grew[-1]
    return (t1 - t0) / (w1 - w0)


def _check_records(poses: list[dict]) -> None:
    assert poses, "no whole line"
    for p in poses:
        assert set(p) >= REPLAY_KEYS, sorted(p)
    assert [p["frame"] for p in poses] == list(range(len(poses)))  # consecutive from 0: no line lost or repeated
    np.testing.assert_allclose([p["t"] for p in poses], np.arange(len(poses)) / CAMERA_HZ, atol=1e-9)


def test_sigkill_leaves_poses_and_video_readable_up_to_the_last_second(runs):
    run = runs["killed"]
    assert run.proc.returncode == -signal.SIGKILL
    poses, cut = _poses(run.out / "poses.jsonl")
    _check_records(poses)
    # Whole lines only: a line is cut only if the kill lands inside the write() itself (tens of microseconds a
    # second), never by a buffer filling up.
    assert cut == b"", cut[:80]
    t_last = poses[-1]["t"]
    # Written at least once a second: no wait between growths, nor from the last one to the kill, much over FLUSH_S
    # (from the second growth on: the first ticks, loading the physics' kernels and the GL context, can each take
    # longer than a second, and a write waits for the tick's end).
    walls = [w for w, _ in run.grew[1:]] + [run.signalled_at]
    assert max(np.diff(walls)) < FLUSH_S + SLACK_S, np.diff(walls)
    # The video: readable without the index a clean close adds, every frame a picture of the run's size.
    frames, _ = _read_video(run.out / "stereo.mkv")
    assert frames and all(f.shape == (120, 320, 3) for f in frames)
    assert frames[-1].std() > 5
    t_video = (len(frames) - 1) / VIEW_HZ  # each frame goes out as it is made: the video ends at the kill
    # The poses reach within a flush (wall) of the video's end, and the video at least as far as the poses.
    rate = _rate(run)
    assert t_video - t_last <= rate * (FLUSH_S + SLACK_S) + 1 / VIEW_HZ, (t_video, t_last, rate)
    assert t_video >= t_last - 2 / VIEW_HZ, (t_video, t_last)
    # The frames it kept are the run's own: the stopped run (same seed, longer) drew the same ones.
    clean, _ = _read_video(runs["stopped"].out / "stereo.mkv")
    assert len(clean) >= len(frames)
    for k in range(max(0, len(frames) - 3), len(frames)):
        assert np.abs(frames[k].astype(float) - clean[k]).mean() < 1.0, k


def test_sigkill_leaves_the_stream_readable_up_to_the_last_second(runs):
    run = runs["killed"]
    poses, _ = _poses(run.out / "poses.jsonl")
    info = stream_info(run.out / "stream.mcap")
    assert info["frames"] > 0
    spots_t = info["channels"]["/cameras/0/spots"]["last_s"]
    # both flushed at least once a second: their ends are within a flush (wall) of each other
    assert abs(poses[-1]["t"] - spots_t) <= _rate(run) * (FLUSH_S + SLACK_S), (poses[-1]["t"], spots_t)


def test_sigterm_leaves_every_file_complete(runs):
    run = runs["stopped"]
    assert run.proc.returncode == 143
    data = (run.out / "poses.jsonl").read_bytes()
    assert data.endswith(b"\n")
    poses, _ = _poses(run.out / "poses.jsonl")
    _check_records(poses)
    assert poses[-1]["t"] >= run.at_s
    info = stream_info(run.out / "stream.mcap")
    assert info["complete"], info
    assert info["frames"] == len(poses)  # every exposure tracked, every one a line
    # The video finished: it reports its own length, one frame a view tick up to the run's last tick.
    frames, reported = _read_video(run.out / "stereo.mkv")
    assert reported == len(frames)
    last_exposure_tick = 4 * (len(poses) - 1)  # 1 kHz ticks, an exposure every 4th
    ticks = range(last_exposure_tick, last_exposure_tick + 4)  # the stop comes at the end of one of these
    assert len(frames) in {int(k * VIEW_HZ / 1000) + 1 for k in ticks}, (len(frames), len(poses))
