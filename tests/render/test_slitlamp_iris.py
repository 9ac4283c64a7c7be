"""The iris at the slit lamp (render/slitlamp.py): a layer of its own over the fundus, its pupil's edge blurred by
its own circle of confusion while the fundus behind stays sharp.

References are independent of the layer's model: the thin lens itself, as an accumulation buffer (Haeberli and
Akeley 1990: the pinhole images from points spread over the aperture, each sheared so that the plane in focus
stays put, averaged; an out-of-focus occluder then hides part of the aperture from the points behind it, with no
model of blur at all); rays worked out here and met with the iris plane, the texel read by hand; the slit's profile
evaluated where the image ends; the retina drawn with every patch against the portal's cull.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from render.culling import PortalCuller  # noqa: E402
from render.dof import ThinLens  # noqa: E402
from render.errors import SceneError  # noqa: E402
from render.eye import EyeAnatomy  # noqa: E402
from render.slit import SlitBeam, SlitLight, slit_profile  # noqa: E402
from render.slitlamp import (  # noqa: E402
    IRIS_LIFT_MM,
    Mirror,
    SlitLampRenderer,
    SlitLampSettings,
    circle_outline,
    iris_layer,
    iris_levels,
    iris_root_mm,
    lamp_camera,
)

W, H = 320, 240
CAM_Z = 70.0
FUNDUS_DEPTH_MM = CAM_Z + 12.0  # the posterior pole, on the camera's axis
CENTRAL_LENS = circle_outline((0.0, 0.0, 12.5), 7.5)
WIDE = SlitBeam(4 * W, 4 * H, 0.0, ((W - 1) / 2, (H - 1) / 2), 1.0, 1.0, (1.0, 1.0, 1.0))
APERTURE_MM = 8.0  # twice the lamp's, for a blur of the pupil's edge worth measuring at 320 px
TILT = 0.35  # rad, the eye turned about x and z so that nothing lines up with the pixel grid


@pytest.fixture(scope="module")
def lamp():
    with SlitLampRenderer(settings=SlitLampSettings(W, H, texture_px=1024, dof_method="box")) as r:
        yield r
        r.set_eye(np.eye(3))


def _camera():
    return lamp_camera(W, H, (0.0, 0.0, CAM_Z), fov_deg=30.0)


def _turned() -> np.ndarray:
    c, s = math.cos(TILT), math.sin(TILT)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) @ np.array([[c, -s, 0.0], [s, c, 0.0],
                                                                             [0.0, 0.0, 1.0]])


def _mirror() -> Mirror:
    """A Goldmann-like 73-degree mirror on the lens wall below the axis, reflecting towards it: the camera sees the
    pupil's image through it from the side, an ellipse, not a circle."""
    b = math.radians(73.0)
    radial, tang = np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    up = math.cos(b) * radial + math.sin(b) * np.array([0.0, 0.0, 1.0])
    n = -math.sin(b) * radial + math.cos(b) * np.array([0.0, 0.0, 1.0])
    p0 = 6.0 * radial + np.array([0.0, 0.0, 13.0])
    p1 = p0 + 12.0 * up
    return Mirror("m73", p0, n, np.array([p0 - 4 * tang, p0 + 4 * tang, p1 + 5 * tang, p1 - 5 * tang]))


def _aperture(n: int, aperture_mm: float) -> np.ndarray:
    """``n`` points spread evenly over an aperture's disc (Vogel's spiral), (n, 2) mm."""
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n) * aperture_mm / 2
    t = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(t), r * np.sin(t)], 1)


def _accumulated(lamp, cam, mirrors, beam: SlitBeam, aperture_mm: float = APERTURE_MM, n: int = 128) -> np.ndarray:
    """The thin lens's image focused at FUNDUS_DEPTH_MM as the mean of ``n`` pinhole images (no depth of field),
    each from a point of the aperture with its principal point moved so that the plane in focus projects where the
    centre's pinhole puts it."""
    acc = np.zeros((H, W, 3))
    for dx, dy in _aperture(n, aperture_mm):
        T = cam.T_rig_cam.copy()
        T[:3, 3] += T[:3, :3] @ [dx, dy, 0.0]
        moved = dataclasses.replace(cam, T_rig_cam=T, cx=cam.cx + cam.fx * dx / FUNDUS_DEPTH_MM,
                                    cy=cam.cy + cam.fy * dy / FUNDUS_DEPTH_MM)
        acc += lamp.render(moved, beam, None, mirrors, CENTRAL_LENS).image
    return acc / n


