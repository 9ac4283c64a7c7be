"""The slit-lamp view (render/slitlamp.py): marks painted on the retina seen through a mirror where the camera
reflected in the mirror's plane projects them, mirrored (handedness reversed, the side across the meridian kept);
a burn painted into the retina texture at its projected place, following the eye; the mirror's image clipped to its
outline and the lens front; the depth of each view along its folded path; the aiming beam; the depth of field on a
rendered slit's edge.

References are independent of the renderer: rays and reflections worked out here (a point reflected in a plane,
projected by the lamp's pinhole; a pixel's ray reflected and met with the retina's sphere), polygons tested with
OpenCV's ``pointPolygonTest``, the uniform disc's edge width for the blur.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import ncx2

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from render.dof import ThinLens, box_coc_px  # noqa: E402
from render.errors import SceneError  # noqa: E402
from render.eye import EyeAnatomy, map_polar_rad, retina_mesh  # noqa: E402
from render.slit import SlitBeam  # noqa: E402
from render.slitlamp import (  # noqa: E402
    AimBeam,
    Mirror,
    SlitLampRenderer,
    SlitLampSettings,
    circle_outline,
    clip_polygon,
    lamp_camera,
    lens_views,
)

W, H = 320, 240
TEX = 1024
R_EYE = 12.0
CAM_Z = 70.0
CENTRAL_LENS = circle_outline((0.0, 0.0, 12.5), 5.0)
WIDE = SlitBeam(4 * W, 4 * H, 0.0, ((W - 1) / 2, (H - 1) / 2), 1.0, 1.0, (1.0, 1.0, 1.0))


def _mirror(name="m73", az_deg=90.0, incl_deg=73.0, r0=6.0, z0=13.0, length=9.0, w0=5.0, w1=7.0) -> Mirror:
    """A Goldmann-like mirror on the lens wall at meridian ``az_deg``: its foot ``r0`` from the axis at height
    ``z0``, rising outwards at ``incl_deg`` to the front plane, its reflecting side towards the axis."""
    a, b = math.radians(az_deg), math.radians(incl_deg)
    radial = np.array([math.cos(a), math.sin(a), 0.0])
    tang = np.array([-math.sin(a), math.cos(a), 0.0])
    up = math.cos(b) * radial + math.sin(b) * np.array([0.0, 0.0, 1.0])
    n = -math.sin(b) * radial + math.cos(b) * np.array([0.0, 0.0, 1.0])
    p0 = r0 * radial + np.array([0.0, 0.0, z0])
    p1 = p0 + length * up
    outline = np.array([p0 - w0 / 2 * tang, p0 + w0 / 2 * tang, p1 + w1 / 2 * tang, p1 - w1 / 2 * tang])
    return Mirror(name, p0, n, outline)


@pytest.fixture(scope="module")
def lamp():
    with SlitLampRenderer(settings=SlitLampSettings(W, H, texture_px=TEX, dof_method="box")) as r:
        yield r


@pytest.fixture()
def clean(lamp):
    """The retina's texels and the eye's pose put back after the test."""
    before = lamp.retina.read((0, 0, TEX, TEX))
    yield lamp
    lamp.retina.write((0, 0, TEX, TEX), before)
    lamp.set_eye(np.eye(3))


def _camera():
    return lamp_camera(W, H, (0.0, 0.0, CAM_Z), fov_deg=30.0)


def _texel_point(layer, p_eye: np.ndarray) -> tuple[tuple[int, int], np.ndarray]:
    """The texel nearest where ``p_eye`` lies in the map, and the retina point (eye frame) at that texel's centre
    (the azimuthal map inverted here: u, v -> rho, azimuth -> polar)."""
    x, y = np.round(layer.texel_of(p_eye)).astype(int)
    u, v = (x + 0.5) / TEX, 1.0 - (y + 0.5) / TEX
    rho = math.hypot(2 * u - 1, 2 * v - 1)
    phi = math.atan2(2 * v - 1, 2 * u - 1)
    th = float(map_polar_rad(np.array(rho)))
    return (int(x), int(y)), R_EYE * np.array([math.sin(th) * math.cos(phi), math.sin(th) * math.sin(phi),
                                                -math.cos(th)])


def _paint(layer, p_eye, rgb, half=3) -> np.ndarray:
    (x, y), p = _texel_point(layer, p_eye)
    layer.write((x - half, y - half, 2 * half + 1, 2 * half + 1), np.full((2 * half + 1, 2 * half + 1, 3), rgb,
                                                                           np.uint8))
    return p


def _blob(img: np.ndarray, rgb: tuple[int, int, int], mask: np.ndarray | None = None) -> np.ndarray:
    """Centroid (u, v) of the pixels close to ``rgb``."""
    d = np.abs(img.astype(int) - np.array(rgb)).max(axis=2)
    sel = d < 70
    if mask is not None:
        sel &= mask > 0.5
    ys, xs = np.nonzero(sel)
    assert len(xs) >= 3, f"no {rgb} blob"
    return np.array([xs.mean(), ys.mean()])


def _sphere_far_hit(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    d = d / np.linalg.norm(d)
    b = o @ d
    t = -b + math.sqrt(b * b - (o @ o - R_EYE ** 2))
    return o + t * d


def _mirror_ray_hit(cam, m: Mirror, q: np.ndarray) -> np.ndarray:
    """The retina point seen through mirror ``m`` at pixel ``q``: the pixel's ray reflected in the plane."""
    d_cam = np.array([(q[0] - cam.cx) / cam.fx, (q[1] - cam.cy) / cam.fy, 1.0])
    d = cam.T_rig_cam[:3, :3] @ d_cam
    o = cam.T_rig_cam[:3, 3]
    t = ((m.point_mm - o) @ m.normal) / (d @ m.normal)
    hit = o + t * d
    r = d - 2 * (d @ m.normal) * m.normal
    return _sphere_far_hit(hit, r)


