"""Building the membrane: the default layout, and bad input refused at build time naming the item."""

from __future__ import annotations

import math

import numpy as np
import pytest

from biomech import ModelError
from biomech.membrane import MembraneParams, ModelBuilder, build_membrane


def triangle_builder(p2=(0.0, 1.0, 0.0)) -> ModelBuilder:
    b = ModelBuilder()
    for p in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], p2):
        b.add_particle(p, 1e-6)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        b.add_spring(i, j, 1.0)
    b.add_triangle(0, 1, 2)
    return b


def test_default_membrane_lies_on_the_retina_over_the_pole():
    model, uv = build_membrane(12.0)
    assert 1400 <= model.particle_count <= 1600
    q = model.particle_q0_np.astype(float)
    r = np.linalg.norm(q, axis=1)
    np.testing.assert_allclose(r, 12.0 - MembraneParams().offset_mm, atol=1e-4)
    # geodesic distance from the pole equals the polar-map radius
    np.testing.assert_allclose((12.0 - 0.02) * np.arccos(-q[:, 2] / r), np.hypot(*uv.T), atol=1e-3)
    assert q[:, 2].max() < -11.5
    # every structural rest length is about the lattice spacing
    s = model.spring_indices_np[model.spring_kind_np == 0]
    lengths = np.linalg.norm(q[s[:, 1]] - q[s[:, 0]], axis=1)
    np.testing.assert_allclose(lengths, 0.148, rtol=0.015)  # the polar map shrinks circles by sin(t)/t
    # the adhesion map is stronger over the vessels
    assert model.adhesion_break_np.max() > 2.5 * np.median(model.adhesion_break_np)


def test_valid_triangle_builds():
    model = triangle_builder().finalize()
    assert (model.particle_count, model.spring_count, model.tri_count) == (3, 3, 1)


@pytest.mark.parametrize("p2, match", [((2.0, 0.0, 0.0), "triangle 0: area"), ((0.0, 0.0, math.nan), "position")])
def test_degenerate_or_non_finite_triangle_refused(p2, match):
    with pytest.raises(ModelError, match=match):
        triangle_builder(p2).finalize()


def test_repeated_node_and_out_of_range_refused():
    b = triangle_builder()
    b.add_triangle(0, 0, 1)
    with pytest.raises(ModelError, match="triangle 1: .*repeat"):
        b.finalize()
    b = triangle_builder()
    b.add_spring(0, 7, 1.0, rest_mm=1.0)
    with pytest.raises(ModelError, match="spring 3: .*out of range"):
        b.finalize()


@pytest.mark.parametrize("change, match", [
    (lambda b: b.add_spring(0, 1, -1.0), "spring 3: stiffness = -1.0"),
    (lambda b: b.add_particle([5.0, 0, 0], 0.0), "node 3: mass_kg = 0.0"),
    (lambda b: b.add_particle([5.0, 0, 0], 1e-6, damping=-1.0), "node 3: damping"),
    (lambda b: b.add_particle([5.0, 0, 0], 1e-6, adhesion_stiffness=1.0, adhesion_break_mn=0.0),
     "node 3: adhesion_break_mn"),
    (lambda b: b.add_spring(0, 1, 1.0, rest_mm=0.0), "spring 3: rest_mm"),
    (lambda b: b.add_spring(0, 1, 1.0, tear_strain=-0.1), "spring 3: tear_strain"),
])
def test_parameter_out_of_range_refused(change, match):
    b = triangle_builder()
    change(b)
    with pytest.raises(ModelError, match=match):
        b.finalize()


def test_triangle_without_edge_spring_refused():
    b = ModelBuilder()
    for p in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]):
        b.add_particle(p, 1e-6)
    b.add_triangle(0, 1, 2)
    with pytest.raises(ModelError, match="triangle 0: edge"):
        b.finalize()


@pytest.mark.parametrize("values, match", [({"stiffness_n_per_m": -1.0}, "stiffness_n_per_m"),
                                           ({"areal_density_kg_per_mm2": 0.0}, "areal_density"),
                                           ({"spacing_mm": 5.0}, "spacing_mm"),
                                           ({"bogus": 1.0}, "bogus: unknown")])
def test_membrane_params_out_of_range_refused(values, match):
    with pytest.raises(ModelError, match=match):
        build_membrane(12.0, MembraneParams.from_dict(values))
