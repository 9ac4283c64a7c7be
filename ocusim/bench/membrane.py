"""``ocusim bench membrane``: wall time per simulated millisecond at 1,500 / 10k / 100k nodes for each integrator,
the stiffness range each stays stable in, and the two stability checks of issue 4 (100x stiffness with a free rim,
an instrument that jumps 5 mm in one tick).

Each timing steps the default membrane (``biomech.membrane.tissue``) in 1 ms steps with a grasped patch pulled along the
retina, after warm-up (kernels compiled, graphs captured), and reports the median over repeats.

The 1,500-node cases are judged against Newton's semi-implicit solver on the same mesh at its largest stable step
(:mod:`ocusim.bench.newton_membrane`), measured in the same run: ``ratio`` is Newton's wall ms per simulated ms over
ours (Newton steps the free, disturbed membrane, without instruments or the retina's contact, which favours it).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ocusim.bench.report import reference_unavailable, with_reference
from ocusim.bench.report import result as _r

SEED = "one step of 1,500 nodes < 10 ms; unstable for stiffer tissue, rim pinned (001_...)"
INTEGRATORS = ("euler", "implicit")
RATIO_TARGET = 30.0  # Newton semi-implicit time per simulated ms over ours, on the CPU (issue 10)


class _Sim:
    """One membrane in a :class:`biomech.World`, stepped with the forceps in the ``tool`` trocar."""

    def __init__(self, model, params, eye_radius_mm: float):
        from biomech import Membrane, World

        self.world = World(model.device, use_graph=params.use_graph)
        self.membrane = self.world.add(Membrane(model, params, eye_radius_mm))
        self.model = model

    @property
    def state(self):
        """The membrane's current state (the solver swaps its two each substep)."""
        return self.membrane.state

    def step(self, dt: float, tool) -> None:
        self.world.step(dt, {"tool": tool, "light": None})

    def energy(self) -> float:
        return self.membrane.energy()

    def vertices(self) -> np.ndarray:
        return self.membrane.view().vertices_mm


def _sim(nodes: int, integrator: str, device: str, scale: float = 1.0, free: bool = False, substeps: int = 0,
         tearing: bool = True) -> _Sim:
    from biomech import MembraneParams, MembraneSolverParams, build_membrane
    from biomech.membrane import spacing_for_nodes

    base = MembraneParams()
    params = MembraneParams(spacing_mm=spacing_for_nodes(nodes, base.radius_mm), stiffness_scale=scale,
                            **({"adhesion_stiffness_per_mm2": 0.0} if free else {}))
    if integrator == "euler" and substeps == 0:
        # finer meshes are lighter per node: the explicit limit dt < 2/omega shrinks with the spacing. Rounded, not
        # ceiled: the default's 5 substeps hold to about 1.5x its stiffness (a 20 % margin in omega), and the
        # 1,500-node mesh, 0.3 % finer than the default, would otherwise get a sixth
        substeps = max(5, round(5 * base.spacing_mm / params.spacing_mm))
    model, _ = build_membrane(12.0, params, device)
    return _Sim(model, MembraneSolverParams(integrator=integrator, substeps=substeps, tearing=tearing), 12.0)


def _forceps(tip):
    from biomech import Instrument

    return Instrument("forceps", np.asarray(tip, float), np.array([0.0, 0.0, -1.0]), radius_mm=0.32,
                      length_mm=20.0, jaw_opening=0.0, jaw_length_mm=1.2)


