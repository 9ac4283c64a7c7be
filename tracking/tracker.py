"""The tracker: spots of three cameras in, labelled LEDs and poses of eye and instruments out, frame by frame.

Each frame: clean the spots (non-finite or out-of-image centroids are rejected and counted), assign them to the LEDs
expected in each camera (:func:`tracking.correspond.associate`), triangulate every LED from the cameras that see it
(best pair, refined over all; a camera that lost the LED is simply absent, so the remaining pair takes over in the
same frame; an equator LED seen by one camera only is put on the eye sphere and flagged), acquire from scratch any
LED still missing, and compute the poses. The expectations for the next frame are the projections of this frame's
LEDs into every camera, so an LED that reappears in a camera is picked up again at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mechanical.rig import EQUATOR_LEDS, LED_NAMES, TROCARS, Rig
from tracking import correspond
from tracking.filter import OneEuro
from tracking.poses import ToolPose, eye_rotation, eye_rotation_batch, quaternion, tool_pose
from tracking.triangulate import METHOD_NONE, METHOD_PAIR, METHOD_REFINED, METHOD_SPHERE, Triangulator

METHOD_NAMES = {METHOD_NONE: None, METHOD_PAIR: "pair", METHOD_REFINED: "refined", METHOD_SPHERE: "sphere"}


@dataclass
class TrackedFrame:
    """The tracker's output for one exposure (rig frame, mm).

    Attributes:
        frame, t: exposure number and mid-exposure time (s).
        leds: LED name -> position (3,) or None when no camera saw it (never invented).
        views: LED name -> the camera indices used.
        residual_px: LED name -> RMS reprojection residual over the used cameras (None where not tracked).
        method: LED name -> ``pair``, ``refined``, ``sphere`` (one camera, on the eye sphere) or None.
        R_rig_eye: the eye's rotation (3, 3), or None before the equator LEDs were ever seen.
        tools: trocar name -> :class:`ToolPose`, for the tips tracked.
        q_wxyz: the eye's rotation as a quaternion (w, x, y, z), when already computed (else from ``R_rig_eye``).
        rejected_spots: spots refused as non-finite or outside the image.
        unmatched_spots: spots that matched no LED (reflections, noise).
        missing_cameras: cameras that sent nothing this frame.
    """

    frame: int
    t: float
    leds: dict[str, np.ndarray | None]
    views: dict[str, list[int]]
    residual_px: dict[str, float | None]
    method: dict[str, str | None]
    R_rig_eye: np.ndarray | None
    tools: dict[str, ToolPose] = field(default_factory=dict)
    rejected_spots: int = 0
    unmatched_spots: int = 0
    missing_cameras: list[int] = field(default_factory=list)
    q_wxyz: np.ndarray | None = None

    def to_json(self) -> dict:
        """The replay-output record of DESIGN.md (plus ``residual_px``, ``method``, depths and spot counts)."""
        tools = {}
        for name in TROCARS:
            pose = self.tools.get(name)
            tools[name] = None if pose is None else {"tip": _l(pose.tip_mm), "axis": _l(pose.axis),
                                                     "depth_mm": pose.depth_mm}
        return {
            "frame": self.frame, "t": self.t,
            "leds": {n: None if p is None else _l(p) for n, p in self.leds.items()},
            "views": self.views,
            "eye_rotation": (None if self.R_rig_eye is None else
                             _l(self.q_wxyz) if self.q_wxyz is not None else quaternion(self.R_rig_eye)),
            "tools": tools,
            "residual_px": self.residual_px,
            "method": self.method,
            "rejected_spots": self.rejected_spots,
            "unmatched_spots": self.unmatched_spots,
            "missing_cameras": self.missing_cameras,
        }


def _l(v: np.ndarray) -> list[float]:
    return [float(x) for x in v]


class Tracker:
    """Tracks the rig's four LEDs from per-camera spots; keeps the history that association needs.

    Args:
        rig: the rig (camera models, eye sphere, LEDs, trocars, the instruments mounted).
        gate_px: how far (px) a spot may lie from where its LED is expected.
        max_residual_px: an observation reprojecting worse than this (px) is dropped as an outlier.
        smoothing: One-Euro parameters (``min_cutoff_hz``, ``beta``, ``d_cutoff_hz``) to smooth the output LED
            positions (and so the poses) with; None for none. Association always uses the unsmoothed positions.
    """

    def __init__(self, rig: Rig, gate_px: float = 8.0, max_residual_px: float = 2.0,
                 smoothing: dict[str, float] | None = None):
        self.rig = rig
        self._filters = {n: OneEuro(**smoothing) for n in LED_NAMES} if smoothing is not None else None
        self.tri = Triangulator([c.model for c in rig.cameras])
        self.sizes = [c.imagersize for c in rig.cameras]
        self.gate_px, self.max_residual_px = gate_px, max_residual_px
        self.names = list(LED_NAMES)
        self._expected: np.ndarray | None = None  # (L, C, 2) px
        self._R: np.ndarray | None = None
        self._shaft = {t: rig.instruments[rig.mount[t]].length_mm for t in TROCARS}
        from mechanical.transforms import T_from_rt, invert_T

        self._centers = [invert_T(T_from_rt(c.model.rt_cam_ref()))[:3, 3] for c in rig.cameras]
        self._last: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        """Forget the history (the next frame is acquired from scratch)."""
        self._expected, self._R = None, None
        self._last = {}
        for f in (self._filters or {}).values():
            f.reset()

    def regions_of_interest(self, camera: int) -> np.ndarray | None:
        """Where camera ``camera`` should look for the LEDs in the next exposure: the projections (K, 2) of the LEDs
        tracked so far, (u, v) px, one row per LED it expects (for :func:`tracking.spots.detect_spots`'s ``rois``).

        Returns:
            The (K, 2) centres, K >= 1, or None when the tracker expects nothing in that camera (before the first
            frame, after :meth:`reset`, or with every LED lost there): the whole frame must be searched.

        Raises:
            ValueError: ``camera`` is not the index of one of the rig's cameras.
        """
        if isinstance(camera, bool) or not isinstance(camera, int | np.integer) or not 0 <= camera < len(self.sizes):
            raise ValueError(f"camera: expected a camera index 0..{len(self.sizes) - 1}, got {camera!r}")
        if self._expected is None:
            return None
        e = self._expected[:, camera]
        e = e[np.all(np.isfinite(e), axis=1)]
        return e if len(e) else None

    def _clean(self, spots: list[np.ndarray | None]) -> tuple[list[np.ndarray], int, list[int]]:
        out, rejected, missing = [], 0, []
        for c, s in enumerate(spots):
            if s is None:
                missing.append(c)
                out.append(np.zeros((0, 4)))
                continue
            if not (isinstance(s, np.ndarray) and s.dtype == np.float64 and s.ndim == 2 and s.shape[1] == 4):
                s = np.asarray(s, dtype=float).reshape(-1, 4)
            if len(s) == 0:
                out.append(s)
                continue
            w, h = self.sizes[c]
            u, v = s[:, 0], s[:, 1]
            # Comparisons with NaN are false, so a NaN or infinite centroid fails the bounds by itself.
            ok = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5) & np.isfinite(s[:, 2:]).all(axis=1)
            if ok.all():
                out.append(s)
            else:
                rejected += int(np.count_nonzero(~ok))
                out.append(s[ok])
        return out, rejected, missing

    def track(self, frame: int, t: float, spots: list[np.ndarray | None]) -> TrackedFrame:
        """Track one exposure.

        Args:
            frame: exposure number.
            t: mid-exposure time, s.
            spots: per camera, its (N, 4) spots [u, v, flux, area], or None if the camera sent nothing.
        """
        if len(spots) != len(self.sizes):
            raise ValueError(f"spots: expected {len(self.sizes)} cameras, got {len(spots)}")
        clean, rejected, missing = self._clean(spots)
        L, C = len(self.names), len(clean)
        assigned = np.full((L, C), -1, dtype=int)
        if self._expected is not None:
            for c in range(C):
                assigned[:, c] = correspond.associate(self._expected[:, c], clean[c], self.gate_px)
        tr = self._solve(clean, assigned)
        lost = [i for i in range(L) if not np.isfinite(tr.p_mm[i, 0])]
        if lost:
            free = [np.delete(clean[c], assigned[:, c][assigned[:, c] >= 0], axis=0) for c in range(C)]
            keep = [np.setdiff1d(np.arange(len(clean[c])), assigned[:, c]) for c in range(C)]
            named = correspond.label(correspond.acquire(self.tri, free), self.rig, self._shaft)
            changed = False
            for name, cand in named.items():
                i = self.names.index(name)
                if i in lost:
                    assigned[i] = [keep[c][s] if s >= 0 else -1 for c, s in enumerate(cand.spots)]
                    changed = True
            if changed:
                tr = self._solve(clean, assigned)
        return self._frame(frame, t, clean, assigned, tr, rejected, missing)

    def track_many(self, frames: list[tuple[int, float, list[np.ndarray | None]]],
                   block: int = 64) -> list[TrackedFrame]:
        """Track many exposures in order, as :meth:`track` would, batching the triangulation (for replay).

        Within a block, each frame's spots are assigned to where the LED was seen in the previous frame of the same
        camera (to its projection at the block's start where that camera had lost it), and all the block's LEDs are
        triangulated in one vectorised call. A frame in which an LED is lost goes through :meth:`track`, which
        acquires it again. The result differs from frame-by-frame tracking only in when a camera that lost an LED
        picks it up again (at the latest, the next block).

        Args:
            frames: (frame, t, spots per camera) in order; see :meth:`track`.
            block: frames per batch.
        """
        out: list[TrackedFrame] = []
        i = 0
        while i < len(frames):
            if self._expected is None:
                out.append(self.track(*frames[i]))
                i += 1
                continue
            done = self._track_block(frames[i:i + block])
            out.extend(done)
            i += len(done)
            if i < len(frames) and len(done) < block:
                out.append(self.track(*frames[i]))
                i += 1
        return out

    def _track_block(self, chunk: list[tuple[int, float, list[np.ndarray | None]]]) -> list[TrackedFrame]:
        L, C = len(self.names), len(self.sizes)
        gate2 = self.gate_px**2
        nan = float("nan")
        # Plain lists in this per-frame loop: a handful of numbers per camera, where numpy's per-call cost dominates.
        exp = self._expected.tolist()
        expected = [[exp[i][c] for i in range(L)] for c in range(C)]
        rows: list[list[list[float]]] = []
        prepared = []
        for _, _, spots in chunk:
            if len(spots) != C:
                raise ValueError(f"spots: expected {C} cameras, got {len(spots)}")
            clean, rejected, missing = self._clean(spots)
            frame_rows = [[[nan, nan] for _ in range(C)] for _ in range(L)]
            assigned = []
            for c in range(C):
                su, sv = clean[c][:, 0].tolist(), clean[c][:, 1].tolist()
                a = correspond.associate_lists(expected[c], su, sv, gate2)
                for i, k in enumerate(a):
                    if k >= 0:
                        uv = [su[k], sv[k]]
                        frame_rows[i][c] = uv
                        expected[c][i] = uv
                assigned.append(a)
            rows.extend(frame_rows)
            prepared.append((clean, np.array(assigned, dtype=int).T, rejected, missing))
        q = np.array(rows, dtype=float)
        tr = self.tri.triangulate(q, refine=True,
                                  sphere=(self.rig.eye_center_mm, self.rig.eye_radius_mm),
                                  max_residual_px=self.max_residual_px)
        return self._block_frames(chunk, prepared, tr)

    def _block_frames(self, chunk, prepared, tr) -> list[TrackedFrame]:
        """Turn a block's triangulation into frames, in order, up to the first frame with an LED lost.

        The poses of the common frames (every LED triangulated, none on the sphere, no smoothing) are computed for
        the whole block at once; the others go through :meth:`_frame` one by one.
        """
        from scipy.spatial.transform import Rotation

        L, C, B = len(self.names), len(self.sizes), len(chunk)
        c = self.rig.eye_center_mm
        p = tr.p_mm.reshape(B, L, 3)
        used = tr.used.reshape(B, L, C)
        meth = tr.method.reshape(B, L)
        res = tr.residual_px.reshape(B, L)
        finite = np.all(np.isfinite(p[..., 0]), axis=1)
        fast = finite & ~np.any(meth == METHOD_SPHERE, axis=1) & (self._filters is None)
        ia, ib = self.names.index(EQUATOR_LEDS[0]), self.names.index(EQUATOR_LEDS[1])
        R = np.full((B, 3, 3), np.nan)
        quat = np.full((B, 4), np.nan)
        if fast.any():
            R[fast] = eye_rotation_batch(p[fast, ia], p[fast, ib], self.rig.leds[EQUATOR_LEDS[0]],
                                         self.rig.leds[EQUATOR_LEDS[1]], c)
            qf = Rotation.from_matrix(R[fast]).as_quat(scalar_first=True)
            quat[fast] = qf * np.where(qf[:, :1] < 0, -1.0, 1.0)
        tools = {}
        for trocar in TROCARS:
            tip = p[:, self.names.index(f"{trocar}_tip")]
            troc = c + np.einsum("bij,j->bi", R, self.rig.trocars[trocar] - c)
            d = tip - troc
            depth = np.linalg.norm(d, axis=1)
            tools[trocar] = (tip, troc, d / depth[:, None], depth.tolist())
        used_l, res_l, meth_l = used.tolist(), res.tolist(), meth.tolist()
        out: list[TrackedFrame] = []
        for j, (frame, t, _) in enumerate(chunk):
            clean, assigned, rejected, missing = prepared[j]
            if not fast[j]:
                part = _Slice(tr, j * L, (j + 1) * L)
                self._fix_sphere(part)
                if not np.all(np.isfinite(part.p_mm[:, 0])):
                    break
                out.append(self._frame(frame, t, clean, assigned, part, rejected, missing, project=False))
                continue
            leds = {n: p[j, i] for i, n in enumerate(self.names)}
            views = {n: [k for k in range(C) if used_l[j][i][k]] for i, n in enumerate(self.names)}
            n_used = sum(1 for i in range(L) for k in range(C) if used_l[j][i][k] and assigned[i, k] >= 0)
            poses = {tr_: ToolPose(tip_mm=v[0][j], axis=v[2][j], depth_mm=v[3][j], trocar_mm=v[1][j])
                     for tr_, v in tools.items()}
            out.append(TrackedFrame(
                frame=frame, t=t, leds=leds, views=views,
                residual_px={n: res_l[j][i] for i, n in enumerate(self.names)},
                method={n: METHOD_NAMES[meth_l[j][i]] for i, n in enumerate(self.names)},
                R_rig_eye=R[j], tools=poses, rejected_spots=rejected,
                unmatched_spots=sum(len(s) for s in clean) - n_used, missing_cameras=missing, q_wxyz=quat[j]))
            self._last.update(leds)
            self._R = R[j]
        if out:
            self._expected = self.tri.project(np.array([self._last[n] for n in self.names]))
        return out

    def _solve(self, clean: list[np.ndarray], assigned: np.ndarray):
        L, C = assigned.shape
        q = np.full((L, C, 2), np.nan)
        for c in range(C):
            m = assigned[:, c] >= 0
            q[m, c] = clean[c][assigned[m, c], :2]
        tr = self.tri.triangulate(q, refine=True, sphere=(self.rig.eye_center_mm, self.rig.eye_radius_mm),
                                  max_residual_px=self.max_residual_px)
        self._fix_sphere(tr)
        return tr

    def _fix_sphere(self, tr) -> None:
        for i, name in enumerate(self.names):
            if tr.method[i] != METHOD_SPHERE:
                continue
            if name not in EQUATOR_LEDS:
                tr.p_mm[i] = np.nan  # a tip is inside the eye: one camera cannot place it
                tr.method[i] = METHOD_NONE
                tr.used[i] = False
                tr.residual_px[i] = np.nan
            else:
                tr.p_mm[i] = self._sphere_root(name, int(np.nonzero(tr.used[i])[0][0]), tr.p_mm[i])

    def _sphere_root(self, name: str, camera: int, p: np.ndarray) -> np.ndarray:
        """Of the two places a camera ray meets the eye sphere, the one where the equator LED can be.

        The ray usually crosses the transparent lower shell before reaching an LED on the far side, so the nearer
        intersection is not always right: take the one nearest the LED's last position, or, without a history, the
        one nearest the equator of the last known eye rotation.
        """
        C = self._centers[camera]
        c, R = self.rig.eye_center_mm, self.rig.eye_radius_mm
        u = (p - C) / np.linalg.norm(p - C)
        m = C - c
        b = float(m @ u)
        disc = max(b * b - (float(m @ m) - R * R), 0.0)
        roots = [C + (-b - np.sqrt(disc)) * u, C + (-b + np.sqrt(disc)) * u]
        if name in self._last:
            return min(roots, key=lambda r: float(np.linalg.norm(r - self._last[name])))
        axis = (self._R if self._R is not None else np.eye(3))[:, 2]
        return min(roots, key=lambda r: abs(float((r - c) @ axis)))

    def _frame(self, frame, t, clean, assigned, tr, rejected, missing, project: bool = True,
               R: np.ndarray | None = None) -> TrackedFrame:
        leds, views, res, meth = {}, {}, {}, {}
        for i, name in enumerate(self.names):
            ok = np.isfinite(tr.p_mm[i, 0])
            leds[name] = tr.p_mm[i].copy() if ok else None
            if ok:
                self._last[name] = leds[name]
                if self._filters is not None:
                    leds[name] = self._filters[name](t, leds[name])
            elif self._filters is not None:
                self._filters[name].reset()
            views[name] = [int(c) for c in np.nonzero(tr.used[i])[0]] if ok else []
            res[name] = float(tr.residual_px[i]) if ok and np.isfinite(tr.residual_px[i]) else None
            meth[name] = METHOD_NAMES[int(tr.method[i])] if ok else None
        c = self.rig.eye_center_mm
        if R is not None and self._filters is None:
            self._R = R
        else:
            self._R = eye_rotation({n: leds[n] for n in EQUATOR_LEDS if leds[n] is not None}, self.rig.leds, c,
                                   self._R)
        tools = {}
        if self._R is not None:
            for trocar in TROCARS:
                tip = leds[f"{trocar}_tip"]
                if tip is not None:
                    tools[trocar] = tool_pose(tip, self.rig.trocars[trocar], self._R, c)
        used_spots = sum(int(np.sum(assigned[:, k][tr.used[:, k]] >= 0)) for k in range(assigned.shape[1]))
        unmatched = sum(len(s) for s in clean) - used_spots
        if project:
            # Expect each tracked LED where it projects; an LED lost everywhere is expected nowhere (acquired again).
            p = np.where(np.isfinite(tr.p_mm), tr.p_mm, 0.0)
            expected = self.tri.project(p)
            expected[~np.isfinite(tr.p_mm[:, 0])] = np.nan
            self._expected = expected
        return TrackedFrame(frame=frame, t=t, leds=leds, views=views, residual_px=res, method=meth,
                            R_rig_eye=None if self._R is None else self._R.copy(), tools=tools,
                            rejected_spots=rejected, unmatched_spots=unmatched, missing_cameras=missing)


class _Slice:
    """Rows [a, b) of a :class:`Triangulation`, as views (edits write through)."""

    def __init__(self, tr, a: int, b: int):
        self.p_mm, self.used = tr.p_mm[a:b], tr.used[a:b]
        self.residual_px, self.method = tr.residual_px[a:b], tr.method[a:b]
