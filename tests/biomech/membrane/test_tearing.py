"""Peeling and tearing: the peel force against the adhesion threshold, and tears exactly where strain exceeds it."""

from __future__ import annotations

import numpy as np
import pytest

from biomech import Instrument, MembraneSolverParams
from biomech.membrane import ModelBuilder, Tearing
from tests.biomech.conftest import strip, world_with


def forceps(tip, jaw: float, radius_mm: float = 0.05) -> Instrument:
    return Instrument("forceps", np.asarray(tip, float), np.array([0.0, 0.0, -1.0]), radius_mm=radius_mm,
                      length_mm=5.0, jaw_opening=jaw, jaw_length_mm=0.05)


@pytest.mark.parametrize("integrator", ["implicit", "euler"])
def test_peel_force_rises_to_the_adhesion_threshold_then_drops_as_the_front_advances(integrator):
    n, f_break = 12, 0.1  # nodes, mN
    model = strip(n, adhesion_break=f_break).finalize()
    world, membrane = world_with(model, MembraneSolverParams(integrator=integrator,
                                                             substeps=20 if integrator == "euler" else 1,
                                                             grasp_radius_mm=0.03, cg_iterations=40,
                                                             cg_tolerance=1e-5))
    world.step(1e-3, {"tool": forceps([0.0, 0.0, 0.0], 0.0)})  # the jaws close on node 0
    assert membrane.status().grasped_nodes == 1
    speed = 2.0  # mm/s, away from the retina
    forces, attached = [], []
    for k in range(1, 1500):
        world.step(1e-3, {"tool": forceps([0.0, 0.0, speed * k * 1e-3], 0.0)})
        forces.append(float(np.linalg.norm(membrane.status().grasp_force_mn)))
        attached.append(membrane.state.adhesion_intact.numpy().copy())
    forces, attached = np.array(forces), np.array(attached)
    # when each node let go (first step it is no longer attached)
    let_go = np.array([np.argmax(~attached[:, i].astype(bool)) if not attached[:, i].all() else -1 for i in range(n)])
    assert np.all(let_go[:6] > 0), "the first six nodes should have come off"
    assert np.all(np.diff(let_go[:6]) > 0), "the front advances one node after another"
    first = let_go[0]
    assert forces[first - 1] == pytest.approx(f_break, rel=0.05)  # just before node 0 lets go: the threshold
    assert np.all(np.diff(forces[: first - 1]) >= -1e-6)  # rising until then
    assert forces[first] < 0.7 * forces[first - 1]  # and dropping as it lets go
    for i in range(1, 5):  # each later release: the node at the front is at its threshold, and the nodes behind
        peak = forces[let_go[i] - 1]  # it already share some load (each below its own threshold), so 1-2x
        assert f_break < peak < 2.0 * f_break
        assert forces[let_go[i]: let_go[i] + 30].min() < 0.9 * peak  # the drop travels back through the springs


def sheet(nx: int, ny: int, spacing: float, tear_strain: float) -> ModelBuilder:
    b = ModelBuilder()
    pts = np.array([[i * spacing, j * spacing, 0.0] for j in range(ny) for i in range(nx)])
    tris = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            tris += [(a, a + 1, a + nx + 1), (a, a + nx + 1, a + nx)]
    b.add_membrane(pts, np.array(tris), 1e-6, 1e-4, 10.0, 0.5, tear_strain)
    return b


