"""The ``brisk`` maneuver: fast, jerky moves of both tips and quick turns of the eye, for tracking at webcam rates.

Both tips jump between random targets over the posterior pole (1-6 mm above the retina, up to 35° from the pole) in
minimum-jerk segments of 0.1-0.3 s, with peak speeds up to :data:`MAX_TIP_SPEED_MM_S` (a brisk surgeon: 30-100 mm/s
is common, the fastest moves reach 150 mm/s); the eye turns between random angles within ±:data:`MAX_EYE_DEG` about
x and y in segments of 0.15-0.35 s (its equator LEDs up to about 1 mm between exposures at 30 Hz). Segments are held
briefly between moves, as surgeons pause. Seeded: the same seed gives the same path.
"""

from __future__ import annotations

import numpy as np

from mechanical.maneuvers import Keyframe, Maneuver, Tremor, retina_point

MAX_TIP_SPEED_MM_S = 150.0
MAX_EYE_DEG = 15.0
_TREMOR = Tremor()
# a minimum-jerk segment's peak speed over its mean speed
_PEAK = 1.875


def _target(rng: np.random.Generator, radius_mm: float, side: float) -> np.ndarray:
    """A tip target over the posterior pole, on the instrument's own side (``side`` = ±1 along x)."""
    polar = rng.uniform(0.0, 35.0)
    azimuth = rng.uniform(-70.0, 70.0) + (0.0 if side > 0 else 180.0)
    return retina_point(radius_mm, polar, azimuth, rng.uniform(1.0, 6.0))


def _far_target(rng: np.random.Generator, radius_mm: float, side: float, old: np.ndarray) -> np.ndarray:
    """A target at least 4 mm from ``old`` (the moves are sweeps, not nudges)."""
    for _ in range(50):
        p = _target(rng, radius_mm, side)
        if np.linalg.norm(p - old) >= 4.0:
            return p
    return p


def brisk(radius_mm: float, seed: int = 0, tremor: Tremor | None = _TREMOR, duration_s: float = 6.0,
          tool: str = "forceps") -> Maneuver:
    """The brisk maneuver (see the module's text), about ``duration_s`` long."""
    rng = np.random.default_rng([seed, 1789])
    light, tip = _target(rng, radius_mm, -1.0), _target(rng, radius_mm, 1.0)
    eye = np.zeros(3)
    kfs = [Keyframe(0.0, eye.copy(), light, tip, 0.5)]
    t = 0.0
    while t < duration_s:
        span = float(rng.uniform(0.06, 0.2))
        new_light, new_tip = _far_target(rng, radius_mm, -1.0, light), _far_target(rng, radius_mm, 1.0, tip)
        # keep the peak speed within the limit: shorten the move where it would be faster
        for new, old in ((new_light, light), (new_tip, tip)):
            d = float(np.linalg.norm(new - old))
            if _PEAK * d / span > MAX_TIP_SPEED_MM_S:
                new[:] = old + (new - old) * (MAX_TIP_SPEED_MM_S * span / (_PEAK * d))
        if rng.uniform() < 0.5:
            eye = np.radians(np.array([rng.uniform(-MAX_EYE_DEG, MAX_EYE_DEG),
                                       rng.uniform(-MAX_EYE_DEG, MAX_EYE_DEG), 0.0]))
            span = max(span, float(rng.uniform(0.15, 0.35)))
        t += span
        light, tip = new_light, new_tip
        kfs.append(Keyframe(round(t, 6), eye.copy(), light.copy(), tip.copy(), float(rng.uniform(0.0, 1.0))))
        hold = float(rng.uniform(0.0, 0.15))
        if hold > 0.02:
            t += hold
            kfs.append(Keyframe(round(t, 6), eye.copy(), light.copy(), tip.copy(), kfs[-1].jaw))
    return Maneuver("brisk", tool, kfs, tremor, seed)


def peak_speeds(maneuver: Maneuver, dt: float = 1e-3) -> dict[str, float]:
    """The largest scripted speeds: tips (mm/s) and eye (rad/s), sampled every ``dt`` s."""
    ts = np.arange(0.0, maneuver.duration_s, dt)
    s = [maneuver.sample(float(t)) for t in ts]
    light = np.array([x.light_tip_mm for x in s])
    tool = np.array([x.tool_tip_mm for x in s])
    eye = np.array([x.eye_rate_rad_s for x in s])
    return {"light_mm_s": float(np.max(np.linalg.norm(np.diff(light, axis=0), axis=1)) / dt),
            "tool_mm_s": float(np.max(np.linalg.norm(np.diff(tool, axis=0), axis=1)) / dt),
            "eye_rad_s": float(np.max(np.linalg.norm(eye, axis=1)))}
