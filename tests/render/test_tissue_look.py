"""How the sheets look: antialiased rims and tear edges, the stained internal limiting membrane, the flap's shadow
(offscreen EGL; llvmpipe on a CPU; small images).

References are independent of the renderer: each sheet's contribution is the image with it less the image without
it; the rim's place comes from the camera's projection of the mesh's boundary; the flap's shadow from rays from the
lamp through the flap's nodes to the retina sphere.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.maneuvers import retina_point  # noqa: E402
from render import (  # noqa: E402
    EyeScene,
    MembraneArrays,
    Microscope,
    MicroscopeSettings,
    RenderSettings,
    SceneError,
    StereoRenderer,
    membrane_disc,
)
from render.tissue import boundary_vertices  # noqa: E402

W, H = 320, 240
EDGE_STEP = 0.5  # the largest step between neighbouring pixels along an edge, a share of the sheet's contrast


@pytest.fixture(scope="module")
def macular(rig):
    sc = EyeScene(rig, Microscope(MicroscopeSettings.macular(W, H, 36.0), rig.eye_radius_mm, rig.eye_center_mm),
                  texture_px=512)
    R = rig.eye_radius_mm
    tip = retina_point(R, 22.0, 160.0, 5.0)
    p = rig.trocars["light"]
    sc.set_instrument("light_pipe", tip, (tip - p) / np.linalg.norm(tip - p))
    with StereoRenderer(sc, RenderSettings(shadows=True)) as r:
        yield r


def _surface(d, topology=0, detached=None):
    return MembraneArrays(d["vertices"], d["triangles"], d["detached"] if detached is None else detached, topology)


def _rim_steps(r: StereoRenderer, surface, bare: np.ndarray) -> tuple[float, int]:
    """The largest step between 4-neighbouring pixels within 2 px of the sheet's projected boundary, over the
    sheet's contrast (its median contribution inside), and how many rim pixels were looked at."""
    r.set_membrane(surface)
    r.set_membrane(surface)
    img = r.render_eye("left").astype(float)
    contrib = np.abs(img - bare).max(axis=2)
    cam = r.scene.microscope.left
    v, t = surface.vertices_mm, surface.triangles
    edge = boundary_vertices(t, len(v))
    inner = np.ones(len(v), bool)
    inner[t[edge[t].any(axis=1)].ravel()] = False
    q_edge = cam.project(v[edge].astype(float))
    q_in = cam.project(v[inner].astype(float))
    contrast = np.median(contrib[np.round(q_in[:, 1]).astype(int), np.round(q_in[:, 0]).astype(int)])
    near = np.zeros(contrib.shape, bool)
    for u, w in q_edge:
        iu, iw = int(round(u)), int(round(w))
        near[max(iw - 2, 0):iw + 3, max(iu - 2, 0):iu + 3] = True
    dx = np.abs(np.diff(contrib, axis=1))[near[:, 1:] & near[:, :-1]]
    dy = np.abs(np.diff(contrib, axis=0))[near[1:, :] & near[:-1, :]]
    return float(max(dx.max(), dy.max()) / contrast), int(near.sum())


def test_membrane_rim_and_tear_edges_are_antialiased(macular, rig):
    r = macular
    R = rig.eye_radius_mm
    r.set_membrane(None)
    bare = r.render_eye("left").astype(float)
    intact = membrane_disc(R, center_polar_deg=2.0, extent_mm=1.6, rings=12)
    c = intact["vertices"][0]
    torn = membrane_disc(R, center_polar_deg=2.0, extent_mm=1.6, rings=12, hole=(float(c[0]) + 0.3, float(c[1]),
                                                                                 0.5))
    for name, d, topo in (("rim", intact, 0), ("tear", torn, 1)):
        step, n = _rim_steps(r, _surface(d, topo), bare)
        assert n > 200, (name, n)
        assert step < EDGE_STEP, (name, step)
    # The same sheet with its edges hard (the fade taken out) steps by nearly its whole contrast: the measure
    # sees stair steps where there are some.
    layer = r.scene.membrane
    kept = boundary_vertices
    import render.tissue as tissue

    coverage = tissue.rim_coverage
    try:
        tissue.boundary_vertices = lambda t, n: np.zeros(n, bool)
        tissue.rim_coverage = lambda v, t: np.ones(len(v))
        step, _ = _rim_steps(r, _surface(intact, 5), bare)
    finally:
        tissue.boundary_vertices, tissue.rim_coverage = kept, coverage
        layer.topology = None
    assert step > 0.8, step
    r.set_membrane(None)


