"""Enhanced ChainMail: the parallel kernels (one thread an element, run on the CPU device here) and the serial ones
(one thread walking the blocks) equal the sequential reference (largest violation first, plain Python) bit for bit on
small inhomogeneous lattices; no link violates its limits after a propagation or a relaxation; a rigid inclusion
moves as a whole; a pull the attachments cannot allow is refused, not forced."""

from __future__ import annotations

import numpy as np
import pytest

from biomech.vitreous import (
    UNIT_MM,
    ChainMail,
    Lattice,
    link_limits,
    link_violations,
    propagate_reference,
)
from biomech.vitreous.chainmail import RETRIES


def inhomogeneous(n: int, seed: int, spacing: float = 0.5) -> Lattice:
    """A cube of random per-element limits (soft and stiff side by side), some elements missing."""
    rng = np.random.default_rng(seed)
    m = n**3
    lat = Lattice.box(n, spacing, min_ratio=rng.uniform(0.55, 1.0, m), max_ratio=rng.uniform(1.0, 1.6, m),
                      shear_ratio=rng.uniform(0.0, 0.35, m))
    lat.inside = rng.uniform(size=m) > 0.08
    return lat


def run_warp(lat: Lattice, serial: bool, sponsors, moves_units, held=None, retries=RETRIES):
    model = lat.finalize("cpu")
    state = model.state()
    cm = ChainMail(model, serial=serial)
    if held is not None:
        cm.fixed.assign(held.astype(np.int32))
    x0 = state.pos.numpy().astype(np.int64).copy()
    cm.set_sponsors(sponsors, x0[sponsors] + moves_units)
    result = cm.propagate(state, retries=retries)
    return model, x0, state.pos.numpy().astype(np.int64).copy(), state.alive.numpy().astype(bool), result


def reference(lat: Lattice, x0, sponsors, moves_units, held=None):
    lo, hi, sh = link_limits(lat, round(lat.spacing_mm / UNIT_MM))
    m = lat.n**3
    return propagate_reference(lat.n, x0, lat.inside, np.zeros(m, bool) if held is None else held, lo, hi, sh,
                               sponsors, x0[sponsors] + moves_units)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parallel_and_serial_kernels_equal_the_sequential_reference(seed):
    lat = inhomogeneous(9, seed)
    rng = np.random.default_rng(100 + seed)
    alive = np.flatnonzero(lat.inside)
    sponsors = rng.choice(alive, 2, replace=False)
    # the two sponsors move together (a consistent pair), along a direction of every axis at once
    move = np.rint(rng.uniform(-1, 1, 3) / np.linalg.norm(rng.uniform(-1, 1, 3)) * 0.6 / UNIT_MM).astype(np.int64)
    moves = np.stack([move, move])
    results = {s: run_warp(lat, s, sponsors, moves) for s in (True, False)}
    model, x0, serial_q, alive_mask, res = results[True]
    ref = reference(lat, x0, sponsors, moves)
    assert not ref.refused and res.accepted == 1.0 and res.conflicts == 0
    assert np.array_equal(serial_q, results[False][2])
    assert np.array_equal(serial_q, ref.positions)
    moved = np.any(serial_q != x0, axis=1)
    assert moved.sum() > 20  # the move reached well past the sponsors
    lo, hi, sh = link_limits(lat, model.h_units)
    assert link_violations(lat.n, serial_q, alive_mask, lo, hi, sh) == 0


def test_only_what_the_move_reaches_moves_and_each_by_the_least():
    """ChainMail's 'just enough': an element moves only if a link would break, and any other feasible placement
    that keeps the sponsor's move moves it at least as far (checked against the slack of its link to the sponsor)."""
    lat = Lattice.box(9, 0.5, min_ratio=0.8, max_ratio=1.2, shear_ratio=0.2)
    e = int(lat.index(4, 4, 4))
    move = np.array([[int(0.3 / UNIT_MM), 0, 0]])
    model, x0, q, alive, _ = run_warp(lat, True, [e], move)
    d = q - x0
    h = model.h_units
    # along +x: each element ahead is pushed by the move less the slack of each link between (0.2 h compression)
    for k in range(1, 5):
        f = int(lat.index(4 + k, 4, 4))
        assert d[f, 0] == max(0, move[0, 0] - k * round(0.2 * h))
    # behind: pulled by the move less the stretch slack
    b = int(lat.index(3, 4, 4))
    assert d[b, 0] == max(0, move[0, 0] - round(0.2 * h))
    # far away, nothing moved
    assert np.all(d[int(lat.index(0, 0, 0))] == 0)
    assert np.count_nonzero(np.any(d != 0, axis=1)) < lat.n**3 // 2


