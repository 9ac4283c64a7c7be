"""The endolaser in the views: a live view (the render stage drawn in a thread of its own, with its own retina
texture) shows the endolaser's burn where the shot landed, painted from the snapshots' events, the same burn the
endolaser stage wrote into its own texture; and the aiming beam's spot where the probe points. A view whose texture
the endolaser burns itself paints nothing more (no double burn).

Real stages, a real GL context (llvmpipe), the real thread; headless (PNG snapshots of the drawn frames).
"""

from __future__ import annotations

import math
import time

import numpy as np

from mechanical.endolaser import EndolaserSettings
from mechanical.maneuvers import retina_point
from ocusim.loop import Tick
from ocusim.stages.endolaser import EndolaserStage
from ocusim.stages.live_view import LiveViewStage
from ocusim.stages.render import RenderStage
from ocusim.state import Controls, InstrumentPose, SimState
from render import read_png

W, H, TEX = 240, 180, 512


def _probe(rig, tip: np.ndarray) -> InstrumentPose:
    axis = (tip - rig.trocars["tool"]) / np.linalg.norm(tip - rig.trocars["tool"])
    return InstrumentPose("tool", "endolaser", "endolaser", tip, axis, 20.0, 0.0)


def _hit(tip: np.ndarray, axis: np.ndarray, R: float) -> np.ndarray:
    """The forward root of |tip + s axis| = R (the eye centred at the origin)."""
    b = float(tip @ axis)
    return tip + (-b + math.sqrt(b * b - (float(tip @ tip) - R * R))) * axis


def _sim(rig) -> SimState:
    sim = SimState(controls=Controls())
    R = rig.eye_radius_mm
    p = retina_point(R, 20.0, 160.0, 5.0)
    axis = (p - rig.trocars["light"]) / np.linalg.norm(p - rig.trocars["light"])
    sim.instruments.poses["light"] = InstrumentPose("light", "light_pipe", "light_pipe", p, axis, 10.0, 0.0)
    sim.instruments.eye_tracked = True
    sim.controls.set(0.0, "test", laser_power_mw=1000.0, laser_duration_ms=150.0)
    return sim


def _drawn(view: LiveViewStage, n: int) -> None:
    t0 = time.perf_counter()
    while view.drawn < n:
        assert time.perf_counter() - t0 < 120.0, "the view's thread drew nothing"
        time.sleep(0.01)


def _fire(endo: EndolaserStage, sim: SimState, t0: float) -> None:
    """Press the pedal at ``t0`` and run the endolaser's ticks (1 kHz) past the exposure's end."""
    sim.controls.set(t0, "test", laser_fire=True)
    for k in range(int(round(t0 * 1000)), int(round(t0 * 1000)) + 200):
        endo.run(Tick(k, k * 1e-3, k, 1e-3), sim)
    sim.controls.set(t0 + 0.2, "test", laser_fire=False)


def test_a_view_whose_texture_the_endolaser_burns_paints_no_second_burn(rig):
    sim = _sim(rig)
    view = RenderStage(rig, None, width=96, height=72, video=False, snapshots_at_s=(), texture_px=TEX,
                       viewing="macular")
    view.open(sim)
    try:
        endo = EndolaserStage(rig, EndolaserSettings(enabled=True), render=view)
        endo.open(sim)  # attaches itself: the view shows its aiming beam
        assert endo.layer is view.scene.retina and view.endolaser is endo
        R = rig.eye_radius_mm
        at = _probe(rig, retina_point(R, 3.0, 30.0, 1.5))
        sim.instruments.poses["tool"] = at
        view.run(Tick(0, 0.0, 0, 1 / 30), sim)
        assert view.shots is None and view.scene.aim_node.mesh.is_visible
        ref = EndolaserStage(rig, EndolaserSettings(enabled=True), texture_px=TEX)  # the same shot, alone
        ref_sim = _sim(rig)
        ref_sim.instruments.poses["tool"] = at
        ref.open(ref_sim)
        before = view.scene.retina.texture.source[..., :3].astype(float)
        ref_before = ref.layer.texture.source[..., :3].astype(float)
        _fire(endo, sim, 0.5)
        _fire(ref, ref_sim, 0.5)
        for k in range(2, 5):
            view.run(Tick(k, 0.5 + 0.5 * k, k, 1 / 30), sim)
            endo.run(Tick(k, 0.5 + 0.5 * k, k, 1e-3), sim)
            ref.run(Tick(k, 0.5 + 0.5 * k, k, 1e-3), ref_sim)
        burned = view.scene.retina.texture.source[..., :3].astype(float) - before
        alone = ref.layer.texture.source[..., :3].astype(float) - ref_before
        assert alone.max() > 40.0  # burned once, not twice:
        assert np.abs(burned - alone).max() <= 4.0 and abs(burned.sum() - alone.sum()) < 0.02 * alone.sum()
        del sim.instruments.poses["tool"]
        view.run(Tick(9, 3.0, 9, 1 / 30), sim)
        assert not view.scene.aim_node.mesh.is_visible  # no probe in the tool trocar: no aiming beam
    finally:
        view.close()


