"""Warp kernels of the vitreous (cpu and cuda alike); the orchestration is in ``chainmail.py`` and ``vitreous.py``.

Positions are integers (units of ``model.UNIT_MM``), eye frame; inputs come first, outputs after ``# outputs``.

Every kernel over elements works block by block (``BLOCK``³ elements) and skips a block whose flag is 0. It runs in
one of two ways, chosen by ``serial``: 1, one thread walks every flagged block (the CPU, where Warp runs threads one
after another and a thread costs more than an element); 0, one thread an element of the launch's blocks (a GPU).
The propagation is an asynchronous relaxation whose fixed point does not depend on the order of the updates (see
``chainmail.py``), so both ways give the same integers.
"""

from __future__ import annotations

import warp as wp

from biomech.vitreous.model import BLOCK

wp.set_module_options({"enable_backward": False})

B = wp.constant(BLOCK)
B3 = wp.constant(BLOCK**3)
BIG = wp.constant(1 << 30)

FIXED_ANCHOR = wp.constant(1)  # held to the retina
FIXED_SPONSOR = wp.constant(2)  # moved by an instrument in this propagation

# The propagation's counters (``ChainMail.counters``): per attempt, elements changed (one per sweep row; serial:
# the first), sweeps, the held elements' excess (largest, how many, sum), conflicts, whether to sweep on; the
# relaxation's largest displacement; the propagation's outcome (the attempt taken, -1: none; the decision on the
# last attempt; attempt 0's refused pull, largest and sum; the sweeps of the attempt taken); the serial walk's span.
C_CHANGED = wp.constant(0)
C_SWEEPS = wp.constant(3)
C_EXCESS = wp.constant(4)
C_CONFLICTS = wp.constant(7)
C_GOING = wp.constant(8)
C_MAX_DISP = wp.constant(9)
C_ACCEPTED = wp.constant(10)
C_COMMIT = wp.constant(11)
C_REFUSED = wp.constant(12)
C_TOTAL = wp.constant(13)
C_SWEEPS_TAKEN = wp.constant(14)
C_SPAN = wp.constant(15)  # the serial walk's range of blocks (first, last) that a propagation flagged
COUNTERS = 17


@wp.func
def differ(a: wp.vec3i, b: wp.vec3i) -> bool:
    """Whether two integer vectors differ in any coordinate."""
    return a[0] != b[0] or a[1] != b[1] or a[2] != b[2]


