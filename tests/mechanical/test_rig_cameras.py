"""The rig's cameras as the loader and ``ocusim rig check`` judge them: usable intrinsics, a place within a metre, a
name and a model file each, and at least two of them seeing the eye at rest (checked against mrcal's own projection).
"""

from __future__ import annotations

import contextlib
import io
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import mrcal
import numpy as np
import pytest

from mechanical.rig import RigError, default_rig_path, load_rig, parse_rig
from ocusim.cli import main


def _copy_rig(tmp_path: Path) -> Path:
    d = tmp_path / "rig"
    shutil.copytree(default_rig_path().parent, d)
    return d / "rig.toml"


def _number(x: float) -> str:
    return "1e999" if x == math.inf else "-1e999" if x == -math.inf else repr(float(x))


def _write_model(path: Path, intrinsics, rt_cam_rig, imagersize=(1280, 1024), lensmodel="LENSMODEL_OPENCV8") -> None:
    """A .cameramodel as text (mrcal's own writer cannot write an infinite value; its reader takes 1e999 as one)."""
    path.write_text(f"{{'lensmodel': '{lensmodel}', 'intrinsics': [{', '.join(_number(x) for x in intrinsics)}], "
                    f"'rt_cam_ref': [{', '.join(_number(x) for x in rt_cam_rig)}], "
                    f"'imagersize': [{imagersize[0]}, {imagersize[1]}]}}\n")


def _model(path: Path):
    return mrcal.cameramodel(str(path))


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``ocusim ARGV`` in this process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --- intrinsics (defect 5) ----------------------------------------------------------------------------------------

# index into the intrinsics (fx, fy, cx, cy, distortion...), the value, and the words of the refusal
BAD_INTRINSICS = [
    (0, 0.0, "(fx) = 0: a focal length must be > 0"),
    (1, -3306.0, "(fy) = -3306: a focal length must be > 0"),
    (0, math.inf, "(fx) = inf: expected a finite number"),
    (2, 1280.0, "(cx) = 1280: the principal point must lie in the 1280x1024 image"),
    (3, -10.0, "(cy) = -10: the principal point must lie in the 1280x1024 image"),
    (5, -math.inf, "(distortion 1) = -inf: expected a finite number"),
]


@pytest.mark.parametrize(("k", "value", "words"), BAD_INTRINSICS, ids=[w.split(":")[0] for _, _, w in BAD_INTRINSICS])
def test_unusable_intrinsics_are_refused_on_load(tmp_path, k, value, words):
    path = _copy_rig(tmp_path)
    model_path = path.parent / "cameras" / "1.cameramodel"
    model = _model(model_path)
    intrinsics = model.intrinsics()[1].copy()
    intrinsics[k] = value
    _write_model(model_path, intrinsics, model.rt_cam_ref())
    assert _model(model_path).intrinsics()[1][k] == value  # mrcal reads the file as written: the value is the file's
    with pytest.raises(RigError) as err:
        load_rig(path)
    message = str(err.value)
    assert f"{path}: [cameras[1]] model = 'cameras/1.cameramodel': intrinsics[{k}] {words}" in message, message
    assert "\n" not in message


def test_zero_focal_length_fails_check_and_demo_in_one_line(tmp_path):
    """The reviewer's f0.toml: ``rig check`` said ok and ``demo --rig`` died in the tracker's unprojection."""
    path = _copy_rig(tmp_path)
    model_path = path.parent / "cameras" / "0.cameramodel"
    model = _model(model_path)
    _write_model(model_path, [0, 0, 640, 512, *[0] * 8], model.rt_cam_ref())
    code, _, err = run_cli(["rig", "check", str(path)])
    assert code == 1 and "[cameras[0]]" in _one_error_line(err) and "(fx) = 0" in err
    code, _, err = run_cli(["demo", "--rig", str(path), "--duration", "0.1", "--no-render", "--quiet",
                            "--out", str(tmp_path / "d")])
    assert code == 1 and "(fx) = 0" in _one_error_line(err) and str(path) in err


# --- where the cameras are, their names and files (defect 11) -----------------------------------------------------

def _move_camera_back(model_path: Path, distance_mm: float) -> np.ndarray:
    """Slide the camera back along its optical axis until its centre is ``distance_mm`` from the eye (it still looks
    at it); return the centre (3,) mrcal gives for the written model."""
    model = _model(model_path)
    rt = model.rt_cam_ref().copy()
    rt[3:] *= distance_mm / np.linalg.norm(rt[3:])  # the built-in cameras look at the origin: t is along the axis
    _write_model(model_path, model.intrinsics()[1], rt)
    return mrcal.invert_rt(_model(model_path).rt_cam_ref())[3:]


