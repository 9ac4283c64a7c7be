"""The membrane benchmark's reference: the same membrane stepped by Newton's semi-implicit solver, the peer a user
would pick (``newton.solvers.SolverSemiImplicit``, NVIDIA's Warp-based physics engine).

The same mesh, node for node: the positions, masses and every spring (structural on the triangle edges, bending
across the inner edges, same constants and rest lengths) of a :func:`biomech` membrane model. Newton has no per-node
drag and no zero-length spring, so each node's adhesion to the retina (an isotropic spring of ``k_a`` to where it was
built) and its vitreous drag ``D`` become three springs to kinematic anchors one lattice spacing away along x, y and
z, each of stiffness ``k_a`` and damping ``D``: to first order the same isotropic stiffness and the same drag.
Particle contacts are off (the membrane has no self-contact), gravity is the model's (zero by default). Units are
the model's (mm, s, kg, mN): Newton's kernels are unit-free, and mN/mm equals N/m.

An explicit solver is only as fast as the step it can take: :func:`largest_stable_dt` finds it by bisection, as
``stable()`` of :mod:`ocusim.bench.membrane` checks ours: the membrane disturbed by 5 µm noise must stay bounded
(finite, energy never above 10x the disturbance's) for a number of steps.
"""

from __future__ import annotations

import importlib.metadata
import time

import numpy as np

__all__ = ["NEWTON_PIN", "available", "NewtonMembrane", "largest_stable_dt", "wall_ms_per_sim_ms"]

NEWTON_PIN = "newton==1.8.0"


def available() -> str | None:
    """None when Newton can be imported, else why not (with the install line)."""
    try:
        import newton  # noqa: F401 - only whether it imports
    except ImportError as e:
        return f"reference unavailable: install {NEWTON_PIN} ({e})"
    return None


def version() -> str:
    """The installed Newton's version."""
    return importlib.metadata.version("newton")


