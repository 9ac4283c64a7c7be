"""``ocusim bench tracking``: accuracy on the virtual rig (RMS in-plane and depth per LED, with and without one camera
occluded for one LED, the share of frames with every LED tracked, and the ratio to a maximum-likelihood triangulation
of the same observations), the rate and per-frame latency from centroid streams, and from images (3 x 1280x1024,
full-frame and region-of-interest detection), and at webcam rates: the brisk maneuver at 30, 60 and 250 Hz with
occlusion episodes and reflections (:mod:`ocusim.bench.fast_moves`).

Spot detection is judged against OpenCV on the same exposures with the same threshold: ``connectedComponentsWithStats``
(8-connectivity) on the thresholded frame, then the background-subtracted intensity centroid of each component kept
(``cv2.moments`` of its pixels), as a user would write it with OpenCV alone. The image budget (250 Hz in ROI mode)
is judged as the ratio of our whole tracking from images to that reference's detection alone (``RATIO_TARGET_IMAGES``);
detection alone, full frame and in ROIs, carries its ratio beside it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ocusim.bench.report import result as _r
from ocusim.bench.report import with_reference

SEED_TRACKING = "4 LEDs at 17 Hz, 0.1 mm in-plane, 0.3 mm depth, 14 ms a spot (001_...)"
# Tracking from images (ROI mode) over OpenCV's detection alone, exposures per second: 250 Hz where OpenCV takes
# 24 ms an exposure of 3 x 1280x1024 (measured on a quiet 2-core AMD EPYC of this project, 24-26 ms).
RATIO_TARGET_IMAGES = 6.0


def _simulate(rig, frames: int, seed: int, images_every: int = 0):
    from mechanical.maneuvers import load_maneuver
    from mechanical.twin import VirtualRig
    from mechanical.virtual_cameras import VirtualCameras

    vrig = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=seed))
    cams = VirtualCameras(rig, seed=seed)
    out = []
    duration_ticks = int(vrig.maneuver.duration_s * 1000)
    for k in range(frames):
        for _ in range(4):
            if vrig.t * 1000 >= duration_ticks - 1:
                vrig = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=seed + k))
            vrig.step(1e-3)
        images = images_every > 0 and k % images_every == 0
        out.append((vrig.state, cams.observe(vrig.state, k, k / 250.0, images=images)))
    return out


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The tracking benchmark's results (see the module docstring)."""
    from mechanical.rig import default_rig
    from tracking.replay import TruthError
    from tracking.tracker import Tracker
    from tracking.triangulate import Triangulator, triangulate_ml

    rig = default_rig()
    n = 400 if quick else 2500
    log(f"simulating {n} exposures of the peel maneuver")
    sim = _simulate(rig, n, seed=21)
    results = []

    # Accuracy, all cameras.
    tracker = Tracker(rig)
    err = TruthError()
    latencies = []
    for k, (state, frames) in enumerate(sim):
        spots = [f.spots for f in frames]
        t0 = time.perf_counter()
        tracked = tracker.track(k, k / 250.0, spots)
        latencies.append(time.perf_counter() - t0)
        err.add(tracked, state.leds)
    s = err.summary()
    worst_xy = max(v["rms_inplane_mm"] for v in s["leds"].values())
    worst_z = max(v["rms_depth_mm"] for v in s["leds"].values())
    for led, v in s["leds"].items():
        results.append(_r(f"{led}, 3 cameras", "rms_inplane_mm", v["rms_inplane_mm"], "mm", 0.02, "lower"))
        results.append(_r(f"{led}, 3 cameras", "rms_depth_mm", v["rms_depth_mm"], "mm", 0.06, "lower"))
    results.append(_r("worst LED, 3 cameras", "rms_inplane_mm", worst_xy, "mm", 0.02, "lower", "0.1 mm (001_...)"))
    results.append(_r("worst LED, 3 cameras", "rms_depth_mm", worst_z, "mm", 0.06, "lower", "0.3 mm (001_...)"))
    results.append(_r("3 cameras", "all_leds_tracked_share", s["all_tracked_share"], "fraction", None, "higher"))
    lat = np.array(latencies[10:]) * 1000
    results.append(_r("centroid stream, frame by frame (live)", "frames_per_s", 1000.0 / lat.mean(), "1/s", None,
                      "higher"))
    results.append(_r("centroid stream, frame by frame (live)", "latency_p99_ms", float(np.percentile(lat, 99)), "ms",
                      None, "lower"))
    batch = [(k, k / 250.0, [f.spots for f in frames]) for k, (_, frames) in enumerate(sim)]
    tracker = Tracker(rig)
    tracker.track_many(batch[:5])
    t0 = time.perf_counter()
    tracker.track_many(batch[5:])
    rate = (len(batch) - 5) / (time.perf_counter() - t0)
    results.append(_r("centroid stream, batched (replay)", "frames_per_s", rate, "1/s", 5000, "higher"))
    results.append(_replay_rate(rig, sim, log))

    # The One-Euro filter's added latency: the lag behind a 20 mm/s ramp, measured and from its time constant.
    from tracking.filter import OneEuro

    f = OneEuro()
    ts = np.arange(0, 1.0, 1 / 250.0)
    out = np.array([f(t, np.array([20.0 * t, 0.0, 0.0]))[0] for t in ts])
    lag_ms = 1000 * float(np.mean((20.0 * ts[-50:] - out[-50:]) / 20.0))
    results.append(_r("One-Euro smoothing (5 Hz, beta 0.5), 20 mm/s ramp", "added_latency_ms", lag_ms, "ms", None,
                      "lower"))

    # One camera occluded for one LED, a different (camera, LED) drawn every frame.
    log("one camera occluded per LED")
    rng = np.random.default_rng(5)
    tracker = Tracker(rig)
    err = TruthError()
    for k, (state, frames) in enumerate(sim):
        cam, led = int(rng.integers(3)), ["eye_a", "eye_b", "light_tip", "tool_tip"][int(rng.integers(4))]
        spots = []
        for f in frames:
            keep = [j for j, lab in enumerate(f.truth_labels) if not (f.camera == cam and lab == led)]
            spots.append(f.spots[keep])
        err.add(tracker.track(k, k / 250.0, spots), state.leds)
    s1 = err.summary()
    results.append(_r("one camera occluded for one LED", "all_leds_tracked_share", s1["all_tracked_share"],
                      "fraction", 0.999, "higher"))
    results.append(_r("one camera occluded for one LED", "rms_inplane_mm",
                      max(v["rms_inplane_mm"] for v in s1["leds"].values()), "mm", None, "lower"))
    results.append(_r("one camera occluded for one LED", "rms_depth_mm",
                      max(v["rms_depth_mm"] for v in s1["leds"].values()), "mm", None, "lower"))

    # Against the maximum-likelihood triangulation of the same (truth-labelled) observations.
    log("maximum-likelihood reference")
    models = [c.model for c in rig.cameras]
    tri = Triangulator(models)
    m = min(len(sim), 300 if quick else 1000)
    q = np.full((m * 4, 3, 2), np.nan)
    truth = np.zeros((m * 4, 3))
    names = ["eye_a", "eye_b", "light_tip", "tool_tip"]
    for k, (state, frames) in enumerate(sim[:m]):
        for i, name in enumerate(names):
            truth[k * 4 + i] = state.leds[name]
            for f in frames:
                if name in f.truth_labels:
                    q[k * 4 + i, f.camera] = f.spots[f.truth_labels.index(name), :2]
    ours = tri.triangulate(q, refine=True).p_mm
    ml = triangulate_ml(models, q)
    e_ours = np.sqrt(np.nanmean(np.sum((ours - truth) ** 2, axis=1)))
    e_ml = np.sqrt(np.nanmean(np.sum((ml - truth) ** 2, axis=1)))
    results.append(_r("refined vs maximum likelihood", "rms_error_ratio", e_ours / e_ml, "ratio", 1.10, "lower"))
    t0 = time.perf_counter()
    reps = 5
    for _ in range(reps):
        tri.triangulate(q, refine=True)
    per_frame = (time.perf_counter() - t0) / reps / m
    results.append(_r("triangulation only, batched", "frames_per_s", 1.0 / per_frame, "1/s", None, "higher"))

    results += _bench_fast_moves(rig, quick, log)
    results += _bench_images(rig, quick, device, log)
    return results


