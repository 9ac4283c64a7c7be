"""Warp kernels of the membrane (cpu and cuda alike); orchestration lives in ``membrane.py``, ``tearing.py`` and
``simulation.py``.

Units: mm, s, kg, mN (see ``model.py``). Inputs come first, outputs after the ``# outputs`` comment. Sums over
all nodes (the conjugate-gradient dot products) are accumulated into ``slots`` partial sums per iteration, thread
``i`` adding to slot ``i % slots``, so that on a GPU thousands of threads do not contend for one address; on the
CPU ``slots`` is 1.

Every kernel over elements takes ``count`` (how many) and ``chunk`` (how many each thread does): on a GPU ``chunk``
is 1, one thread an element; on the CPU, where Warp runs threads one after another and each costs about 10 ns of
overhead, one thread walks them all (``chunk = count``), which halves the time of the spring kernels.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

# A spring shorter than this (mm) has no direction: it exerts nothing rather than a NaN.
MIN_LENGTH_MM = 1e-9


@wp.func
def wall_and_shafts(x: wp.vec3, wall_r: float, shaft_a: wp.array(dtype=wp.vec3), shaft_b: wp.array(dtype=wp.vec3),
                    shaft_r: wp.array(dtype=float)) -> wp.vec3:
    """``x`` (mm) pushed out of every shaft capsule, then back inside the retina sphere (radius ``wall_r``, 0: none)."""
    for c in range(shaft_r.shape[0]):
        r = shaft_r[c]
        if r > 0.0:
            a = shaft_a[c]
            ab = shaft_b[c] - a
            u = wp.clamp(wp.dot(x - a, ab) / wp.max(wp.dot(ab, ab), 1e-12), 0.0, 1.0)
            p = a + u * ab
            d = x - p
            ln = wp.length(d)
            if ln < r:
                if ln > MIN_LENGTH_MM:
                    x = p + d * (r / ln)
                else:
                    # On the axis: any direction across it will do; take one perpendicular to the shaft.
                    n = wp.cross(ab, wp.vec3(0.0, 0.0, 1.0))
                    if wp.length(n) < 1e-6:
                        n = wp.cross(ab, wp.vec3(1.0, 0.0, 0.0))
                    x = p + wp.normalize(n) * r
    if wall_r > 0.0:
        ln = wp.length(x)
        if ln > wall_r:
            x = x * (wall_r / ln)
    return x


@wp.kernel
def node_forces(q: wp.array(dtype=wp.vec3), qd: wp.array(dtype=wp.vec3), mass: wp.array(dtype=float),
                damping: wp.array(dtype=float), with_damping: int, anchor: wp.array(dtype=wp.vec3),
                adh_k: wp.array(dtype=float), adh_break: wp.array(dtype=float), adh_in: wp.array(dtype=int),
                gravity: wp.vec3, port: wp.array(dtype=wp.vec3), suction: wp.array(dtype=float), suction_r: float,
                count: int, chunk: int,
                # outputs
                f: wp.array(dtype=wp.vec3), adh_out: wp.array(dtype=int)):
    """Per node: gravity, drag ``-D_i v_i`` (when ``with_damping``), adhesion (breaking above its force), suction.

    Writes ``f`` (N,) mN (springs are added after) and the adhesion flags of the next state.
    """
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        x = q[i]
        fi = mass[i] * gravity
        if with_damping != 0:
            fi = fi - damping[i] * qd[i]
        a = adh_in[i]
        if a != 0:
            fa = adh_k[i] * (anchor[i] - x)
            if wp.length(fa) > adh_break[i]:
                a = 0
            else:
                fi = fi + fa
        adh_out[i] = a
        s = suction[0]
        if s > 0.0:
            d = port[0] - x
            ln = wp.length(d)
            if ln < suction_r and ln > MIN_LENGTH_MM:
                w = 1.0 - ln / suction_r
                fi = fi + (s * w * w / ln) * d
        f[i] = fi


@wp.kernel
def spring_forces(q: wp.array(dtype=wp.vec3), springs: wp.array2d(dtype=int), k: wp.array(dtype=float),
                  rest: wp.array(dtype=float), intact_in: wp.array(dtype=int),
                  count: int, chunk: int,
                  # outputs
                  f: wp.array(dtype=wp.vec3), intact_out: wp.array(dtype=int)):
    """Per spring: equation 1's ``C (l - R) (x_j - x_i)/l`` added to ``f`` (mN) of both ends; copies the flags."""
    t = wp.tid()
    for s in range(t * chunk, wp.min(t * chunk + chunk, count)):
        ok = intact_in[s]
        intact_out[s] = ok
        if ok == 0:
            continue
        i = springs[s, 0]
        j = springs[s, 1]
        d = q[j] - q[i]
        ln = wp.length(d)
        if ln < MIN_LENGTH_MM:
            continue
        fs = (k[s] * (ln - rest[s]) / ln) * d
        wp.atomic_add(f, i, fs)
        wp.atomic_sub(f, j, fs)


