"""Device check: tracking.spots_torch on CUDA against torch on the CPU and against known spot positions."""
import json
import math
import sys
import time
import types

sys.modules.setdefault("cv2", types.ModuleType("cv2"))  # the torch path never calls OpenCV; the device has none
import numpy as np  # noqa: E402 - after the set-up above, on purpose
import torch  # noqa: E402 - after the set-up above, on purpose
from scipy.special import erf  # noqa: E402 - after the set-up above, on purpose

from tracking.spots_torch import detect_spots_batch  # noqa: E402 - after the set-up above, on purpose

rng = np.random.default_rng(0)
H, W, B = 1024, 1280, 36
imgs = np.zeros((B, H, W), np.float32)
truth = []
for b in range(B):
    img = rng.poisson(60.0, size=(H, W)).astype(np.float32)
    pts = []
    for _ in range(4):
        u, v = rng.uniform(20, W - 20), rng.uniform(20, H - 20)
        xs, ys = np.arange(int(u) - 8, int(u) + 9), np.arange(int(v) - 8, int(v) + 9)
        k = 1 / (math.sqrt(2) * 1.3)
        gx = 0.5 * (erf((xs + 0.5 - u) * k) - erf((xs - 0.5 - u) * k))
        gy = 0.5 * (erf((ys + 0.5 - v) * k) - erf((ys - 0.5 - v) * k))
        img[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] += rng.poisson(15000 * np.outer(gy, gx))
        pts.append((u, v))
    imgs[b] = img
    truth.append(np.array(pts))
imgs = np.clip(np.rint(imgs), 0, 4095).astype(np.uint16)
cpu = detect_spots_batch(imgs, device="cpu")
detect_spots_batch(imgs[:3], device="cuda")
torch.cuda.synchronize()
times = []
for _ in range(5):
    t0 = time.perf_counter()
    gpu = detect_spots_batch(imgs, device="cuda")
    torch.cuda.synchronize()
    times.append(time.perf_counter() - t0)
agree = max(float(np.abs(a[:, :2] - b[:, :2]).max()) for a, b in zip(cpu, gpu, strict=False))
same_count = all(len(a) == len(b) for a, b in zip(cpu, gpu, strict=False))
err = []
for t, g in zip(truth, gpu, strict=False):
    d = np.linalg.norm(g[:, None, :2] - t[None], axis=2)
    err += list(d.min(axis=0))
print(json.dumps({"check": "spots_torch cuda", "device": torch.cuda.get_device_name(0), "images": B,
                  "cpu_vs_cuda_max_px": agree, "same_counts": same_count,
                  "rms_vs_truth_px": float(np.sqrt(np.mean(np.square(err)))),
                  "cuda_batch_ms_median": 1000 * float(np.median(times)),
                  "cuda_ms_per_image": 1000 * float(np.median(times)) / B}))
