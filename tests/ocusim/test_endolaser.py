"""The endolaser in the vitrectomy mode: the burn lands where the probe's tip points (the burn's centre found in the
texture, against the ray-sphere intersection written here; in a full run, against the twin's true tip), the spot
and the burn against distance, power and duration, no burn when the beam misses the retina or the tip is too far,
the configuration key off (or on with no probe) changing nothing, and bad settings named in one line."""

from __future__ import annotations

import math

import jsonschema
import numpy as np
import pytest

from mechanical.endolaser import EndolaserSettings
from mechanical.maneuvers import load_maneuver
from mechanical.rig import default_rig
from ocusim.cli import main
from ocusim.config import Config, apply
from ocusim.errors import StageError
from ocusim.modes.vitrectomy import TwinSource, build
from ocusim.recording import EVENTS_SCHEMA
from ocusim.session import Session
from ocusim.stages.endolaser import EndolaserStage, ShotPainter
from ocusim.stages.laser import TexelStore
from ocusim.state import Controls, InstrumentPose, SimState
from render.damage import paint_break
from render.eye import retina_texture
from render.retina import RetinaLayer

TEXTURE_PX = 1024
R = 12.0


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return retina_texture(TEXTURE_PX)


def _stage(texture, **settings) -> tuple[EndolaserStage, SimState]:
    layer = RetinaLayer(TexelStore(texture.copy()), np.zeros(3))
    stage = EndolaserStage(default_rig(), EndolaserSettings(enabled=True, **settings), layer=layer)
    sim = SimState(controls=Controls())
    stage.open(sim)
    return stage, sim


