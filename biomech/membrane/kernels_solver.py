"""Warp kernels of the two integrators (cpu and cuda alike); orchestration lives in ``solver.py``.

Units: mm, s, kg, mN (see ``model.py``). Inputs come first, outputs after the ``# outputs`` comment.

Each phase of a step is a ``wp.func`` on one element (a node or a spring), and is launched two ways:

- on a GPU, one kernel a phase, one thread an element; sums over all nodes (the conjugate-gradient dot products)
  go into ``slots`` partial sums per iteration, thread ``i`` adding to slot ``i % slots``, so that thousands of
  threads do not contend for one address;
- on the CPU, where Warp runs a launch's threads one after another, one launch of one thread walks every phase of
  the whole step (``*_step_serial``): a launch costs 4-10 µs there and a CG iteration three of them, which was more
  than the iteration's arithmetic for 1,500 nodes. Its loops are ``while`` loops: Warp's ``for ... in range()``
  costs about 3 ns an iteration on the CPU, a ``while`` about 1 ns, against 5-10 ns for a spring's work.

Both run the same element functions in the same order and stop the CG at the same test, so they agree to rounding.

The stiffness of each spring is kept matrix-free: ``K = C (n n^T + g (I - n n^T))`` with ``g = max(0, 1 - R/l)``
is stored as ``u = sqrt(h² C (1 - g)) n`` and ``b = h² C g``, so that ``h² K d = (u·d) u + b d`` (four floats a
spring instead of nine).
"""

from __future__ import annotations

import warp as wp

from biomech.membrane.kernels import MIN_LENGTH_MM, SLOT_COUNT, wall_and_shafts

wp.set_module_options({"enable_backward": False})


@wp.struct
class StepArgs:
    """Everything a step reads and writes, gathered once per (state_in, state_out, control) (see ``solver.py``).

    Model: ``mass``, ``inv_mass`` (N,) kg, 1/kg; ``damping`` (N,) mN·s/mm; ``anchor`` (N,) mm; ``adh_k`` (N,) mN/mm;
    ``adh_break`` (N,) mN; ``springs`` (S, 2); ``k`` (S,) mN/mm; ``rest`` (S,) mm; ``gravity`` mm/s²; ``wall_r`` mm.
    State in: ``q`` mm, ``qd`` mm/s, ``adh_in``, ``intact_in``. Control: ``kinematic``, ``kinematic_qd`` mm/s,
    ``port`` (T,) mm and ``suction`` (T,) 0..1 float64 of each instrument slot, ``pull`` mN at full suction
    (float64: the pull rounds once, from the product of doubles), ``suction_r`` mm, ``shaft_a``, ``shaft_b`` mm,
    ``shaft_r`` mm (the shared instruments, ``biomech.instruments``).
    Outputs: ``f`` (N,) mN (the forces at the start of the step), ``adh_out``, ``intact_out``, ``q_out``, ``qd_out``.
    """

    q: wp.array(dtype=wp.vec3)
    qd: wp.array(dtype=wp.vec3)
    mass: wp.array(dtype=float)
    inv_mass: wp.array(dtype=float)
    damping: wp.array(dtype=float)
    anchor: wp.array(dtype=wp.vec3)
    adh_k: wp.array(dtype=float)
    adh_break: wp.array(dtype=float)
    adh_in: wp.array(dtype=int)
    springs: wp.array2d(dtype=int)
    k: wp.array(dtype=float)
    rest: wp.array(dtype=float)
    intact_in: wp.array(dtype=int)
    gravity: wp.vec3
    port: wp.array(dtype=wp.vec3)
    suction: wp.array(dtype=wp.float64)
    pull: wp.float64
    suction_r: float
    kinematic: wp.array(dtype=int)
    kinematic_qd: wp.array(dtype=wp.vec3)
    wall_r: float
    shaft_a: wp.array(dtype=wp.vec3)
    shaft_b: wp.array(dtype=wp.vec3)
    shaft_r: wp.array(dtype=float)
    # outputs
    f: wp.array(dtype=wp.vec3)
    adh_out: wp.array(dtype=int)
    intact_out: wp.array(dtype=int)
    q_out: wp.array(dtype=wp.vec3)
    qd_out: wp.array(dtype=wp.vec3)


