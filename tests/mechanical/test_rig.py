"""The rig description: the shipped files, round trips, and bad input named by file and key."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from mechanical.default_rig import build_default_rig
from mechanical.gimbal import GimbalState
from mechanical.instruments import PoseError
from mechanical.maneuvers import Keyframe, Maneuver, ManeuverError, Tremor, load_maneuver
from mechanical.rig import RigError, default_rig_path, load_rig
from mechanical.twin import VirtualRig, rig_state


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
    # |(-18, -8.5, 0)| = 19.906 mm; the message names both keys of the sphere the LED must lie on.
    with pytest.raises(RigError, match=r"\[leds\] eye_b = .* is 19\.906 mm from the eye centre "
                                       r"\(\[eye\] center_mm = \[0\.0, 0\.0, 0\.0\]\); it must lie on the eye sphere "
                                       r"\(\[eye\] radius_mm = 12\.0"):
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
    with pytest.raises(ManeuverError, match=rf"{re.escape(str(m))}: maneuver 'plunge' at t = 1\.00[01] s "
                                            r"\(\[\[keyframes\]\] #0 to #1, tool_tip\): vitrector: tip .* "
                                            r"outside the eye"):
        vrig.validate()
    with pytest.raises(ManeuverError, match=r"at t = 1\.00[01] s"):
        for _ in range(2000):
            vrig.step(1e-3)


def _first_failure_one_sample_at_a_time(vrig: VirtualRig, dt: float):
    """The check as it ran before the screening: every sample through ``rig_state``, as a step assembles it."""
    m, rig = vrig.maneuver, vrig.rig
    for t in np.arange(0.0, m.duration_s + dt / 2, dt):
        s = m.sample(float(t))
        if np.any(np.abs(s.eye_rad) > rig.gimbal.limits_rad):
            return f"{t:.3f}", "eye_deg"
        try:
            rig_state(rig, vrig.eye, float(t), GimbalState(s.eye_rad, s.eye_rate_rad_s), s, m.tool)
        except PoseError as e:
            return f"{t:.3f}", "light_tip" if str(e).startswith(rig.mount["light"] + ":") else "tool_tip"
    return None


def _random_maneuver(rng: np.random.Generator, rig, n: int) -> Maneuver:
    """Keyframes whose tips end near the eye wall (10-12.3 mm from the centre) and whose eye angles near the stops,
    with a strong tremor, so that paths cross the limits at odd times."""
    def near_wall(polar_deg: float) -> np.ndarray:
        r = rng.uniform(10.0, 12.3)
        th, ph = np.radians(rng.uniform(0, polar_deg)), rng.uniform(0, 2 * np.pi)
        return r * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])

    limit_deg = np.degrees(rig.gimbal.limits_rad)
    kfs = [Keyframe(0.0, np.zeros(3), np.array([-3.0, 2.0, -6.0]), np.array([0.0, 0.0, -8.0]), 0.5)]
    for k in range(1, n):
        eye = np.radians(rng.uniform(-1.01, 1.01, 3) * limit_deg)
        kfs.append(Keyframe(0.3 * k, eye, near_wall(40.0), near_wall(60.0), float(rng.uniform(0, 1))))
    return Maneuver("random", "vitrector", kfs, Tremor(tip_rms_mm=0.2, eye_rms_rad=0.01), seed=int(rng.integers(99)))


def test_screened_validation_agrees_with_the_check_of_every_sample(rig):
    rng = np.random.default_rng(11)
    outcomes = []
    for _ in range(24):
        vrig = VirtualRig(rig, _random_maneuver(rng, rig, 4))
        expected = _first_failure_one_sample_at_a_time(vrig, 5e-3)
        try:
            vrig.validate(5e-3)
            got = None
        except ManeuverError as e:
            got = re.search(r"at t = ([0-9.]+) s \(\[\[keyframes\]\] #\d( to #\d)?, (\w+)\)", str(e)).group(1, 3)
        assert got == expected
        outcomes.append(None if expected is None else expected[1])
    # The random paths reach every kind of failure, and some pass.
    assert {None, "eye_deg", "light_tip", "tool_tip"} <= set(outcomes), outcomes


def test_sample_many_is_sample_at_each_time():
    m = _random_maneuver(np.random.default_rng(3), load_rig(default_rig_path()), 5)
    times = np.concatenate([np.linspace(0.0, m.duration_s + 0.5, 997), [0.3, 0.6, m.duration_s]])
    many = m.sample_many(times)
    for i, t in enumerate(times):
        one = m.sample(float(t))
        for field in ("eye_rad", "eye_rate_rad_s", "light_tip_mm", "tool_tip_mm", "jaw"):
            np.testing.assert_allclose(getattr(many, field)[i], getattr(one, field), rtol=1e-12, atol=1e-12)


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
