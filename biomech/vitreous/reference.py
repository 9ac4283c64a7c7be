"""The sequential Enhanced ChainMail (Schill, Gibson, Bender & Männer, MICCAI 1998), in plain Python: the reference
the Warp kernels are compared with, on small lattices.

Sponsors move; every neighbour a moved element leaves outside its link limits becomes a candidate, and
candidates are processed largest violation first (a heap): each moves, per axis, just onto the limit its sponsor's
link allows (pushed on the way its sponsor went), and its own neighbours become candidates. An element held to the
retina that would have to move is a refusal. It is written from the algorithm's description, not from the kernels:
one element at a time, one link at a time, floats nowhere.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

__all__ = ["ReferenceResult", "propagate_reference", "link_violations"]


@dataclass(frozen=True)
class ReferenceResult:
    """``positions``: (n³, 3) int64 after propagation (the input's when ``refused``); ``refused``: an attachment or a
    sponsor would have had to move; ``moves``: elements moved (a count of heap pops that moved something)."""

    positions: np.ndarray
    refused: bool
    moves: int


def _neighbours(e: int, n: int):
    """(neighbour, axis, +1 if the neighbour is ``e + e_axis`` else -1) for each face neighbour inside the cube."""
    i, j, k = e // (n * n), (e // n) % n, e % n
    c = (i, j, k)
    for d in range(3):
        for s in (1, -1):
            g = list(c)
            g[d] += s
            if 0 <= g[d] < n:
                yield (g[0] * n + g[1]) * n + g[2], d, s


def _box(q_sponsor: np.ndarray, sponsor: int, e: int, d: int, s: int, lo, hi, sh):
    """The box (lower, upper per axis) element ``e`` must lie in for its link to ``sponsor`` to hold; ``e`` is
    ``sponsor + s * e_d``."""
    owner = sponsor if s == 1 else e
    lower = np.empty(3, np.int64)
    upper = np.empty(3, np.int64)
    for a in range(3):
        if a == d:
            if s == 1:  # e - sponsor in [lo, hi]
                lower[a], upper[a] = q_sponsor[a] + lo[owner, d], q_sponsor[a] + hi[owner, d]
            else:  # sponsor - e in [lo, hi]
                lower[a], upper[a] = q_sponsor[a] - hi[owner, d], q_sponsor[a] - lo[owner, d]
        else:
            lower[a], upper[a] = q_sponsor[a] - sh[owner, d], q_sponsor[a] + sh[owner, d]
    return lower, upper


def _pushed(q_e: np.ndarray, moved: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Where element ``e`` goes when a sponsor that moved by ``moved`` (sign per axis) leaves it outside ``[lower,
    upper]``: an axis the sponsor moved up pushes it up onto ``lower``, one moved down onto ``upper``; a move
    outwards never pulls anything back."""
    new = q_e.copy()
    for a in range(3):
        if moved[a] > 0 and q_e[a] < lower[a]:
            new[a] = lower[a]
        elif moved[a] < 0 and q_e[a] > upper[a]:
            new[a] = upper[a]
    return new


def propagate_reference(n: int, positions: np.ndarray, alive: np.ndarray, held: np.ndarray, lo: np.ndarray,
                        hi: np.ndarray, sh: np.ndarray, sponsors: np.ndarray,
                        targets: np.ndarray) -> ReferenceResult:
    """Propagate the sponsors' moves through the lattice, largest violation first.

    Each element's coordinate moves one way only (away from where it was, as its sponsor did): an element moved
    up on an axis that would then have to come down, or an attachment or sponsor that would have to move, is a
    refusal (the moves asked cannot all be met).

    Args:
        n: elements per axis. positions: (n³, 3) integers (units). alive, held: (n³,) bool (held: the attachments).
        lo, hi, sh: (n³, 3) the +x/+y/+z links' limits (``model.link_limits``).
        sponsors: (k,) indices; targets: (k, 3) integers where they are moved.
    """
    x = np.asarray(positions, np.int64)
    q = x.copy()
    alive = np.asarray(alive, bool)
    fixed = np.asarray(held, bool).copy()
    sponsors = np.asarray(sponsors, np.int64)
    q[sponsors] = np.asarray(targets, np.int64)
    fixed[sponsors] = True
    heap: list[tuple[int, int, int, int, int]] = []

    def push_from(sp: int) -> None:
        moved = np.sign(q[sp] - x[sp])
        for f, d, s in _neighbours(sp, n):
            if not alive[f]:
                continue
            lower, upper = _box(q[sp], sp, f, d, s, lo, hi, sh)
            v = int(np.max(np.abs(_pushed(q[f], moved, lower, upper) - q[f])))
            if v > 0:
                heapq.heappush(heap, (-v, f, sp, d, s))

    def refused() -> ReferenceResult:
        return ReferenceResult(x.copy(), True, moves)

    moves = 0
    for sp in sponsors:
        push_from(int(sp))
    while heap:
        _, e, sp, d, s = heapq.heappop(heap)
        lower, upper = _box(q[sp], sp, e, d, s, lo, hi, sh)
        new = _pushed(q[e], np.sign(q[sp] - x[sp]), lower, upper)
        if np.array_equal(new, q[e]):
            continue  # met already (a larger move came first)
        if fixed[e] or np.any((new - x[e]) * (q[e] - x[e]) < 0):
            return refused()
        q[e] = new
        moves += 1
        push_from(e)
    return ReferenceResult(q, False, moves)


def link_violations(n: int, positions: np.ndarray, alive: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    sh: np.ndarray) -> int:
    """How many (link, axis) limits the positions break, over links between existing elements (numpy, no kernel)."""
    q = np.asarray(positions, np.int64).reshape(n, n, n, 3)
    a = np.asarray(alive, bool).reshape(n, n, n)
    bad = 0
    for d in range(3):
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[d] = slice(0, n - 1)
        sl_b[d] = slice(1, n)
        qa, qb = q[tuple(sl_a)], q[tuple(sl_b)]
        both = a[tuple(sl_a)] & a[tuple(sl_b)]
        lo_d = lo[:, d].reshape(n, n, n)[tuple(sl_a)]
        hi_d = hi[:, d].reshape(n, n, n)[tuple(sl_a)]
        sh_d = sh[:, d].reshape(n, n, n)[tuple(sl_a)]
        diff = qb - qa
        for ax in range(3):
            if ax == d:
                v = (diff[..., ax] < lo_d) | (diff[..., ax] > hi_d)
            else:
                v = np.abs(diff[..., ax]) > sh_d
            bad += int(np.sum(v & both))
    return bad
