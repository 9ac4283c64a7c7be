"""Tracking at webcam rates and fast moves: the ``brisk`` maneuver seen at 30, 60 or 250 Hz, with per-camera
occlusion episodes and reflections, and how well the tracker holds on.

:func:`simulate` runs the virtual rig (physics at 1 kHz) and its cameras at the given rate; an occlusion episode
hides one LED from one camera for a run of exposures (on top of the rig's own occlusions by the shafts and the
shell). :func:`evaluate` tracks the exposures, frame by frame (the live path) or batched (replay), and compares with
the truth and with a maximum-likelihood triangulation (:func:`tracking.triangulate.triangulate_ml`) of the same,
truth-labelled observations:

- ``tracked_share``: of the LED observations that two or more cameras saw, the share tracked;
- ``rms_mm`` and ``ml_rms_mm``: the error of those tracked, ours and the maximum-likelihood one; ``ratio`` their
  quotient (1.0 is the best any tracker can do with these spots);
- ``mislabels``: tracked LEDs more than :data:`MISLABEL_MM` from their truth (a spot given to the wrong LED; the
  noise alone is a few micrometres).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MISLABEL_MM = 0.5


@dataclass
class Exposure:
    """One simulated exposure: its number and time, the true LED positions (rig frame), each camera's spots after
    the occlusion episodes, and their truth labels."""

    frame: int
    t: float
    truth: dict[str, np.ndarray]
    spots: list[np.ndarray]
    labels: list[list[str]]
    hidden: list[set[str]] = field(default_factory=list)  # per camera, the LEDs an episode hid


def simulate(rig, hz: float, seconds: float, seed: int = 0, spurious: float = 1.0, episodes_per_s: float = 1.0,
             max_episode: int = 40, maneuver=None) -> list[Exposure]:
    """The brisk maneuver (or ``maneuver``) at ``hz`` exposures a second for ``seconds``.

    Args:
        spurious: reflections per camera and exposure, on average.
        episodes_per_s: occlusion episodes started per camera and second, on average; each hides one random LED
            from that camera for 1 .. ``max_episode`` exposures.
    """
    from mechanical.maneuvers import brisk
    from mechanical.twin import VirtualRig
    from mechanical.virtual_cameras import SensorSpec, VirtualCameras

    maneuver = maneuver or brisk(rig.eye_radius_mm, seed=seed, duration_s=seconds)
    vrig = VirtualRig(rig, maneuver)
    cams = VirtualCameras(rig, SensorSpec(spurious_per_frame=spurious), seed=seed)
    rng = np.random.default_rng([seed, 77])
    names = ["eye_a", "eye_b", "light_tip", "tool_tip"]
    C = len(rig.cameras)
    left = [dict() for _ in range(C)]  # camera -> LED -> exposures still hidden
    out = []
    n = int(seconds * hz)
    for k in range(n):
        t = k / hz
        while vrig.t < t - 1e-9:
            vrig.step(1e-3)
        frames = cams.observe(vrig.state, k, t)
        spots, labels, hidden = [], [], []
        for c, f in enumerate(frames):
            if rng.uniform() < episodes_per_s / hz:
                left[c][names[int(rng.integers(len(names)))]] = int(rng.integers(1, max_episode + 1))
            hide = {name for name, m in left[c].items() if m > 0}
            keep = [j for j, lab in enumerate(f.truth_labels) if lab not in hide]
            spots.append(f.spots[keep])
            labels.append([f.truth_labels[j] for j in keep])
            hidden.append(hide)
            left[c] = {name: m - 1 for name, m in left[c].items() if m > 1}
        out.append(Exposure(k, t, {name: vrig.state.leds[name].copy() for name in names}, spots, labels, hidden))
    return out


def _observations(exposures: list[Exposure], C: int):
    """Each LED observation, exposure by exposure and LED by LED: (the exposure's index, name, (C, 2) truth-labelled
    pixels, NaN where a camera did not see it, how many cameras saw it)."""
    names = list(exposures[0].truth)
    for i, e in enumerate(exposures):
        for name in names:
            q = np.full((C, 2), np.nan)
            for c in range(C):
                if name in e.labels[c]:
                    q[c] = e.spots[c][e.labels[c].index(name), :2]
            yield i, name, q, int(np.sum(np.isfinite(q[:, 0])))


def ml_reference(rig, exposures: list[Exposure]) -> np.ndarray:
    """The maximum-likelihood points (:func:`tracking.triangulate.triangulate_ml`) of every LED observation that two
    or more cameras saw, in :func:`evaluate`'s order: computed once, they serve the live and the batched path alike
    (each point is solved alone, so the figures are those ``evaluate`` computes itself)."""
    from tracking.triangulate import triangulate_ml

    C = len(rig.cameras)
    q = np.array([q for _, _, q, n in _observations(exposures, C) if n >= 2]).reshape(-1, C, 2)
    return triangulate_ml([c.model for c in rig.cameras], q) if len(q) else np.zeros((0, 3))


def evaluate(rig, exposures: list[Exposure], batched: bool = False, reference: bool | np.ndarray = True) -> dict:
    """Track ``exposures`` with a fresh tracker and score it (see the module's text). ``reference``: True computes
    the maximum-likelihood reference, an array from :func:`ml_reference` on the same exposures is used as it, and
    False skips it (three quarters of the time): ``ml_rms_mm`` and ``ratio`` are then NaN."""
    from tracking.tracker import Tracker

    tracker = Tracker(rig)
    if batched:
        tracked = tracker.track_many([(e.frame, e.t, e.spots) for e in exposures])
    else:
        tracked = [tracker.track(e.frame, e.t, e.spots) for e in exposures]
    C = len(rig.cameras)
    rows, truth, ours = [], [], []
    seen2 = tracked_n = 0
    mislabels, worst = 0, 0.0
    missed: list[tuple[int, str]] = []
    if len(tracked) != len(exposures):
        raise RuntimeError(f"the tracker gave {len(tracked)} frames for {len(exposures)} exposures")
    for i, name, _, n_cams in _observations(exposures, C):
        e, p = exposures[i], tracked[i].leds.get(name)
        if p is not None:
            err = float(np.linalg.norm(p - e.truth[name]))
            worst = max(worst, err)
            if err > MISLABEL_MM:
                mislabels += 1
        if n_cams < 2:
            continue
        seen2 += 1
        if p is None:
            missed.append((e.frame, name))
            continue
        tracked_n += 1
        rows.append(seen2 - 1)
        truth.append(e.truth[name])
        ours.append(p)
    if isinstance(reference, np.ndarray):
        if reference.shape != (seen2, 3):
            raise ValueError(f"reference: {reference.shape[0]} points for {seen2} observations seen by two or more "
                             "cameras (ml_reference of other exposures?)")
        ml = reference[rows]
    elif reference:
        ml = ml_reference(rig, exposures)[rows]
    else:
        ml = np.full((len(rows), 3), np.nan)
    truth_a, ours_a = np.array(truth).reshape(-1, 3), np.array(ours).reshape(-1, 3)
    good = np.linalg.norm(ours_a - truth_a, axis=1) <= MISLABEL_MM
    rms = float(np.sqrt(np.mean(np.sum((ours_a[good] - truth_a[good]) ** 2, axis=1)))) if good.any() else float("nan")
    ml_rms = float(np.sqrt(np.mean(np.sum((ml[good] - truth_a[good]) ** 2, axis=1)))) if good.any() else float("nan")
    return {"exposures": len(exposures), "observations_2plus": seen2, "tracked_share": tracked_n / max(seen2, 1),
            "rms_mm": rms, "ml_rms_mm": ml_rms, "ratio": rms / ml_rms if ml_rms > 0 else float("nan"),
            "mislabels": mislabels, "worst_error_mm": worst, "missed": missed[:20], "tracked": tracked}


def speeds(exposures: list[Exposure]) -> dict[str, dict[str, float]]:
    """Per LED, how far it moved between exposures: median, 99th percentile and largest, mm."""
    out = {}
    for name in exposures[0].truth:
        p = np.array([e.truth[name] for e in exposures])
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
        out[name] = {"median_mm": float(np.median(d)), "p99_mm": float(np.percentile(d, 99)), "max_mm": float(d.max())}
    return out
