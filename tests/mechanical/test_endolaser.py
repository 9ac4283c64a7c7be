"""The endolaser probe's description: the beam's aim against the analytic ray-sphere intersection (written here
independently, as the distance along the ray by the law of cosines), the spot's divergence, the console's ranges
named in one line, the rig's endolaser kind, and the retinopexy maneuver's geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mechanical.endolaser import EndolaserError, ProbeOptics, aim, check_laser
from mechanical.maneuvers import load_maneuver
from mechanical.rig import default_rig
from mechanical.twin import VirtualRig


def _law_of_cosines_hit(tip, axis, c, R):
    """The distance s from the tip along the unit axis to the sphere: |o + s d|^2 = R^2 with the angle between o
    and d (cos g) gives s = -|o| cos g + sqrt(R^2 - |o|^2 sin^2 g)."""
    o = tip - c
    d = axis / np.linalg.norm(axis)
    r = np.linalg.norm(o)
    cos_g = 0.0 if r == 0 else float(o @ d) / r
    return -r * cos_g + math.sqrt(R * R - r * r * (1 - cos_g * cos_g))


@pytest.mark.parametrize(("tip", "axis", "centre"), [
    ((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)),  # from the centre straight down: R
    ((1.0, -2.0, -9.5), (0.3, 0.2, -1.0), (0.0, 0.0, 0.0)),  # near the retina, oblique
    ((6.0, 3.5, 5.0), (-0.6, -0.35, -0.72), (0.0, 0.0, 0.0)),  # by the trocar, across the eye
    ((11.5, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, 0.0, 0.0)),  # grazing: the tip at the wall, along its tangent
    ((2.0, 1.0, 3.0), (0.1, -0.2, -1.0), (2.0, 1.0, 4.0)),  # an eye off the origin
])
def test_aim_meets_the_sphere_where_the_ray_does(tip, axis, centre):
    tip, axis, c = np.array(tip), np.array(axis), np.array(centre)
    a = aim(tip, axis, c, 12.0)
    s = _law_of_cosines_hit(tip, axis, c, 12.0)
    assert a.distance_mm == pytest.approx(s, abs=1e-9)
    np.testing.assert_allclose(a.point_mm, tip + s * axis / np.linalg.norm(axis), atol=1e-9)
    assert np.linalg.norm(a.point_mm - c) == pytest.approx(12.0, abs=1e-9)
    q = (a.point_mm - c) / 12.0
    assert a.polar_deg == pytest.approx(math.degrees(math.acos(-q[2])), abs=1e-9)


@pytest.mark.parametrize(("tip", "axis", "words"), [
    ((0.0, 0.0, 12.5), (0.0, 0.0, -1.0), "not inside the eye"),
    ((0.0, 0.0, 12.0), (0.0, 0.0, -1.0), "not inside the eye"),
    ((0.0, float("nan"), 0.0), (0.0, 0.0, -1.0), "must be finite"),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "non-zero"),
])
def test_aim_refuses_impossible_poses(tip, axis, words):
    with pytest.raises(EndolaserError, match=words):
        aim(np.array(tip), np.array(axis), np.zeros(3), 12.0)


def test_the_spot_grows_linearly_with_distance_by_the_fibres_divergence():
    o = ProbeOptics()
    # NA 0.22 in saline (n = 1.336): the half-angle's sine is 0.22 / 1.336
    half = math.asin(0.22 / 1.336)
    assert math.degrees(half) == pytest.approx(9.48, abs=0.01)
    assert o.spot_um(0.0) == 200.0
    for d in (0.5, 1.0, 3.0, 8.0):
        assert o.spot_um(d) == pytest.approx(200.0 + 2 * d * 1000 * math.tan(half), rel=1e-12)
    assert ProbeOptics(numerical_aperture=0.1).spot_um(3.0) < o.spot_um(3.0)


@pytest.mark.parametrize(("power", "duration", "words"), [
    (40.0, 100.0, "laser_power_mw = 40.0: the endolaser fires 50-2000 mW"),
    (2500.0, 100.0, "laser_power_mw = 2500.0: the endolaser fires 50-2000 mW"),
    (float("nan"), 100.0, "laser_power_mw = nan"),
    (200.0, 5.0, "laser_duration_ms = 5.0: the endolaser fires 10-3000 ms"),
    (200.0, 4000.0, "laser_duration_ms = 4000.0: the endolaser fires 10-3000 ms"),
    (True, 100.0, "laser_power_mw = True"),
])
def test_settings_out_of_the_consoles_range_are_named(power, duration, words):
    with pytest.raises(EndolaserError, match="^console: " + words.replace("(", r"\(")):
        check_laser(power, duration, "console:")


def test_the_console_takes_its_whole_range():
    for p, d in ((50.0, 10.0), (2000.0, 3000.0), (350, 150)):
        check_laser(p, d)


def test_the_rig_has_an_endolaser_that_the_tool_trocar_takes():
    rig = default_rig()
    assert rig.instruments["endolaser"].kind == "endolaser"
    assert rig.mount == {"light": "light_pipe", "tool": "forceps"}  # the default mount is unchanged


def test_the_retinopexy_maneuver_aims_each_burn_along_the_shaft_from_its_trocar():
    rig = default_rig()
    m = load_maneuver("retinopexy", rig.eye_radius_mm)
    assert m.tool == "endolaser" and m.endolaser["enabled"]
    VirtualRig(rig, m).validate(1e-3)  # inside the eye, within the shaft's length, all the way
    trocar = np.asarray(rig.trocars["tool"], float)
    presses = [t for t, v in m.endolaser_controls if v.get("laser_fire")]
    assert len(presses) == len(m.burn_points_mm) == 8
    for t, p in zip(presses, m.burn_points_mm, strict=True):
        kf = min(m.keyframes, key=lambda k: abs(k.t - t) if k.t <= t else math.inf)  # the hold before the press
        tip = kf.tool_tip_mm
        a = aim(tip, tip - trocar, np.zeros(3), rig.eye_radius_mm)
        # the rig file's trocar is rounded to 1e-6 mm; the maneuver places it exactly
        np.testing.assert_allclose(a.point_mm, p, atol=1e-5)
        assert a.distance_mm == pytest.approx(1.5, abs=1e-5)
