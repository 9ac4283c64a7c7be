"""The occlusion test once an exposure (mechanical.occlusion.occlusion_reasons) and the virtual cameras built on it:
the same reasons as the per-pair test and as the geometry written out here from the definitions, and the same frames,
bit for bit, as the straightforward per-camera, per-LED loop, over random states, the four maneuvers and states
placed on the thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from mechanical import occlusion
from mechanical.gimbal import GimbalState
from mechanical.instruments import PoseError
from mechanical.maneuvers import ManeuverSample, load_maneuver
from mechanical.rig import EQUATOR_LEDS
from mechanical.twin import VirtualRig, rig_state
from mechanical.virtual_cameras import SensorSpec, VirtualCameras

# ----------------------------------------------------------------------------------------- the reference, written out


def _point_segment(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    t = np.clip((x - a) @ d / (d @ d), 0.0, 1.0)
    return float(np.linalg.norm(x - (a + t * d)))


def _segments_distance(p0, p1, q0, q1) -> float:
    """The distance between two segments as the least of: the lines' common perpendicular where its feet fall inside
    both segments, and the four endpoint-to-segment distances (the minimum of a convex function over a square lies
    inside or on an edge)."""
    candidates = [_point_segment(p0, q0, q1), _point_segment(p1, q0, q1), _point_segment(q0, p0, p1),
                  _point_segment(q1, p0, p1)]
    d1, d2 = p1 - p0, q1 - q0
    n = np.cross(d1, d2)
    if n @ n > 1e-12 * (d1 @ d1) * (d2 @ d2):
        st = np.linalg.solve(np.array([[d1 @ d1, -(d1 @ d2)], [d1 @ d2, -(d2 @ d2)]]),
                             np.array([(q0 - p0) @ d1, (q0 - p0) @ d2]))
        if 0.0 <= st[0] <= 1.0 and 0.0 <= st[1] <= 1.0:
            candidates.append(float(np.linalg.norm((p0 + st[0] * d1) - (q0 + st[1] * d2))))
    return min(candidates)


def _reference_reason(rig, state, name: str, camera: np.ndarray) -> str:
    """DESIGN.md's opaque rig: an equator LED emits into a cone of ``led_emission_half_angle_rad`` about its normal
    (outward, ``led_tilt_rad`` below the eye's equator); the shell is opaque above the eye's equator (a crossing
    further than the clearance from the LED, before the camera); a shaft is a capsule of its radius from its tip
    ``length_mm`` back along its axis, a tip's own shaft counted from two radii behind the tip."""
    p = state.leds[name]
    R = state.T_rig_eye[:3, :3]
    if name in EQUATOR_LEDS:
        radial = (rig.leds[name] - rig.eye_center_mm) / np.linalg.norm(rig.leds[name] - rig.eye_center_mm)
        normal = R @ (np.cos(rig.led_tilt_rad) * radial - np.sin(rig.led_tilt_rad) * np.array([0.0, 0.0, 1.0]))
        v = camera - p
        angle = np.arccos(np.clip(normal @ v / np.linalg.norm(v), -1.0, 1.0))
        if angle > rig.led_emission_half_angle_rad:
            return "emission cone"
    # |p + t (camera - p) - centre|^2 = r^2, t in [0, 1]
    d, o = camera - p, p - rig.eye_center_mm
    for t in np.roots([d @ d, 2 * (o @ d), o @ o - rig.eye_radius_mm**2]):
        if abs(t.imag) > 0 or not 0.0 <= t.real <= 1.0:
            continue
        x = p + t.real * d
        if np.linalg.norm(x - p) > occlusion.SURFACE_CLEARANCE_MM and (R.T @ (x - rig.eye_center_mm))[2] > 0:
            return "upper shell"
    for trocar, pose in state.instruments.items():
        spec = rig.instruments[pose.name]
        start = pose.tip_mm - (2.0 * spec.radius_mm if name == f"{trocar}_tip" else 0.0) * pose.axis
        if _segments_distance(p, camera, start, pose.tip_mm - spec.length_mm * pose.axis) < spec.radius_mm:
            return f"{trocar} shaft"
    return "visible"


def _reference_observe(cams: VirtualCameras, state, frame: int, t: float, images: bool):
    """The virtual cameras' loop as their docstrings define it: per camera its own generator, per LED in order the
    first reason that hides it, the LEDs' spots, the spurious ones, the image, the centroid view in raster order."""
    s = cams.sensor
    out = []
    for i in range(len(cams.rig.cameras)):
        rng = np.random.default_rng([cams.seed, i, frame])
        w, h = cams.sizes[i]
        seen, reason = [], {}
        for name, p in state.leds.items():
            q, depth = cams.project(i, p[None, :])
            if depth[0] <= 0:
                reason[name] = "behind camera"
            elif not (0.0 <= q[0, 0] <= w - 1 and 0.0 <= q[0, 1] <= h - 1):
                reason[name] = "outside image"
            else:
                reason[name] = occlusion.occlusion_reason(cams.rig, state, name, cams.centers_mm[i])
                if reason[name] == "visible":
                    seen.append((name, q[0], cams.led_flux_e(i, name, p, state)))
        for _ in range(rng.poisson(s.spurious_per_frame) if s.spurious_per_frame > 0 else 0):
            seen.append(("spurious", rng.uniform([0.0, 0.0], [w - 1.0, h - 1.0]),
                         float(rng.exponential(s.spurious_flux_e)) + 1000.0))
        image = cams.synthesise_image(i, [(q, f) for _, q, f in seen], rng) if images else None
        rows = []
        for name, q, flux in seen:
            uv = q + rng.normal(0.0, s.centroid_sigma_px(flux), size=2)
            counts = (flux + rng.normal(0.0, np.sqrt(flux))) / s.gain_e_per_count
            peak, thr = flux / (2 * np.pi * s.psf_sigma_px**2), s.detect_sigma * s.pixel_noise_e
            area = 2 * np.pi * s.psf_sigma_px**2 * np.log(peak / thr) if peak > thr else 1.0
            rows.append(([uv[0], uv[1], counts, max(round(area), 1)], name))
        rows.sort(key=lambda r: (r[0][1], r[0][0]))
        out.append((reason, np.array([r for r, _ in rows]).reshape(-1, 4), [n for _, n in rows], image,
                    {n: q for n, q, _ in seen if n != "spurious"}))
    return out


# --------------------------------------------------------------------------------------------------------- the states


def _state(rig, light_tip_eye, tool_tip_eye, eye_rad=(0.0, 0.0, 0.0), tool: str = "forceps"):
    eye_rad = np.asarray(eye_rad, float)
    vrig = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm))
    sample = ManeuverSample(0.0, eye_rad, np.zeros(3), np.asarray(light_tip_eye, float),
                            np.asarray(tool_tip_eye, float), 0.5)
    return rig_state(rig, vrig.eye, 0.0, GimbalState(eye_rad, np.zeros(3)), sample, tool)


