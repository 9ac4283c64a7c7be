"""Warp kernels of the membrane outside the integrators (cpu and cuda alike): contact, tearing, instruments. The
integrators' kernels are in ``kernels_solver.py``; orchestration lives in ``solver.py``, ``tearing.py`` and
``membrane.py``.

Units: mm, s, kg, mN (see ``model.py``). Inputs come first, outputs after the ``# outputs`` comment.

Every kernel over elements takes ``count`` (how many) and ``chunk`` (how many each thread does): on a GPU ``chunk``
is 1, one thread an element; on the CPU, where Warp runs threads one after another and each costs about 10 ns of
overhead, one thread walks them all (``chunk = count``), which halves the time of the spring kernels. The walk is a
``while`` loop: Warp's ``for ... in range()`` costs about 3 ns an iteration on the CPU, a ``while`` about 1 ns.
"""

from __future__ import annotations

import warp as wp

from biomech.instruments import SLOTS

wp.set_module_options({"enable_backward": False})

# A spring shorter than this (mm) has no direction: it exerts nothing rather than a NaN.
MIN_LENGTH_MM = 1e-9

# How many instrument slots the shared arrays hold: a constant, so that loops over them unroll.
SLOT_COUNT = wp.constant(len(SLOTS))


@wp.func(inline=True)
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


# --- tearing and topology ---


@wp.kernel
def tear_by_strain(q: wp.array(dtype=wp.vec3), springs: wp.array2d(dtype=int), rest: wp.array(dtype=float),
                   tear_strain: wp.array(dtype=float), kind: wp.array(dtype=int),
                   count: int, chunk: int,
                   # outputs
                   intact: wp.array(dtype=int), torn: wp.array(dtype=int), torn_rest: wp.array(dtype=float)):
    """A structural spring stretched past its tear strain breaks (``intact`` updated in place; ``torn[0]`` counts,
    ``torn_rest[0]`` sums their rest lengths, mm)."""
    t = wp.tid()
    s = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while s < end - 1:
        s += 1
        if intact[s] == 0 or kind[s] != 0:
            continue
        i = springs[s, 0]
        j = springs[s, 1]
        strain = wp.length(q[j] - q[i]) / rest[s] - 1.0
        if strain > tear_strain[s]:
            intact[s] = 0
            wp.atomic_add(torn, 0, 1)
            wp.atomic_add(torn_rest, 0, rest[s])


@wp.kernel
def triangles_intact(tri_edges: wp.array2d(dtype=int), spring_intact: wp.array(dtype=int), torn: wp.array(dtype=int),
                     seen: wp.array(dtype=int),
                     count: int, chunk: int,
                     # outputs
                     tri_intact: wp.array(dtype=int)):
    """A triangle is intact while all three of its edges are (recomputed only when ``torn[0]`` has moved past
    ``seen[0]``, so that a graph can replay it every step for nothing)."""
    t = wp.tid()
    if torn[0] == seen[0]:
        return
    m = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while m < end - 1:
        m += 1
        ok = wp.int32(1)
        for e in range(3):
            if spring_intact[tri_edges[m, e]] == 0:
                ok = 0
        tri_intact[m] = ok


@wp.kernel
def springs_orphaned(spring_tris: wp.array2d(dtype=int), kind: wp.array(dtype=int), tri_intact: wp.array(dtype=int),
                     torn: wp.array(dtype=int), seen: wp.array(dtype=int),
                     count: int, chunk: int,
                     # outputs
                     intact: wp.array(dtype=int)):
    """An edge spring with no intact triangle left, or a bending spring missing one of its two, goes too (only when
    ``torn[0]`` has moved past ``seen[0]``)."""
    t = wp.tid()
    if torn[0] == seen[0]:
        return
    s = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while s < end - 1:
        s += 1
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


@wp.kernel
def topology_seen(torn: wp.array(dtype=int),
                  # outputs
                  seen: wp.array(dtype=int)):
    """The topology is up to date with ``torn[0]`` tears (launch with one thread)."""
    seen[0] = torn[0]


# --- instruments ---


@wp.kernel
def grasp_select(q: wp.array(dtype=wp.vec3), fixed: wp.array(dtype=int), jaw_a: wp.vec3, jaw_b: wp.vec3,
                 radius: float,
                 count: int, chunk: int,
                 # outputs
                 grasped: wp.array(dtype=int), selected: wp.array(dtype=int)):
    """Nodes within ``radius`` (mm) of the closing jaws (segment ``jaw_a``-``jaw_b``, mm) are grasped."""
    t = wp.tid()
    i = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while i < end - 1:
        i += 1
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
    i = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while i < end - 1:
        i += 1
        if grasped[i] != 0:
            offset[i] = wp.quat_rotate(rot_inv, q[i] - tip)


@wp.kernel
def kinematic_targets(q: wp.array(dtype=wp.vec3), q0: wp.array(dtype=wp.vec3), fixed: wp.array(dtype=int),
                      grasped: wp.array(dtype=int), offset: wp.array(dtype=wp.vec3), tips: wp.array(dtype=wp.vec3),
                      slot: wp.array(dtype=int), tool_rot: wp.array(dtype=wp.quat), dt: float,
                      count: int, chunk: int,
                      # outputs
                      kinematic: wp.array(dtype=int), kinematic_qd: wp.array(dtype=wp.vec3)):
    """The velocity (mm/s) that brings each pinned node to its rest position and each grasped node to its place in
    the jaws (tip ``tips[slot[0]]``, rotation ``tool_rot[0]``) by the end of a step of ``dt`` seconds."""
    t = wp.tid()
    tip = tips[slot[0]]
    i = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while i < end - 1:
        i += 1
        if fixed[i] != 0:
            kinematic[i] = 1
            kinematic_qd[i] = (q0[i] - q[i]) / dt
        elif grasped[i] != 0:
            kinematic[i] = 1
            kinematic_qd[i] = (tip + wp.quat_rotate(tool_rot[0], offset[i]) - q[i]) / dt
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
    i = t * chunk - 1
    end = wp.min(t * chunk + chunk, count)
    while i < end - 1:
        i += 1
        if grasped[i] != 0:
            wp.atomic_sub(total, 0, f[i])
