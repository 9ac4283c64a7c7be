"""Which camera sees which LED: the geometry of what is opaque in the real rig.

Per DESIGN.md the eye is a shell that is open (transparent) below its equator and opaque above it; the instrument
shafts are opaque capsules; the equator LEDs emit into a cone about their normal (tilted down towards the cameras),
while the fibre tips glow in every direction except back along their own shaft.
"""

from __future__ import annotations

import numpy as np

from mechanical.rig import EQUATOR_LEDS, Rig

# A ray leaving an LED must travel this far (mm) before a surface counts as in its way: the equator LEDs sit on the
# shell itself, and a tip's fibre face is flush with its shaft's end.
SURFACE_CLEARANCE_MM = 0.01
# A tip is hidden by its own shaft only from behind: the shaft counts from this many shaft radii behind the tip.
OWN_SHAFT_OFFSET_RADII = 2.0

REASONS = ("visible", "emission cone", "upper shell", "light shaft", "tool shaft")


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Shortest distance (mm) between the segments p0-p1 and q0-q1 (each point (3,), mm)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    if a <= 1e-18 and e <= 1e-18:
        return float(np.linalg.norm(r))
    if a <= 1e-18:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = d1 @ r
        if e <= 1e-18:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        else:
            b = d1 @ d2
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-18 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = min(max(-c / a, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((b - c) / a, 0.0), 1.0), 1.0
    return float(np.linalg.norm((p0 + s * d1) - (q0 + t * d2)))


def blocked_by_upper_shell(p: np.ndarray, camera: np.ndarray, T_rig_eye: np.ndarray, center: np.ndarray,
                           radius: float) -> bool:
    """Whether the segment LED ``p`` -> ``camera`` (rig frame, mm) crosses the eye shell above its equator."""
    d = camera - p
    length = float(np.linalg.norm(d))
    u = d / length
    m = p - center
    b = float(m @ u)
    disc = b * b - (float(m @ m) - radius * radius)
    if disc < 0:
        return False
    R = T_rig_eye[:3, :3]
    for s in (-b - np.sqrt(disc), -b + np.sqrt(disc)):
        if SURFACE_CLEARANCE_MM < s < length:
            z_eye = (R.T @ (p + s * u - center))[2]
            if z_eye > 0.0:
                return True
    return False


def led_normal(rig: Rig, name: str, T_rig_eye: np.ndarray) -> np.ndarray:
    """Emission direction (3,) of an equator LED in the rig frame: outward and ``tilt_rad`` below the equator."""
    radial = rig.leds[name] - rig.eye_center_mm
    radial = radial / np.linalg.norm(radial)
    n_eye = np.cos(rig.led_tilt_rad) * radial - np.sin(rig.led_tilt_rad) * np.array([0.0, 0.0, 1.0])
    return T_rig_eye[:3, :3] @ n_eye


def occlusion_reason(rig: Rig, state, name: str, camera_mm: np.ndarray) -> str:
    """Why the camera centred at ``camera_mm`` (rig frame) does or does not see LED ``name``: one of ``REASONS``.

    Args:
        rig: the rig (shell, LED cones, shaft specs).
        state: a :class:`mechanical.twin.RigState`.
        name: the LED.
        camera_mm: the camera's optical centre (3,), rig frame, mm.
    """
    p = state.leds[name]
    if name in EQUATOR_LEDS:
        n = led_normal(rig, name, state.T_rig_eye)
        v = camera_mm - p
        if n @ v < np.cos(rig.led_emission_half_angle_rad) * np.linalg.norm(v):
            return "emission cone"
    if blocked_by_upper_shell(p, camera_mm, state.T_rig_eye, rig.eye_center_mm, rig.eye_radius_mm):
        return "upper shell"
    for trocar, pose in state.instruments.items():
        spec = rig.instruments[pose.name]
        tip, hand = pose.shaft_mm(spec)
        if name == f"{trocar}_tip":
            tip = tip - OWN_SHAFT_OFFSET_RADII * spec.radius_mm * pose.axis
        if segment_distance(p, camera_mm, tip, hand) < spec.radius_mm:
            return f"{trocar} shaft"
    return "visible"
