"""The membrane's two integrators, each bound to one Model: ``solver.step(state_in, state_out, control, dt)``.

``SolverEuler``: semi-implicit (symplectic) Euler, seed equation 1 as it stands. Cheap and energy-conserving without
damping, but only stable while ``dt < 2 / omega_max``: stiffer tissue needs more substeps, which is what made the
seed's membrane unstable.

``SolverImplicit``: linearised backward Euler (Baraff & Witkin), ``(M + h D + h² K) v1 = M v0 + h f(x0)``, solved
by conjugate gradients preconditioned with the diagonal, warm-started from the old velocities. Chosen over XPBD and
VBD because its fixed point is the exact static equilibrium whatever the stiffness or iteration count (XPBD's drifts
with the ratio of stiffness to substep, which would bias the peel force the scoring reads), because it stays a
mass-spring model with the seed's constants and drag rather than a model of constraints, and because each CG
iteration is data-parallel with no host round trip, so a whole step replays as a graph. The compressive part of each
spring's geometric stiffness is dropped so the matrix stays positive definite; a step then damps rather than
amplifies for any stiffness and any ``h`` (unconditionally stable), at the price of numerical damping of fast modes.

How a step is launched depends on the device (see ``kernels_solver``): on the CPU, one launch of one thread runs the
whole step, CG and its stopping test included; on a GPU, one kernel a phase, one thread an element. The arguments are
gathered once per (state_in, state_out, control, dt) and the launches recorded (``wp.Launch``) and replayed.
"""

from __future__ import annotations

import warp as wp

from biomech.errors import ModelError
from biomech.membrane import kernels_solver as KS
from biomech.membrane.model import Control, Model, State

__all__ = ["SOLVERS", "SolverEuler", "SolverImplicit", "make_solver", "record"]

# Per-iteration partial sums for the CG dot products on a GPU: thread i adds to slot i % SLOTS (see kernels_solver).
GPU_SLOTS = 64


def record(kernel, count: int, inputs: list, outputs: list, device) -> wp.Launch:
    """A recorded launch of ``kernel`` over ``count`` elements (``count`` and ``chunk`` appended to ``inputs``): one
    thread an element on a GPU, one thread for all of them on the CPU (see ``biomech.membrane.kernels``)."""
    device = wp.get_device(device)
    chunk = max(count, 1) if device.is_cpu else 1
    dim = (count + chunk - 1) // chunk
    return wp.launch(kernel, dim, inputs=[*inputs, count, chunk], outputs=outputs, device=device, record_cmd=True)


class _Recorder:
    """Caches recorded launches by key, so that each step replays them instead of packing arguments again."""

    def __init__(self):
        self._cache: dict = {}

    def get(self, key, make):
        cmds = self._cache.get(key)
        if cmds is None:
            if len(self._cache) > 8:  # states come and go in tests; steady running uses two (ping-pong)
                self._cache.clear()
            cmds = self._cache[key] = make()
        return cmds


def step_args(model: Model, si: State, so: State, c: Control, f: wp.array) -> KS.StepArgs:
    """The arguments of a step from ``si`` into ``so`` under ``c``, forces into ``f``."""
    a = KS.StepArgs()
    a.q, a.qd, a.adh_in, a.intact_in = si.particle_q, si.particle_qd, si.adhesion_intact, si.spring_intact
    a.mass, a.inv_mass, a.damping = model.particle_mass, model.particle_inv_mass, model.particle_damping
    a.anchor, a.adh_k, a.adh_break = model.particle_q0, model.adhesion_stiffness, model.adhesion_break
    a.springs, a.k, a.rest = model.spring_indices, model.spring_stiffness, model.spring_rest
    a.gravity, a.wall_r = model.gravity, float(model.wall_radius_mm)
    ins = c.instruments
    a.port, a.suction = ins.port, ins.suction
    a.pull, a.suction_r = wp.float64(c.suction_pull_mn), float(c.suction_radius_mm)
    a.kinematic, a.kinematic_qd = c.kinematic, c.kinematic_qd
    a.shaft_a, a.shaft_b, a.shaft_r = ins.shaft_a, ins.shaft_b, ins.shaft_radius
    a.f, a.adh_out, a.intact_out = f, so.adhesion_intact, so.spring_intact
    a.q_out, a.qd_out = so.particle_q, so.particle_qd
    return a


