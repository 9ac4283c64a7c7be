"""The photocoagulation mode end to end: a scripted session with known answers (shots on a barrage ring, one on the
fovea, one on a large vessel, one off the lens, one through the iris, one on standby) scored as events and recorded;
a burn in the texture where the beam was traced; patterns; the endolaser burning where its tip points; the exercise
file's errors; ``ocusim demo --mode photocoagulation``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import jsonschema
import numpy as np
import pytest

from mechanical.slitlamp import SlitLampSettings
from mechanical.three_mirror import LensGeometry
from ocusim.config import Config
from ocusim.errors import ConfigError, StageError
from ocusim.laser_exercise import BUILTIN_EXERCISE, Zones, parse_exercise, sphere_point
from ocusim.laser_script import aim
from ocusim.modes.photocoagulation import build
from ocusim.recording import EVENTS_SCHEMA, open_recording
from ocusim.session import Session
from ocusim.stages.laser import Photocoagulator, TexelStore, endolaser_shot
from ocusim.stages.slitlamp import Keyframe, SlitLampScript
from render.eye import retina_texture
from render.retina import RetinaLayer
from tracking.stream import ScanResult, scan_stream

TEXTURE_PX = 512
EXERCISE = BUILTIN_EXERCISE.replace("nervousness = 0.15", "nervousness = 0.0")


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return retina_texture(TEXTURE_PX)


@pytest.fixture(scope="module")
def zones(texture):
    return Zones(parse_exercise(EXERCISE, "test"), texture)


def _layer(texture) -> RetinaLayer:
    return RetinaLayer(TexelStore(texture.copy()), np.zeros(3))


def _script(shots: list[SlitLampSettings], dwell: float = 0.4) -> SlitLampScript:
    frames, t = [Keyframe(0.0, shots[0].replace(fire=False))], 0.2
    for s in shots:
        frames += [Keyframe(t, s.replace(fire=False)), Keyframe(t + 0.1, s.replace(fire=True)),
                   Keyframe(t + 0.1 + s.laser_duration_ms * 1e-3 * s.pattern_rows * s.pattern_cols + 0.05,
                            s.replace(fire=False))]
        t += dwell + s.laser_duration_ms * 1e-3 * s.pattern_rows * s.pattern_cols
    return SlitLampScript(frames, "test script")


@pytest.fixture(scope="module")
def session(texture, zones, tmp_path_factory):
    """A scripted session with known answers, recorded."""
    ex = zones.exercise
    tear = ex.targets[0]
    geom = LensGeometry()
    base = SlitLampSettings(laser_spot_um=200.0, laser_power_mw=300.0, laser_duration_ms=150.0)
    # four burns on the tear's ring, 90 degrees apart
    c = tear.center_mm / np.linalg.norm(tear.center_mm)
    a = np.cross(c, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(c, a)
    ang = tear.ring_radius_mm / 12.0
    ring = [12.0 * (math.cos(ang) * c + math.sin(ang) * (math.cos(p) * a + math.sin(p) * b))
            for p in np.radians([0.0, 90.0, 180.0, 270.0])]
    shots = [aim(geom, base, p) for p in ring]
    # one on the fovea, one on a large vessel near the pole (central lens), one off the lens, one through the iris,
    # one on standby
    shots.append(aim(geom, base, zones.fovea_mm))
    rows, cols = np.nonzero(zones.vessels)
    pts = zones._point_of(cols, rows)
    polar = np.degrees(np.arccos(-pts[:, 2] / 12.0))
    far = np.array([zones.arc_mm(p, zones.fovea_mm) > 2.0 and zones.arc_mm(p, zones.disc_mm) > 2.0 for p in pts])
    vessel_pt = pts[np.flatnonzero((polar < 14.0) & far)[0]]
    shots.append(aim(geom, base, vessel_pt))
    shots.append(base.replace(x_mm=20.0))
    shots.append(base.replace(x_mm=4.6))
    shots.append(base.replace(laser_ready=False))
    assert all(s is not None for s in shots)
    out = tmp_path_factory.mktemp("photocoagulation")
    config = Config()
    from mechanical.rig import default_rig

    writer = open_recording(out / "stream.mcap", default_rig(), {"command": "test"}, None, ex.text)
    layer = _layer(texture)
    run = build(config, ex, _script(shots), writer, texture_px=TEXTURE_PX, layer=layer, end_s=5.5)
    result = Session(run.loop, run.sim, mode="photocoagulation").run(5.5)
    return {"run": run, "result": result, "path": out / "stream.mcap", "ring": ring, "vessel": vessel_pt,
            "layer": layer, "texture": texture}


def test_every_shot_is_an_event_with_its_view_and_reason(session):
    events = [e for e in session["run"].sim.events.events if e.kind == "laser_shot"]
    assert len(events) == 9
    views = [e.data["view"] for e in events]
    reasons = [e.data["reason"] for e in events]
    assert all(v.startswith("mirror_") for v in views[:4]) and views[4:6] == ["central", "central"]
    assert reasons == [None] * 6 + ["off_lens", "iris", "aiming_only"]
    assert [e.data["zone"] for e in events[:6]] == ["target"] * 4 + ["fovea", "vessel"]
    for e, p in zip(events[:4], session["ring"], strict=True):
        assert np.linalg.norm(np.array(e.data["position_mm"]) - p) < 0.02  # landed where aimed (a still eye)
        assert e.data["grade"] != "none" and e.data["diameter_um"] > 150.0
    for e in events[6:]:
        assert e.data["position_mm"] is None and e.data["grade"] == "none" and e.data["diameter_um"] == 0.0


def test_the_score_has_the_known_answers(session):
    end = [e for e in session["run"].sim.events.events if e.kind == "laser_exercise_end"]
    assert len(end) == 1
    sc = end[0].data
    assert sc["shots"] == 8 and sc["burns"] == 6  # the standby press fires nothing
    assert sc["forbidden"] == {"fovea": 1, "disc": 0, "vessel": 1}
    assert sc["no_burn"] == {"off_lens": 1, "iris": 1, "aiming_only": 1, "missed_retina": 0}
    assert sum(sc["grades"].values()) == 6
    tear = next(t for t in sc["targets"] if t["name"] == "tear")
    assert tear["burns"] == 4 and tear["ring_distance_mm_mean"] < 0.02
    # Four burns 90 degrees round a 1.2 mm ring: neighbours a chord of 2 r sin(45 deg) apart (on a 12 mm sphere,
    # the arc differs by < 0.1 %); the ring burns' nearest neighbours are each other.
    shots = [e.data for e in session["run"].sim.events.events if e.kind == "laser_shot"][:4]
    d = np.mean([s["diameter_um"] for s in shots]) * 1e-3
    geodesic = 12.0 * 2 * math.asin(math.sin(1.2 / 12.0) * math.sin(math.radians(45.0)))
    expected_gap = (geodesic - d) / d
    fovea_vessel = sc["spacing_widths_mean"] * 6 - 4 * expected_gap
    assert fovea_vessel > 0  # the other two burns are further from their neighbours
    cover = 4 * d / (2 * math.pi * 1.2)
    assert tear["coverage"] == pytest.approx(cover, abs=0.03)


def test_the_recording_holds_the_events_and_controls(session):
    scan = ScanResult()
    kinds, controls = [], []
    for topic, _, msg in scan_stream(session["path"], scan):
        if topic == "/events":
            jsonschema.validate(msg, EVENTS_SCHEMA)
            kinds.append(msg["kind"])
        elif topic == "/controls":
            controls.append(msg)
    assert scan.broken_at is None
    assert kinds[0] == "run_start" and kinds.count("laser_shot") == 9 and "laser_exercise_end" in kinds
    assert kinds.index("laser_exercise_end") < kinds.index("run_end")
    fired = [c["values"]["laser_fire"] for c in controls if "laser_fire" in c["values"]]
    assert fired.count(True) == 9


def test_a_burn_whitens_the_texture_where_the_beam_landed(session):
    layer, texture = session["layer"], session["texture"]
    first = next(e for e in session["run"].sim.events.events if e.kind == "laser_shot")
    p = np.array(first.data["position_mm"])
    x, y = np.round(layer.texel_of(p)).astype(int)
    now, before = layer.texture.source[y, x, :3].astype(int), texture[y, x].astype(int)
    assert now.sum() > before.sum() + 60  # whitened
    # a millimetre away (beyond the burn) the fundus is untouched
    q = sphere_point(60.0 + math.degrees(1.6 / 12.0), 90.0, 12.0, np.zeros(3))
    qx, qy = np.round(layer.texel_of(q)).astype(int)
    assert np.array_equal(layer.texture.source[qy, qx, :3], texture[qy, qx])


def test_a_pattern_fires_its_spots_and_says_so(texture, zones):
    geom = LensGeometry()
    s = aim(geom, SlitLampSettings(laser_spot_um=200.0, laser_power_mw=600.0, laser_duration_ms=20.0,
                                   pattern_rows=2, pattern_cols=3, pattern_spacing=0.5),
            sphere_point(8.0, 60.0, 12.0, np.zeros(3)))
    run = build(Config(), zones.exercise, _script([s]), texture_px=TEXTURE_PX, layer=_layer(texture))
    Session(run.loop, run.sim).run(0.6)
    shots = [e.data for e in run.sim.events.events if e.kind == "laser_shot"]
    patterns = [e.data for e in run.sim.events.events if e.kind == "laser_pattern"]
    assert len(shots) == 6 and {s["pattern"] for s in shots} == {1}
    assert patterns == [{"pattern": 1, "rows": 2, "cols": 3, "spacing_widths": 0.5, "shots": 6,
                         "burned": sum(s["grade"] != "none" for s in shots), "view": "central"}]
    # spots 0.3 mm apart centre to centre in the focal plane, and so on the fundus (central lens, straight rays)
    p = np.array([s["position_mm"] for s in shots])
    assert np.linalg.norm(p[1] - p[0]) == pytest.approx(0.3, rel=0.02)


def test_the_endolaser_burns_where_its_tip_points(texture):
    layer = _layer(texture)
    photo = Photocoagulator(layer)
    tip, axis = np.array([1.0, -2.0, -9.5]), np.array([0.3, 0.2, -1.0])  # about 1.7 mm from the retina
    shot = endolaser_shot(photo, tip, axis, 400.0, 200.0, 0.0)
    d = axis / np.linalg.norm(axis)
    b = float(tip @ d)
    expected = tip + (-b + math.sqrt(b * b - (tip @ tip - 144.0))) * d
    np.testing.assert_allclose(shot.data["position_mm"], expected, atol=1e-9)
    assert shot.data["view"] == "endolaser" and shot.data["focus_mm"] == pytest.approx(np.linalg.norm(expected - tip))
    assert shot.data["grade"] != "none"
    jsonschema.validate({"t": 0.1, "kind": "laser_shot", "data": shot.data}, EVENTS_SCHEMA)
    photo.update(2.0)
    x, y = np.round(layer.texel_of(expected)).astype(int)
    assert layer.texture.source[y, x, :3].astype(int).sum() > texture[y, x].astype(int).sum() + 60
    with pytest.raises(StageError, match="outside the eye"):
        endolaser_shot(photo, np.array([0.0, 0.0, 13.0]), axis, 250.0, 100.0, 0.0)


@pytest.mark.parametrize(("change", "words"), [
    (("ring_radius_mm = 1.2", "ring_radius_mm = 1.2\nwidth = 3"), "[[targets]] 1 width: unknown key"),
    (("polar_deg = 60.0", "polar_deg = 111.0"), "off the retina"),
    (("polar_deg = [40.0, 52.0]", "polar_deg = [40.0, 130.0]"), "[[targets]] 2 (prp) polar_deg"),
    (("kind = \"barrage\"", "kind = \"ring\""), "kind = 'ring': must be one of barrage, panretinal"),
    (("nervousness = 0.15", "nervousness = 2.0"), "nervousness = 2.0: out of range"),
    (("name = \"prp\"", "name = \"tear\""), "another target has that name"),
    (("[vessels]", "[vessel]"), "vessel: unknown key"),
    (("duration_s = 14.0", "duration_s = \"long\""), "duration_s = 'long'"),
])
def test_bad_exercise_files_name_the_key(change, words):
    text = BUILTIN_EXERCISE.replace(*change, 1)
    assert text != BUILTIN_EXERCISE
    with pytest.raises(ConfigError) as e:
        parse_exercise(text, "ex.toml")
    assert str(e.value).startswith("ex.toml: ") and words in str(e.value) and "\n" not in str(e.value)


def test_a_target_position_off_the_retina_is_refused():
    text = BUILTIN_EXERCISE.replace("polar_deg = 60.0\nazimuth_deg = 90.0", "position_mm = [0.0, 10.0, -5.0]")
    with pytest.raises(ConfigError, match=r"position_mm = \[0.0, 10.0, -5.0\]: off the retina \(0.82 mm"):
        parse_exercise(text, "ex.toml")
    on = BUILTIN_EXERCISE.replace("polar_deg = 60.0\nazimuth_deg = 90.0", "position_mm = [0.0, 10.3923, -6.0]")
    assert parse_exercise(on, "ex.toml").targets[0].center_mm[1] == pytest.approx(10.3923)
    with pytest.raises(ConfigError, match="at least one target"):
        parse_exercise('name = "x"\n', "ex.toml")


def test_demo_command(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "ocusim", "demo", "--mode", "photocoagulation", "--out", str(out),
                           "--duration", "2.5", "--json", "--quiet", "--no-render"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["mode"] == "photocoagulation" and summary["events"]["laser_shot"] >= 3
    assert summary["score"]["burns"] >= 3 and (out / "stream.mcap").is_file()
    # the recording says its mode, and the LED-stream commands say why it holds no exposure instead of "0 frames"
    info = subprocess.run([sys.executable, "-m", "ocusim", "stream", "info", str(out / "stream.mcap"), "--json"],
                          capture_output=True, text=True, timeout=120)
    doc = json.loads(info.stdout)
    assert info.returncode == 0 and doc["metadata"]["ocusim"]["mode"] == "photocoagulation" and doc["frames"] == 0
    told = "no camera exposure to track: a recording of the photocoagulation mode"
    shown = subprocess.run([sys.executable, "-m", "ocusim", "stream", "info", str(out / "stream.mcap")],
                           capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "300"})
    assert shown.returncode == 0 and told in shown.stdout, shown.stdout
    replayed = subprocess.run([sys.executable, "-m", "ocusim", "replay", str(out / "stream.mcap"), "--quiet"],
                              capture_output=True, text=True, timeout=120)
    assert replayed.returncode == 1 and f"ocusim: error: {out / 'stream.mcap'}: {told}" in replayed.stderr
    bad = subprocess.run([sys.executable, "-m", "ocusim", "demo", "--mode", "photocoagulation", "--out",
                          str(tmp_path / "b"), "--exercise", str(tmp_path / "none.toml")], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode != 0 and "--exercise" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("option", "why"), [
    (["--images-every", "0.5"], "the slit lamp has no tracking cameras to record"),
    (["--maneuver", "peel"], "that mode runs an exercise's script"),
])
def test_demo_options_the_mode_does_not_take_are_refused(tmp_path, capsys, option, why):
    # an option the photocoagulation demo would ignore is refused in one line, before anything is written
    from ocusim.cli import main

    code = main(["demo", "--mode", "photocoagulation", "--out", str(tmp_path / "o"), "--duration", "0.5", *option])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"ocusim: error: {option[0]} with --mode photocoagulation: {why}"], err
    assert not (tmp_path / "o").exists()


def test_the_slit_lamp_view_is_drawn_and_burned(tmp_path):
    from ocusim.config import apply
    from ocusim.laser_exercise import load_exercise

    config = apply(Config(), {"render": {"width": 240, "height": 180, "display_hz": 10.0,
                                         "snapshots_at_s": [1.5]}}, "test")
    run = build(config, load_exercise(None), render=True, out_dir=tmp_path, texture_px=TEXTURE_PX)
    view, laser = run.stages["render"], run.stages["laser"]
    assert laser.photo.layer is view.renderer.retina  # the laser burns what the view shows
    Session(run.loop, run.sim).run(1.6)
    assert view.frames == 16 and (tmp_path / "stereo.mkv").stat().st_size > 0
    from render.sinks import read_png

    left, right = (read_png(tmp_path / f"snapshot_1.50s_{side}.png") for side in ("left", "right"))
    assert left.shape == (180, 240, 3) and left.max() > 60 and right.max() > 60
    assert any(e.kind == "laser_shot" for e in run.sim.events.events)


def test_a_nervous_patient_moves_the_burns_reproducibly(texture):
    geom = LensGeometry()
    base = SlitLampSettings(laser_spot_um=200.0, laser_power_mw=300.0, laser_duration_ms=100.0)
    targets = [sphere_point(8.0, az, 12.0, np.zeros(3)) for az in (0.0, 120.0, 240.0)]
    shots = [aim(geom, base, p) for p in targets]

    def landed(nervousness: float, seed: int) -> np.ndarray:
        text = BUILTIN_EXERCISE.replace("nervousness = 0.15", f"nervousness = {nervousness}").replace(
            "seed = 0", f"seed = {seed}")
        run = build(Config(), parse_exercise(text, "test"), _script(shots), texture_px=TEXTURE_PX,
                    layer=_layer(texture))
        Session(run.loop, run.sim).run(1.6)
        return np.array([e.data["position_mm"] for e in run.sim.events.events if e.kind == "laser_shot"])

    still, calm, nervous, again = landed(0.0, 3), landed(0.1, 3), landed(1.0, 3), landed(1.0, 3)
    assert np.linalg.norm(still - np.array(targets), axis=1).max() < 0.02
    np.testing.assert_array_equal(nervous, again)
    miss_calm = np.linalg.norm(calm - still, axis=1).mean()
    miss_nervous = np.linalg.norm(nervous - still, axis=1).mean()
    assert miss_nervous > 0.05 and miss_nervous > 2 * miss_calm


def test_zones_find_the_disc_and_the_large_vessels_of_the_photograph(zones):
    # skimage's fundus photograph: the macula at its centre, the optic disc to its left (nasal), about 15 degrees of
    # visual angle away: on this eye, 15-30 degrees of the shell from the pole, towards -x.
    q = zones.disc_mm / 12.0
    polar, az = math.degrees(math.acos(-q[2])), math.degrees(math.atan2(q[1], q[0]))
    assert 15.0 < polar < 30.0 and abs(abs(az) - 180.0) < 20.0
    assert zones.zone(zones.disc_mm) == "disc" and zones.zone(zones.fovea_mm) == "fovea"
    # large vessels: a few per cent of the posterior pole's texels, none at the fovea's centre (avascular)
    s = zones.vessels.shape[0]
    c = (np.arange(s) + 0.5) / s * 2 - 1
    x, y = np.meshgrid(c, -c)
    pole = np.hypot(x, y) < 0.4
    share = zones.vessels[pole].mean()
    assert 0.01 < share < 0.2
    col, row = zones._texel(zones.fovea_mm)
    assert not zones.vessels[row - 2:row + 3, col - 2:col + 3].any()
