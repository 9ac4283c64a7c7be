"""Spot detection, against mrcal's projection of the twin's true LEDs and against hand-built Gaussian spots."""

from __future__ import annotations

import sys

import mrcal
import numpy as np
import pytest
from scipy.special import erf

from mechanical.maneuvers import load_maneuver
from mechanical.twin import VirtualRig
from mechanical.virtual_cameras import SensorSpec, VirtualCameras
from tracking.errors import MissingExtraError, TrackingError
from tracking.spots import SPOT_COLUMNS, detect_spots, estimate_background
from tracking.spots_torch import detect_spots_batch

SIGMA_PX = 1.3
LEVEL, NOISE = 60.0, 6.0  # counts: the default sensor's background and noise (SensorSpec)


@pytest.fixture
def torch():
    """torch, or a skip when it is not installed (it comes with the gpu extra)."""
    return pytest.importorskip("torch", reason="the batched detector needs torch: the gpu extra (uv sync --extra gpu)")


@pytest.fixture(scope="module")
def twin_frames(rig):
    """Frames of the peel maneuver from the twin: a list of (image (H, W) uint16, truth (n, 2) px) per camera view.

    The truth is projected here with mrcal from the LED positions and the rig's camera models, for the LEDs the twin
    reports as visible.
    """
    vr = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm))
    out = []
    for k in range(3):
        state = vr.step(1e-3)
        for _ in range(40 * k):
            state = vr.step(1e-3)
        for frame in VirtualCameras(rig, seed=11 + k).observe(state, k, 0.0, images=True):
            model = rig.cameras[frame.camera].model
            names = [n for n, why in frame.reason.items() if why == "visible"]
            p_rig = np.array([state.leds[n] for n in names]).reshape(-1, 3)
            p_cam = mrcal.transform_point_rt(model.extrinsics_rt_fromref(), p_rig)
            out.append((frame.image, mrcal.project(p_cam, *model.intrinsics()).reshape(-1, 2)))
    return out


