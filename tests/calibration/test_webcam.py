"""``ocusim calibrate`` on real webcam images (OpenCV's stereo sample: 13 views a camera, 640x480, a 9x6 board; the
square size is unknown, 25 mm is assumed: it only scales lengths), alone and as a stereo pair.

The references are independent of ocusim: OpenCV's calibrateCamera and stereoCalibrate on the solve's own inlier
corners (read back from the written .cameramodel's optimisation inputs), and mrcal's own unprojection and uncertainty
on the written model for where the map must say it has no value.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from calibration.boards import Board, DetectionSet, detect_views, write_corners_vnl

# OpenCV's sample stereo views, copied into tests/data (they must run in every checkout: no skip)
DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-stereo-chessboard"
BOARD = Board(9, 6, 25.0)
CMD = [sys.executable, "-W", "error", "-W", "ignore:'pipes' is deprecated:DeprecationWarning", "-m", "ocusim",
       "calibrate"]
# Our RMS against OpenCV's on the same inlier corners: ours is a little higher (mrcal fits the corners weighted by
# their contrast and regularises the distortion; OpenCV minimises the unweighted RMS itself); measured 0.5 % (one
# camera) and 1.1 % (the pair, against stereoCalibrate).
RMS_TOLERANCE = 0.02
SPLINED = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg={fov}"

assert DATA.is_dir(), f"the real stereo images are missing from {DATA}"


@pytest.fixture(scope="module")
def corners(tmp_path_factory) -> tuple[Path, DetectionSet]:
    """Both cameras' corners, found once and cached as corners.vnl (the runs read it with --corners-cache)."""
    d = detect_views([str(DATA / "left*.jpg"), str(DATA / "right*.jpg")], BOARD)
    return write_corners_vnl(tmp_path_factory.mktemp("corners") / "corners.vnl", d), d


def _calibrate(out: Path, cache: Path, sides: list[str], *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *(str(DATA / f"{s}*.jpg") for s in sides), "--corners-cache", str(cache),
                           "--board", "9x6", "--square", "25", "--out", str(out), "--quiet", *extra],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def single(tmp_path_factory, corners) -> Path:
    """The left camera alone, written into an empty folder."""
    out = tmp_path_factory.mktemp("single")
    p = _calibrate(out, corners[0], ["left"])
    assert p.returncode == 0, p.stderr
    assert "Warning" not in p.stderr
    return out


@pytest.fixture(scope="module")
def stereo(tmp_path_factory, corners) -> Path:
    out = tmp_path_factory.mktemp("stereo") / "new"
    p = _calibrate(out, corners[0], ["left", "right"])
    assert p.returncode == 0, p.stderr
    assert "Warning" not in p.stderr
    return out