def test_camera_beyond_a_metre_is_refused(tmp_path):
    path = _copy_rig(tmp_path)
    model_path = path.parent / "cameras" / "0.cameramodel"
    centre = _move_camera_back(model_path, 900.0)
    assert np.all(np.abs(centre) <= 1000) and load_rig(path).cameras[0].model_path == "cameras/0.cameramodel"
    centre = _move_camera_back(model_path, 5000.0)
    assert np.max(np.abs(centre)) > 1000
    with pytest.raises(RigError, match=r"\[cameras\[0\]\] model = 'cameras/0.cameramodel': its rt_cam_ref puts the "
                                       r"camera at .* mm in the rig frame, out of range: each coordinate must be in "
                                       r"\[-1000, 1000\] mm") as err:
        load_rig(path)
    assert f"{round(float(centre[2]), 3)}" in str(err.value)  # the centre mrcal computes, not one of ours


def test_two_cameras_with_one_name_are_refused(tmp_path):
    path = _copy_rig(tmp_path)
    text = path.read_text()
    path.write_text(text.replace('name = "cam1"', 'name = "cam0"'))
    with pytest.raises(RigError, match=r"\[cameras\[1\]\] name = 'cam0': cameras\[0\] has that name already"):
        load_rig(path)
    # a default name (cam<i>, no name key) counts as much
    path.write_text(text.replace('name = "cam1"\n', "").replace('name = "cam0"', 'name = "cam1"'))
    with pytest.raises(RigError, match=r"\[cameras\[1\]\] name = 'cam1' \(no name key: the default\): cameras\[0\]"):
        load_rig(path)


@pytest.mark.parametrize("how", ["same path", "same file by another path", "a copy"])
def test_one_model_for_two_cameras_is_refused(tmp_path, how):
    """One model is one pose: two cameras at one place have no baseline (refused, not warned: nothing tracks)."""
    path = _copy_rig(tmp_path)
    cameras = path.parent / "cameras"
    if how == "a copy":
        shutil.copy(cameras / "0.cameramodel", cameras / "1.cameramodel")
        match = r"\[cameras\[1\]\] model = 'cameras/1.cameramodel': the camera sits 0.000 mm from cameras\[0\]"
    else:
        rel = "cameras/0.cameramodel" if how == "same path" else "./cameras/../cameras/0.cameramodel"
        path.write_text(path.read_text().replace('"cameras/1.cameramodel"', f'"{rel}"'))
        match = rf"\[cameras\[1\]\] model = '{rel}': cameras\[0\] uses that model file too"
    with pytest.raises(RigError, match=match):
        load_rig(path)


def test_one_attachment_for_two_cameras_is_refused(rig):
    """A stream's rig.toml naming one attached model twice."""
    texts = rig.camera_model_texts()
    toml = rig.to_toml().replace('"cameras/2.cameramodel"', '"cameras/1.cameramodel"')
    with pytest.raises(RigError, match=r"\[cameras\[2\]\] model = 'cameras/1.cameramodel': cameras\[1\] uses"):
        parse_rig(toml, Path("stream.mcap#rig.toml"), model_texts=texts)


# --- what the cameras see (defect 11) -----------------------------------------------------------------------------

def _mrcal_pixel(model, p_rig: np.ndarray) -> tuple[np.ndarray, float]:
    """mrcal's own projection of a rig point through a model: pixel (2,) and depth, mm."""
    p_cam = mrcal.transform_point_rt(model.rt_cam_ref(), p_rig)
    return mrcal.project(p_cam, *model.intrinsics()), float(p_cam[2])


def _inside(model, q: np.ndarray, depth: float) -> bool:
    w, h = model.imagersize()
    return depth > 0 and -0.5 <= q[0] <= w - 0.5 and -0.5 <= q[1] <= h - 0.5


def test_views_of_the_built_in_rig_are_mrcal_projections(rig):
    from mechanical.rig import camera_views, view_problems

    views = camera_views(rig)
    assert [v.name for v in views] == ["cam0", "cam1", "cam2"] and view_problems(rig, views) == []
    for cam, view in zip(rig.cameras, views, strict=True):
        for name, p in (("eye_center", rig.eye_center_mm), ("eye_a", rig.leds["eye_a"]), ("eye_b", rig.leds["eye_b"])):
            q, depth = _mrcal_pixel(cam.model, p)
            got = view.points[name]
            np.testing.assert_allclose(got.q, q, atol=1e-9)
            assert got.in_front and got.in_image and _inside(cam.model, q, depth)


