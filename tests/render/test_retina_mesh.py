"""The retina's tessellation (render.eye.retina_mesh_even at render.scene.RETINA_SPACING_MM): a valid mesh close to
its sphere, and the view through the pupil as the finer grid it replaced (72 x 128) drew it."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from render.errors import SceneError
from render.eye import EyeAnatomy, MeshData, retina_mesh, retina_mesh_even

OLD_GRID = (72, 128)  # the retina's mesh before issue 15's live-view work


def _deepest_mm(m: MeshData, radius_mm: float, within_deg: float) -> float:
    """How far inside its sphere the mesh's triangles reach (barycentric samples of every face, a tenth apart),
    over the faces whose centre lies within ``within_deg`` of the posterior pole; mm."""
    g = np.stack(np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11)), -1).reshape(-1, 2)
    g = g[g.sum(axis=1) <= 1.0 + 1e-9]
    bary = np.c_[g, 1.0 - g.sum(axis=1)]
    v = m.vertices[m.faces]
    p = np.einsum("kj,mjd->mkd", bary, v)
    inside = radius_mm - np.linalg.norm(p, axis=2).min(axis=1)
    polar = np.degrees(np.arccos(np.clip(-v[:, :, 2].mean(axis=1) / radius_mm, -1, 1)))
    return float(inside[polar < within_deg].max())


@pytest.mark.parametrize("radius_mm", [12.0, 10.5])
def test_even_retina_mesh_is_the_shell(radius_mm):
    """The even mesh covers the shell to the iris root (its area the cap's, 2 pi R^2 (1 - cos cut), less the
    chords' deficit), every face wound towards the centre, every vertex used, its edges within a factor of two of
    the spacing (no slivers), the patches covering the faces."""
    from render.scene import RETINA_SPACING_MM as s

    an = EyeAnatomy.for_radius(radius_mm)
    m = retina_mesh_even(an, s)
    v = m.vertices[m.faces]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    cap = 2.0 * math.pi * radius_mm**2 * (1.0 - math.cos(an.cut_polar_rad))
    assert 0.5 * np.linalg.norm(cross, axis=1).sum() == pytest.approx(cap, rel=2e-3)
    assert (np.einsum("ij,ij->i", cross, -v.mean(axis=1)) > 0).all()  # counter-clockwise seen from inside
    assert np.array_equal(np.unique(m.faces), np.arange(len(m.vertices)))
    assert np.allclose(np.linalg.norm(m.vertices, axis=1), radius_mm)
    edges = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2)
    assert edges.min() > 0.5 * s and edges.max() < 2.0 * s
    assert m.chunks[0] == 0 and m.chunks[-1] == len(m.faces) and (np.diff(m.chunks) > 0).all()
    # uv: the azimuthal map of each vertex's direction (render.eye's module docstring).
    theta = np.arccos(np.clip(-m.vertices[:, 2] / radius_mm, -1, 1))
    rho = np.hypot(m.uv[:, 0] - 0.5, m.uv[:, 1] - 0.5) * 2.0
    from render.eye import map_rho

    assert np.allclose(rho, map_rho(theta), atol=1e-6)


def test_retina_mesh_stays_under_the_sheets_above_it():
    """The scene's retina keeps half of the ILM's gap (0.02 mm above the retina, the benchmark's sheet; the depth
    buffer resolves some 1e-4 mm at the microscope's distance) where the sheets lie (25 degrees about the pole) and
    everywhere, and reaches less than a quarter of the aiming spot's lift inside its sphere; the bound of
    retina_mesh_even's docstring (spacing^2 / (4 R)) holds to 10 %; it has fewer faces than the old grid where the
    view through the pupil looks (40 degrees about the pole)."""
    from render.scene import AIM_LIFT_MM, RETINA_SPACING_MM

    R = 12.0
    an = EyeAnatomy.for_radius(R)
    m = retina_mesh_even(an, RETINA_SPACING_MM)
    assert _deepest_mm(m, R, 25.0) <= 0.02 / 2
    everywhere = _deepest_mm(m, R, 180.0)
    assert everywhere <= AIM_LIFT_MM / 4
    assert everywhere <= 1.1 * RETINA_SPACING_MM**2 / (4 * R)
    old = retina_mesh(an, *OLD_GRID)

    def near_pole(mesh):
        c = mesh.vertices[mesh.faces].mean(axis=1)
        return int((np.degrees(np.arccos(np.clip(-c[:, 2] / np.linalg.norm(c, axis=1), -1, 1))) < 40.0).sum())

    assert near_pole(m) < 0.5 * near_pole(old)


@pytest.mark.parametrize("grid", [(4, 64), (48, 8), (48, 95), ("a", 96), 48, "default"])
def test_retina_grid_bad_values(rig, grid):
    from render import EyeScene, Microscope, MicroscopeSettings

    ms = Microscope(MicroscopeSettings(64, 48), rig.eye_radius_mm, rig.eye_center_mm)
    with pytest.raises(SceneError, match="retina_grid"):
        EyeScene(rig, ms, texture_px=256, retina_grid=grid)


def _live_views(rig, grid, shadows: bool) -> dict[str, np.ndarray]:
    """The live look (ocusim run's: a 1024 px texture, the lamp's shadow, the membrane) of the peel maneuver at 2 s,
    640 x 480 a view, with the retina of ``grid`` (EyeScene's ``retina_grid``)."""
    from mechanical.maneuvers import load_maneuver
    from mechanical.twin import VirtualRig
    from render import EyeScene, Microscope, MicroscopeSettings, RenderSettings, StereoRenderer
    from render.tissue import membrane_disc

    vr = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=0))
    for _ in range(2000):
        st = vr.step(1e-3)
    sc = EyeScene(rig, Microscope(MicroscopeSettings(640, 480), rig.eye_radius_mm, rig.eye_center_mm),
                  texture_px=1024, retina_grid=grid)
    sc.set_eye(st.T_rig_eye[:3, :3])
    for trocar in ("light", "tool"):
        ip = st.instruments[trocar]
        sc.set_instrument(ip.name, ip.tip_mm, ip.axis)
    sc.set_jaw(st.instruments["tool"].jaw_opening)
    with StereoRenderer(sc, RenderSettings(shadows=shadows)) as r:
        r.set_membrane(membrane_disc(rig.eye_radius_mm))
        r.render()
        return {k: v.copy() for k, v in r.render().items()}


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(((a.astype(float) - b.astype(float)) ** 2).mean())
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def _off_by(old: np.ndarray, new: np.ndarray) -> float:
    """How far ``new`` lies outside the range of ``old`` over each pixel's 3x3 neighbourhood, grey levels (0: every
    pixel of ``new`` is within the values that ``old`` has within a pixel of it: features moved by a pixel at most)."""
    import cv2

    k = np.ones((3, 3), np.uint8)
    a, b = old.astype(np.float32), new.astype(np.float32)
    return float(np.maximum(cv2.erode(a, k) - b, b - cv2.dilate(a, k)).max())


@pytest.mark.parametrize("shadows", [False, True])
def test_live_view_as_the_finer_retina_drew_it(rig, shadows):
    """The live view with the scene's retina against the old 72 x 128 mesh, both eyes, 640 x 480. The texture's map is
    interpolated over coarser triangles (its uv are linear over each one), so a vessel's edge may move by a fraction
    of a pixel, and that pixel change by the edge's contrast: each pixel of the new view lies within 6 grey levels
    (the display's square root steepens a dark edge) of the old view's values within a pixel of it, and the mean
    difference stays under a tenth of a grey level. With the shadow: its 4 taps are dithered by where a fragment
    falls in the shadow map (render/shaders/mesh.frag), so a surface moved by microns changes single penumbra
    pixels by up to the dither's amplitude; the picture seen (box-filtered over 5x5 pixels, the grain's size) holds
    to the same bound, and the mean to a fifth of a level."""
    import cv2

    old = _live_views(rig, OLD_GRID, shadows)
    new = _live_views(rig, None, shadows)
    out = os.environ.get("OCUSIM_TEST_IMAGES")
    for eye in ("left", "right"):
        a, b = old[eye], new[eye]
        d = np.abs(a.astype(int) - b.astype(int)).max(axis=2)
        if out:  # the pictures, for a person to look at (OCUSIM_TEST_IMAGES=DIR)
            Path(out).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(Path(out) / f"retina_{eye}_shadows{int(shadows)}_old.png"), a[..., ::-1])
            cv2.imwrite(str(Path(out) / f"retina_{eye}_shadows{int(shadows)}_new.png"), b[..., ::-1])
            cv2.imwrite(str(Path(out) / f"retina_{eye}_shadows{int(shadows)}_diff_x20.png"),
                        np.clip(d * 20, 0, 255).astype(np.uint8))
    for eye in ("left", "right"):
        a, b = old[eye], new[eye]
        assert not np.array_equal(a, b), "the meshes drew the same picture: the test compares nothing"
        mean = float(np.abs(a.astype(float) - b.astype(float)).mean())
        if shadows:
            a, b = (cv2.blur(x.astype(np.float32), (5, 5)) for x in (a, b))
        assert _off_by(a, b) <= 6.0, f"{eye}: {_off_by(a, b):.1f} grey levels outside the old view's neighbourhood"
        assert mean <= (0.2 if shadows else 0.1), f"{eye}: mean difference {mean:.3f}"
