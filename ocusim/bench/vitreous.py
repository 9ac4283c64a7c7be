"""``ocusim bench vitreous``: a full tick of the vitreous (shafts pushing, suction drawing gel into the port with its
propagation, cutting, elastic relaxation, traction, the membrane's coupling) at 32³, 64³ and 128³ elements, and the
parallel kernels against the serial ones and the sequential reference.

The scene: the eye's vitreous (default settings: 30 % liquefied, posterior cortex attached), the epiretinal membrane
coupled to it, a 25-gauge vitrector in the mid-vitreous at 325 mmHg and 5,000 cuts/min, moving 5 mm/s, the light
pipe still. Each timing is the median wall time of a gel tick (``Vitreous.step``, 4 ms of simulated time: the gel at
250 Hz) after warm-up (kernels compiled), synchronised with the device.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ocusim.bench.report import result as _r
from ocusim.bench.report import with_reference

SEED = "Enhanced ChainMail planned for the vitreous (001_...); Gibson's 3D ChainMail: 125,000 elements interactively"
TARGETS = {("cpu", 32): 2.5, ("cuda", 128): 2.0}  # ms a tick (DESIGN.md, Performance budgets)
TICK_S = 1.0 / 250.0
# The CPU budget as a ratio (DESIGN.md): the sequential reference's time for one 0.85 mm pull through a uniform 32³
# block (``reference_pull_ms``) over ours for a whole tick. On this project's 2-core machine (AMD EPYC, a Python loop of
# 10⁷ additions 1.13-1.17 s) the reference took 21.2-21.6 ms, so the 2.5 ms budget is a ratio of 8.5. (The reference
# was once a pull of one element of the benchmark's own scene, whose work changed with the scene: 18.2 ms when the
# ratio 7.3 was set, 0.6-7.7 ms since, the same code.)
RATIO_TARGET = 8.5


def _scene(n: int, device: str, serial: bool | None = None, membrane: bool = True):
    from biomech import World, make_membrane
    from biomech.vitreous import VitrectorSettings, VitreousParams, make_vitreous

    vit = make_vitreous(12.0, VitreousParams(lattice=n, tick_hz=250.0), device, serial)
    world = World(device)
    mem = None
    if membrane:
        mem = world.add(make_membrane(12.0, device=device))
    world.add(vit)
    if mem is not None:
        vit.couple(mem)
    vit.set_vitrector(VitrectorSettings(25, 5000.0, 325.0, "50_50"))
    return world, vit


def _tools(k: int):
    from biomech import Instrument

    trocar = 12.0 * np.array([np.sin(np.radians(49)) * np.cos(np.radians(30)),
                              np.sin(np.radians(49)) * np.sin(np.radians(30)), np.cos(np.radians(49))])
    light_trocar = trocar * np.array([-1.0, 1.0, 1.0])

    def along(tip, from_):
        axis = tip - from_
        return axis / np.linalg.norm(axis)

    tip = np.array([-1.0 + 5.0 * TICK_S * k % 2.0, 0.5, -2.0])
    light_tip = np.array([2.0, -1.0, -3.0])
    return {"tool": Instrument("vitrector", tip, along(tip, trocar), 0.32, 32.0, port_offset_mm=0.3,
                               suction=325.0 / 650.0),
            "light": Instrument("light_pipe", light_tip, along(light_tip, light_trocar), 0.32, 32.0)}


def tick_ms(n: int, device: str, ticks: int, log: Callable[[str], None]) -> tuple[float, int]:
    """Median wall ms of a gel tick at ``n``³, and the elements that exist."""
    import warp as wp

    world, vit = _scene(n, device)
    for k in range(10):  # compile, first contact of the shafts with the gel
        vit._instruments.set(_tools(k))
        vit.step(TICK_S)
    times = []
    for k in range(10, 10 + ticks):
        vit._instruments.set(_tools(k))
        wp.synchronize_device(vit.device)
        t0 = time.perf_counter()
        vit.step(TICK_S)
        wp.synchronize_device(vit.device)
        times.append(time.perf_counter() - t0)
    st = vit.status()
    log(f"  {n}³: {st.elements} elements, removed {st.removed_volume_mm3:.2f} mm³ in {ticks + 10} ticks")
    return 1e3 * float(np.median(times)), st.elements


def coupled_s(device: str, sim_s: float = 1.0, gel_hz: float = 200.0) -> tuple[float, float]:
    """The vitrectomy mode's physics coupled: the 1,500-node membrane at 1 kHz and the 32³ gel at ``gel_hz`` in one
    world (the benchmark's instruments), after 0.2 s of warm-up: (wall s, process CPU s) per simulated second. The CPU
    time is what a quiet machine's wall time would be (the physics is one thread); both are reported because the
    project's machines are shared."""
    import warp as wp

    from biomech import World, make_membrane
    from biomech.vitreous import VitrectorSettings, VitreousParams, make_vitreous

    world = World(device)
    mem = world.add(make_membrane(12.0, device=device))
    vit = world.add(make_vitreous(12.0, VitreousParams(lattice=32, tick_hz=gel_hz), device))
    vit.couple(mem)
    vit.set_vitrector(VitrectorSettings(25, 5000.0, 325.0, "50_50"))
    warm, steps = 200, int(round(sim_s * 1000))
    for k in range(warm):
        world.step(1e-3, _tools(int(k * 1e-3 / TICK_S)))
    wp.synchronize_device(device)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(warm, warm + steps):
        world.step(1e-3, _tools(int(k * 1e-3 / TICK_S)))
    wp.synchronize_device(device)
    return (time.perf_counter() - t0) / sim_s, (time.process_time() - c0) / sim_s


def agreement(n: int, device: str, ticks: int) -> int:
    """Elements whose positions differ between the parallel and the serial kernels after ``ticks`` gel ticks of the
    same scene (0: bit for bit)."""
    out = []
    for serial in (True, False):
        _, vit = _scene(n, device, serial=serial, membrane=False)
        for k in range(ticks):
            vit._instruments.set(_tools(k))
            vit.step(TICK_S)
        out.append((vit.state.pos.numpy().copy(), vit.state.alive.numpy().copy()))
    (qa, aa), (qb, ab) = out
    return int(np.sum(np.any(qa != qb, axis=1) | (aa != ab)))


def reference_pull_ms(repeats: int = 3) -> float:
    """Median wall ms of the sequential reference (``biomech.vitreous.reference``) propagating one 0.85 mm pull of the
    centre element through a uniform 32³ block of the benchmark lattice's spacing (``Lattice.box``'s limits: 0.8-1.2
    and 0.2 shear), which moves 231 elements: a fixed workload, whatever the suction, the cuts or the tissue's
    attachments do to the benchmark's scene (a pull of an element of that scene moved 0 to 82 elements in 0.6 to 7.7
    ms as they changed)."""
    from biomech.vitreous import UNIT_MM, Lattice, link_limits, propagate_reference

    _, vit = _scene(32, "cpu", membrane=False)
    n = 32
    lat = Lattice.box(n, vit.model.spacing_mm)
    model = lat.finalize("cpu")
    lo, hi, sh = link_limits(lat, model.h_units)
    x = model.state().pos.numpy().astype(np.int64).copy()
    e = int(lat.index(n // 2, n // 2, n // 2))
    move = np.array([int(0.8 / UNIT_MM), int(0.3 / UNIT_MM), 0])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        propagate_reference(n, x, lat.inside, np.zeros(n**3, bool), lo, hi, sh, [e], x[[e]] + move)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def reference_agreement(seed: int = 0) -> int:
    """Elements whose positions differ between the kernels and the sequential reference on a 10³ inhomogeneous
    lattice pulled by two sponsors (0: bit for bit)."""
    from biomech.vitreous import UNIT_MM, ChainMail, Lattice, link_limits, propagate_reference

    rng = np.random.default_rng(seed)
    n, m = 10, 1000
    lat = Lattice.box(n, 0.5, min_ratio=rng.uniform(0.55, 1.0, m), max_ratio=rng.uniform(1.0, 1.6, m),
                      shear_ratio=rng.uniform(0.0, 0.35, m))
    model = lat.finalize("cpu")
    state = model.state()
    cm = ChainMail(model, serial=False)
    x0 = state.pos.numpy().astype(np.int64).copy()
    sponsors = np.array([333, 334])
    move = np.array([int(0.5 / UNIT_MM), int(-0.3 / UNIT_MM), int(0.2 / UNIT_MM)])
    cm.set_sponsors(sponsors, x0[sponsors] + move)
    cm.propagate(state)
    lo, hi, sh = link_limits(lat, model.h_units)
    ref = propagate_reference(n, x0, lat.inside, np.zeros(m, bool), lo, hi, sh, sponsors, x0[sponsors] + move)
    return int(np.sum(np.any(state.pos.numpy().astype(np.int64) != ref.positions, axis=1)))


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The vitreous benchmark's results (DESIGN.md, Benchmark output)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    kind = "cuda" if device.startswith("cuda") else "cpu"
    results = []
    sizes = [32] if quick else [32, 64, 128]
    for n in sizes:
        ticks = 30 if quick else (100 if n <= 64 else 40)
        log(f"timing a gel tick at {n}³ on {device} ...")
        ms, elements = tick_ms(n, device, ticks, log)
        log(f"  {ms:.3f} ms a tick")
        res = _r(f"{n}³ elements ({elements} in the cavity), full tick", "wall_ms_per_tick", ms, "ms",
                 TARGETS.get((kind, n)), "lower", SEED)
        if n == 32 and kind == "cpu":
            ref = reference_pull_ms()
            log(f"  reference: the sequential Enhanced ChainMail, one pull: {ref:.2f} ms")
            res = with_reference(res, "sequential Enhanced ChainMail (Python, largest violation first), one 0.85 mm "
                                      "pull at 32³", ref, RATIO_TARGET)
        results.append(res)
    if kind == "cpu":
        log("the membrane at 1 kHz and the 32³ gel at 200 Hz, coupled, 1 simulated s ...")
        wall, cpu = coupled_s(device)
        log(f"  {wall:.3f} s wall, {cpu:.3f} s CPU a simulated second")
        seed = "the vitrectomy mode's whole physics in real time (issue 13)"
        results.append(_r("membrane 1,500 nodes at 1 kHz + 32³ gel at 200 Hz, coupled", "wall_s_per_sim_s", wall,
                          "s", 1.0, "lower", seed))
        results.append(_r("membrane 1,500 nodes at 1 kHz + 32³ gel at 200 Hz, coupled (process CPU time)",
                          "cpu_s_per_sim_s", cpu, "s", 1.0, "lower", seed))
    log("parallel kernels against the serial ones (32³, 50 ticks) ...")
    results.append(_r("32³, parallel vs serial kernels, 50 ticks", "elements_differing", agreement(32, device, 50),
                      "elements", 0.0, "lower"))
    log("kernels against the sequential reference (10³) ...")
    results.append(_r("10³ inhomogeneous, kernels vs sequential reference", "elements_differing",
                      reference_agreement(), "elements", 0.0, "lower"))
    return results