def _bench_fast_moves(rig, quick: bool, log: Callable[[str], None]) -> list[dict]:
    """The brisk maneuver at 30, 60 and 250 Hz with occlusion episodes and reflections (ocusim.bench.fast_moves):
    the share of two-camera observations tracked, the error over maximum likelihood's, mislabels; live and batched."""
    from ocusim.bench.fast_moves import evaluate, ml_reference, simulate, speeds

    out = []
    seconds = 3.0 if quick else 6.0
    # the seeds the tracker was tuned on, and as many it never saw while it was (a figure on the first alone would
    # flatter it: the held-out ones are what a user's streams are like). Seeds 10-33 were studied while the tracker
    # was changed (issue 12, session 8), so the held-out set is 34-39, first run once those changes were made
    sets = {"": (4,)} if quick else {"": (4, 5, 6, 7, 8, 9), ", held-out seeds": (34, 35, 36, 37, 38, 39)}
    for hz in (30, 60, 250):
        for label, seeds in sets.items():
            log(f"brisk maneuver at {hz} Hz, {len(seeds)} seeds of {seconds:g} s{label}")
            runs = [simulate(rig, hz, seconds, seed=seed) for seed in seeds]
            moves = {"tip": 0.0, "equator": 0.0}
            for ex in runs:
                sp = speeds(ex)
                moves["tip"] = max(moves["tip"], sp["light_tip"]["max_mm"], sp["tool_tip"]["max_mm"])
                moves["equator"] = max(moves["equator"], sp["eye_a"]["max_mm"], sp["eye_b"]["max_mm"])
            refs = [ml_reference(rig, ex) for ex in runs]  # once a stream, for both paths
            for path in ("live", "batched"):
                seen = tracked = mislabels = 0
                ratios, worst = [], 0.0
                for ex, ref in zip(runs, refs, strict=True):
                    r = evaluate(rig, ex, batched=path == "batched", reference=ref)
                    seen += r["observations_2plus"]
                    tracked += round(r["tracked_share"] * r["observations_2plus"])
                    mislabels += r["mislabels"]
                    ratios.append(r["ratio"])
                    worst = max(worst, r["worst_error_mm"])
                case = f"brisk maneuver at {hz} Hz ({path}{label})"
                out.append(_r(case, "largest_tip_move_mm", moves["tip"], "mm", None, "higher"))
                out.append(_r(case, "largest_equator_move_mm", moves["equator"], "mm", None, "higher"))
                out.append(_r(case, "tracked_share", tracked / max(seen, 1), "fraction", 0.999, "higher"))
                out.append(_r(case, "rms_over_ml", float(max(ratios)), "ratio", 1.10, "lower"))
                out.append(_r(case, "mislabels", mislabels, "count", 0, "lower"))
                out.append(_r(case, "worst_error_mm", worst, "mm", None, "lower"))
    return out