@wp.func
def element_of(b: int, le: int, n: int, nbpa: int):
    """Block ``b``'s ``le``-th element: its flat index (-1 past the lattice's edge) and grid coordinates."""
    bi = b // (nbpa * nbpa)
    bj = (b // nbpa) % nbpa
    bk = b % nbpa
    i = bi * B + le // (B * B)
    j = bj * B + (le // B) % B
    k = bk * B + le % B
    e = wp.int32(-1)
    if i < n and j < n and k < n:
        e = (i * n + j) * n + k
    return e, i, j, k


@wp.func
def mark_around(p: int, b: int, le: int, nbpa: int, flags: wp.array2d(dtype=wp.int32)):
    """Flag (row ``p``) block ``b`` and the face neighbours next to element ``le`` of it (a change there may violate
    a link into them)."""
    flags[p, b] = 1
    bi = b // (nbpa * nbpa)
    bj = (b // nbpa) % nbpa
    bk = b % nbpa
    li = le // (B * B)
    lj = (le // B) % B
    lk = le % B
    if li == 0 and bi > 0:
        flags[p, b - nbpa * nbpa] = 1
    if li == B - 1 and bi < nbpa - 1:
        flags[p, b + nbpa * nbpa] = 1
    if lj == 0 and bj > 0:
        flags[p, b - nbpa] = 1
    if lj == B - 1 and bj < nbpa - 1:
        flags[p, b + nbpa] = 1
    if lk == 0 and bk > 0:
        flags[p, b - 1] = 1
    if lk == B - 1 and bk < nbpa - 1:
        flags[p, b + 1] = 1


@wp.func
def combined(x: wp.vec3i, u: wp.vec3i, d: wp.vec3i) -> wp.vec3i:
    """Where an element ends up after a propagation: per coordinate, the front that moved it (up, else down)."""
    out = x
    for a in range(3):
        if u[a] > x[a]:
            out[a] = u[a]
        elif d[a] < x[a]:
            out[a] = d[a]
    return out


@wp.func
def box_from(e: int, i: int, j: int, k: int, n: int, x: wp.array(dtype=wp.vec3i), lo_src: wp.array(dtype=wp.vec3i),
             hi_src: wp.array(dtype=wp.vec3i), mix: int, alive: wp.array(dtype=wp.int32),
             link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
             link_sh: wp.array2d(dtype=wp.int32)):
    """The box element ``e`` must lie in for its links to hold: per axis, the largest lower bound its neighbours'
    ``lo_src`` positions impose and the smallest upper bound their ``hi_src`` positions impose (units); ``mix`` 1:
    both from where the neighbours end up (:func:`combined` of ``x`` and the two fronts)."""
    lower = wp.vec3i(-BIG, -BIG, -BIG)
    upper = wp.vec3i(BIG, BIG, BIG)
    for d in range(3):
        for s in range(2):
            ni = i
            nj = j
            nk = k
            step = 1 - 2 * s
            if d == 0:
                ni = i + step
            elif d == 1:
                nj = j + step
            else:
                nk = k + step
            if ni < 0 or nj < 0 or nk < 0 or ni >= n or nj >= n or nk >= n:
                continue
            f = (ni * n + nj) * n + nk
            if alive[f] == 0:
                continue
            owner = e
            if s == 1:
                owner = f
            lo = link_lo[owner, d]
            hi = link_hi[owner, d]
            sh = link_sh[owner, d]
            fl = lo_src[f]
            fu = hi_src[f]
            if mix != 0:
                fl = combined(x[f], fl, fu)
                fu = fl
            for a in range(3):
                if a == d:
                    if s == 0:  # f = e + e_d: f - e in [lo, hi]
                        lower[a] = wp.max(lower[a], fl[a] - hi)
                        upper[a] = wp.min(upper[a], fu[a] - lo)
                    else:  # f = e - e_d: e - f in [lo, hi]
                        lower[a] = wp.max(lower[a], fl[a] + lo)
                        upper[a] = wp.min(upper[a], fu[a] + hi)
                else:
                    lower[a] = wp.max(lower[a], fl[a] - sh)
                    upper[a] = wp.min(upper[a], fu[a] + sh)
    return lower, upper


@wp.func
def update_one(e: int, i: int, j: int, k: int, n: int, up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
               alive: wp.array(dtype=wp.int32), link_lo: wp.array2d(dtype=wp.int32),
               link_hi: wp.array2d(dtype=wp.int32), link_sh: wp.array2d(dtype=wp.int32)) -> int:
    """One free element's update: its upward front rises to the lower bounds its neighbours' upward fronts set, its
    downward front falls to their upper bounds. Returns 1 if it moved a front."""
    lower, upper = box_from(e, i, j, k, n, up, up, dn, 0, alive, link_lo, link_hi, link_sh)
    u = up[e]
    d = dn[e]
    nu = wp.vec3i(wp.max(u[0], lower[0]), wp.max(u[1], lower[1]), wp.max(u[2], lower[2]))
    nd = wp.vec3i(wp.min(d[0], upper[0]), wp.min(d[1], upper[1]), wp.min(d[2], upper[2]))
    if differ(nu, u) or differ(nd, d):
        up[e] = nu
        dn[e] = nd
        return 1
    return 0


@wp.func
def widen(span: wp.array(dtype=wp.int32), b: int, nbpa: int):
    """One thread: the serial walk's range of blocks grows to hold block ``b`` and its face neighbours (flat
    indices: the neighbours along x lie ``nbpa²`` away)."""
    span[0] = wp.min(span[0], wp.max(b - nbpa * nbpa, 0))
    span[1] = wp.max(span[1], wp.min(b + nbpa * nbpa, nbpa * nbpa * nbpa - 1))


@wp.func
def propagate_one(b: int, le: int, n: int, nbpa: int, q: int, passes: int, up: wp.array(dtype=wp.vec3i),
                  dn: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
                  link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
                  link_sh: wp.array2d(dtype=wp.int32), dirty: wp.array2d(dtype=wp.int32),
                  touched: wp.array(dtype=wp.int32), changed: wp.array(dtype=wp.int32), ci: int,
                  span: wp.array(dtype=wp.int32), serial: int):
    """Element ``le`` of block ``b`` updated ``passes`` times (fixed elements hold); where it moved, its block and
    the neighbours next to it are flagged in row ``q`` of ``dirty`` and ``changed[ci]`` counts it."""
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    if alive[e] == 0 or fixed[e] != 0:
        return
    moved = wp.int32(0)
    for _ in range(passes):
        moved = moved | update_one(e, i, j, k, n, up, dn, alive, link_lo, link_hi, link_sh)
    if moved != 0:
        mark_around(q, b, le, nbpa, dirty)
        touched[b] = 1
        wp.atomic_add(changed, ci, 1)
        if serial != 0:
            widen(span, b, nbpa)


@wp.func
def sweep_serial(n: int, nbpa: int, max_sweeps: int, up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
                 alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
                 link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
                 link_sh: wp.array2d(dtype=wp.int32), dirty: wp.array2d(dtype=wp.int32),
                 touched: wp.array(dtype=wp.int32), changed: wp.array(dtype=wp.int32),
                 sweeps: wp.array(dtype=wp.int32), span: wp.array(dtype=wp.int32)):
    """Sweeps over the dirty blocks (rows 0 and 1 of ``dirty`` in turn, from row 0) until one changes nothing or
    ``max_sweeps``; ``sweeps[0]`` counts them. Only the blocks within ``span`` (flagged ones lie there) are walked."""
    p = wp.int32(0)
    again = wp.int32(1)
    while again != 0 and sweeps[0] < max_sweeps:
        before = changed[0]
        b = span[0]
        while b <= span[1]:
            if dirty[p, b] != 0:
                dirty[p, b] = 0
                le = wp.int32(0)
                while le < B3:
                    propagate_one(b, le, n, nbpa, 1 - p, 1, up, dn, alive, fixed, link_lo, link_hi, link_sh, dirty,
                                  touched, changed, 0, span, 1)
                    le += 1
            b += 1
        sweeps[0] = sweeps[0] + 1
        p = 1 - p
        if changed[0] == before:
            again = wp.int32(0)


@wp.kernel
def sweep(up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
          fixed: wp.array(dtype=wp.int32), link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
          link_sh: wp.array2d(dtype=wp.int32), n: int, nbpa: int, row: int, passes: int,
          # outputs
          dirty: wp.array2d(dtype=wp.int32), touched: wp.array(dtype=wp.int32), changed: wp.array(dtype=wp.int32)):
    """One parallel sweep, one thread an element of the blocks flagged in row ``row`` of ``dirty`` (three rows in
    turn): each element is updated ``passes`` times (a front crosses a block in one launch where threads see their
    neighbours' updates; stale reads only delay it), what it moved is flagged in row ``row + 1``, and row
    ``row + 2`` (read two sweeps ago, written by none now) is cleared for the next sweep. ``changed[row]`` counts
    the elements moved."""
    t = wp.tid()
    b = t // B3
    le = t % B3
    if le == 0:
        dirty[(row + 2) % 3, b] = 0
    if dirty[row, b] != 0:
        propagate_one(b, le, n, nbpa, (row + 1) % 3, passes, up, dn, alive, fixed, link_lo, link_hi, link_sh, dirty,
                      touched, changed, row, changed, 0)  # (no span: the parallel sweep walks no range)


@wp.kernel
def sweep_check(max_sweeps: int,
                # outputs
                changed: wp.array(dtype=wp.int32), sweeps: wp.array(dtype=wp.int32), going: wp.array(dtype=wp.int32)):
    """Thread 0 after three :func:`sweep` launches: count them; go on (``going[0]`` 1) while the last one moved
    something and ``max_sweeps`` is not reached."""
    sweeps[0] = sweeps[0] + 3
    going[0] = wp.where(changed[2] != 0 and sweeps[0] < max_sweeps, 1, 0)
    changed[0] = 0
    changed[1] = 0
    changed[2] = 0


@wp.func
def excess_one(b: int, le: int, n: int, nbpa: int, x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i),
               dn: wp.array(dtype=wp.vec3i),
               alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
               link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
               link_sh: wp.array2d(dtype=wp.int32), record: int, excess: wp.array(dtype=wp.int32),
               blocked: wp.array(dtype=wp.int32)):
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    if alive[e] == 0 or fixed[e] == 0:
        return
    lower, upper = box_from(e, i, j, k, n, x, up, dn, 1, alive, link_lo, link_hi, link_sh)
    v = up[e]
    ex = wp.int32(0)
    for a in range(3):
        ex = wp.max(ex, lower[a] - v[a])
        ex = wp.max(ex, v[a] - upper[a])
    if ex > 0:
        if record != 0:
            blocked[e] = ex
        wp.atomic_max(excess, 0, ex)
        wp.atomic_add(excess, 1, 1)
        wp.atomic_add(excess, 2, ex)


@wp.func
def excess_serial(n: int, nbpa: int, x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i),
                  dn: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
                  link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
                  link_sh: wp.array2d(dtype=wp.int32), touched: wp.array(dtype=wp.int32), record: int,
                  excess: wp.array(dtype=wp.int32), blocked: wp.array(dtype=wp.int32), span: wp.array(dtype=wp.int32)):
    b = span[0]
    while b <= span[1]:
        if touched[b] != 0:
            le = wp.int32(0)
            while le < B3:
                excess_one(b, le, n, nbpa, x, up, dn, alive, fixed, link_lo, link_hi, link_sh, record, excess, blocked)
                le += 1
        b += 1


@wp.kernel
def fixed_excess(x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
                 alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32), link_lo: wp.array2d(dtype=wp.int32),
                 link_hi: wp.array2d(dtype=wp.int32), link_sh: wp.array2d(dtype=wp.int32),
                 touched: wp.array(dtype=wp.int32), n: int, nbpa: int, record: int,
                 # outputs
                 excess: wp.array(dtype=wp.int32), blocked: wp.array(dtype=wp.int32)):
    """After convergence (one thread an element of the touched blocks): how far the fronts push each fixed element
    past where it is held (``blocked[e]``, units; ``excess[0]`` the largest, ``excess[1]`` how many). Any excess
    means the moves asked of the sponsors cannot be met without moving an attachment (or another sponsor);
    ``excess[2]`` sums them. ``record`` 0: ``blocked`` is left as it is."""
    t = wp.tid()
    b = t // B3
    if touched[b] != 0:
        excess_one(b, t % B3, n, nbpa, x, up, dn, alive, fixed, link_lo, link_hi, link_sh, record, excess, blocked)


@wp.func
def combine_one(b: int, le: int, n: int, nbpa: int, commit: int, x: wp.array(dtype=wp.vec3i),
                up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
                fixed: wp.array(dtype=wp.int32), displaced: wp.array(dtype=wp.int32),
                conflicts: wp.array(dtype=wp.int32)):
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    xe = x[e]
    u = up[e]
    d = dn[e]
    nx = xe
    if alive[e] != 0:
        if (fixed[e] & FIXED_SPONSOR) != 0:
            nx = u
        elif fixed[e] == 0:
            for a in range(3):
                if u[a] > xe[a] and d[a] < xe[a]:
                    wp.atomic_add(conflicts, 0, 1)
            nx = combined(xe, u, d)
    if commit != 0:
        if differ(nx, xe):
            x[e] = nx
            displaced[b] = 1
        up[e] = nx
        dn[e] = nx
    else:
        up[e] = xe
        dn[e] = xe


@wp.func
def combine_serial(n: int, nbpa: int, commit: int, touched: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3i),
                   up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
                   fixed: wp.array(dtype=wp.int32), displaced: wp.array(dtype=wp.int32),
                   conflicts: wp.array(dtype=wp.int32), span: wp.array(dtype=wp.int32)):
    b = span[0]
    while b <= span[1]:
        if touched[b] != 0:
            touched[b] = 0
            le = wp.int32(0)
            while le < B3:
                combine_one(b, le, n, nbpa, commit, x, up, dn, alive, fixed, displaced, conflicts)
                le += 1
        b += 1


