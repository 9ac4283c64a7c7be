"""Independent references: OpenCV's calibrateCamera on the real stereo images, and mrcal-calibrate-cameras."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.boards import Board, Detection, DetectionSet, detect_views, write_corners_vnl
from calibration.report import make_report
from calibration.solve import calibrate

# OpenCV's sample stereo views, copied into tests/data (they must run in every checkout: no skip)
DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-stereo-chessboard"
BOARD = Board(9, 6, 25.0)


def _opencv_corners(side: str) -> DetectionSet:
    """OpenCV's sample pipeline: findChessboardCorners, then cornerSubPix in an 11x11 window."""
    import cv2

    out = DetectionSet(BOARD)
    for k, path in enumerate(sorted(DATA.glob(f"{side}*.jpg"))):
        g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(g, (9, 6))
        assert ok, path
        c = cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
        obs = np.concatenate([c.reshape(6, 9, 2), np.ones((6, 9, 1))], axis=-1)
        out.detections.append(Detection(str(path), 0, k, (g.shape[1], g.shape[0]), obs))
    return out


def _opencv_rms(d: DetectionSet) -> float:
    import cv2

    obj = [BOARD.points_mm().reshape(-1, 3).astype(np.float32)] * len(d.detections)
    img = [x.observations[..., :2].reshape(-1, 2).astype(np.float32) for x in d.detections]
    return float(cv2.calibrateCamera(obj, img, d.detections[0].imagersize, None, None)[0])


@pytest.mark.parametrize(("side", "published"), [("left", 0.41), ("right", 0.46)])
def test_real_images_at_least_as_good_as_opencv_with_uncertainty(side, published):
    theirs = _opencv_corners(side)
    rms_cv = _opencv_rms(theirs)
    assert abs(rms_cv - published) < 0.005, rms_cv  # OpenCV's number reproduced on its own corners
    # mrcal on exactly OpenCV's corners, same 5-term model, no corner rejected: at least as good.
    same = calibrate(theirs, lensmodel="LENSMODEL_OPENCV5", min_views=5)
    assert same.rms_px[0] <= rms_cv + 1e-3, (same.rms_px, rms_cv)
    # Our detector and solve on the same views: better, and with the uncertainty OpenCV cannot give.
    ours = calibrate(detect_views([str(DATA / f"{side}*.jpg")], BOARD), lensmodel="LENSMODEL_OPENCV5", min_views=5)
    assert ours.rms_px[0] < rms_cv
    report = make_report(ours)
    cam = report.cameras[0]
    assert 0 < cam.fx_stdev < 5 and 0 < cam.cx_stdev < 5
    assert 0 < cam.uncertainty_image_px["median"] < 1.0


def test_mrcal_calibrate_cameras_on_our_corners_agrees(tmp_path, synthetic, cal_03):
    """mrcal's own tool on our corners.vnl: the same models within a small share of their uncertainty."""
    import mrcal

    tool = Path(sys.executable).parent / "mrcal-calibrate-cameras"
    if not tool.exists():
        tool = shutil.which("mrcal-calibrate-cameras")
    assert tool, "mrcal-calibrate-cameras is installed with the mrcal package"
    d = synthetic.detections(0.3, seed=2)
    write_corners_vnl(tmp_path / "corners.vnl", d)
    p = subprocess.run([sys.executable, str(tool), "--corners-cache", "corners.vnl", "--corners-cache-has-weights",
                        "--lensmodel", "LENSMODEL_OPENCV8", "--focal", "3300", "--object-spacing", "2.5",
                        "--object-width-n", "11", "--object-height-n", "8", "--imagersize", "1280", "1024",
                        "--outdir", str(tmp_path), "cam0/*.png", "cam1/*.png", "cam2/*.png"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    report = make_report(cal_03)
    for c in range(3):
        theirs = mrcal.cameramodel(str(tmp_path / f"camera-{c}.cameramodel"))
        a, b = theirs.intrinsics()[1][:4], cal_03.models[c].intrinsics()[1][:4]
        cam = report.cameras[c]
        sd = np.array([cam.fx_stdev, cam.fy_stdev, cam.cx_stdev, cam.cy_stdev])
        assert np.all(np.abs(a - b) < 0.2 * sd), (a - b, sd)
        pa = mrcal.invert_rt(theirs.rt_cam_ref())[3:]
        pb = mrcal.invert_rt(cal_03.models[c].rt_cam_ref())[3:]
        assert np.linalg.norm(pa - pb) < 0.01, (pa, pb)