def _random_states(rig, n: int, seed: int):
    """Tips anywhere inside the eye (below and above its equator), the eye turned within its stops."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        tips = rng.uniform(-1.0, 1.0, size=(2, 3)) * rig.eye_radius_mm * 0.92
        if np.any(np.linalg.norm(tips, axis=1) > rig.eye_radius_mm * 0.92):
            continue
        eye = rng.uniform(-1.0, 1.0, 3) * rig.gimbal.limits_rad * 0.9
        try:
            out.append(_state(rig, tips[0], tips[1], eye, tool=rng.choice(["forceps", "vitrector"])))
        except PoseError:  # a tip its trocar cannot reach (deeper than the shaft): draw again
            continue
    return out


def _all_reasons(rig, state, cams):
    names = list(state.leds)
    return names, [[occlusion.occlusion_reason(rig, state, n, c) for c in cams.centers_mm] for n in names]


def test_reasons_equal_the_per_pair_test_and_the_geometry_over_random_states(rig):
    cams = VirtualCameras(rig)
    seen = set()
    for state in _random_states(rig, 400, seed=21):
        names, per_pair = _all_reasons(rig, state, cams)
        assert occlusion.occlusion_reasons(rig, state, names, np.array(cams.centers_mm)) == per_pair
        reference = [[_reference_reason(rig, state, n, c) for c in cams.centers_mm] for n in names]
        assert reference == per_pair
        seen |= {r for row in per_pair for r in row}
    # every reason came up, so each test was exercised both ways
    assert seen == {"visible", "emission cone", "upper shell", "light shaft", "tool shaft"}, seen


def _threshold(f, lo: float, hi: float) -> float:
    """Bisect a parameter where the per-pair reason ``f(x)`` changes between ``lo`` and ``hi``, to a few ulps."""
    a, b = f(lo), f(hi)
    assert a != b, (lo, hi, a)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if f(mid) == a:
            lo = mid
        else:
            hi = mid
    return lo


def _on_thresholds(rig, cams):
    """States within a few ulps to 1e-5 mm of each test's threshold: a shaft grazing a sight line, an LED on its
    cone's edge, a sight line crossing the shell at its equator; each (state, LED, camera, near) with ``near`` where
    the offset moves the compared quantity by well under ``DECISION_MARGIN_MM``."""
    centers = cams.centers_mm
    cases = []
    # the light shaft grazing the tool tip's sight line to camera 1
    tool_tip = np.array([1.0, -1.0, -8.0])
    line = (centers[1] - tool_tip) / np.linalg.norm(centers[1] - tool_tip)
    side = np.cross(line, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)

    def shaft(x):
        return _state(rig, tool_tip + 2.0 * line + x * side, tool_tip)

    x0 = _threshold(lambda x: occlusion.occlusion_reason(rig, shaft(x), "tool_tip", centers[1]), 0.0, 1.5)
    cases += [(shaft(x0 + dx), "tool_tip", 1, abs(dx) < 1e-7) for dx in (-1e-5, -1e-8, -1e-13, 0.0, 1e-13, 1e-8, 1e-5)]

    # eye_a's cone edge for camera 0, by rolling the eye
    def cone(roll):
        return _state(rig, [-3.0, 2.0, -6.0], [2.0, 0.0, -8.0], eye_rad=(roll, 0.0, 0.0))

    r0 = _threshold(lambda r: occlusion.occlusion_reason(rig, cone(r), "eye_a", centers[0]), 0.0, -0.35)
    cases += [(cone(r0 + dr), "eye_a", 0, abs(dr) < 1e-9) for dr in (-1e-6, -1e-10, -1e-15, 0.0, 1e-15, 1e-10, 1e-6)]

    # the tool tip's sight line to camera 2 leaving through the shell at the eye's equator
    def shell(z):
        return _state(rig, [-3.0, 2.0, -6.0], [-11.5, 0.0, z])

    flips = [c for c in range(3) if occlusion.occlusion_reason(rig, shell(-1.0), "tool_tip", centers[c])
             != occlusion.occlusion_reason(rig, shell(3.0), "tool_tip", centers[c])]
    assert flips, "no camera's view of the tool tip changes between z = -1 and 3 mm"
    z0 = _threshold(lambda z: occlusion.occlusion_reason(rig, shell(z), "tool_tip", centers[flips[0]]), -1.0, 3.0)
    cases += [(shell(z0 + dz), "tool_tip", flips[0], abs(dz) < 1e-8)
              for dz in (-1e-5, -1e-9, -1e-14, 0.0, 1e-14, 1e-9, 1e-5)]
    return cases


def test_reasons_on_the_thresholds_are_the_per_pair_tests(rig, monkeypatch):
    cams = VirtualCameras(rig)
    cases = _on_thresholds(rig, cams)
    asked = []
    per_pair = occlusion.occlusion_reason

    def counted(rig_, state, name, camera_mm):
        asked.append(name)
        return per_pair(rig_, state, name, camera_mm)

    flipped = {}
    for series, (state, led, camera, near) in enumerate(cases):
        names, expected = _all_reasons(rig, state, cams)
        monkeypatch.setattr(occlusion, "occlusion_reason", counted)
        asked.clear()
        got = occlusion.occlusion_reasons(rig, state, names, np.array(cams.centers_mm))
        monkeypatch.setattr(occlusion, "occlusion_reason", per_pair)
        assert got == expected, (led, camera)
        flipped.setdefault(series // 7, set()).add(expected[names.index(led)][camera])
        # within the margin of its threshold the pair is the per-pair test's to decide
        assert led in asked or not near, (led, camera)
    # each series straddles its threshold
    assert all(len(v) == 2 for v in flipped.values()), flipped


def _assert_same_frames(cams, state, k: int, images: bool) -> set[str]:
    new = cams.observe(state, k, state.t, images=images)
    reasons = set()
    for frame, (reason, spots, labels, image, truth_q) in zip(new, _reference_observe(cams, state, k, state.t, images),
                                                              strict=True):
        assert frame.reason == reason
        assert frame.truth_labels == labels
        assert frame.spots.tobytes() == spots.tobytes()
        assert frame.truth_q.keys() == truth_q.keys()
        assert all(frame.truth_q[x].tobytes() == truth_q[x].tobytes() for x in truth_q)
        assert (frame.image is None) == (image is None)
        if image is not None:
            assert frame.image.tobytes() == image.tobytes()
        reasons |= set(reason.values())
    return reasons


@pytest.mark.parametrize("maneuver", ["peel", "brisk", "core_vitrectomy", "retinopexy"])
def test_frames_bit_identical_to_the_per_pair_loop(rig, maneuver):
    cams = VirtualCameras(rig, SensorSpec(spurious_per_frame=1.5), seed=17)
    vrig = VirtualRig(rig, load_maneuver(maneuver, rig.eye_radius_mm, seed=4))
    dt = min(vrig.maneuver.duration_s / 41, 0.05)
    for k in range(40):
        state = vrig.step(dt)
        assert "visible" in _assert_same_frames(cams, state, k, images=k % 20 == 0)


def test_frames_bit_identical_with_leds_hidden_every_way(rig):
    cams = VirtualCameras(rig, SensorSpec(spurious_per_frame=0.5), seed=3)
    reasons = set()
    for k, state in enumerate(_random_states(rig, 120, seed=5)):
        reasons |= _assert_same_frames(cams, state, 1000 + k, images=k % 30 == 0)
    assert {"visible", "emission cone", "upper shell", "light shaft", "tool shaft"} <= reasons, reasons