def _match(spots: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per truth point, the error (2,) px of the nearest detected spot."""
    d = np.linalg.norm(spots[None, :, :2] - truth[:, None, :], axis=2)
    return spots[np.argmin(d, axis=1), :2] - truth


def _pixel_gaussian(n: int, mu: float, sigma: float) -> np.ndarray:
    k = 1.0 / (np.sqrt(2.0) * sigma)
    x = np.arange(n)
    return 0.5 * (erf((x + 0.5 - mu) * k) - erf((x - 0.5 - mu) * k))


def _render(shape: tuple[int, int], spots: list[tuple[float, float, float]], rng: np.random.Generator | None,
            full_scale: float = 4095.0) -> np.ndarray:
    """(H, W) uint16 frame of pixel-integrated Gaussian spots (u, v px, flux counts) on the background, with noise."""
    h, w = shape
    img = np.full(shape, LEVEL)
    for u, v, flux in spots:
        img += flux * np.outer(_pixel_gaussian(h, v, SIGMA_PX), _pixel_gaussian(w, u, SIGMA_PX))
    if rng is not None:
        img = img + rng.normal(0.0, NOISE, size=shape) + rng.normal(0.0, 1.0, size=shape) * np.sqrt(
            np.maximum(img - LEVEL, 0.0) / 2.0)
    return np.clip(np.rint(img), 0, full_scale).astype(np.uint16)


# Spots 1 to 3 px from every border, and interior ones, on a 200 x 160 frame.
BORDER_SPOTS = [(1.0, 40.3, 8000.0), (2.4, 100.7, 8000.0), (60.2, 1.2, 8000.0), (120.6, 2.9, 8000.0),
                (198.0, 70.4, 8000.0), (196.6, 130.1, 8000.0), (80.5, 158.0, 8000.0), (150.3, 156.4, 8000.0),
                (1.5, 157.7, 8000.0), (50.37, 50.81, 8000.0), (100.5, 80.5, 8000.0), (140.12, 110.66, 3000.0)]


def test_columns():
    assert SPOT_COLUMNS == ("u", "v", "flux", "area")


def test_twin_frames_match_mrcal_projection(twin_frames):
    errors = []
    for image, truth in twin_frames:
        spots = detect_spots(image)
        assert spots.shape == (len(truth), 4)
        assert np.all(np.diff(spots[:, 1]) >= 0), "raster order"
        errors.append(_match(spots, truth))
    errors = np.concatenate(errors)
    assert len(errors) >= 20
    assert np.sqrt(np.mean(np.sum(errors**2, axis=1))) < 0.05


def test_flux_and_area_are_plausible(twin_frames):
    image, _ = twin_frames[0]
    spots = detect_spots(image)
    # The twin's spots carry thousands to tens of thousands of counts, over tens of pixels above 6 sigma.
    assert np.all((spots[:, 2] > 2000) & (spots[:, 2] < 60000))
    assert np.all((spots[:, 3] >= 10) & (spots[:, 3] < 120))


def test_hand_built_spots_unbiased_including_border():
    rng = np.random.default_rng(3)
    truth = np.array([(u, v) for u, v, _ in BORDER_SPOTS])
    noiseless = detect_spots(_render((160, 200), BORDER_SPOTS, None), background=(LEVEL, NOISE))
    assert noiseless.shape == (len(BORDER_SPOTS), 4)
    assert np.abs(_match(noiseless, truth)).max() < 0.02
    errors = []
    for _ in range(30):
        spots = detect_spots(_render((160, 200), BORDER_SPOTS, rng))
        assert spots.shape == (len(BORDER_SPOTS), 4)
        errors.append(_match(spots, truth))
    bias = np.mean(errors, axis=0)
    assert np.abs(bias).max() < 0.02, bias


def test_border_fit_beats_plain_centroid():
    """The fit matters: a plain centroid of the clipped window of a spot 1 px from the border is off by > 0.1 px."""
    img = _render((40, 40), [(1.0, 20.0, 8000.0)], None)
    window = img[15:26, 0:7].astype(float) - LEVEL
    plain_u = (window.sum(axis=0) @ np.arange(7)) / window.sum()
    assert abs(plain_u - 1.0) > 0.1
    spots = detect_spots(img, background=(LEVEL, NOISE))
    assert abs(spots[0, 0] - 1.0) < 0.01


def test_saturated_spots():
    rng = np.random.default_rng(5)
    truth = np.array([(30.3, 40.7), (80.62, 20.15), (1.7, 30.4)])
    errors = []
    for _ in range(10):
        img = _render((60, 100), [(u, v, 300000.0) for u, v in truth], rng)
        assert (img == 4095).sum() > 20, "the spots should saturate"
        spots = detect_spots(img)
        assert spots.shape == (3, 4)
        errors.append(_match(spots, truth))
    assert np.abs(np.mean(errors, axis=0)).max() < 0.02


def test_close_spots():
    # 8 px apart: their above-threshold regions do not touch, so two spots; each window still holds the other's
    # faint (below-threshold) tail, which pulls the centroids together by a few hundredths of a pixel.
    apart = [(40.2, 30.6, 10000.0), (48.2, 30.1, 10000.0)]
    spots = detect_spots(_render((60, 90), apart, None), background=(LEVEL, NOISE))
    assert spots.shape == (2, 4)
    assert np.abs(_match(spots, np.array([s[:2] for s in apart]))).max() < 0.05
    # 12 px apart: no measurable pull.
    apart = [(40.2, 30.6, 10000.0), (52.2, 30.1, 10000.0)]
    spots = detect_spots(_render((60, 90), apart, None), background=(LEVEL, NOISE))
    assert np.abs(_match(spots, np.array([s[:2] for s in apart]))).max() < 0.005
    # 2 px apart: one component, one spot at the flux-weighted mean of the pair.
    merged = [(40.0, 30.0, 10000.0), (42.0, 30.0, 10000.0)]
    spots = detect_spots(_render((60, 90), merged, np.random.default_rng(9)))
    assert spots.shape == (1, 4)
    assert np.allclose(spots[0, :2], (41.0, 30.0), atol=0.05)


def test_batch_agrees_with_single_frame(twin_frames, torch):
    images = np.stack([im for im, _ in twin_frames])
    for batch in (images, images.astype(np.float32)):
        out = detect_spots_batch(batch, device="cpu")
        assert len(out) == len(images)
        for image, spots_b in zip(batch, out, strict=True):
            spots = detect_spots(image)
            assert spots_b.shape == spots.shape
            assert np.abs(spots_b[:, :2] - spots[:, :2]).max() < 0.01
            assert np.array_equal(spots_b[:, 3], spots[:, 3])
            assert np.allclose(spots_b[:, 2], spots[:, 2], rtol=1e-6)


def test_batch_agrees_on_border_saturated_and_8bit_frames(torch):
    rng = np.random.default_rng(4)
    sat = [(u, v, 300000.0) for u, v in ((30.3, 40.7), (1.7, 30.4), (97.6, 58.2))]
    frames = [_render((160, 200), BORDER_SPOTS, rng)[:60, :100], _render((60, 100), sat, rng),
              _render((60, 100), [], rng)]
    images = np.stack(frames)
    for batch in (images, torch.from_numpy(images), (images // 16).astype(np.uint8)):
        out = detect_spots_batch(batch)
        for image, spots_b in zip(np.asarray(batch), out, strict=True):
            spots = detect_spots(image)
            assert spots_b.shape == spots.shape
            if len(spots):
                assert np.abs(spots_b[:, :2] - spots[:, :2]).max() < 0.01
    assert len(detect_spots_batch(images)[2]) == 0


def test_roi_mode(twin_frames):
    rng = np.random.default_rng(2)
    for image, truth in twin_frames[:3]:
        full = detect_spots(image)
        rois = truth + rng.uniform(-6.0, 6.0, size=truth.shape)
        np.testing.assert_array_equal(detect_spots(image, rois=rois), full)
        # Overlapping ROIs: each spot once.
        np.testing.assert_array_equal(detect_spots(image, rois=np.concatenate([rois, rois + 3.0])), full)
        # One ROI, one spot.
        only = detect_spots(image, rois=truth[:1])
        np.testing.assert_array_equal(only, full[np.argmin(np.linalg.norm(full[:, :2] - truth[0], axis=1))][None])
        # ROIs away from every spot find nothing.
        assert detect_spots(image, rois=truth + 60.0).shape == (0, 4)
        assert detect_spots(image, rois=np.zeros((0, 2))).shape == (0, 4)
    # An ROI that cuts a spot's component: the spot is still measured whole.
    image, truth = twin_frames[0]
    full = detect_spots(image)
    k = np.argmin(np.linalg.norm(full[:, :2] - truth[0], axis=1))
    cut = detect_spots(image, rois=truth[:1] + (3.0, 0.0), roi_radius=1)
    np.testing.assert_array_equal(cut, full[k][None])


def test_8bit_and_16bit_inputs(twin_frames):
    image, truth = twin_frames[0]
    # 16-bit: the same light on a 16x finer scale.
    spots16 = detect_spots(image.astype(np.uint16) * 16)
    assert spots16.shape == (len(truth), 4)
    assert np.sqrt(np.mean(_match(spots16, truth) ** 2)) < 0.05
    # 8-bit: 16x coarser; the background is ~4 counts and quantisation costs precision.
    spots8 = detect_spots((image // 16).astype(np.uint8))
    assert spots8.shape == (len(truth), 4)
    assert np.sqrt(np.mean(_match(spots8, truth) ** 2)) < 0.1
    # Float data: the same spots; the background level differs by a fraction of a count (no de-quantisation).
    spots_f = detect_spots(image.astype(np.float64))
    np.testing.assert_allclose(spots_f[:, :2], detect_spots(image)[:, :2], atol=1e-3)


def _background_frames(rig, sensor):
    cams = VirtualCameras(rig, sensor=sensor, seed=0)
    return [cams.synthesise_image(0, [], np.random.default_rng(s)) for s in range(3)]


def test_background_only_frame(rig):
    sensor = SensorSpec()
    frames = _background_frames(rig, sensor)
    assert frames[0].shape == (1024, 1280)
    for image in frames:
        level, sigma = estimate_background(image)
        expect_sigma = np.sqrt(sensor.pixel_noise_e**2 / sensor.gain_e_per_count**2 + 1.0 / 12.0)
        assert abs(level - sensor.background_e / sensor.gain_e_per_count) < 0.3
        assert abs(sigma - expect_sigma) < 0.2
        assert detect_spots(image).shape == (0, 4)


def test_background_only_frames_batch(rig, torch):
    assert [len(s) for s in detect_spots_batch(np.stack(_background_frames(rig, SensorSpec())))] == [0, 0, 0]


def test_constant_frames_give_no_spots():
    assert detect_spots(np.full((50, 60), 7, np.uint8)).shape == (0, 4)
    assert detect_spots(np.zeros((50, 60), np.float32)).shape == (0, 4)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"image": np.zeros((3, 4, 5), np.uint16)}, r"image: expected a 2-D array \(H, W\), got shape \(3, 4, 5\)"),
    ({"image": np.zeros((4, 5), np.int32)}, "image: expected dtype uint8, uint16, float32 or float64, got int32"),
    ({"image": [[1, 2], [3, 4]]}, "image: expected a numpy array"),
    ({"image": np.zeros((0, 5), np.uint8)}, "image: expected a non-empty"),
    ({"rois": np.zeros((3, 3))}, r"rois: expected a \(K, 2\) array"),
    ({"rois": np.array([[np.nan, 1.0]])}, "rois: contains NaN"),
    ({"background": (60.0,)}, "background: expected"),
    ({"background": (60.0, -1.0)}, "background: expected finite level and sigma >= 0"),
    ({"min_area": 0}, "min_area: expected an integer >= 1"),
    ({"max_area": 1, "min_area": 3}, "max_area: expected an integer >= 3"),
    ({"window_radius": 2.5}, "window_radius: expected an integer"),
    ({"threshold_sigma": -1.0}, "threshold_sigma: expected a finite number > 0"),
])
def test_bad_inputs(kwargs, message):
    args = {"image": np.zeros((20, 30), np.uint16)} | kwargs
    with pytest.raises(ValueError, match=message):
        detect_spots(args.pop("image"), **args)


def test_nan_raises():
    image = np.zeros((20, 30), np.float32)
    image[4, 7] = np.nan
    with pytest.raises(ValueError, match=r"image: contains NaN or inf \(first at row 4, column 7\)"):
        detect_spots(image)
    with pytest.raises(ValueError, match="image: contains NaN"):
        estimate_background(image)


def test_batch_nan_raises(torch):
    image = np.zeros((20, 30), np.float32)
    image[4, 7] = np.nan
    with pytest.raises(ValueError, match=r"images: contains NaN or inf \(first at frame 1, row 4, column 7\)"):
        detect_spots_batch(np.stack([np.zeros_like(image), image]))


def test_batch_without_torch_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # what an install without the gpu extra sees
    with pytest.raises(MissingExtraError, match=r"^tracking.spots_torch needs torch, in the gpu extra: "
                                                r"uv sync --extra gpu$") as e:
        detect_spots_batch(np.zeros((1, 20, 30), np.uint16))
    assert isinstance(e.value, TrackingError) and isinstance(e.value, ImportError)


def test_batch_bad_inputs(torch):
    with pytest.raises(ValueError, match=r"images: expected a 3-D array \(B, H, W\), got shape \(20, 30\)"):
        detect_spots_batch(np.zeros((20, 30), np.uint16))
    with pytest.raises(ValueError, match="images: expected dtype uint8, uint16, float32 or float64, got int16"):
        detect_spots_batch(np.zeros((1, 20, 30), np.int16))
    with pytest.raises(ValueError, match="images: expected a numpy array or torch tensor"):
        detect_spots_batch([[[1]]])
    with pytest.raises(ValueError, match="min_area: expected an integer >= 1"):
        detect_spots_batch(np.zeros((1, 20, 30), np.uint16), min_area=0)