@pytest.mark.parametrize("view", ["central", "mirror"])
def test_the_pupils_out_of_focus_edge_is_the_thin_lens_accumulated_over_its_aperture(lamp, view):
    # Focused on the fundus, the pupil's edge is 21 mm nearer: a circle of confusion of 21 px. The fundus seen
    # past it stays sharp but the iris hides part of the aperture from it, so the edge is a soft shadow over a
    # sharp fundus. Our layer (a Gaussian of the circle's second moment) against the accumulated thin lens, in each
    # view's own pixels (the view's mask the largest, clear of its rim's blur): within a third of the pinhole
    # image's error wherever the pinhole is off by more than 4 levels; on the central view's rings about the pupil
    # within 1.5 levels, where the pinhole's edge is 5 and more off.
    cam = _camera()
    mirrors = [] if view == "central" else [_mirror()]
    lamp.set_eye(np.eye(3) if view == "central" else _turned())
    ref = _accumulated(lamp, cam, mirrors, WIDE)
    ours = lamp.render(cam, WIDE, ThinLens(APERTURE_MM, FUNDUS_DEPTH_MM, cam.fx), mirrors, CENTRAL_LENS)
    pinhole = lamp.render(cam, WIDE, None, mirrors, CENTRAL_LENS).image.astype(float)
    err_ours = np.abs(ours.image - ref).mean(axis=2)
    err_pin = np.abs(pinhole - ref).mean(axis=2)
    own = _own_pixels(ours, view if view == "central" else "m73")
    band = own & (err_pin > 4.0)  # where the pinhole is off
    assert band.sum() > 300
    assert err_ours[band].mean() < err_pin[band].mean() / 3.0
    hidden = _hidden(ours)[band]
    assert 0.05 < hidden.mean() < 0.95  # the band is the edge: partly hidden
    if view == "central":
        q = cam.project(np.array([0.0, 0.0, EyeAnatomy().iris_z_mm]))
        yy, xx = np.mgrid[0:H, 0:W]
        rr = np.hypot(xx - q[0], yy - q[1])
        rings = [(rr >= e) & (rr < e + 1) for e in np.arange(25.0, 55.0)]
        prof = [np.array([img.mean(axis=2)[ring].mean() for ring in rings]) for img in (ref, ours.image, pinhole)]
        assert np.abs(prof[1] - prof[0]).max() < 1.5
        assert np.abs(prof[2] - prof[0]).max() > 5.0


def test_a_view_shows_its_own_iris_where_it_takes_a_pixel(lamp):
    # A narrow slit across the seam of the central lens and the mirror: the mirror's part lies within the pupil
    # (no iris of its own to draw), the central lens's does not. The mirror's pixels must not show the central
    # view's iris (they did: a view skipped left the earlier view's layer in its pixels): against the accumulated
    # thin lens they are as close as elsewhere.
    cam = _camera()
    mirrors = [_mirror()]
    lamp.set_eye(_turned())
    beam = SlitBeam(6.0, 30.0, 0.0, (160.0, 180.0), 1.0, 1.0, (1.0, 1.0, 1.0))
    aperture = 4.0
    ref = _accumulated(lamp, cam, mirrors, beam, aperture)
    ours = lamp.render(cam, beam, ThinLens(aperture, FUNDUS_DEPTH_MM, cam.fx), mirrors, CENTRAL_LENS)
    frame = ours.masks
    taken = (frame["m73"] > frame["central"]) & (frame["m73"] > 0.3)
    assert taken.sum() > 30
    err = np.abs(ours.image - ref).mean(axis=2)[taken]
    assert err.mean() < 4.0
    assert _hidden(ours)[taken].max() < 0.05


def _own_pixels(frame, name: str, clear_px: int = 4) -> np.ndarray:
    """The pixels that show view ``name``: its mask the largest there (a later view takes a pixel where its mask
    is larger) and above 0.9 within ``clear_px`` around."""
    import cv2

    masks = frame.masks
    mine = masks[name]
    others = [m for k, m in masks.items() if k != name]
    full = ((mine > 0.9) & np.all([mine > m for m in others], axis=0)).astype(np.uint8)
    return cv2.erode(full, np.ones((2 * clear_px + 1, 2 * clear_px + 1), np.uint8)).astype(bool)