@wp.struct
class CgArrays:
    """The implicit solver's work arrays: ``a_node`` (N,) the node part ``m + h D + h² k_adh`` of the matrix;
    ``precond`` (N,) its diagonal; ``v`` (N,) the unknown velocities, mm/s; ``y`` (N,) ``A v`` of the first guess;
    ``r``, ``z``, ``p``, ``ap`` (N,) the CG vectors; ``kdir`` (S,) each spring's ``(u, b)`` (module docstring);
    ``rz``, ``pap`` (iterations + 2, slots) partial sums of ``r·z`` and ``p·A p``; ``iters`` (1,) iterations used."""

    a_node: wp.array(dtype=float)
    precond: wp.array(dtype=wp.vec3)
    v: wp.array(dtype=wp.vec3)
    y: wp.array(dtype=wp.vec3)
    r: wp.array(dtype=wp.vec3)
    z: wp.array(dtype=wp.vec3)
    p: wp.array(dtype=wp.vec3)
    ap: wp.array(dtype=wp.vec3)
    kdir: wp.array(dtype=wp.vec4)
    rz: wp.array2d(dtype=float)
    pap: wp.array2d(dtype=float)
    iters: wp.array(dtype=int)


# --- per-element functions, shared by both schedules ---


@wp.func(inline=True)
def node_load(a: StepArgs, i: int, x: wp.vec3) -> wp.vec3:
    """Node ``i`` at ``x``: gravity, adhesion (letting go above its break force; writes ``adh_out``) and suction,
    mN. Drag is left to the integrator. The adhesion's stiffness is returned by :func:`adhesion_k`."""
    fi = a.mass[i] * a.gravity
    held = a.adh_in[i]
    if held != 0:
        fa = a.adh_k[i] * (a.anchor[i] - x)
        if wp.length(fa) > a.adh_break[i]:
            held = 0
        else:
            fi = fi + fa
    a.adh_out[i] = held
    for c in range(SLOT_COUNT):
        s = wp.float32(a.pull * a.suction[c])
        if s > 0.0:
            d = a.port[c] - x
            ln = wp.length(d)
            if ln < a.suction_r and ln > MIN_LENGTH_MM:
                w = 1.0 - ln / a.suction_r
                fi = fi + (s * w * w / ln) * d
    return fi


@wp.func(inline=True)
def spring_force(a: StepArgs, s: int):
    """Spring ``s``: equation 1's ``C (l - R) (x_j - x_i)/l`` added to ``f`` (mN) of both ends; copies its flag."""
    ok = a.intact_in[s]
    a.intact_out[s] = ok
    if ok != 0:
        i = a.springs[s, 0]
        j = a.springs[s, 1]
        d = a.q[j] - a.q[i]
        ln = wp.length(d)
        if ln >= MIN_LENGTH_MM:
            fs = (a.k[s] * (ln - a.rest[s]) / ln) * d
            wp.atomic_add(a.f, i, fs)
            wp.atomic_sub(a.f, j, fs)


@wp.func(inline=True)
def contact_velocity(a: StepArgs, i: int, x: wp.vec3, v: wp.vec3, h: float):
    """Write node ``i`` at ``x`` moving at ``v``: kinematic nodes as given; free nodes projected out of the shafts
    and inside the retina, their velocity losing what points into the obstacle (``v = (x_new - x_old)/h`` would turn
    a shaft's jump into a launch)."""
    if a.kinematic[i] != 0:
        a.q_out[i] = x
        a.qd_out[i] = v
        return
    xc = wall_and_shafts(x, a.wall_r, a.shaft_a, a.shaft_b, a.shaft_r)
    push = xc - x
    lp = wp.length(push)
    vc = v
    if lp > 0.0:
        n = push / lp
        vn = wp.dot(v, n)
        if vn < 0.0:
            vc = v - vn * n
    a.q_out[i] = xc
    a.qd_out[i] = vc