@wp.kernel
def combine(n: int, nbpa: int, touched: wp.array(dtype=wp.int32), counters: wp.array(dtype=wp.int32),
            # outputs
            x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
            alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32), displaced: wp.array(dtype=wp.int32),
            conflicts: wp.array(dtype=wp.int32)):
    """The attempt's result into ``x`` (one thread an element of the touched blocks), as :func:`decide` said in
    ``counters[C_COMMIT]``: 1, each coordinate that one front moved takes that front's value (sponsors their
    targets); 0, undone; either way the fronts are reset to ``x``. -1: nothing to do (an earlier attempt was
    taken)."""
    t = wp.tid()
    b = t // B3
    commit = counters[C_COMMIT]
    if commit >= 0 and touched[b] != 0:
        combine_one(b, t % B3, n, nbpa, commit, x, up, dn, alive, fixed, displaced, conflicts)


@wp.kernel
def clear_rows(nblocks: int,
               # outputs
               flags: wp.array2d(dtype=wp.int32)):
    """Zero every row of ``flags`` (one thread a block)."""
    b = wp.tid()
    for r in range(flags.shape[0]):
        flags[r, b] = 0


@wp.kernel
def clear_flags(flags: wp.array(dtype=wp.int32)):
    """Zero ``flags`` (one thread an entry)."""
    flags[wp.tid()] = 0