def test_a_live_view_shows_the_burn_where_the_shot_landed_and_the_aiming_spot(rig, tmp_path):
    R = rig.eye_radius_mm
    sim = _sim(rig)
    endo = EndolaserStage(rig, EndolaserSettings(enabled=True), texture_px=TEX)  # its own texture: no render
    inner = RenderStage(rig, tmp_path, width=W, height=H, video=False, snapshots_at_s=(0.0, 2.0), texture_px=TEX,
                        viewing="macular")
    view = LiveViewStage(inner, display_hz=None)
    endo.open(sim)
    view.attach_endolaser(endo)
    view.open(sim)
    aside = _probe(rig, retina_point(R, 9.0, 80.0, 3.0))  # the probe aimed away from the burn, in both frames
    at = _probe(rig, retina_point(R, 3.0, 30.0, 1.5))
    sim.instruments.poses["tool"] = aside
    try:
        view.run(Tick(0, 0.0, 0, 1 / 30), sim)
        _drawn(view, 1)
        assert inner.shots is not None  # the endolaser burns a texture of its own: the view paints its shots
        texels_before = inner.scene.retina.texture.source[..., :3].astype(float)
        own_before = endo.layer.texture.source[..., :3].astype(float)
        sim.instruments.poses["tool"] = at
        _fire(endo, sim, 0.5)
        sim.instruments.poses["tool"] = aside
        shot = sim.events.events[-1]
        assert shot.kind == "endolaser_shot" and shot.data["position_mm"] is not None, shot
        endo.run(Tick(2000, 2.0, 2000, 1e-3), sim)  # the burn whitened fully (over its first second)
        view.run(Tick(1, 2.0, 1, 1 / 30), sim)
        _drawn(view, 2)
    finally:
        view.shutdown()
    assert inner.damage_marks == 1
    # the texture: the view's painter burned what the endolaser burned in its own (same size, same model)
    mine = inner.scene.retina.texture.source[..., :3].astype(float) - texels_before
    own = endo.layer.texture.source[..., :3].astype(float) - own_before
    assert own.max() > 40.0
    assert np.abs(mine - own).max() <= 4.0 and abs(mine.sum() - own.sum()) < 0.02 * own.sum()
    # the drawn frames: they differ about the burn's projection alone
    before = read_png(tmp_path / "snapshot_0.00s_left.png").astype(float)
    after = read_png(tmp_path / "snapshot_2.00s_left.png").astype(float)
    cam = inner.scene.microscope.left
    q = cam.project(np.asarray(shot.data["position_mm"]))
    assert 0 <= q[0] < W and 0 <= q[1] < H
    diff = np.abs(after - before).sum(axis=2)
    vs, us = np.nonzero(diff > 30.0)
    assert len(us) > 5
    centre = np.array([np.average(us, weights=diff[vs, us]), np.average(vs, weights=diff[vs, us])])
    assert np.linalg.norm(centre - q) < 2.5, (centre, q)
    burn_px = 0.5e-3 * shot.data["diameter_um"] * cam.fx / float(cam.depth_mm(np.asarray(shot.data["position_mm"])))
    assert np.hypot(us - q[0], vs - q[1]).max() < burn_px + 4.0
    assert (after[vs, us].mean(axis=1) > before[vs, us].mean(axis=1)).mean() > 0.9  # whiter, not darker
    # the aiming spot in both frames, red, where the probe (aside) points
    hit = _hit(aside.tip_mm, aside.axis, R)
    qa = cam.project(hit)
    spot_px = 0.5e-3 * endo.optics.spot_um(float(np.linalg.norm(hit - aside.tip_mm))) * cam.fx / cam.depth_mm(hit)
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - qa[0], yy - qa[1])
    ring = (r > 2.0 * spot_px) & (r < 3.0 * spot_px)
    for img in (before, after):
        redness = img[..., 0] - 0.5 * (img[..., 1] + img[..., 2])
        assert redness[r < 0.4 * spot_px].mean() > redness[ring].mean() + 40.0
