"""Which camera sees which LED: the geometry of what is opaque in the real rig.

Per DESIGN.md the eye is a shell that is open (transparent) below its equator and opaque above it; the instrument
shafts are opaque capsules; the equator LEDs emit into a cone about their normal (tilted down towards the cameras),
while the fibre tips glow in every direction except back along their own shaft.
"""

from __future__ import annotations

import math

import numpy as np

from mechanical.rig import EQUATOR_LEDS, Rig, led_normal_eye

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
    return T_rig_eye[:3, :3] @ led_normal_eye(rig, name)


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


# occlusion_reasons decides a pair itself only where every quantity it compares is further than this from its
# threshold (mm, or mm² for the shell's discriminant); closer, it asks occlusion_reason. Its arithmetic differs from
# occlusion_reason's (BLAS dot products, another order of operations) by some 1e-12 mm at the rig's 100 mm scale, so
# outside the margin both round to the same side and every reason is the one occlusion_reason gives.
DECISION_MARGIN_MM = 1e-6
# Sight line and shaft closer to parallel than this (sin² of their angle) go to occlusion_reason too: there the
# closest points are ill-conditioned.
PARALLEL_SIN2 = 1e-9


def occlusion_reasons(rig: Rig, state, names: list[str], cameras_mm: np.ndarray, which: np.ndarray | None = None,
                      normals: dict[str, np.ndarray] | None = None) -> list[list[str | None]]:
    """:func:`occlusion_reason` for every LED of ``names`` and every camera, with what the cameras share (the LED's
    emission direction, its offset from the eye's centre, the shafts as segments) computed once an exposure.

    A pair whose outcome lies within ``DECISION_MARGIN_MM`` of a threshold (an LED on its cone's edge, a sight line
    grazing the shell or a shaft, a shell crossing at the clearance or at the camera), whose sight line runs parallel
    to a shaft, or whose arithmetic is degenerate (a NaN, a zero length), is decided by :func:`occlusion_reason`
    itself, so the reasons equal its own for every state.

    The arithmetic is on Python floats: at four LEDs and three cameras a numpy operation's call costs more than its
    arithmetic (on the 2-core CPU at load 1.3: 320 µs an exposure with the pairs as numpy arrays, 160 µs so).

    Args:
        rig: the rig (shell, LED cones, shaft specs).
        state: a :class:`mechanical.twin.RigState`.
        names: the LEDs (L), each a key of ``state.leds``.
        cameras_mm: the cameras' optical centres (C, 3), rig frame, mm.
        which: (L, C) bool (an array, or lists of bools), the pairs to decide (default all); the others are None.
        normals: the equator LEDs' :func:`led_normal` for this state, where the caller has them (default: computed).

    Returns:
        reasons[l][c], one of ``REASONS`` (or None where ``which`` is False).
    """
    cams = np.asarray(cameras_mm, dtype=float).reshape(-1, 3)
    asked = None if which is None else which if isinstance(which, list) else np.asarray(which, bool).tolist()
    geometry = _ExposureGeometry(rig, state, normals or {})
    out: list[list[str | None]] = []
    for li, name in enumerate(names):
        led = geometry.led(name)
        row: list[str | None] = []
        for ci, cam in enumerate(cams.tolist()):
            if asked is not None and not asked[li][ci]:
                row.append(None)
                continue
            reason = geometry.reason(led, cam)
            row.append(occlusion_reason(rig, state, name, cams[ci]) if reason is None else reason)
        out.append(row)
    return out


