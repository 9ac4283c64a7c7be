"""``ocusim record --camera SRC`` (and ``ocusim run --camera``, which opens its sources the same way) names why a source
did not open, in one line: a folder of images (OpenCV reads a numbered sequence through a pattern: the line gives the
one that opens this folder's images), a file that does not exist, a numbered sequence with no first image (FFmpeg's
own log line, which came above the error, is not printed)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _record(tmp_path: Path, *cameras: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ocusim", "record", "--out", str(tmp_path / "x.mcap"),
                           *[a for c in cameras for a in ("--camera", c)], "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.fixture
def folder(tmp_path) -> Path:
    import cv2

    d = tmp_path / "cam0"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"frame_{i:04d}.png"), np.full((48, 64), 10 * i, np.uint8))
    return d


def test_a_folder_of_images_is_named_with_the_pattern_that_opens_it(folder, tmp_path):
    import cv2

    p = _record(tmp_path, str(folder), str(folder), str(folder))
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    line = p.stderr.strip()
    pattern = str(folder / "frame_%04d.png")
    assert line == (f"ocusim: error: camera source {str(folder)!r}: cannot be opened: a folder (3 images); OpenCV "
                    f"reads numbered images as a sequence named by a pattern, e.g. {pattern!r}"), line
    cap = cv2.VideoCapture(pattern)  # what the line says works does
    try:
        assert cap.isOpened() and cap.read()[0]
    finally:
        cap.release()
    assert not (tmp_path / "x.mcap").exists()


def test_a_missing_file_and_an_empty_sequence_are_one_line_each(tmp_path):
    p = _record(tmp_path, str(tmp_path / "nowhere.avi"), "98", "99")
    assert p.returncode == 1 and p.stderr == (f"ocusim: error: camera source {str(tmp_path / 'nowhere.avi')!r}: "
                                              "cannot be opened: no such file (a device number, a video file or a "
                                              "numbered image sequence such as DIR/%06d.png)\n"), p.stderr
    empty = str(tmp_path / "img%04d.png")
    p = _record(tmp_path, empty, "98", "99")
    assert p.returncode == 1 and p.stderr == (f"ocusim: error: camera source {empty!r}: cannot be opened: no image "
                                              "of that numbered sequence (OpenCV looks for the first among numbers "
                                              "0 to 4)\n"), p.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_a_file_that_is_no_video_is_named_so_even_with_a_percent_in_its_name(tmp_path):
    """The review's case: a file named like ``clip%20.mp4`` that OpenCV cannot decode was said to be a numbered
    sequence with no first image."""
    bad = tmp_path / "clip%20.mp4"
    bad.write_bytes(b"not a video at all\n" * 64)
    p = _record(tmp_path, str(bad), "98", "99")
    assert p.returncode == 1 and p.stderr == (f"ocusim: error: camera source {str(bad)!r}: cannot be opened: OpenCV "
                                              "cannot read it as a video\n"), p.stderr