def _iso_line(alpha: np.ndarray, uv: np.ndarray, tri: np.ndarray, level: float) -> np.ndarray:
    """The points where the per-vertex ``alpha``, linear over each triangle (as the rasteriser interpolates it),
    crosses ``level``: (K, 2) in ``uv``."""
    pts = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        i, j = tri[:, a], tri[:, b]
        fa, fb = alpha[i], alpha[j]
        m = (fa - level) * (fb - level) < 0
        t = (level - fa[m]) / (fb[m] - fa[m])
        pts.append(uv[i[m]] + t[:, None] * (uv[j[m]] - uv[i[m]]))
    return np.concatenate(pts)


def _teeth(p: np.ndarray, window: float) -> float:
    """How jagged a closed curve about the origin is: the standard deviation of its radius less the radius's mean
    over ``window`` of arc about each point (what is left of steps shorter than the window)."""
    r = np.hypot(p[:, 0], p[:, 1])
    order = np.argsort(np.arctan2(p[:, 1], p[:, 0]))
    r = r[order]
    arc = np.arctan2(p[order, 1], p[order, 0]) * r.mean()
    loop = 2 * math.pi * r.mean()
    ext, rr = np.r_[arc - loop, arc, arc + loop], np.r_[r, r, r]
    smooth = np.array([rr[np.abs(ext - a) < window].mean() for a in arc])
    return float((r - smooth).std())


@pytest.mark.parametrize("spacing", [0.2, 0.1])
def test_a_rim_cut_along_the_lattice_fades_along_a_smooth_curve(spacing):
    """The simulated membrane is a disc cut from a lattice of triangles (``biomech.membrane.mesh.lattice_disc``): its
    rim is a row of teeth one edge long. The sheet's half-opacity line (its alpha, linear over each triangle as the
    rasteriser draws it) runs along a curve whose teeth are less than half as deep as those of a fade from the rim's
    vertices to their neighbours (the fade of before, which followed every tooth: the stair-stepped rim of the peel
    demo); inside, the sheet is as opaque as ever."""
    import render.tissue as tissue
    from biomech.membrane.mesh import lattice_disc
    from render.tissue import MEMBRANE_RGBA, MembraneLayer

    uv, tri = lattice_disc(1.5, spacing)
    on_retina = np.c_[uv, -np.sqrt(11.98 ** 2 - (uv ** 2).sum(axis=1))]  # about the posterior pole
    surface = MembraneArrays(on_retina.astype(np.float32), tri.astype(np.int32), np.zeros(len(uv), np.float32), 0)
    alphas = {}
    kept = tissue.rim_coverage
    for name in ("smooth", "teeth"):
        if name == "teeth":
            tissue.rim_coverage = lambda v, t: np.ones(len(v))
        try:
            alphas[name] = np.asarray(MembraneLayer("erm").build(surface).primitives[0].color_0, float)[:, 3]
        finally:
            tissue.rim_coverage = kept
    depth = {k: _teeth(_iso_line(a, uv, tri, 0.5 * MEMBRANE_RGBA[3]), 1.5 * spacing) for k, a in alphas.items()}
    assert depth["smooth"] < 0.5 * depth["teeth"], depth
    assert depth["smooth"] < 0.12 * spacing, depth
    inner = np.hypot(uv[:, 0], uv[:, 1]) < 1.5 - 3 * spacing
    np.testing.assert_allclose(alphas["smooth"][inner], MEMBRANE_RGBA[3], rtol=1e-6)


