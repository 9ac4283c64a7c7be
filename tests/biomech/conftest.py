"""Small membranes for the biomech tests (built fresh; Warp compiles its kernels once, into ~/.cache/warp)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING


@pytest.fixture(scope="session", autouse=True)
def _warp():
    wp.init()


def chain(n: int, k: float, m: float, spacing: float = 1.0, damping: float = 0.0, gravity=(0.0, 0.0, 0.0)):
    """A vertical chain: node 0 pinned at the origin, nodes 1..n-1 hanging below along -z, springs between."""
    from biomech.membrane import ModelBuilder

    b = ModelBuilder(gravity=gravity)
    for i in range(n):
        b.add_particle([0.0, 0.0, -i * spacing], m, damping, fixed=(i == 0))
    for i in range(n - 1):
        b.add_spring(i, i + 1, k)
    return b


def strip(n: int, spacing: float = 0.1, k: float = 20.0, m: float = 1e-6, damping: float = 2e-4,
          adhesion_k: float = 5.0, adhesion_break: float = 0.1):
    """A row of ``n`` nodes along +x at z = 0, each held by adhesion; springs between neighbours."""
    from biomech.membrane import ModelBuilder

    b = ModelBuilder()
    for i in range(n):
        b.add_particle([i * spacing, 0.0, 0.0], m, damping, adhesion_stiffness=adhesion_k,
                       adhesion_break_mn=adhesion_break)
    for i in range(n - 1):
        b.add_spring(i, i + 1, k)
    return b


def world_with(model, params=None, eye_radius_mm: float = 0.0):
    """A world on the model's device holding one membrane: ``(world, membrane)``."""
    from biomech import Membrane, MembraneSolverParams, World

    world = World(model.device)
    membrane = world.add(Membrane(model, params or MembraneSolverParams(), eye_radius_mm))
    return world, membrane


def zero_crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Times at which ``x`` crosses zero upwards, linearly interpolated."""
    i = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