def test_focused_on_the_pupil_its_edge_is_the_pinholes(lamp):
    cam = _camera()
    lamp.set_eye(_turned())
    pupil_depth = CAM_Z - EyeAnatomy().iris_z_mm
    sharp = lamp.render(cam, WIDE, None, [], CENTRAL_LENS)
    focused = lamp.render(cam, WIDE, ThinLens(APERTURE_MM, pupil_depth, cam.fx), [], CENTRAL_LENS)
    far = lamp.render(cam, WIDE, ThinLens(APERTURE_MM, FUNDUS_DEPTH_MM, cam.fx), [], CENTRAL_LENS)
    # within the central lens, clear of its rim's blur (iris_roi is the share hidden times the lens's cover)
    seen = np.logical_and.reduce([f.masks["central"] > 0.999 for f in (sharp, focused, far)])
    sharp, focused, far = (_hidden(f)[seen] for f in (sharp, focused, far))
    edge = (sharp > 0.02) & (sharp < 0.98)
    assert edge.sum() > 100  # the pinhole's edge: antialiased over a pixel
    # the iris plane is tilted with the eye: in focus within a fraction of a pixel's blur
    assert np.abs(focused - sharp).max() < 0.25
    soft = (far > 0.02) & (far < 0.98)
    assert soft.sum() > 8 * edge.sum()


def _hidden(frame) -> np.ndarray:
    """The frame's iris coverage over the whole image (NaN outside the part drawn)."""
    out = np.full((H, W), np.nan, np.float32)
    x0, y0, x1, y1 = frame.roi
    out[y0:y1, x0:x1] = frame.iris_roi
    return out


def _bilinear(tex: np.ndarray, col: float, row: float) -> np.ndarray:
    c0, r0 = int(math.floor(col)), int(math.floor(row))
    fc, fr = col - c0, row - r0
    t = tex.astype(float)
    return ((1 - fr) * ((1 - fc) * t[r0, c0] + fc * t[r0, c0 + 1]) + fr * ((1 - fc) * t[r0 + 1, c0]
                                                                          + fc * t[r0 + 1, c0 + 1]))


def _hit(cam, m, T, u: float, v: float, plane_z: float) -> tuple[np.ndarray, float]:
    """Pixel (u, v)'s ray from the camera, reflected at mirror ``m``'s plane (None: none), met with the plane
    ``z = plane_z`` of the eye frame (``T`` eye -> world): the point (eye frame) and its depth along the camera's
    axis (along the folded path)."""
    d_cam = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    d = cam.T_rig_cam[:3, :3] @ d_cam
    o = cam.T_rig_cam[:3, 3].copy()
    travelled = 0.0
    if m is not None:
        t = ((m.point_mm - o) @ m.normal) / (d @ m.normal)
        o, travelled = o + t * d, t
        d = d - 2 * (d @ m.normal) * m.normal
    normal, centre = T[:3, 2], T[:3, :3] @ [0.0, 0.0, plane_z]
    t = ((centre - o) @ normal) / (d @ normal)
    return T[:3, :3].T @ (o + t * d), travelled + t  # d_cam's z is 1: t is depth along the axis


