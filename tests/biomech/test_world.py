"""The world: tissues stepped together on the shared instruments, captured graphs equal to direct launches."""

from __future__ import annotations

import numpy as np
import pytest

from biomech import (
    BiomechError,
    Instrument,
    Membrane,
    MembraneParams,
    MembraneSolverParams,
    StepError,
    Tissue,
    World,
    build_membrane,
)
from mechanical.errors import OcusimError
from tests.biomech.membrane import drives as D


def surgery(world: World, ticks: int = 200) -> None:
    for k in range(ticks):
        world.step(D.DT, {n: (None if kw is None else Instrument(**kw)) for n, kw in D.instruments(k).items()})


def membrane(integrator: str = "implicit") -> Membrane:
    model, _ = build_membrane(D.R, MembraneParams(**D.TISSUE))
    return Membrane(model, MembraneSolverParams(integrator=integrator, **D.SOLVER), eye_radius_mm=D.R)


def test_a_membrane_is_a_tissue():
    assert isinstance(membrane(), Tissue)


@pytest.mark.parametrize("integrator", ["euler", "implicit"])
def test_two_tissues_on_one_set_of_instruments_each_move_as_if_alone(integrator):
    alone = World()
    one = alone.add(membrane(integrator))
    surgery(alone)
    both = World()
    a, b = both.add(membrane(integrator)), both.add(membrane(integrator))
    surgery(both)
    q = one.view().vertices_mm
    np.testing.assert_array_equal(a.view().vertices_mm, q)
    np.testing.assert_array_equal(b.view().vertices_mm, q)
    assert a.status().torn_springs == b.status().torn_springs == one.status().torn_springs > 0


def test_captured_ticks_equal_direct_launches():
    graph, direct = World(use_graph=True), World(use_graph=False)
    m_graph, m_direct = graph.add(membrane()), direct.add(membrane())
    surgery(graph)
    surgery(direct)
    assert len(graph._graphs) > 0 and len(direct._graphs) == 0
    np.testing.assert_array_equal(m_graph.view().vertices_mm, m_direct.view().vertices_mm)


@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf")])
def test_bad_dt_refused(dt):
    world = World()
    world.add(membrane())
    with pytest.raises(StepError, match="dt = "):
        world.step(dt, {})


def test_a_tissue_is_added_once():
    world = World()
    m = world.add(membrane())
    with pytest.raises(StepError, match="membrane: already in the world") as e:
        world.add(m)
    assert isinstance(e.value, BiomechError) and isinstance(e.value, OcusimError)