def test_a_pull_the_attachments_cannot_allow_is_refused_and_halved():
    """An element three links from a held wall pulled further than the links' stretch allows: the reference refuses
    the full move, the kernels halve it until it fits, and no link is left broken."""
    lat = Lattice.box(8, 0.5, min_ratio=0.9, max_ratio=1.1, shear_ratio=0.1)
    held = np.zeros(lat.n**3, bool)
    held[lat.index(0, np.arange(8)[:, None], np.arange(8)[None, :]).ravel()] = True  # the x = 0 face
    e = int(lat.index(3, 4, 4))
    h = round(lat.spacing_mm / UNIT_MM)
    # allowed: 3 links x 0.1 h of stretch; asked: 4 of them
    move = np.array([[4 * round(0.1 * h), 0, 0]])
    for serial in (True, False):
        model, x0, q, alive, res = run_warp(lat, serial, [e], move, held)
        ref = reference(lat, x0, [e], move, held)
        assert ref.refused
        assert res.refused_units > 0 and res.accepted == 0.5
        assert q[e, 0] - x0[e, 0] == move[0, 0] // 2
        lo, hi, sh = link_limits(lat, model.h_units)
        assert link_violations(lat.n, q, alive, lo, hi, sh) == 0
        assert np.array_equal(q[held], x0[held])
    # the halved move is what the reference does with it, element for element
    ref = reference(lat, x0, [e], move // 2, held)
    assert not ref.refused and np.array_equal(q, ref.positions)


@pytest.mark.parametrize("retries", [0, 1, 2, 3])
def test_a_refused_pull_is_halved_only_as_often_as_asked(retries):
    """The same wall three links away, a pull that fits at an eighth of it, not at a quarter: three halvings reach
    the eighth; fewer leave every element where it was, the refusal reported either way (the suction's draws take one
    halving, ``vitreous.DRAW_RETRIES``)."""
    lat = Lattice.box(8, 0.5, min_ratio=0.9, max_ratio=1.1, shear_ratio=0.1)
    held = np.zeros(lat.n**3, bool)
    held[lat.index(0, np.arange(8)[:, None], np.arange(8)[None, :]).ravel()] = True
    e = int(lat.index(3, 4, 4))
    h = round(lat.spacing_mm / UNIT_MM)
    move = np.array([[8 * 3 * round(0.1 * h) - 8, 0, 0]])  # an eighth fits within 3 links x 0.1 h; a quarter not
    for serial in (True, False):
        model, x0, q, alive, res = run_warp(lat, serial, [e], move, held, retries=retries)
        assert res.refused_units > 0
        if retries == 3:
            assert res.accepted == 0.125 and q[e, 0] - x0[e, 0] == move[0, 0] // 8
        else:
            assert res.accepted == 0.0 and np.array_equal(q, x0)
    with pytest.raises(ValueError, match="retries"):
        ChainMail(lat.finalize("cpu"), serial=True).propagate(lat.finalize("cpu").state(), retries=RETRIES + 1)


def test_a_rigid_inclusion_moves_as_a_whole_and_is_not_torn():
    n = 10
    lat = Lattice.box(n, 0.5, min_ratio=0.7, max_ratio=1.4, shear_ratio=0.3)
    g = np.arange(3, 6)
    block = lat.index(g[:, None, None], g[None, :, None], g[None, None, :]).ravel()
    lat.min_ratio[block], lat.max_ratio[block], lat.shear_ratio[block] = 1.0, 1.0, 0.0
    lat.modulus_pa[block] = np.inf
    # pushed from outside: a soft element next to the block driven into it, then pulled from inside
    for sponsor, move in ((int(lat.index(2, 4, 4)), (int(0.9 / UNIT_MM), int(0.2 / UNIT_MM), 0)),
                          (int(lat.index(4, 4, 4)), (0, int(-0.7 / UNIT_MM), int(0.4 / UNIT_MM)))):
        moves = np.array([move])
        model, x0, q, alive, res = run_warp(lat, True, [sponsor], moves)
        ref = reference(lat, x0, [sponsor], moves)
        assert np.array_equal(q, ref.positions) and res.accepted == 1.0
        d = q[block] - x0[block]
        assert np.all(d == d[0]) and np.any(d[0] != 0)  # one translation, exactly: nothing inside it stretched
        lo, hi, sh = link_limits(lat, model.h_units)
        assert link_violations(lat.n, q, alive, lo, hi, sh) == 0


@pytest.mark.parametrize("serial", [True, False])
def test_relaxation_keeps_every_link_and_returns_towards_rest(serial):
    lat = inhomogeneous(8, 5)
    model = lat.finalize("cpu")
    state = model.state()
    cm = ChainMail(model, serial=serial)
    x0 = state.pos.numpy().astype(np.int64).copy()
    e = int(np.flatnonzero(lat.inside)[200])
    cm.set_sponsors([e], x0[[e]] + np.array([[int(0.5 / UNIT_MM), int(0.3 / UNIT_MM), 0]]))
    assert cm.propagate(state).accepted == 1.0
    lo, hi, sh = link_limits(lat, model.h_units)
    worst = [np.abs(state.pos.numpy().astype(np.int64) - x0).max()]
    for _ in range(60):
        cm.relax(state, alpha=0.2)
        q = state.pos.numpy().astype(np.int64)
        assert link_violations(lat.n, q, state.alive.numpy().astype(bool), lo, hi, sh) == 0
        worst.append(np.abs(q - x0).max())
    assert worst[-1] < 0.05 * worst[0] and worst[-1] == cm.max_disp_units
    assert np.all(np.diff(worst[5:]) <= 0)


def test_serial_and_parallel_relaxation_agree():
    lat = inhomogeneous(8, 7)
    out = []
    for serial in (True, False):
        model = lat.finalize("cpu")
        state = model.state()
        cm = ChainMail(model, serial=serial)
        x0 = state.pos.numpy().astype(np.int64).copy()
        e = int(np.flatnonzero(lat.inside)[150])
        cm.set_sponsors([e], x0[[e]] + np.array([[0, int(-0.6 / UNIT_MM), int(0.2 / UNIT_MM)]]))
        cm.propagate(state)
        for _ in range(10):
            cm.relax(state, alpha=0.3)
        out.append(state.pos.numpy().copy())
    assert np.array_equal(out[0], out[1])
