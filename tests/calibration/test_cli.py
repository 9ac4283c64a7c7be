"""``ocusim calibrate`` as a user runs it: instant help, one-line errors, and the demo's outputs."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

CMD = [sys.executable, "-m", "ocusim", "calibrate"]


def test_help_is_instant_and_complete():
    t = time.perf_counter()
    p = subprocess.run([*CMD, "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "--register" in p.stdout and "corners.vnl" in p.stdout
    assert time.perf_counter() - t < 5


@pytest.mark.parametrize(("args", "message", "code"), [
    (["nowhere/"], "the board is needed", 2),  # usage: exit 2, as the epilog says
    (["nowhere/", "--board", "9x6", "--square", "25"], "nowhere/: no such folder", 1),
    (["--board", "9x6", "--square", "25", "x/", "--lensmodel", "LENSMODEL_NOPE"], "lens model LENSMODEL_NOPE", 2),
])
def test_errors_are_one_line(tmp_path, args, message, code):
    p = subprocess.run([*CMD, *args, "--out", str(tmp_path), "--quiet"], capture_output=True, text=True, timeout=120)
    assert p.returncode == code and message in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_corners_cache_run_writes_models_report_plots(tmp_path, synthetic):
    """The synthetic set of the built-in rig with --rig: the rig's figures are computed (eye centre from the rig
    file's camera 0 pose, as the set was rendered), and their eye centre is the rig's."""
    import mrcal

    from calibration.boards import write_corners_vnl
    from mechanical.rig import default_rig, default_rig_path

    write_corners_vnl(tmp_path / "corners.vnl", synthetic.detections(0.3, seed=2))
    out = tmp_path / "out"
    p = subprocess.run([*CMD, "cam0/*.png", "cam1/*.png", "cam2/*.png", "--corners-cache", "corners.vnl",
                        "--imagersize", "1280", "1024", "--board", "11x8", "--square", "2.5", "--out", str(out),
                        "--rig", str(default_rig_path()), "--json", "--quiet"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert len(rep["cameras"]) == 3 and rep["frame"] == "camera 0" and "--corners-cache" in rep["command"]
    rig = default_rig()
    centre = mrcal.transform_point_rt(rig.cameras[0].model.rt_cam_ref(), rig.eye_center_mm)
    assert np.linalg.norm(np.array(rep["eye_center_mm"]) - centre) < 1e-9
    assert "camera 0's pose in the rig" in rep["eye_center_from"]
    assert len(rep["triangulation"]) == 3 and all(c["uncertainty_volume_px"]["median"] > 0 for c in rep["cameras"])
    for c in range(3):
        assert (out / "cameras" / f"{c}.cameramodel").read_text().count("made by: ocusim") == 1
        assert (out / f"residuals-{c}.png").stat().st_size > 1000
        assert (out / f"uncertainty-{c}.png").stat().st_size > 1000
    assert "triangulation at the eye centre" in (out / "report.txt").read_text()


def test_a_register_stream_that_is_no_sweep_is_named_in_its_error(tmp_path, synthetic):
    """A recorded stream of the peel maneuver (the eye barely turns) as --register: the line names the file, which
    it did not ("only 0 LED positions lie on a sphere ...", "the two equator LEDs at rest could not be told
    apart")."""
    from pathlib import Path

    from calibration.boards import write_corners_vnl

    write_corners_vnl(tmp_path / "corners.vnl", synthetic.detections(0.3, seed=2))
    stream = Path(__file__).resolve().parents[1] / "data" / "peel_short.mcap"
    p = subprocess.run([*CMD, "cam0/*.png", "cam1/*.png", "cam2/*.png", "--corners-cache", "corners.vnl",
                        "--imagersize", "1280", "1024", "--board", "11x8", "--square", "2.5", "--out",
                        str(tmp_path / "out"), "--register", str(stream), "--quiet"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert f"error: --register {stream}: " in p.stderr and "this failed run's report is in" in p.stderr
