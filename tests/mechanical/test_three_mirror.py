"""The Goldmann three-mirror lens's geometry against plane-mirror optics worked out here, independently: each
mirror's inclination and meridian, the laser's path through each mirror to the retina sphere (reflection law and a
quadratic), the mirror image inverted along its meridian (ray traced by Fermat's principle), off the lens and
through the iris, the stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mechanical.three_mirror import (
    LATITUDE_STOP_RAD,
    MIRRORS,
    EyeFront,
    LensError,
    LensGeometry,
    LensPose,
    retina_hit,
)

POSES = [LensPose(), LensPose(0.2, 0.7, -1.1), LensPose(LATITUDE_STOP_RAD, -2.5, 2.9), LensPose(0.05, 3.0, 0.4)]


def _R_expected(pose: LensPose) -> np.ndarray:
    """The lens's rotation built another way: its axis tilted by the latitude about the horizontal line at
    longitude + 90 degrees, after the spin about z."""
    lon, lat, spin = pose.longitude_rad, pose.latitude_rad, pose.spin_rad
    hinge = np.array([-math.sin(lon), math.cos(lon), 0.0])
    return (Rotation.from_rotvec(lat * hinge) * Rotation.from_rotvec([0.0, 0.0, spin])).as_matrix()


def _plane(geom: LensGeometry, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A mirror's plane from three corners of its outline, normal facing the lens axis's side (the slit lamp)."""
    c = geom.outline(name)
    n = np.cross(c[1] - c[0], c[2] - c[0])
    n /= np.linalg.norm(n)
    if np.dot(n, geom.axis) < 0:
        n = -n
    return c.mean(axis=0), n


def _sphere(o, d, center, radius):
    """The far root of |o + t d - center| = radius (d unit), solved as a quadratic."""
    oc = o - center
    b, c = np.dot(oc, d), np.dot(oc, oc) - radius**2
    return o + (-b + math.sqrt(b * b - c)) * d


@pytest.mark.parametrize("pose", POSES)
def test_mirror_inclinations_and_meridians(pose):
    geom = LensGeometry(pose=pose)
    np.testing.assert_allclose(geom.pose.R_eye_lens, _R_expected(pose), atol=1e-12)
    meridians = []
    for spec in MIRRORS:
        _, n = _plane(geom, spec.name)
        # The angle between the mirror and the front face (whose normal is the lens axis).
        assert math.degrees(math.acos(np.dot(n, geom.axis))) == pytest.approx(spec.inclination_deg, abs=1e-9)
        m = geom.meridian(spec.name)
        assert abs(np.dot(m, geom.axis)) < 1e-12
        meridians.append(m)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        assert math.degrees(math.acos(np.clip(np.dot(meridians[a], meridians[b]), -1, 1))) == pytest.approx(120.0)
    assert [m.inclination_deg for m in MIRRORS] == [73.0, 67.0, 59.0]


@pytest.mark.parametrize("name", [m.name for m in MIRRORS])
def test_axial_ray_turns_by_twice_the_inclination(name):
    geom = LensGeometry()
    c, _ = _plane(geom, name)
    tr = geom.trace(c + np.array([0.0, 0.0, 40.0]), [0.0, 0.0, -1.0])
    assert tr.view == name and tr.reason is None
    beta = next(m.inclination_deg for m in MIRRORS if m.name == name)
    angle = math.degrees(math.acos(-tr.direction[2]))  # from the way it came in (-z)
    assert angle == pytest.approx(180.0 - 2 * beta, abs=1e-9)
    # Placed so that it crosses the iris plane at the pupil's centre.
    at_iris = tr.points[-2]
    assert at_iris[2] == pytest.approx(geom.front.iris_z_mm)
    assert math.hypot(at_iris[0], at_iris[1]) < 1e-9


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("name", [m.name for m in MIRRORS])
def test_laser_through_each_mirror_lands_where_reflection_says(pose, name):
    geom = LensGeometry(pose=pose, center_mm=np.array([0.4, -0.3, 0.2]))
    c, n = _plane(geom, name)
    rng = np.random.default_rng(7)
    corners = geom.outline(name)
    landed = 0
    for _ in range(12):
        w = rng.dirichlet(np.ones(4)) * 0.8 + 0.05  # a point well inside the outline
        p_m = (w[:, None] * corners).sum(0) / w.sum()
        d = -geom.axis + rng.normal(0.0, 0.03, 3)
        d /= np.linalg.norm(d)
        o = p_m - 45.0 * d
        tr = geom.trace(o, d)
        assert tr.view == name
        np.testing.assert_allclose(tr.mirror_point_mm, p_m, atol=1e-9)
        r = d - 2 * np.dot(d, n) * n  # the reflection law
        np.testing.assert_allclose(tr.direction, r, atol=1e-12)
        # Through the pupil (or stopped by the iris where its crossing says so), then to the sphere.
        rel = p_m - geom.center_mm
        t_iris = (geom.front.iris_z_mm - rel[2]) / r[2]
        at_iris = rel + t_iris * r
        if math.hypot(at_iris[0], at_iris[1]) > geom.front.pupil_radius_mm:
            assert tr.reason == "iris" and tr.retina_mm is None
            continue
        expected = _sphere(p_m, r, geom.center_mm, geom.front.radius_mm)
        assert tr.reason is None
        np.testing.assert_allclose(tr.retina_mm, expected, atol=1e-9)
        assert tr.path_mm == pytest.approx(np.linalg.norm(p_m - o) + np.linalg.norm(expected - p_m), abs=1e-9)
        landed += 1
    assert landed >= 6