def test_ilm_is_clear_until_stained_and_the_peeled_area_shows_the_retina(macular, rig):
    r = macular
    R = rig.eye_radius_mm
    r.set_membrane(None)
    r.set_ilm(None)
    bare = r.render_eye("left").astype(float)
    d = membrane_disc(R, center_polar_deg=2.0, extent_mm=2.2, rings=14)
    c = d["vertices"][0]
    peeled_c = (float(c[0]) - 0.6, float(c[1]))
    peeled = membrane_disc(R, center_polar_deg=2.0, extent_mm=2.2, rings=14, hole=(*peeled_c, 0.7))
    cam = r.scene.microscope.left
    yy, xx = np.mgrid[0:H, 0:W]
    px_mm = cam.fx / cam.depth_mm(c)
    q_hole = cam.project(np.array([peeled_c[0], peeled_c[1], float(c[2])]))
    q_keep = cam.project(np.array([float(c[0]) + 1.0, float(c[1]), float(c[2])]))
    hole = np.hypot(xx - q_hole[0], yy - q_hole[1]) < 0.4 * px_mm
    kept = np.hypot(xx - q_keep[0], yy - q_keep[1]) < 0.4 * px_mm
    surface = _surface(peeled, 0)
    r.scene.stain_ilm(None)
    r.set_ilm(surface)
    r.set_ilm(surface)
    clear = r.render_eye("left").astype(float)
    assert np.abs(clear - bare).max() <= 2.0  # unstained: nothing shows
    r.scene.stain_ilm("bbg")
    r.set_ilm(surface)
    blue = r.render_eye("left").astype(float)

    def blueness(img, m):
        return float((img[..., 2] - img[..., 0])[m].mean())

    def share(img, m, c):
        return float((img[..., c] / np.maximum(img.sum(axis=2), 1.0))[m].mean())

    def light(img, m):
        return float(img[m].mean())

    assert blueness(blue, kept) > blueness(bare, kept) + 40.0  # stained: blue where the ILM is
    assert np.abs(blue - bare)[hole].max() <= 2.0  # the peeled area: the unstained retina
    r.scene.stain_ilm("icg")
    r.set_ilm(surface)
    green = r.render_eye("left").astype(float)
    assert share(green, kept, 1) > share(bare, kept, 1) + 0.08  # ICG: green
    # A dye absorbs: the stained sheet darkens the retina under it (it was once a bright lilac or cream disc), and
    # takes most of the red, which Brilliant Blue G absorbs most of all
    for img in (blue, green):
        assert light(img, kept) < 0.85 * light(bare, kept)
        assert float(img[..., 0][kept].mean()) < 0.8 * float(bare[..., 0][kept].mean())
    assert float(blue[..., 0][kept].mean()) < float(green[..., 0][kept].mean())
    with pytest.raises(SceneError, match="ILM stain 'trypan'"):
        r.scene.stain_ilm("trypan")
    r.set_ilm(None)


def _flap(R: float, lift_deg: float) -> MembraneArrays:
    """A disc whose part beyond a hinge line is folded up by ``lift_deg`` about it (detached)."""
    d = membrane_disc(R, center_polar_deg=2.0, extent_mm=1.8, rings=12)
    v = d["vertices"].astype(float)
    c = math.radians(2.0)
    centre = np.array([math.sin(c), 0.0, -math.cos(c)]) * R
    e1, e2, up = np.array([math.cos(c), 0.0, math.sin(c)]), np.array([0.0, 1.0, 0.0]), -centre / R
    hinge = -0.3
    x = (v - centre) @ e1
    sel = x < hinge
    dist = hinge - x[sel]
    a = math.radians(lift_deg)
    y = (v[sel] - centre) @ e2
    v[sel] = centre + (hinge - dist * math.cos(a))[:, None] * e1 + y[:, None] * e2 + (dist * math.sin(a))[:, None] * up
    detached = np.zeros(len(v), np.float32)
    detached[sel] = 1.0
    return MembraneArrays(v.astype(np.float32), d["triangles"], detached, 0)


def test_a_lifted_flap_shadows_the_retina_by_about_half(macular, rig):
    r = macular
    R = rig.eye_radius_mm
    r.set_membrane(None)
    flap = _flap(R, 60.0)
    r.set_membrane(flap)
    r.set_membrane(flap)
    # The lamp on the far side of the hinge from the flap: the shadow falls beyond the flap, on bare retina.
    p = rig.trocars["light"]
    tip = retina_point(R, 14.0, 10.0, 4.0)
    aim = retina_point(R, 6.0, 180.0, 0.0) - tip
    r.scene.set_instrument("light_pipe", tip, aim / np.linalg.norm(aim))
    lamp = r.scene.scene.get_pose(r.scene.nodes["light_pipe/lamp"])[:3, 3]
    images = {}
    for shadows in (True, False):
        r.settings = RenderSettings(shadows=shadows)
        images[shadows] = r.render_eye("left").astype(float).mean(axis=2)
    r.settings = RenderSettings(shadows=True)
    # Where the flap's shadow falls: rays from the lamp through the detached nodes, to the retina.
    v = flap.vertices_mm[flap.detached > 0.5].astype(float)
    d = v - lamp
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = d @ lamp
    on_retina = lamp + (-b + np.sqrt(b * b - (lamp @ lamp - (R - 0.05) ** 2)))[:, None] * d
    cam = r.scene.microscope.left
    q = np.round(cam.project(on_retina)).astype(int)
    # Leave out pixels where the flap itself is seen (its nodes' projections, grown by 4 px).
    import cv2

    seen = np.zeros((H, W), np.uint8)
    qf = np.round(cam.project(flap.vertices_mm[flap.detached > 0.5].astype(float))).astype(np.int32)
    cv2.fillPoly(seen, [cv2.convexHull(qf)], 1)
    seen = cv2.dilate(seen, np.ones((9, 9), np.uint8)) > 0
    keep = [(u, w) for u, w in q if 0 <= u < W and 0 <= w < H and not seen[w, u]]
    assert len(keep) > 15, (len(keep), len(q), q[:5])
    u, w = np.array(keep).T
    ratio = images[True][w, u] / images[False][w, u]
    assert 0.3 < np.median(ratio) < 0.85, np.median(ratio)
    r.set_membrane(None)
    r.scene.set_instrument("light_pipe", retina_point(R, 22.0, 160.0, 5.0), (retina_point(R, 22.0, 160.0, 5.0) - p)
                           / np.linalg.norm(retina_point(R, 22.0, 160.0, 5.0) - p))


