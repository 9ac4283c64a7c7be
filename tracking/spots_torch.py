"""Spot detection on batches of frames with torch (all cameras, many frames), on CPU or CUDA.

The algorithm is :mod:`tracking.spots`'s, step for step, so that both give the same spots: the same background
estimate, threshold, 8-connected components, peak pixel (first maximum in raster order), re-centred centroid window
leaving out other components' pixels, and Gaussian fit for windows clipped by the image border.

Connected components are labelled on the sparse set of above-threshold pixels (min-label propagation along their
8-neighbour edges, with pointer jumping), which costs in proportion to the lit pixels; ``kornia.contrib.
connected_components`` max-pools the whole dense frame once per pixel of component diameter, far slower for a few
small spots in a large frame. torch is imported inside the function: importing it takes seconds, and it is an
optional dependency (the ``gpu`` extra: ``uv sync --extra gpu``); without it, :func:`detect_spots_batch` raises
:class:`tracking.errors.MissingExtraError` saying so.
"""

from __future__ import annotations

import math

import numpy as np

from tracking.errors import MissingExtraError
from tracking.spots import _P_HI, _P_LO, _P_MID, _RECENTRE_ITERATIONS, background_stride

_FIT_ITERATIONS = 30
_NEIGHBOURS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


def _import_torch():
    """The ``torch`` module, or a :class:`MissingExtraError` naming the extra that installs it."""
    try:
        import torch
    except ImportError as e:
        raise MissingExtraError("tracking.spots_torch needs torch, in the gpu extra: uv sync --extra gpu") from e
    return torch


