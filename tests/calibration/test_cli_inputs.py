"""``ocusim calibrate`` refusing what it cannot calibrate, in one line, before it writes anything: a corners cache of
several cameras without their SOURCEs, one whose images are not at hand, one with a NaN; numbers no real board or
camera has; an unquoted glob; a missing folder; and a truncated JPEG listed as such (OpenCV decodes it regardless).

On OpenCV's real stereo images (tests/data), a few of them: the corners are found once per module.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.boards import Board, DetectionSet, detect_views, write_corners_vnl

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-stereo-chessboard"
BOARD = Board(9, 6, 25.0)
CMD = [sys.executable, "-m", "ocusim", "calibrate"]
FRAMES = ("01", "02", "03", "04", "05", "06", "07")


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args, "--quiet"], capture_output=True, text=True, timeout=300, cwd=cwd)


def _one_line(p: subprocess.CompletedProcess, code: int, *parts: str) -> str:
    assert p.returncode == code, (p.returncode, p.stderr)
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    for part in parts:
        assert part in p.stderr, p.stderr
    return p.stderr


@pytest.fixture(scope="module")
def stereo_cache(tmp_path_factory) -> Path:
    """Seven captures of both cameras, found in copies under left/ and right/, cached as corners.vnl (names
    relative to the folder the runs start in, as ``ocusim calibrate left/ right/`` writes them)."""
    root = tmp_path_factory.mktemp("stereo")
    for side in ("left", "right"):
        (root / side).mkdir()
        for f in FRAMES:
            shutil.copy(DATA / f"{side}{f}.jpg", root / side)
    d = detect_views([str(root / "left"), str(root / "right")], BOARD)
    assert all(x.usable for x in d.detections)
    for x in d.detections:
        x.path = str(Path(x.path).relative_to(root))
    write_corners_vnl(root / "corners.vnl", d)
    return root


def test_corners_cache_of_two_cameras_needs_their_sources(stereo_cache):
    """Without SOURCEs every image was camera 0, left07 and right07 the same capture: a garbage solve (RMS 75 px).
    Refused, naming the line where the second camera's first image starts and the way to say which is which."""
    lines = (stereo_cache / "corners.vnl").read_text().splitlines()
    first_right = 1 + next(i for i, line in enumerate(lines) if line.startswith("right/"))
    p = _run("--corners-cache", "corners.vnl", "--board", "9x6", "--square", "25", "--out", "o", cwd=stereo_cache)
    _one_line(p, 1, f"corners.vnl:{first_right}: left/left01.jpg and right/right01.jpg share frame number 1",
              "one SOURCE per camera")
    assert not (stereo_cache / "o").exists()


@pytest.fixture(scope="module")
def lost_images(tmp_path_factory, stereo_cache) -> Path:
    """A copy of the left camera's corners in a folder without its images."""
    root = tmp_path_factory.mktemp("lost")
    lines = [x for x in (stereo_cache / "corners.vnl").read_text().splitlines() if not x.startswith("right/")]
    (root / "c1.vnl").write_text("\n".join(lines) + "\n")
    return root


def test_corners_cache_without_its_images_needs_imagersize(lost_images):
    p = _run("--corners-cache", "c1.vnl", "--board", "9x6", "--square", "25", "--out", "o", cwd=lost_images)
    _one_line(p, 1, "--corners-cache c1.vnl: the image left/left01.jpg is not found", "pass --imagersize W H")
    assert not (lost_images / "o").exists()


@pytest.mark.parametrize(("value", "focal"), [("nan", []), ("nan", ["--focal", "530"]), ("-inf", [])])
def test_non_finite_corner_names_file_and_line(lost_images, value, focal):
    """Without --focal the seed said "pass focal_px"; with it, numpy's All-NaN traceback."""
    lines = (lost_images / "c1.vnl").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("left/left03.jpg"))
    f = lines[k].split()
    lines[k] = " ".join([f[0], value, *f[2:]])
    (lost_images / "bad.vnl").write_text("\n".join(lines) + "\n")
    p = _run("--corners-cache", "bad.vnl", "--board", "9x6", "--square", "25", "--imagersize", "640", "480", *focal,
             "--out", "o", cwd=lost_images)
    _one_line(p, 1, f"bad.vnl:{k + 1}: not finite")


