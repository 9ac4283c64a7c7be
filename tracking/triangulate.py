"""Triangulation of LED observations from the rig's calibrated cameras.

A point seen by two or more cameras is triangulated from the best-conditioned pair of rays (Lee and Civera's Mid2,
``mrcal.triangulate_leecivera_mid2``) and then refined to the maximum-likelihood estimate under isotropic Gaussian pixel
noise: a few Gauss-Newton steps on the reprojection error over every camera that sees it. Which cameras contribute is
decided per point and per call, so a camera that loses a LED (occlusion) is simply left out of that frame: this is the
camera switching. A point seen by one camera only can be placed on a known sphere (the eye's equator LEDs); otherwise it
is reported as missing, never guessed.

Everything is vectorised over points: the only Python loops run over cameras, camera pairs and solver iterations.

Frames and units: points in the ``rig`` frame, mm; pixels follow mrcal (centre of the top-left pixel is (0, 0)); the
models' extrinsics ``rt_cam_ref`` are ``rt_cam_rig`` in mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import mrcal
import numpy as np

METHOD_NONE, METHOD_PAIR, METHOD_REFINED, METHOD_SPHERE = 0, 1, 2, 3

# Gauss-Newton starts within ~1e-3 mm of the optimum. With sub-pixel residuals it contracts the error by ~1e-4 or
# better per step, so once a step is below 1e-6 mm the point is within ~1e-10 mm of the optimum: usually two steps.
# The cap only bounds pathological cases.
_MAX_ITERATIONS = 10
_STEP_TOL_MM = 1e-6


@dataclass
class Triangulation:
    """Result of :meth:`Triangulator.triangulate` for N points and C cameras.

    Attributes:
        p_mm: (N, 3) points in the rig frame, mm; NaN where the point could not be triangulated.
        used: (N, C) bool, the cameras whose observation contributed to each point.
        residual_px: (N,) RMS over the used cameras of the reprojection error norm, px; NaN where no point.
        method: (N,) int8, one of ``METHOD_NONE``, ``METHOD_PAIR``, ``METHOD_REFINED``, ``METHOD_SPHERE``.
    """

    p_mm: np.ndarray
    used: np.ndarray
    residual_px: np.ndarray
    method: np.ndarray


class Triangulator:
    """Triangulates points observed by a fixed set of cameras.

    Args:
        models: the C camera models (``mrcal.cameramodel``), in camera index order; their extrinsics ``rt_cam_ref`` are
            ``rt_cam_rig`` in mm. Any mrcal lens model works.

    Attributes:
        n_cameras: C.
        rt_cam_rig: (C, 6) extrinsics, mrcal rt form, mm.
        centers_mm: (C, 3) camera centres in the rig frame, mm.
    """

    def __init__(self, models: Sequence[mrcal.cameramodel]):
        models = list(models)
        if not models:
            raise ValueError("models: need at least one camera model")
        for i, m in enumerate(models):
            if not (hasattr(m, "intrinsics") and hasattr(m, "rt_cam_ref")):
                raise ValueError(f"models[{i}]: not an mrcal.cameramodel (got {type(m).__name__})")
        self.models = models
        self.n_cameras = len(models)
        self._lens = [m.intrinsics() for m in models]
        self.rt_cam_rig = np.array([m.rt_cam_ref() for m in models], dtype=float)
        if not np.all(np.isfinite(self.rt_cam_rig)):
            raise ValueError("models: extrinsics rt_cam_ref are not finite")
        self._R_cam_rig = mrcal.R_from_r(self.rt_cam_rig[:, :3])
        self._t_cam_rig = self.rt_cam_rig[:, 3:].copy()
        # Cameras of one lens model (same name, same number of parameters) are projected in one broadcast mrcal call.
        groups: dict[tuple[str, int], list[int]] = {}
        for c, (lensmodel, intrinsics) in enumerate(self._lens):
            groups.setdefault((lensmodel, len(intrinsics)), []).append(c)
        self._groups = [(np.array(cams, dtype=np.intp), name, np.stack([self._lens[c][1] for c in cams])[:, None, :])
                        for (name, _), cams in groups.items()]
        self.centers_mm = mrcal.invert_rt(self.rt_cam_rig)[:, 3:].copy()
        # Rig-frame optical axes: harmless stand-ins for the rays of missing observations, so that no NaN reaches mrcal.
        self._axes_rig = self._R_cam_rig[:, 2, :].copy()
        pairs = np.array(list(combinations(range(self.n_cameras), 2)), dtype=np.intp).reshape(-1, 2)
        self._pair_i, self._pair_j = pairs[:, 0], pairs[:, 1]
        self._t_pair = self.centers_mm[self._pair_j] - self.centers_mm[self._pair_i]

    # ------------------------------------------------------------------ public

    def triangulate(
        self,
        q: np.ndarray,
        *,
        refine: bool = True,
        sphere: tuple[np.ndarray, float] | None = None,
        max_residual_px: float | None = None,
    ) -> Triangulation:
        """Triangulate N points from their observations in the C cameras.

        Two or more cameras: the pair of visible rays closest to perpendicular gives a Mid2 estimate (``METHOD_PAIR``,
        ``used`` = that pair); with ``refine`` it is refined by Gauss-Newton to the minimum of the summed squared
        reprojection error over every camera that sees the point (``METHOD_REFINED``, ``used`` = those cameras). Exactly
        one camera and ``sphere`` given: the nearer intersection of its ray with the sphere (``METHOD_SPHERE``).
        Otherwise, or when the rays do not meet in front of the cameras: NaN and ``METHOD_NONE``.

        Args:
            q: (N, C, 2) observed pixels, NaN where camera c does not see point n (a NaN in either coordinate counts as
                unseen).
            refine: refine the pair estimate over all cameras that see the point.
            sphere: (center (3,) mm in the rig frame, radius mm) on which single-camera points are known to lie.
            max_residual_px: if given (requires ``refine``), the observation with the largest reprojection residual
                above this limit, px, is dropped and the point re-solved from the rest, until none exceeds it. A point
                down to two cameras that still exceed it is rejected (NaN, ``METHOD_NONE``): two rays cannot say which
                of them is wrong. Dropping never falls back to the sphere.

        Returns:
            The :class:`Triangulation`.

        Raises:
            ValueError: a malformed argument (shape, dtype, infinite values, bad sphere or limit).
        """
        q = self._check_q(q)
        center, radius = _check_sphere(sphere)
        if max_residual_px is not None:
            max_residual_px = float(max_residual_px)
            if not (np.isfinite(max_residual_px) and max_residual_px > 0):
                raise ValueError(f"max_residual_px: must be a positive finite number, got {max_residual_px}")
            if not refine:
                raise ValueError("max_residual_px: outlier rejection needs refine=True (it judges the refined point)")

        n, c = q.shape[:2]
        visible = np.all(~np.isnan(q), axis=-1)
        n_visible = visible.sum(axis=1)
        p = np.full((n, 3), np.nan)
        used = np.zeros((n, c), dtype=bool)
        residual = np.full(n, np.nan)
        method = np.full(n, METHOD_NONE, dtype=np.int8)
        if n == 0:
            return Triangulation(p, used, residual, method)
        rays = self._rays_rig(q, visible)

        todo = np.flatnonzero(n_visible >= 2)
        if todo.size:
            pk, usedk, resk, errk, ok = self._solve(q[todo], rays[todo], visible[todo], refine)
            p[todo], used[todo], residual[todo] = pk, usedk, resk
            method[todo] = np.where(ok, METHOD_REFINED if refine else METHOD_PAIR, METHOD_NONE)
            if max_residual_px is not None:
                self._reject_outliers(q, rays, todo, errk, max_residual_px, p, used, residual, method)
        failed = method == METHOD_NONE
        p[failed], used[failed], residual[failed] = np.nan, False, np.nan

        if center is not None:
            single = np.flatnonzero(n_visible == 1)
            if single.size:
                cam = np.argmax(visible[single], axis=1)
                ps, ok = self._on_sphere(rays[single, cam], cam, center, radius)
                p[single] = ps
                used[single[ok], cam[ok]] = True
                method[single[ok]] = METHOD_SPHERE
                q_hat = self._project_cam(ps[ok], cam[ok])
                residual[single[ok]] = np.linalg.norm(q[single[ok], cam[ok]] - q_hat, axis=-1)
        return Triangulation(p, used, residual, method)

    def project(self, p_mm: np.ndarray) -> np.ndarray:
        """Project points through every camera.

        Args:
            p_mm: (N, 3) points in the rig frame, mm.

        Returns:
            (N, C, 2) pixels; NaN where the point is not in front of the camera (or is NaN).
        """
        p_mm = _check_points(p_mm, "p_mm")
        out = np.full((self.n_cameras, p_mm.shape[0], 2), np.nan)
        for cams, lensmodel, intrinsics in self._groups:
            pc = self._in_cams(p_mm, cams)
            front = pc[..., 2] > 0
            # the points behind a camera are projected too (one broadcast call), then left NaN
            with np.errstate(invalid="ignore", divide="ignore"):
                q = mrcal.project(pc, lensmodel, intrinsics)
            out[cams] = np.where(front[..., None], q, np.nan)
        return np.ascontiguousarray(out.transpose(1, 0, 2))

    def ray_angle(self, i: int, j: int, p_mm: np.ndarray) -> np.ndarray:
        """Angle between the rays from cameras i and j to each point.

        Args:
            i: a camera index.
            j: another camera index.
            p_mm: (N, 3) points in the rig frame, mm.

        Returns:
            (N,) angles in [0, pi], rad; 90 degrees is the best-conditioned pair.
        """
        for name, k in (("i", i), ("j", j)):
            if not (isinstance(k, int | np.integer) and 0 <= k < self.n_cameras):
                raise ValueError(f"{name}: camera index must be an int in [0, {self.n_cameras}), got {k!r}")
        p_mm = _check_points(p_mm, "p_mm")
        a = p_mm - self.centers_mm[i]
        b = p_mm - self.centers_mm[j]
        # atan2 of |a x b| and a.b keeps full precision near 0 and pi, where arccos does not.
        return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("ni,ni->n", a, b))

    # ------------------------------------------------------------------ internals

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q)
        if not (np.issubdtype(q.dtype, np.floating) or np.issubdtype(q.dtype, np.integer)):
            raise ValueError(f"q: must hold real numbers, got dtype {q.dtype}")
        if q.ndim != 3 or q.shape[1] != self.n_cameras or q.shape[2] != 2:
            raise ValueError(f"q: must have shape (N, {self.n_cameras}, 2), got {q.shape}")
        q = q.astype(np.float64, copy=False)
        if np.isinf(q).any():
            raise ValueError("q: infinite pixel coordinates (use NaN for 'not seen')")
        return q

    def _reject_outliers(
        self,
        q: np.ndarray,
        rays: np.ndarray,
        rows: np.ndarray,
        err: np.ndarray,
        max_residual_px: float,
        p: np.ndarray,
        used: np.ndarray,
        residual: np.ndarray,
        method: np.ndarray,
    ) -> None:
        """Drop one observation at a time from refined points whose worst residual exceeds the limit; in place.

        The camera dropped is not simply the one with the largest residual: with three cameras the ML point spreads a
        gross error over all of them (each observation carries about half the fit), and the outlier is often not the
        worst. Instead every leave-one-out subset is solved and the most self-consistent one (least RMS residual) wins.
        An error along an epipolar line of the outlier and one good camera is undetectable by any method; this picks
        the smaller-residual explanation.
        """
        c = self.n_cameras
        for _ in range(c - 2):
            worst = np.where(used[rows], err, -np.inf).max(axis=1)
            bad = (method[rows] != METHOD_NONE) & (worst > max_residual_px)
            rows, err = rows[bad], err[bad]
            n_used = used[rows].sum(axis=1)
            # Two rays that disagree cannot say which of them is wrong.
            method[rows[n_used <= 2]] = METHOD_NONE
            rows, err = rows[n_used > 2], err[n_used > 2]
            if rows.size == 0:
                return
            best_rms = np.full(rows.size, np.inf)
            best = (p[rows].copy(), used[rows].copy(), residual[rows].copy(), err.copy())
            for k in range(c):
                has_k = used[rows, k]
                if not has_k.any():
                    continue
                sub = rows[has_k]
                allowed = used[sub].copy()
                allowed[:, k] = False
                pk, usedk, resk, errk, ok = self._solve(q[sub], rays[sub], allowed, True)
                better = np.zeros(rows.size, dtype=bool)
                better[has_k] = ok & (resk < best_rms[has_k])
                take = better[has_k]
                best_rms[better] = resk[take]
                for dst, src in zip(best, (pk, usedk, resk, errk), strict=True):
                    dst[better] = src[take]
            p[rows], used[rows], residual[rows], err = best
            method[rows[~np.isfinite(best_rms)]] = METHOD_NONE
        worst = np.where(used[rows], err, -np.inf).max(axis=1)
        method[rows[(method[rows] != METHOD_NONE) & (worst > max_residual_px)]] = METHOD_NONE

    def _rays_rig(self, q: np.ndarray, visible: np.ndarray) -> np.ndarray:
        """(N, C, 3) unit rays in the rig frame; a missing observation gets its camera's optical axis."""
        rays = np.empty(q.shape[:2] + (3,))
        for c in range(self.n_cameras):
            vis = visible[:, c]
            rays[:, c] = self._axes_rig[c]
            if vis.any():
                v = mrcal.unproject(q[vis, c], *self._lens[c])
                # mrcal.unproject(normalize=True) turns a failed unprojection into (0, 0, 0); keep NaN instead.
                v = v / np.linalg.norm(v, axis=-1, keepdims=True)
                rays[vis, c] = v @ self._R_cam_rig[c]
        bad = visible & ~np.all(np.isfinite(rays), axis=-1)
        if bad.any():
            # mrcal could not unproject these pixels (far outside the lens model's valid region). Quietly treating them
            # as unseen would hide a broken detector or calibration.
            n, c = np.argwhere(bad)[0]
            raise ValueError(f"q: pixel {q[n, c].tolist()} of point {n} cannot be unprojected by camera {c}")
        return rays

    def _solve(
        self, q: np.ndarray, rays: np.ndarray, allowed: np.ndarray, refine: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pair estimate (then refinement) for M points from the allowed observations (>= 2 each).

        Returns p (M, 3) mm, used (M, C), RMS residual (M,) px, per-camera residual norm (M, C) px, ok (M,).
        """
        m = q.shape[0]
        pi, pj = self._pair_i, self._pair_j
        score = np.abs(np.einsum("mpi,mpi->mp", rays[:, pi], rays[:, pj]))
        score[~(allowed[:, pi] & allowed[:, pj])] = np.inf
        p = np.full((m, 3), np.nan)
        ok = np.zeros(m, dtype=bool)
        pair = np.zeros(m, dtype=np.intp)
        pending = np.arange(m)
        # Mid2 only for the best pair of each point; the next best is tried where it fails, which is rare.
        for _ in range(pi.size):
            best = np.argmin(score[pending], axis=1)
            live = np.isfinite(score[pending, best])
            pending, best = pending[live], best[live]
            if pending.size == 0:
                break
            i, j = pi[best], pj[best]
            # In the rig orientation with the origin at camera i (Mid2 is rotation invariant), one broadcast call
            # serves points whose best pairs differ.
            p_rel = mrcal.triangulate_leecivera_mid2(rays[pending, i], rays[pending, j], self._t_pair[best])
            # Mid2 reports rays that do not converge in front of both cameras as exactly (0, 0, 0).
            good = np.any(p_rel != 0, axis=-1)
            rows = pending[good]
            p[rows] = self.centers_mm[i[good]] + p_rel[good]
            ok[rows], pair[rows] = True, best[good]
            score[pending[~good], best[~good]] = np.inf
            pending = pending[~good]
        rows = np.arange(m)
        if refine:
            used = allowed & ok[:, None]
            p = self._refine(p, q, used)
        else:
            used = np.zeros_like(allowed)
            used[rows, pi[pair]] = ok
            used[rows, pj[pair]] = ok
        err, front = self._reprojection_error(p, q, used)
        ok &= front
        n_used = np.maximum(used.sum(axis=1), 1)
        rms = np.sqrt(np.sum(np.where(used, err, 0.0) ** 2, axis=1) / n_used)
        return p, used, rms, err, ok

    def _refine(self, p: np.ndarray, q: np.ndarray, used: np.ndarray) -> np.ndarray:
        """Gauss-Newton on the reprojection error over the used cameras; rows with fewer than two are left as they are.

        The normal equations are kept as (3, 3, M) and (3, M) arrays: elementwise products over a long last axis run
        about ten times faster than batched einsum/matmul/solve on (M, 3, 3).
        """
        active = used.sum(axis=1) >= 2
        if not active.any():
            return p
        p = p.copy()
        pa, ua = p[active], used[active]
        qa = np.where(ua[..., None], q[active], 0.0)
        # Per lens-model group of the cameras any point uses: rotations (K, 3, 3), weights (K, M), pixels (K, M, 2).
        parts = []
        for cams, lensmodel, intrinsics in self._groups:
            keep = ua[:, cams].any(axis=0)
            if keep.any():
                k = cams[keep]
                parts.append((self._R_cam_rig[k], self._t_cam_rig[k][:, None, :], lensmodel, intrinsics[keep],
                              ua[:, k].T.astype(float), qa[:, k].transpose(1, 0, 2)))
        for _ in range(_MAX_ITERATIONS):
            jtj = np.zeros((3, 3, pa.shape[0]))
            jtr = np.zeros((3, pa.shape[0]))
            for R, t, lensmodel, intrinsics, w, qk in parts:
                pc = pa @ R.transpose(0, 2, 1) + t
                q_hat, dq_dpc, _ = mrcal.project(pc, lensmodel, intrinsics, get_gradients=True)
                jac = (dq_dpc @ R[:, None]).transpose(0, 2, 3, 1) * w[:, None, None, :]  # (K, 2, 3, M)
                r = (qk - q_hat).transpose(0, 2, 1) * w[:, None, :]  # (K, 2, M)
                jtj += np.sum(np.sum(jac[:, :, :, None, :] * jac[:, :, None, :, :], axis=1), axis=0)
                jtr += np.sum(np.sum(jac * r[:, :, None, :], axis=1), axis=0)
            dp = _solve_sym3(jtj, jtr).T
            pa += dp
            # NaN steps (degenerate normal equations) end up as NaN points, which the front-of-camera test rejects.
            if not np.any(np.abs(dp) >= _STEP_TOL_MM):
                break
        p[active] = pa
        return p

    def _reprojection_error(self, p: np.ndarray, q: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-camera residual norms (M, C) px (NaN where unused) and whether p is in front of every used camera."""
        err = np.full(used.shape, np.nan)
        front = np.ones(used.shape[0], dtype=bool)
        for cams, lensmodel, intrinsics in self._groups:
            keep = used[:, cams].any(axis=0)
            if not keep.any():
                continue
            k, u = cams[keep], used[:, cams[keep]].T  # u: (K, M)
            # every point through every camera of the group (one broadcast call), kept where used
            pc = self._in_cams(p, k)
            with np.errstate(invalid="ignore"):
                e = np.linalg.norm(q[:, k].transpose(1, 0, 2) - mrcal.project(pc, lensmodel, intrinsics[keep]),
                                   axis=-1)
            err[:, k] = np.where(u, e, np.nan).T
            front &= np.all(~u | (pc[..., 2] > 0), axis=0)
        return err, front

    def _project_cam(self, p: np.ndarray, cam: np.ndarray) -> np.ndarray:
        """(M, 2) pixels of points p (M, 3) each through its own camera cam (M,)."""
        out = np.empty((p.shape[0], 2))
        for c in np.unique(cam):
            sel = cam == c
            out[sel] = mrcal.project(self._in_cams(p[sel], c), *self._lens[c])
        return out

    def _in_cams(self, p: np.ndarray, cams: np.ndarray | int) -> np.ndarray:
        """Rig-frame points p (M, 3) in the frames of cameras ``cams``: (K, M, 3) for an index array of K, (M, 3) for
        one camera's index."""
        R, t = self._R_cam_rig[cams], self._t_cam_rig[cams]
        return p @ R.T + t if R.ndim == 2 else p @ R.transpose(0, 2, 1) + t[:, None, :]

    def _on_sphere(
        self, rays: np.ndarray, cam: np.ndarray, center: np.ndarray, radius: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearer forward intersection of unit rays (M, 3) from cameras cam (M,) with a sphere; NaN where none."""
        o = self.centers_mm[cam] - center
        b = np.einsum("mi,mi->m", rays, o)
        disc = b * b - (np.einsum("mi,mi->m", o, o) - radius * radius)
        root = np.sqrt(np.maximum(disc, 0.0))
        near, far = -b - root, -b + root
        # A camera inside the sphere sees it from within: only the far root lies ahead of it.
        s = np.where(near > 0, near, far)
        ok = (disc >= 0) & (s > 0)
        p = np.where(ok[:, None], self.centers_mm[cam] + s[:, None] * rays, np.nan)
        return p, ok


def triangulate_ml(models: Sequence[mrcal.cameramodel], q: np.ndarray, analytic: bool = True) -> np.ndarray:
    """Reference maximum-likelihood triangulation, one point at a time (slow: for tests and benchmarks only).

    Minimises the summed squared reprojection error over all cameras that see each point with
    ``scipy.optimize.least_squares`` (MINPACK's Levenberg-Marquardt), from the linear least-squares closest point to
    all the rays.

    Args:
        models: the C camera models (extrinsics ``rt_cam_ref`` = ``rt_cam_rig``, mm).
        q: (N, C, 2) observed pixels, NaN where unseen.
        analytic: the Jacobian from mrcal's own gradients of its transform and projection (the default: about twice
            as fast), else scipy's finite differences; both reach the same minimum.

    Returns:
        (N, 3) points in the rig frame, mm; NaN where fewer than two cameras see the point.
    """
    from scipy.optimize import least_squares

    models = list(models)
    q = np.asarray(q, dtype=float)
    if q.ndim != 3 or q.shape[1] != len(models) or q.shape[2] != 2:
        raise ValueError(f"q: must have shape (N, {len(models)}, 2), got {q.shape}")
    if np.isinf(q).any():
        raise ValueError("q: infinite pixel coordinates (use NaN for 'not seen')")
    rts = [np.asarray(m.rt_cam_ref(), dtype=float) for m in models]
    lens = [m.intrinsics() for m in models]
    rt_rig_cam = [mrcal.invert_rt(rt) for rt in rts]
    out = np.full((q.shape[0], 3), np.nan)
    for n in range(q.shape[0]):
        cams = [c for c in range(len(models)) if np.all(np.isfinite(q[n, c]))]
        if len(cams) < 2:
            continue
        # Closest point to all rays: sum_c (I - d d^T) (x - o) = 0.
        a, rhs = np.zeros((3, 3)), np.zeros(3)
        for c in cams:
            d = mrcal.rotate_point_r(rt_rig_cam[c][:3], mrcal.unproject(q[n, c], *lens[c], normalize=True))
            proj = np.eye(3) - np.outer(d, d)
            a += proj
            rhs += proj @ rt_rig_cam[c][3:]
        x0 = np.linalg.solve(a, rhs)

        def residual(x: np.ndarray, n: int = n, cams: list[int] = cams) -> np.ndarray:
            return np.concatenate(
                [mrcal.project(mrcal.transform_point_rt(rts[c], x), *lens[c]) - q[n, c] for c in cams]
            )

        def jacobian(x: np.ndarray, cams: list[int] = cams) -> np.ndarray:
            rows = []
            for c in cams:
                pc, _, dpc_dx = mrcal.transform_point_rt(rts[c], x, get_gradients=True)
                rows.append(mrcal.project(pc, *lens[c], get_gradients=True)[1] @ dpc_dx)
            return np.concatenate(rows)

        out[n] = least_squares(residual, x0, jac=jacobian if analytic else "2-point", method="lm", xtol=1e-15,
                               ftol=1e-15, gtol=1e-15).x
    return out


def _solve_sym3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve symmetric 3x3 systems a (3, 3, M) x = b (3, M) by cofactors; (3, M), NaN/inf where a is singular."""
    a00, a01, a02, a11, a12, a22 = a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
        return np.stack(
            [
                (c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv_det,
                (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv_det,
                (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv_det,
            ]
        )


def _check_points(p: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(p)
    if not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)):
        raise ValueError(f"{name}: must hold real numbers, got dtype {p.dtype}")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: must have shape (N, 3), got {p.shape}")
    p = p.astype(np.float64, copy=False)
    if np.isinf(p).any():
        raise ValueError(f"{name}: infinite coordinates")
    return p


def _check_sphere(sphere: tuple[np.ndarray, float] | None) -> tuple[np.ndarray | None, float]:
    if sphere is None:
        return None, np.nan
    try:
        center, radius = sphere
    except (TypeError, ValueError):
        raise ValueError("sphere: must be (center (3,) mm, radius mm)") from None
    center = np.asarray(center, dtype=float)
    if center.shape != (3,) or not np.all(np.isfinite(center)):
        raise ValueError(f"sphere: center must be 3 finite numbers (mm), got {center!r}")
    radius = float(radius)
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"sphere: radius must be a positive finite number (mm), got {radius}")
    return center, radius