def _strict_json(path: Path):
    def refuse(name):
        raise AssertionError(f"{path}: {name} in the JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def _walk_finite(value, where: str) -> int:
    """Assert every number in ``value`` is finite; return how many numbers there are."""
    if isinstance(value, dict):
        return sum(_walk_finite(v, f"{where}.{k}") for k, v in value.items())
    if isinstance(value, list):
        return sum(_walk_finite(v, f"{where}[{i}]") for i, v in enumerate(value))
    if isinstance(value, float):
        assert math.isfinite(value), where
        return 1
    return 0


def _inliers(model, camera: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(frame, mask (6, 9), corners (6, 9, 2)) of each view of ``camera`` in the written model's solve."""
    inputs = model.optimization_inputs()
    obs = inputs["observations_board"]
    ifc = inputs["indices_frame_camintrinsics_camextrinsics"]
    return [(int(ifc[k, 0]), obs[k, ..., 2] > 0, obs[k, ..., :2]) for k in np.flatnonzero(ifc[:, 1] == camera)]


@pytest.mark.parametrize("run", ["single", "stereo"])
def test_report_has_no_nan_and_says_what_needs_a_rig(run, request):
    out = request.getfixturevalue(run)
    n = 1 if run == "single" else 2
    rep = _strict_json(out / "report.json")
    assert _walk_finite(rep, "report") > 20  # the walk reached the figures
    text = (out / "report.txt").read_text()
    assert not re.search(r"\b(nan|inf)\b", text, re.IGNORECASE), text
    assert len(rep["cameras"]) == n and rep["eye_center_mm"] is None and rep["triangulation"] == []
    assert all(c["uncertainty_volume_px"] is None for c in rep["cameras"])
    assert "tracking volume" not in text.replace("not computed: the projection uncertainty over the tracking volume",
                                                 "")
    assert "not computed: the projection uncertainty over the tracking volume and the triangulation uncertainty at " \
           "the eye centre: no rig" in text
    for c in rep["cameras"]:
        u = c["uncertainty_image_px"]
        assert 0 < u["median"] <= u["max"] < 1.0
        assert abs(u["available_share"] + sum(u["unavailable"].values()) - 1) < 1e-9
        # The boards of this set stay in the middle of the image (corners seen between x 151 and 604 px): a good
        # share of it has no board, and the report says so rather than quoting mrcal's extrapolation there.
        assert 0.2 < u["unavailable"]["too few observations"] < 0.8
        assert f"{100 * u['unavailable']['too few observations']:.1f} % (too few observations" in text


def _pixels_at(png: np.ndarray, q: np.ndarray, image_w: int) -> np.ndarray:
    """The PNG's colours at image pixels ``q`` (..., 2) (the plot: 800 px wide, the image under a 40 px header)."""
    s = png.shape[1] / image_w
    u = np.clip(np.rint((q[..., 0] + 0.5) * s - 0.5).astype(int), 0, png.shape[1] - 1)
    v = np.rint((q[..., 1] + 0.5) * s - 0.5).astype(int) + 40
    return png[v, u].astype(int)


def _grey(c: np.ndarray) -> np.ndarray:
    return (c[..., 0] == c[..., 1]) & (c[..., 1] == c[..., 2])


def _check_map(out: Path, camera: int) -> tuple[np.ndarray, np.ndarray]:
    """The uncertainty map of ``camera``: colour wherever corners were seen, grey at the image corners (no board
    near them), and not one flat colour. Returns the grid and the PNG."""
    import cv2
    import mrcal

    rep = _strict_json(out / "report.json")
    model = mrcal.cameramodel(str(out / "cameras" / f"{camera}.cameramodel"))
    W, H = (int(x) for x in model.imagersize())
    png = cv2.imread(str(out / f"uncertainty-{camera}.png"))
    nx, ny = rep["cameras"][camera]["uncertainty_image_px"]["grid"]
    q = mrcal.sample_imager(nx, ny, W, H)
    seen = np.concatenate([c[m] for _, m, c in _inliers(model, camera)])
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], float)
    assert np.min(np.linalg.norm(seen[None] - corners[:, None], axis=-1)) > 60  # no board near the image corners
    assert np.all(_grey(_pixels_at(png, corners, W)))
    # At the grid point nearest each observed corner: colour (mrcal's value there, not a hatch).
    j = np.rint(seen[:, 0] / (W - 1) * (nx - 1)).astype(int)
    i = np.rint(seen[:, 1] / (H - 1) * (ny - 1)).astype(int)
    at = _pixels_at(png, q[i, j], W)
    assert not np.any(_grey(at)), np.unique(at[_grey(at)], axis=0)
    # Not one flat colour: the colours of the valid region run across most of the colour map.
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(1, -1), cv2.COLORMAP_VIRIDIS)[0].astype(int)
    image = png[40:40 + int(round(H * png.shape[1] / W))].reshape(-1, 3).astype(int)
    coloured = image[~_grey(image)]
    levels = np.unique(np.argmin(np.abs(coloured[::7, None, :] - lut[None]).sum(-1), axis=1))
    assert levels.max() - levels.min() > 150 and len(levels) > 40, levels
    return q, png


@pytest.mark.parametrize(("run", "camera"), [("single", 0), ("stereo", 0), ("stereo", 1)])
def test_uncertainty_map_shows_values_where_boards_were_and_hatches_the_rest(run, camera, request):
    _check_map(request.getfixturevalue(run), camera)


def test_single_camera_rms_matches_opencv_calibrate_camera(single):
    import cv2
    import mrcal

    rep = _strict_json(single / "report.json")
    model = mrcal.cameramodel(str(single / "cameras" / "0.cameramodel"))
    views = _inliers(model, 0)
    obj = [BOARD.points_mm()[m].astype(np.float32) for _, m, _ in views]
    img = [c[m].astype(np.float32) for _, m, c in views]
    assert model.intrinsics()[0] == "LENSMODEL_OPENCV8"  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's rational model
    rms_cv = cv2.calibrateCamera(obj, img, (640, 480), None, None, flags=cv2.CALIB_RATIONAL_MODEL)[0]
    ours = rep["cameras"][0]["rms_px"]
    assert abs(ours / rms_cv - 1) < RMS_TOLERANCE, (ours, rms_cv)