@wp.kernel
def integrate_euler(q: wp.array(dtype=wp.vec3), qd: wp.array(dtype=wp.vec3), f: wp.array(dtype=wp.vec3),
                    inv_mass: wp.array(dtype=float), kinematic: wp.array(dtype=int),
                    kinematic_qd: wp.array(dtype=wp.vec3), wall_r: float, shaft_a: wp.array(dtype=wp.vec3),
                    shaft_b: wp.array(dtype=wp.vec3), shaft_r: wp.array(dtype=float), dt: float,
                    count: int, chunk: int,
                    # outputs
                    q_out: wp.array(dtype=wp.vec3), qd_out: wp.array(dtype=wp.vec3)):
    """Semi-implicit (symplectic) Euler: ``v += dt f/m``, ``x += dt v``; kinematic nodes move at their set velocity.

    Contact projects free nodes out of the shafts and inside the retina; the velocity then loses what points into
    the obstacle (``v = (x_new - x_old)/dt`` would turn a shaft's jump into a launch).
    """
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        x0 = q[i]
        if kinematic[i] != 0:
            v = kinematic_qd[i]
            q_out[i] = x0 + dt * v
            qd_out[i] = v
            continue
        v = qd[i] + (dt * inv_mass[i]) * f[i]
        x = x0 + dt * v
        xc = wall_and_shafts(x, wall_r, shaft_a, shaft_b, shaft_r)
        push = xc - x
        lp = wp.length(push)
        if lp > 0.0:
            n = push / lp
            vn = wp.dot(v, n)
            if vn < 0.0:
                v = v - vn * n
        q_out[i] = xc
        qd_out[i] = v


# --- implicit Euler: (M + h D + h² K) v1 = M v0 + h f(x0), solved by Jacobi-preconditioned conjugate gradients ---


