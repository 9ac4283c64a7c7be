"""Image tests of the stereo microscope view (offscreen EGL; Mesa llvmpipe on a CPU).

References are independent of the renderer: shadow positions from ray-sphere intersection of rays from the lamp
through the instrument's shaft, disparity from the closed form of a toed-in pair, tip positions measured in a
segmentation image by area (sub-pixel), and the reference PNGs committed under ``reference/``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from render.renderer import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.maneuvers import retina_point  # noqa: E402
from render.microscope import Microscope, MicroscopeSettings  # noqa: E402
from render.scene import EyeScene  # noqa: E402
from render.sinks import read_png, write_png  # noqa: E402
from render.stereo import RenderSettings, StereoRenderer  # noqa: E402
from render.tissue import MembraneArrays, membrane_disc  # noqa: E402

REFERENCE = Path(__file__).with_name("reference")
UPDATE = os.environ.get("OCUSIM_UPDATE_REFERENCE") == "1"
# Reference images: mean absolute difference (levels of 255) and the share of pixels off by more than 40 levels.
REF_MEAN_TOL = 2.0
REF_OUTLIER_TOL = 0.005


@pytest.fixture(scope="module")
def stereo(rig):
    scene = EyeScene(rig, Microscope(MicroscopeSettings(640, 480), rig.eye_radius_mm, rig.eye_center_mm),
                     texture_px=1024)
    with StereoRenderer(scene, RenderSettings(shadows=True)) as r:
        yield r


def _reset(r: StereoRenderer) -> None:
    sc = r.scene
    sc.set_eye(np.eye(3))
    for name in list(sc.posed):
        sc.hide(name)
    sc.set_tool("forceps")
    sc.set_jaw(0.0)
    r.set_membrane(None)
    r.settings = RenderSettings(shadows=True)


def _pose_through_trocar(r: StereoRenderer, trocar: str, instrument: str, tip: np.ndarray) -> np.ndarray:
    p = r.scene.rig.trocars[trocar]
    axis = (tip - p) / np.linalg.norm(tip - p)
    r.scene.set_instrument(instrument, tip, axis)
    return axis


def _ray_sphere(origin: np.ndarray, direction: np.ndarray, radius: float) -> np.ndarray:
    """First intersection beyond ``origin`` (inside the sphere) of rays with the sphere at the origin."""
    d = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    b = d @ origin
    c = origin @ origin - radius**2
    t = -b + np.sqrt(b * b - c)
    return origin + t[:, None] * d


def _shadow_pixels(r: StereoRenderer, lamp: np.ndarray, tip: np.ndarray, axis: np.ndarray, eye: str) -> np.ndarray:
    """Pixels (K, 2) where the shaft's shadow must fall, from 0.5 to 3 mm behind the tip, inside the lamp's
    cone and not under an instrument."""
    shaft = tip[None] - np.linspace(0.5, 3.0, 26)[:, None] * axis[None]
    on_retina = _ray_sphere(lamp, shaft - lamp, r.scene.rig.eye_radius_mm - 0.01)
    lamp_axis = (lamp - r.scene.rig.trocars["light"]) / np.linalg.norm(lamp - r.scene.rig.trocars["light"])
    ray = (on_retina - lamp) / np.linalg.norm(on_retina - lamp, axis=1, keepdims=True)
    on_retina = on_retina[ray @ lamp_axis > math.cos(r.scene.lamp.outerConeAngle)]
    cam = r.scene.microscope.left if eye == "left" else r.scene.microscope.right
    q = cam.project(on_retina)
    mask = _instrument_mask(r, eye)
    keep = []
    for u, v in q:
        iu, iv = int(round(u)), int(round(v))
        if 3 <= iu < cam.width - 3 and 3 <= iv < cam.height - 3 and not mask[iv - 3:iv + 4, iu - 3:iu + 4].any():
            keep.append((iu, iv))
    return np.array(keep)


def _instrument_mask(r: StereoRenderer, eye: str) -> np.ndarray:
    nodes = {n: (255, 255, 255) for n in r.scene.nodes if n.split("/")[0] in r.scene.kind_of
             and r.scene.nodes[n].mesh is not None and r.scene.nodes[n].mesh.is_visible}
    return r.segmentation(eye, nodes)[..., 0] > 0


def _luma(img: np.ndarray, px: np.ndarray) -> np.ndarray:
    return img[px[:, 1], px[:, 0]].astype(float).mean(axis=1)


def test_shadow_present_absent_and_moving(stereo, rig):
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    tip = retina_point(R, 3.0, 0.0, 1.2)
    axis = _pose_through_trocar(r, "tool", "forceps", tip)
    lamps = [retina_point(R, 18.0, 100.0, 5.0), retina_point(R, 14.0, 180.0, 5.0)]
    images = {}
    for k, lamp in enumerate(lamps):
        _pose_through_trocar(r, "light", "light_pipe", lamp)
        for shadows in (True, False):
            r.settings = RenderSettings(shadows=shadows)
            images[k, shadows] = r.render_eye("left")
        px = _shadow_pixels(r, lamp, tip, axis, "left")
        px = px[_luma(images[k, False], px) > 50.0]  # well lit without shadows
        assert len(px) >= 8, "too few shadow pixels in view to test"
        images[k, "px"] = px
    for k in range(2):
        px = images[k, "px"]
        on, off = _luma(images[k, True], px), _luma(images[k, False], px)
        # Present with shadows on: the predicted shadow is much darker than the same pixels unshadowed.
        assert np.median(on / off) < 0.5, f"lamp {k}: no shadow where predicted ({np.median(on / off):.2f})"
        # Absent with shadows off: those pixels are as bright as their neighbours 12 px across.
        side = np.clip(px + [0, 12], 0, [639, 479])
        assert np.median(off / _luma(images[k, False], side)) > 0.75
    # Moves with the light pipe: where lamp 0 put it, lamp 1 leaves the retina lit, and the other way round.
    for k, other in ((0, 1), (1, 0)):
        px = images[k, "px"]
        away = np.array([p for p in px if np.min(np.abs(images[other, "px"] - p).sum(axis=1)) > 10])
        assert len(away) >= 5
        ratio = _luma(images[other, True], away) / _luma(images[other, False], away)
        assert np.median(ratio) > 0.85, f"lamp {other}: still dark where lamp {k}'s shadow was"
    _compare_references({"shadow_left.png": images[0, True][::2, ::2]})


def _stripe_center_u(mask: np.ndarray, rows: np.ndarray) -> float:
    us = []
    for v in rows:
        cols = np.flatnonzero(mask[v])
        assert len(cols) > 2, f"row {v}: the shaft is not in view"
        us.append((cols[0] + cols[-1]) / 2.0)
    return float(np.mean(us))


@pytest.mark.parametrize("below_mm", [-8.0, -4.0, 0.0])
def test_disparity_of_a_point_at_known_depth(stereo, below_mm):
    """A vertical shaft crossing the microscope's axis at ``below_mm`` below the convergence point."""
    r = stereo
    _reset(r)
    ms = r.scene.microscope
    z = ms.settings.height_mm - ms.convergence_mm - below_mm
    distance = ms.settings.height_mm - z
    r.scene.set_tool("vitrector")
    r.scene.set_instrument("vitrector", np.array([0.0, 2.0, z]), np.array([0.0, 1.0, 0.0]))
    rows = np.arange(int(ms.left.cy) - 3, int(ms.left.cy) + 5)
    u = {eye: _stripe_center_u(_instrument_mask(r, eye), rows) for eye in ("left", "right")}
    expected = ms.expected_disparity_px(distance)
    assert abs((u["left"] - u["right"]) - expected) < 0.5, (u, expected)
    if below_mm == 0.0:
        assert abs(expected) < 1e-9
    else:
        assert np.sign(expected) == -np.sign(below_mm) and abs(expected) > 5.0