def test_mirrors_show_the_fundus_opposite_them_further_out_the_flatter_they_are():
    geom = LensGeometry()
    polar = {}
    for spec in MIRRORS:
        c, _ = _plane(geom, spec.name)
        tr = geom.trace(c + np.array([0.0, 0.0, 40.0]), [0.0, 0.0, -1.0])
        q = tr.retina_mm
        polar[spec.name] = math.degrees(math.acos(-q[2] / np.linalg.norm(q)))
        assert np.dot(q[:2], geom.meridian(spec.name)[:2]) < 0  # opposite the mirror
    # The 73-degree mirror short of the equator, the 67 about it, the 59 past it towards the ora serrata.
    assert 45 < polar["mirror_1"] < 75 < polar["mirror_2"] < 95 < polar["mirror_3"] < 115


def _project(T_eye_cam: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = T_eye_cam[:3, :3].T @ (p - T_eye_cam[:3, 3])
    return q[:2] / q[2]


def _look_down(center: np.ndarray, height: float, roll: float) -> np.ndarray:
    """A camera (x right, y down, z forward) above ``center`` looking down -z, turned by ``roll``."""
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]) @ Rotation.from_rotvec([0, 0, roll]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center + np.array([0.0, 0.0, height])
    return T


@pytest.mark.parametrize("pose", POSES[:3])
@pytest.mark.parametrize("name", [m.name for m in MIRRORS])
def test_mirror_image_is_the_virtual_view_inverted_along_the_meridian(pose, name):
    geom = LensGeometry(pose=pose)
    cam = _look_down(geom.origin_mm, 80.0, 0.3)
    view = geom.mirror_view(name, cam)
    assert np.linalg.det(view.T_eye_virtual_raw[:3, :3]) == pytest.approx(-1.0)
    Rv = view.T_eye_virtual[:3, :3]
    np.testing.assert_allclose(Rv.T @ Rv, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rv) == pytest.approx(1.0)
    c, n = _plane(geom, name)
    eye_c = cam[:3, 3]
    m = view.meridian_image
    # Retina points the mirror shows: where beams through the mirror land.
    corners = geom.outline(name)
    pts = []
    for w in np.random.default_rng(3).dirichlet(np.ones(4), 30):
        tr = geom.trace((w[:, None] * corners).sum(0) + 40.0 * geom.axis, -geom.axis)
        if tr.retina_mm is not None:
            pts.append(tr.retina_mm)
    assert len(pts) >= 10
    for q in pts:
        # Fermat: the point of the mirror that sends q's light to the camera, found by minimising the path length.
        v = q - 2 * np.dot(q - c, n) * n  # q's image, only to start the search
        x = eye_c + (v - eye_c) * (np.dot(c - eye_c, n) / np.dot(v - eye_c, n))
        for _ in range(50):  # Newton on the path length over the plane
            g = (x - eye_c) / np.linalg.norm(x - eye_c) + (x - q) / np.linalg.norm(x - q)
            g -= np.dot(g, n) * n
            x = x - 0.5 * g
        seen = _project(cam, x)
        virtual = _project(view.T_eye_virtual, q)
        flipped = virtual - 2 * np.dot(virtual, m) * m
        np.testing.assert_allclose(seen, flipped, atol=1e-6)
    # Along the meridian the order is reversed against the virtual (upright) view; across it, kept.
    a, b = np.array(pts[0]), np.array(pts[1])
    for p, q in ((a, b), (b, a)):
        d_seen = _project(cam, geom.reflection(name)[:3, :3] @ q + geom.reflection(name)[:3, 3]) - \
            _project(cam, geom.reflection(name)[:3, :3] @ p + geom.reflection(name)[:3, 3])
        d_virtual = _project(view.T_eye_virtual, q) - _project(view.T_eye_virtual, p)
        along_s, along_v = np.dot(d_seen, m), np.dot(d_virtual, m)
        across = np.array([-m[1], m[0]])
        assert along_s == pytest.approx(-along_v, abs=1e-9)
        assert np.dot(d_seen, across) == pytest.approx(np.dot(d_virtual, across), abs=1e-9)


def test_off_the_lens_and_through_the_iris_reach_nothing():
    geom = LensGeometry()
    down = np.array([0.0, 0.0, -1.0])
    off = geom.trace([geom.front_radius_mm + 0.5, 0.0, 60.0], down)
    assert (off.view, off.reason, off.retina_mm) == ("none", "off_lens", None)
    up = geom.trace([0.0, 0.0, 60.0], [0.0, 0.0, 1.0])
    assert up.reason == "off_lens"
    iris = geom.trace([geom.front.pupil_radius_mm + 0.3, 0.0, 60.0], down)
    assert (iris.view, iris.reason, iris.retina_mm) == ("central", "iris", None)
    # Between mirrors, outside the contact surface's zone: the lens's opaque wall.
    gap = geom.trace([0.0, -7.0, 60.0], down)  # meridian 270: no mirror there
    assert gap.reason == "off_lens"
    central = geom.trace([1.0, 2.0, 60.0], down)
    assert central.view == "central" and central.reason is None
    np.testing.assert_allclose(central.retina_mm, [1.0, 2.0, -math.sqrt(144 - 5)])


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"latitude_rad": LATITUDE_STOP_RAD + 0.01}, "latitude_rad"),
    ({"latitude_rad": -0.01}, "latitude_rad"),
    ({"longitude_rad": 3.2}, "longitude_rad"),
    ({"spin_rad": -4.0}, "spin_rad"),
    ({"spin_rad": float("nan")}, "spin_rad"),
])
def test_a_lens_past_its_stops_is_refused(kwargs, words):
    with pytest.raises(LensError, match=words) as e:
        LensPose(**kwargs)
    assert "rad" in str(e.value) and "\n" not in str(e.value)


