"""The rig description: the shipped files, round trips, and bad input named by file and key."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from mechanical.default_rig import build_default_rig
from mechanical.maneuvers import ManeuverError, load_maneuver
from mechanical.rig import RigError, default_rig_path, load_rig
from mechanical.twin import VirtualRig


def test_shipped_files_match_the_generator(rig, tmp_path):
    built = build_default_rig()
    assert built.to_toml() == default_rig_path().read_text()
    for i, cam in enumerate(rig.cameras):
        np.testing.assert_allclose(cam.model.intrinsics()[1], built.cameras[i].model.intrinsics()[1])
        np.testing.assert_allclose(cam.model.rt_cam_ref(), built.cameras[i].model.rt_cam_ref(), atol=1e-9)


def test_default_geometry(rig):
    assert rig.eye_radius_mm == 12.0
    assert len(rig.cameras) == 3
    from mechanical.transforms import T_from_rt
    from mechanical.virtual_cameras import VirtualCameras

    cams = VirtualCameras(rig)
    for i, cam in enumerate(rig.cameras):
        assert cam.imagersize == (1280, 1024)
        # Under the eye, looking up at it: the eye centre projects near the image centre.
        assert cams.centers_mm[i][2] < -50
        down_in_image = T_from_rt(cam.model.rt_cam_ref())[:3, :3][1]  # the camera's +y axis in the rig frame
        q, depth = cams.project(i, np.array([[0.0, 0.0, 0.0], -15.0 * down_in_image, 15.0 * down_in_image]))
        assert np.all(depth > 0)
        assert np.linalg.norm(q[0] - [640, 512]) < 5
        assert 800 < q[2, 1] - q[1, 1] < 1000  # the 30 mm working volume fills most of the 1024-px height


def test_save_and_load_round_trip(rig, tmp_path):
    path = rig.save(tmp_path / "exported")
    again = load_rig(path)
    assert again.to_toml() == rig.to_toml()
    for a, b in zip(again.cameras, rig.cameras, strict=True):
        np.testing.assert_allclose(a.model.intrinsics()[1], b.model.intrinsics()[1])


def _copy_rig(tmp_path: Path) -> Path:
    d = tmp_path / "rig"
    shutil.copytree(default_rig_path().parent, d)
    return d / "rig.toml"


def _edit(path: Path, pattern: str, replacement: str) -> None:
    text = path.read_text()
    new = re.sub(pattern, replacement, text, count=1, flags=re.M)
    assert new != text
    path.write_text(new)


def test_missing_key_is_named(tmp_path):
    path = _copy_rig(tmp_path)
    _edit(path, r"^radius_mm = 12.0\n", "")
    with pytest.raises(RigError, match=r"rig\.toml: \[eye\] radius_mm: missing key"):
        load_rig(path)


def test_led_outside_the_eye_is_named(tmp_path):
    path = _copy_rig(tmp_path)
    _edit(path, r"^eye_b = .*$", "eye_b = [-18.0, -8.5, 0.0]")
    with pytest.raises(RigError, match=r"\[leds\] eye_b = .* mm from the eye centre; it must lie on the eye sphere"):
        load_rig(path)


def test_camera_model_that_does_not_parse(tmp_path):
    path = _copy_rig(tmp_path)
    (path.parent / "cameras" / "1.cameramodel").write_text("{ 'lensmodel': 'LENSMODEL_OPENCV8', 'intrin")
    with pytest.raises(RigError, match=r"\[cameras\[1\]\] model = 'cameras/1.cameramodel'.*not a valid mrcal"):
        load_rig(path)


def test_missing_camera_model_file(tmp_path):
    path = _copy_rig(tmp_path)
    (path.parent / "cameras" / "2.cameramodel").unlink()
    with pytest.raises(RigError, match=r"cameras/2.cameramodel.*no such file"):
        load_rig(path)


def test_wrong_type_and_negative_values(tmp_path):
    path = _copy_rig(tmp_path)
    _edit(path, r"^stiffness_nmm_per_rad = .*$", "stiffness_nmm_per_rad = [30.0, -1.0, 20.0]")
    with pytest.raises(RigError, match=r"\[gimbal\] stiffness_nmm_per_rad .* must be > 0"):
        load_rig(path)
    path.write_text(path.read_text().replace("stiffness_nmm_per_rad = [30.0, -1.0, 20.0]",
                                             'stiffness_nmm_per_rad = "stiff"'))
    with pytest.raises(RigError, match=r"expected three finite numbers"):
        load_rig(path)


def test_not_toml(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[eye\nradius_mm = 12")
    with pytest.raises(RigError, match=r"rig\.toml: not valid TOML"):
        load_rig(path)


def test_trajectory_leaving_the_eye_names_the_time(rig, tmp_path):
    m = tmp_path / "bad.toml"
    m.write_text("""