def test_stereo_rms_and_baseline_match_opencv_stereo_calibrate(stereo):
    """stereoCalibrate on the corners both cameras kept, intrinsics free (seeded by calibrateCamera): the joint RMS
    within the tolerance, and its baseline within 3 sigma of ours."""
    import cv2
    import mrcal

    rep = _strict_json(stereo / "report.json")
    models = [mrcal.cameramodel(str(stereo / "cameras" / f"{c}.cameramodel")) for c in range(2)]
    left = {f: (m, c) for f, m, c in _inliers(models[0], 0)}
    right = {f: (m, c) for f, m, c in _inliers(models[0], 1)}
    obj, q0, q1 = [], [], []
    for f in sorted(set(left) & set(right)):
        both = left[f][0] & right[f][0]
        obj.append(BOARD.points_mm()[both].astype(np.float32))
        q0.append(left[f][1][both].astype(np.float32))
        q1.append(right[f][1][both].astype(np.float32))
    assert len(obj) == 13
    flags = cv2.CALIB_RATIONAL_MODEL
    _, K0, d0, _, _ = cv2.calibrateCamera(obj, q0, (640, 480), None, None, flags=flags)
    _, K1, d1, _, _ = cv2.calibrateCamera(obj, q1, (640, 480), None, None, flags=flags)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-9)
    rms_cv, *_, T, _, _ = cv2.stereoCalibrate(obj, q0, q1, K0, d0, K1, d1, (640, 480),
                                             flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
    n = [sum(int(m.sum()) for _, m, _ in _inliers(models[0], c)) for c in range(2)]
    r = [c["rms_px"] for c in rep["cameras"]]
    ours = math.sqrt((n[0] * r[0] ** 2 + n[1] * r[1] ** 2) / sum(n))
    assert abs(ours / rms_cv - 1) < RMS_TOLERANCE, (ours, rms_cv)
    cam1 = rep["cameras"][1]
    baseline = np.linalg.norm(cam1["position_mm"])
    sd = np.linalg.norm(cam1["position_stdev_mm"])
    assert abs(baseline - np.linalg.norm(T)) < 3 * sd, (baseline, np.linalg.norm(T), sd)


def test_splined_model_too_narrow_for_the_image_is_refused_with_the_fov_to_use(corners):
    from calibration.solve import CalibrationError, calibrate

    left = DetectionSet(BOARD, [d for d in corners[1].detections if d.camera == 0])
    with pytest.raises(CalibrationError, match=r"fov_x_deg=30 does not cover camera 0's image, which spans about "
                                               r"7\d degrees .* use fov_x_deg=80 or more"):
        calibrate(left, lensmodel=SPLINED.format(fov=30))


@pytest.mark.parametrize("lensmodel", ["LENSMODEL_OPENCV12", SPLINED.format(fov=80)])
def test_map_marks_where_mrcal_cannot_unproject_and_warns_nothing(tmp_path, corners, lensmodel):
    """Away from the data, a rich lean model (OPENCV12) and a splined model wide enough for the image both fold over,
    and mrcal cannot unproject there (its uncertainty is NaN; the old report printed "median nan"): those cells are
    named in the report, dark-hatched in the map, and no warning escapes."""
    import cv2
    import mrcal

    from calibration.report import make_report, write_report
    from calibration.solve import calibrate

    left = DetectionSet(BOARD, [d for d in corners[1].detections if d.camera == 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = calibrate(left, lensmodel=lensmodel)
        report = make_report(cal, out_dir=tmp_path)
        write_report(report, tmp_path)
    u = report.cameras[0].uncertainty_image_px
    nx, ny = u["grid"]
    model = cal.models[0]
    q = mrcal.sample_imager(nx, ny, 640, 480)
    # mrcal's own verdict, cell by cell: the ray of the pixel at the map's distance, and its uncertainty.
    v = mrcal.unproject(q, *model.intrinsics(), normalize=True)
    unc = mrcal.projection_uncertainty(v * u["distance_mm"], model=model, what="worstdirection-stdev")
    none = ~np.isfinite(unc)
    assert 0 < none.sum() < 0.05 * none.size
    gone = u["unavailable"]["unprojectable"] + u["unavailable"]["no value from mrcal"]
    assert gone * none.size >= none.sum() - 1e-9
    assert "unprojectable" in report.to_text()
    png = cv2.imread(str(tmp_path / "uncertainty-0.png"))
    c = _pixels_at(png, q[none], 640)
    assert np.all(_grey(c)) and np.all(c[:, 0] <= 175), c  # the dark cross-hatch of "no uncertainty"
    rep = _strict_json(tmp_path / "report.json")
    _walk_finite(rep, "report")


@pytest.mark.parametrize(("out", "message"), [
    ("/proc/x", "--out /proc/x: cannot create the folder"),
    ("{tmp}/somefile.txt/sub", "--out {tmp}/somefile.txt/sub: cannot create the folder (Not a directory)"),
    ("{tmp}/full", "--out {tmp}/full: holds keep.txt, which ocusim calibrate does not write there; give a new or "
                   "empty folder"),
    ("{tmp}/somefile.txt", "--out {tmp}/somefile.txt: exists and is not a folder"),
])
def test_bad_out_is_one_line_before_any_work(tmp_path, out, message):
    (tmp_path / "somefile.txt").write_text("x\n")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("keep\n")
    out = out.format(tmp=tmp_path)
    p = subprocess.run([*CMD, str(DATA / "left*.jpg"), "--board", "9x6", "--square", "25", "--out", out, "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert message.format(tmp=tmp_path) in p.stderr and "Traceback" not in p.stderr
    assert (tmp_path / "full" / "keep.txt").read_text() == "keep\n" and sorted(x.name for x in (tmp_path / "full")
                                                                              .iterdir()) == ["keep.txt"]
