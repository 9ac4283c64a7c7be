"""The membrane's two integrators, each bound to one Model: ``solver.step(state_in, state_out, control, dt)``.

``SolverEuler``: semi-implicit (symplectic) Euler, seed equation 1 as it stands. Cheap (three kernels a step) and
energy-conserving without damping, but only stable while ``dt < 2 / omega_max``: stiffer tissue needs more substeps,
which is what made the seed's membrane unstable.

``SolverImplicit``: linearised backward Euler (Baraff & Witkin), ``(M + h D + h² K) v1 = M v0 + h f(x0)``, solved
by conjugate gradients preconditioned with the diagonal, warm-started from the old velocities. Chosen over XPBD and
VBD because its fixed point is the exact static equilibrium whatever the stiffness or iteration count (XPBD's drifts
with the ratio of stiffness to substep, which would bias the peel force the scoring reads), because it stays a
mass-spring model with the seed's constants and drag rather than a model of constraints, and because each CG
iteration is three data-parallel kernels with no host round trip, so a fixed count replays as a CUDA graph. The
compressive part of each spring's geometric stiffness is dropped so the matrix stays positive definite; a step then
damps rather than amplifies for any stiffness and any ``h`` (unconditionally stable), at the price of numerical
damping of fast modes.

Kernel launches are recorded once per (state_in, state_out, control, dt) and replayed (``wp.Launch``): a Python
``wp.launch`` costs about 25 µs on the CPU, a replay about 5 µs, and the 1,500-node budget is 500 µs per simulated ms.
"""

from __future__ import annotations

import warp as wp

from biomech import kernels_membrane as K
from biomech.model import Control, Model, State

# Per-iteration partial sums for the CG dot products: thread i adds to slot i % SLOTS (see kernels_membrane).
GPU_SLOTS = 64


def record(kernel, count: int, inputs: list, outputs: list, device) -> wp.Launch:
    """A recorded launch of ``kernel`` over ``count`` elements (``count`` and ``chunk`` appended to ``inputs``): one
    thread an element on a GPU, one thread for all of them on the CPU (see ``kernels_membrane``)."""
    device = wp.get_device(device)
    chunk = max(count, 1) if device.is_cpu else 1
    dim = (count + chunk - 1) // chunk
    return wp.launch(kernel, dim, inputs=[*inputs, count, chunk], outputs=outputs, device=device, record_cmd=True)


class _Recorder:
    """Caches recorded launches by key, so that each step replays them instead of packing arguments again."""

    def __init__(self, device):
        self.device = device
        self._cache: dict = {}

    def get(self, key, make):
        cmds = self._cache.get(key)
        if cmds is None:
            if len(self._cache) > 8:  # states come and go in tests; steady running uses two (ping-pong)
                self._cache.clear()
            cmds = self._cache[key] = make()
        return cmds

    def launch(self, kernel, count, inputs, outputs):
        return record(kernel, count, inputs, outputs, self.device)


class SolverEuler:
    """Semi-implicit Euler on one model (see the module docstring).

    Attributes:
        particle_f: (N,) vec3 mN, the forces of the last step (read by the grasp force).
    """

    name = "euler"

    def __init__(self, model: Model):
        self.model = model
        self.particle_f = wp.zeros(model.particle_count, dtype=wp.vec3, device=model.device)
        self._rec = _Recorder(model.device)

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        """Advance ``dt`` seconds from ``state_in`` into ``state_out`` (distinct objects)."""
        key = (id(state_in), id(state_out), id(control), float(dt))
        for cmd in self._rec.get(key, lambda: self._record(state_in, state_out, control, float(dt))):
            cmd.launch()

    def _record(self, si: State, so: State, c: Control, dt: float) -> list:
        m, r, f = self.model, self._rec, self.particle_f
        return [
            r.launch(K.node_forces, m.particle_count,
                     [si.particle_q, si.particle_qd, m.particle_mass, m.particle_damping, 1, m.particle_q0,
                      m.adhesion_stiffness, m.adhesion_break, si.adhesion_intact, m.gravity, c.suction_port,
                      c.suction_force, c.suction_radius_mm], [f, so.adhesion_intact]),
            r.launch(K.spring_forces, m.spring_count,
                     [si.particle_q, m.spring_indices, m.spring_stiffness, m.spring_rest, si.spring_intact],
                     [f, so.spring_intact]),
            r.launch(K.integrate_euler, m.particle_count,
                     [si.particle_q, si.particle_qd, f, m.particle_inv_mass, c.kinematic, c.kinematic_qd,
                      m.wall_radius_mm, c.shaft_a, c.shaft_b, c.shaft_radius, dt],
                     [so.particle_q, so.particle_qd]),
        ]