@wp.func
def place_sponsors(elems: wp.array(dtype=wp.int32), targets: wp.array(dtype=wp.vec3i), count: wp.array(dtype=wp.int32),
                   num: int, den: int, n: int, nbpa: int, x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i),
                   dn: wp.array(dtype=wp.vec3i), fixed: wp.array(dtype=wp.int32), dirty: wp.array2d(dtype=wp.int32),
                   touched: wp.array(dtype=wp.int32), span: wp.array(dtype=wp.int32)):
    """Fix the sponsors at ``x + (target - x) * num / den`` and flag their blocks (row 0 of ``dirty``; ``span``
    starts as their range)."""
    span[0] = BIG
    span[1] = -1
    c = wp.min(count[0], elems.shape[0])
    s = wp.int32(0)
    while s < c:
        e = elems[s]
        xe = x[e]
        tg = targets[s]
        v = xe + (tg - xe) * num / den
        up[e] = v
        dn[e] = v
        fixed[e] = fixed[e] | FIXED_SPONSOR
        i = e // (n * n)
        j = (e // n) % n
        k = e % n
        b = ((i // B) * nbpa + j // B) * nbpa + k // B
        le = ((i % B) * B + j % B) * B + k % B
        mark_around(0, b, le, nbpa, dirty)
        touched[b] = 1
        widen(span, b, nbpa)
        s += 1


@wp.func
def release_sponsors(elems: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                     fixed: wp.array(dtype=wp.int32)):
    c = wp.min(count[0], elems.shape[0])
    s = wp.int32(0)
    while s < c:
        e = elems[s]
        fixed[e] = fixed[e] & FIXED_ANCHOR
        s += 1


@wp.func
def decide_attempt(attempt: int, max_sweeps: int, counters: wp.array(dtype=wp.int32)):
    """After an attempt's excess: take it (no held element pushed, the sweeps converged) or undo it
    (``counters[C_COMMIT]`` 1 or 0); attempt 0's excess is the refused pull's."""
    if attempt == 0:
        counters[C_REFUSED] = counters[C_EXCESS]
        counters[C_TOTAL] = counters[C_EXCESS + 2]
    ok = wp.int32(0)
    if counters[C_EXCESS + 1] == 0 and counters[C_SWEEPS] < max_sweeps:
        ok = wp.int32(1)
        counters[C_ACCEPTED] = attempt
        counters[C_SWEEPS_TAKEN] = counters[C_SWEEPS]
    counters[C_COMMIT] = ok


@wp.func
def zero_attempt(counters: wp.array(dtype=wp.int32)):
    for c in range(C_CONFLICTS + 1):
        counters[c] = 0


@wp.kernel
def begin_attempt(attempt: int,
                  # outputs
                  counters: wp.array(dtype=wp.int32)):
    """Thread 0 before a parallel attempt: attempt 0 starts the propagation (nothing taken yet); a later one runs
    (``counters[C_GOING]`` 1) only while none was taken."""
    if attempt == 0:
        counters[C_ACCEPTED] = -1
        counters[C_REFUSED] = 0
        counters[C_TOTAL] = 0
        counters[C_SWEEPS_TAKEN] = 0
    counters[C_GOING] = 0
    if counters[C_ACCEPTED] < 0:
        zero_attempt(counters)
        counters[C_GOING] = 1


@wp.kernel
def set_sponsors(elems: wp.array(dtype=wp.int32), targets: wp.array(dtype=wp.vec3i), count: wp.array(dtype=wp.int32),
                 num: int, den: int, n: int, nbpa: int, counters: wp.array(dtype=wp.int32),
                 # outputs
                 x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
                 fixed: wp.array(dtype=wp.int32), dirty: wp.array2d(dtype=wp.int32),
                 touched: wp.array(dtype=wp.int32), span: wp.array(dtype=wp.int32)):
    """One thread: :func:`place_sponsors`, unless an earlier attempt was taken."""
    if counters[C_ACCEPTED] < 0:
        place_sponsors(elems, targets, count, num, den, n, nbpa, x, up, dn, fixed, dirty, touched, span)


@wp.kernel
def decide(attempt: int, max_sweeps: int,
           # outputs
           counters: wp.array(dtype=wp.int32)):
    """Thread 0 after a parallel attempt's excess: :func:`decide_attempt`, unless an earlier attempt was taken
    (then ``counters[C_COMMIT]`` -1)."""
    if counters[C_ACCEPTED] >= 0:
        counters[C_COMMIT] = -1
    else:
        decide_attempt(attempt, max_sweeps, counters)


@wp.kernel
def clear_sponsors(elems: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                   # outputs
                   fixed: wp.array(dtype=wp.int32)):
    """Release the sponsors (one thread)."""
    release_sponsors(elems, count, fixed)


@wp.kernel
def propagate_serial(elems: wp.array(dtype=wp.int32), targets: wp.array(dtype=wp.vec3i),
                     count: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32),
                     link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
                     link_sh: wp.array2d(dtype=wp.int32), n: int, nbpa: int, retries: int, record: int,
                     max_sweeps: int,
                     # outputs
                     x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
                     fixed: wp.array(dtype=wp.int32), dirty: wp.array2d(dtype=wp.int32),
                     touched: wp.array(dtype=wp.int32), displaced: wp.array(dtype=wp.int32),
                     blocked: wp.array(dtype=wp.int32), counters: wp.array(dtype=wp.int32),
                     changed: wp.array(dtype=wp.int32), sweeps: wp.array(dtype=wp.int32),
                     excess: wp.array(dtype=wp.int32), conflicts: wp.array(dtype=wp.int32),
                     span: wp.array(dtype=wp.int32)):
    """A whole propagation in one thread (the CPU's way): the sponsors' moves, halved after each refusal up to
    ``retries`` times, each attempt swept to convergence and taken or undone; then the sponsors are released.
    ``changed``, ``sweeps``, ``excess`` and ``conflicts`` are views of ``counters`` (see ``chainmail.py``)."""
    counters[C_ACCEPTED] = -1
    counters[C_SWEEPS_TAKEN] = 0
    attempt = wp.int32(0)
    while attempt <= retries and counters[C_ACCEPTED] < 0:
        zero_attempt(counters)
        place_sponsors(elems, targets, count, 1, 1 << attempt, n, nbpa, x, up, dn, fixed, dirty, touched, span)
        sweep_serial(n, nbpa, max_sweeps, up, dn, alive, fixed, link_lo, link_hi, link_sh, dirty, touched, changed,
                     sweeps, span)
        b = span[0]
        while b <= span[1]:
            dirty[0, b] = 0
            dirty[1, b] = 0
            b += 1
        excess_serial(n, nbpa, x, up, dn, alive, fixed, link_lo, link_hi, link_sh, touched,
                      wp.where(attempt == 0, record, 0), excess, blocked, span)
        decide_attempt(attempt, max_sweeps, counters)
        combine_serial(n, nbpa, counters[C_COMMIT], touched, x, up, dn, alive, fixed, displaced, conflicts, span)
        attempt += 1
    release_sponsors(elems, count, fixed)


# --- elastic relaxation ---


@wp.func
def in_capsule(q: wp.vec3, a: wp.vec3, ab: wp.vec3, radius: float) -> bool:
    """Whether ``q`` lies inside the capsule from ``a`` along ``ab`` of ``radius`` (units)."""
    u = wp.clamp(wp.dot(q - a, ab) / wp.max(wp.dot(ab, ab), 1e-6), 0.0, 1.0)
    return wp.length(q - (a + u * ab)) < radius


@wp.func
def relax_one(b: int, le: int, n: int, nbpa: int, colour: int, alpha: float, kappa: float, origin: wp.vec3i, h: int,
              port: wp.vec3, hold_r: float, x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
              fixed: wp.array(dtype=wp.int32), link_lo: wp.array2d(dtype=wp.int32),
              link_hi: wp.array2d(dtype=wp.int32), link_sh: wp.array2d(dtype=wp.int32),
              shafts: wp.array(dtype=wp.vec3), shaft_r: wp.array(dtype=wp.float32), nshafts: int,
              up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i), still: wp.array(dtype=wp.int32),
              max_disp: wp.array(dtype=wp.int32)):
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    if alive[e] == 0 or (i + j + k) % 2 != colour:
        return
    rest = origin + wp.vec3i(i, j, k) * h
    xe = x[e]
    if fixed[e] != 0:
        return
    if hold_r > 0.0:
        q = wp.vec3(float(xe[0]), float(xe[1]), float(xe[2]))
        if wp.length(q - port) < hold_r:  # held in the vitrector's port by the suction
            still[b] = 1
            return
    # the mean displacement of the neighbours
    acc = wp.vec3(0.0)
    cnt = wp.float32(0.0)
    for d in range(3):
        for s in range(2):
            ni = i
            nj = j
            nk = k
            step = 1 - 2 * s
            if d == 0:
                ni = i + step
            elif d == 1:
                nj = j + step
            else:
                nk = k + step
            if ni < 0 or nj < 0 or nk < 0 or ni >= n or nj >= n or nk >= n:
                continue
            f = (ni * n + nj) * n + nk
            if alive[f] == 0:
                continue
            df = x[f] - (origin + wp.vec3i(ni, nj, nk) * h)
            acc += wp.vec3(float(df[0]), float(df[1]), float(df[2]))
            cnt += 1.0
    target = wp.vec3(float(rest[0]), float(rest[1]), float(rest[2]))
    if cnt > 0.0:
        target += acc * (kappa / cnt)
    cand = xe
    for a in range(3):
        diff = target[a] - float(xe[a])
        mv = int(wp.round(alpha * diff))
        if mv == 0 and wp.abs(diff) >= 1.0:
            mv = wp.where(diff > 0.0, 1, -1)
        cand[a] = xe[a] + mv
    nx = xe
    if differ(cand, xe):  # an element at rest among neighbours at rest stays: no box to find
        lower, upper = box_from(e, i, j, k, n, x, x, x, 0, alive, link_lo, link_hi, link_sh)
        for a in range(3):
            if lower[a] <= upper[a]:
                nx[a] = wp.clamp(cand[a], lower[a], upper[a])
                # a coordinate already outside its box (never after a propagation) is not moved further out
                if (nx[a] - xe[a]) * (cand[a] - xe[a]) < 0:
                    nx[a] = xe[a]
    # the gel does not flow back into an instrument's shaft: a move that would enter one is not made
    if differ(nx, xe) and nshafts > 0:
        qn = wp.vec3(float(nx[0]), float(nx[1]), float(nx[2]))
        qo = wp.vec3(float(xe[0]), float(xe[1]), float(xe[2]))
        for s in range(nshafts):
            if in_capsule(qn, shafts[2 * s], shafts[2 * s + 1], shaft_r[s]) and not in_capsule(
                    qo, shafts[2 * s], shafts[2 * s + 1], shaft_r[s]):
                nx = xe
    if differ(nx, xe):
        x[e] = nx
        up[e] = nx
        dn[e] = nx
    u = nx - rest
    m = wp.max(wp.abs(u[0]), wp.max(wp.abs(u[1]), wp.abs(u[2])))
    if m != 0:
        still[b] = 1
        wp.atomic_max(max_disp, 0, m)


@wp.kernel
def relax(n: int, nbpa: int, serial: int, colour: int, alpha: float, kappa: float, origin: wp.vec3i, h: int,
          port: wp.vec3, hold_r: float, displaced: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32),
          fixed: wp.array(dtype=wp.int32), link_lo: wp.array2d(dtype=wp.int32), link_hi: wp.array2d(dtype=wp.int32),
          link_sh: wp.array2d(dtype=wp.int32), shafts: wp.array(dtype=wp.vec3), shaft_r: wp.array(dtype=wp.float32),
          nshafts: int,
          # outputs
          x: wp.array(dtype=wp.vec3i), up: wp.array(dtype=wp.vec3i), dn: wp.array(dtype=wp.vec3i),
          still: wp.array(dtype=wp.int32), max_disp: wp.array(dtype=wp.int32)):
    """Elastic relaxation of the displaced blocks, one colour of the lattice's checkerboard at a time (an element's
    neighbours are all of the other colour, so a colour moves at once and every link still holds after): each free
    element moves a share ``alpha`` of the way to ``rest + kappa * (its neighbours' mean displacement)``, at least one
    unit, within the box its neighbours allow (the fronts follow). Serial: both colours. ``still`` flags the blocks
    still displaced; no element is moved into one of the ``nshafts`` shafts (capsules: ``shafts[2 s]`` an end,
    ``shafts[2 s + 1]`` the axis to the other end, ``shaft_r[s]`` the radius; units)."""
    t = wp.tid()
    if serial == 0:
        b = t // B3
        if displaced[b] != 0:
            relax_one(b, t % B3, n, nbpa, colour, alpha, kappa, origin, h, port, hold_r, x, alive, fixed, link_lo,
                      link_hi, link_sh, shafts, shaft_r, nshafts, up, dn, still, max_disp)
        return
    nblocks = nbpa * nbpa * nbpa
    for c in range(2):
        b = wp.int32(0)
        while b < nblocks:
            if displaced[b] != 0:
                le = wp.int32(0)
                while le < B3:
                    relax_one(b, le, n, nbpa, c, alpha, kappa, origin, h, port, hold_r, x, alive, fixed, link_lo,
                              link_hi, link_sh, shafts, shaft_r, nshafts, up, dn, still, max_disp)
                    le += 1
            b += 1