def _tip_from_mask(mask: np.ndarray) -> np.ndarray:
    """The end of a shaft that runs from the image's left towards its tip, measured by area (sub-pixel)."""
    vs, us = np.nonzero(mask)
    end = us.max()
    # Column-wise centre and width over the last 40 px before the end.
    cols = np.arange(end - 40, end - 4)
    width = np.array([np.count_nonzero(mask[:, c]) for c in cols], float)
    centre = np.array([vs[us == c].mean() for c in cols])
    s0 = end - 4
    area = np.count_nonzero(mask[:, s0:])
    w_end = np.polyval(np.polyfit(cols, width, 1), s0)
    u_tip = s0 - 0.5 + area / w_end
    v_tip = np.polyval(np.polyfit(cols, centre, 1), u_tip)
    return np.array([u_tip, v_tip])


@pytest.mark.parametrize("where", [(0.0, 0.0, -9.0), (1.5, -1.0, -8.0), (-1.0, 1.2, -10.0)])
def test_tip_position_matches_projection(stereo, where):
    """The vitrector side-on to each camera; its rendered tip within 1 px of the camera's projection."""
    r = stereo
    _reset(r)
    r.scene.set_tool("vitrector")
    tip = np.array(where)
    for cam in r.scene.microscope.cameras:
        ray = tip - cam.T_rig_cam[:3, 3]
        y_cam = cam.T_rig_cam[:3, 1]
        axis = np.cross(y_cam, ray)
        axis /= np.linalg.norm(axis)  # perpendicular to the ray and along the image's +u
        r.scene.set_instrument("vitrector", tip, axis)
        q_render = _tip_from_mask(_instrument_mask(r, cam.name))
        q = cam.project(tip)
        assert np.linalg.norm(q_render - q) < 1.0, (cam.name, q_render, q)


