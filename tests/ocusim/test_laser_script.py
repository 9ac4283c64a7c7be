"""The barrage's burn plan (ocusim.laser_script.barrage_ring, burn_width_mm), checked against spherical geometry."""

import math

import numpy as np
import pytest

from mechanical.slitlamp import SlitLampSettings
from ocusim.laser_exercise import sphere_point
from ocusim.laser_script import barrage_ring, burn_width_mm

CENTER = np.array([0.4, -0.3, 1.2])
R = 12.0


@pytest.mark.parametrize(("polar", "azimuth", "ring"), [(30.0, 40.0, 1.5), (0.0, 0.0, 1.0), (3.0, 200.0, 2.0),
                                                         (85.0, -60.0, 0.4)])
def test_a_ring_lies_on_the_sphere_a_fixed_arc_from_its_target_evenly_spaced(polar, azimuth, ring):
    """Every burn on the retina's sphere, ``ring`` mm of arc (great circle) from the target, the burns evenly spaced
    in angle about it; near the posterior pole (polar 0, 3: the other reference axis) as well as away from it."""
    width = 0.25
    target = sphere_point(polar, azimuth, R, CENTER)
    pts = barrage_ring(target, ring, width, CENTER, R)
    n = max(6, int(2 * math.pi * ring / (1.75 * width)))
    assert pts.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(pts - CENTER, axis=1), R, rtol=1e-12)
    u = (target - CENTER) / R
    arcs = R * np.arccos(np.clip((pts - CENTER) @ u / R, -1.0, 1.0))
    np.testing.assert_allclose(arcs, ring, rtol=1e-9)
    # the ring's own centre (on the target's ray) and the angle between neighbours about it: 2 pi / n each
    axis_point = CENTER + R * math.cos(ring / R) * u
    spokes = pts - axis_point
    spokes /= np.linalg.norm(spokes, axis=1)[:, None]
    cosines = np.sum(spokes * np.roll(spokes, -1, axis=0), axis=1)
    np.testing.assert_allclose(cosines, math.cos(2 * math.pi / n), atol=1e-9)


def test_a_ring_s_burns_are_three_quarters_of_a_width_apart_edge_to_edge_or_six_at_least():
    """Burns 1.75 widths apart centre to centre (at most, by n's rounding down) on a wide ring; six on a small one."""
    width = 0.3
    pts = barrage_ring(sphere_point(20.0, 10.0, R, CENTER), 2.0, width, CENTER, R)
    chord = np.linalg.norm(pts[1] - pts[0])
    n = len(pts)
    assert n == int(2 * math.pi * 2.0 / (1.75 * width))
    assert 1.75 * width <= chord * (1 + 1e-9) * (n + 1) / n
    assert chord <= 2 * math.pi * 2.0 / n  # a chord is shorter than its arc
    assert len(barrage_ring(sphere_point(20.0, 10.0, R, CENTER), 0.1, width, CENTER, R)) == 6


def test_a_burn_is_wider_with_power_and_never_narrower_than_its_spot():
    """The thermal model's whitened diameter grows with power; a burn too weak to whiten is the spot's width."""
    base = SlitLampSettings(laser_spot_um=200.0, laser_power_mw=300.0, laser_duration_ms=150.0)
    widths = [burn_width_mm(base.replace(laser_power_mw=p)) for p in (150.0, 300.0, 600.0, 1200.0)]
    assert all(b > a for a, b in zip(widths, widths[1:], strict=False)) and widths[0] > 0.2
    assert burn_width_mm(base.replace(laser_power_mw=50.0)) == 0.2
    assert burn_width_mm(base.replace(laser_power_mw=50.0, laser_duration_ms=10.0, laser_spot_um=500.0)) == 0.5