@wp.kernel
def take_still(nblocks: int,
               # outputs
               displaced: wp.array(dtype=wp.int32), still: wp.array(dtype=wp.int32)):
    """The displaced blocks from now on are those relaxation left displaced (one thread a block)."""
    b = wp.tid()
    displaced[b] = still[b]
    still[b] = 0


# --- instruments: suction, cutting, shafts ---


@wp.func
def range_block(t: int, lo_b: wp.vec3i, span: wp.vec3i, nbpa: int) -> int:
    """The ``t``-th block of the box of blocks from ``lo_b`` spanning ``span`` (x slowest)."""
    bi = lo_b[0] + t // (span[1] * span[2])
    bj = lo_b[1] + (t // span[2]) % span[1]
    bk = lo_b[2] + t % span[2]
    return (bi * nbpa + bj) * nbpa + bk


@wp.func
def draw_one(b: int, le: int, n: int, nbpa: int, pass_: int, port: wp.vec3, capture: float, reach: float,
             x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
             best: wp.array(dtype=wp.int32)):
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    if alive[e] == 0:
        return
    xe = x[e]
    dist = wp.length(wp.vec3(float(xe[0]), float(xe[1]), float(xe[2])) - port)
    if dist < capture:
        if pass_ != 1:
            wp.atomic_add(best, 2, 1)
            wp.atomic_add(best, 3, wp.where((fixed[e] & FIXED_ANCHOR) != 0, 1, 0))
        return
    if dist > reach or fixed[e] != 0:
        return
    du = int(dist)
    if pass_ == 2:  # one thread: the nearest and, among those as near, the smallest index, in one pass
        if du < best[0] or (du == best[0] and e < best[1]):
            best[0] = du
            best[1] = e
    elif pass_ == 0:
        wp.atomic_min(best, 0, du)
    elif du == best[0]:
        wp.atomic_min(best, 1, e)


@wp.kernel
def draw_select(n: int, nbpa: int, serial: int, pass_: int, lo_b: wp.vec3i, span: wp.vec3i, port: wp.vec3,
                capture: float, reach: float, x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
                fixed: wp.array(dtype=wp.int32),
                # outputs
                best: wp.array(dtype=wp.int32)):
    """The element the suction draws: the nearest free one within ``reach`` of the port (units) that is not already
    in it (within ``capture``). Pass 0: the distance (``best[0]``; ``best[2]``: elements in the port, ``best[3]``:
    those of them attached); pass 1: the smallest index at that distance (``best[1]``); pass 2 (serial only): both
    at once."""
    t = wp.tid()
    count = span[0] * span[1] * span[2]
    if serial == 0:
        draw_one(range_block(t // B3, lo_b, span, nbpa), t % B3, n, nbpa, pass_, port, capture, reach, x, alive, fixed,
                 best)
        return
    r = wp.int32(0)
    while r < count:
        b = range_block(r, lo_b, span, nbpa)
        le = wp.int32(0)
        while le < B3:
            draw_one(b, le, n, nbpa, pass_, port, capture, reach, x, alive, fixed, best)
            le += 1
        r += 1


@wp.kernel
def draw_sponsor(best: wp.array(dtype=wp.int32), port: wp.vec3, step: float, x: wp.array(dtype=wp.vec3i),
                 # outputs
                 elems: wp.array(dtype=wp.int32), targets: wp.array(dtype=wp.vec3i), count: wp.array(dtype=wp.int32)):
    """One thread: the drawn element (``best[1]``) becomes the only sponsor, moved ``step`` units towards the port
    (no further than the port)."""
    e = best[1]
    count[0] = 0
    if e < BIG:
        xe = x[e]
        q = wp.vec3(float(xe[0]), float(xe[1]), float(xe[2]))
        d = port - q
        ln = wp.length(d)
        if ln > 0.0:
            mv = d * (wp.min(step, ln) / ln)
            elems[0] = e
            targets[0] = xe + wp.vec3i(int(wp.round(mv[0])), int(wp.round(mv[1])), int(wp.round(mv[2])))
            count[0] = 1


@wp.func
def cut_one(b: int, le: int, n: int, nbpa: int, port: wp.vec3, capture: float, x: wp.array(dtype=wp.vec3i),
            region: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
            removed: wp.array(dtype=wp.int32)):
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    if alive[e] == 0:
        return
    xe = x[e]
    if wp.length(wp.vec3(float(xe[0]), float(xe[1]), float(xe[2])) - port) < capture:
        alive[e] = 0
        wp.atomic_add(removed, 0, 1)
        if (fixed[e] & FIXED_ANCHOR) != 0:
            wp.atomic_add(removed, 1 + region[e], 1)
        fixed[e] = 0


@wp.kernel
def cut(n: int, nbpa: int, serial: int, lo_b: wp.vec3i, span: wp.vec3i, port: wp.vec3, capture: float,
        x: wp.array(dtype=wp.vec3i), region: wp.array(dtype=wp.int32),
        # outputs
        alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32), removed: wp.array(dtype=wp.int32)):
    """A cut: every element in the port (within ``capture`` units of it) is gone. ``removed[0]`` counts them,
    ``removed[1 + r]`` those attached in region ``r``."""
    t = wp.tid()
    if serial == 0:
        cut_one(range_block(t // B3, lo_b, span, nbpa), t % B3, n, nbpa, port, capture, x, region, alive, fixed,
                removed)
        return
    count = span[0] * span[1] * span[2]
    r = wp.int32(0)
    while r < count:
        b = range_block(r, lo_b, span, nbpa)
        le = wp.int32(0)
        while le < B3:
            cut_one(b, le, n, nbpa, port, capture, x, region, alive, fixed, removed)
            le += 1
        r += 1


@wp.func
def push_one(b: int, le: int, n: int, nbpa: int, a: wp.vec3, ab: wp.vec3, radius: float, motion: wp.vec3,
             x: wp.array(dtype=wp.vec3i),
             alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32), elems: wp.array(dtype=wp.int32),
             targets: wp.array(dtype=wp.vec3i), count: wp.array(dtype=wp.int32)):
    e, i, j, k = element_of(b, le, n, nbpa)
    if e < 0:
        return
    if alive[e] == 0:
        return
    xe = x[e]
    q = wp.vec3(float(xe[0]), float(xe[1]), float(xe[2]))
    u = wp.clamp(wp.dot(q - a, ab) / wp.max(wp.dot(ab, ab), 1e-6), 0.0, 1.0)
    p = a + u * ab
    d = q - p
    ln = wp.length(d)
    if ln >= radius:
        return
    if fixed[e] != 0:
        wp.atomic_add(count, 1, 1)  # an attachment the shaft passes through
        return
    nrm = wp.vec3(0.0)
    mlen = wp.length(motion)
    if mlen > 0.0:
        # around the shaft: the radial direction without its part along the shaft's motion
        mdir = motion / mlen
        side = d - wp.dot(d, mdir) * mdir
        if wp.length(side) > 1.0:
            nrm = wp.normalize(side)
        else:
            nrm = wp.cross(mdir, ab)
            if wp.length(nrm) < 1e-3 * wp.length(ab):
                nrm = wp.cross(mdir, wp.vec3(0.0, 0.0, 1.0))
            nrm = wp.normalize(nrm)
    elif ln > 1.0:
        nrm = d / ln
    else:
        nrm = wp.cross(ab, wp.vec3(0.0, 0.0, 1.0))
        if wp.length(nrm) < 1e-3 * wp.length(ab):
            nrm = wp.cross(ab, wp.vec3(1.0, 0.0, 0.0))
        nrm = wp.normalize(nrm)
    tgt = p + nrm * (radius + 1.0)  # a unit past the surface, so that rounding leaves it outside
    s = wp.atomic_add(count, 0, 1)
    if s < elems.shape[0]:
        elems[s] = e
        targets[s] = wp.vec3i(int(wp.round(tgt[0])), int(wp.round(tgt[1])), int(wp.round(tgt[2])))


@wp.kernel
def shaft_push(n: int, nbpa: int, serial: int, lo_b: wp.vec3i, span: wp.vec3i, a: wp.vec3, ab: wp.vec3,
               radius: float, motion: wp.vec3, x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
               fixed: wp.array(dtype=wp.int32),
               # outputs
               elems: wp.array(dtype=wp.int32), targets: wp.array(dtype=wp.vec3i), count: wp.array(dtype=wp.int32)):
    """Sponsors for a shaft (the capsule from ``a`` along ``ab``, ``radius``; units): every free element inside it,
    to be moved straight out to its surface (``motion`` zero), or out sideways of the shaft's ``motion``, around it.
    ``count[0]``: how many; ``count[1]``: attached elements inside."""
    t = wp.tid()
    if serial == 0:
        push_one(range_block(t // B3, lo_b, span, nbpa), t % B3, n, nbpa, a, ab, radius, motion, x, alive, fixed, elems,
                 targets, count)
        return
    total = span[0] * span[1] * span[2]
    r = wp.int32(0)
    while r < total:
        b = range_block(r, lo_b, span, nbpa)
        le = wp.int32(0)
        while le < B3:
            push_one(b, le, n, nbpa, a, ab, radius, motion, x, alive, fixed, elems, targets, count)
            le += 1
        r += 1


# --- traction and coupling ---


@wp.func
def slots(t: int, count: int, serial: int):
    """The slots [lo, hi) thread ``t`` of a kernel over ``count`` slots works through: its own, or all of them with
    ``serial`` (one thread)."""
    if serial != 0:
        return 0, count
    return t, t + 1


@wp.func
def _held_anchor(e: int, alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32)) -> bool:
    """An element that exists and is held to the retina."""
    return alive[e] != 0 and (fixed[e] & FIXED_ANCHOR) != 0


@wp.kernel
def taut_share(attach: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
               fixed: wp.array(dtype=wp.int32), port: wp.vec3, near: float, count: int, serial: int,
               # outputs
               weight: wp.array(dtype=wp.float32)):
    """Each held attachment's share of a refused pull, before normalising: ``(near / max(D, near))⁵`` at distance D
    (units) from the port, 0 for an element that holds nothing. Boussinesq's stress on a plane at distance z from a
    point load F, ``3 F z³ / (2 pi D⁵)``, falls as D⁻⁵; normalised over the attachments (their sum: the refused
    pull) the distance z drops out. ``near``: half an element, so that a port on an attachment spreads over its
    patch."""
    lo_i, hi_i = slots(wp.tid(), count, serial)
    s = lo_i
    while s < hi_i:
        e = attach[s]
        w = float(0.0)  # noqa: UP018 - a Warp variable assigned again below must be declared so
        if _held_anchor(e, alive, fixed):
            p = x[e]
            r = near / wp.max(wp.length(wp.vec3(float(p[0]), float(p[1]), float(p[2])) - port), near)
            w = r * r * r * r * r
        weight[s] = w
        s += 1


@wp.kernel
def traction(attach: wp.array(dtype=wp.int32), n: int, origin: wp.vec3i, h: int, unit_mm: float,
             x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32), fixed: wp.array(dtype=wp.int32),
             modulus: wp.array(dtype=wp.float32), region: wp.array(dtype=wp.int32), weight: wp.array(dtype=wp.float32),
             total: wp.array(dtype=wp.float32), taut_force: wp.vec3, count: int, serial: int,
             # outputs
             force: wp.array(dtype=wp.vec3), sums: wp.array(dtype=wp.float32)):
    """The pull of the gel on each attachment element (mN, eye frame): each free neighbour's displacement times its
    link's stiffness ``G h`` (G in Pa = 1e-3 mN/mm², h in mm), plus its share (``weight[s] / total[0]``,
    :func:`taut_share` and their sum) of a taut pull ``taut_force``. ``sums[r - 1]``: the regions' totals,
    ``sums[4 + r - 1]``: their largest, mN."""
    lo_i, hi_i = slots(wp.tid(), count, serial)
    s = lo_i
    while s < hi_i:
        e = attach[s]
        f_e = wp.vec3(0.0)
        if _held_anchor(e, alive, fixed):
            i = e // (n * n)
            j = (e // n) % n
            k = e % n
            hmm = float(h) * unit_mm
            for d in range(3):
                for sg in range(2):
                    ni = i
                    nj = j
                    nk = k
                    step = 1 - 2 * sg
                    if d == 0:
                        ni = i + step
                    elif d == 1:
                        nj = j + step
                    else:
                        nk = k + step
                    if ni < 0 or nj < 0 or nk < 0 or ni >= n or nj >= n or nk >= n:
                        continue
                    f = (ni * n + nj) * n + nk
                    if alive[f] == 0 or fixed[f] != 0:
                        continue
                    du = x[f] - (origin + wp.vec3i(ni, nj, nk) * h)
                    g = 0.5 * (modulus[e] + modulus[f])
                    f_e += wp.vec3(float(du[0]), float(du[1]), float(du[2])) * (1e-3 * g * hmm * unit_mm)
            if total[0] > 0.0:
                f_e += taut_force * (weight[s] / total[0])
            mag = wp.length(f_e)
            r = region[e]
            if mag > 0.0 and r > 0:
                wp.atomic_add(sums, r - 1, mag)
                wp.atomic_max(sums, 3 + r, mag)
        force[s] = f_e
        s += 1


@wp.kernel
def couple(nodes: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3i), alive: wp.array(dtype=wp.int32),
           unit_mm: float, count: int, serial: int,
           # outputs
           node_elem: wp.array(dtype=wp.int32), last: wp.array(dtype=wp.vec3i), node_q: wp.array(dtype=wp.vec3),
           freed: wp.array(dtype=wp.int32)):
    """Membrane nodes attached to gel move as their element moved since the last call (mm); a node whose element
    was cut is freed (``node_elem`` -1, ``freed[0]`` counts)."""
    lo_i, hi_i = slots(wp.tid(), count, serial)
    s = lo_i
    while s < hi_i:
        e = node_elem[s]
        if e >= 0:
            if alive[e] == 0:
                node_elem[s] = -1
                wp.atomic_add(freed, 0, 1)
            else:
                xe = x[e]
                d = xe - last[s]
                if differ(d, wp.vec3i(0, 0, 0)):
                    m = nodes[s]
                    node_q[m] = node_q[m] + wp.vec3(float(d[0]), float(d[1]), float(d[2])) * unit_mm
                    last[s] = xe
        s += 1
