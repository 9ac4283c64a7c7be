"""Device check: the membrane on CUDA against the CPU (same steps, same inputs), and the CUDA benchmark."""
import json
import sys

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
from ocusim.bench_membrane import _forceps, _sim, bench  # noqa: E402 - after the set-up above, on purpose

out = {"check": "membrane cpu vs cuda"}
for integ in ("euler", "implicit"):
    res = {}
    for dev in ("cpu", "cuda"):
        sim = _sim(1500, integ, dev)
        grasp = np.array([0.8, 0.0, -11.83])
        for k in range(200):
            sim.step(1e-3, _forceps(grasp + [-2e-3 * k, 0.0, 1e-3 * k]))
        res[dev] = sim.vertices().astype(float)
    d = np.linalg.norm(res["cpu"] - res["cuda"], axis=1)
    moved = np.linalg.norm(res["cpu"] - _sim(1500, integ, "cpu").vertices(), axis=1)
    out[integ] = {"max_diff_mm": float(d.max()), "rms_diff_mm": float(np.sqrt((d ** 2).mean())),
                  "max_motion_mm": float(moved.max())}
print(json.dumps(out))
results = bench(False, "cuda", lambda m: print(m, file=sys.stderr))
print(json.dumps({"benchmark": "membrane", "device": "cuda " + wp.get_device("cuda").name, "results": results}))