def test_tear_appears_where_strain_exceeds_the_threshold_and_nowhere_else():
    nx, ny, h, threshold = 9, 5, 0.1, 0.3
    model = sheet(nx, ny, h, threshold).finalize()
    state = model.state()
    q0 = model.particle_q0_np.astype(float)
    # stretch x by 1.5 between x = 0.35 and 0.45 mm only (one column of cells): strains there exceed 0.3
    x = q0[:, 0]
    q = q0.copy()
    q[:, 0] = np.where(x > 0.4, x + 0.05, x)
    state.particle_q.assign(q.astype(np.float32))
    tearing = Tearing(model)
    tearing.apply(state)
    s = model.spring_indices_np
    strain = np.linalg.norm(q[s[:, 1]] - q[s[:, 0]], axis=1) / model.spring_rest_np - 1.0
    structural = model.spring_kind_np == 0
    over = structural & (strain > threshold)
    intact = state.spring_intact.numpy().astype(bool)
    assert over.sum() > 0
    assert not np.any(intact[over]), "every spring past the threshold tears"
    tri_ok = tearing.tri_intact.numpy().astype(bool)
    # the triangles that lost an over-strained edge are exactly the ones gone
    tri_edges = np.sort(model.tri_indices_np, axis=1)
    over_edges = {tuple(sorted(e)) for e in s[over].tolist()}
    lost = np.array([any(tuple(sorted((t[a], t[b]))) in over_edges for a, b in ((0, 1), (1, 2), (0, 2)))
                     for t in tri_edges])
    np.testing.assert_array_equal(~tri_ok, lost)
    # springs that tore are the over-strained ones, plus those left with no intact triangle or (bending) missing one
    for sp in np.flatnonzero(structural & ~over):
        assert intact[sp] or not any(tri_ok[t] for t in model_spring_tris(model, sp))
    assert len(tearing.intact_triangles()) == tri_ok.sum()
    # nothing tore away from the stretched column
    xs = q0[s[:, 0], 0], q0[s[:, 1], 0]
    far = (np.maximum(*xs) < 0.3) | (np.minimum(*xs) > 0.5)
    assert np.all(intact[far])
    assert tearing.torn_count() == over.sum()


def model_spring_tris(model, s: int) -> list[int]:
    return [int(t) for t in model.spring_tris.numpy()[s] if t >= 0]


def test_pulled_sheet_tears_only_in_its_weak_band():
    nx, ny, h = 11, 4, 0.1
    b = sheet(nx, ny, h, tear_strain=10.0)
    q0 = np.array(b._q)
    for s, (i, j) in enumerate(b._springs):  # a weak band of cells at x in [0.4, 0.5]: softer, tearing sooner
        lo, hi = sorted((q0[i, 0], q0[j, 0]))
        if b._spring_kind[s] == 0 and lo >= 0.4 - 1e-9 and hi <= 0.5 + 1e-9 and hi > lo:
            b._spring_k[s] = 2.0
            b._spring_tear[s] = 0.25
    for i in range(len(q0)):
        b._fixed[i] = q0[i, 0] < 1e-9
    model = b.finalize()
    world, membrane = world_with(model, MembraneSolverParams(integrator="implicit", cg_iterations=40))
    right = np.flatnonzero(np.abs(q0[:, 0] - (nx - 1) * h) < 1e-9)
    membrane.grasp_nodes(right, [1.0, 0.15, 0.0])
    for k in range(1, 400):  # pull the right edge 0.4 mm along +x: closed jaws with no shaft (radius 0)
        world.step(1e-3, {"tool": forceps([1.0 + 1e-3 * k, 0.15, 0.0], 0.0, radius_mm=0.0)})
    intact = membrane.state.spring_intact.numpy().astype(bool)
    s = model.spring_indices_np
    lo = np.minimum(q0[s[:, 0], 0], q0[s[:, 1], 0])
    hi = np.maximum(q0[s[:, 0], 0], q0[s[:, 1], 0])
    in_band = (lo >= 0.4 - 1e-9) & (hi <= 0.5 + 1e-9)
    assert (~intact).sum() > 0, "the pull tears the sheet"
    structural = model.spring_kind_np == 0
    assert np.all(intact[structural & ~in_band]), "only edges in the weak band go"
    gone = ~membrane.tearing.tri_intact.numpy().astype(bool)
    cx = q0[model.tri_indices_np, 0].mean(axis=1)
    assert gone.sum() > 0 and np.all((cx[gone] > 0.4) & (cx[gone] < 0.5)), "only triangles in the band go"

