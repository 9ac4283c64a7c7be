"""The stained vitreous, the vitrector's port, the forceps' jaws from above (offscreen EGL; llvmpipe on a CPU;
small images).

References are independent of the renderer: speck positions against the camera's projection of the elements'
positions (plus their offsets, from the rest positions alone), the port's window against its projection, the jaws'
tips against theirs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.maneuvers import retina_point  # noqa: E402
from render import EyeScene, SceneError  # noqa: E402
from render.vitreous import speck_offsets  # noqa: E402


@dataclass(frozen=True)
class Gel:
    positions_mm: np.ndarray
    rest_mm: np.ndarray
    spacing_mm: float


def _pose(sc: EyeScene, trocar: str, instrument: str, tip: np.ndarray) -> None:
    p = sc.rig.trocars[trocar]
    sc.set_instrument(instrument, tip, (tip - p) / np.linalg.norm(tip - p))



def test_stained_gel_specks_ride_their_elements_and_go_with_the_cut(macular, rig):
    r = macular
    sc = r.scene
    R = rig.eye_radius_mm
    s = 0.5
    g = np.arange(-2.0, 2.01, s)
    rest = np.stack(np.meshgrid(g, g, [-R + 3.0, -R + 3.5]), -1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    pos = rest + rng.normal(0.0, 0.05, rest.shape)
    gel = Gel(pos, rest, s)
    sc.stain_vitreous(False)
    r.set_vitreous(gel)
    bare = r.render_eye("left").astype(float).mean(axis=2)
    sc.stain_vitreous(True)
    r.set_vitreous(gel)
    stained = r.render_eye("left").astype(float).mean(axis=2)
    carries, off = speck_offsets(rest, s)
    assert 0.2 < carries.mean() < 0.5
    cam = sc.microscope.left
    q = np.round(cam.project(pos[carries] + off[carries])).astype(int)
    H, W = stained.shape
    inside = (q[:, 0] >= 1) & (q[:, 0] < W - 1) & (q[:, 1] >= 1) & (q[:, 1] < H - 1)
    q = q[inside]
    assert len(q) > 20

    def brighter(img, pts):
        # the brightest pixel of the 3x3 around each point, over the bare image's there
        return np.array([img[v - 1:v + 2, u - 1:u + 2].max() - bare[v - 1:v + 2, u - 1:u + 2].max() for u, v in pts])

    assert np.median(brighter(stained, q)) > 20  # the specks show where their elements are
    changed = np.abs(stained - bare) > 10
    assert changed.sum() < 12 * len(q)  # and nowhere else
    # The cutter takes the elements with x > 0: their specks go, the others stay where they were (no renumbering).
    keep = rest[:, 0] <= 0.0
    r.set_vitreous(Gel(pos[keep], rest[keep], s))
    cut = r.render_eye("left").astype(float).mean(axis=2)
    gone = np.round(cam.project(pos[carries & ~keep] + off[carries & ~keep])).astype(int)
    stay = np.round(cam.project(pos[carries & keep] + off[carries & keep])).astype(int)
    assert np.median(brighter(cut, gone)) < 5
    assert np.median(brighter(cut, stay)) > 20
    sc.stain_vitreous(False)
    r.set_vitreous(gel)
    assert np.abs(r.render_eye("left").astype(float).mean(axis=2) - bare).max() <= 1.0
    with pytest.raises(SceneError, match="no attribute 'rest_mm'"):
        sc.stain_vitreous(True)
        r.set_vitreous(type("G", (), {"positions_mm": pos, "spacing_mm": s})())
    sc.stain_vitreous(False)


def test_specks_are_the_gels_stained_elements(macular, rig):
    """``[vitreous] stain`` decides the view: the gel's own view (``biomech.VitreousView``) stained 0 draws no speck
    (the image is the one without the gel's specks), stained 1 draws many where 0 draws none, a share between draws
    fewer, each at a stained element; a cut element's speck goes with it."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from biomech import make_vitreous, vitreous_settings

    r = macular
    sc = r.scene
    R = rig.eye_radius_mm
    views = {s: make_vitreous(R, vitreous_settings({"enabled": True, "stain": s, "seed": 3}, "test")).view()
             for s in (0.0, 0.3, 1.0)}
    assert views[0.0].stained.sum() == 0 and views[1.0].stained.all()
    assert 0.2 < views[0.3].stained.mean() < 0.4

    def lum(gel):
        r.set_vitreous(gel)
        return r.render_eye("left").astype(float).mean(axis=2)

    sc.stain_vitreous(False)  # ``[render] stain_vitreous`` off: no specks whatever the gel
    bare = lum(views[1.0])
    sc.stain_vitreous(True)
    try:
        assert np.array_equal(lum(views[0.0]), bare)  # nothing stained: nothing drawn
        assert sc.vitreous.n_specks == 0 and not sc.vitreous.mesh.is_visible
        brighter = {s: lum(v) - bare > 20 for s, v in views.items()}  # a white speck where the beam lights it
        assert brighter[1.0].sum() > 200
        assert 20 < brighter[0.3].sum() < 0.6 * brighter[1.0].sum()
        # The specks of the 0.3 gel are its stained elements' (plus their offsets from the rest positions alone),
        # and every pixel they change lies on one of them.
        v = views[0.3]
        _, off = speck_offsets(v.rest_mm, v.spacing_mm)
        want = (v.positions_mm + off)[v.stained]
        np.testing.assert_array_equal(sc.vitreous.positions(v), want.astype(np.float32))
        cam = sc.microscope.left

        def near(mask, points):
            q = cam.project(np.asarray(points, float))
            q = np.round(q[np.isfinite(q).all(axis=1)]).astype(int)  # (those behind the camera project to NaN)
            hit = np.zeros_like(mask)
            H, W = mask.shape
            for du in (-1, 0, 1):
                for dv in (-1, 0, 1):
                    u, w = q[:, 0] + du, q[:, 1] + dv
                    ok = (u >= 0) & (u < W) & (w >= 0) & (w < H)
                    hit[w[ok], u[ok]] = True
            return mask & hit

        changed = np.abs(lum(v) - bare) > 10
        assert changed.sum() > 40 and np.array_equal(near(changed, want), changed)
        # The cutter takes the elements with x > 0 (the view holds them no more): only the others' specks stay.
        keep = v.rest_mm[:, 0] <= 0.0
        cut = dataclasses.replace(v, **{k: getattr(v, k)[keep] for k in ("positions_mm", "rest_mm", "index",
                                                                           "stained", "fluidity", "cortex")})
        changed = np.abs(lum(cut) - bare) > 10
        assert changed.sum() > 20 and np.array_equal(near(changed, want[keep[v.stained]]), changed)
        assert sc.vitreous.n_specks == int((v.stained & keep).sum())
        with pytest.raises(SceneError, match="stained"):
            sc.vitreous.positions(dataclasses.replace(v, stained=v.stained[1:]))
    finally:
        sc.stain_vitreous(False)
        r.set_vitreous(None)


@dataclass(frozen=True)
class StainedGel:
    positions_mm: np.ndarray
    rest_mm: np.ndarray
    spacing_mm: float
    stained: np.ndarray


def test_specks_add_light_and_never_darken(macular, rig):
    """Triamcinolone's crystals scatter the light that reaches them: a speck in the light pipe's beam brightens the
    retina behind it; one the beam does not reach (above the pipe's tip, the lamp behind it) adds nothing and hides
    nothing, not even a lit speck behind it on the same ray; with the light off no speck shows; and the whole stained
    gel never darkens a pixel. (Drawn as opaque points, a speck out of the beam showed as a dark dot over the lit
    retina, in the weak ambient light.)"""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from biomech import make_vitreous, vitreous_settings

    r = macular
    sc = r.scene
    R = rig.eye_radius_mm
    cam = sc.microscope.left
    tip = sc.scene.get_pose(sc.nodes["light_pipe"])[:3, 3]
    s = 0.5
    g = np.arange(-2.0, 2.01, s)
    lit_rest = np.stack(np.meshgrid(g, g, [-R + 3.0]), -1).reshape(-1, 3)  # between the tip and the fovea
    assert tip[2] > -R + 5.0
    # Where the lit specks are drawn (their elements' rest positions plus their offsets), and as many unlit ones on
    # the camera's rays through them, 3 mm above the tip (behind the lamp: its beam goes the other way).
    _, off = speck_offsets(lit_rest, s)
    lit = lit_rest + off
    c = cam.T_rig_cam[:3, 3]
    z = tip[2] + 3.0
    dark = c + (z - c[2]) / (lit[:, 2] - c[2])[:, None] * (lit - c)
    dark_rest = np.round(dark / s) * s + np.array([0.0, 0.0, 100.0 * s])  # lattice places of their own
    _, dark_off = speck_offsets(dark_rest, s)
    assert np.allclose(cam.project(dark), cam.project(lit), atol=1e-6)

    def gel(*parts):
        pos = np.concatenate([p for p, _ in parts])
        return StainedGel(pos, np.concatenate([q for _, q in parts]), s, np.ones(len(pos), bool))

    def image(view):
        r.set_vitreous(view)
        return r.render_eye("left").astype(int)

    sc.stain_vitreous(False)
    bare = image(None)
    sc.stain_vitreous(True)
    try:
        with_lit = image(gel((lit_rest, lit_rest)))
        with_dark = image(gel((dark - dark_off, dark_rest)))
        with_both = image(gel((lit_rest, lit_rest), (dark - dark_off, dark_rest)))
        np.testing.assert_allclose(sc.vitreous.positions(gel((dark - dark_off, dark_rest))), dark, atol=1e-5)
        q = np.round(cam.project(lit)).astype(int)
        H, W = bare.shape[:2]
        q = q[(q[:, 0] >= 1) & (q[:, 0] < W - 1) & (q[:, 1] >= 1) & (q[:, 1] < H - 1)]
        assert len(q) > 40
        gain = [(with_lit - bare)[v - 1:v + 2, u - 1:u + 2].mean(axis=2).max() for u, v in q]
        assert np.median(gain) > 20  # in the beam: white specks
        for img in (with_lit, with_dark, with_both):
            assert (img - bare).min() >= -1  # never darker (but for a grey level of rounding)
        assert np.abs(with_dark - bare).max() <= 1  # out of the beam: nothing added
        assert np.abs(with_both - with_lit).max() <= 1  # and the lit specks behind them not hidden
        # In the dark (the light pipe off), no speck shows.
        sc.set_light(0.0)
        try:
            assert np.abs(image(gel((lit_rest, lit_rest))) - image(None)).max() <= 1
        finally:
            sc.set_light(1.0)
        # The gel's own view, every element stained (the live run's specks): brighter in places, darker nowhere.
        view = make_vitreous(R, vitreous_settings({"enabled": True, "stain": 1.0, "seed": 3}, "test")).view()
        sc.stain_vitreous(False)
        bare = image(view)
        sc.stain_vitreous(True)
        d = image(view) - bare
        assert (d.mean(axis=2) > 20).sum() > 200 and d.min() >= -1
    finally:
        sc.stain_vitreous(False)
        r.set_vitreous(None)


def test_vitrector_port_opens_and_closes(macular, rig):
    r = macular
    sc = r.scene
    R = rig.eye_radius_mm
    sc.set_tool("vitrector")
    spec = rig.instruments["vitrector"]
    _pose(sc, "tool", "vitrector", retina_point(R, 3.0, 0.0, 2.0))
    T = sc.scene.get_pose(sc.nodes["vitrector"])
    # The port's window centre, on the shaft's +x side, in the rig frame.
    length = 0.35 * spec.radius_mm / 0.32
    centre = T[:3, :3] @ np.array([spec.radius_mm, 0.0, -spec.port_offset_mm - length / 2]) + T[:3, 3]
    cam = sc.microscope.left
    u, v = np.round(cam.project(centre)).astype(int)
    lum = {}
    for f in (1.0, 0.0, 1.0):
        sc.set_port(f)
        lum.setdefault(f, []).append(r.render_eye("left").astype(float).mean(axis=2)[v - 1:v + 2, u - 1:u + 2].mean())
    assert lum[0.0][0] > lum[1.0][0] + 20, lum  # closed: the steel cutter; open: the dark window
    assert abs(lum[1.0][0] - lum[1.0][1]) < 1.0
    with pytest.raises(SceneError, match="port opening 2"):
        sc.set_port(2.0)
    sc.set_port(1.0)
    sc.hide("vitrector")


def test_forceps_jaws_seen_from_above_part(macular, rig):
    """Open, the two jaws' tips are apart on the screen by the projection of their separation; closed, together."""
    r = macular
    sc = r.scene
    R = rig.eye_radius_mm
    sc.set_tool("forceps")
    _pose(sc, "tool", "forceps", retina_point(R, 2.0, 20.0, 1.5))
    spec = rig.instruments["forceps"]
    cam = sc.microscope.left
    from render.instruments import jaw_poses

    for opening in (0.0, 1.0):
        sc.set_jaw(opening)
        masks = []
        for label in ("jaw_upper", "jaw_lower"):
            m = r.segmentation("left", {f"forceps/{label}": (255, 255, 255)})[..., 0] > 0
            masks.append(m)
        T = sc.scene.get_pose(sc.nodes["forceps"])
        tips = [T[:3, :3] @ (J[:3, :3] @ [0, 0, spec.jaw_length_mm] + J[:3, 3]) + T[:3, 3]
                for J in jaw_poses(spec, opening)]
        q = cam.project(np.array(tips))
        apart = float(np.linalg.norm(q[0] - q[1]))
        both = masks[0] | masks[1]
        assert masks[0].sum() > 30 and masks[1].sum() > 30
        if opening == 1.0:
            assert apart > 15.0  # seen from above, the open jaws spread across the image
            # each jaw's far end lies near its own projected tip, and the gap between them is retina
            for m, qt in zip(masks, q, strict=True):
                vs, us = np.nonzero(m)
                assert np.min(np.hypot(us - qt[0], vs - qt[1])) < 3.0
            mid = np.round((q[0] + q[1]) / 2).astype(int)
            assert not both[mid[1], mid[0]]
        else:
            assert apart < 3.0
    sc.set_jaw(0.0)
    sc.hide("forceps")
