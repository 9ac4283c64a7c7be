"""Behaviour unchanged by the split into instruments, world and tissue: the scripted surgery of ``drives.py`` gives,
bit for bit, the node positions the previous implementation gave.

The expected values were produced by the one-membrane code before the split (commit a2b71f9, ``MembraneSim``) running
the same ``drives.py``: ``cd <checkout of a2b71f9> && PYTHONPATH=. python hash_old.py``, where ``hash_old.py`` steps
``MembraneSim(model, SimParams(integrator=..., **SOLVER), eye_radius_mm=R)`` with ``sim.step(DT, tool, light)`` and
hashes ``sim.vertices()`` (float32) at the checkpoints, as :func:`run` does here through the new API.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from biomech import Instrument, Membrane, MembraneParams, MembraneSolverParams, World, build_membrane
from tests.biomech.membrane import drives as D

# a2b71f9: sha256 of the float32 positions at CHECKPOINTS, torn springs, detached nodes, intact triangles, and the
# light pipe's tip force on the retina (mN) at the end
EXPECTED = {
    "euler": ("327843ef5639e1ec6991a36f921e0b21268184685d1d6ca566da15a13613aacb", 111, 241, 327, 35.00000000000006),
    "implicit": ("5e6cfb72c8609b7534802a93099ff326517adaacfaf197e07934dc2ca65206cc", 86, 236, 339, 35.00000000000006),
}


def run(integrator: str) -> tuple:
    model, _ = build_membrane(D.R, MembraneParams(**D.TISSUE))
    world = World(model.device)
    membrane = world.add(Membrane(model, MembraneSolverParams(integrator=integrator, **D.SOLVER), eye_radius_mm=D.R))
    h = hashlib.sha256()
    for k in range(D.TICKS):
        world.step(D.DT, {n: (None if kw is None else Instrument(**kw)) for n, kw in D.instruments(k).items()})
        if k in D.CHECKPOINTS:
            h.update(membrane.view().vertices_mm.astype(np.float32).tobytes())
    view, status = membrane.view(), membrane.status()
    return (h.hexdigest(), status.torn_springs, int(view.detached.sum()), len(view.triangles),
            status.contact_force_mn["light"])


@pytest.mark.parametrize("integrator", ["euler", "implicit"])
def test_scripted_surgery_matches_the_previous_implementation_bit_for_bit(integrator):
    assert run(integrator) == EXPECTED[integrator]