name = "plunge"
tool = "vitrector"
[tremor]
tip_rms_mm = 0.0
eye_rms_rad = 0.0
[[keyframes]]
t = 0.0
eye_deg = [0, 0, 0]
light_tip = [-3.0, 2.0, -6.0]
tool_tip = [0.0, 0.0, -8.0]
jaw = 0.0
[[keyframes]]
t = 2.0
eye_deg = [0, 0, 0]
light_tip = [-3.0, 2.0, -6.0]
tool_tip = [0.0, 0.0, -16.0]
jaw = 0.0
""")
    vrig = VirtualRig(rig, load_maneuver(str(m), rig.eye_radius_mm))
    # The tip crosses r = 12 mm where the minimum-jerk path from -8 to -16 mm reaches -12: half-way, t = 1.000 s.
    with pytest.raises(ManeuverError, match=r"maneuver 'plunge' at t = 1\.00[01] s: vitrector: tip .* outside the eye"):
        vrig.validate()
    with pytest.raises(ManeuverError, match=r"at t = 1\.00[01] s"):
        for _ in range(2000):
            vrig.step(1e-3)


def test_maneuver_file_errors(rig, tmp_path):
    m = tmp_path / "m.toml"
    m.write_text('tool = "forceps"\n[[keyframes]]\nt = 0.0\neye_deg = [0, 0]\n')
    with pytest.raises(ManeuverError, match=r"\[\[keyframes\]\] #0 eye_deg = \[0, 0\]: expected 3 numbers"):
        load_maneuver(str(m), 12.0)
    with pytest.raises(ManeuverError, match="neither a built-in maneuver"):
        load_maneuver("pirouette", 12.0)


@pytest.mark.parametrize("name", ["peel", "navigate"])
def test_builtin_maneuvers_stay_inside_the_eye(rig, name):
    vrig = VirtualRig(rig, load_maneuver(name, rig.eye_radius_mm, seed=4))
    vrig.validate()
    tips = []
    for _ in range(int(vrig.maneuver.duration_s * 1000)):
        s = vrig.step(1e-3)
        tips.append(s.leds["tool_tip"])
        for pose in s.instruments.values():
            np.testing.assert_allclose(pose.trocar_mm + pose.depth_mm * pose.axis, pose.tip_mm)
    tips = np.array(tips)
    assert np.all(np.linalg.norm(tips - rig.eye_center_mm, axis=1) < rig.eye_radius_mm)
    assert np.ptp(tips, axis=0).max() > 2.0  # the tool really moves


def test_tremor_is_seeded_and_in_band(rig):
    a = load_maneuver("peel", 12.0, seed=1)
    b = load_maneuver("peel", 12.0, seed=1)
    c = load_maneuver("peel", 12.0, seed=2)
    t = np.arange(0, 5.0, 1e-3)
    xa = np.array([a.sample(x).tool_tip_mm for x in t])
    xb = np.array([b.sample(x).tool_tip_mm for x in t])
    xc = np.array([c.sample(x).tool_tip_mm for x in t])
    assert np.array_equal(xa, xb)
    assert not np.array_equal(xa, xc)
    trem = xa - xc  # the scripted path cancels; what is left is two tremors
    spec = np.abs(np.fft.rfft(trem[:, 0]))
    f = np.fft.rfftfreq(len(t), 1e-3)
    assert f[np.argmax(spec)] > 5.5 and f[np.argmax(spec)] < 12.5
    assert 0.01 < np.std(trem[:, 0]) < 0.04  # two 15 µm RMS tremors: about 21 µm
