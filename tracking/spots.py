"""Spot detection: sub-pixel centroids of LED spots in one camera frame (numpy / OpenCV).

A spot is a connected component (8-connectivity) of the pixels brighter than ``level + threshold_sigma * sigma``,
where ``(level, sigma)`` is the background level and noise in counts. Its centre is the background-subtracted,
intensity-weighted centroid over a ``(2 * window_radius + 1)`` square window, first centred on the component's
brightest pixel, then re-centred on the pixel nearest the centroid until it stops moving. For a pixel-integrated
Gaussian spot this centroid is unbiased (the window truncates less than 1e-3 px of it for sigma <= 1.5 px and the
default radius), including saturated spots, whose flat tops stay symmetric about the true centre.

A window that the image border clips would bias the centroid towards the image; such a spot is instead located by a
least-squares fit of a pixel-integrated circular Gaussian (amplitude, centre, sigma) to the window's pixels inside
the image, leaving out a flat (saturated) top.

Spots closer than a window apart: when their above-threshold regions do not touch, connected components separate
them, and each centroid leaves out the other spot's above-threshold pixels (the other spot's faint tail below the
threshold still pulls the centroid a little towards it). When the regions touch, the two are one component and one
spot at their joint centroid is reported, with the joint area.

Pixel coordinates follow mrcal: the centre of the top-left pixel is (0, 0), u to the right, v down.
:mod:`tracking.spots_torch` runs the same algorithm on batches of frames with torch.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.special import ndtr

SPOT_COLUMNS = ("u", "v", "flux", "area")

# Phi(-1), Phi(+1): the 16th and 84th percentiles of a Gaussian are level -/+ sigma.
_P_LO, _P_MID, _P_HI = 0.15865525393145707, 0.5, 0.8413447460685429
# ~16k pixels estimate the level and noise to ~1 % of sigma, in ~0.1 ms for integer frames.
_BACKGROUND_SAMPLES = 16384
_RECENTRE_ITERATIONS = 4
_FIT_ITERATIONS = 30
_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)


def background_stride(height: int, width: int) -> int:
    """The stride (px, both axes) of the subsample that :func:`estimate_background` reads from an (H, W) image."""
    return max(1, int(math.sqrt(height * width / _BACKGROUND_SAMPLES)))


def integer_quantiles(hist: np.ndarray, probs: tuple[float, ...]) -> np.ndarray:
    """Quantiles of integer data from its histogram, each integer value spread uniformly over [k - 0.5, k + 0.5].

    The spreading undoes the quantisation: the interpolated quantiles of a rounded Gaussian give its mean and, from
    the 16th-84th percentile range, its sigma including the quantisation noise, where a median and a MAD of the
    integers would move in whole counts.

    Args:
        hist: (M,) counts of the values 0 .. M - 1.
        probs: probabilities in (0, 1).

    Returns:
        (len(probs),) quantiles, in the data's units.
    """
    cum = np.cumsum(hist, dtype=np.float64)
    target = np.asarray(probs, dtype=np.float64) * cum[-1]
    k = np.searchsorted(cum, target, side="left")
    below = np.where(k > 0, cum[np.maximum(k - 1, 0)], 0.0)
    return k - 0.5 + (target - below) / hist[k]


def estimate_background(image: np.ndarray) -> tuple[float, float]:
    """Robust background level and noise of a frame, from a strided subsample of ~16k pixels.

    The level is the median and the noise half the 16th-84th percentile range (for Gaussian noise the same as
    1.4826 MAD), so a few spots covering well under 16 % of the frame do not move them. Integer data are
    de-quantised first (see :func:`integer_quantiles`).

    Args:
        image: (H, W) frame, uint8, uint16 (any bit depth up to 16), float32 or float64, counts.

    Returns:
        (level, sigma) in counts.

    Raises:
        ValueError: bad shape or dtype, or NaN / inf in a float image.
    """
    image = _check_image(image, "image")
    return _estimate_background(image)


def _estimate_background(image: np.ndarray) -> tuple[float, float]:
    s = background_stride(*image.shape)
    sub = image[::s, ::s].ravel()
    if image.dtype.kind == "u":
        lo, mid, hi = integer_quantiles(np.bincount(sub), (_P_LO, _P_MID, _P_HI))
    else:
        lo, mid, hi = np.quantile(sub.astype(np.float64), (_P_LO, _P_MID, _P_HI))
    return float(mid), float(0.5 * (hi - lo))


def detection_threshold(level: float, sigma: float, threshold_sigma: float, integer: bool) -> float:
    """The value a pixel must exceed (strictly) to belong to a spot, counts.

    For integer data it is rounded down to a whole count, which selects exactly the same pixels and lets
    comparisons run in the image's own dtype.
    """
    thr = level + threshold_sigma * sigma
    return float(math.floor(thr)) if integer else thr


def detect_spots(image: np.ndarray, *, threshold_sigma: float = 6.0, min_area: int = 3, max_area: int = 2000,
                 window_radius: int = 5, rois: np.ndarray | None = None, roi_radius: int = 20,
                 background: tuple[float, float] | None = None) -> np.ndarray:
    """Detect the LED spots of one frame and measure their sub-pixel centres.

    Args:
        image: (H, W) frame, uint8, uint16 (8 to 16-bit data) or float32 / float64, counts.
        threshold_sigma: a pixel belongs to a spot above ``level + threshold_sigma * sigma``.
        min_area: smallest component kept, px (fewer above-threshold pixels is noise).
        max_area: largest component kept, px (more is a reflection or a lit surface, not an LED).
        window_radius: half-size of the centroid window, px; the window is ``2 * window_radius + 1`` square.
        rois: optional (K, 2) predicted (u, v) centres, px. When given, only the components with a pixel inside
            the square windows of half-size ``roi_radius`` around them are reported (fast tracking mode); each is
            measured exactly as in a full-frame search (a component cut by an ROI's edge is followed outside it),
            and a spot in several overlapping ROIs is reported once. An empty (0, 2) array gives no spots.
        roi_radius: half-size of the ROI windows, px.
        background: optional (level, sigma) of the background, counts; estimated with :func:`estimate_background`
            when None.

    Returns:
        (N, 4) float64 spots [u, v, flux, area] in raster order (sorted by v, then u): u, v in px (mrcal: the
        centre of the top-left pixel is (0, 0)); flux the background-subtracted counts summed over the final
        window (only the part inside the image for a spot at the border); area the number of above-threshold
        pixels of the component, px.

    Raises:
        ValueError: bad shape, dtype or value of an argument (named), NaN / inf in a float image.
    """
    image = _check_image(image, "image")
    _check_int(min_area, "min_area", 1)
    _check_int(max_area, "max_area", min_area)
    _check_int(window_radius, "window_radius", 1)
    _check_int(roi_radius, "roi_radius", 0)
    if not (isinstance(threshold_sigma, int | float) and math.isfinite(threshold_sigma) and threshold_sigma > 0):
        raise ValueError(f"threshold_sigma: expected a finite number > 0, got {threshold_sigma!r}")
    if rois is not None:
        rois = np.asarray(rois, dtype=np.float64)
        if rois.ndim != 2 or rois.shape[1] != 2:
            raise ValueError(f"rois: expected a (K, 2) array of (u, v) px, got shape {rois.shape}")
        if not np.isfinite(rois).all():
            raise ValueError("rois: contains NaN or inf")
    if background is None:
        level, sigma = _estimate_background(image)
    else:
        level, sigma = _check_background(background)
    integer = image.dtype.kind == "u"
    thr = detection_threshold(level, sigma, threshold_sigma, integer)
    detector = _Detector(image, level, thr, min_area, max_area, window_radius)
    if rois is None:
        rows = detector.full_frame()
    else:
        rows = detector.in_rois(rois, roi_radius)
    if not rows:
        return np.zeros((0, 4))
    spots = np.array(rows, dtype=np.float64)
    return spots[np.lexsort((spots[:, 0], spots[:, 1]))]


def _check_image(image: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array (H, W), got {type(image).__name__}")
    if image.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D array (H, W), got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"{name}: expected a non-empty (H, W) array, got shape {image.shape}")
    if image.dtype not in _DTYPES:
        raise ValueError(f"{name}: expected dtype uint8, uint16, float32 or float64, got {image.dtype}")
    if image.dtype.kind == "f" and not np.isfinite(image).all():
        bad = np.argwhere(~np.isfinite(image))[0]
        raise ValueError(f"{name}: contains NaN or inf (first at row {bad[0]}, column {bad[1]})")
    return np.ascontiguousarray(image)


def _check_int(value: int, name: str, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")


def _check_background(background: tuple[float, float]) -> tuple[float, float]:
    try:
        level, sigma = (float(x) for x in background)
    except (TypeError, ValueError):
        raise ValueError(f"background: expected (level, sigma) in counts, got {background!r}") from None
    if not (math.isfinite(level) and math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"background: expected finite level and sigma >= 0, got {background!r}")
    return level, sigma


class _Detector:
    """The per-call settings and the image, shared by the components of one frame."""

    def __init__(self, image: np.ndarray, level: float, thr: float, min_area: int, max_area: int, radius: int):
        self.image, self.level, self.thr = image, level, thr
        self.min_area, self.max_area, self.radius = min_area, max_area, radius
        self.height, self.width = image.shape
        # Integer thresholds compare exactly in the image's dtype; float ones in the image's float type (NumPy's
        # weak-scalar rule), as the torch version does.
        self.thr_cmp = int(thr) if image.dtype.kind == "u" else thr

    def _mask(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """uint8 mask (0/1) of the above-threshold pixels of rows r0:r1, columns c0:c1."""
        return (self.image[r0:r1, c0:c1] > self.thr_cmp).view(np.uint8)

    def full_frame(self) -> list[list[float]]:
        mask = self._mask(0, self.height, 0, self.width)
        rows = []
        # Labelling only the rectangles bounded by empty rows and columns is exact (an 8-connected component
        # cannot cross an empty row or column) and ~10x faster than labelling the whole, mostly empty frame.
        for r0, r1 in _runs(np.flatnonzero(mask.max(axis=1))):
            for c0, c1 in _runs(np.flatnonzero(mask[r0:r1].max(axis=0))):
                n, labels, stats, _ = cv2.connectedComponentsWithStats(mask[r0:r1, c0:c1], connectivity=8,
                                                                       ltype=cv2.CV_32S)
                for k in range(1, n):
                    spot = self._measure(labels, k, stats[k], r0, c0)
                    if spot is not None:
                        rows.append(spot[1])
        return rows

    def in_rois(self, rois: np.ndarray, roi_radius: int) -> list[list[float]]:
        seen: set[tuple[int, int]] = set()
        rows = []
        for cu, cv in np.rint(rois).astype(np.int64):
            r0, r1 = max(cv - roi_radius, 0), min(cv + roi_radius + 1, self.height)
            c0, c1 = max(cu - roi_radius, 0), min(cu + roi_radius + 1, self.width)
            if r0 >= r1 or c0 >= c1:
                continue
            mask = self._mask(r0, r1, c0, c1)
            if not mask.any():
                continue
            n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
            for k in range(1, n):
                found = self._follow(labels, k, stats[k], r0, c0)
                if found is None:
                    continue
                spot = self._measure(*found)
                if spot is not None and spot[0] not in seen:
                    seen.add(spot[0])
                    rows.append(spot[1])
        return rows

    def _follow(self, labels: np.ndarray, k: int, stat: np.ndarray, r0: int, c0: int):
        """Relabel a component cut by its rectangle's edge in a larger rectangle, until it fits inside one."""
        pad = self.radius + 2
        while True:
            x, y, w, h, area = (int(a) for a in stat)
            rows, cols = labels.shape
            cut = ((x == 0 and c0 > 0) or (y == 0 and r0 > 0) or (x + w == cols and c0 + cols < self.width)
                   or (y + h == rows and r0 + rows < self.height))
            if not cut:
                return labels, k, stat, r0, c0
            if area > self.max_area:
                return None
            # Any pixel of the component identifies it in the new labelling.
            ys, xs = np.nonzero(labels[y:y + h, x:x + w] == k)
            pr, pc = r0 + y + int(ys[0]), c0 + x + int(xs[0])
            nr0, nr1 = max(r0 + y - pad, 0), min(r0 + y + h + pad, self.height)
            nc0, nc1 = max(c0 + x - pad, 0), min(c0 + x + w + pad, self.width)
            r0, c0 = nr0, nc0
            _, labels, stats, _ = cv2.connectedComponentsWithStats(self._mask(nr0, nr1, nc0, nc1), connectivity=8,
                                                                   ltype=cv2.CV_32S)
            k = int(labels[pr - r0, pc - c0])
            stat = stats[k]

    def _measure(self, labels: np.ndarray, k: int, stat: np.ndarray, r0: int, c0: int):
        """((peak row, peak col), [u, v, flux, area]) of component ``k`` of ``labels`` (offset r0, c0), or None."""
        x, y, w, h, area = (int(a) for a in stat)
        if not self.min_area <= area <= self.max_area:
            return None
        inside = labels[y:y + h, x:x + w] == k
        patch = self.image[r0 + y:r0 + y + h, c0 + x:c0 + x + w]
        # argmax takes the first maximum in raster order; the torch version breaks ties the same way.
        flat = int(np.argmax(np.where(inside, patch.astype(np.float64), -np.inf)))
        pr, pc = r0 + y + flat // w, c0 + x + flat % w
        result = self._centroid(labels, k, r0, c0, pr, pc)
        if result is None:
            return None
        u, v, flux = result
        return (pr, pc), [u, v, flux, float(area)]

    def _window(self, labels: np.ndarray, k: int, r0: int, c0: int, r: int, c: int):
        """Rows, columns, background-subtracted values and weights (0/1) of the window centred on (r, c)."""
        rad = self.radius
        wr0, wr1 = max(r - rad, 0), min(r + rad + 1, self.height)
        wc0, wc1 = max(c - rad, 0), min(c + rad + 1, self.width)
        win = self.image[wr0:wr1, wc0:wc1]
        # Other components' above-threshold pixels are left out, so that a neighbour does not pull the centroid.
        keep = ~(win > self.thr_cmp)
        lr0, lr1 = max(wr0 - r0, 0), min(wr1 - r0, labels.shape[0])
        lc0, lc1 = max(wc0 - c0, 0), min(wc1 - c0, labels.shape[1])
        if lr0 < lr1 and lc0 < lc1:
            keep[lr0 + r0 - wr0:lr1 + r0 - wr0, lc0 + c0 - wc0:lc1 + c0 - wc0] |= labels[lr0:lr1, lc0:lc1] == k
        values = win.astype(np.float64) - self.level
        return np.arange(wr0, wr1), np.arange(wc0, wc1), values, keep

    def _centroid(self, labels: np.ndarray, k: int, r0: int, c0: int, r: int, c: int):
        rad = self.radius
        for it in range(_RECENTRE_ITERATIONS):
            ys, xs, values, keep = self._window(labels, k, r0, c0, r, c)
            wv = values * keep
            flux = float(wv.sum())
            if flux <= 0.0:
                return None
            u = float(wv.sum(axis=0) @ xs) / flux
            v = float(wv.sum(axis=1) @ ys) / flux
            nr = min(max(int(np.rint(v)), 0), self.height - 1)
            nc = min(max(int(np.rint(u)), 0), self.width - 1)
            if (nr, nc) == (r, c) or it == _RECENTRE_ITERATIONS - 1:
                break
            r, c = nr, nc
        if r - rad < 0 or c - rad < 0 or r + rad >= self.height or c + rad >= self.width:
            u, v = fit_gaussian(xs, ys, values, keep, u, v, flux)
        return u, v, flux


def _runs(indices: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [start, stop) runs of consecutive integers in a sorted index array."""
    if indices.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(indices) > 1)
    starts = np.concatenate(([indices[0]], indices[breaks + 1]))
    stops = np.concatenate((indices[breaks], [indices[-1]])) + 1
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def _phi(z: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * z * z) * (1.0 / math.sqrt(2.0 * math.pi))


def fit_gaussian(xs: np.ndarray, ys: np.ndarray, values: np.ndarray, keep: np.ndarray, u0: float, v0: float,
                 flux0: float) -> tuple[float, float]:
    """Centre of a pixel-integrated circular Gaussian fitted to a window, by Levenberg-Marquardt least squares.

    Used for windows clipped by the image border, where a centroid is biased. A flat top (two or more pixels at
    the window's maximum: saturation) is left out of the fit.

    Args:
        xs: (w,) column (u) of each window column, px.
        ys: (h,) row (v) of each window row, px.
        values: (h, w) background-subtracted counts.
        keep: (h, w) bool, pixels that may be fitted (False for other spots' pixels).
        u0, v0: starting centre, px (the window's centroid).
        flux0: the window's summed counts, the starting amplitude.

    Returns:
        (u, v) px.
    """
    top = values[keep].max()
    fit = keep & ~(values == top) if np.count_nonzero(values[keep] == top) >= 2 else keep
    wts = fit.astype(np.float64)
    wv = values * keep
    du, dv = xs[None, :] - u0, ys[:, None] - v0
    second = float((wv * (du * du + dv * dv)).sum()) / flux0 / 2.0 - 1.0 / 12.0
    p = np.array([flux0, u0, v0, min(max(math.sqrt(max(second, 0.0)), 0.6), 3.0)])
    lam = 1e-3

    def residuals_jacobian(p: np.ndarray):
        amp, u, v, s = p
        ax, bx = (xs + 0.5 - u) / s, (xs - 0.5 - u) / s
        ay, by = (ys + 0.5 - v) / s, (ys - 0.5 - v) / s
        gx, gy = ndtr(ax) - ndtr(bx), ndtr(ay) - ndtr(by)
        pax, pbx, pay, pby = _phi(ax), _phi(bx), _phi(ay), _phi(by)
        dgx_du, dgy_dv = -(pax - pbx) / s, -(pay - pby) / s
        dgx_ds, dgy_ds = -(ax * pax - bx * pbx) / s, -(ay * pay - by * pby) / s
        model = np.outer(gy, gx)
        jac = np.stack([model, amp * np.outer(gy, dgx_du), amp * np.outer(dgy_dv, gx),
                        amp * (np.outer(gy, dgx_ds) + np.outer(dgy_ds, gx))], axis=-1)
        return (values - amp * model) * wts, jac * wts[..., None]

    res, jac = residuals_jacobian(p)
    cost = float((res * res).sum())
    for _ in range(_FIT_ITERATIONS):
        j2 = jac.reshape(-1, 4)
        hess = j2.T @ j2
        grad = j2.T @ res.ravel()
        step = np.linalg.solve(hess + lam * np.diag(np.diag(hess)) + 1e-12 * np.eye(4), grad)
        trial = p + step
        trial[3] = max(trial[3], 0.3)
        res_t, jac_t = residuals_jacobian(trial)
        cost_t = float((res_t * res_t).sum())
        if cost_t < cost:
            p, res, jac, cost, lam = trial, res_t, jac_t, cost_t, lam * 0.3
        else:
            lam *= 10.0
    return float(p[1]), float(p[2])