def _changed(before: np.ndarray, after: np.ndarray, level: float = 8.0) -> np.ndarray:
    return np.abs(after.astype(float) - before).max(axis=2) > level


def test_a_contact_leaves_damage_at_that_spot_for_the_session(macular, rig):
    r = macular
    R = rig.eye_radius_mm
    r.set_membrane(None)
    sc = r.scene
    before = r.render_eye("left").astype(float)
    spot = retina_point(R, 3.0, 40.0, 0.0)
    sc.mark_contact(spot, 0.02)
    after = r.render_eye("left").astype(float)
    cam = sc.microscope.left
    q = cam.project(spot)
    vs, us = np.nonzero(_changed(before, after))
    assert len(us) > 30
    assert np.hypot(us.mean() - q[0], vs.mean() - q[1]) < 2.0, (us.mean(), vs.mean(), q)
    px_mm = cam.fx / cam.depth_mm(spot)
    assert np.hypot(us - q[0], vs - q[1]).max() < (1.6 * 0.25 + 0.1) * px_mm  # no farther than its haemorrhages
    # Whitened at the centre: brighter and greyer; haemorrhages: some pixels darker and redder than before.
    c = (int(round(q[1])), int(round(q[0])))
    sat = lambda im: im.max(axis=-1) - im.min(axis=-1)  # noqa: E731
    assert after[c].mean() > before[c].mean() + 25 and sat(after[c]) < sat(before[c])
    darker = (after.mean(axis=2) < before.mean(axis=2) - 15) & _changed(before, after)
    assert darker.sum() >= 3
    # It lasts: the light pipe moved away for a few frames and back, the same image (the damage is still there).
    tip = retina_point(R, 18.0, 170.0, 5.0)
    p = rig.trocars["light"]
    sc.set_instrument("light_pipe", tip, (tip - p) / np.linalg.norm(tip - p))
    for _ in range(2):
        r.render_eye("left")
    home = retina_point(R, 22.0, 160.0, 5.0)
    sc.set_instrument("light_pipe", home, (home - p) / np.linalg.norm(home - p))
    np.testing.assert_array_equal(r.render_eye("left").astype(float), after)
    with pytest.raises(SceneError, match="force -1"):
        sc.mark_contact(spot, -1.0)


def test_a_retinal_break_is_a_hole_with_its_edge(macular, rig):
    r = macular
    R = rig.eye_radius_mm
    sc = r.scene
    before = r.render_eye("left").astype(float)
    spot = retina_point(R, 4.0, 220.0, 0.0)
    size = 0.8
    sc.mark_break(spot, size)
    after = r.render_eye("left").astype(float)
    cam = sc.microscope.left
    q = cam.project(spot)
    px_mm = cam.fx / cam.depth_mm(spot)
    yy, xx = np.mgrid[0:H, 0:W]
    rr = np.hypot(xx - q[0], yy - q[1]) / px_mm
    hole, edge, out = rr < 0.3, (rr > 0.43) & (rr < 0.47), rr > 0.95
    lum_a, lum_b = after.mean(axis=2), before.mean(axis=2)
    assert lum_a[hole].mean() < lum_b[hole].mean() - 10  # the choroid: darker
    assert (after[..., 0] - after[..., 1])[hole].mean() > (before[..., 0] - before[..., 1])[hole].mean()  # redder
    assert lum_a[edge].mean() > lum_b[edge].mean() + 15  # the torn edge: greyish white
    assert np.abs(after - before)[out].max() <= 1.0  # nothing beyond
    with pytest.raises(SceneError, match="size 0"):
        sc.mark_break(spot, 0.0)