@wp.kernel
def implicit_nodes(q: wp.array(dtype=wp.vec3), qd: wp.array(dtype=wp.vec3), mass: wp.array(dtype=float),
                   damping: wp.array(dtype=float), anchor: wp.array(dtype=wp.vec3), adh_k: wp.array(dtype=float),
                   adh_break: wp.array(dtype=float), adh_in: wp.array(dtype=int), gravity: wp.vec3,
                   port: wp.array(dtype=wp.vec3), suction: wp.array(dtype=float), suction_r: float,
                   kinematic: wp.array(dtype=int), kinematic_qd: wp.array(dtype=wp.vec3), h: float,
                   count: int, chunk: int,
                   # outputs
                   f: wp.array(dtype=wp.vec3), adh_out: wp.array(dtype=int), a_node: wp.array(dtype=float),
                   precond: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3)):
    """Per node, before the springs: forces without drag (drag is implicit), the node part ``m + h D + h² k_adh``
    of the system matrix, the first guess ``v`` (the old velocity, or the set one for kinematic nodes) and the
    node part of ``A v``."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        x = q[i]
        m = mass[i]
        fi = m * gravity
        a = adh_in[i]
        ka = wp.float32(0.0)
        if a != 0:
            fa = adh_k[i] * (anchor[i] - x)
            if wp.length(fa) > adh_break[i]:
                a = 0
            else:
                fi = fi + fa
                ka = adh_k[i]
        adh_out[i] = a
        s = suction[0]
        if s > 0.0:
            d = port[0] - x
            ln = wp.length(d)
            if ln < suction_r and ln > MIN_LENGTH_MM:
                w = 1.0 - ln / suction_r
                fi = fi + (s * w * w / ln) * d
        f[i] = fi
        an = m + h * damping[i] + h * h * ka
        a_node[i] = an
        precond[i] = wp.vec3(an, an, an)
        vi = qd[i]
        if kinematic[i] != 0:
            vi = kinematic_qd[i]
        v[i] = vi
        y[i] = an * vi


@wp.kernel
def implicit_springs(q: wp.array(dtype=wp.vec3), springs: wp.array2d(dtype=int), k: wp.array(dtype=float),
                     rest: wp.array(dtype=float), intact_in: wp.array(dtype=int), v: wp.array(dtype=wp.vec3),
                     h2: float,
                     count: int, chunk: int,
                     # outputs
                     f: wp.array(dtype=wp.vec3), block: wp.array(dtype=wp.mat33), precond: wp.array(dtype=wp.vec3),
                     y: wp.array(dtype=wp.vec3), intact_out: wp.array(dtype=int)):
    """Per spring: its force into ``f``, its stiffness block ``K = C (d d^T + max(0, 1 - R/l) (I - d d^T))``
    (the compressive part dropped, so the system stays positive definite) times h² into ``block``, its diagonal
    into the preconditioner, and ``h² K (v_i - v_j)`` into ``y`` (completing ``A v`` for the first guess)."""
    t = wp.tid()
    for s in range(t * chunk, wp.min(t * chunk + chunk, count)):
        ok = intact_in[s]
        intact_out[s] = ok
        if ok == 0:
            block[s] = wp.mat33(0.0)
            continue
        i = springs[s, 0]
        j = springs[s, 1]
        d = q[j] - q[i]
        ln = wp.length(d)
        if ln < MIN_LENGTH_MM:
            block[s] = wp.mat33(0.0)
            continue
        c = k[s]
        fs = (c * (ln - rest[s]) / ln) * d
        wp.atomic_add(f, i, fs)
        wp.atomic_sub(f, j, fs)
        n = d / ln
        nn = wp.outer(n, n)
        g = wp.max(0.0, 1.0 - rest[s] / ln)
        K = (h2 * c) * (nn + g * (wp.identity(n=3, dtype=float) - nn))
        block[s] = K
        dg = wp.vec3(K[0, 0], K[1, 1], K[2, 2])
        wp.atomic_add(precond, i, dg)
        wp.atomic_add(precond, j, dg)
        kv = K * (v[i] - v[j])
        wp.atomic_add(y, i, kv)
        wp.atomic_sub(y, j, kv)


@wp.kernel
def cg_init(qd: wp.array(dtype=wp.vec3), mass: wp.array(dtype=float), f: wp.array(dtype=wp.vec3),
            y: wp.array(dtype=wp.vec3), a_node: wp.array(dtype=float), precond: wp.array(dtype=wp.vec3),
            kinematic: wp.array(dtype=int), h: float, slots: int,
            count: int, chunk: int,
            # outputs
            r: wp.array(dtype=wp.vec3), z: wp.array(dtype=wp.vec3), p: wp.array(dtype=wp.vec3),
            ap: wp.array(dtype=wp.vec3), rz: wp.array2d(dtype=float), pap: wp.array2d(dtype=float)):
    """Residual ``r = b - A v`` with ``b = m v0 + h f`` (zero on kinematic rows), ``z = P^-1 r``, ``p = z``, the
    node part of ``A p``, and the first partial sums of ``r·z`` and ``p·A p``."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        ri = wp.vec3(0.0)
        if kinematic[i] == 0:
            ri = mass[i] * qd[i] + h * f[i] - y[i]
        pc = precond[i]
        zi = wp.cw_div(ri, pc)
        r[i] = ri
        z[i] = zi
        p[i] = zi
        an = a_node[i]
        ap[i] = an * zi
        slot = i % slots
        wp.atomic_add(rz, 0, slot, wp.dot(ri, zi))
        wp.atomic_add(pap, 0, slot, an * wp.dot(zi, zi))


@wp.kernel
def cg_springs(springs: wp.array2d(dtype=int), block: wp.array(dtype=wp.mat33), p: wp.array(dtype=wp.vec3),
               k: int, slots: int,
               count: int, chunk: int,
               # outputs
               ap: wp.array(dtype=wp.vec3), pap: wp.array2d(dtype=float)):
    """The springs' part of ``A p`` and of ``p·A p`` (iteration ``k``)."""
    t = wp.tid()
    for s in range(t * chunk, wp.min(t * chunk + chunk, count)):
        i = springs[s, 0]
        j = springs[s, 1]
        dp = p[i] - p[j]
        kd = block[s] * dp
        wp.atomic_add(ap, i, kd)
        wp.atomic_sub(ap, j, kd)
        wp.atomic_add(pap, k, s % slots, wp.dot(dp, kd))