class SolverEuler:
    """Semi-implicit Euler on one model (see the module docstring).

    Attributes:
        particle_f: (N,) vec3 mN, the forces of the last step (read by the grasp force).
    """

    name = "euler"

    def __init__(self, model: Model):
        self.model = model
        self.particle_f = wp.zeros(model.particle_count, dtype=wp.vec3, device=model.device)
        self._rec = _Recorder()

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        """Advance ``dt`` seconds from ``state_in`` into ``state_out`` (distinct objects)."""
        key = (id(state_in), id(state_out), id(control), float(dt))
        for cmd in self._rec.get(key, lambda: self._record(state_in, state_out, control, float(dt))):
            cmd.launch()

    def _record(self, si: State, so: State, c: Control, dt: float) -> list:
        m = self.model
        a = step_args(m, si, so, c, self.particle_f)
        n, s, d = m.particle_count, m.spring_count, m.device
        if d.is_cpu:
            return [wp.launch(KS.euler_step_serial, 1, inputs=[a, dt, n, s], device=d, record_cmd=True)]
        return [wp.launch(KS.euler_nodes, n, inputs=[a], device=d, record_cmd=True),
                wp.launch(KS.euler_springs, s, inputs=[a], device=d, record_cmd=True),
                wp.launch(KS.euler_integrate_nodes, n, inputs=[a, dt], device=d, record_cmd=True)]


class SolverImplicit:
    """Implicit Euler with a conjugate-gradient solve on one model (see the module docstring).

    Args:
        model: the membrane.
        iterations: CG iterations at most per step.
        tolerance: stop when ``r·z`` has fallen below ``tolerance²`` times its first value (0: always run
            ``iterations``). The test runs on the device, on the CPU and on a GPU alike, inside graphs too; on a GPU
            the iterations past it are still launched but return at once.

    Attributes:
        particle_f: (N,) vec3 mN, the forces at the start of the last step.
    """

    name = "implicit"

    def __init__(self, model: Model, iterations: int = 24, tolerance: float = 1e-3):
        if iterations < 1:
            raise ModelError(f"iterations = {iterations}: must be >= 1")
        if not tolerance >= 0:
            raise ModelError(f"tolerance = {tolerance}: must be >= 0")
        self.model, self.iterations, self.tolerance = model, int(iterations), float(tolerance)
        d, n, s = model.device, model.particle_count, model.spring_count
        slots = 1 if d.is_cpu else GPU_SLOTS
        self.particle_f = wp.zeros(n, dtype=wp.vec3, device=d)
        c = self._cg = KS.CgArrays()
        c.a_node = wp.zeros(n, dtype=float, device=d)
        c.precond, c.v, c.y, c.r, c.z, c.p, c.ap = (wp.zeros(n, dtype=wp.vec3, device=d) for _ in range(7))
        c.kdir = wp.zeros(s, dtype=wp.vec4, device=d)
        c.rz = wp.zeros((self.iterations + 2, slots), dtype=float, device=d)
        c.pap = wp.zeros((self.iterations + 2, slots), dtype=float, device=d)
        c.iters = wp.zeros(1, dtype=int, device=d)
        self._rec = _Recorder()

    @property
    def last_iterations(self) -> int:
        """CG iterations the last step used (reads the device)."""
        return int(self._cg.iters.numpy()[0])

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        """Advance ``dt`` seconds from ``state_in`` into ``state_out`` (distinct objects)."""
        key = (id(state_in), id(state_out), id(control), float(dt))
        for cmd in self._rec.get(key, lambda: self._record(state_in, state_out, control, float(dt))):
            if cmd is None:
                self._cg.rz.zero_()
                self._cg.pap.zero_()
            else:
                cmd.launch()

    def _record(self, si: State, so: State, c: Control, h: float) -> list:
        m, cg = self.model, self._cg
        a = step_args(m, si, so, c, self.particle_f)
        n, s, d = m.particle_count, m.spring_count, m.device
        tol2 = self.tolerance**2
        if d.is_cpu:
            return [wp.launch(KS.implicit_step_serial, 1, inputs=[a, cg, h, self.iterations, tol2, n, s], device=d,
                              record_cmd=True)]
        cmds = [None,  # zero the partial sums
                wp.launch(KS.implicit_nodes, n, inputs=[a, cg, h], device=d, record_cmd=True),
                wp.launch(KS.implicit_springs, s, inputs=[a, cg, h * h], device=d, record_cmd=True),
                wp.launch(KS.cg_init, n, inputs=[a, cg, h], device=d, record_cmd=True)]
        for k in range(self.iterations):
            cmds += [wp.launch(KS.cg_springs, s, inputs=[a, cg, k, tol2], device=d, record_cmd=True),
                     wp.launch(KS.cg_update, n, inputs=[a, cg, k, tol2], device=d, record_cmd=True),
                     wp.launch(KS.cg_direction, n, inputs=[cg, k, tol2], device=d, record_cmd=True)]
        cmds.append(wp.launch(KS.implicit_integrate_nodes, n, inputs=[a, cg, h], device=d, record_cmd=True))
        return cmds


SOLVERS = {"euler": SolverEuler, "implicit": SolverImplicit}


def make_solver(model: Model, integrator: str, **options) -> SolverEuler | SolverImplicit:
    """The solver named ``integrator`` (``euler`` or ``implicit``) for ``model``; ``options`` go to its constructor.

    Raises:
        ModelError: an unknown integrator (also a ``ValueError``).
    """
    if integrator not in SOLVERS:
        raise ModelError(f"integrator = {integrator!r}: must be one of {', '.join(SOLVERS)}")
    return SOLVERS[integrator](model, **options)