@pytest.mark.parametrize("args", [
    ["--square", "1e-20"], ["--square", "1e40", "--focal", "500"], ["--square", "1e308"], ["--square", "0.05"],
    ["--square", "1001"], ["--square", "25", "--charuco", "--marker", "1e-9"],
])
def test_square_and_marker_outside_any_real_board_are_usage_errors(tmp_path, args):
    p = subprocess.run([*CMD, str(DATA / "left*.jpg"), "--board", "9x6", *args, "--out", str(tmp_path / "o"),
                        "--quiet"], capture_output=True, text=True, timeout=60)
    option = "--marker" if "--marker" in args else "--square"
    _one_line(p, 2, f"error: {option} ", "must be in [0.1, 1000] mm")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--focal", "1e-300"], "--focal 1e-300: out of range: must be in [1, 1e+06] px"),
    (["--focal", "1e300"], "--focal 1e+300: out of range: must be in [1, 1e+06] px"),
    (["--corners-cache", "c.vnl", "--imagersize", "640", "1000000"], "--imagersize 1000000: out of range"),
])
def test_focal_and_imagersize_outside_any_real_camera_are_usage_errors(tmp_path, args, message):
    p = subprocess.run([*CMD, str(DATA / "left*.jpg"), "--board", "9x6", "--square", "25", *args,
                        "--out", str(tmp_path / "o"), "--quiet"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and message in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_corner_outside_the_given_imagersize_is_refused(lost_images):
    """A wrong --imagersize used to calibrate regardless (corners at x 500 px in a 100 px wide image)."""
    p = _run("--corners-cache", "c1.vnl", "--board", "9x6", "--square", "25", "--imagersize", "100", "100",
             "--out", "small", cwd=lost_images)
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "outside its 100x100 image (a wrong image size?)" in last and "Traceback" not in p.stderr, p.stderr


def test_unquoted_glob_is_refused_naming_the_glob_to_quote(tmp_path):
    """The shell's expansion of left*.jpg made 13 one-image cameras."""
    files = sorted(str(f) for f in DATA.glob("left*.jpg"))
    p = subprocess.run([*CMD, *files, "--board", "9x6", "--square", "25", "--out", str(tmp_path / "o"), "--quiet"],
                       capture_output=True, text=True, timeout=60)
    _one_line(p, 2, f"{len(files)} SOURCEs are single image files", f"quote the glob ('{DATA}/left*.jpg')",
              "pass the folder")
    assert not (tmp_path / "o").exists()


def test_missing_source_folder_says_no_such_folder(tmp_path, stereo_cache):
    p = _run("left/", "nowhere/", "--board", "9x6", "--square", "25", "--out", str(tmp_path / "o"), cwd=stereo_cache)
    _one_line(p, 1, "error: nowhere/: no such folder")
    p = _run("nowhere/*.png", "--board", "9x6", "--square", "25", "--out", str(tmp_path / "o"), cwd=tmp_path)
    _one_line(p, 1, "error: nowhere/*.png: no images")


def test_truncated_jpeg_is_listed_as_truncated_and_libjpeg_stays_quiet(tmp_path):
    """OpenCV decodes a truncated JPEG into an image (grey where the data ran out) and libjpeg warns on stderr: the
    run listed it as "board not found" under "Premature end of JPEG file". Now it is never decoded."""
    import cv2

    from calibration.boards import jpeg_defect

    (tmp_path / "left").mkdir()
    for f in DATA.glob("left*.jpg"):
        shutil.copy(f, tmp_path / "left")
    cut = tmp_path / "left" / "left03.jpg"
    cut.write_bytes(cut.read_bytes()[:cut.stat().st_size * 3 // 5])
    assert cv2.imread(str(cut)) is not None  # OpenCV's own verdict: an image
    assert jpeg_defect(cut.read_bytes()).startswith("truncated JPEG")
    assert all(jpeg_defect(f.read_bytes()) is None for f in DATA.glob("*.jpg"))
    p = _run("left", "--board", "9x6", "--square", "25", "--out", "o", "--json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "skipped left/left03.jpg (camera 0): truncated JPEG: it ends before its end-of-image marker" in p.stderr
    assert "JPEG" not in p.stderr.replace("truncated JPEG", ""), p.stderr  # no libjpeg warning
    rep = json.loads(p.stdout)
    assert [r["reason"] for r in rep["rejected"] if r["path"] == "left/left03.jpg"] == \
        ["truncated JPEG: it ends before its end-of-image marker"]
    assert rep["cameras"][0]["views"] == 12


def test_read_corners_vnl_splits_cameras_by_source_and_refuses_a_shared_frame(stereo_cache):
    """The library's side of the first test: with SOURCEs, two cameras of 7 views each; without, refused."""
    from calibration.boards import BoardError, read_corners_vnl

    d = read_corners_vnl(stereo_cache / "corners.vnl", BOARD, sources=["left/", "right/*.jpg"],
                         imagersizes=[(640, 480)] * 2)
    assert isinstance(d, DetectionSet) and d.n_cameras == 2
    assert [sum(x.camera == c for x in d.detections) for c in range(2)] == [7, 7]
    assert all(Path(x.path).parent.name == ("left", "right")[x.camera] for x in d.detections)
    assert np.all(np.isfinite([x.observations for x in d.detections]))
    with pytest.raises(BoardError, match="share frame number 1: a corners cache of several cameras"):
        read_corners_vnl(stereo_cache / "corners.vnl", BOARD, imagersizes=[(640, 480)])
    with pytest.raises(BoardError, match=r"no image in it matches SOURCE top/ \(camera 1\)"):
        read_corners_vnl(stereo_cache / "corners.vnl", BOARD, sources=["left/", "top/"], imagersizes=[(640, 480)] * 2)


def test_one_cameras_images_given_for_two_are_refused(tmp_path):
    """The same folder for every camera calibrated three cameras standing at one place, status ok; a link to it, or
    a glob that matches some of another SOURCE's files, is as much the same images."""
    (tmp_path / "cam0").mkdir()
    for f in FRAMES:
        shutil.copy(DATA / f"left{f}.jpg", tmp_path / "cam0")
    (tmp_path / "again").symlink_to(tmp_path / "cam0")
    for second in ("cam0", "again/", "cam0/left0[12].jpg"):
        p = _run("cam0", second, "--board", "9x6", "--square", "25", "--out", str(tmp_path / "o"), cwd=tmp_path)
        _one_line(p, 2, f"SOURCE {second} and SOURCE cam0: both hold ", "each camera's images are its own")
        assert not (tmp_path / "o").exists()