class _ExposureGeometry:
    """One state's occluders as Python floats; :meth:`reason` decides a pair or answers None where it is unsure."""

    def __init__(self, rig: Rig, state, normals: dict[str, np.ndarray]):
        self.rig, self.state, self.normals = rig, state, normals
        self.cos_half = float(np.cos(rig.led_emission_half_angle_rad))
        self.center = rig.eye_center_mm.tolist()
        self.r2 = rig.eye_radius_mm * rig.eye_radius_mm
        self.z_axis = state.T_rig_eye[:3, 2].tolist()  # the eye's z in the rig frame: (R.T @ x)[2] = R[:, 2] . x
        self.shafts = []
        for trocar, pose in state.instruments.items():
            spec = rig.instruments[pose.name]
            tip, hand = pose.shaft_mm(spec)
            own = tip - OWN_SHAFT_OFFSET_RADII * spec.radius_mm * pose.axis
            self.shafts.append((f"{trocar}_tip", tip.tolist(), own.tolist(), hand.tolist(), spec.radius_mm,
                                f"{trocar} shaft"))

    def led(self, name: str) -> tuple:
        """What every camera's test of LED ``name`` shares: its position, normal, offset from the eye's centre and
        its segment to each shaft (the shaft's direction d2, the LED's offset r from the shaft's start, d2.d2, d2.r)."""
        p = self.state.leds[name].tolist()
        normal = None
        if name in EQUATOR_LEDS:
            n = self.normals.get(name)
            normal = (led_normal(self.rig, name, self.state.T_rig_eye) if n is None else n).tolist()
        m = [p[0] - self.center[0], p[1] - self.center[1], p[2] - self.center[2]]
        shafts = []
        for own_name, tip, own, hand, radius, why in self.shafts:
            q0 = own if own_name == name else tip
            d2 = [hand[0] - q0[0], hand[1] - q0[1], hand[2] - q0[2]]
            r = [p[0] - q0[0], p[1] - q0[1], p[2] - q0[2]]
            shafts.append((d2, r, _dot(d2, d2), _dot(d2, r), radius, why))
        return p, normal, m, _dot(m, m) - self.r2, shafts

    def reason(self, led: tuple, cam: list[float]) -> str | None:
        """The reason for LED ``led`` (from :meth:`led`) and the camera at ``cam``, or None where unsure."""
        eps = DECISION_MARGIN_MM
        p, normal, m, mm_r2, shafts = led
        v = [cam[0] - p[0], cam[1] - p[1], cam[2] - p[2]]
        vv = _dot(v, v)
        if not vv > 1e-18:
            return None
        length = math.sqrt(vv)
        if normal is not None:
            g = _dot(normal, v) - self.cos_half * length
            if not abs(g) > eps:
                return None
            if g < 0.0:
                return "emission cone"
        u = [v[0] / length, v[1] / length, v[2] / length]
        b = _dot(m, u)
        disc = b * b - mm_r2
        if not abs(disc) > eps:
            return None
        if disc > 0.0:
            root, unsure = math.sqrt(disc), False
            for s in (-b - root, -b + root):
                if not (abs(s - SURFACE_CLEARANCE_MM) > eps and abs(s - length) > eps):
                    unsure = True
                elif SURFACE_CLEARANCE_MM < s < length:
                    z = _dot([m[0] + s * u[0], m[1] + s * u[1], m[2] + s * u[2]], self.z_axis)
                    if z > eps:
                        return "upper shell"
                    unsure |= not z < -eps
            if unsure:
                return None
        for d2, r, e, f, radius, why in shafts:  # closest points of p + s v and q0 + t d2, s and t in [0, 1]
            c, bb = _dot(v, r), _dot(v, d2)
            denom = vv * e - bb * bb
            if not (e > 1e-18 and denom > PARALLEL_SIN2 * vv * e):
                return None
            s = min(max((bb * f - c * e) / denom, 0.0), 1.0)
            t = (bb * s + f) / e
            if t < 0.0:
                s, t = min(max(-c / vv, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((bb - c) / vv, 0.0), 1.0), 1.0
            gap = [r[0] + s * v[0] - t * d2[0], r[1] + s * v[1] - t * d2[1], r[2] + s * v[2] - t * d2[2]]
            dist = math.sqrt(_dot(gap, gap))
            if not abs(dist - radius) > eps:
                return None
            if dist < radius:
                return why
        return "visible"


def _dot(a: list[float], b: list[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