@wp.func(inline=True)
def euler_node_forces(a: StepArgs, i: int):
    a.f[i] = node_load(a, i, a.q[i]) - a.damping[i] * a.qd[i]


@wp.func(inline=True)
def euler_integrate(a: StepArgs, i: int, dt: float):
    """Semi-implicit Euler: ``v += dt f/m``, ``x += dt v``; kinematic nodes move at their set velocity."""
    x0 = a.q[i]
    if a.kinematic[i] != 0:
        v = a.kinematic_qd[i]
        contact_velocity(a, i, x0 + dt * v, v, dt)
    else:
        v = a.qd[i] + (dt * a.inv_mass[i]) * a.f[i]
        contact_velocity(a, i, x0 + dt * v, v, dt)


# implicit Euler: (M + h D + h² K) v1 = M v0 + h f(x0), solved by Jacobi-preconditioned conjugate gradients


@wp.func(inline=True)
def implicit_node(a: StepArgs, c: CgArrays, i: int, h: float):
    """Node ``i`` before the springs: forces without drag (drag is implicit), the node part ``m + h D + h² k_adh``
    of the matrix, the first guess ``v`` (the old velocity, or the set one for kinematic nodes) and its ``A v``."""
    x = a.q[i]
    m = a.mass[i]
    a.f[i] = node_load(a, i, x)
    ka = wp.float32(0.0)
    if a.adh_out[i] != 0:
        ka = a.adh_k[i]
    an = m + h * a.damping[i] + h * h * ka
    c.a_node[i] = an
    c.precond[i] = wp.vec3(an, an, an)
    vi = a.qd[i]
    if a.kinematic[i] != 0:
        vi = a.kinematic_qd[i]
    c.v[i] = vi
    c.y[i] = an * vi


@wp.func(inline=True)
def implicit_spring(a: StepArgs, c: CgArrays, s: int, h2: float):
    """Spring ``s``: its force into ``f``; its stiffness times h² (the compressive part dropped, so the matrix stays
    positive definite) into ``kdir``, its diagonal into the preconditioner and its ``h² K (v_i - v_j)`` into ``y``."""
    ok = a.intact_in[s]
    a.intact_out[s] = ok
    kd = wp.vec4(0.0)
    if ok != 0:
        i = a.springs[s, 0]
        j = a.springs[s, 1]
        d = a.q[j] - a.q[i]
        ln = wp.length(d)
        if ln >= MIN_LENGTH_MM:
            cs = a.k[s]
            fs = (cs * (ln - a.rest[s]) / ln) * d
            wp.atomic_add(a.f, i, fs)
            wp.atomic_sub(a.f, j, fs)
            n = d / ln
            g = wp.max(0.0, 1.0 - a.rest[s] / ln)
            b = h2 * cs * g
            u = wp.sqrt(h2 * cs * (1.0 - g)) * n
            kd = wp.vec4(u[0], u[1], u[2], b)
            dg = wp.cw_mul(u, u) + wp.vec3(b, b, b)
            wp.atomic_add(c.precond, i, dg)
            wp.atomic_add(c.precond, j, dg)
            dv = c.v[i] - c.v[j]
            kv = wp.dot(u, dv) * u + b * dv
            wp.atomic_add(c.y, i, kv)
            wp.atomic_sub(c.y, j, kv)
    c.kdir[s] = kd


