"""Instruments (grasp, release, suction, shafts, retina) and stability: stiff free membranes, instruments that jump."""

from __future__ import annotations

import numpy as np
import pytest

from biomech.contact import tip_retina_force_mn
from biomech.simulation import Instrument, MembraneSim, SimParams
from biomech.tissue import MembraneParams, build_membrane

R = 12.0
SMALL = {"radius_mm": 1.2, "spacing_mm": 0.15}  # about 230 nodes


def pole(height: float) -> np.ndarray:
    return np.array([0.0, 0.0, -(R - height)])


def tool(kind: str, tip, jaw: float = 1.0, suction: float = 0.0, axis=(0.0, 0.0, -1.0)) -> Instrument:
    return Instrument(kind, np.asarray(tip, float), np.asarray(axis, float), radius_mm=0.32, length_mm=20.0,
                      jaw_opening=jaw, jaw_length_mm=1.2, port_offset_mm=0.3, suction=suction)


def test_forceps_grasp_when_closed_and_release_when_opened():
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    sim = MembraneSim(model, SimParams(grasp_radius_mm=0.25), eye_radius_mm=R)
    sim.step(1e-3, tool("forceps", pole(0.15), jaw=1.0))
    assert sim.grasped_count == 0
    sim.step(1e-3, tool("forceps", pole(0.15), jaw=0.0))
    held = sim.grasped_count
    assert 1 <= held <= 10
    for k in range(1, 300):  # lift 0.6 mm: the held nodes follow, the membrane comes off around them
        sim.step(1e-3, tool("forceps", pole(0.15 + 0.002 * k), jaw=0.0))
    q = sim.vertices()
    assert np.linalg.norm(q, axis=1).min() < R - 0.5
    assert sim.detached().sum() >= held
    assert np.linalg.norm(sim.grasp_force_mn) > 0.05
    sim.step(1e-3, tool("forceps", pole(0.75), jaw=1.0))
    assert sim.grasped_count == 0 and np.all(sim.grasp_force_mn == 0)


def test_suction_lifts_the_membrane_towards_the_port():
    params = MembraneParams(**SMALL, adhesion_strength_kpa=0.5)
    model, _ = build_membrane(R, params)
    sim = MembraneSim(model, SimParams(suction_force_mn=0.5, suction_radius_mm=0.8), eye_radius_mm=R)
    for _ in range(100):
        sim.step(1e-3, tool("vitrector", pole(0.25), suction=1.0))  # the port is 0.3 mm behind the tip
    q = sim.vertices()
    port = pole(0.25) - 0.3 * np.array([0.0, 0.0, -1.0])
    assert np.linalg.norm(q, axis=1).min() < R - 0.1  # some nodes came off towards the port
    assert sim.detached().sum() > 0
    near = np.linalg.norm(q - port, axis=1) < 0.8
    assert near.any()


def test_shaft_is_not_passed():
    from biomech.model import ModelBuilder

    b = ModelBuilder()
    for i in range(11):
        for j in range(11):
            b.add_particle([0.1 * i - 0.5, 0.1 * j - 0.5, 0.0], 1e-6, 1e-4, fixed=(i in (0, 10)))
    for i in range(11):
        for j in range(11):
            a = 11 * i + j
            if j < 10:
                b.add_spring(a, a + 1, 10.0)
            if i < 10:
                b.add_spring(a, a + 11, 10.0)
    model = b.finalize()
    sim = MembraneSim(model, SimParams())
    axis = np.array([0.0, 1.0, 0.0])
    for k in range(1, 101):  # a shaft lying along y, pressed 0.3 mm down into the sheet over 0.1 s
        shaft = Instrument("light_pipe", np.array([0.0, 0.8, 0.3 - 0.003 * k]), axis, radius_mm=0.2,
                           length_mm=1.6)
        sim.step(1e-3, None, shaft)
    q = sim.vertices().astype(float)
    a, c = shaft.tip_mm, shaft.tip_mm - shaft.length_mm * axis
    u = np.clip((q - a) @ (c - a) / ((c - a) @ (c - a)), 0, 1)
    dist = np.linalg.norm(q - (a + u[:, None] * (c - a)), axis=1)
    assert dist.min() >= 0.2 - 1e-4
    assert q[:, 2].min() < -0.1  # the sheet was pushed down rather than passed through


