"""The membrane in a world with instruments (grasp, release, suction, shafts, retina), its view and status, and its
stability: stiff free membranes, instruments that jump."""

from __future__ import annotations

import numpy as np
import pytest

from biomech import Instrument, MembraneParams, MembraneSolverParams, StepError, build_membrane
from biomech.membrane import ModelBuilder, tip_retina_force_mn
from tests.biomech.conftest import world_with

R = 12.0
SMALL = {"radius_mm": 1.2, "spacing_mm": 0.15}  # about 230 nodes


def pole(height: float) -> np.ndarray:
    return np.array([0.0, 0.0, -(R - height)])


def tool(kind: str, tip, jaw: float = 1.0, suction: float = 0.0, axis=(0.0, 0.0, -1.0)) -> Instrument:
    return Instrument(kind, np.asarray(tip, float), np.asarray(axis, float), radius_mm=0.32, length_mm=20.0,
                      jaw_opening=jaw, jaw_length_mm=1.2, port_offset_mm=0.3, suction=suction)


def test_forceps_grasp_when_closed_and_release_when_opened():
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    world, membrane = world_with(model, MembraneSolverParams(grasp_radius_mm=0.25), R)
    world.step(1e-3, {"tool": tool("forceps", pole(0.15), jaw=1.0)})
    assert membrane.status().grasped_nodes == 0
    world.step(1e-3, {"tool": tool("forceps", pole(0.15), jaw=0.0)})
    held = membrane.status().grasped_nodes
    assert 1 <= held <= 10
    for k in range(1, 300):  # lift 0.6 mm: the held nodes follow, the membrane comes off around them
        world.step(1e-3, {"tool": tool("forceps", pole(0.15 + 0.002 * k), jaw=0.0)})
    view, status = membrane.view(), membrane.status()
    assert np.linalg.norm(view.vertices_mm, axis=1).min() < R - 0.5
    assert view.detached.sum() >= held
    assert np.linalg.norm(status.grasp_force_mn) > 0.05
    # the grasp force is minus the tissue's pull on the held nodes: it points away from the retina (up, +z here)
    assert status.grasp_force_mn[2] > 0.9 * np.linalg.norm(status.grasp_force_mn)
    world.step(1e-3, {"tool": tool("forceps", pole(0.75), jaw=1.0)})
    status = membrane.status()
    assert status.grasped_nodes == 0 and np.all(status.grasp_force_mn == 0)


def test_suction_lifts_the_membrane_towards_the_port():
    """The tip 0.4 mm off the retina: its 0.32 mm ball clears the membrane (0.02 mm up), so only the suction can move
    it (at 0.25 mm the ball itself pushes the sheet about); the port, 0.3 mm behind the tip, is 0.68 mm above the
    membrane, within the 0.8 mm suction radius of the nodes below it."""
    params = MembraneParams(**SMALL, adhesion_strength_kpa=0.5)
    tip = pole(0.4)
    port = tip - 0.3 * np.array([0.0, 0.0, -1.0])
    radius = 0.8
    runs = {}
    for suction in (1.0, 0.0):
        model, _ = build_membrane(R, params)
        world, membrane = world_with(model, MembraneSolverParams(suction_force_mn=0.5, suction_radius_mm=radius), R)
        q0 = membrane.view().vertices_mm.astype(float)
        for _ in range(100):
            world.step(1e-3, {"tool": tool("vitrector", tip, suction=suction)})
        view = membrane.view()
        runs[suction] = q0, view.vertices_mm.astype(float), view.detached
    q0, q, detached = runs[1.0]
    assert np.linalg.norm(q, axis=1).min() < R - 0.1  # some nodes came off towards the port
    assert detached.sum() > 0
    # The nodes the pull reached at rest (within the suction radius of the port) all let go and went towards it.
    to_port = port - q0
    r0 = np.linalg.norm(to_port, axis=1)
    pulled = r0 < radius
    assert pulled.sum() >= 7  # the node below the port and its first ring at least
    r1 = np.linalg.norm(q - port, axis=1)
    # A node still held moves at most the adhesion's stretch at break, strength / stiffness = 0.5 / 250 = 0.002 mm;
    # a fifth of the lattice spacing (0.03 mm, 15 times that) is a move only a node that let go can make.
    assert np.all(r1[pulled] < r0[pulled] - 0.2 * SMALL["spacing_mm"]), (r0[pulled], r1[pulled])
    # The pull is straight at the port; the sheet held beyond the radius drags each node back and turns its path:
    # within 37 degrees (cosine 0.8) of the straight line.
    d = q - q0
    cos = np.einsum("ij,ij->i", d, to_port)[pulled] / (np.linalg.norm(d, axis=1)[pulled] * r0[pulled])
    assert np.all(cos > 0.8), cos
    # The control: no suction, nothing touching it, the membrane stays put (within the adhesion's stretch).
    c0, c, c_detached = runs[0.0]
    assert np.abs(c - c0).max() <= 0.002 and c_detached.sum() == 0