class NewtonMembrane:
    """A membrane model rebuilt in Newton, with its two states and the semi-implicit solver.

    Args:
        model: a membrane model (:class:`biomech` ``Model``): ``particle_q0_np`` (N, 3) mm, ``particle_mass_np`` (N,)
            kg, ``particle_damping`` (N,) mN·s/mm, ``spring_indices_np`` (S, 2), ``spring_stiffness_np`` (S,) mN/mm,
            ``spring_rest_np`` (S,) mm, ``adhesion_stiffness_np`` (N,) mN/mm, ``gravity`` mm/s².
        device: Warp device.
    """

    def __init__(self, model, device: str = "cpu"):
        import newton
        import warp as wp

        q = np.asarray(model.particle_q0_np, dtype=np.float64)
        n = len(q)
        mass = np.asarray(model.particle_mass_np, dtype=np.float64)
        drag = model.particle_damping.numpy().astype(np.float64)
        adh = np.asarray(model.adhesion_stiffness_np, dtype=np.float64)
        springs = np.asarray(model.spring_indices_np, dtype=np.int64)
        k = np.asarray(model.spring_stiffness_np, dtype=np.float64)
        rest = np.asarray(model.spring_rest_np, dtype=np.float64)
        h = float(np.median(rest))
        g = model.gravity
        b = newton.ModelBuilder(gravity=(float(g[0]), float(g[1]), float(g[2])))
        b.add_particles([tuple(p) for p in q], [(0.0, 0.0, 0.0)] * n, mass.tolist())
        anchors = (q[:, None, :] + h * np.eye(3)[None]).reshape(-1, 3)
        b.add_particles([tuple(p) for p in anchors], [(0.0, 0.0, 0.0)] * len(anchors), [0.0] * len(anchors))
        for s, (i, j) in enumerate(springs):
            b.add_spring(int(i), int(j), float(k[s]), 0.0, 0.0)
        for i in range(n):
            for a in range(3):
                b.add_spring(i, n + 3 * i + a, float(adh[i]), float(drag[i]), 0.0)
        self.model = b.finalize(device=device)
        self.model.particle_grid = None  # no particle contacts: the membrane has none
        # the spring rest lengths are the built ones (Newton measures them from the positions given, in float32)
        self.model.spring_rest_length.assign(np.concatenate([rest, np.full(3 * n, h)]).astype(np.float32))
        self.solver = newton.solvers.SolverSemiImplicit(self.model)
        self.state_0, self.state_1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.n = n
        self._wp = wp
        self._springs = np.concatenate([springs, np.stack([np.repeat(np.arange(n), 3), n + np.arange(3 * n)], 1)])
        self._k = np.concatenate([k, np.repeat(adh, 3)])
        self._rest = np.concatenate([rest, np.full(3 * n, h)])
        self._mass = mass

    def disturb(self, sigma_mm: float = 0.005, seed: int = 0) -> None:
        """Back to the built shape at rest, then every node moved by normal noise of ``sigma_mm`` (mm)."""
        q = self.model.particle_q.numpy().copy()  # on the CPU numpy() is a view of the model's array
        q[: self.n] += np.random.default_rng(seed).normal(0.0, sigma_mm, (self.n, 3)).astype(np.float32)
        for st in (self.state_0, self.state_1):
            st.particle_q.assign(q)
            st.particle_qd.zero_()

    def step(self, dt: float) -> None:
        """One step of ``dt`` seconds."""
        self.state_0.clear_forces()
        self.solver.step(self.state_0, self.state_1, self.control, None, dt)
        self.state_0, self.state_1 = self.state_1, self.state_0

    def energy(self) -> float:
        """Kinetic plus spring energy, mN·mm (gravity's work left out: zero by default)."""
        q = self.state_0.particle_q.numpy().astype(np.float64)
        v = self.state_0.particle_qd.numpy()[: self.n].astype(np.float64)
        length = np.linalg.norm(q[self._springs[:, 1]] - q[self._springs[:, 0]], axis=1)
        return 0.5 * float(np.sum(self._mass * np.sum(v * v, axis=1))) + 0.5 * float(
            np.sum(self._k * (length - self._rest) ** 2))

    def bounded(self, dt: float, steps: int, growth: float = 10.0) -> bool:
        """Whether the disturbed membrane stays finite with its energy under ``growth`` x the disturbance's for
        ``steps`` steps of ``dt`` s."""
        self.disturb()
        e0 = self.energy()
        for k in range(steps):
            self.step(dt)
            if k % 10 == 9 or k == steps - 1:
                e = self.energy()
                if not (np.isfinite(e) and e <= growth * e0):
                    return False
        return bool(np.all(np.isfinite(self.state_0.particle_q.numpy())))


def largest_stable_dt(ref: NewtonMembrane, steps: int = 400, hi_s: float = 1e-3, iterations: int = 8) -> float:
    """The largest step (s) for which ``ref`` stays bounded (:meth:`NewtonMembrane.bounded`) for ``steps`` steps.

    Halves from ``hi_s`` until one is stable, then bisects (geometrically) between it and the last unstable one for
    ``iterations`` rounds: the answer is within ``2 ** (1 / 2 ** iterations)`` of the limit, below it.

    Raises:
        RuntimeError: nothing down to ``hi_s / 2**20`` is stable (a broken model).
    """
    lo, hi = hi_s, None
    for _ in range(21):
        if ref.bounded(lo, steps):
            break
        hi, lo = lo, lo / 2
    else:
        raise RuntimeError(f"the Newton membrane is unstable down to a step of {lo:.3g} s")
    if hi is None:
        return lo
    for _ in range(iterations):
        mid = float(np.sqrt(lo * hi))
        if ref.bounded(mid, steps):
            lo = mid
        else:
            hi = mid
    return lo


def wall_ms_per_sim_ms(ref: NewtonMembrane, dt: float, steps: int) -> float:
    """Median wall time of one step of ``dt`` s, over ``steps`` steps after warm-up, per simulated ms."""
    ref.disturb()
    for _ in range(5):
        ref.step(dt)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        ref.step(dt)
        ref._wp.synchronize_device(ref.model.device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3 / (dt * 1e3)
