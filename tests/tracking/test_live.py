"""Live input through OpenCV VideoCapture: real capture sources (lossless video files), sync check, bad sources."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mechanical.maneuvers import load_maneuver
from mechanical.twin import VirtualRig
from mechanical.virtual_cameras import SensorSpec, VirtualCameras

OCUSIM = [sys.executable, "-m", "ocusim"]
FRAMES = 12


@pytest.fixture(scope="module")
def videos(tmp_path_factory, rig):
    """Three FFV1 (lossless) videos of the virtual cameras, 8-bit, 30 fps, and the true LED positions per frame."""
    d = tmp_path_factory.mktemp("live")
    # An 8-bit camera: the 12-bit frames scaled down by 16, with the LED flux raised so spots stay well exposed.
    cams = VirtualCameras(rig, SensorSpec(flux_e=4.0e5), seed=9)
    vrig = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=9))
    writers = [cv2.VideoWriter(str(d / f"cam{i}.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 30, (1280, 1024),
                               isColor=False) for i in range(3)]
    odd = cv2.VideoWriter(str(d / "odd.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 24, (1280, 1024), isColor=False)
    truth = []
    for k in range(FRAMES):
        for _ in range(33):
            vrig.step(1e-3)
        frames = cams.observe(vrig.state, k, vrig.state.t, images=True)
        for w, f in zip(writers, frames, strict=True):
            w.write(np.clip(f.image // 16, 0, 255).astype(np.uint8))
        odd.write(np.clip(frames[2].image // 16, 0, 255).astype(np.uint8))
        truth.append(vrig.state.leds)
    for w in [*writers, odd]:
        w.release()
    for i in range(3):  # the same frames as numbered image sequences (no time of their own)
        seq = d / f"seq{i}"
        seq.mkdir()
        cap = cv2.VideoCapture(str(d / f"cam{i}.avi"))
        for k in range(FRAMES):
            ok, img = cap.read()
            assert ok
            cv2.imwrite(str(seq / f"{k:06d}.png"), img[:, :, 0] if img.ndim == 3 else img)
        cap.release()
    return d, truth


def test_record_live_from_capture_sources_then_replay(videos, tmp_path):
    d, truth = videos
    out = tmp_path / "live.mcap"
    p = subprocess.run([*OCUSIM, "record", "--out", str(out), "--quiet",
                        *sum((["--camera", str(d / f"cam{i}.avi")] for i in range(3)), [])],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"{FRAMES} exposures" in p.stderr and "0 dropped out of sync" in p.stderr
    p = subprocess.run([*OCUSIM, "replay", str(out), "--out", str(tmp_path / "o.jsonl"), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    recs = [json.loads(line) for line in (tmp_path / "o.jsonl").read_text().splitlines()]
    assert len(recs) == FRAMES
    for rec, leds in zip(recs, truth, strict=True):
        for name, pos in leds.items():
            assert np.linalg.norm(np.array(rec["leds"][name]) - pos) < 0.05, (rec["frame"], name)


def test_sync_check_drops_sets_that_drift(videos, rig):
    from tracking.live import CameraSources

    d, _ = videos
    src = CameraSources([str(d / "cam0.avi"), str(d / "cam1.avi"), str(d / "odd.avi")],
                        [c.imagersize for c in rig.cameras], sync_tolerance_ms=1.0)
    got = list(src.frames())
    src.close()
    # 30 fps against 24 fps: the capture times part by 8.3 ms a frame, so only the first set is in sync.
    assert len(got) == 1 and src.stats.out_of_sync == FRAMES - 1
    assert src.stats.worst_spread_ms == pytest.approx((FRAMES - 1) * (1000 / 24 - 1000 / 30), rel=1e-3)


def test_bad_sources(videos, rig, tmp_path):
    from tracking.live import CameraSources, CaptureError

    d, _ = videos
    sizes = [c.imagersize for c in rig.cameras]
    with pytest.raises(CaptureError, match="'nowhere.avi': cannot be opened"):
        CameraSources([str(d / "cam0.avi"), "nowhere.avi", str(d / "cam2.avi")], sizes)
    with pytest.raises(CaptureError, match="2 camera sources for a rig of 3 cameras"):
        CameraSources([str(d / "cam0.avi"), str(d / "cam1.avi")], sizes)
    small = tmp_path / "small.avi"
    w = cv2.VideoWriter(str(small), cv2.VideoWriter_fourcc(*"FFV1"), 30, (640, 480), isColor=False)
    w.write(np.zeros((480, 640), np.uint8))
    w.release()
    src = CameraSources([str(d / "cam0.avi"), str(small), str(d / "cam2.avi")], sizes)
    with pytest.raises(CaptureError, match="frame is 640x480, the camera model expects 1280x1024"):
        list(src.frames())
    src.close()
    p = subprocess.run([*OCUSIM, "record", "--out", str(tmp_path / "x.mcap"), "--camera", "nowhere.avi",
                        "--camera", "b", "--camera", "c"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "cannot be opened" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize(("source", "said"), [("97", "camera source '97': cannot be opened"),
                                              ("", "camera source '': empty; name a device number or a video file")])
def test_a_source_that_does_not_open_is_one_line_without_opencvs_own(tmp_path, source, said):
    # OpenCV printed its backends' warnings ("[ WARN:0@0.027] global cap_v4l.cpp ...") or an assertion of its own
    # (an empty file name) above the error line
    p = subprocess.run([sys.executable, "-m", "ocusim", "record", "--out", str(tmp_path / "x.mcap"), "--camera",
                        source, "--camera", "98", "--camera", "99"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and p.stderr.startswith(f"ocusim: error: {said}") and p.stderr.count("\n") == 1, p.stderr
    if source.isdigit():  # the machine's video devices are named, so a wrong number shows
        devices = list(Path("/dev").glob("video*"))
        assert ("no video device on this machine (no /dev/video*)" if not devices else "no /dev/video97 (this "
                "machine's: /dev/video") in p.stderr, p.stderr
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(("hz", "given"), [(250.0, True), (30.0, False)], ids=["--camera-hz 250", "default rate"])
def test_image_sequences_are_stamped_at_the_run_s_rate(videos, tmp_path, hz, given):
    """A numbered image sequence has no time of its own: FFmpeg gives it 25 fps, and the recording's exposures came
    40 ms apart whatever --camera-hz said. They are at the rate the run reads them at (--camera-hz, else the default
    30 Hz), in sync, and track as the videos do."""
    from tracking.stream import scan_stream, stream_info

    d, truth = videos
    out = tmp_path / "seq.mcap"
    p = subprocess.run([*OCUSIM, "record", "--out", str(out), "--quiet", "--images-every", "0",
                        *(["--camera-hz", f"{hz:g}"] if given else []),
                        *sum((["--camera", str(d / f"seq{i}" / "%06d.png")] for i in range(3)), [])],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"{FRAMES} exposures" in p.stderr and "0 dropped out of sync" in p.stderr, p.stderr
    info = stream_info(out)
    assert info["camera_hz"] == pytest.approx(hz, rel=1e-9), info
    times = sorted({t for topic, t, _ in scan_stream(out) if topic == "/cameras/0/spots"})
    assert times == pytest.approx([k / hz for k in range(FRAMES)], abs=1e-6)
    p = subprocess.run([*OCUSIM, "replay", str(out), "--out", str(tmp_path / "o.jsonl"), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    recs = [json.loads(line) for line in (tmp_path / "o.jsonl").read_text().splitlines()]
    for rec, leds in zip(recs, truth, strict=True):
        for name, pos in leds.items():
            assert np.linalg.norm(np.array(rec["leds"][name]) - pos) < 0.05, (rec["frame"], name)