def _signed_area(a, b, c) -> float:
    return 0.5 * float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def _tangents(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two tangent directions at retina point ``p`` with ``e1 x e2`` along the inward normal."""
    n_in = -p / np.linalg.norm(p)
    e1 = np.cross(n_in, [0.0, 0.0, 1.0]) if abs(n_in[2]) < 0.9 else np.cross(n_in, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n_in, e1)


def _on_sphere(p: np.ndarray) -> np.ndarray:
    return R_EYE * p / np.linalg.norm(p)


COLOURS = ((0, 0, 255), (0, 255, 255), (255, 0, 255))


def test_mirror_view_lands_where_the_reflected_camera_projects_and_is_mirrored(clean):
    lamp = clean
    cam, m = _camera(), _mirror()
    q_mirror = cam.project(m.outline_mm).mean(axis=0)
    p0 = _mirror_ray_hit(cam, m, q_mirror)
    assert p0[2] < 9.0  # on the retina, behind the iris
    e1, e2 = _tangents(p0)
    pts_m = [_paint(lamp.retina, _on_sphere(p0 + 1.5 * k), c, 6) for k, c in zip((0 * e1, e1, e2), COLOURS,
                                                                                   strict=True)]
    # The same triangle, same sense about the inward normal, near the posterior pole (seen directly).
    pc = _on_sphere(np.array([1.0, 0.5, -R_EYE]))
    f1, f2 = _tangents(pc)
    pts_c = [_paint(lamp.retina, _on_sphere(pc + 1.5 * k), c, 12) for k, c in zip((0 * f1, f1, f2), COLOURS,
                                                                                    strict=True)]
    # Two marks across the mirror's meridian (+y): the world's x.
    left = _paint(lamp.retina, _on_sphere(p0 - np.array([2.5, 0.0, 0.0])), (255, 255, 0), 5)
    right = _paint(lamp.retina, _on_sphere(p0 + np.array([2.5, 0.0, 0.0])), (255, 255, 255), 5)
    f = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS)
    mm, mc = f.masks["m73"], f.masks["central"]
    seen_m = [_blob(f.image, c, mm) for c in COLOURS]
    seen_c = [_blob(f.image, c, mc) for c in COLOURS]
    for p, q in zip(pts_m, seen_m, strict=True):
        expected = cam.project(m.reflect(p))
        assert np.linalg.norm(q - expected) < 1.5, (q, expected)
    for p, q in zip(pts_c, seen_c, strict=True):
        assert np.linalg.norm(q - cam.project(p)) < 1.5
    # Mirrored: the triangle's sense on the screen is reversed through the mirror, not in the central lens.
    a_m, a_c = _signed_area(*seen_m), _signed_area(*seen_c)
    assert abs(a_m) > 5 and abs(a_c) > 5
    assert np.sign(a_m) == -np.sign(a_c)
    # ... inverted along the meridian only: across it (the world's x) the sides are kept.
    ql, qr = _blob(f.image, (255, 255, 0), mm), _blob(f.image, (255, 255, 255), mm)
    assert qr[0] - ql[0] > 5
    assert np.linalg.norm(ql - cam.project(m.reflect(left))) < 1.5
    assert np.linalg.norm(qr - cam.project(m.reflect(right))) < 1.5


def test_burn_painted_in_the_texture_appears_at_its_place_and_follows_the_eye(clean):
    lamp = clean
    cam = _camera()
    a = math.radians(8.0)
    R = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    before = lamp.render(cam, WIDE, None, (), CENTRAL_LENS).image.astype(int)
    lamp.set_eye(R)
    before_turned = lamp.render(cam, WIDE, None, (), CENTRAL_LENS).image.astype(int)
    lamp.set_eye(np.eye(3))
    p = _paint(lamp.retina, _on_sphere(np.array([-1.0, 2.0, -R_EYE])), (255, 255, 255), 12)
    assert lamp.retina.dirty is not None
    for T, ref in ((np.eye(3), before), (R, before_turned)):
        lamp.set_eye(T)
        f = lamp.render(cam, WIDE, None, (), CENTRAL_LENS)
        assert lamp.retina.dirty is None  # the written part went up with the first frame
        changed = np.abs(f.image.astype(int) - ref).max(axis=2) > 40
        ys, xs = np.nonzero(changed)
        assert len(xs) > 10
        q = cam.project(T @ p)
        assert np.hypot(xs.mean() - q[0], ys.mean() - q[1]) < 1.0
        assert np.hypot(xs - q[0], ys - q[1]).max() < 8  # only there
    assert np.linalg.norm(cam.project(R @ p) - cam.project(p)) > 10


def test_mirror_clip_follows_its_outline_and_the_lens_front(lamp):
    import cv2

    cam, m = _camera(), _mirror()
    front = circle_outline((0.0, 0.0, 22.0), 8.0)  # cuts the mirror's outer end
    f = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS, front)
    poly_m = cam.project(m.outline_mm).astype(np.float32)
    poly_f = cam.project(front).astype(np.float32)
    poly_c = cam.project(CENTRAL_LENS).astype(np.float32)
    mirror_view = f.views["m73"]
    ys, xs = np.mgrid[0:H, 0:W]
    inside_m = np.zeros((H, W), bool)
    outside = np.zeros((H, W), bool)
    cut = 0
    for y, x in zip(ys.ravel()[::3], xs.ravel()[::3], strict=True):
        dm = cv2.pointPolygonTest(poly_m, (float(x), float(y)), True)
        df = cv2.pointPolygonTest(poly_f, (float(x), float(y)), True)
        dc = cv2.pointPolygonTest(poly_c, (float(x), float(y)), True)
        # (antialiased edges: a margin of 2.5 px either side)
        if dm > 2.5 and df > 2.5:
            inside_m[y, x] = True
        elif (dm < -2.5 or df < -2.5) and dc < -2.5:
            outside[y, x] = True
            cut += dm > 2.5  # inside the mirror, outside the lens front
    assert inside_m.sum() > 300 and cut > 30
    np.testing.assert_array_equal(f.image[inside_m], mirror_view[inside_m])
    assert f.image[outside].max() == 0
    # The clipped polygon is the intersection (Sutherland-Hodgman), against the polygon tests above.
    clipped = clip_polygon(poly_m, poly_f).astype(np.float32)
    for x, y in np.random.default_rng(0).uniform([0, 0], [W, H], (400, 2)):
        inside_both = min(cv2.pointPolygonTest(poly_m, (x, y), True), cv2.pointPolygonTest(poly_f, (x, y), True))
        d = cv2.pointPolygonTest(clipped, (float(x), float(y)), True)
        if abs(inside_both) > 0.01:
            assert (d > 0) == (inside_both > 0)


def test_depth_is_along_each_views_folded_path(lamp):
    cam, m = _camera(), _mirror()
    f = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS)
    c = (H // 2, W // 2)
    q = np.array([c[1], c[0]], float)
    p = _sphere_far_hit(cam.T_rig_cam[:3, 3], cam.T_rig_cam[:3, :3] @ [(q[0] - cam.cx) / cam.fx,
                                                                      (q[1] - cam.cy) / cam.fy, 1.0])
    assert f.depth_mm[c] == pytest.approx(cam.depth_mm(p), abs=0.05)
    qm = np.round(cam.project(m.outline_mm).mean(axis=0)).astype(int)
    pm = _mirror_ray_hit(cam, m, qm.astype(float))
    assert f.depth_mm[qm[1], qm[0]] == pytest.approx(cam.depth_mm(m.reflect(pm)), abs=0.1)
    # A narrow slit off the centre draws only its part of the frame: the same pixels, the same depths.
    for centre in ((qm[0] + 7.0, qm[1] - 3.0), (W / 2 - 40.0, H / 2 + 25.0)):
        narrow = SlitBeam(23.0, 41.0, 0.3, centre, 1.0, 5.0, (1.0, 1.0, 1.0))
        g = lamp.render(cam, narrow, None, [m], CENTRAL_LENS)
        x0, y0, x1, y1 = g.roi
        assert (x1 - x0) < W / 4 and (y1 - y0) < H / 4
        np.testing.assert_allclose(g.depth_mm[y0:y1, x0:x1], f.depth_mm[y0:y1, x0:x1], atol=0.02)
        np.testing.assert_array_equal(g.image, lamp.render(cam, narrow, None, [m], CENTRAL_LENS).image)
        for name in g.views:
            sel = g.masks[name] > 0.99
            assert sel.sum() > 20
            assert np.abs(g.views[name][sel].astype(int) - f.views[name][sel]).max() <= 1


def test_aiming_beam_shows_where_it_lands_and_not_behind_the_iris(lamp):
    cam, m = _camera(), _mirror()
    p = np.array([0.8, -1.0, -math.sqrt(R_EYE ** 2 - 1.64)])
    plain = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS).image.astype(int)
    f = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS, aim=AimBeam(p, "central", 0.3, 0.8, (1.0, 0.0, 0.0)))
    extra = f.image.astype(int) - plain
    ys, xs = np.nonzero(extra[..., 0] > 20)
    q = cam.project(p)
    assert len(xs) > 2 and np.hypot(xs.mean() - q[0], ys.mean() - q[1]) < 1.0
    # Through the mirror, at the reflected point.
    pm = _mirror_ray_hit(cam, m, cam.project(m.outline_mm).mean(axis=0))
    f = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS, aim=AimBeam(pm, "m73", 0.3, 0.8, (1.0, 0.0, 0.0)))
    ys, xs = np.nonzero(f.image.astype(int)[..., 0] - plain[..., 0] > 20)
    qm = cam.project(m.reflect(pm))
    assert len(xs) > 2 and np.hypot(xs.mean() - qm[0], ys.mean() - qm[1]) < 1.0
    # A peripheral point traced as if through the central lens: hidden by the iris, nothing drawn.
    hidden = _on_sphere(np.array([10.0, 0.0, -3.0]))
    f = lamp.render(cam, WIDE, None, [m], CENTRAL_LENS, aim=AimBeam(hidden, "central", 0.3, 0.8))
    np.testing.assert_array_equal(f.image, plain.astype(np.uint8))
    with pytest.raises(SceneError, match="no such mirror"):
        lamp.render(cam, WIDE, None, [m], CENTRAL_LENS, aim=AimBeam(pm, "m59"))


def test_depth_of_field_blurs_the_rendered_slit_by_its_circle(clean):
    lamp = clean
    lamp.retina.write((0, 0, TEX, TEX), np.full((TEX, TEX, 3), 180, np.uint8))
    cam = _camera()
    beam = SlitBeam(60.0, 4 * H, 0.0, ((W - 1) / 2, (H - 1) / 2), 1.0, 1.0, (1.0, 1.0, 1.0))
    z_edge = float(lamp.render(cam, beam, None, (), CENTRAL_LENS).depth_mm[H // 2, W // 2 + 30])
    sharp = lamp.render(cam, beam, None, (), CENTRAL_LENS).image
    focused = lamp.render(cam, beam, ThinLens(4.0, z_edge, cam.fx), (), CENTRAL_LENS).image
    row = slice(H // 2 - 3, H // 2 + 4)
    assert np.abs(focused[row].astype(int) - sharp[row]).max() <= 2  # in focus: as sharp as without
    # Focused nearer, so that the slit's edge is blurred by a circle of one level's diameter (8 px at 320 px).
    c = box_coc_px(7)
    A = 4.0
    s = A * cam.fx * z_edge / (A * cam.fx + c * z_edge)  # c = A f (z - s) / (z s) solved for s
    lens = ThinLens(A, s, cam.fx)
    assert float(lens.coc_px(np.array([z_edge]))[0]) == pytest.approx(c, rel=1e-4)
    blurred = lamp.render(cam, beam, lens, (), CENTRAL_LENS).image

    def width(img):
        p = img[row, W // 2:W // 2 + 60, 0].astype(float).mean(axis=0)
        p = (p - p.min()) / (p.max() - p.min())
        x = np.arange(len(p), dtype=float)
        return float(np.interp(0.1, p[::-1], x[::-1]) - np.interp(0.9, p[::-1], x[::-1]))

    R = c / 2
    xs = np.linspace(-R, R, 100001)
    F = 0.5 + (xs * np.sqrt(R * R - xs * xs) + R * R * np.arcsin(xs / R)) / (math.pi * R * R)
    disc = float(np.interp(0.9, F, xs) - np.interp(0.1, F, xs))
    assert width(sharp) < 2.5
    assert width(blurred) == pytest.approx(disc, rel=0.15)


def test_an_out_of_focus_outline_is_blurred_by_its_own_circle(clean):
    """A central lens's rim, 57.5 mm from the lamp, with the focus 30 mm beyond it (where the fundus is): its edge
    in the view's mask is the thin lens's circle at the rim's own depth (worked out here: ``A f (s - z) / (z s)``),
    a Gaussian of that second moment (sigma ``c / 4``; the rim's profile then that of a disc blurred by a
    Gaussian, from the non-central chi-squared distribution), about the same edge as the sharp one's; focused on
    the rim it stays sharp, and so it does without depth of field."""
    lamp = clean
    lamp.retina.write((0, 0, TEX, TEX), np.full((TEX, TEX, 3), 180, np.uint8))  # no texture to blur
    cam = _camera()
    z_rim, A = CAM_Z - 12.5, 4.0
    rim_lens = circle_outline((0.0, 0.0, 12.5), 2.5)  # within the pupil as the lamp sees it: fundus behind the rim
    radius_px = cam.fx * 2.5 / z_rim
    x = np.arange(W, dtype=float) - cam.cx

    def profile(p):
        right = x >= 0  # from the centre out across the rim: 1 .. 0
        xs, ps = x[right][::-1], p[right][::-1]
        ps = (ps - ps.min()) / (ps.max() - ps.min())
        return float(np.interp(0.25, ps, xs) - np.interp(0.75, ps, xs)), float(np.interp(0.5, ps, xs))

    def edge(lens):
        f = lamp.render(cam, WIDE, lens, (), rim_lens)
        mask = profile(f.masks["central"][H // 2].astype(float))
        # what the image shows is that mask's edge: the lens body around it not blurred again (by the depth of
        # field, as if at the far plane)
        shown = profile(f.image[H // 2 - 1:H // 2 + 2].astype(float).mean(axis=(0, 2)))
        assert shown[0] == pytest.approx(mask[0], rel=0.15, abs=0.6) and shown[1] == pytest.approx(mask[1], abs=1.0)
        return mask

    sharp, rim = edge(ThinLens(A, z_rim, cam.fx))
    assert sharp < 1.2 and edge(None)[0] < 1.2
    assert rim == pytest.approx(radius_px, abs=1.0)  # (OpenCV's antialiased fill: within a pixel)
    r = np.linspace(0.0, 2.0 * radius_px, 20001)
    for focus in (z_rim + 120.0, z_rim + 30.0, z_rim + 12.0):  # (the first at a lower resolution)
        c = A * cam.fx * (focus - z_rim) / (z_rim * focus)
        sigma = c / 4.0
        # a disc of radius R blurred by a Gaussian: at r, the share of a Gaussian about r that falls in the disc
        p = ncx2.cdf((rim / sigma) ** 2, 2, (r / sigma) ** 2)
        want = float(np.interp(0.25, p[::-1], r[::-1]) - np.interp(0.75, p[::-1], r[::-1]))
        width, middle = edge(ThinLens(A, focus, cam.fx))
        assert c > 5.0 and want > 1.349 * sigma  # (the rim's curvature widens it a little)
        assert width == pytest.approx(want, rel=0.1), focus
        # blurred about the same edge (a curved one's half-way point a little inside: sigma^2 / 2R)
        assert middle == pytest.approx(float(np.interp(0.5, p[::-1], r[::-1])), abs=0.3)


def test_bad_input_is_named(lamp):
    cam, m = _camera(), _mirror()
    with pytest.raises(SceneError, match="camera of 640x480"):
        lamp.render(lamp_camera(640, 480, (0.0, 0.0, CAM_Z)), WIDE)
    with pytest.raises(SceneError, match="named twice"):
        lamp.render(cam, WIDE, None, [m, m])
    with pytest.raises(SceneError, match="off its plane"):
        Mirror("bent", m.point_mm, m.normal, m.outline_mm + np.array([[0.0, 0.0, 0.0]] * 3 + [[0.0, 0.0, 0.5]]))
    with pytest.raises(SceneError, match="unit vector"):
        Mirror("m", m.point_mm, 2 * m.normal, m.outline_mm)
    with pytest.raises(SceneError, match="not 'central'"):
        Mirror("central", m.point_mm, m.normal, m.outline_mm)
    with pytest.raises(SceneError, match="rotation"):
        lamp.set_eye(np.diag([1.0, 1.0, -1.0]))
    # A mirror moved with the eye is the same mirror in the new frame: its reflection conjugated.
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(m.moved(T).reflection(), T @ m.reflection() @ np.linalg.inv(T), atol=1e-12)


@pytest.mark.parametrize("name", ["mirror_1", "mirror_2", "mirror_3"])
def test_a_ray_traced_through_each_lens_mirror_lands_where_the_view_shows_it(clean, name):
    """mechanical.three_mirror traces the lamp's ray at a pixel through the mirror to the retina (its own line
    geometry); a mark painted there appears at that pixel of the rendered mirror view."""
    from mechanical.three_mirror import LensGeometry, LensPose

    lamp = clean
    lens = LensGeometry(pose=LensPose(0.1, 0.4, 0.3))
    mirrors, central, front = lens_views(lens)
    m = next(x for x in mirrors if x.name == name)
    c = m.outline_mm.mean(axis=0)
    cam = lamp_camera(W, H, (c[0], c[1], CAM_Z), 30.0)
    q = cam.project(c) + [1.3, -0.7]
    ray = cam.T_rig_cam[:3, :3] @ [(q[0] - cam.cx) / cam.fx, (q[1] - cam.cy) / cam.fy, 1.0]
    trace = lens.trace(cam.T_rig_cam[:3, 3], ray)
    assert trace.view == name and trace.reason is None
    p = _paint(lamp.retina, trace.retina_mm, (0, 0, 255), 5)
    f = lamp.render(cam, WIDE, None, mirrors, central, front)
    seen = _blob(f.image, (0, 0, 255), f.masks[name])
    assert np.linalg.norm(seen - cam.project(m.reflect(p))) < 1.5
    assert np.linalg.norm(seen - q) < 2.0  # the texel's centre is within a texel of the traced point
    np.testing.assert_allclose(m.reflection(), lens.reflection(name), atol=1e-9)


def test_the_even_retina_draws_the_grid_s_images(lamp):
    """The retina of even triangles (the default) against the 72 x 128 grid of rings by sectors the view drew
    before, the same eye poses through the central lens at the pole and through a 73-degree mirror, a slit wider
    than the frame, no blur: both meshes lie within 0.0054 mm of the retina's sphere, so
    the texture is sampled at the same places and only the rounding of the interpolated texture coordinates
    differs. Measured here (320 x 240, 1024 texels): a mean difference of 0.01-0.02 grey levels over the lit
    pixels, 99.9 % within 1, the largest 4, PSNR 64.7 dB or more; the bounds are several times those. A grid of
    16 x 32 (its triangles' centres up to 0.088 mm inside the sphere) exceeds every one of them (mean 0.21-0.33,
    99.9 % within 5-10, the largest 9-23, PSNR 48-53 dB); one of 36 x 64 (0.020 mm) stays within them (mean
    0.04-0.06, PSNR 60 dB)."""
    grid = SlitLampRenderer(settings=SlitLampSettings(W, H, texture_px=TEX, dof_method=None),
                            retina=retina_mesh(EyeAnatomy()))
    even = lamp
    try:
        even.set_depth_of_field(None)
        m = _mirror()
        for target, turn in ((np.zeros(3), 0.0), (np.zeros(3), 0.15), (m.outline_mm.mean(axis=0), 0.0),
                             (m.outline_mm.mean(axis=0), -0.1)):
            cam = lamp_camera(W, H, (target[0], target[1], CAM_Z), fov_deg=30.0)
            R = np.array([[1, 0, 0], [0, math.cos(turn), -math.sin(turn)], [0, math.sin(turn), math.cos(turn)]])
            imgs = []
            for r in (grid, even):
                r.set_eye(R)
                imgs.append(r.render(cam, WIDE, None, [m], CENTRAL_LENS, None).image.astype(float))
            a, b = imgs
            lit = (a.max(-1) > 0) | (b.max(-1) > 0)
            assert lit.sum() > 0.1 * W * H and a[lit].mean() > 40.0  # the fundus is there, lit, in both
            d = np.abs(a - b)[lit]
            psnr = 10 * math.log10(255 ** 2 / max(float((d ** 2).mean()), 1e-12))
            assert d.mean() < 0.1 and np.percentile(d, 99.9) <= 3 and d.max() <= 16 and psnr > 55, \
                (target, turn, d.mean(), np.percentile(d, 99.9), d.max(), psnr)
    finally:
        grid.close()
        even.set_depth_of_field("box")
        even.set_eye(np.eye(3))
    plain = retina_mesh(EyeAnatomy())
    for bad in ((72, 128), dataclasses.replace(plain, uv=None), dataclasses.replace(plain, chunks=None)):
        with pytest.raises(SceneError, match="slit lamp: retina .*: expected a render.eye.MeshData with uv and chunks"):
            SlitLampRenderer(settings=SlitLampSettings(W, H, texture_px=TEX), retina=bad)