def test_vitrector_in_either_trocar_aspirates():
    """Suction is the shared instruments' business: a vitrector in the light's trocar pulls as one in the tool's."""
    params = MembraneParams(**SMALL, adhesion_strength_kpa=0.5)
    lifted = {}
    for trocar in ("tool", "light"):
        model, _ = build_membrane(R, params)
        world, membrane = world_with(model, MembraneSolverParams(suction_force_mn=0.5, suction_radius_mm=0.8), R)
        for _ in range(50):
            world.step(1e-3, {trocar: tool("vitrector", pole(0.25), suction=1.0)})
        lifted[trocar] = membrane.view().vertices_mm
    np.testing.assert_array_equal(lifted["tool"], lifted["light"])
    assert np.linalg.norm(lifted["tool"], axis=1).min() < R - 0.1


def test_shaft_is_not_passed():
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
    world, membrane = world_with(model)
    axis = np.array([0.0, 1.0, 0.0])
    for k in range(1, 101):  # a shaft lying along y, pressed 0.3 mm down into the sheet over 0.1 s
        shaft = Instrument("light_pipe", np.array([0.0, 0.8, 0.3 - 0.003 * k]), axis, radius_mm=0.2,
                           length_mm=1.6)
        world.step(1e-3, {"light": shaft})
    q = membrane.view().vertices_mm.astype(float)
    a, c = shaft.tip_mm, shaft.tip_mm - shaft.length_mm * axis
    u = np.clip((q - a) @ (c - a) / ((c - a) @ (c - a)), 0, 1)
    dist = np.linalg.norm(q - (a + u[:, None] * (c - a)), axis=1)
    assert dist.min() >= 0.2 - 1e-4
    assert q[:, 2].min() < -0.1  # the sheet was pushed down rather than passed through


def test_retina_is_not_passed_and_tip_force_is_reported():
    model, _ = build_membrane(R, MembraneParams(**SMALL, adhesion_strength_kpa=0.2))
    world, membrane = world_with(model, eye_radius_mm=R)
    pressed = Instrument("light_pipe", pole(0.1), np.array([0.0, 0.0, -1.0]), radius_mm=0.3, length_mm=2.0)
    away = tool("forceps", pole(3.0))
    for _ in range(20):
        world.step(1e-3, {"light": pressed, "tool": away})  # the light's tip ball 0.2 mm into the retina
    status = membrane.status()
    assert status.contact_force_mn["light"] == pytest.approx(50.0 * 0.2, rel=1e-4)
    assert status.contact_force_mn["tool"] == 0.0
    q = membrane.view().vertices_mm
    assert np.linalg.norm(q, axis=1).max() <= model.wall_radius_mm + 1e-4
    assert np.all(np.isfinite(q))


def test_tip_retina_force_is_linear_in_depth():
    assert tip_retina_force_mn([0, 0, -11.5], 0.3, 12.0, 50.0) == 0.0
    assert tip_retina_force_mn([0, 0, -11.8], 0.3, 12.0, 50.0) == pytest.approx(5.0)


