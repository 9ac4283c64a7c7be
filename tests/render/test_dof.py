"""Depth of field (render/dof.py): the circle of confusion against the Gaussian lens equation, edge widths of a
blurred step against the uniform disc of the thin-lens circle, the seed's summed-area-table levels against OpenCV and
kornia on the same input, and the bad inputs.

References are independent of the code under test: the blur circle worked out from the image distances of a real
thin lens (focal length, pixel pitch), the 10-90 % width of a uniform disc's edge-spread function integrated here,
OpenCV's and kornia's own filters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from render.dof import (
    DepthOfField,
    ThinLens,
    blur_levels,
    box_coc_px,
    circle_of_confusion_px,
    defocus_blur,
    defocus_blur_torch,
    level_boxes,
    linear_depth_mm,
)
from render.errors import RenderError

BOXES = (7, 13, 21)


def _width_10_90(profile: np.ndarray) -> float:
    p = (profile - profile.min()) / (profile.max() - profile.min())
    x = np.arange(len(p), dtype=float)
    return float(np.interp(0.9, p, x) - np.interp(0.1, p, x))


def _disc_width_10_90(c: float) -> float:
    """10-90 % width of the edge-spread function of a uniform disc of diameter ``c``: the share of the disc left of
    ``x`` is ``1/2 + (x sqrt(R^2 - x^2) + R^2 asin(x / R)) / (pi R^2)``."""
    R = c / 2.0
    x = np.linspace(-R, R, 200001)
    F = 0.5 + (x * np.sqrt(R * R - x * x) + R * R * np.arcsin(x / R)) / (math.pi * R * R)
    return float(np.interp(0.9, F, x) - np.interp(0.1, F, x))


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (5, 5), 1.5)


def test_circle_of_confusion_matches_a_real_thin_lens():
    # A 50 mm lens focused at 300 mm, aperture 8 mm, pixels of 5 um: the blur circle from the image distances.
    f_mm, s, A, pitch = 50.0, 300.0, 8.0, 0.005
    v_s = f_mm * s / (s - f_mm)
    focal_px = v_s / pitch  # the pinhole focal length of the image this lens makes on its sensor
    z = np.array([150.0, 250.0, 299.0, 300.0, 301.0, 400.0, 1000.0, 1e5])
    v_z = f_mm * z / (z - f_mm)
    expected = A * np.abs(v_z - v_s) / v_z / pitch
    got = circle_of_confusion_px(z, A, s, focal_px)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    assert got[3] == 0.0
    np.testing.assert_allclose(ThinLens(A, s, focal_px).coc_px(z), expected, rtol=1e-5)


def test_linear_depth_inverts_the_perspective_depth():
    n, f = 5.0, 400.0
    z = np.array([5.0, 20.0, 82.0, 399.0])
    P22, P23 = (f + n) / (n - f), 2 * f * n / (n - f)  # OpenGL's projection, eye z = -z
    ndc = (P22 * -z + P23) / z
    window = 0.5 * ndc + 0.5
    np.testing.assert_allclose(linear_depth_mm(window, n, f), z, rtol=1e-4)
    assert linear_depth_mm(np.float32(1.0), n, f) == pytest.approx(f)


# What each method's levels approximate the disc of the same second moment by, as the edge-spread function of the
# step below (a step of 200 levels between columns 119 and 120), sampled at the pixel centres: "sat" and "box" by a
# box of k pixels (each pixel the mean of the k around it), "gaussian" and "half" by a Gaussian of the box's variance
# (k^2 - 1) / 12 (render/dof.py's docstring).
_EDGE_X = np.arange(240.0)
_STEP = (_EDGE_X >= 120).astype(float)


def _box_edge(k: int) -> np.ndarray:
    return np.clip((_EDGE_X - 119.5 + k / 2.0) / k, 0.0, 1.0)


def _gaussian_edge(k: int) -> np.ndarray:
    s = math.sqrt((k * k - 1) / 12.0)
    j = np.arange(-int(6 * s) - 1, int(6 * s) + 2, dtype=float)
    g = np.exp(-0.5 * (j / s) ** 2)
    return np.interp(_EDGE_X - 120.0, j, np.cumsum(g) / g.sum(), left=0.0, right=1.0)  # sum of g(x - m), m >= 120


def _edge_model(method: str, c: float) -> np.ndarray:
    """The edge a circle ``c`` gets: the two levels whose circles bracket ``c`` (the image itself for 0), mixed
    linearly in ``c`` between their circles (the module docstring's second-moment rule)."""
    edge = _box_edge if method in ("sat", "box") else _gaussian_edge
    circles = [0.0] + [box_coc_px(k) for k in BOXES]
    levels = [_STEP] + [edge(k) for k in BOXES]
    i = min(int(np.searchsorted(circles, c, side="right")) - 1, len(BOXES) - 1)
    a = (c - circles[i]) / (circles[i + 1] - circles[i])
    return (1.0 - a) * levels[i] + a * levels[i + 1]


def _width_bounds(model: np.ndarray, dp: float) -> tuple[float, float]:
    """The least and the most 10-90 % width of an edge whose samples are each within ``dp`` of ``model``'s (both
    0..1, far ends exact): linear interpolation is monotone in the samples, so each crossing lies between those of
    ``model + dp`` and ``model - dp``."""
    x = np.arange(len(model), dtype=float)

    def at(level: float, p: np.ndarray) -> float:
        return float(np.interp(level, p, x))

    up, down = model + dp, model - dp
    return at(0.9, up) - at(0.1, down), at(0.9, down) - at(0.1, up)


# Each sample of a blurred edge may be off its model by: half a level for each rounding to uint8 (the level, the
# blend) and up to a level for OpenCV's 8-bit fixed-point kernels (GaussianBlur, sepFilter2D, resize): 2 of the
# step's 200 levels.
_QUANT = 2.0 / 200.0
# On a level, against the disc itself: the 10-90 % width of a box of k is 0.8 k, of the disc of the same second
# moment (c = sqrt(4 (k^2 - 1) / 3)) 0.687 c, so the box is within 2 % of the disc for k >= 7; a Gaussian's is
# 2.563 sigma = 0.641 c, 6.7 % under the disc's. Add what the sampled kernels, the rounding and (for "half") the
# doubling's interpolation may move a 5.5 px width (_width_bounds: about 0.1 px for the box, 2 %; 0.3 px for the
# Gaussians, 5 %): the box is within 4 % of the disc, the Gaussian within 12 % ("half"'s levels are Gaussians too).
_DISC_REL = {"sat": 0.04, "box": 0.04, "gaussian": 0.12, "half": 0.12}


@pytest.mark.parametrize("method", ["sat", "box", "gaussian", "half"])
def test_blur_is_zero_in_focus_and_grows_with_defocus(method):
    img = np.zeros((48, 240, 3), np.uint8)
    img[:, 120:] = 200
    lens = ThinLens(aperture_mm=6.0, focus_mm=80.0, focal_px=1500.0)
    K = lens.aperture_mm * lens.focal_px / lens.focus_mm

    def depth_for(c: float) -> float:  # the depth beyond focus whose circle is c
        return K * lens.focus_mm / (K - c)

    sharp = DepthOfField(method, BOXES)(img, np.full((48, 240), lens.focus_mm, np.float32), lens)
    np.testing.assert_array_equal(sharp, img)
    on_level = {box_coc_px(k) for k in BOXES}
    cs = [1.0, 3.0, box_coc_px(7), 11.0, box_coc_px(13), 19.0, box_coc_px(21)]
    widths = []
    for c in cs:
        depth = np.full((48, 240), depth_for(c), np.float32)
        out = DepthOfField(method, BOXES)(img, depth, lens)
        widths.append(_width_10_90(out[24, :, 1].astype(float)))
    assert all(b > a for a, b in zip(widths, widths[1:], strict=False)), widths
    base = _width_10_90(img[24, :, 1].astype(float))
    assert widths[0] > base
    level_width = dict(zip([0.0] + cs, [base] + widths, strict=True))
    circles = sorted(on_level | {0.0})
    for c, w in zip(cs, widths, strict=True):
        model = _edge_model(method, c)
        dp = _QUANT
        if method == "half":
            # Its blurred levels come back from half resolution by linear interpolation between samples 2 px apart:
            # off the smooth edge by up to h^2 / 8 max|f''| (h = 2), f'' the model's second difference.
            blurred_share = 1.0 if c >= min(on_level) else c / min(on_level)
            dp += blurred_share * 4.0 / 8.0 * np.abs(np.diff(model, 2))[np.abs(_EDGE_X[1:-1] - 119.5) > 1].max()
        lo_w, hi_w = _width_bounds(model, dp)
        # The method's own kernel, mixed between levels as the module docstring says.
        assert lo_w <= w <= hi_w, (c, w, _width_10_90(model), lo_w, hi_w)
        if c in on_level:
            # On a level, the blur is that level's: near the disc's as the method's kernel is (_DISC_REL).
            disc = _disc_width_10_90(c)
            assert w == pytest.approx(disc, rel=_DISC_REL[method]), (c, w, disc)
        else:
            # Between levels, two levels mixed: a mixture of two edges about the same point crosses each share
            # between where they do, so its width lies between the neighbouring levels' measured widths.
            lo = max(x for x in circles if x < c)
            hi = min(x for x in circles if x > c)
            assert level_width[lo] < w < level_width[hi], (c, w, level_width[lo], level_width[hi])


def test_sat_levels_equal_opencv_box_levels():
    img = _textured(97, 131)
    sat = blur_levels(img, BOXES, "sat")
    box = blur_levels(img, BOXES, "box")
    for a, b in zip(sat, box, strict=True):
        assert np.abs(a.astype(int) - b).max() <= 1
    # And the box levels are the mean over the box (borders replicated), worked out here at one pixel.
    y, x = 50, 60  # the 13 px level
    assert abs(int(box[1][y, x, 0]) - img[y - 6:y + 7, x - 6:x + 7, 0].mean()) <= 0.5 + 1e-9


def test_sat_opencv_and_kornia_agree_on_the_same_input():
    torch = pytest.importorskip("torch")
    img = _textured(120, 160, seed=1)
    coc = np.tile(np.linspace(0.0, 30.0, 160, dtype=np.float32), (120, 1))
    coc[:40] = 5.0
    t_img = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    t_coc = torch.from_numpy(coc)[None, None]
    kb = defocus_blur_torch(t_img, t_coc, BOXES, "box")[0].permute(1, 2, 0).round().numpy()
    kg = defocus_blur_torch(t_img, t_coc, BOXES, "gaussian")[0].permute(1, 2, 0).round().numpy()
    sat = defocus_blur(img, coc, BOXES, "sat")
    box = defocus_blur(img, coc, BOXES, "box")
    gau = defocus_blur(img, coc, BOXES, "gaussian")
    assert np.abs(sat.astype(int) - box).max() <= 1
    assert np.abs(kb - box).max() <= 2 and np.abs(kb - box).mean() < 0.3
    assert np.abs(kg - gau).max() <= 2 and np.abs(kg - gau).mean() < 0.3
    # The two kernels differ in look, not in the amount of blur: close on the whole, not equal.
    assert 0.3 < np.abs(box.astype(int) - gau).mean() < 6.0
    # The class's kornia path on numpy frames gives the same.
    lens = ThinLens(4.0, 80.0, 1000.0)
    depth = np.full((120, 160), 95.0, np.float32)
    a = DepthOfField("kornia", BOXES, device="cpu")(img, depth, lens)
    b = DepthOfField("box", BOXES)(img, depth, lens)
    assert np.abs(a.astype(int) - b).max() <= 2
    # Over a part of the frame (only it goes to the device), the same as OpenCV's over that part.
    roi = (30, 20, 90, 70)
    a = DepthOfField("kornia", BOXES, device="cpu")(img, depth, lens, roi)
    b = DepthOfField("box", BOXES)(img, depth, lens, roi)
    assert np.abs(a.astype(int) - b).max() <= 2
    np.testing.assert_array_equal(a[:20], img[:20])


def test_half_resolution_levels_match_the_full_ones_where_it_counts():
    """The "half" method against the full-resolution box levels on the same input: pixels in focus are the
    frame's own and over a ramp of circles the two differ by little on the whole (its blur against the disc's is
    in test_blur_is_zero_in_focus_and_grows_with_defocus)."""
    img = _textured(120, 160, seed=4)
    ramp = np.tile(np.linspace(0.0, 30.0, 160, dtype=np.float32), (120, 1))
    ramp[:30] = 0.0
    half = defocus_blur(img, ramp, BOXES, "half")
    box = defocus_blur(img, ramp, BOXES, "box")
    np.testing.assert_array_equal(half[ramp == 0.0], img[ramp == 0.0])
    d = np.abs(half.astype(int) - box)
    assert d.mean() < 1.5 and np.percentile(d, 99) <= 8, (d.mean(), np.percentile(d, 99))
    # Odd sizes and a part of the frame (the roi's neighbourhood read as for the others).
    odd = _textured(97, 131, seed=5)
    coc = np.full((97, 131), 15.0, np.float32)
    whole = defocus_blur(odd, coc, BOXES, "half")
    part = defocus_blur(odd, coc, BOXES, "half", roi=(30, 20, 100, 80))
    assert np.abs(part[20:80, 30:100].astype(int) - whole[20:80, 30:100]).max() <= 2
    np.testing.assert_array_equal(part[:20], odd[:20])


def test_roi_blurs_only_inside_and_as_the_whole_frame_does():
    img = _textured(120, 160, seed=2)
    coc = np.full((120, 160), 12.0, np.float32)
    full = defocus_blur(img, coc, BOXES, "box")
    part = defocus_blur(img, coc, BOXES, "box", roi=(40, 30, 100, 90))
    np.testing.assert_array_equal(part[30:90, 40:100], full[30:90, 40:100])
    outside = np.ones((120, 160), bool)
    outside[30:90, 40:100] = False
    np.testing.assert_array_equal(part[outside], img[outside])


def test_level_boxes_scale_with_the_width():
    assert level_boxes(640) == (7, 13, 21)
    assert level_boxes(1280) == (15, 27, 43)
    b = level_boxes(100)
    assert all(k % 2 == 1 for k in b) and list(b) == sorted(set(b))


def test_bad_inputs_are_named():
    img = np.zeros((10, 12, 3), np.uint8)
    with pytest.raises(RenderError, match="coc_px of shape"):
        defocus_blur(img, np.zeros((10, 11), np.float32))
    with pytest.raises(RenderError, match="NaN"):
        defocus_blur(img, np.full((10, 12), np.nan, np.float32))
    with pytest.raises(RenderError, match="method 'fast'"):
        defocus_blur(img, np.ones((10, 12), np.float32), BOXES, "fast")
    with pytest.raises(RenderError, match="uint8"):
        defocus_blur(img.astype(np.float32), np.ones((10, 12), np.float32))
    with pytest.raises(RenderError, match="boxes_px"):
        defocus_blur(img, np.ones((10, 12), np.float32), (7, 6))
    with pytest.raises(RenderError, match="aperture_mm"):
        ThinLens(0.0, 80.0, 1000.0)
    with pytest.raises(RenderError, match="focus_mm"):
        ThinLens(3.0, math.nan, 1000.0)
    with pytest.raises(RenderError, match="method 'x'"):
        DepthOfField("x")


@pytest.mark.parametrize("near, far, focus", [(50.0, 400.0, 150.0), (5.0, 60.0, 5.0), (20.0, 300.0, 299.0)])
def test_coc_of_the_depth_buffer_is_the_thin_lens_at_its_depth(near, far, focus):
    """Straight from the window depth (three passes) as from the depth in mm (float64 here): the planes, the
    focus's own depth (0), and depths either side of it."""
    lens = ThinLens(aperture_mm=2.5, focus_mm=focus, focal_px=1100.0)
    rng = np.random.default_rng(7)
    d_focus = far * (1.0 - near / focus) / (far - near)
    d = np.concatenate([[0.0, 1.0, d_focus], rng.uniform(0.0, 1.0, 2047), 1.0 - rng.uniform(0.0, 1e-3, 500)])
    d = d.astype(np.float32).reshape(50, -1)
    z = near * far / (far - (far - near) * d.astype(np.float64))
    expected = 2.5 * 1100.0 * np.abs(z - focus) / (z * focus)
    got = lens.coc_of_depth_buffer(d, near, far)
    assert got.dtype == np.float32 and got.shape == d.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4 * expected.max())
    assert got.flat[2] < 1e-3 * expected.max()  # in focus
    # What the depth in mm gives, within float32's rounding.
    old = lens.coc_px(linear_depth_mm(d, near, far))
    np.testing.assert_allclose(got, old, rtol=1e-4, atol=1e-4 * expected.max())


def test_blur_of_the_depth_buffer_is_the_blur_of_its_depth():
    """DepthOfField.of_depth_buffer blurs as the call with the linearised depth does (a level's mix may round one
    grey level the other way)."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    near, far = 50.0, 400.0
    yy, xx = np.mgrid[0:120, 0:160]
    d = (0.9 + 0.1 * (xx / 160.0) * (yy / 120.0)).astype(np.float32)  # in focus at one corner, blurred at another
    lens = ThinLens(2.5, 60.0, 900.0)
    for method in ("half", "box", "sat"):
        dof = DepthOfField(method)
        a = dof.of_depth_buffer(img, d, near, far, lens)
        b = dof(img, linear_depth_mm(d, near, far), lens)
        diff = np.abs(a.astype(int) - b)
        assert diff.max() <= 1 and (diff > 0).mean() < 0.01, (method, diff.max(), (diff > 0).mean())
        assert np.abs(a.astype(int) - img).mean() > 5  # it did blur
