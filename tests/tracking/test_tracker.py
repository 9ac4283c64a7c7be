"""The tracker on the virtual rig: labels from scratch, bad centroids, LEDs nobody sees, one-camera equator LEDs."""

from __future__ import annotations

import mrcal
import numpy as np
import pytest

from mechanical.maneuvers import load_maneuver
from mechanical.rig import TROCARS
from mechanical.twin import VirtualRig
from mechanical.virtual_cameras import SensorSpec, VirtualCameras
from tracking.tracker import Tracker


def _frames(rig, n, seed=4, sensor=None, maneuver="navigate", every=20):
    vrig = VirtualRig(rig, load_maneuver(maneuver, rig.eye_radius_mm, seed=seed))
    cams = VirtualCameras(rig, sensor, seed=seed)
    for k in range(n):
        for _ in range(every):
            vrig.step(1e-3)
        yield k, vrig.state, cams.observe(vrig.state, k, vrig.state.t)


def test_labels_from_scratch_each_frame_with_reflections(rig):
    """A fresh tracker on every frame (no history) names all four LEDs right, despite spurious spots."""
    for k, state, frames in _frames(rig, 25, sensor=SensorSpec(spurious_per_frame=2.0)):
        out = Tracker(rig).track(k, state.t, [f.spots for f in frames])
        for name, p in state.leds.items():
            assert out.leds[name] is not None, (k, name)
            assert np.linalg.norm(out.leds[name] - p) < 0.01, (k, name)
        R = out.R_rig_eye
        assert np.degrees(np.arccos(np.clip((np.trace(R.T @ state.T_rig_eye[:3, :3]) - 1) / 2, -1, 1))) < 0.1
        for trocar in TROCARS:
            truth = state.instruments[trocar]
            assert np.degrees(np.arccos(out.tools[trocar].axis @ truth.axis)) < 0.2
            assert abs(out.tools[trocar].depth_mm - truth.depth_mm) < 0.02


def test_labels_from_scratch_with_a_tip_on_the_retina(rig):
    """Peeling, the forceps' tip touches the retina: on the eye sphere like an equator LED. A fresh tracker still
    names it a tip (it lies far from the equator), in every frame where it touches."""
    c, R = rig.eye_center_mm, rig.eye_radius_mm
    touching = 0
    for k, state, frames in _frames(rig, 200, maneuver="peel", every=50):
        tip = state.leds["tool_tip"]
        if np.linalg.norm(tip - c) < R - 0.4:
            continue
        touching += 1
        out = Tracker(rig).track(k, state.t, [f.spots for f in frames])
        for name, p in state.leds.items():
            assert out.leds[name] is not None, (k, name)
            assert np.linalg.norm(out.leds[name] - p) < 0.01, (k, name)
    assert touching >= 20, touching


def test_bad_centroids_are_rejected_and_counted(rig):
    tracker = Tracker(rig)
    k, state, frames = next(_frames(rig, 1))
    spots = [f.spots for f in frames]
    spots[0] = np.vstack([spots[0], [np.nan, 10.0, 5.0, 3.0], [np.inf, 0.0, 1.0, 1.0], [-20.0, 5.0, 9.0, 3.0]])
    out = tracker.track(k, state.t, spots)
    assert out.rejected_spots == 3
    assert all(out.leds[n] is not None for n in state.leds)


def test_led_seen_by_no_camera_is_null_and_reacquired(rig):
    tracker = Tracker(rig)
    gen = _frames(rig, 12)
    for k, state, frames in gen:
        spots = [f.spots for f in frames]
        hide = 3 <= k < 6
        if hide:  # the tool tip vanishes from every camera
            spots = [f.spots[[j for j, lab in enumerate(f.truth_labels) if lab != "tool_tip"]] for f in frames]
        out = tracker.track(k, state.t, spots)
        if hide:
            assert out.leds["tool_tip"] is None and out.views["tool_tip"] == [] and "tool" not in out.tools
        else:
            assert np.linalg.norm(out.leds["tool_tip"] - state.leds["tool_tip"]) < 0.01
        assert np.linalg.norm(out.leds["light_tip"] - state.leds["light_tip"]) < 0.01


def test_equator_led_in_one_camera_goes_on_the_sphere(rig):
    tracker = Tracker(rig)
    for k, state, frames in _frames(rig, 6):
        spots = [f.spots for f in frames]
        if k >= 3:  # only camera 2 still sees eye_b
            spots = [f.spots[[j for j, lab in enumerate(f.truth_labels) if not (lab == "eye_b" and f.camera != 2)]]
                     for f in frames]
        out = tracker.track(k, state.t, spots)
        if k >= 3:
            assert out.method["eye_b"] == "sphere" and out.views["eye_b"] == [2]
            p = out.leds["eye_b"]
            assert abs(np.linalg.norm(p - rig.eye_center_mm) - rig.eye_radius_mm) < 1e-6
            assert np.linalg.norm(p - state.leds["eye_b"]) < 0.05


def test_missing_camera_message(rig):
    tracker = Tracker(rig)
    for k, state, frames in _frames(rig, 4):
        spots = [f.spots for f in frames]
        if k == 2:
            spots[0] = None
        out = tracker.track(k, state.t, spots)
        assert out.missing_cameras == ([0] if k == 2 else [])
        assert all(np.linalg.norm(out.leds[n] - state.leds[n]) < 0.01 for n in state.leds)


def test_regions_of_interest_are_where_the_leds_project(rig):
    """After each frame, a camera's regions of interest are the tracked LEDs' projections: compared with mrcal's
    projection of the twin's true LED positions, and the next frame's spots lie inside them."""
    tracker = Tracker(rig)
    assert all(tracker.regions_of_interest(c) is None for c in range(len(rig.cameras)))
    for k, state, frames in _frames(rig, 5):
        if k > 0:
            for f in frames:  # every spot of this frame lies near one region predicted from the last frame
                rois = tracker.regions_of_interest(f.camera)
                for uv in f.spots[:, :2]:
                    assert np.min(np.linalg.norm(rois - uv, axis=1)) < 3.0, (k, f.camera)
        tracker.track(k, state.t, [f.spots for f in frames])
        truth = np.array([state.leds[n] for n in tracker.names])
        for c, cam in enumerate(rig.cameras):
            q = mrcal.project(mrcal.transform_point_rt(cam.model.rt_cam_ref(), truth), *cam.model.intrinsics())
            rois = tracker.regions_of_interest(c)
            assert rois.shape == (len(truth), 2)
            assert np.abs(rois - q).max() < 0.2, (k, c)
    tracker.reset()
    assert tracker.regions_of_interest(0) is None
    with pytest.raises(ValueError, match="camera: expected a camera index 0..2, got 3"):
        tracker.regions_of_interest(3)