def _hit(tip: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The ray from ``tip`` along ``axis`` meets the sphere |p| = R where |tip + s d|^2 = R^2, s > 0."""
    d = axis / np.linalg.norm(axis)
    b = float(tip @ d)
    return tip + (-b + math.sqrt(b * b - (float(tip @ tip) - R * R))) * d


def _burn_centre(layer: RetinaLayer, before: np.ndarray) -> np.ndarray:
    """The whitening's centre (3,) on the retina, mm: the texels' brightening as weights, their mean direction
    through the map's inverse (``render.RetinaLayer.directions_of``)."""
    gain = (layer.texture.source[..., :3].astype(float) - before.astype(float)).sum(axis=2).clip(0.0, None)
    ys, xs = np.nonzero(gain > 0.25 * gain.max())
    w = gain[ys, xs]
    dirs = layer.directions_of(np.stack([xs, ys], -1).astype(float))
    m = (dirs * w[:, None]).sum(axis=0)
    return R * m / np.linalg.norm(m)


@pytest.mark.parametrize(("tip", "axis"), [
    ((1.0, -2.0, -9.5), (0.3, 0.2, -1.0)),  # 1.7 mm from the retina, oblique
    ((0.0, 0.0, -10.5), (0.0, 0.0, -1.0)),  # over the fovea, square on
    ((4.0, 5.0, -7.0), (0.35, 0.5, -0.6)),  # the mid-periphery, at a slant
])
def test_the_burn_lands_where_the_tip_points(texture, tip, axis):
    stage, _ = _stage(texture)
    tip, axis = np.array(tip), np.array(axis)
    before = stage.layer.texture.source[..., :3].copy()
    data = stage.shot(1, tip, axis, 700.0, 200.0, 0.0)
    expected = _hit(tip, axis)
    assert data["grade"] != "none" and data["reason"] is None
    np.testing.assert_allclose(data["position_mm"], expected, atol=1e-9)
    assert data["distance_mm"] == pytest.approx(np.linalg.norm(expected - tip), abs=1e-9)
    jsonschema.validate({"t": 0.2, "kind": "endolaser_shot", "data": data}, EVENTS_SCHEMA)
    assert stage.photo.update(3.0) > 0  # whitened into the texture
    found = _burn_centre(stage.layer, before)
    assert np.linalg.norm(found - expected) < 0.04, (found, expected)  # a texel is about 0.03 mm here


def test_the_spot_grows_and_the_burn_weakens_as_the_tip_backs_away(texture):
    stage, _ = _stage(texture)
    target = _hit(np.array([0.0, 0.0, -9.0]), np.array([0.2, 0.1, -1.0]))  # one retina point, one pigmentation
    u = np.array([0.2, 0.1, -1.0]) / np.linalg.norm([0.2, 0.1, -1.0])
    shots = [stage.shot(k + 1, target - d * u, u, 700.0, 200.0, 0.0) for k, d in enumerate((0.5, 1.0, 1.5, 2.5))]
    spots = [s["spot_um"] for s in shots]
    half = math.asin(0.22 / 1.336)
    for d, s in zip((0.5, 1.0, 1.5, 2.5), shots, strict=True):
        assert s["spot_um"] == pytest.approx(200.0 + 2000.0 * d * math.tan(half), rel=1e-9)
        np.testing.assert_allclose(s["position_mm"], target, atol=1e-9)
    assert spots == sorted(spots)
    rises = [s["peak_rise_k"] for s in shots]
    assert rises == sorted(rises, reverse=True)  # a nearer tip: a smaller spot, a higher irradiance, a hotter RPE
    assert shots[0]["beam_um"] < shots[-1]["beam_um"]
    # Above threshold, the burn is as wide as the spot makes it: smaller when the tip is nearer
    widths = [s["diameter_um"] for s in shots[:3]]
    assert all(w > 0 for w in widths) and widths == sorted(widths)
    # ... until the spread spot no longer burns at a lower power
    far = stage.shot(9, target - 3.0 * u, u, 200.0, 100.0, 0.0)
    near = stage.shot(10, target - 0.5 * u, u, 200.0, 100.0, 0.0)
    assert far["grade"] == "none" and far["reason"] is None and near["grade"] != "none"


def test_the_burn_grows_with_power_and_duration(texture):
    stage, _ = _stage(texture)
    u = np.array([-0.1, 0.25, -1.0]) / np.linalg.norm([-0.1, 0.25, -1.0])
    target = _hit(np.array([0.0, 0.0, -8.0]), u)
    tip = target - 1.5 * u
    by_power = [stage.shot(1, tip, u, p, 150.0, 0.0)["diameter_um"] for p in (400.0, 600.0, 900.0, 1400.0)]
    by_time = [stage.shot(1, tip, u, 600.0, t, 0.0)["diameter_um"] for t in (60.0, 120.0, 250.0, 500.0)]
    assert by_power == sorted(by_power) and by_power[0] > 0 and by_power[-1] > 1.3 * by_power[0]
    assert by_time == sorted(by_time) and by_time[0] > 0 and by_time[-1] > 1.3 * by_time[0]


@pytest.mark.parametrize(("tip", "axis", "reason"), [
    ((0.0, 0.0, -2.0), (0.0, 0.1, 1.0), "missed_retina"),  # up to the lens and the iris, in front of the ora
    ((5.0, 3.0, 6.0), (0.3, 0.2, 1.0), "missed_retina"),  # by the trocar, into the pars plana
    ((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), "too_far"),  # 14 mm from the pole: more than max_distance_mm (8)
])
def test_no_burn_when_the_beam_misses_the_retina_or_the_tip_is_too_far(texture, tip, axis, reason):
    stage, _ = _stage(texture)
    before = stage.layer.texture.source.copy()
    data = stage.shot(1, np.array(tip), np.array(axis), 500.0, 200.0, 0.0)
    assert data["reason"] == reason and data["grade"] == "none" and data["position_mm"] is None
    np.testing.assert_allclose(data["aim_mm"], _hit(np.array(tip), np.array(axis)), atol=1e-9)
    jsonschema.validate({"t": 0.2, "kind": "endolaser_shot", "data": data}, EVENTS_SCHEMA)
    assert stage.photo.update(3.0) == 0
    assert np.array_equal(stage.layer.texture.source, before)


def test_a_nearer_max_distance_refuses_what_the_default_burns(texture):
    stage, _ = _stage(texture, max_distance_mm=1.0)
    data = stage.shot(1, np.array([0.0, 0.0, -10.0]), np.array([0.0, 0.0, -1.0]), 500.0, 200.0, 0.0)
    assert data["reason"] == "too_far" and data["distance_mm"] == pytest.approx(2.0)


def _pose(kind: str, tip, axis) -> InstrumentPose:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return InstrumentPose("tool", kind, kind, np.asarray(tip, float), axis, 20.0, 0.0)


class _Tick:
    def __init__(self, t):
        self.t, self.dt, self.index, self.call = t, 1e-3, int(round(t * 1000)), int(round(t * 1000))


def test_the_pedal_fires_once_a_press_for_the_duration_with_the_probe_only(texture):
    stage, sim = _stage(texture)
    sim.controls.set(0.0, "test", laser_power_mw=500.0, laser_duration_ms=100.0)
    sim.instruments.poses["tool"] = _pose("forceps", (0.0, 0.0, -10.0), (0.0, 0.0, -1.0))
    sim.controls.set(0.01, "test", laser_fire=True)
    for k in range(10, 300):
        stage.run(_Tick(k * 1e-3), sim)
    assert sim.events.count("endolaser_shot") == 0  # the forceps: no laser to fire
    sim.controls.set(0.3, "test", laser_fire=False)
    sim.instruments.poses["tool"] = _pose("endolaser", (0.0, 0.0, -10.0), (0.0, 0.0, -1.0))
    stage.run(_Tick(0.3), sim)
    sim.controls.set(0.301, "test", laser_fire=True)
    for k in range(301, 700):  # held down 0.4 s: one shot, at the exposure's end
        stage.run(_Tick(k * 1e-3), sim)
    shots = [e for e in sim.events.events if e.kind == "endolaser_shot"]
    assert len(shots) == 1 and shots[0].t == pytest.approx(0.401) and shots[0].data["duration_ms"] == 100.0
    assert shots[0].data["break_distance_mm"] is None  # no break known


def test_retinal_breaks_are_named_by_their_distance(texture):
    stage, sim = _stage(texture)
    centre = _hit(np.zeros(3), np.array([0.3, 0.0, -1.0]))
    sim.events.add(0.0, "retinal_break", region="posterior", position_mm=centre.tolist(), size_mm=0.8,
                   traction_mn=5.0)
    stage.run(_Tick(0.0), sim)
    q = centre / R
    a = np.cross(q, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    p = R * (math.cos(1.5 / R) * q + math.sin(1.5 / R) * a)  # 1.5 mm from the break's centre along the retina
    data = stage.shot(1, p * (10.5 / R), p, 500.0, 200.0, 0.0)
    assert data["break_distance_mm"] == pytest.approx(1.5 - 0.4, abs=1e-9) and data["break_size_mm"] == 0.8
    np.testing.assert_allclose(data["break_mm"], centre, atol=1e-12)


@pytest.mark.parametrize(("control", "value", "words"), [
    ("laser_power_mw", 2500.0, "laser_power_mw = 2500.0: the endolaser fires 50-2000 mW"),
    ("laser_power_mw", 20.0, "laser_power_mw = 20.0: the endolaser fires 50-2000 mW"),
    ("laser_duration_ms", 4000.0, "laser_duration_ms = 4000.0: the endolaser fires 10-3000 ms"),
])
def test_a_pedal_press_with_settings_out_of_range_stops_the_run_naming_them(texture, control, value, words):
    stage, sim = _stage(texture)
    sim.instruments.poses["tool"] = _pose("endolaser", (0.0, 0.0, -10.0), (0.0, 0.0, -1.0))
    sim.controls.set(0.0, "test", **{control: value}, laser_fire=True)
    with pytest.raises(StageError, match=r"^endolaser at t = 0.000 s: control " + words):
        stage.run(_Tick(0.0), sim)


@pytest.mark.parametrize(("toml", "words"), [
    ("[endolaser]\nenabled = true\n[controls]\nlaser_power_mw = 2500.0\n",
     "[controls] laser_power_mw = 2500.0: the endolaser fires 50-2000 mW (with [endolaser] enabled)"),
    ("[endolaser]\nenabled = true\n[controls]\nlaser_duration_ms = 4000.0\n",
     "[controls] laser_duration_ms = 4000.0: the endolaser fires 10-3000 ms"),
    ("[endolaser]\nexercise = \"no/such/case.toml\"\n", "[endolaser] exercise = 'no/such/case.toml': no such file"),
])
def test_bad_settings_are_one_line_naming_the_file_and_key(tmp_path, capsys, toml, words):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    code = main(["demo", "--maneuver", "retinopexy", "--config", str(path), "--out", str(tmp_path / "out"),
                 "--no-render", "--duration", "0.004", "--quiet"])
    lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert code == 1 and len(lines) == 1 and "Traceback" not in lines[0], lines
    assert f"{path}: " in lines[0] and words in lines[0], lines[0]
    assert not (tmp_path / "out" / "stream.mcap").exists()


def _run(config: Config, maneuver: str, duration: float, tissue: bool = False):
    rig = default_rig()
    src = TwinSource(rig, load_maneuver(maneuver, rig.eye_radius_mm, config.demo.seed), config)
    run = build(config, src, None, track=True, tissue=tissue, render=False, texture_px=512)
    Session(run.loop, run.sim, mode="vitrectomy", source=src.name).run(duration)
    return run, src


def test_a_run_burns_where_the_twins_true_tip_points():
    config = apply(Config(), {"demo": {"images_every_s": 0.0}})
    run, src = _run(config, "retinopexy", 1.15)
    stage = run.stages["endolaser"]
    shots = [e for e in run.sim.events.events if e.kind == "endolaser_shot"]
    assert len(shots) == 1
    m, rig = src.maneuver, src.rig
    press = next(t for t, v in m.endolaser_controls if v.get("laser_fire"))
    truth = m.sample(press).tool_tip_mm  # eye frame, with its tremor: where the hand really held it
    expected = _hit(truth, truth - np.asarray(rig.trocars["tool"], float))
    d = shots[0].data
    assert d["reason"] is None and d["grade"] in ("light", "moderate")
    assert np.linalg.norm(np.array(d["position_mm"]) - expected) < 0.02  # tracking's error, not the laser's
    np.testing.assert_allclose(d["position_mm"], m.burn_points_mm[0], atol=0.06)  # the aim, within the tremor
    # the case's break (1.0 mm across) is 1.0 mm from the ring: the burn's centre 0.5 mm from its edge
    assert d["zone"] == "target" and d["break_distance_mm"] == pytest.approx(0.5, abs=0.06)
    assert d["break_size_mm"] == pytest.approx(1.0)
    # the texture the run burned: the fundus, the case's break painted, and the burn's whitening where the truth says
    before = RetinaLayer(TexelStore(retina_texture(512)), np.zeros(3))
    paint_break(before, stage.breaks[0].center_mm, stage.breaks[0].size_mm, R)
    stage.photo.update(3.0)  # whitened to the end
    found = _burn_centre(stage.layer, before.texture.source[..., :3])
    assert np.linalg.norm(found - expected) < 0.06  # a texel of the 512 map is about 0.06 mm
    # a view drawn apart (the live window's) paints the same from the events alone: the case's break, the burn
    other = RetinaLayer(TexelStore(retina_texture(512)), np.zeros(3))
    painter = ShotPainter(other, rig, stage.settings)
    assert [e.kind for e in run.sim.events.events if painter.paint(e)] == ["endolaser_shot"]
    painter.update(3.0)
    mine, theirs = stage.layer.texture.source.astype(int), other.texture.source.astype(int)
    # the stage whitened step by step (each of some fifty steps rounded to the byte), the painter at once
    base = before.texture.source.astype(int)
    a, b = (np.abs(x - base).sum(axis=2) > 6 for x in (mine, theirs))  # whitened by more than rounding
    diff = np.abs(mine - theirs)
    assert (a & b).sum() > 0.95 * (a | b).sum() and diff.max() <= 8 and diff[a | b].mean() < 1.5


def _outputs(run) -> tuple:
    sim = run.sim
    events = [(e.t, e.kind, e.data) for e in sim.events.events]
    controls = [(c.t, c.source, c.values) for c in sim.controls.changes]
    membrane = sim.tissues["membrane"].view()
    return events, controls, np.asarray(membrane.vertices_mm).tobytes(), np.asarray(membrane.detached).tobytes()


def test_the_key_off_or_no_probe_changes_nothing():
    base = apply(Config(), {"demo": {"images_every_s": 0.0, "duration_s": 0.3}})
    a, _ = _run(base, "peel", 0.3, tissue=True)
    # on, with the pedal held down from the start, but the forceps in the tool trocar: nothing fires
    b, _ = _run(apply(base, {"endolaser": {"enabled": True}, "controls": {"laser_fire": True}}), "peel", 0.3,
                tissue=True)
    assert "endolaser" not in a.stages and "endolaser" in b.stages
    ea, ca, pa, da = _outputs(a)
    eb, cb, pb, db = _outputs(b)
    assert ea == eb and pa == pb and da == db
    assert ca[1:] == cb[1:] and ca[0][2] == {**cb[0][2], "laser_fire": False}
    # the retinopexy's own need is overruled by the configuration's key
    c, _ = _run(apply(base, {"endolaser": {"enabled": False}}), "retinopexy", 1.15)
    assert "endolaser" not in c.stages and c.sim.events.count("endolaser_shot") == 0


def test_the_burn_shows_in_the_microscope_view():
    config = apply(Config(), {"demo": {"images_every_s": 0.0},
                              "render": {"width": 320, "height": 240, "display_hz": 50.0, "video": False}})
    rig = default_rig()
    src = TwinSource(rig, load_maneuver("retinopexy", rig.eye_radius_mm), config)
    run = build(config, src, None, track=True, tissue=False, render=True, out_dir=None, texture_px=512)
    stages = run.loop.stages
    for st in stages:
        st.open(run.sim)
    try:
        run.loop.run(int(1.2 * config.loop.physics_hz), run.sim)
        stage, view = run.stages["endolaser"], run.stages["render"]
        assert stage.layer is view.scene.retina  # the texture the view draws is the one burned
        stage.photo.update(3.0)
        burned = view.renderer.render()["left"].astype(int)
        # the same frame with the retina as it was before the shot (the fundus and the case's break)
        before = RetinaLayer(TexelStore(retina_texture(512)), np.zeros(3))
        paint_break(before, stage.breaks[0].center_mm, stage.breaks[0].size_mm, R)
        stage.layer.write((0, 0, 512, 512), before.texture.source[..., :3])
        unburned = view.renderer.render()["left"].astype(int)
    finally:
        for st in reversed(stages):
            st.close()
    gain = (burned - unburned).sum(axis=2)
    assert gain.max() > 60 and gain.min() >= 0  # whiter where it burned, nothing else changed
    ys, xs = np.nonzero(gain > 0.25 * gain.max())
    assert 3 < len(ys) < 400 and np.ptp(xs) < 25 and np.ptp(ys) < 25  # one spot, some pixels across


def test_the_demos_recording_attaches_the_configuration_as_run(tmp_path):
    """The retinopexy maneuver turns [endolaser] on: the recording's config.toml says so (it is what ran), not the
    default's enabled = false."""
    import tomllib

    from mcap.reader import make_reader

    from ocusim.cli import main

    out = tmp_path / "out"
    assert main(["demo", "--maneuver", "retinopexy", "--no-render", "--duration", "0.05", "--out", str(out)]) == 0
    with open(out / "stream.mcap", "rb") as f:
        attached = {a.name: a.data for a in make_reader(f).iter_attachments()}
    doc = tomllib.loads(attached["config.toml"].decode())
    assert doc["endolaser"]["enabled"] is True and doc["endolaser"]["exercise"].endswith("retinopexy.toml")


def test_a_live_run_of_the_retinopexy_replays_equal(tmp_path):
    """``ocusim run --maneuver retinopexy`` (the view headless, the endolaser attached to it): the session attaches
    the configuration as run ([endolaser] on by the maneuver), so ``session replay --check`` rebuilds the stage and
    recomputes the same shots (before, it replayed none: the attached configuration had the default's off)."""

    from ocusim.cli import main

    session = tmp_path / "S.mcap"
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwidth = 160\nheight = 120\n")
    assert main(["run", "--maneuver", "retinopexy", "--duration", "1.3", "--no-window", "--config", str(cfg),
                 "--session", str(session), "--quiet"]) == 0
    from ocusim.sessionfile import read_session

    shots = [e for e in read_session(session).topic("/events") if e["kind"] == "endolaser_shot"]
    assert len(shots) == 1 and shots[0]["data"]["reason"] is None
    assert main(["session", "replay", str(session), "--check", "--json"]) == 0
