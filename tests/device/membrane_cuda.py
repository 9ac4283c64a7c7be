"""Device check: the membrane on CUDA against the CPU (the same scripted surgery through ``biomech.World``, whose
ticks replay as one captured graph), then the CUDA benchmark (``ocusim.bench.membrane``)."""
import json
import sys

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
from biomech import Instrument, Membrane, MembraneParams, MembraneSolverParams, World, build_membrane  # noqa: E402
from biomech.membrane import spacing_for_nodes  # noqa: E402


def forceps(tip) -> Instrument:
    return Instrument("forceps", np.asarray(tip, float), np.array([0.0, 0.0, -1.0]), radius_mm=0.32,
                      length_mm=20.0, jaw_opening=0.0, jaw_length_mm=1.2)


def run(integrator: str, device: str, ticks: int) -> tuple[np.ndarray, int]:
    """200 ms pulling a grasped patch of the 1,500-node membrane; its nodes (N, 3) mm and the graphs captured."""
    params = MembraneParams(spacing_mm=spacing_for_nodes(1500))
    model, _ = build_membrane(12.0, params, device)
    world = World(device)
    m = world.add(Membrane(model, MembraneSolverParams(integrator=integrator), eye_radius_mm=12.0))
    grasp = np.array([0.8, 0.0, -11.83])
    for k in range(ticks):
        world.step(1e-3, {"tool": forceps(grasp + [-2e-3 * k, 0.0, 1e-3 * k])})
    return m.view().vertices_mm.astype(float), len(world._graphs)


out = {"check": "membrane cpu vs cuda"}
for integ in ("euler", "implicit"):
    res = {dev: run(integ, dev, 200) for dev in ("cpu", "cuda")}
    d = np.linalg.norm(res["cpu"][0] - res["cuda"][0], axis=1)
    moved = np.linalg.norm(res["cpu"][0] - run(integ, "cpu", 0)[0], axis=1)
    out[integ] = {"max_diff_mm": float(d.max()), "rms_diff_mm": float(np.sqrt((d ** 2).mean())),
                  "max_motion_mm": float(moved.max()), "cuda_graphs": res["cuda"][1]}
print(json.dumps(out))
from ocusim.bench.membrane import bench  # noqa: E402 - the benchmark after the check, which needs only biomech

results = bench(False, "cuda", lambda m: print(m, file=sys.stderr))
print(json.dumps({"benchmark": "membrane", "device": "cuda " + wp.get_device("cuda").name, "results": results}))
