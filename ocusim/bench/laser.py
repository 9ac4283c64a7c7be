"""``ocusim bench laser``: a shot's burn computed and written into the retina texture (the issue's budget: <= 5 ms on
the CPU, so that firing never stalls the view), for single shots and a pattern's spots, and the thermal model
against an explicit finite-difference solution of the same exposure (time and peak temperature).

The scene: the retina texture of the slit-lamp view (``render.eye.retina_texture``, 2048 texels; 1024 with
``--quick``) in a ``render.RetinaLayer``; shots at points of the posterior pole and mid-periphery with clinical
settings (100-500 um, 20-500 ms, 150-800 mW), each timed from the burn model's call to the burn's texels written
at full whiteness (``Photocoagulator.burn_at`` then ``update``). The reference solves the same axisymmetric heat
equation by explicit finite differences (5 um radial, 2.5 um axial cells, the stability limit's time step): what a
straightforward solver costs, and an independent check of the kernels' temperatures.

Then the slit-lamp view's frames/s and the depth-of-field methods (:mod:`ocusim.bench.laser_view`: 640x480 on the
CPU, 1280x1024 with ``--device cuda``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from ocusim.bench.report import result as _r
from ocusim.bench.report import with_reference

SEED = "the seed paints each impact into the texture map (000_..., section 5.2); no figure given"
TARGET_MS = 5.0
# The CPU budget as a ratio (DESIGN.md): the explicit finite-difference solution of one 20-ms, 200-um exposure over
# our whole shot (burn computed and written). On this project's 2-core machine (AMD EPYC, shared: load average 9)
# the reference took 512 ms, so the 5 ms budget is a ratio of about 100.
RATIO_TARGET = 100.0


def _shots(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, float, float, float]]:
    from ocusim.laser_exercise import sphere_point

    out = []
    for _ in range(n):
        p = sphere_point(float(rng.uniform(3.0, 60.0)), float(rng.uniform(-180.0, 180.0)), 12.0, np.zeros(3))
        out.append((p, float(rng.choice([100.0, 200.0, 300.0, 500.0])), float(rng.choice([20.0, 50.0, 100.0,
                                                                                                200.0, 500.0])),
                    float(rng.uniform(150.0, 800.0))))
    return out


def shot_ms(texture_px: int, n: int, log: Callable[[str], None]) -> tuple[float, float, float, int]:
    """Median and worst wall ms of a shot's burn computed and written, over ``n`` shots; the median CPU ms of this
    thread over each shot (``time.thread_time``: what the shot itself costs, where the wall also holds the other
    jobs' time on a shared machine); the visible burns."""
    from biomech.laser import Exposure, slit_lamp_beam
    from ocusim.stages.laser import Photocoagulator, TexelStore
    from render.eye import retina_texture
    from render.retina import RetinaLayer

    log(f"  the retina texture ({texture_px} texels) ...")
    layer = RetinaLayer(TexelStore(retina_texture(texture_px)), np.zeros(3))
    photo = Photocoagulator(layer)
    photo.burn_at(np.array([0.0, 0.0, -12.0]), lambda p: Exposure(300.0, 100.0, slit_lamp_beam(200.0, 0.0), p), 0.0)
    photo.update(10.0)  # warm-up: the lateral table, the first texels
    times, cpu, visible = [], [], 0
    for k, (p, spot, duration, power) in enumerate(_shots(np.random.default_rng(0), n)):
        beam = slit_lamp_beam(spot, 0.0)
        t_end = 100.0 + k * 10.0
        c0, t0 = time.thread_time(), time.perf_counter()
        b = photo.burn_at(p, lambda pig, beam=beam, power=power, duration=duration: Exposure(power, duration, beam,
                                                                                             pig), t_end)
        photo.update(t_end + 10.0)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        visible += b.visible
    return 1e3 * float(np.median(times)), 1e3 * float(np.max(times)), 1e3 * float(np.median(cpu)), visible


def reference_fd(power_mw: float, duration_ms: float, diameter_um: float) -> tuple[float, float]:
    """The peak rise (K) at the RPE's face on the axis by explicit finite differences, and its wall ms.

    The same tissue as ``biomech.laser.TissueOptics`` (absorption by cell, water's conduction), a top-hat beam, an
    (r, z) grid with zero rise at its far edges (four diffusion lengths of twice the exposure out), forward Euler at
    0.9 of the stability limit, run until the rise at the face starts falling after the exposure.
    """
    from biomech.laser import ThermalModel

    model = ThermalModel()
    o = model.optics
    kappa = 0.6 / 4.18e6 * 1e12  # um^2/s
    dr, dz = 5.0, 2.5
    reach = 4.0 * math.sqrt(kappa * 2.0 * duration_ms * 1e-3)  # heat's reach over the exposure and its cooling
    r = (np.arange(int((diameter_um / 2 + reach) / dr)) + 0.5) * dr
    z = np.arange(-max(reach, o.rpe_um + o.choroid_um + 50.0), reach + dz / 2, dz)  # um above the RPE's face
    w, absorbed = model.absorption(1.0)
    edges = np.concatenate([np.linspace(-o.rpe_um - o.choroid_um, -o.rpe_um, int(o.choroid_um / 5.0) + 1)[:-1],
                            np.linspace(-o.rpe_um, 0.0, int(o.rpe_um) + 1)])
    # The absorbed share per um in each grid cell [z - dz/2, z + dz/2]: the cells' shares are even within each.
    cumulative = np.concatenate([[0.0], np.cumsum(w)])
    share = np.interp(z + dz / 2, edges, cumulative) - np.interp(z - dz / 2, edges, cumulative)
    density = share / dz
    p_w = power_mw * 1e-3 * o.media_transmission
    area = math.pi * (diameter_um / 2) ** 2
    q = np.where(r[:, None] <= diameter_um / 2, p_w / area, 0.0) * density[None, :]  # W/um^3
    rho_c = 4.18e6 * 1e-18
    dt = 0.9 / (2 * kappa * (1 / dr**2 + 1 / dz**2))
    T = np.zeros((len(r), len(z)))
    rp, rm = (r + dr / 2) / r, (r - dr / 2) / r
    j0 = int(np.argmin(np.abs(z - 0.0)))
    tau = duration_ms * 1e-3
    t, peak = 0.0, 0.0
    start = time.perf_counter()
    while True:
        lap = np.zeros_like(T)
        lap[1:-1, :] += (rp[1:-1, None] * (T[2:, :] - T[1:-1, :]) - rm[1:-1, None] * (T[1:-1, :] - T[:-2, :])) / dr**2
        lap[0, :] += rp[0] * (T[1, :] - T[0, :]) / dr**2  # symmetric about the axis
        lap[:, 1:-1] += (T[:, 2:] - 2 * T[:, 1:-1] + T[:, :-2]) / dz**2
        T = T + dt * (kappa * lap + (q / rho_c if t < tau else 0.0))
        T[-1, :] = 0.0
        T[:, 0] = T[:, -1] = 0.0
        t += dt
        if T[0, j0] > peak:
            peak = T[0, j0]
        elif t > tau:
            break
    return float(peak), 1e3 * (time.perf_counter() - start)


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The laser benchmark's results (DESIGN.md, Benchmark output): the burn model's (on the CPU whatever
    ``device``), then the slit-lamp view's (:func:`ocusim.bench.laser_view.bench` on ``device``)."""
    from biomech.laser import Beam, Exposure, ThermalModel

    results = []
    n = 40 if quick else 200
    log(f"a shot's burn computed and written, {n} shots ...")
    med, worst, cpu, visible = shot_ms(1024 if quick else 2048, n, log)
    log(f"  median {med:.2f} ms, worst {worst:.2f} ms, CPU {cpu:.2f} ms ({visible} of {n} visible)")
    log("reference: explicit finite differences, 200 um, 20 ms, 300 mW ...")
    ref_peak, ref_ms = reference_fd(300.0, 20.0, 200.0)
    log(f"  {ref_ms:.0f} ms")
    shot = _r(f"one shot's burn computed and written ({n} shots, 100-500 um, 20-500 ms, 150-800 mW; {visible} "
              "visible)", "wall_ms_per_shot", med, "ms", TARGET_MS, "lower", SEED)
    results.append(with_reference(shot, "explicit finite differences of one 20-ms, 200-um exposure", ref_ms,
                                  RATIO_TARGET))
    results.append(_r("the worst shot of those", "wall_ms_per_shot_max", worst, "ms", None, "lower"))
    results.append(_r("the thread's CPU time a shot, median of those", "cpu_ms_per_shot", cpu, "ms", TARGET_MS,
                      "lower"))
    cases = [(300.0, 20.0, 200.0, ref_peak, ref_ms)]
    if not quick:
        log("reference: explicit finite differences, 300 um, 100 ms, 400 mW ...")
        cases.append((400.0, 100.0, 300.0, *reference_fd(400.0, 100.0, 300.0)))
    model = ThermalModel()
    for power, duration, diameter, peak_fd, ms_fd in cases:
        times = []
        for _ in range(9):
            t0 = time.perf_counter()
            res = model.solve(Exposure(power, duration, Beam(diameter, 0.0, 0.0)))
            times.append(time.perf_counter() - t0)
        ours_ms = 1e3 * float(np.median(times))
        ours = float(res.rise_k[0, 1])
        log(f"  peak rise at the RPE's face, {diameter:g} um, {duration:g} ms: ours {ours:.2f} K in {ours_ms:.2f} ms, "
            f"finite differences {peak_fd:.2f} K in {ms_fd:.0f} ms")
        case = f"{diameter:g} um, {duration:g} ms, {power:g} mW"
        solve = _r(f"thermal solve, {case} (median of 9)", "wall_ms_per_exposure", ours_ms, "ms", None, "lower")
        results.append(with_reference(solve, "explicit finite differences (5 x 2.5 um cells)", ms_fd, None))
        results.append(_r(f"peak rise at the RPE's face against finite differences, {case}", "relative_difference",
                          abs(ours - peak_fd) / peak_fd, "1", 0.05, "lower"))
    from ocusim.bench.laser_view import bench as view_bench

    log("the slit-lamp view ...")
    return results + view_bench(quick, device, log)