def time_per_sim_ms(nodes: int, integrator: str, device: str, steps: int) -> float:
    """Median wall ms per simulated ms, pulling a grasped patch 1 mm/s along the retina."""
    import warp as wp

    sim = _sim(nodes, integrator, device)
    grasp = np.array([0.8, 0.0, -11.83])
    for k in range(5):  # compile, grasp, capture
        sim.step(1e-3, _forceps(grasp + [-1e-3 * k, 0.0, 0.0]))
    times = []
    for k in range(steps):
        t0 = time.perf_counter()
        sim.step(1e-3, _forceps(grasp + [-1e-3 * (k + 5), 0.0, 0.0]))
        wp.synchronize_device(sim.model.device)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def stable(sim, ticks: int, jump_mm: float = 0.0) -> bool:
    """No NaN, nothing flung off, and no energy growth after a disturbance (and a jump of the forceps). The stiffness
    sweeps run without tearing, so that a blow-up cannot hide by tearing the exploding springs."""
    q = sim.state.particle_q.numpy()
    q += np.random.default_rng(0).normal(0.0, 0.005, q.shape).astype(np.float32)
    grasp = np.array([0.8, 0.0, -11.83])
    sim.step(1e-3, _forceps(grasp))
    e0 = sim.energy()
    es = []
    for k in range(ticks):
        sim.step(1e-3, _forceps(grasp + [0.0, 0.0, jump_mm if k > 0 else 0.0]))
        es.append(sim.energy())
    v = sim.state.particle_qd.numpy()
    if not (np.all(np.isfinite(sim.vertices())) and np.all(np.isfinite(v)) and np.abs(v).max() < 1e4):
        return False
    return jump_mm > 0 or max(es[ticks // 2:]) <= max(e0, es[0]) * 1.0001


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The membrane benchmark's results (DESIGN.md, Benchmark output)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    results = []
    reference: tuple[str, float | None, str | None] | None = None
    sizes = [1500] if quick else [1500, 10_000, 100_000]
    for nodes in sizes:
        for integ in INTEGRATORS:
            if nodes == 100_000 and device.startswith("cpu") and integ == "euler":
                log("skipping 100k nodes, euler, on the cpu (hundreds of substeps a ms)")
                continue
            steps = 30 if quick else (200 if nodes <= 10_000 else 20)
            log(f"timing {nodes} nodes, {integ}, {device} ...")
            ms = time_per_sim_ms(nodes, integ, device, steps)
            if nodes == 1500:
                target, seed = 0.5, SEED
            elif nodes == 100_000 and device.startswith("cuda"):
                target, seed = 1.0, None
            else:
                target, seed = None, None
            res = _r(f"{nodes} nodes, {integ}", "wall_ms_per_sim_ms", ms, "ms", target, "lower", seed)
            log(f"  {ms:.3f} ms per simulated ms")
            if nodes == 1500:
                if reference is None:
                    reference = newton_reference(device, log)
                res = _judged(res, reference, RATIO_TARGET if device.startswith("cpu") else None)
            results.append(res)
    scales = [1.0, 3.0, 10.0, 100.0] if quick else [0.3, 1.0, 2.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0]
    for integ in INTEGRATORS:
        top = 0.0
        for s in scales:
            ok = stable(_sim(1500, integ, device, scale=s, free=True, tearing=False), 60 if quick else 200)
            log(f"stiffness x{s:g}, {integ}, free rim: {'stable' if ok else 'UNSTABLE'}")
            if not ok:
                break
            top = s
        results.append(_r(f"1500 nodes, {integ}, free rim", "max_stable_stiffness_scale", top, "x default",
                          100.0 if integ == "implicit" else None, "higher", SEED))
    for integ in INTEGRATORS:
        ok100 = stable(_sim(1500, integ, device, scale=100.0, free=True, tearing=False), 60 if quick else 200)
        results.append(_r(f"1500 nodes, {integ}, 100x stiffness, free rim", "stable", float(ok100), "bool",
                          1.0 if integ == "implicit" else None, "higher"))
        okjump = stable(_sim(1500, integ, device), 30 if quick else 100, jump_mm=5.0)
        results.append(_r(f"1500 nodes, {integ}, forceps jump 5 mm in one tick", "stable", float(okjump), "bool",
                          1.0, "higher"))
    return results


def newton_reference(device: str, log: Callable[[str], None] = lambda m: None,
                     steps: int = 100) -> tuple[str, float | None, str | None]:
    """Newton's semi-implicit solver on the 1,500-node membrane at its largest stable step.

    Returns:
        (name, wall ms per simulated ms or None, why it is unavailable or None).
    """
    from ocusim.bench import newton_membrane as nm

    missing = nm.available()
    if missing is not None:
        log(missing)
        return "newton semi-implicit", None, missing
    ref = nm.NewtonMembrane(_sim(1500, "implicit", device).model, device)
    dt = nm.largest_stable_dt(ref)
    ms = nm.wall_ms_per_sim_ms(ref, dt, steps)
    name = f"newton {nm.version()} semi-implicit, largest stable step {dt * 1e3:.3g} ms"
    log(f"reference: {name}: {ms:.3f} ms per simulated ms")
    return name, ms, None


def _judged(res: dict, reference: tuple[str, float | None, str | None], ratio_target: float | None) -> dict:
    name, value, missing = reference
    if value is None:
        return reference_unavailable(res, name, missing or "not measured", ratio_target)
    return with_reference(res, name, value, ratio_target)