def test_bad_rays_and_names():
    geom = LensGeometry()
    with pytest.raises(LensError, match="finite"):
        geom.trace([0, 0, np.nan], [0, 0, -1])
    with pytest.raises(LensError, match="finite"):
        geom.trace([0, 0, 30], [0, 0, 0])
    with pytest.raises(LensError, match="mirror_9"):
        geom.reflection("mirror_9")


def test_eye_front_agrees_with_the_renderers_anatomy():
    """The renderer's eye clips the fundus at the lens's pupil: the same numbers, bit for bit, default and scaled."""
    from render.eye import EyeAnatomy

    pairs = [(EyeAnatomy(), EyeFront())] + [(EyeAnatomy.for_radius(r), EyeFront.for_radius(r))
                                           for r in (10.0, 12.0, 13.5, 11.7)]
    for a, f in pairs:
        assert (f.radius_mm, f.iris_z_mm, f.pupil_radius_mm) == (a.radius_mm, a.iris_z_mm, a.pupil_radius_mm)
    a = EyeAnatomy.for_radius(11.7)
    assert (a.pupil_radius_mm, a.iris_z_mm) == (4.0 * (11.7 / 12.0), 9.5 * (11.7 / 12.0))


def test_retina_hit_from_inside_and_outside():
    hit = retina_hit(np.zeros(3), np.array([0.0, 0.0, -1.0]), np.zeros(3), 12.0)
    np.testing.assert_allclose(hit[0], [0, 0, -12])
    assert retina_hit(np.array([0.0, 30.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.zeros(3), 12.0) is None