@pytest.mark.parametrize("integrator, scale", [("implicit", 100.0), ("euler", 1.0)])
def test_free_rim_stays_stable(integrator, scale):
    """No adhesion, no pins: the seed had to pin the rim; here a disturbed free sheet just settles."""
    params = MembraneParams(**SMALL, stiffness_scale=scale, adhesion_stiffness_per_mm2=0.0)
    model, _ = build_membrane(R, params)
    world, membrane = world_with(model, MembraneSolverParams(integrator=integrator, tearing=False))
    q = membrane.state.particle_q.numpy()
    q += np.random.default_rng(1).normal(0.0, 0.01, q.shape).astype(np.float32)
    e = [membrane.energy()]
    for _ in range(200):
        world.step(1e-3, {})
        e.append(membrane.energy())
    assert np.all(np.isfinite(membrane.view().vertices_mm))
    assert e[-1] < 0.1 * e[0]
    assert max(e[10:]) <= e[0]  # (symplectic Euler's energy wobbles within a step or two, then only falls)


@pytest.mark.parametrize("integrator", ["implicit", "euler"])
def test_instrument_jumping_5_mm_in_one_tick_stays_stable_and_tears(integrator):
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    world, membrane = world_with(model, MembraneSolverParams(integrator=integrator), R)
    world.step(1e-3, {"tool": tool("forceps", pole(0.15), jaw=0.0)})
    assert membrane.status().grasped_nodes > 0
    before = membrane.view()
    assert len(before.triangles) == model.tri_count and membrane.status().torn_springs == 0
    for _ in range(101):  # 5 mm in one tick, then held there
        world.step(1e-3, {"tool": tool("forceps", pole(0.15) + np.array([0.0, 0.0, 5.0]), jaw=0.0)})
    view, status = membrane.view(), membrane.status()
    q = view.vertices_mm
    assert np.all(np.isfinite(q))
    assert np.linalg.norm(q, axis=1).max() <= model.wall_radius_mm + 1e-4
    assert np.abs(membrane.state.particle_qd.numpy()).max() < 1e4  # mm/s: nothing flung off
    assert status.torn_springs > 0  # the jump tore the grasped patch free
    # the tear's size: the rest lengths of the springs torn by strain (every structural rest is about the spacing)
    intact = membrane.state.spring_intact.numpy().astype(bool)
    structural = model.spring_kind_np == 0
    assert status.torn_length_mm == pytest.approx(status.torn_springs * 0.15, rel=0.03)
    assert status.torn_springs <= (~intact & structural).sum()
    # a tear is a hole: the view's triangles are exactly those whose three edges are intact, and its topology moved
    assert view.topology != before.topology and len(view.triangles) < len(before.triangles)
    e = {tuple(sorted(model.spring_indices_np[s])) for s in np.flatnonzero(intact & structural)}
    whole = [t for t in model.tri_indices_np if all(tuple(sorted((t[a], t[b]))) in e for a, b in ((0, 1), (1, 2),
                                                                                              (2, 0)))]
    np.testing.assert_array_equal(view.triangles, np.array(whole, dtype=np.int32))


def test_view_is_a_read_only_copy_pulled_on_demand():
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    world, membrane = world_with(model, eye_radius_mm=R)
    world.step(1e-3, {"tool": tool("forceps", pole(0.15), jaw=0.0)})
    v1 = membrane.view()
    assert v1.vertices_mm.shape == (model.particle_count, 3) and v1.vertices_mm.dtype == np.float32
    assert v1.triangles.shape == (model.tri_count, 3) and v1.triangles.dtype == np.int32
    assert v1.detached.shape == (model.particle_count,) and v1.detached.dtype == np.float32
    with pytest.raises(ValueError):
        v1.vertices_mm[0, 0] = 1.0
    for k in range(1, 20):
        world.step(1e-3, {"tool": tool("forceps", pole(0.15 + 0.01 * k), jaw=0.0)})
    v2 = membrane.view()
    assert not np.array_equal(v1.vertices_mm, v2.vertices_mm)  # v1 kept its instant
    np.testing.assert_array_equal(v2.vertices_mm, membrane.state.particle_q.numpy())
    assert v2.topology == v1.topology and v2.triangles is v1.triangles  # no tear: the same triangles, not re-read


def test_non_finite_instrument_refused():
    model, _ = build_membrane(R, MembraneParams(**SMALL))
    world, _ = world_with(model, eye_radius_mm=R)
    with pytest.raises(StepError, match="tool: pose is not finite"):
        world.step(1e-3, {"tool": tool("forceps", [np.nan, 0.0, -11.0])})