def _replay_rate(rig, sim, log: Callable[[str], None]) -> dict:
    """End to end: write the simulated exposures as an LED stream, replay it from disk to JSONL."""
    import tempfile
    from pathlib import Path

    from tracking.replay import replay
    from tracking.stream import StreamWriter

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with StreamWriter(path, rig.to_toml(), rig.camera_model_texts(), {"command": "ocusim bench"}) as w:
            for k, (_, frames) in enumerate(sim):
                for f in frames:
                    w.spots(f.camera, k, k / 250.0, f.spots)
        log(f"replaying {len(sim)} exposures from {path.stat().st_size:,} bytes of MCAP")
        t0 = time.perf_counter()
        result = replay(path, Path(tmp) / "out.jsonl")
        dt = time.perf_counter() - t0
    return _r("replay from MCAP to JSONL, end to end", "frames_per_s", result.frames / dt, "1/s", None, "higher")


def _bench_images(rig, quick: bool, device: str, log: Callable[[str], None]) -> list[dict]:
    from tracking.spots import detect_spots
    from tracking.tracker import Tracker

    n = 12 if quick else 40
    log(f"synthesising {n} exposures of 3 x 1280x1024 frames")
    sim = _simulate(rig, n, seed=8, images_every=1)
    results = []
    roi_sets: list[list[np.ndarray | None]] = []  # the ROIs the tracker asked for, per exposure and camera
    for mode in ("full-frame", "ROI"):
        tracker = Tracker(rig)
        lat, err = [], []
        for k, (state, frames) in enumerate(sim):
            t0 = time.perf_counter()
            spots, used = [], []
            for c, f in enumerate(frames):
                rois = tracker.regions_of_interest(c) if mode == "ROI" else None
                spots.append(detect_spots(f.image, rois=rois))
                used.append(rois)
            tracked = tracker.track(k, k / 250.0, spots)
            lat.append(time.perf_counter() - t0)
            if mode == "ROI":
                roi_sets.append(used)
            for name, p in state.leds.items():
                if tracked.leds[name] is not None:
                    err.append(tracked.leds[name] - p)
        lat_ms = np.array(lat[2:]) * 1000
        results.append(_r(f"images 3x1280x1024, {mode}", "frames_per_s", 1000.0 / lat_ms.mean(), "1/s",
                          250 if mode == "ROI" else None, "higher", "17 Hz (001_...)"))
        results.append(_r(f"images 3x1280x1024, {mode}", "latency_mean_ms", lat_ms.mean(), "ms",
                          4.0 if mode == "ROI" else None, "lower", "14 ms a spot (001_...)"))
        e = np.array(err)
        results.append(_r(f"images 3x1280x1024, {mode}", "rms_inplane_mm",
                          np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)), "mm", 0.02, "lower"))
        results.append(_r(f"images 3x1280x1024, {mode}", "rms_depth_mm", np.sqrt(np.mean(e[:, 2] ** 2)), "mm", 0.06,
                          "lower"))
    detection = spots_against_opencv([[f.image for f in frames] for _, frames in sim], roi_sets,
                                     repeats=3 if quick else 5, log=log)
    # The 250 Hz budget as a ratio: tracking from images (ROI mode: detection, association, triangulation, poses)
    # against OpenCV's detection alone on the same exposures.
    ref_ms, ref_name = detection[0]["reference"]["value"], detection[0]["reference"]["name"]
    for i, r in enumerate(results):
        if r["case"] == "images 3x1280x1024, ROI" and r["metric"] in ("frames_per_s", "latency_mean_ms"):
            ref = 1000.0 / ref_ms if r["metric"] == "frames_per_s" else ref_ms
            results[i] = with_reference(r, f"{ref_name} (detection only)", ref, RATIO_TARGET_IMAGES)
    results += detection
    from tracking.spots_torch import detect_spots_batch

    images = np.stack([f.image for _, frames in sim for f in frames])
    try:
        detect_spots_batch(images[:3], device=device)
    except ImportError as e:  # torch is in the gpu extra: the CPU benchmark says so and goes on
        log(f"skipping batched detection: {e}")
        return results
    t0 = time.perf_counter()
    detect_spots_batch(images, device=device)
    dt = time.perf_counter() - t0
    results.append(_r(f"images, batched detection (torch, {device})", "frames_per_s", len(sim) / dt, "1/s", None,
                      "higher"))
    return results