@pytest.mark.parametrize("view", ["central", "mirror"])
@pytest.mark.parametrize("levels_used", ["finest", "chosen"])
def test_each_pixel_shows_the_texel_its_ray_meets_on_the_iris_plane(view, levels_used):
    # Rays worked out here: from the camera through the pixel's centre, reflected at the mirror's plane for the
    # mirror's view, met with the turned eye's iris plane; the texel there read bilinearly by hand, the texture's
    # row 0 at the top of the iris (+y). The layer must show that colour, and the plane's depth along the axis.
    # With the whole pyramid, the level is the finest whose texel is at least half the pixel's footprint on the
    # plane at the rectangle's centre (worked out here from the rays of the centre and its two neighbours).
    a = EyeAnatomy()
    pyramid = iris_levels(a)
    root = iris_root_mm(a)
    cam = _camera()
    T = np.eye(4)
    T[:3, :3] = _turned()
    m = _mirror() if view == "mirror" else None
    z = a.iris_z_mm + IRIS_LIFT_MM
    rect = (40, 30, 290, 220)
    if levels_used == "finest":
        levels, level = pyramid[:1], 0
    else:
        levels = pyramid
        uc, vc = rect[0] + 0.5 * (rect[2] - rect[0] - 1), rect[1] + 0.5 * (rect[3] - rect[1] - 1)
        p0, p1, p2 = (_hit(cam, m, T, uc + du, vc + dv, z)[0] for du, dv in ((0, 0), (1, 0), (0, 1)))
        footprint = max(np.linalg.norm(p1 - p0), np.linalg.norm(p2 - p0))
        texels = [2 * root / len(t) for t in pyramid]
        level = next((k for k, tx in enumerate(texels) if tx >= footprint / 2), len(pyramid) - 1)
        assert level > 0  # the test's camera is far: 10 px a mm at the iris, against 65 texels a mm at the top
    rgba, depth = iris_layer(cam, levels, root, z, T, None if m is None else m.reflection(), rect)
    assert rgba.shape == (190, 250, 4) and depth.shape == (190, 250)
    tex = pyramid[level]
    n = len(tex)
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(600):
        u, v = round(rng.uniform(rect[0], rect[2] - 1)), round(rng.uniform(rect[1], rect[3] - 1))
        p_eye, dist = _hit(cam, m, T, u, v, z)
        col = (p_eye[0] / root + 1.0) * n / 2 - 0.5
        row = (1.0 - p_eye[1] / root) * n / 2 - 0.5
        if not (2 <= col < n - 3 and 2 <= row < n - 3):
            continue
        r = math.hypot(p_eye[0], p_eye[1])
        if abs(r - a.pupil_radius_mm) < 0.1 * 2 ** level or abs(r - root) < 0.1 * 2 ** level:
            continue  # the antialiased rims
        want = _bilinear(tex, col, row)
        got = rgba[v - rect[1], u - rect[0]].astype(float)
        assert np.abs(got - want).max() <= 2.0, (u, v, got, want)
        assert (got[3] > 128) == (r > a.pupil_radius_mm)
        assert depth[v - rect[1], u - rect[0]] == pytest.approx(dist, rel=1e-4)
        checked += 1
    assert checked > 150  # of 600 pixels tried, the rest off the texture or on a rim


def test_the_retina_behind_the_blurred_pupil_edge_is_drawn_where_the_cull_would_have_dropped_it(lamp,
                                                                                                    monkeypatch):
    # On a software rasteriser the retina is drawn only where the pupil can show it; the iris's blurred edge lets
    # part of the fundus behind it through, so the portal grows by the blur's reach each frame. The frame equals
    # one drawn with every retina patch; kept at the pupil's own radius (the cull before the layer), the fundus
    # behind the edge is missing and the edge darkens.
    if lamp._culler is None:
        pytest.skip("no portal cull on a hardware renderer")
    cam = _camera()
    lamp.set_eye(_turned())
    lens = ThinLens(4.0, FUNDUS_DEPTH_MM + 15.0, cam.fx)  # the fundus out of focus too: the depth of field reads
    culled = lamp.render(cam, WIDE, lens, [_mirror()], CENTRAL_LENS).image.astype(int)
    original = PortalCuller.set_radius
    with monkeypatch.context() as mp:
        mp.setattr(PortalCuller, "set_radius", lambda self, r: original(self, 1e4))
        everything = lamp.render(cam, WIDE, lens, [_mirror()], CENTRAL_LENS).image.astype(int)
    assert np.abs(culled - everything).max() <= 1
    pupil = EyeAnatomy().pupil_radius_mm
    with monkeypatch.context() as mp:
        mp.setattr(PortalCuller, "set_radius", lambda self, r: original(self, pupil + 0.05))
        tight = lamp.render(cam, WIDE, lens, [_mirror()], CENTRAL_LENS).image.astype(int)
    assert np.abs(tight - everything).max() > 20


def test_a_portal_radius_must_be_a_positive_number(lamp):
    if lamp._culler is None:
        pytest.skip("no portal cull on a hardware renderer")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(SceneError, match="portal radius_mm"):
            lamp._culler.set_radius(bad)


