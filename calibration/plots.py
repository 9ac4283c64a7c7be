"""The calibration report's PNG plots, drawn with OpenCV: residual vectors per camera, and the uncertainty map with
the regions where mrcal gives no uncertainty hatched and named in a legend.

Colours: viridis for values; grey (B = G = R, which viridis never is) only for what has no value, so a reader (or a
test) can tell the two apart pixel by pixel.
"""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np

from calibration.solve import Calibration
from calibration.uncertainty import STATUS, UncertaintyMap

WIDTH_PX = 800
HEADER_PX = 40
LEGEND_PX = 72
# Fills of the cells without a reported value: (background, hatch) grey levels.
NO_DATA_GREY = (225, 160)  # too few observations: light, single hatch
NO_VALUE_GREY = (110, 175)  # unprojectable, behind the camera, no value from mrcal: dark, cross hatch
HATCH_PERIOD_PX = 10


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write ``image`` as a PNG; OpenCV reports a failed write only by its return value, so raise it here.

    Raises:
        OSError: the file could not be written (its ``filename`` is ``path``).
    """
    import cv2

    path = Path(path)
    if not cv2.imwrite(str(path), image):
        raise OSError(errno.EIO, "could not write the image", str(path))
    return path


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5) -> None:
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)


def plot_residuals(cal: Calibration, camera: int, path: Path, gain: float = 100.0) -> Path:
    """Residual vectors of every inlier corner of camera ``camera``, magnified ``gain`` times, coloured by size."""
    import cv2

    model = cal.models[camera]
    W, H = (int(x) for x in model.imagersize())
    s = WIDTH_PX / W
    img = np.full((int(round(H * s)) + HEADER_PX, WIDTH_PX, 3), 255, np.uint8)
    inputs = cal.optimization_inputs
    obs = inputs["observations_board"]
    r = cal.residuals_px()
    cams = inputs["indices_frame_camintrinsics_camextrinsics"][:, 1]
    m = (cams == camera)[:, None, None] & (obs[..., 2] > 0)
    q, e = obs[m][:, :2], r[m]
    mag = np.linalg.norm(e, axis=-1)
    top = max(float(np.percentile(mag, 99)), 1e-6) if len(mag) else 1.0
    colours = cv2.applyColorMap(np.clip(mag / top * 255, 0, 255).astype(np.uint8).reshape(-1, 1),
                                cv2.COLORMAP_VIRIDIS).reshape(-1, 3)
    for (x, y), (dx, dy), col in zip(q, e, colours, strict=True):
        a = (int(round(x * s)), int(round(y * s)) + HEADER_PX)
        b = (int(round((x + gain * dx) * s)), int(round((y + gain * dy) * s)) + HEADER_PX)
        cv2.line(img, a, b, tuple(int(k) for k in col), 1, cv2.LINE_AA)
    cv2.rectangle(img, (0, HEADER_PX), (int(W * s) - 1, img.shape[0] - 1), (0, 0, 0), 1)
    _text(img, f"camera {camera}: residuals x{gain:g}, RMS {cal.rms_px[camera]:.3f} px, "
               f"worst {cal.worst_px[camera]:.2f} px", (8, 26), 0.6)
    return write_png(path, img)


def _canvas_to_grid(n_canvas: int, scale: float, n_image: int, n_grid: int) -> np.ndarray:
    """Continuous grid coordinates of each canvas pixel's centre (grid points span the image corner to corner)."""
    x = (np.arange(n_canvas) + 0.5) / scale - 0.5
    return np.clip(x / (n_image - 1) * (n_grid - 1), 0, n_grid - 1)