def opencv_spots(image: np.ndarray, level: float, threshold: float, min_area: int = 3,
                 max_area: int = 2000) -> np.ndarray:
    """The reference detector: OpenCV's connected components and moments, at :func:`tracking.spots.detect_spots`'s
    threshold and area limits.

    Args:
        image: (H, W) frame, uint8 / uint16 / float, counts.
        level: the background level, counts (subtracted before the moments).
        threshold: a pixel belongs to a spot when strictly above this, counts.
        min_area, max_area: the components kept, px (inclusive).

    Returns:
        (N, 4) float64 [u, v, flux, area] in OpenCV's label order: u, v the background-subtracted intensity centroid
        of the component's pixels, px (the centre of the top-left pixel is (0, 0)); flux their summed counts above
        the level; area their number.
    """
    import cv2

    mask = cv2.compare(image, threshold, cv2.CMP_GT)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for i in range(1, count):
        x, y, w, h, area = (int(s) for s in stats[i])
        if not min_area <= area <= max_area:
            continue
        patch = image[y:y + h, x:x + w].astype(np.float32) - np.float32(level)
        patch[labels[y:y + h, x:x + w] != i] = 0.0
        m = cv2.moments(patch)
        out.append((x + m["m10"] / m["m00"], y + m["m01"] / m["m00"], m["m00"], area))
    return np.array(out, dtype=np.float64).reshape(-1, 4)


