"""The soft shadow's taps (render/shaders/mesh.frag, ``RenderSettings.shadow_taps``): 16 taps give the light pipe's
penumbra without the 4 taps' grain, and the same shadow.

The shadow is measured as the image with shadows over the same image without them (each pixel's share of the
pipe's light that reaches it): its grain is its difference from its own 3 x 3 mean, its shape its 9 x 9 mean; the
reference is the 4-tap shadow (the renderer's choice on a CPU), whose mean shape the tests elsewhere hold
(tests/render/test_render.py: present, absent, moving with the pipe).
"""

from __future__ import annotations

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.maneuvers import retina_point  # noqa: E402
from render import EyeScene, Microscope, MicroscopeSettings, RenderSettings, StereoRenderer  # noqa: E402
from render.errors import SceneError  # noqa: E402

W, H = 320, 240


@pytest.fixture(scope="module")
def shots(rig):
    """The gallery's first view (through the pupil, the standard light pipe, the forceps over the retina) drawn
    with shadows off, and on with 4 and 16 taps: their luma (H, W) float."""
    R = rig.eye_radius_mm
    sc = EyeScene(rig, Microscope(MicroscopeSettings(W, H), R, rig.eye_center_mm), texture_px=512)

    def pose(trocar: str, name: str, tip: np.ndarray, aim: np.ndarray | None = None) -> None:
        axis = (tip - rig.trocars[trocar]) if aim is None else (aim - tip)
        sc.set_instrument(name, tip, axis / np.linalg.norm(axis))

    pose("light", "light_pipe", retina_point(R, 20.0, 160.0, 5.0), retina_point(R, 2.0, 0.0, 0.0))
    sc.set_tool("forceps")
    pose("tool", "forceps", retina_point(R, 5.5, 182.0, 1.2))
    out = {}
    with StereoRenderer(sc, RenderSettings(shadows=True)) as r:
        for key, settings in (("off", RenderSettings(shadows=False)), (4, RenderSettings(shadows=True,
                                                                                           shadow_taps=4)),
                              (16, RenderSettings(shadows=True, shadow_taps=16))):
            r.settings = settings
            out[key] = r.render_eye("left").astype(float) @ [0.299, 0.587, 0.114]
        with pytest.raises(SceneError, match=r"shadow_taps = 12: one of 4, 8, 16"):
            r.settings = RenderSettings(shadows=True, shadow_taps=12)
    return out


def _box(a: np.ndarray, k: int) -> np.ndarray:
    import cv2

    return cv2.blur(a.astype(np.float32), (k, k), borderType=cv2.BORDER_REPLICATE)


def test_sixteen_taps_draw_the_penumbra_without_the_grain_and_the_same_shadow(shots):
    lit = shots["off"] > 40.0  # well lit without the shadow
    f4 = np.where(lit, shots[4] / np.maximum(shots["off"], 1.0), np.nan)
    f16 = np.where(lit, shots[16] / np.maximum(shots["off"], 1.0), np.nan)
    filled4, filled16 = np.nan_to_num(f4, nan=1.0), np.nan_to_num(f16, nan=1.0)
    inner = _box(lit.astype(np.float32), 9) > 0.999  # clear of the unlit parts' edges
    shade = _box(filled16, 9)
    penumbra = inner & (shade > 0.15) & (shade < 0.85)
    assert penumbra.sum() > 500  # the pipe's soft shadow of the forceps' shaft
    grain4 = np.abs(filled4 - _box(filled4, 3))[penumbra].mean()
    grain16 = np.abs(filled16 - _box(filled16, 3))[penumbra].mean()
    assert grain16 < 0.6 * grain4, (grain16, grain4)  # (0.019 against 0.048 of the light)
    # the same shadow: its mean shape within a tenth of the light, its umbra and the lit retina as the 4 taps'
    assert np.abs(_box(filled16, 9) - _box(filled4, 9))[penumbra].mean() < 0.05
    assert np.abs(_box(filled16, 9) - _box(filled4, 9))[inner].max() < 0.15
    whole = inner & (_box(filled4, 9) > 0.98)
    assert whole.sum() > 5000 and np.abs(filled16 - filled4)[whole].mean() < 0.01
