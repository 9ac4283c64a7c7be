"""The membrane's Model (what never changes), State (what evolves) and Control (what the instruments drive).

Units, everywhere in ``biomech``: lengths mm, time s, mass kg, force mN (kg·mm/s² = mN), so a spring constant in
mN/mm equals N/m, and a damping coefficient in mN·s/mm equals kg/s. Positions are in the ``eye`` frame: the membrane
is attached to the eyeball, so it is simulated there and the instruments are brought into it.

A :class:`ModelBuilder` collects particles (mass nodes), springs (seed equation 1: ``F_i = sum_j C_ij (|x_j - x_i|
- R_ij) (x_j - x_i)/|x_j - x_i| - D_i v_i``), triangles (for drawing and for tearing) and each node's adhesion to the
retina; :meth:`ModelBuilder.finalize` checks everything and uploads it to a Warp device, refusing a degenerate
triangle or a parameter out of range with :class:`ModelError` naming the item.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from biomech.errors import ModelError

__all__ = ["SPRING_BENDING", "SPRING_STRUCTURAL", "Control", "Model", "ModelBuilder", "ModelError", "State"]

SPRING_STRUCTURAL = 0  # a triangle edge: it tears above its strain threshold
SPRING_BENDING = 1  # across an edge shared by two triangles: it resists folding and goes when either triangle goes

# Below this area (mm²) a triangle is degenerate: its normal and its edges' directions are meaningless.
MIN_TRIANGLE_AREA_MM2 = 1e-10


@dataclass
class ModelBuilder:
    """Collects a mass-spring membrane in host arrays; :meth:`finalize` checks it and makes a :class:`Model`.

    Attributes:
        gravity: (3,) mm/s², eye frame. Zero by default: the membrane floats in vitreous of about its own density.
        wall_radius_mm: the retina, a sphere about the eye-frame origin that nodes cannot pass (0: no wall).
    """

    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wall_radius_mm: float = 0.0
    _q: list = field(default_factory=list)
    _mass: list = field(default_factory=list)
    _damping: list = field(default_factory=list)
    _fixed: list = field(default_factory=list)
    _adh_k: list = field(default_factory=list)
    _adh_break: list = field(default_factory=list)
    _springs: list = field(default_factory=list)
    _spring_k: list = field(default_factory=list)
    _spring_rest: list = field(default_factory=list)
    _spring_tear: list = field(default_factory=list)
    _spring_kind: list = field(default_factory=list)
    _spring_tris: list = field(default_factory=list)
    _tris: list = field(default_factory=list)

    @property
    def particle_count(self) -> int:
        return len(self._q)

    def add_particle(self, pos_mm, mass_kg: float, damping: float = 0.0, fixed: bool = False,
                     adhesion_stiffness: float = 0.0, adhesion_break_mn: float = math.inf) -> int:
        """Add a node at ``pos_mm`` (3,) mm; return its index.

        Args:
            mass_kg: node mass, kg (> 0).
            damping: ``D_i`` of equation 1, mN·s/mm (>= 0): drag of the vitreous on the node.
            fixed: held at its initial position (a pinned rim, say).
            adhesion_stiffness: stiffness of the spring tying the node to where it was built, mN/mm (>= 0; 0: none).
            adhesion_break_mn: the force at which that spring lets go, mN (> 0).
        """
        self._q.append(np.asarray(pos_mm, dtype=float).reshape(3))
        self._mass.append(float(mass_kg))
        self._damping.append(float(damping))
        self._fixed.append(bool(fixed))
        self._adh_k.append(float(adhesion_stiffness))
        self._adh_break.append(float(adhesion_break_mn))
        return len(self._q) - 1

    def add_spring(self, i: int, j: int, stiffness: float, rest_mm: float | None = None,
                   tear_strain: float = math.inf, kind: int = SPRING_STRUCTURAL,
                   triangles: tuple[int, int] = (-1, -1)) -> int:
        """Add a spring between nodes ``i`` and ``j``; return its index.

        Args:
            stiffness: ``C_ij``, mN/mm (>= 0).
            rest_mm: ``R_ij``, mm (> 0); None for the current distance.
            tear_strain: the spring breaks when ``(l - R) / R`` exceeds this (> 0; inf: never by strain).
            kind: :data:`SPRING_STRUCTURAL` or :data:`SPRING_BENDING`.
            triangles: the triangles it belongs to (structural) or spans (bending), -1 for none; filled in by
                :meth:`finalize` for structural springs on triangle edges.
        """
        if rest_mm is None:
            rest_mm = float(np.linalg.norm(self._q[j] - self._q[i])) if max(i, j) < len(self._q) else float("nan")
        self._springs.append((int(i), int(j)))
        self._spring_k.append(float(stiffness))
        self._spring_rest.append(float(rest_mm))
        self._spring_tear.append(float(tear_strain))
        self._spring_kind.append(int(kind))
        self._spring_tris.append(tuple(int(t) for t in triangles))
        return len(self._springs) - 1

    def add_triangle(self, i: int, j: int, k: int) -> int:
        """Add a triangle (counter-clockwise seen from the vitreous side); return its index."""
        self._tris.append((int(i), int(j), int(k)))
        return len(self._tris) - 1

    def add_membrane(self, points_mm: np.ndarray, triangles: np.ndarray, mass_kg: np.ndarray | float,
                     damping: np.ndarray | float, stiffness: float, bend_stiffness: float, tear_strain: float,
                     adhesion_stiffness: np.ndarray | float = 0.0,
                     adhesion_break_mn: np.ndarray | float = math.inf) -> None:
        """Add a triangulated sheet: nodes, a structural spring per edge, a bending spring across each inner edge.

        Args:
            points_mm: (N, 3) node positions, mm (rest shape).
            triangles: (M, 3) node indices (into ``points_mm``).
            mass_kg: node mass, kg; damping: ``D_i``, mN·s/mm; adhesion_stiffness: mN/mm; adhesion_break_mn: mN
                (the adhesion map): each a scalar or (N,).
            stiffness, bend_stiffness: structural and bending spring constants, mN/mm.
            tear_strain: structural springs tear above this strain.
        """
        points = np.asarray(points_mm, dtype=float)
        tris = np.asarray(triangles)
        n0, t0 = len(self._q), len(self._tris)
        per_node = [np.broadcast_to(np.asarray(v, dtype=float), (len(points),))
                    for v in (mass_kg, damping, adhesion_stiffness, adhesion_break_mn)]
        for p, m, d, ka, kb in zip(points, *per_node, strict=True):
            self.add_particle(p, m, d, adhesion_stiffness=ka, adhesion_break_mn=kb)
        for t in tris:
            self.add_triangle(*(int(v) + n0 for v in t))
        edges: dict[tuple[int, int], list[tuple[int, int]]] = {}  # edge -> [(triangle, opposite node)]
        for m, t in enumerate(tris):
            a, b, c = (int(v) + n0 for v in t)
            for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
                edges.setdefault((min(u, v), max(u, v)), []).append((t0 + m, w))
        for (u, v), adj in edges.items():
            self.add_spring(u, v, stiffness, tear_strain=tear_strain)
            if len(adj) == 2 and bend_stiffness > 0:
                (ta, wa), (tb, wb) = adj
                self.add_spring(wa, wb, bend_stiffness, kind=SPRING_BENDING, triangles=(ta, tb))

    def finalize(self, device: str = "cpu") -> Model:
        """Check the membrane and upload it to ``device`` (``cpu`` or ``cuda[:i]``).

        Raises:
            ModelError: no nodes; a non-finite position; mass <= 0; negative damping, stiffness or adhesion; a
                non-positive rest length, break force or tear strain; a spring or triangle naming a missing or
                repeated node; a degenerate (zero-area) triangle; a triangle with more than two neighbours on an edge.
        """
        n = len(self._q)
        if n == 0:
            raise ModelError("membrane: no nodes")
        q = np.array(self._q, dtype=float)
        _check(np.all(np.isfinite(q), axis=1), "node", "position", q, "must be finite")
        mass = np.array(self._mass)
        _check(np.isfinite(mass) & (mass > 0), "node", "mass_kg", mass, "must be > 0 and finite")
        damping = np.array(self._damping)
        _check(np.isfinite(damping) & (damping >= 0), "node", "damping", damping, "must be >= 0 and finite")
        adh_k = np.array(self._adh_k)
        _check(np.isfinite(adh_k) & (adh_k >= 0), "node", "adhesion_stiffness", adh_k, "must be >= 0 and finite")
        adh_b = np.array(self._adh_break)
        _check(~np.isnan(adh_b) & (adh_b > 0), "node", "adhesion_break_mn", adh_b, "must be > 0")
        if self.wall_radius_mm < 0 or not math.isfinite(self.wall_radius_mm):
            raise ModelError(f"wall_radius_mm = {self.wall_radius_mm}: must be >= 0 and finite")
        if not all(math.isfinite(g) for g in self.gravity):
            raise ModelError(f"gravity = {self.gravity}: must be finite")

        tris = np.array(self._tris, dtype=np.int64).reshape(-1, 3)
        _check_indices(tris, n, "triangle")
        if len(tris):
            area = 0.5 * np.linalg.norm(np.cross(q[tris[:, 1]] - q[tris[:, 0]], q[tris[:, 2]] - q[tris[:, 0]]),
                                        axis=1)
            _check(area > MIN_TRIANGLE_AREA_MM2, "triangle", "area (mm²)", area,
                   f"is degenerate (area <= {MIN_TRIANGLE_AREA_MM2} mm²)")

        springs = np.array(self._springs, dtype=np.int64).reshape(-1, 2)
        _check_indices(springs, n, "spring")
        k = np.array(self._spring_k)
        _check(np.isfinite(k) & (k >= 0), "spring", "stiffness", k, "must be >= 0 and finite")
        rest = np.array(self._spring_rest)
        _check(np.isfinite(rest) & (rest > 0), "spring", "rest_mm", rest, "must be > 0 and finite")
        tear = np.array(self._spring_tear)
        _check(~np.isnan(tear) & (tear > 0), "spring", "tear_strain", tear, "must be > 0")
        kind = np.array(self._spring_kind, dtype=np.int32)
        _check(np.isin(kind, (SPRING_STRUCTURAL, SPRING_BENDING)), "spring", "kind", kind, "must be 0 or 1")
        spring_tris = np.array(self._spring_tris, dtype=np.int64).reshape(-1, 2)

        # Which structural spring is which triangle edge, and which triangles each structural spring borders.
        tri_edges = np.full((len(tris), 3), -1, dtype=np.int64)
        lookup = {(min(a, b), max(a, b)): s for s, (a, b) in enumerate(springs) if kind[s] == SPRING_STRUCTURAL}
        border: dict[int, list[int]] = {}
        for m, (a, b, c) in enumerate(tris):
            for e, (u, v) in enumerate(((a, b), (b, c), (c, a))):
                s = lookup.get((min(u, v), max(u, v)))
                if s is None:
                    raise ModelError(f"triangle {m}: edge ({u}, {v}) has no structural spring")
                tri_edges[m, e] = s
                border.setdefault(s, []).append(m)
        for s, ms in border.items():
            if len(ms) > 2:
                raise ModelError(f"spring {s}: edge ({springs[s, 0]}, {springs[s, 1]}) is shared by {len(ms)} "
                                 "triangles; a membrane is a surface (at most two)")
            spring_tris[s] = (ms + [-1])[:2]
        return Model(device, q, mass, damping, np.array(self._fixed, dtype=np.int32), adh_k, adh_b, springs, k, rest,
                     tear, kind, spring_tris, tris, tri_edges, np.array(self.gravity, dtype=float),
                     float(self.wall_radius_mm))


def _check(ok: np.ndarray, what: str, name: str, values: np.ndarray, why: str) -> None:
    bad = np.flatnonzero(~np.asarray(ok))
    if len(bad):
        i = int(bad[0])
        v = values[i].tolist() if hasattr(values[i], "tolist") else values[i]
        raise ModelError(f"{what} {i}: {name} = {v} {why}" + (f" ({len(bad)} such)" if len(bad) > 1 else ""))


def _check_indices(idx: np.ndarray, n: int, what: str) -> None:
    bad = np.flatnonzero(np.any((idx < 0) | (idx >= n), axis=1))
    if len(bad):
        r = int(bad[0])
        raise ModelError(f"{what} {r}: nodes {idx[r].tolist()} out of range (0..{n - 1})")
    s = np.sort(idx, axis=1)
    bad = np.flatnonzero(np.any(s[:, 1:] == s[:, :-1], axis=1))
    if len(bad):
        r = int(bad[0])
        raise ModelError(f"{what} {r}: nodes {idx[r].tolist()} repeat a node (degenerate)")


class Model:
    """The finalized membrane on one Warp device (see :class:`ModelBuilder`). Never changes while it runs.

    Host copies (numpy) keep the ``_np`` suffix; device arrays are Warp arrays.

    Attributes:
        particle_count, spring_count, tri_count: N, S, M.
        particle_q0: (N,) vec3 rest positions, mm (also the adhesion anchors on the retina).
        particle_mass, particle_inv_mass: (N,) kg, 1/kg. particle_damping: (N,) ``D_i``, mN·s/mm.
        particle_fixed: (N,) int, 1 for nodes held at their rest position.
        adhesion_stiffness: (N,) mN/mm; adhesion_break: (N,) mN.
        spring_indices: (S, 2) int; spring_stiffness (S,) mN/mm; spring_rest (S,) mm; spring_tear_strain (S,);
            spring_kind (S,) int; spring_tris (S, 2) int (-1: none).
        tri_indices: (M, 3) int; tri_edges: (M, 3) int, the structural springs along each triangle's edges.
        gravity: vec3, mm/s²; wall_radius_mm: the retina sphere (0: none).
    """

    def __init__(self, device, q, mass, damping, fixed, adh_k, adh_b, springs, k, rest, tear, kind, spring_tris, tris,
                 tri_edges, gravity, wall_radius_mm):
        self.device = wp.get_device(device)
        d = self.device
        self.particle_count, self.spring_count, self.tri_count = len(q), len(springs), len(tris)
        self.particle_q0_np, self.tri_indices_np, self.spring_indices_np = q.astype(np.float32), tris, springs
        self.spring_kind_np, self.particle_fixed_np = kind, fixed
        self.particle_mass_np, self.spring_stiffness_np, self.spring_rest_np = mass, k, rest
        self.adhesion_stiffness_np, self.adhesion_break_np = adh_k, adh_b
        self.particle_q0 = wp.array(q, dtype=wp.vec3, device=d)
        self.particle_mass = wp.array(mass, dtype=float, device=d)
        self.particle_inv_mass = wp.array(1.0 / mass, dtype=float, device=d)
        self.particle_damping = wp.array(damping, dtype=float, device=d)
        self.particle_fixed = wp.array(fixed, dtype=int, device=d)
        self.adhesion_stiffness = wp.array(adh_k, dtype=float, device=d)
        self.adhesion_break = wp.array(np.minimum(adh_b, 1e30), dtype=float, device=d)
        self.spring_indices = wp.array(springs.astype(np.int32).reshape(-1, 2), dtype=int, device=d)
        self.spring_stiffness = wp.array(k, dtype=float, device=d)
        self.spring_rest = wp.array(rest, dtype=float, device=d)
        self.spring_tear_strain = wp.array(np.minimum(tear, 1e30), dtype=float, device=d)
        self.spring_kind = wp.array(kind, dtype=int, device=d)
        self.spring_tris = wp.array(spring_tris.astype(np.int32).reshape(-1, 2), dtype=int, device=d)
        self.tri_indices = wp.array(tris.astype(np.int32).reshape(-1, 3), dtype=int, device=d)
        self.tri_edges = wp.array(tri_edges.astype(np.int32).reshape(-1, 3), dtype=int, device=d)
        self.gravity = wp.vec3(*gravity)
        self.wall_radius_mm = wall_radius_mm

    def state(self) -> State:
        """A fresh State: every node at rest where it was built, every adhesion and spring intact."""
        return State(self)

    def control(self, instruments=None) -> Control:
        """A fresh Control on ``instruments`` (None: a private set, empty): nothing grasped, no suction."""
        return Control(self, instruments)


class State:
    """What evolves: positions, velocities and the damage (adhesions let go, springs torn).

    Attributes:
        particle_q: (N,) vec3 mm, eye frame. particle_qd: (N,) vec3 mm/s.
        adhesion_intact: (N,) int, 1 while the node is held to the retina.
        spring_intact: (S,) int, 1 while the spring is whole.
    """

    def __init__(self, model: Model):
        d = model.device
        self.particle_q = wp.clone(model.particle_q0)
        self.particle_qd = wp.zeros(model.particle_count, dtype=wp.vec3, device=d)
        self.adhesion_intact = wp.array((model.adhesion_stiffness_np > 0).astype(np.int32), dtype=int, device=d)
        self.spring_intact = wp.ones(model.spring_count, dtype=int, device=d)

    def assign(self, other: State) -> None:
        """Copy ``other`` into this state."""
        for name in ("particle_q", "particle_qd", "adhesion_intact", "spring_intact"):
            wp.copy(getattr(self, name), getattr(other, name))


class Control:
    """What the instruments drive on the membrane, on the device: the shared instruments (shafts, ports, tips) and
    the membrane's own response to them (which nodes are held, where).

    Args:
        model: the membrane.
        instruments: the world's shared instruments (see :class:`biomech.instruments.Instruments`); None for a
            private set with no instrument in the eye (a solver run on its own, as the tests do).

    Attributes:
        instruments: the shared instruments (shafts, tips, ports, suction levels), eye frame, mm.
        kinematic: (N,) int, 1 for nodes moved by an instrument or pinned (they ignore forces).
        kinematic_qd: (N,) vec3 mm/s, their velocity over the step.
        grasped: (N,) int, 1 for nodes the forceps hold. grasp_offset: (N,) vec3 mm, each held node in the jaws'
            frame (tip at the origin, the axis as when they closed).
        grasp_slot: (1,) int, the instruments' slot of the forceps that hold. grasp_rot: (1,) quat (x, y, z, w), the
            jaws' turn since they closed.
        suction_pull_mn: the pull at a vitrector's port at full suction, mN. suction_radius_mm: how far it reaches.
    """

    def __init__(self, model: Model, instruments=None):
        from biomech.instruments import Instruments

        d = model.device
        n = model.particle_count
        self.instruments = Instruments(d) if instruments is None else instruments
        if self.instruments.device != d:
            raise ModelError(f"instruments on {self.instruments.device}, membrane on {d}: must be one device")
        self.kinematic = wp.array(model.particle_fixed_np, dtype=int, device=d)
        self.kinematic_qd = wp.zeros(n, dtype=wp.vec3, device=d)
        self.grasped = wp.zeros(n, dtype=int, device=d)
        self.grasp_offset = wp.zeros(n, dtype=wp.vec3, device=d)
        self.grasp_slot = wp.zeros(1, dtype=int, device=d)
        self.grasp_rot = wp.array([[0.0, 0.0, 0.0, 1.0]], dtype=wp.quat, device=d)
        self.suction_pull_mn = 0.0
        self.suction_radius_mm = 0.5