@wp.func
def slot_sum(a: wp.array2d(dtype=float), row: int) -> float:
    total = wp.float32(0.0)
    for c in range(a.shape[1]):
        total += a[row, c]
    return total


@wp.kernel
def cg_update(p: wp.array(dtype=wp.vec3), ap: wp.array(dtype=wp.vec3), precond: wp.array(dtype=wp.vec3),
              kinematic: wp.array(dtype=int), rz: wp.array2d(dtype=float), pap: wp.array2d(dtype=float),
              k: int, slots: int,
              count: int, chunk: int,
              # outputs
              v: wp.array(dtype=wp.vec3), r: wp.array(dtype=wp.vec3), z: wp.array(dtype=wp.vec3),
              rz_next: wp.array2d(dtype=float)):
    """``alpha = r·z / p·A p``; ``v += alpha p``, ``r -= alpha A p``, ``z = P^-1 r``; the partial sums of the new
    ``r·z`` (row ``k + 1``)."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        denom = slot_sum(pap, k)
        alpha = wp.float32(0.0)
        if denom > 0.0:
            alpha = slot_sum(rz, k) / denom
        v[i] = v[i] + alpha * p[i]
        ri = wp.vec3(0.0)
        if kinematic[i] == 0:
            ri = r[i] - alpha * ap[i]
        zi = wp.cw_div(ri, precond[i])
        r[i] = ri
        z[i] = zi
        wp.atomic_add(rz_next, k + 1, i % slots, wp.dot(ri, zi))


@wp.kernel
def cg_direction(z: wp.array(dtype=wp.vec3), a_node: wp.array(dtype=float), rz: wp.array2d(dtype=float),
                 k: int, slots: int,
                 count: int, chunk: int,
                 # outputs
                 p: wp.array(dtype=wp.vec3), ap: wp.array(dtype=wp.vec3), pap: wp.array2d(dtype=float)):
    """``p = z + beta p`` with ``beta = r·z (new) / r·z (old)``, and the node part of the next ``A p`` and
    ``p·A p``."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        old = slot_sum(rz, k)
        beta = wp.float32(0.0)
        if old > 0.0:
            beta = slot_sum(rz, k + 1) / old
        pi = z[i] + beta * p[i]
        p[i] = pi
        an = a_node[i]
        ap[i] = an * pi
        wp.atomic_add(pap, k + 1, i % slots, an * wp.dot(pi, pi))