@wp.func(inline=True)
def cg_init_node(a: StepArgs, c: CgArrays, i: int, h: float) -> wp.vec2:
    """Residual ``r = b - A v`` with ``b = m v0 + h f`` (zero on kinematic rows), ``z = P^-1 r``, ``p = z``, the
    node part of ``A p``; returns node ``i``'s part of ``(r·z, p·A p)``."""
    ri = wp.vec3(0.0)
    if a.kinematic[i] == 0:
        ri = a.mass[i] * a.qd[i] + h * a.f[i] - c.y[i]
    zi = wp.cw_div(ri, c.precond[i])
    c.r[i] = ri
    c.z[i] = zi
    c.p[i] = zi
    an = c.a_node[i]
    c.ap[i] = an * zi
    return wp.vec2(wp.dot(ri, zi), an * wp.dot(zi, zi))


@wp.func(inline=True)
def cg_spring(c: CgArrays, springs: wp.array2d(dtype=int), s: int) -> float:
    """Spring ``s``'s part of ``A p`` (into ``ap``); returns its part of ``p·A p``."""
    i = springs[s, 0]
    j = springs[s, 1]
    dp = c.p[i] - c.p[j]
    kd = c.kdir[s]
    u = wp.vec3(kd[0], kd[1], kd[2])
    w = wp.dot(u, dp) * u + kd[3] * dp
    wp.atomic_add(c.ap, i, w)
    wp.atomic_sub(c.ap, j, w)
    return wp.dot(dp, w)


@wp.func(inline=True)
def cg_update_node(a: StepArgs, c: CgArrays, i: int, alpha: float) -> float:
    """``v += alpha p``, ``r -= alpha A p``, ``z = P^-1 r``; returns node ``i``'s part of the new ``r·z``."""
    c.v[i] = c.v[i] + alpha * c.p[i]
    ri = wp.vec3(0.0)
    if a.kinematic[i] == 0:
        ri = c.r[i] - alpha * c.ap[i]
    zi = wp.cw_div(ri, c.precond[i])
    c.r[i] = ri
    c.z[i] = zi
    return wp.dot(ri, zi)


@wp.func(inline=True)
def cg_direction_node(c: CgArrays, i: int, beta: float) -> float:
    """``p = z + beta p`` and the node part of the next ``A p``; returns node ``i``'s part of ``p·A p``."""
    pi = c.z[i] + beta * c.p[i]
    c.p[i] = pi
    an = c.a_node[i]
    c.ap[i] = an * pi
    return an * wp.dot(pi, pi)


@wp.func(inline=True)
def implicit_integrate(a: StepArgs, c: CgArrays, i: int, h: float):
    """``x1 = x0 + h v1``, then contact as in :func:`contact_velocity`."""
    vi = c.v[i]
    contact_velocity(a, i, a.q[i] + h * vi, vi, h)


@wp.func(inline=True)
def ratio(num: float, den: float) -> float:
    out = wp.float32(0.0)
    if den > 0.0:
        out = num / den
    return out


# --- the CPU schedule: one launch, one thread, a whole step ---


@wp.kernel
def euler_step_serial(a: StepArgs, dt: float, nodes: int, springs: int):
    """One semi-implicit Euler step of every node and spring (launch with one thread)."""
    i = wp.int32(0)
    while i < nodes:
        euler_node_forces(a, i)
        i += 1
    s = wp.int32(0)
    while s < springs:
        spring_force(a, s)
        s += 1
    i = wp.int32(0)
    while i < nodes:
        euler_integrate(a, i, dt)
        i += 1