def test_torn_membrane_renders_with_hole(stereo, rig):
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    _pose_through_trocar(r, "light", "light_pipe", retina_point(R, 20.0, 160.0, 5.0))
    none = r.render_eye("left")
    intact = membrane_disc(R, center_polar_deg=4.0, extent_mm=2.5)
    c = intact["vertices"][0]
    torn = membrane_disc(R, center_polar_deg=4.0, extent_mm=2.5, hole=(float(c[0]), float(c[1]), 0.9))
    r.set_membrane(intact)
    node = r.scene.membrane_node
    n_nodes = len(r.scene.scene.mesh_nodes)
    img_intact = r.render_eye("left")
    r.set_membrane(torn)
    assert r.scene.membrane_node is node and len(r.scene.scene.mesh_nodes) == n_nodes  # refilled, not rebuilt
    assert r.scene.membrane.n_triangles < len(intact["triangles"])
    img_torn = r.render_eye("left")
    cam = r.scene.microscope.left
    uc, vc = cam.project(c)
    px_per_mm = cam.fx / cam.depth_mm(c)
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    rr = np.hypot(xx - uc, yy - vc) / px_per_mm
    hole = rr < 0.5
    ring = (rr > 1.5) & (rr < 2.2)

    def diff(a, b, m):
        return float(np.abs(a.astype(float) - b.astype(float))[m].mean())

    assert diff(img_intact, none, hole) > 8.0  # the membrane is visible
    assert diff(img_torn, none, hole) < 2.0  # through the hole one sees the bare retina
    assert diff(img_torn, img_intact, ring) < 2.0  # the rest of the membrane is still there
    _compare_references({"membrane_torn_left.png": img_torn[::2, ::2]})