def detect_spots_batch(images, *, threshold_sigma: float = 6.0, min_area: int = 3, max_area: int = 2000,
                       window_radius: int = 5, device: str | None = None) -> list[np.ndarray]:
    """Detect the LED spots of a batch of frames, as :func:`tracking.spots.detect_spots` does for one.

    Args:
        images: (B, H, W) numpy array or torch tensor, uint8, uint16, float32 or float64, counts.
        threshold_sigma: a pixel belongs to a spot above ``level + threshold_sigma * sigma`` of its own frame.
        min_area: smallest component kept, px.
        max_area: largest component kept, px.
        window_radius: half-size of the centroid window, px.
        device: torch device to run on (``"cpu"``, ``"cuda"``, ...); None runs where a tensor already is, and on
            the CPU for a numpy array.

    Returns:
        One (N_b, 4) float64 array [u, v, flux, area] per frame, in raster order (by v, then u); u, v in px (mrcal:
        the centre of the top-left pixel is (0, 0)), flux in background-subtracted counts, area in px. The same
        spots as :func:`tracking.spots.detect_spots` gives on each frame, centres within 0.01 px.

    Raises:
        ValueError: bad shape, dtype or value of an argument (named), NaN / inf in a float frame.
        MissingExtraError: torch is not installed (the ``gpu`` extra).
    """
    torch = _import_torch()

    for value, name, minimum in ((min_area, "min_area", 1), (max_area, "max_area", min_area),
                                 (window_radius, "window_radius", 1)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
            raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if not (isinstance(threshold_sigma, int | float) and math.isfinite(threshold_sigma) and threshold_sigma > 0):
        raise ValueError(f"threshold_sigma: expected a finite number > 0, got {threshold_sigma!r}")
    x, integer = _as_tensor(images, device)
    nb, height, width = x.shape
    if nb == 0:
        return []
    # torch has no uint16 comparisons on the CPU; int32 holds every value exactly.
    xw = x.to(torch.int32) if x.dtype == torch.uint16 else x
    level, thr = _threshold(xw, integer, threshold_sigma)
    # Float thresholds compare in the frame's own float type, as NumPy does with a Python float.
    thr_cmp = thr if integer else thr.to(x.dtype)
    empty = [np.zeros((0, 4)) for _ in range(nb)]
    # Only the few rows with a lit pixel are searched: one pass over the frames instead of three.
    lit_b, lit_r = torch.nonzero(xw.amax(dim=2) > thr_cmp[:, None], as_tuple=True)
    if lit_b.numel() == 0:
        return empty
    ri, fc = torch.nonzero(xw[lit_b, lit_r] > thr_cmp[lit_b, None], as_tuple=True)
    fb, fr = lit_b[ri], lit_r[ri]
    lin = (fb * height + fr) * width + fc
    cid, n_comp = _label(fb, fr, fc, lin, height, width)
    area = torch.bincount(cid, minlength=n_comp)
    val = xw[fb, fr, fc].to(torch.float64)
    cmax = torch.full((n_comp,), -math.inf, dtype=torch.float64, device=x.device)
    cmax = cmax.scatter_reduce(0, cid, val, "amax")
    big = torch.iinfo(torch.int64).max
    plin = torch.full((n_comp,), big, dtype=torch.int64, device=x.device)
    plin = plin.scatter_reduce(0, cid, torch.where(val == cmax[cid], lin, big), "amin")
    sel = torch.nonzero((area >= min_area) & (area <= max_area)).squeeze(1)
    if sel.numel() == 0:
        return empty
    plin, area = plin[sel], area[sel]
    b = plin // (height * width)
    r = plin // width % height
    c = plin % width
    win = _Windows(xw, thr_cmp, level, lin, cid, sel, b, window_radius)
    u, v, flux, alive, r, c = win.recentre(r, c)
    rad = window_radius
    clipped = alive & ((r - rad < 0) | (c - rad < 0) | (r + rad >= height) | (c + rad >= width))
    if bool(clipped.any()):
        idx = torch.nonzero(clipped).squeeze(1)
        fu, fv = win.fit(idx, r[idx], c[idx], u[idx], v[idx], flux[idx])
        u, v = u.index_put((idx,), fu), v.index_put((idx,), fv)
    out = torch.stack([u, v, flux, area.to(torch.float64)], dim=1)[alive].cpu().numpy()
    frame = b[alive].cpu().numpy()
    result = []
    for k in range(nb):
        spots = out[frame == k]
        result.append(spots[np.lexsort((spots[:, 0], spots[:, 1]))])
    return result


def _as_tensor(images, device: str | None):
    """Validate ``images`` and return it as a (B, H, W) tensor on ``device`` and whether its dtype is integer."""
    import torch

    allowed = {torch.uint8: True, torch.uint16: True, torch.float32: False, torch.float64: False}
    if isinstance(images, np.ndarray):
        if images.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
            raise ValueError(f"images: expected dtype uint8, uint16, float32 or float64, got {images.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(images))
    elif isinstance(images, torch.Tensor):
        x = images
    else:
        raise ValueError(f"images: expected a numpy array or torch tensor (B, H, W), got {type(images).__name__}")
    if x.dim() != 3:
        raise ValueError(f"images: expected a 3-D array (B, H, W), got shape {tuple(x.shape)}")
    if x.shape[1] < 1 or x.shape[2] < 1:
        raise ValueError(f"images: expected non-empty (H, W) frames, got shape {tuple(x.shape)}")
    if x.dtype not in allowed:
        raise ValueError(f"images: expected dtype uint8, uint16, float32 or float64, got {x.dtype}")
    x = x.to(device) if device is not None else x
    integer = allowed[x.dtype]
    if not integer and not bool(torch.isfinite(x).all()):
        bad = torch.nonzero(~torch.isfinite(x))[0].tolist()
        raise ValueError(f"images: contains NaN or inf (first at frame {bad[0]}, row {bad[1]}, column {bad[2]})")
    return x, integer


def _threshold(x, integer: bool, threshold_sigma: float):
    """(B,) background levels and detection thresholds, counts, as :func:`tracking.spots.estimate_background`."""
    import torch

    nb, height, width = x.shape
    s = background_stride(height, width)
    sub = x[:, ::s, ::s].reshape(nb, -1)
    probs = torch.tensor([_P_LO, _P_MID, _P_HI], dtype=torch.float64, device=x.device)
    if integer:
        vals = sub.to(torch.int64)
        nbins = int(vals.max()) + 1
        offset = torch.arange(nb, device=x.device)[:, None] * nbins
        hist = torch.bincount((vals + offset).reshape(-1), minlength=nb * nbins).reshape(nb, nbins).to(torch.float64)
        cum = hist.cumsum(1)
        target = probs[None, :] * cum[:, -1:]
        k = torch.searchsorted(cum, target, side="left")
        below = torch.where(k > 0, cum.gather(1, (k - 1).clamp(min=0)), 0.0)
        q = k - 0.5 + (target - below) / hist.gather(1, k)
    else:
        q = torch.quantile(sub.to(torch.float64), probs, dim=1).T
    level = q[:, 1]
    thr = level + threshold_sigma * (0.5 * (q[:, 2] - q[:, 0]))
    return level, torch.floor(thr) if integer else thr


def _label(fb, fr, fc, lin, height: int, width: int):
    """Component index (N,) of each above-threshold pixel, numbered in raster order of their first pixels, and M."""
    import torch

    n = lin.shape[0]
    src, dst = [], []
    for dr, dc in _NEIGHBOURS:
        nr, nc = fr + dr, fc + dc
        valid = (nr >= 0) & (nr < height) & (nc >= 0) & (nc < width)
        nlin = (fb * height + nr) * width + nc
        pos = torch.searchsorted(lin, nlin).clamp(max=n - 1)
        hit = valid & (lin[pos] == nlin)
        src.append(torch.nonzero(hit).squeeze(1))
        dst.append(pos[hit])
    src, dst = torch.cat(src), torch.cat(dst)
    lab = torch.arange(n, device=lin.device)
    while True:
        new = lab.scatter_reduce(0, src, lab[dst], "amin")
        while True:
            jumped = new[new]
            if torch.equal(jumped, new):
                break
            new = jumped
        if torch.equal(new, lab):
            break
        lab = new
    roots, cid = torch.unique(lab, return_inverse=True)
    return cid, roots.shape[0]


class _Windows:
    """Centroid windows of the selected components: gathers their pixels and weights, re-centres, fits."""

    def __init__(self, xw, thr_cmp, level, lin, cid, sel, b, radius: int):
        import torch

        self.xw, self.thr_cmp, self.level, self.lin, self.cid, self.sel, self.b = xw, thr_cmp, level, lin, cid, sel, b
        self.offsets = torch.arange(-radius, radius + 1, device=xw.device)

    def gather(self, idx, r, c):
        """Rows (m, n), columns (m, n), values (m, n, n) less the background and 0/1 weights of windows at (r, c)."""
        import torch

        _, height, width = self.xw.shape
        rows, cols = r[:, None] + self.offsets, c[:, None] + self.offsets
        inside = (((rows >= 0) & (rows < height))[:, :, None] & ((cols >= 0) & (cols < width))[:, None, :])
        rr, cc = rows.clamp(0, height - 1), cols.clamp(0, width - 1)
        b = self.b[idx][:, None, None]
        raw = self.xw[b, rr[:, :, None], cc[:, None, :]]
        wl = (b * height + rr[:, :, None]) * width + cc[:, None, :]
        pos = torch.searchsorted(self.lin, wl.reshape(-1)).clamp(max=self.lin.shape[0] - 1).reshape(wl.shape)
        mine = (self.lin[pos] == wl) & (self.cid[pos] == self.sel[idx][:, None, None])
        # Other components' above-threshold pixels are left out, as in tracking.spots.
        keep = inside & (~(raw > self.thr_cmp[b]) | mine)
        values = raw.to(torch.float64) - self.level[b]
        return rows, cols, values, keep

    def recentre(self, r, c):
        """Re-centred centroids: u, v, flux (m,), alive (m,) bool (flux > 0), and the final window centres r, c."""
        import torch

        m = r.shape[0]
        idx = torch.arange(m, device=r.device)
        u = torch.zeros(m, dtype=torch.float64, device=r.device)
        v, flux = torch.zeros_like(u), torch.zeros_like(u)
        alive = torch.ones(m, dtype=torch.bool, device=r.device)
        active = alive.clone()
        _, height, width = self.xw.shape
        for it in range(_RECENTRE_ITERATIONS):
            rows, cols, values, keep = self.gather(idx, r, c)
            wv = values * keep
            f = wv.sum(dim=(1, 2))
            dead = active & (f <= 0.0)
            alive &= ~dead
            active &= ~dead
            fs = torch.where(f > 0.0, f, 1.0)
            nu = (wv.sum(dim=1) * cols).sum(dim=1) / fs
            nv = (wv.sum(dim=2) * rows).sum(dim=1) / fs
            u, v, flux = torch.where(active, nu, u), torch.where(active, nv, v), torch.where(active, f, flux)
            nr = torch.round(nv).to(torch.int64).clamp(0, height - 1)
            nc = torch.round(nu).to(torch.int64).clamp(0, width - 1)
            moved = active & ((nr != r) | (nc != c))
            if it == _RECENTRE_ITERATIONS - 1 or not bool(moved.any()):
                break
            r, c = torch.where(moved, nr, r), torch.where(moved, nc, c)
            active = moved
        return u, v, flux, alive, r, c

    def fit(self, idx, r, c, u0, v0, flux0):
        """Batched :func:`tracking.spots.fit_gaussian` of the windows of components ``idx`` at (r, c)."""
        import torch

        rows, cols, values, keep = self.gather(idx, r, c)
        xs, ys = cols.to(torch.float64), rows.to(torch.float64)
        masked = torch.where(keep, values, -math.inf)
        top = masked.amax(dim=(1, 2))
        at_top = keep & (values == top[:, None, None])
        flat = at_top.sum(dim=(1, 2)) >= 2
        wts = (keep & ~(at_top & flat[:, None, None])).to(torch.float64)
        wv = values * keep
        du, dv = xs[:, None, :] - u0[:, None, None], ys[:, :, None] - v0[:, None, None]
        second = (wv * (du * du + dv * dv)).sum(dim=(1, 2)) / flux0 / 2.0 - 1.0 / 12.0
        s0 = torch.sqrt(second.clamp(min=0.0)).clamp(0.6, 3.0)
        p = torch.stack([flux0, u0, v0, s0], dim=1)
        lam = torch.full_like(flux0, 1e-3)
        eye = torch.eye(4, dtype=torch.float64, device=p.device)

        def residuals_jacobian(p):
            amp, u, v, s = (t[:, None] for t in p.unbind(1))
            ax, bx = (xs + 0.5 - u) / s, (xs - 0.5 - u) / s
            ay, by = (ys + 0.5 - v) / s, (ys - 0.5 - v) / s
            gx = torch.special.ndtr(ax) - torch.special.ndtr(bx)
            gy = torch.special.ndtr(ay) - torch.special.ndtr(by)
            pax, pbx, pay, pby = (torch.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) for z in (ax, bx, ay, by))
            dgx_du, dgy_dv = -(pax - pbx) / s, -(pay - pby) / s
            dgx_ds, dgy_ds = -(ax * pax - bx * pbx) / s, -(ay * pay - by * pby) / s
            a3 = amp[:, :, None]
            gx3, gy3 = gx[:, None, :], gy[:, :, None]
            model = gy3 * gx3
            jac = torch.stack([model, a3 * gy3 * dgx_du[:, None, :], a3 * dgy_dv[:, :, None] * gx3,
                               a3 * (gy3 * dgx_ds[:, None, :] + dgy_ds[:, :, None] * gx3)], dim=-1)
            return (values - a3 * model) * wts, jac * wts[..., None]

        res, jac = residuals_jacobian(p)
        cost = (res * res).sum(dim=(1, 2))
        for _ in range(_FIT_ITERATIONS):
            j2 = jac.reshape(jac.shape[0], -1, 4)
            hess = j2.transpose(1, 2) @ j2
            grad = (j2.transpose(1, 2) @ res.reshape(res.shape[0], -1, 1)).squeeze(2)
            diag = torch.diag_embed(torch.diagonal(hess, dim1=1, dim2=2))
            step = torch.linalg.solve(hess + lam[:, None, None] * diag + 1e-12 * eye, grad)
            trial = p + step
            trial[:, 3] = trial[:, 3].clamp(min=0.3)
            res_t, jac_t = residuals_jacobian(trial)
            cost_t = (res_t * res_t).sum(dim=(1, 2))
            ok = cost_t < cost
            p = torch.where(ok[:, None], trial, p)
            res = torch.where(ok[:, None, None], res_t, res)
            jac = torch.where(ok[:, None, None, None], jac_t, jac)
            cost = torch.where(ok, cost_t, cost)
            lam = torch.where(ok, lam * 0.3, lam * 10.0)
        return p[:, 1], p[:, 2]
