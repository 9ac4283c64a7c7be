"""Device run: the render benchmark on the GPU through EGL."""
import json
import sys

from ocusim.bench.render import bench

results = bench(False, "cuda", lambda m: print(m, file=sys.stderr))
print(json.dumps({"benchmark": "render", "device": "cuda", "results": results}))
