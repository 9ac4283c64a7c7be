"""The membrane stage in the loop: what it writes for the renderer, and poses it refuses, naming the tick."""

from __future__ import annotations

import numpy as np
import pytest

from mechanical.maneuvers import peel
from mechanical.twin import VirtualRig
from ocusim.loop import Loop, Tick
from ocusim.membrane_stage import MembraneStage, MembraneStageError
from ocusim.vitrectomy import RigStage, SimState
from tracking.poses import ToolPose
from tracking.tracker import TrackedFrame

SMALL = {"radius_mm": 1.5, "spacing_mm": 0.2}


def test_stage_writes_the_tissue_in_the_rig_frame(rig):
    vrig = VirtualRig(rig, peel(rig.eye_radius_mm, seed=0))
    stage = MembraneStage(rig, SMALL)
    loop = Loop(1000)
    loop.add(RigStage(vrig), 1000)
    loop.add(stage, 1000)
    sim = SimState()
    loop.run(20, sim)
    t = sim.tissue
    n = stage.model.particle_count
    assert t["vertices"].shape == (n, 3) and t["vertices"].dtype == np.float32
    assert t["triangles"].dtype == np.int32 and t["triangles"].shape == (stage.model.tri_count, 3)
    assert t["detached"].shape == (n,) and t["detached"].dtype == np.float32
    assert isinstance(t["contact_force_n"], float)
    # the eye has turned (the maneuver rolls it): the vertices are the eye-frame membrane carried by T_rig_eye
    T = sim.rig.T_rig_eye
    q_eye = stage.sim.vertices().astype(float)
    np.testing.assert_allclose(t["vertices"], q_eye @ T[:3, :3].T + T[:3, 3], atol=1e-5)


def frame(tools: dict) -> TrackedFrame:
    return TrackedFrame(frame=0, t=0.0, leds={}, views={}, residual_px={}, method={}, R_rig_eye=np.eye(3),
                        tools=tools)


def pose(tip) -> ToolPose:
    return ToolPose(tip_mm=np.asarray(tip, float), axis=np.array([0.0, 0.0, -1.0]), depth_mm=10.0,
                    trocar_mm=np.zeros(3))


def test_non_finite_tracked_pose_refused_naming_the_tick(rig):
    vrig = VirtualRig(rig, peel(rig.eye_radius_mm, seed=0))
    stage = MembraneStage(rig, SMALL)
    sim = SimState(rig=vrig.state)
    good = {"tool": pose([0.0, 0.0, -10.0]), "light": pose([1.0, 0.0, -9.0])}
    sim.tracked = frame(good)
    stage.run(Tick(index=0, t=0.0, call=0, dt=1e-3), sim)
    sim.tracked = frame({**good, "tool": pose([np.nan, 0.0, -10.0])})
    with pytest.raises(MembraneStageError, match=r"tick 17 \(t = 0.017 s\).*tool.*not finite"):
        stage.run(Tick(index=17, t=0.017, call=17, dt=1e-3), sim)


def test_missing_pose_held_then_refused_naming_the_tick(rig):
    vrig = VirtualRig(rig, peel(rig.eye_radius_mm, seed=0))
    stage = MembraneStage(rig, {**SMALL, "hold_missing_s": 0.01})
    sim = SimState(rig=vrig.state)
    light = pose([1.0, 0.0, -9.0])
    with pytest.raises(MembraneStageError, match="tick 0 .*tool instrument is never tracked"):
        sim.tracked = frame({"light": light})
        stage.run(Tick(index=0, t=0.0, call=0, dt=1e-3), sim)
    sim.tracked = frame({"tool": pose([0.0, 0.0, -10.0]), "light": light})
    stage.run(Tick(index=1, t=0.001, call=1, dt=1e-3), sim)
    sim.tracked = frame({"light": light})
    stage.run(Tick(index=5, t=0.005, call=5, dt=1e-3), sim)  # held between camera frames
    with pytest.raises(MembraneStageError, match="tick 30 .*untracked since t = 0.001 s"):
        stage.run(Tick(index=30, t=0.030, call=30, dt=1e-3), sim)


def test_unknown_config_key_refused(rig):
    with pytest.raises(MembraneStageError, match="bogus"):
        MembraneStage(rig, {"bogus": 1})