def test_the_slits_light_beyond_the_image_is_its_profile_there():
    # The iris layer is lit over the blur's reach beyond the lit part, which may pass the image's edge: there the
    # light is the slit's profile evaluated at those pixels, and inside the image it is the mask's.
    beam = SlitBeam(90.0, 150.0, 0.4, (20.0, 200.0), 0.8, 12.0, (1.0, 0.9, 0.7), 0.1)
    light = SlitLight()
    rect = (-45, 150, 60, 300)
    got = light.window((H, W), beam, rect).astype(int)
    assert got.shape == (150, 105, 3)
    x = np.arange(rect[0], rect[2], dtype=float) - beam.center_px[0]
    y = np.arange(rect[1], rect[3], dtype=float)[:, None] - beam.center_px[1]
    ca, sa = math.cos(beam.angle_rad), math.sin(beam.angle_rad)
    f = slit_profile(x * ca - y * sa, beam.width_px / 2, beam.edge_px) * slit_profile(x * sa + y * ca,
                                                                                       beam.height_px / 2,
                                                                                       beam.edge_px)
    want = np.round(255.0 * (beam.ambient + (1 - beam.ambient) * beam.power * f)[..., None] * beam.color)
    assert np.abs(got - want).max() <= 1
    inside = light.window((H, W), beam, (0, 150, 60, 240))
    np.testing.assert_array_equal(inside, light.mask((H, W), beam)[150:240, 0:60])


@pytest.fixture(scope="module")
def lamp_640():
    with SlitLampRenderer(settings=SlitLampSettings(640, 480, texture_px=2048, dof_method="box")) as r:
        yield r
        r.set_eye(np.eye(3))


def _eye_turn(ax: float, ay: float) -> np.ndarray:
    cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    return np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]]) @ np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0],
                                                                                 [-sy, 0.0, cy]])


@pytest.mark.parametrize("mirror", ["mirror_1", "mirror_2", "mirror_3"])
def test_through_each_mirror_the_cull_drops_nothing_that_shows(lamp_640, mirror, monkeypatch):
    """The portal's cull against every retina patch drawn, through each mirror of the built-in three-mirror lens
    (its real geometry, the central lens beside it, so that the seam between two views is in the frame), at 640x480
    with two fields (28 and 14 degrees) and two apertures (4 and 8 mm) focused on the fundus the mirror shows, the
    eye straight and turned three ways: 48 frames, each within one grey level of the one drawn whole (before the
    cull reached across the seam, one was 6 levels off)."""
    from mechanical.three_mirror import LensGeometry, LensPose
    from render.slitlamp import lens_views

    if lamp_640._culler is None:
        pytest.skip("no portal cull on a hardware renderer")
    w, h = 640, 480
    mirrors, central, front = lens_views(LensGeometry(pose=LensPose(spin_rad=math.pi / 2)))
    m = next(x for x in mirrors if x.name == mirror)
    target = m.outline_mm.mean(axis=0)
    original = PortalCuller.set_radius
    slit = SlitBeam(4 * w, 4 * h, 0.0, ((w - 1) / 2, (h - 1) / 2), 1.0, 1.0, (1.0, 1.0, 1.0))
    frames = 0
    for fov in (28.0, 14.0):
        cam = lamp_camera(w, h, (float(target[0]), float(target[1]), 70.0), fov)
        q = cam.project(target)
        for aperture in (4.0, 8.0):
            for turn in ((0.0, 0.0), (0.15, 0.0), (0.0, -0.15), (-0.15, 0.1)):
                lamp_640.set_eye(_eye_turn(*turn))
                probe = lamp_640.render(cam, SlitBeam(8, 8, 0.0, tuple(q)), None, [m], central, front)
                focus = float(probe.depth_mm[int(round(q[1])), int(round(q[0]))])
                assert math.isfinite(focus) and focus < 500, (fov, turn)  # the mirror shows the fundus there
                lens = ThinLens(aperture, focus, cam.fx)
                culled = lamp_640.render(cam, slit, lens, [m], central, front).image.astype(int)
                with monkeypatch.context() as mp:
                    mp.setattr(PortalCuller, "set_radius", lambda self, r: original(self, 1e4))
                    whole = lamp_640.render(cam, slit, lens, [m], central, front).image.astype(int)
                assert np.abs(culled - whole).max() <= 1, (fov, aperture, turn)
                frames += 1
    assert frames == 16