class SolverImplicit:
    """Implicit Euler with a conjugate-gradient solve on one model (see the module docstring).

    Args:
        model: the membrane.
        iterations: CG iterations at most per step.
        tolerance: stop when ``r·z`` has fallen below ``tolerance²`` times its first value; checked on the CPU only
            (reading it costs nothing there) and never while a graph is being captured, so a CUDA step, or one
            replayed from a graph, always runs ``iterations``.

    Attributes:
        particle_f: (N,) vec3 mN, the forces at the start of the last step.
        last_iterations: CG iterations the last step used.
    """

    name = "implicit"

    def __init__(self, model: Model, iterations: int = 24, tolerance: float = 1e-3):
        if iterations < 1:
            raise ValueError(f"iterations = {iterations}: must be >= 1")
        if not tolerance >= 0:
            raise ValueError(f"tolerance = {tolerance}: must be >= 0")
        self.model, self.iterations, self.tolerance = model, int(iterations), float(tolerance)
        d, n = model.device, model.particle_count
        self.slots = 1 if d.is_cpu else GPU_SLOTS
        self.check = d.is_cpu and tolerance > 0
        self.particle_f = wp.zeros(n, dtype=wp.vec3, device=d)
        self._v, self._r, self._z, self._p, self._ap, self._y, self._pc = (
            wp.zeros(n, dtype=wp.vec3, device=d) for _ in range(7))
        self._a_node = wp.zeros(n, dtype=float, device=d)
        self._block = wp.zeros(model.spring_count, dtype=wp.mat33, device=d)
        self._rz = wp.zeros((self.iterations + 2, self.slots), dtype=float, device=d)
        self._pap = wp.zeros((self.iterations + 2, self.slots), dtype=float, device=d)
        self._rz_host = self._rz.numpy() if d.is_cpu else None  # a view on the CPU: no copy
        self._rec = _Recorder(d)
        self.last_iterations = 0

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        """Advance ``dt`` seconds from ``state_in`` into ``state_out`` (distinct objects)."""
        key = (id(state_in), id(state_out), id(control), float(dt))
        head, iters, tail = self._rec.get(key, lambda: self._record(state_in, state_out, control, float(dt)))
        self._rz.zero_()
        self._pap.zero_()
        for cmd in head:
            cmd.launch()
        tol2 = self.tolerance**2
        done = self.iterations
        check = self.check and not self.model.device.is_capturing
        for k, cmds in enumerate(iters):
            for cmd in cmds:
                cmd.launch()
            if check:
                rz = self._rz_host
                if rz[k + 1].sum() <= tol2 * rz[0].sum():
                    done = k + 1
                    break
        self.last_iterations = done
        for cmd in tail:
            cmd.launch()

    def _record(self, si: State, so: State, c: Control, h: float):
        m, r, f = self.model, self._rec, self.particle_f
        n, s = m.particle_count, m.spring_count
        head = [
            r.launch(K.implicit_nodes, n,
                     [si.particle_q, si.particle_qd, m.particle_mass, m.particle_damping, m.particle_q0,
                      m.adhesion_stiffness, m.adhesion_break, si.adhesion_intact, m.gravity, c.suction_port,
                      c.suction_force, c.suction_radius_mm, c.kinematic, c.kinematic_qd, h],
                     [f, so.adhesion_intact, self._a_node, self._pc, self._v, self._y]),
            r.launch(K.implicit_springs, s,
                     [si.particle_q, m.spring_indices, m.spring_stiffness, m.spring_rest, si.spring_intact, self._v,
                      h * h], [f, self._block, self._pc, self._y, so.spring_intact]),
            r.launch(K.cg_init, n,
                     [si.particle_qd, m.particle_mass, f, self._y, self._a_node, self._pc, c.kinematic, h, self.slots],
                     [self._r, self._z, self._p, self._ap, self._rz, self._pap]),
        ]
        iters = []
        for k in range(self.iterations):
            iters.append([
                r.launch(K.cg_springs, s, [m.spring_indices, self._block, self._p, k, self.slots],
                         [self._ap, self._pap]),
                r.launch(K.cg_update, n,
                         [self._p, self._ap, self._pc, c.kinematic, self._rz, self._pap, k, self.slots],
                         [self._v, self._r, self._z, self._rz]),
                r.launch(K.cg_direction, n, [self._z, self._a_node, self._rz, k, self.slots],
                         [self._p, self._ap, self._pap]),
            ])
        tail = [r.launch(K.integrate_implicit, n,
                         [si.particle_q, self._v, c.kinematic, m.wall_radius_mm, c.shaft_a, c.shaft_b,
                          c.shaft_radius, h], [so.particle_q, so.particle_qd])]
        return head, iters, tail


SOLVERS = {"euler": SolverEuler, "implicit": SolverImplicit}


def make_solver(model: Model, integrator: str, **options) -> SolverEuler | SolverImplicit:
    """The solver named ``integrator`` (``euler`` or ``implicit``) for ``model``; ``options`` go to its constructor.

    Raises:
        ValueError: an unknown integrator.
    """
    if integrator not in SOLVERS:
        raise ValueError(f"integrator = {integrator!r}: must be one of {', '.join(SOLVERS)}")
    return SOLVERS[integrator](model, **options)