def plot_uncertainty(umap: UncertaintyMap, camera: int, path: Path, image_size: tuple[int, int]) -> Path:
    """The uncertainty map as a PNG: viridis over the cells with a value (scaled to their range), a light grey hatch
    where no board was observed, a dark grey cross-hatch where mrcal gives no uncertainty; a colour bar and a legend
    with each region's share of the image."""
    import cv2
    from scipy import ndimage

    W, H = (int(x) for x in image_size)
    s = WIDTH_PX / W
    h = int(round(H * s))
    ny, nx = umap.status.shape
    img = np.full((HEADER_PX + h + LEGEND_PX, WIDTH_PX, 3), 255, np.uint8)
    gx = _canvas_to_grid(WIDTH_PX, s, W, nx)
    gy = _canvas_to_grid(h, s, H, ny)
    near = umap.status[np.rint(gy).astype(int)[:, None], np.rint(gx).astype(int)[None, :]]
    ok = umap.ok
    summary = umap.summary()
    view = img[HEADER_PX:HEADER_PX + h]
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(1, -1), cv2.COLORMAP_VIRIDIS)[0]
    lo = hi = 0.0
    if ok.any():
        vals = umap.stdev_px[ok]
        lo, hi = float(vals.min()), float(vals.max())
        # Every cell takes the value of the nearest ok cell, so that interpolation never reaches a missing value.
        idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
        filled = umap.stdev_px[idx[0], idx[1]]
        # A log scale: the uncertainty spans ratios (the centre of the data to its edge), not differences.
        span = np.log(hi / lo) if lo > 0 and hi > lo else 0.0
        norm = (np.log(filled / lo) / span if span > 0 else np.full_like(filled, 0.5)).astype(np.float32)
        mx, my = np.meshgrid(gx.astype(np.float32), gy.astype(np.float32))
        smooth = cv2.remap(norm, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        view[:] = lut[np.clip(np.rint(smooth * 255), 0, 255).astype(np.uint8)]
    u, v = np.meshgrid(np.arange(WIDTH_PX), np.arange(h))
    single = ((u + v) % HATCH_PERIOD_PX) < 2
    cross = single | (((u - v) % HATCH_PERIOD_PX) < 2)
    no_data = near == STATUS.index("too few observations")
    no_value = (near != 0) & ~no_data
    view[no_data] = NO_DATA_GREY[0]
    view[no_data & single] = NO_DATA_GREY[1]
    view[no_value] = NO_VALUE_GREY[0]
    view[no_value & cross] = NO_VALUE_GREY[1]

    if summary["median"] is not None:
        title = f"camera {camera}: projection uncertainty at {umap.distance_mm:.0f} mm (worst direction)"
        values = f"median {summary['median']:.3f}, max {summary['max']:.3f} px where boards were seen"
    else:
        title = f"camera {camera}: no projection uncertainty anywhere in the image"
        values = "(see the hatched regions)"
    _text(img, title, (8, 26), 0.55)
    # The legend: colour bar (log scale) with its range and figures, then one swatch per region without a value.
    y0 = HEADER_PX + h + 10
    bar = lut[np.linspace(0, 255, 200).astype(np.uint8)]
    img[y0:y0 + 16, 8:208] = bar[None, :, :]
    _text(img, f"{lo:.3f}" if ok.any() else "-", (8, y0 + 32), 0.4)
    _text(img, f"{hi:.3f} px (log)" if ok.any() else "-", (150, y0 + 32), 0.4)
    _text(img, values, (8, y0 + 52), 0.4)
    share = summary["unavailable"]
    entries = [(NO_DATA_GREY, single, f"no board seen: {100 * share['too few observations']:.1f} %")]
    gone = [f"{k} {100 * share[k]:.1f} %" for k in STATUS[2:] if share[k] > 0]
    entries.append((NO_VALUE_GREY, cross, "no uncertainty: " + (", ".join(gone) if gone else "0 %")))
    x0 = 420
    for (bg, line), pattern, label in entries:
        sw = img[y0:y0 + 20, x0:x0 + 28]
        sw[:] = bg
        sw[pattern[:20, :28]] = line
        _text(img, label, (x0 + 34, y0 + 15), 0.4)
        y0 += 28
    return write_png(path, img)