def test_forceps_jaws_open(stereo, rig):
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    _pose_through_trocar(r, "tool", "forceps", retina_point(R, 3.0, 0.0, 1.5))
    closed = _instrument_mask(r, "left").sum()
    r.scene.set_jaw(1.0)
    opened = _instrument_mask(r, "left").sum()
    assert opened > closed + 20


def test_peel_view_matches_reference(stereo, rig):
    """The peel maneuver at 2 s, both eyes: the committed reference pair within its tolerance."""
    from mechanical.maneuvers import load_maneuver
    from mechanical.twin import VirtualRig

    r = stereo
    _reset(r)
    vr = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=0))
    for _ in range(2000):
        st = vr.step(1e-3)
    r.scene.set_eye(st.T_rig_eye[:3, :3])
    for trocar in ("light", "tool"):
        ip = st.instruments[trocar]
        r.scene.set_instrument(ip.name, ip.tip_mm, ip.axis)
    r.scene.set_jaw(st.instruments["tool"].jaw_opening)
    r.set_membrane(membrane_disc(rig.eye_radius_mm))
    views = r.render()
    _compare_references({f"peel_{eye}.png": views[eye][::2, ::2] for eye in ("left", "right")})


def _compare_references(images: dict[str, np.ndarray]) -> None:
    """Each image against its committed reference. With OCUSIM_UPDATE_REFERENCE=1 the references are rewritten and
    the test is skipped (an image compared with itself proves nothing); a missing reference fails."""
    if UPDATE:
        for name, img in images.items():
            write_png(REFERENCE / name, img)
        pytest.skip(f"reference updated: {', '.join(images)}")
    for name, img in images.items():
        _compare_reference(img, name)


def _compare_reference(img: np.ndarray, name: str) -> None:
    path = REFERENCE / name
    if not path.exists():
        pytest.fail(f"{name}: no reference image at {path}; regenerate it with OCUSIM_UPDATE_REFERENCE=1 "
                    f"python -m pytest tests/render/{Path(__file__).name} and review it before committing",
                    pytrace=False)
    ref = read_png(path)
    assert ref.shape == img.shape, name
    d = np.abs(ref.astype(int) - img.astype(int)).max(axis=2)
    assert d.mean() <= REF_MEAN_TOL, f"{name}: mean difference {d.mean():.2f} > {REF_MEAN_TOL}"
    assert (d > 40).mean() <= REF_OUTLIER_TOL, f"{name}: {(d > 40).mean():.4f} of pixels off by > 40"


def test_microscope_geometry():
    ms = Microscope(MicroscopeSettings(640, 480, baseline_mm=4.0, height_mm=36.0))
    # Both optical axes pass through the convergence point, which projects to the principal point.
    p = np.array([0.0, 0.0, 36.0 - ms.convergence_mm])
    for cam in ms.cameras:
        assert np.allclose(cam.project(p), [cam.cx, cam.cy], atol=1e-9)
    assert math.isclose(np.linalg.norm(ms.left.T_rig_cam[:3, 3] - ms.right.T_rig_cam[:3, 3]), 4.0)
    # The image's +u is the rig's +x, +v the rig's -y.
    q0 = ms.left.project(np.array([0.0, 0.0, -12.0]))
    assert ms.left.project(np.array([1.0, 0.0, -12.0]))[0] > q0[0]
    assert ms.left.project(np.array([0.0, 1.0, -12.0]))[1] < q0[1]
    zoomed = ms.with_settings(zoom=2.0)
    assert math.isclose(zoomed.left.fx, 2.0 * ms.left.fx)