def test_retina_is_not_passed_and_tip_force_is_reported():
    model, _ = build_membrane(R, MembraneParams(**SMALL, adhesion_strength_kpa=0.2))
    sim = MembraneSim(model, SimParams(), eye_radius_mm=R)
    pressed = Instrument("light_pipe", pole(0.1), np.array([0.0, 0.0, -1.0]), radius_mm=0.3, length_mm=2.0)
    for _ in range(20):
        sim.step(1e-3, None, pressed)  # the tip ball 0.2 mm into the retina, through the membrane
    assert sim.contact_force_mn["light"] == pytest.approx(50.0 * 0.2, rel=1e-4)
    assert np.linalg.norm(sim.vertices(), axis=1).max() <= model.wall_radius_mm + 1e-4
    assert np.all(np.isfinite(sim.vertices()))


def test_tip_retina_force_is_linear_in_depth():
    assert tip_retina_force_mn([0, 0, -11.5], 0.3, 12.0, 50.0) == 0.0
    assert tip_retina_force_mn([0, 0, -11.8], 0.3, 12.0, 50.0) == pytest.approx(5.0)


@pytest.mark.parametrize("integrator, scale", [("implicit", 100.0), ("euler", 1.0)])
def test_free_rim_stays_stable(integrator, scale):
    """No adhesion, no pins: the seed had to pin the rim; here a disturbed free sheet just settles."""
    params = MembraneParams(**SMALL, stiffness_scale=scale, adhesion_stiffness_per_mm2=0.0)
    model, _ = build_membrane(R, params)
    sim = MembraneSim(model, SimParams(integrator=integrator, tearing=False))
    q = sim.state.particle_q.numpy()
    q += np.random.default_rng(1).normal(0.0, 0.01, q.shape).astype(np.float32)
    e = [sim.energy()]
    for _ in range(200):
        sim.step(1e-3)
        e.append(sim.energy())
    assert np.all(np.isfinite(sim.vertices()))
    assert e[-1] < 0.1 * e[0]
    assert max(e[10:]) <= e[0]  # (symplectic Euler's energy wobbles within a step or two, then only falls)


@pytest.mark.parametrize("integrator", ["implicit", "euler"])
def test_instrument_jumping_5_mm_in_one_tick_stays_stable(integrator):
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    sim = MembraneSim(model, SimParams(integrator=integrator), eye_radius_mm=R)
    sim.step(1e-3, tool("forceps", pole(0.15), jaw=0.0))
    assert sim.grasped_count > 0
    sim.step(1e-3, tool("forceps", pole(0.15) + np.array([0.0, 0.0, 5.0]), jaw=0.0))  # 5 mm in one tick
    for _ in range(100):
        sim.step(1e-3, tool("forceps", pole(0.15) + np.array([0.0, 0.0, 5.0]), jaw=0.0))
    q = sim.vertices()
    assert np.all(np.isfinite(q))
    assert np.linalg.norm(q, axis=1).max() <= model.wall_radius_mm + 1e-4
    assert np.abs(sim.state.particle_qd.numpy()).max() < 1e4  # mm/s: nothing flung off
    assert sim.tearing.torn_count() > 0  # the jump tore the grasped patch free


def test_non_finite_instrument_refused():
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    sim = MembraneSim(model, SimParams(), eye_radius_mm=R)
    with pytest.raises(ValueError, match="tool: pose is not finite"):
        sim.step(1e-3, tool("forceps", [np.nan, 0.0, -11.0]))
