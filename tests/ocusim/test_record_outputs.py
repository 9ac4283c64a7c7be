"""``ocusim record``: its output touched only once its inputs are known good, its raw frames by default, and the line
of a recording stopped by a signal; real processes, real files, real signals.

- ``--camera``: the sources' first frames are read and checked (their size against the camera models) before the
  output is opened; a wrong source leaves no new file and an existing one (``--force``) as it was. Before, a 31-KB
  stub with no frame was left, or replaced the good recording. An output that is one of the run's inputs is refused.
- ``--camera`` without ``--images-every`` records raw frames at frame 0 and every second, as from the twin
  (``--help``: "default 1"; README: "raw frames every S seconds, as from the twin"). Before, none.
- a recording stopped by a signal says so, with the signal and its sender, as ``ocusim run`` does: ``interrupted
  (SIGINT from process …) at t = … s``. Before, only the normal summary, exit 130.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.ocusim.stop_at import ROOT, signal_at_tick
from tracking.stream import scan_stream

OCUSIM = [sys.executable, "-m", "ocusim"]
FRAMES = 31  # at 30 fps: raw frames at frames 0 and 30


def _me() -> str:
    """How ``describe_sender`` names this process: ``process PID (ARGV0 ...``."""
    argv0 = Path("/proc/self/cmdline").read_bytes().split(b"\0")[0].decode()
    return f"process {os.getpid()} ({argv0} "


def _cameras(*paths) -> list[str]:
    return sum((["--camera", str(p)] for p in paths), [])


def _record(*args) -> subprocess.CompletedProcess:
    return subprocess.run([*OCUSIM, "record", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> list[Path]:
    """Three lossless 1280x1024 videos (the built-in rig's cameras), 30 fps, FRAMES dark frames each."""
    d = tmp_path_factory.mktemp("videos")
    paths = [d / f"cam{i}.avi" for i in range(3)]
    for p in paths:
        w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"FFV1"), 30, (1280, 1024), isColor=False)
        for _ in range(FRAMES):
            w.write(np.zeros((1024, 1280), np.uint8))
        w.release()
    return paths


@pytest.fixture
def tiny_png(tmp_path) -> Path:
    path = tmp_path / "img.png"
    assert cv2.imwrite(str(path), np.zeros((1, 1), np.uint8))
    return path


def test_a_source_of_the_wrong_size_leaves_no_file(tmp_path, tiny_png):
    out = tmp_path / "bad.mcap"
    p = _record("--out", out, *_cameras(tiny_png, tiny_png, tiny_png))
    assert p.returncode == 1, p.stderr
    assert p.stderr.strip() == (f"ocusim: error: camera source '{tiny_png}': frame is 1x1, the camera model expects "
                                "1280x1024")
    assert not out.exists(), "a recording that never started leaves no file"


def test_a_source_of_the_wrong_size_leaves_an_existing_recording_as_it_was(tmp_path, tiny_png, videos):
    out = tmp_path / "good.mcap"
    assert _record("--out", out, "--quiet", *_cameras(*videos)).returncode == 0
    before = out.read_bytes()
    p = _record("--out", out, "--force", *_cameras(videos[0], tiny_png, videos[2]))
    assert p.returncode == 1 and "frame is 1x1, the camera model expects 1280x1024" in p.stderr, p.stderr
    assert out.read_bytes() == before, "--force replaced a good recording with a stub"


def test_an_output_that_is_an_input_is_refused(tmp_path, videos):
    out = tmp_path / "cam.mcap"
    out.write_bytes(b"")
    p = _record("--out", out, "--force", *_cameras(out, videos[1], videos[2]))
    assert p.returncode == 1, p.stderr
    assert p.stderr.strip() == (f"ocusim: error: --out {out}: is the input {out} (--camera); name another file for "
                                "the output")
    assert out.read_bytes() == b""


def test_live_raw_frames_by_default_as_from_the_twin(tmp_path, videos):
    out = tmp_path / "live.mcap"
    p = _record("--out", out, "--quiet", *_cameras(*videos))
    assert p.returncode == 0, p.stderr
    counts: dict[str, int] = {}
    frame_at: dict[float, int] = {}  # an exposure's time -> its frame (a raw frame's message has only the time)
    frames: dict[str, list[int]] = {}
    for topic, t, msg in scan_stream(out):
        counts[topic] = counts.get(topic, 0) + 1
        if topic.endswith("/spots"):
            frame_at[round(t, 6)] = msg["frame"]
        if topic.endswith("/image"):
            frames.setdefault(topic, []).append(frame_at[round(t, 6)])
    assert [counts.get(f"/cameras/{c}/spots") for c in range(3)] == [FRAMES] * 3, counts
    assert frames == {f"/cameras/{c}/image": [0, 30] for c in range(3)}, frames  # frame 0, then every 1 s at 30 Hz
    p = _record("--out", tmp_path / "none.mcap", "--images-every", "0", "--quiet", *_cameras(*videos))
    assert p.returncode == 0, p.stderr
    assert not [t for t, _, _ in scan_stream(tmp_path / "none.mcap") if t.endswith("/image")]


@pytest.mark.parametrize(("sig", "code", "said"), [(signal.SIGINT, 130, "interrupted (SIGINT from "),
                                                   (signal.SIGTERM, 143, "stopped by SIGTERM from ")])
def test_a_recording_stopped_by_a_signal_says_so_with_its_sender(tmp_path, sig, code, said):
    out = tmp_path / "ri.mcap"
    at, got, _, err = signal_at_tick("ocusim.stages.recorder", "RecorderStage", 400,
                                     ["record", "--out", str(out), "--duration", "3", "--images-every", "0",
                                      "--quiet"], sig)
    err = " ".join(err.split())  # the line as one, whatever rich's wrapping
    assert got == code, err
    t = (at + 1) / 1000  # stopped at the end of the tick it came in (1-kHz physics)
    assert f"exposures of 3 cameras, {t:.3f} s -> {out}" in err, err
    assert f"{said}{_me()}" in err and f") at t = {t:.3f} s: the recording is complete up to there ({out})" in err, \
        err
    assert "Traceback" not in err, err


def test_a_live_recording_stopped_by_a_signal_says_so_with_its_sender(tmp_path, videos):
    out = tmp_path / "live.mcap"
    at, got, _, err = signal_at_tick("ocusim.stages.recorder", "RecorderStage", 300,
                                     ["record", "--out", str(out), "--quiet", *_cameras(*videos)], signal.SIGINT)
    err = " ".join(err.split())
    assert got == 130, err
    t = (at + 1) / 1000
    assert f"interrupted (SIGINT from {_me()}" in err, err
    assert f") at t = {t:.3f} s: the recording is complete up to there ({out})" in err, err


def test_a_source_that_ends_first_is_named(tmp_path, videos):
    # three sources, one shorter: the recording stopped at its end without a word of which source ended it
    short = tmp_path / "short.avi"
    w = cv2.VideoWriter(str(short), cv2.VideoWriter_fourcc(*"FFV1"), 30, (1280, 1024), isColor=False)
    for _ in range(5):
        w.write(np.zeros((1024, 1280), np.uint8))
    w.release()
    out = tmp_path / "live.mcap"
    p = _record("--out", out, "--quiet", "--images-every", "0", *_cameras(videos[0], short, videos[2]))
    assert p.returncode == 0, p.stderr
    said = " ".join(p.stderr.split())
    assert "5 exposures -> " in said and f"ended: camera source {str(short)!r} gave no frame after 5 sets" in said, said