def test_led_emission_cone_agrees_with_the_occlusion_model(rig):
    """LEDs tilted to point up, away from the cameras below: outside every camera's cone, as the twin's occlusion
    says at rest (the eye frame equal to the rig frame, no instruments)."""
    from dataclasses import replace

    from mechanical.occlusion import occlusion_reason
    from mechanical.rig import camera_views

    up = replace(rig, led_tilt_rad=-1.0)
    for tilted in (rig, up):
        rest = SimpleNamespace(leds=tilted.leds, T_rig_eye=np.eye(4), instruments={})
        for cam, view in zip(tilted.cameras, camera_views(tilted), strict=True):
            centre = mrcal.invert_rt(cam.model.rt_cam_ref())[3:]
            for name in ("eye_a", "eye_b"):
                assert view.points[name].in_cone == (occlusion_reason(tilted, rest, name, centre) != "emission cone")
    assert not any(v.points["eye_a"].in_cone for v in camera_views(up))


def _rig_relative_to_camera_0(tmp_path: Path) -> Path:
    """The built-in rig with its extrinsics re-expressed relative to camera 0, as an unregistered calibration writes
    them (the reviewer's real2.toml): the eye centre lands on camera 0's own centre, off the other views."""
    path = _copy_rig(tmp_path)
    cameras = path.parent / "cameras"
    models = [_model(cameras / f"{c}.cameramodel") for c in range(3)]
    rt_rig_cam0 = mrcal.invert_rt(models[0].rt_cam_ref())
    for c, m in enumerate(models):
        _write_model(cameras / f"{c}.cameramodel", m.intrinsics()[1], mrcal.compose_rt(m.rt_cam_ref(), rt_rig_cam0))
    return path


def test_rig_whose_cameras_miss_the_eye_is_refused(tmp_path):
    path = _rig_relative_to_camera_0(tmp_path)
    models = [_model(path.parent / "cameras" / f"{c}.cameramodel") for c in range(3)]
    seen = [_inside(m, *_mrcal_pixel(m, np.zeros(3))) for m in models]
    assert seen == [False, False, False]  # by mrcal: no camera has the eye centre in its image
    with pytest.raises(RigError) as err:
        load_rig(path)
    message = str(err.value)
    assert message.startswith(f"{path}: 0 of 3 cameras see the eye centre") and "\n" not in message
    assert all(f"cam{c} [cameras[{c}]]" in message for c in range(3))

    code, out, err = run_cli(["rig", "check", str(path)])
    lines = err.splitlines()
    assert code == 1 and len(lines) == 3 and "Traceback" not in err
    for c, line in enumerate(lines):
        assert line.startswith(f"ocusim: error: {path}: camera cam{c} ([cameras[{c}]]") and "0 of 3 cameras" in line
    assert "cam0: eye centre not in front of the camera (z = 0.0 mm" in out
    code, _, err = run_cli(["demo", "--rig", str(path), "--duration", "0.1", "--no-render", "--quiet",
                            "--out", str(tmp_path / "d")])
    assert code == 1 and "0 of 3 cameras see the eye centre" in _one_error_line(err)


def test_one_blind_camera_is_reported_and_the_rig_still_loads(tmp_path):
    """Camera 0 turned to face away (the eye behind it): two cameras still see the eye, which tracking needs."""
    path = _copy_rig(tmp_path)
    model_path = path.parent / "cameras" / "0.cameramodel"
    model = _model(model_path)
    rt = model.rt_cam_ref().copy()
    rt[5] = -rt[5]
    _write_model(model_path, model.intrinsics()[1], rt)
    q, depth = _mrcal_pixel(_model(model_path), np.zeros(3))
    assert depth < 0  # mrcal puts the eye centre behind it
    assert len(load_rig(path).cameras) == 3
    code, out, err = run_cli(["rig", "check", str(path)])
    assert code == 0 and err == "" and out.startswith(f"{path}: ok:") and "2 of 3 cameras see the eye centre" in out
    assert f"cam0: eye centre not in front of the camera (z = {depth:.1f} mm" in out
    for c in (1, 2):
        m = _model(path.parent / "cameras" / f"{c}.cameramodel")
        q, depth = _mrcal_pixel(m, np.zeros(3))
        assert f"cam{c}: eye centre at ({q[0]:.1f}, {q[1]:.1f}) px, z = {depth:.1f} mm;" in out