def test_pupil_culling_changes_no_pixel(stereo, rig):
    """Drawing only the retina patches the pupil shows gives the image of drawing them all (the eye turned, so the
    pupil is off the axis), and leaves most of the retina out."""
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    a = math.radians(12.0)
    r.scene.set_eye(np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]]))
    _pose_through_trocar(r, "light", "light_pipe", retina_point(R, 20.0, 160.0, 5.0))
    culled = r.render()
    fr = r.gl.renderer
    kept = fr.cullers
    try:
        fr.cullers = {}
        full = r.render()
    finally:
        fr.cullers = kept
    for eye in ("left", "right"):
        assert np.array_equal(culled[eye], full[eye]), eye
    retina = r.scene.nodes["eye/retina"]
    culler = kept[retina.mesh]
    cam = r.scene.scene.get_pose(r.scene.nodes["camera/left"])[:3, 3]
    cam_eye = np.linalg.solve(r.scene.scene.get_pose(retina), np.append(cam, 1.0))[:3]
    drawn = sum(n for _, n in culler.face_runs(cam_eye))
    assert drawn < 0.6 * culler.chunks[-1]


def test_pupil_culling_is_chosen_by_renderer(stereo):
    """By default the pupil culling is on exactly on software GL (this machine's llvmpipe), off on a GPU."""
    name = stereo.gl.gl_renderer_name().lower()
    assert stereo.settings.pupil_culling is None
    assert ("llvmpipe" in name) == bool(stereo.gl.renderer.cullers)


def test_shadow_culling_draws_what_every_comparison_draws(stereo, rig):
    """The retina's patches that no caster's shadow can reach, drawn without the shadow's comparisons
    (render.footprint), give the image of drawing every patch with them; and some patches were drawn without."""
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    _pose_through_trocar(r, "tool", "forceps", retina_point(R, 3.0, 0.0, 1.2))
    _pose_through_trocar(r, "light", "light_pipe", retina_point(R, 18.0, 100.0, 5.0))
    fr = r.gl.renderer
    masks: list = []
    groups = fr._patch_groups

    def record(*args):
        out = groups(*args)
        masks.extend(m for m, _ in out)
        return out

    fr._patch_groups = record
    try:
        r.settings = RenderSettings(shadows=True, shadow_culling=True)
        culled = r.render()
        assert 0 in masks and any(m != 0 for m in masks), masks  # some patches without, some with comparisons
        assert fr._footprints and not any(fp is None or fp.empty for fp in fr._footprints)
        r.settings = RenderSettings(shadows=True, shadow_culling=False)
        full = r.render()
    finally:
        fr._patch_groups = groups
        _reset(r)
    for eye in ("left", "right"):
        d = np.abs(culled[eye].astype(int) - full[eye])
        assert d.max() <= 1 and d.mean() < 0.01, (eye, d.max(), d.mean())


def test_ilm_shadow_culling_and_its_patches_draw_what_the_sheet_alone_draws(stereo, rig, monkeypatch):
    """The stained ILM's patches that no caster's shadow can reach, drawn without the shadow's comparisons, give
    the image of drawing it whole with them (some patches drawn without, some with); and its triangles sorted into
    patches give the image of its triangles in the order given (a sheet on the retina does not overlap itself)."""
    import render.tissue as tissue

    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    _pose_through_trocar(r, "tool", "forceps", retina_point(R, 3.0, 0.0, 1.2))
    _pose_through_trocar(r, "light", "light_pipe", retina_point(R, 18.0, 100.0, 5.0))
    d = membrane_disc(R, center_polar_deg=2.0, extent_mm=4.0, rings=16, height_mm=0.02, hole=(-1.0, 0.5, 0.7))
    r.scene.stain_ilm("bbg")
    fr = r.gl.renderer
    masks: list = []
    groups = fr._patch_groups

    def record(mesh, culler, *args):
        out = groups(mesh, culler, *args)
        if isinstance(culler, tissue.SheetPatches):
            masks.extend(m for m, _ in out)
        return out

    try:
        for _ in range(2):  # added, then refilled
            r.set_ilm(MembraneArrays(d["vertices"], d["triangles"], d["detached"], 0))
        patches = r.scene.ilm.patches
        faces = r.scene.ilm_node.mesh.primitives[0].indices
        # The mesh's faces are the sheet's, each once, in patches of the grid's cells.
        assert sorted(map(tuple, faces.tolist())) == sorted(map(tuple, d["triangles"].tolist()))
        assert patches.chunks[0] == 0 and patches.chunks[-1] == len(faces) and len(patches.chunks) > 40
        fr._patch_groups = record
        r.settings = RenderSettings(shadows=True, shadow_culling=True)
        culled = r.render()
        assert 0 in masks and any(m != 0 for m in masks), masks
        r.settings = RenderSettings(shadows=True, shadow_culling=False)
        sorted_faces = r.render()
        # The triangles in the order given (one patch), a new topology so that they go up.
        monkeypatch.setattr(tissue.SheetPatches, "order", staticmethod(
            lambda v, t: (np.arange(len(t)), np.array([0, len(t)]))))
        r.set_ilm(MembraneArrays(d["vertices"], d["triangles"], d["detached"], 1))
        assert np.array_equal(r.scene.ilm_node.mesh.primitives[0].indices, d["triangles"])
        given = r.render()
    finally:
        fr._patch_groups = groups
        r.set_ilm(None)
        r.scene.stain_ilm(None)
        _reset(r)
    for eye in ("left", "right"):
        diff = np.abs(culled[eye].astype(int) - sorted_faces[eye])
        assert diff.max() <= 1 and diff.mean() < 0.01, (eye, diff.max(), diff.mean())
        assert np.array_equal(sorted_faces[eye], given[eye]), eye