@wp.kernel
def integrate_implicit(q: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), kinematic: wp.array(dtype=int),
                       wall_r: float, shaft_a: wp.array(dtype=wp.vec3), shaft_b: wp.array(dtype=wp.vec3),
                       shaft_r: wp.array(dtype=float), h: float,
                       count: int, chunk: int,
                       # outputs
                       q_out: wp.array(dtype=wp.vec3), qd_out: wp.array(dtype=wp.vec3)):
    """``x1 = x0 + h v1``, then the same contact as :func:`integrate_euler`."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        vi = v[i]
        x = q[i] + h * vi
        if kinematic[i] != 0:
            q_out[i] = x
            qd_out[i] = vi
            continue
        xc = wall_and_shafts(x, wall_r, shaft_a, shaft_b, shaft_r)
        push = xc - x
        lp = wp.length(push)
        if lp > 0.0:
            n = push / lp
            vn = wp.dot(vi, n)
            if vn < 0.0:
                vi = vi - vn * n
        q_out[i] = xc
        qd_out[i] = vi


# --- tearing and topology ---


@wp.kernel
def tear_by_strain(q: wp.array(dtype=wp.vec3), springs: wp.array2d(dtype=int), rest: wp.array(dtype=float),
                   tear_strain: wp.array(dtype=float), kind: wp.array(dtype=int),
                   count: int, chunk: int,
                   # outputs
                   intact: wp.array(dtype=int), torn: wp.array(dtype=int)):
    """A structural spring stretched past its tear strain breaks (``intact`` updated in place; ``torn[0]`` counts)."""
    t = wp.tid()
    for s in range(t * chunk, wp.min(t * chunk + chunk, count)):
        if intact[s] == 0 or kind[s] != 0:
            continue
        i = springs[s, 0]
        j = springs[s, 1]
        strain = wp.length(q[j] - q[i]) / rest[s] - 1.0
        if strain > tear_strain[s]:
            intact[s] = 0
            wp.atomic_add(torn, 0, 1)


@wp.kernel
def triangles_intact(tri_edges: wp.array2d(dtype=int), spring_intact: wp.array(dtype=int),
                     count: int, chunk: int,
                     # outputs
                     tri_intact: wp.array(dtype=int)):
    """A triangle is intact while all three of its edges are."""
    t = wp.tid()
    for m in range(t * chunk, wp.min(t * chunk + chunk, count)):
        ok = wp.int32(1)
        for e in range(3):
            if spring_intact[tri_edges[m, e]] == 0:
                ok = 0
        tri_intact[m] = ok


@wp.kernel
def springs_orphaned(spring_tris: wp.array2d(dtype=int), kind: wp.array(dtype=int), tri_intact: wp.array(dtype=int),
                     count: int, chunk: int,
                     # outputs
                     intact: wp.array(dtype=int)):
    """An edge spring with no intact triangle left, or a bending spring missing one of its two, goes too."""
    t = wp.tid()
    for s in range(t * chunk, wp.min(t * chunk + chunk, count)):
        if intact[s] == 0:
            continue
        a = spring_tris[s, 0]
        b = spring_tris[s, 1]
        if a < 0 and b < 0:
            continue
        a_ok = a >= 0 and tri_intact[a] != 0
        b_ok = b >= 0 and tri_intact[b] != 0
        if kind[s] == 1:
            if not (a_ok and b_ok):
                intact[s] = 0
        elif not (a_ok or b_ok):
            intact[s] = 0


# --- instruments ---


@wp.kernel
def grasp_select(q: wp.array(dtype=wp.vec3), fixed: wp.array(dtype=int), jaw_a: wp.vec3, jaw_b: wp.vec3,
                 radius: float,
                 count: int, chunk: int,
                 # outputs
                 grasped: wp.array(dtype=int), selected: wp.array(dtype=int)):
    """Nodes within ``radius`` (mm) of the closing jaws (segment ``jaw_a``-``jaw_b``, mm) are grasped."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        if fixed[i] != 0:
            grasped[i] = 0
            continue
        x = q[i]
        ab = jaw_b - jaw_a
        u = wp.clamp(wp.dot(x - jaw_a, ab) / wp.max(wp.dot(ab, ab), 1e-12), 0.0, 1.0)
        if wp.length(x - (jaw_a + u * ab)) < radius:
            grasped[i] = 1
            wp.atomic_add(selected, 0, 1)
        else:
            grasped[i] = 0


@wp.kernel
def grasp_offsets(q: wp.array(dtype=wp.vec3), grasped: wp.array(dtype=int), tip: wp.vec3, rot_inv: wp.quat,
                  count: int, chunk: int,
                  # outputs
                  offset: wp.array(dtype=wp.vec3)):
    """Each grasped node's position in the tool's frame (tip at the origin), mm."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        if grasped[i] != 0:
            offset[i] = wp.quat_rotate(rot_inv, q[i] - tip)


@wp.kernel
def kinematic_targets(q: wp.array(dtype=wp.vec3), q0: wp.array(dtype=wp.vec3), fixed: wp.array(dtype=int),
                      grasped: wp.array(dtype=int), offset: wp.array(dtype=wp.vec3), tool: wp.array(dtype=wp.vec3),
                      tool_rot: wp.array(dtype=wp.quat), dt: float,
                      count: int, chunk: int,
                      # outputs
                      kinematic: wp.array(dtype=int), kinematic_qd: wp.array(dtype=wp.vec3)):
    """The velocity (mm/s) that brings each pinned node to its rest position and each grasped node to its place in
    the jaws (tip ``tool[0]``, rotation ``tool_rot[0]``) by the end of a step of ``dt`` seconds."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        if fixed[i] != 0:
            kinematic[i] = 1
            kinematic_qd[i] = (q0[i] - q[i]) / dt
        elif grasped[i] != 0:
            kinematic[i] = 1
            kinematic_qd[i] = (tool[0] + wp.quat_rotate(tool_rot[0], offset[i]) - q[i]) / dt
        else:
            kinematic[i] = 0
            kinematic_qd[i] = wp.vec3(0.0)


@wp.kernel
def held_force(f: wp.array(dtype=wp.vec3), grasped: wp.array(dtype=int),
               count: int, chunk: int,
               # outputs
               total: wp.array(dtype=wp.vec3)):
    """The force (mN) the instrument exerts to hold its grasped nodes: minus the tissue's forces on them."""
    t = wp.tid()
    for i in range(t * chunk, wp.min(t * chunk + chunk, count)):
        if grasped[i] != 0:
            wp.atomic_sub(total, 0, f[i])