@wp.kernel
def implicit_step_serial(a: StepArgs, c: CgArrays, h: float, iterations: int, tol2: float, nodes: int,
                         springs: int):
    """One implicit Euler step: assembly, at most ``iterations`` CG iterations (stopping once ``r·z`` falls to
    ``tol2`` times its first value), integration (launch with one thread)."""
    i = wp.int32(0)
    while i < nodes:
        implicit_node(a, c, i, h)
        i += 1
    s = wp.int32(0)
    while s < springs:
        implicit_spring(a, c, s, h * h)
        s += 1
    rz0 = wp.float32(0.0)
    pap = wp.float32(0.0)
    i = wp.int32(0)
    while i < nodes:
        part = cg_init_node(a, c, i, h)
        rz0 += part[0]
        pap += part[1]
        i += 1
    rz = rz0
    k = wp.int32(0)
    while k < iterations:
        s = wp.int32(0)
        while s < springs:
            pap += cg_spring(c, a.springs, s)
            s += 1
        alpha = ratio(rz, pap)
        rz_new = wp.float32(0.0)
        i = wp.int32(0)
        while i < nodes:
            rz_new += cg_update_node(a, c, i, alpha)
            i += 1
        k += 1
        if rz_new <= tol2 * rz0:
            break
        beta = ratio(rz_new, rz)
        pap = wp.float32(0.0)
        i = wp.int32(0)
        while i < nodes:
            pap += cg_direction_node(c, i, beta)
            i += 1
        rz = rz_new
    c.iters[0] = k
    i = wp.int32(0)
    while i < nodes:
        implicit_integrate(a, c, i, h)
        i += 1


# --- the GPU schedule: one kernel a phase, one thread an element ---


@wp.kernel
def euler_nodes(a: StepArgs):
    euler_node_forces(a, wp.tid())


@wp.kernel
def euler_springs(a: StepArgs):
    spring_force(a, wp.tid())


@wp.kernel
def euler_integrate_nodes(a: StepArgs, dt: float):
    euler_integrate(a, wp.tid(), dt)


@wp.func(inline=True)
def slot_sum(x: wp.array2d(dtype=float), row: int) -> float:
    total = wp.float32(0.0)
    for col in range(x.shape[1]):
        total += x[row, col]
    return total


@wp.func(inline=True)
def converged(c: CgArrays, k: int, tol2: float) -> bool:
    """Whether the CG stopped before iteration ``k``: the serial schedule's test, read from the partial sums (rows
    past the stop stay zero, so the test holds for every later ``k``)."""
    return k > 0 and slot_sum(c.rz, k) <= tol2 * slot_sum(c.rz, 0)


@wp.kernel
def implicit_nodes(a: StepArgs, c: CgArrays, h: float):
    implicit_node(a, c, wp.tid(), h)


@wp.kernel
def implicit_springs(a: StepArgs, c: CgArrays, h2: float):
    implicit_spring(a, c, wp.tid(), h2)


@wp.kernel
def cg_init(a: StepArgs, c: CgArrays, h: float):
    i = wp.tid()
    part = cg_init_node(a, c, i, h)
    slot = i % c.rz.shape[1]
    wp.atomic_add(c.rz, 0, slot, part[0])
    wp.atomic_add(c.pap, 0, slot, part[1])


@wp.kernel
def cg_springs(a: StepArgs, c: CgArrays, k: int, tol2: float):
    s = wp.tid()
    if converged(c, k, tol2):
        return
    wp.atomic_add(c.pap, k, s % c.pap.shape[1], cg_spring(c, a.springs, s))


@wp.kernel
def cg_update(a: StepArgs, c: CgArrays, k: int, tol2: float):
    i = wp.tid()
    if converged(c, k, tol2):
        return
    if i == 0:
        c.iters[0] = k + 1
    alpha = ratio(slot_sum(c.rz, k), slot_sum(c.pap, k))
    wp.atomic_add(c.rz, k + 1, i % c.rz.shape[1], cg_update_node(a, c, i, alpha))


@wp.kernel
def cg_direction(c: CgArrays, k: int, tol2: float):
    i = wp.tid()
    if converged(c, k + 1, tol2):
        return
    beta = ratio(slot_sum(c.rz, k + 1), slot_sum(c.rz, k))
    wp.atomic_add(c.pap, k + 1, i % c.pap.shape[1], cg_direction_node(c, i, beta))


@wp.kernel
def implicit_integrate_nodes(a: StepArgs, c: CgArrays, h: float):
    implicit_integrate(a, c, wp.tid(), h)