def spots_against_opencv(exposures: list[list[np.ndarray]], roi_sets: list[list[np.ndarray | None]],
                         repeats: int = 3, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """Spot detection alone, ours (full frame and in the tracker's ROIs) against :func:`opencv_spots`, on the same
    frames with the same background and threshold.

    Args:
        exposures: per exposure, its frames (one (H, W) image a camera).
        roi_sets: per exposure and camera, the (K, 2) px ROIs the tracker asked for, or None (a full-frame search);
            empty: no ROI case.
        repeats: passes over every frame; the median pass is reported.

    Returns:
        Results (``detection_ms_per_exposure``, lower is better) with the OpenCV figure as their reference.
    """
    from tracking.spots import detect_spots, detection_threshold, estimate_background

    frames = [f for fs in exposures for f in fs]
    backgrounds = [estimate_background(f) for f in frames]
    thresholds = [detection_threshold(lv, s, 6.0, f.dtype.kind == "u")
                  for f, (lv, s) in zip(frames, backgrounds, strict=True)]

    def timed(detect: Callable[[int, np.ndarray], object]) -> float:
        passes = []
        for _ in range(repeats + 1):  # the first pass warms caches and is dropped
            t0 = time.perf_counter()
            for i, f in enumerate(frames):
                detect(i, f)
            passes.append(time.perf_counter() - t0)
        return 1000.0 * float(np.median(passes[1:])) / len(exposures)

    rois = [r for rs in roi_sets for r in rs]
    ref = timed(lambda i, f: opencv_spots(f, backgrounds[i][0], thresholds[i]))
    log(f"spot detection, OpenCV connected components + moments: {ref:.2f} ms an exposure")
    cases = [("full-frame", lambda i, f: detect_spots(f, background=backgrounds[i]), None)]
    if rois:
        cases.append(("ROI", lambda i, f: detect_spots(f, background=backgrounds[i], rois=rois[i]), None))
    out = []
    name = "OpenCV connectedComponentsWithStats + moments, full frame"
    for mode, detect, ratio_target in cases:
        ms = timed(detect)
        log(f"spot detection, ours, {mode}: {ms:.2f} ms an exposure ({ref / ms:.2f}x OpenCV)")
        res = _r(f"spot detection 3x1280x1024, {mode}", "detection_ms_per_exposure", ms, "ms", None, "lower")
        out.append(with_reference(res, name, ref, ratio_target))
    return out
