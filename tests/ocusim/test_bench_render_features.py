"""The shader-feature variants that ``tests/device/render_profile.py --features`` times
(``ocusim.bench.render.SHADER_FEATURES``, :func:`ocusim.bench.render.shader_variant`).

References: each variant must take its feature out of the shaders as they are now (its text found once, or it would
time nothing), and what it draws is checked against what the feature does, not against the code's own output: a
shadow only takes light away, so without the shadow lookups no pixel is darker and the instruments' shadows go; with
every fragment one constant colour, every pixel the meshes cover is that colour.
"""

from __future__ import annotations

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

import render.programs  # noqa: E402
from ocusim.bench.render import SHADER_FEATURES, shader_variant  # noqa: E402
from render import EyeScene, Microscope, MicroscopeSettings, RenderSettings, StereoRenderer  # noqa: E402

W, H = 160, 120


def test_every_feature_applies_to_the_shaders_as_they_are(tmp_path):
    for k, name in enumerate(SHADER_FEATURES):
        d = shader_variant([name], tmp_path / str(k))
        changed = [f.name for f in d.iterdir() if f.read_text() != (render.programs.SHADER_DIR / f.name).read_text()]
        assert changed == ["mesh.frag"], name
    # all at once too (each text left for the others)
    shader_variant(list(SHADER_FEATURES), tmp_path / "all")


def test_bad_feature_names_and_stale_texts_say_what(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=r"shader feature 'shadows': one of 'soft shadow taps'"):
        shader_variant(["shadows"], tmp_path / "a")
    stale = dict(SHADER_FEATURES)
    stale["specular"] = ("x", (("mesh.frag", "no such line\n", ""),))
    monkeypatch.setattr("ocusim.bench.render.SHADER_FEATURES", stale)
    with pytest.raises(ValueError, match=r"'specular': 'no such line' found 0 times in mesh.frag"):
        shader_variant(["specular"], tmp_path / "b")


@pytest.fixture(scope="module")
def scene(rig):
    from mechanical.maneuvers import retina_point

    sc = EyeScene(rig, Microscope(MicroscopeSettings(W, H), rig.eye_radius_mm, rig.eye_center_mm), texture_px=256)
    R = rig.eye_radius_mm
    for name, polar, az in (("forceps", 3.0, 0.0), ("light_pipe", 9.0, 180.0)):
        tip = retina_point(R, polar, az, 1.5 if name == "forceps" else 5.0)
        p = rig.trocars["tool" if name == "forceps" else "light"]
        sc.set_instrument(name, tip, (tip - p) / np.linalg.norm(tip - p))
    return sc


def _draw(scene, shader_dir=None, monkeypatch=None) -> np.ndarray:
    if shader_dir is not None:
        monkeypatch.setattr(render.programs, "SHADER_DIR", shader_dir)
    with StereoRenderer(scene, RenderSettings(shadows=True)) as r:
        img = r.render()
    return np.concatenate([img["left"], img["right"]], axis=1).astype(int)


def test_without_shadow_lookups_nothing_is_darker_and_the_shadows_go(scene, tmp_path, monkeypatch):
    ours = _draw(scene)
    lit = _draw(scene, shader_variant(["shadow lookups"], tmp_path / "s"), monkeypatch)
    assert (lit >= ours - 1).all()
    brighter = (lit - ours).max(axis=-1) > 20
    assert brighter.sum() > 50  # the instruments' shadows, a few hundred pixels at this size


def test_every_fragment_variant_draws_its_constant_colour(scene, tmp_path, monkeypatch):
    ours = _draw(scene)
    flat = _draw(scene, shader_variant(["every fragment"], tmp_path / "f"), monkeypatch)
    colour = np.round(255 * np.array([0.5, 0.3, 0.2])).astype(int)
    covered = (np.abs(flat - colour).max(axis=-1) <= 1)
    assert covered.mean() > 0.5  # the eye fills the view
    assert (np.abs(ours - colour).max(axis=-1) <= 1).mean() < 0.05  # not so drawn by the unchanged shaders