def test_sheets_at_one_distance_blend_in_a_fixed_order(stereo, rig):
    """The ILM and the membrane share the eye's pose (one distance from the camera): the ILM is drawn first, under
    the membrane that grows on it, whatever order the scene's set of nodes comes in."""
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    disc = membrane_disc(R)
    sheet = MembraneArrays(disc["vertices"], disc["triangles"], disc["detached"], 0)
    r.set_membrane(sheet)
    r.set_ilm(sheet)
    r.scene.stain_ilm("bbg")
    try:
        sc = r.scene
        nodes = {n.name: n for n in sc.scene.mesh_nodes}
        cam = sc.scene.get_pose(sc.nodes["camera/left"])[:3, 3]
        order = [n.name for n in r.gl.renderer._view_order(sc.scene, cam, {})]
        assert "ilm" in nodes and "membrane" in nodes
        assert order.index("ilm") < order.index("membrane"), order
    finally:
        r.scene.stain_ilm(None)
        r.set_ilm(None)
        _reset(r)


def test_vertex_lit_meshes_interpolating_their_colour_look_as_with_each_lamps_terms(stereo, rig):
    """LIT_VERTEX_COLOR (the iris and sclera's whole colour interpolated from the vertices) against the lamps'
    terms interpolated one by one: the same image within a level but where vertex colours change inside a
    triangle, and the flag does pick other programs."""
    r = stereo
    _reset(r)
    R = rig.eye_radius_mm
    _pose_through_trocar(r, "tool", "forceps", retina_point(R, 3.0, 0.0, 1.2))
    _pose_through_trocar(r, "light", "light_pipe", retina_point(R, 18.0, 100.0, 5.0))
    fr = r.gl.renderer
    body = r.scene.nodes["eye/body"].mesh.primitives[0]
    try:
        fr.lit_vertex_color = True
        one = r.render()
        p_one = fr.programs.lit(body, 1, False, True, fr.shadow_taps, None, True)
        fr.lit_vertex_color = False
        apart = r.render()
        p_apart = fr.programs.lit(body, 1, False, True, fr.shadow_taps, None, False)
    finally:
        fr.lit_vertex_color = True
        _reset(r)
    assert p_one.pid != p_apart.pid
    for eye in ("left", "right"):
        d = np.abs(one[eye].astype(int) - apart[eye])
        assert d.mean() < 0.05 and (d > 2).mean() < 0.001, (eye, d.mean(), (d > 2).mean())
