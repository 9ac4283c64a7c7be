"""The tracker: spots of three cameras in, labelled LEDs and poses of eye and instruments out, frame by frame.

Each frame: clean the spots (non-finite or out-of-image centroids are rejected and counted), assign them to the LEDs
expected in each camera (:func:`tracking.correspond.assign`), triangulate every LED from the cameras that see it
(best pair, refined over all; a camera that lost the LED is simply absent, so the remaining pair takes over in the
same frame; an equator LED seen by one camera only is put on the eye sphere and flagged), acquire from scratch any
LED still missing, and compute the poses. Each LED is expected where its motion model predicts it, projected into
every camera, so an LED that reappears in a camera is picked up again at once (see :meth:`Tracker.track`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mechanical.occlusion import segment_distance
from mechanical.rig import EQUATOR_LEDS, LED_NAMES, TROCARS, Rig
from tracking import correspond
from tracking.filter import OneEuro
from tracking.poses import ToolPose, eye_rotation, eye_rotation_batch, quaternion, tool_pose
from tracking.triangulate import METHOD_NONE, METHOD_PAIR, METHOD_REFINED, METHOD_SPHERE, Triangulator

# A prediction holds this long after an LED's last fix (s); beyond, the LED is acquired afresh.
PREDICT_S = 0.25
# An LED's gate grows by this share of its predicted motion in the image (px per px), up to MAX_GATE_PX.
MOTION_GATE = 1.0
MAX_GATE_PX = 250.0
# A triangulated LED this far off where the rig allows it (mm) has been given a wrong spot.
PLAUSIBLE_MM = 1.0
# A prediction's uncertainty (1 sigma, mm): the noise of a fix, plus what a hand's acceleration can add since it
# (a brisk move turns at about 1.5 m/s^2: 0.2 mm after 1/60 s, 0.8 mm after 1/30 s, 20 mm after 10 missed frames
# at 60 Hz).
SIGMA0_MM = 0.05
ACCEL_MM_S2 = 1500.0
# ... up to where the prediction tells no more than the eye does: a Gaussian of this sigma spreads over about the
# vitreous cavity's volume (15.7 sigma^3 = 4/3 pi 12^3 mm^3).
SIGMA_MAX_MM = 7.7
# The tips' labels: the labelling whose fixes are the likelier under the predictions (twice the negative
# log-likelihood of a 3-D Student t with SWAP_NU degrees of freedom and each prediction's sigma) is taken where it is
# smaller by SWAP_CHI2 (a likelihood ratio of e^5, about 150); within that either way they are doubtful, unless the
# kept labelling fits within SWAP_MIN_SIGMA.
SWAP_CHI2 = 10.0
SWAP_NU = 3.0
# One tip fixed and the other not: the fix is one tip's or the other's, and goes to the one whose prediction it fits
# the likelier by this much (a likelihood ratio of e).
SWAP_ONE_CHI2 = 2.0
SWAP_MIN_SIGMA = 3.0
# A fix more than this far (mm) from the ray on which one camera sees the other tip is not the other tip's.
RAY_MM = 1.0
# Where the motion cannot tell the tips apart, their sides can if one labelling needs this much less insertion (mm).
SIDE_MARGIN_MM = 2.0
# Where the motion cannot tell the tips apart, the labelling whose shafts pass this much further apart (mm) is taken.
CLEARANCE_MARGIN_MM = 0.1
# A tip fixed this far from its prediction (mm) while the other tip is lost is doubtful (it may be the other's).
LONE_TIP_MM = 4.0
# A camera that takes up an LED again (after an occlusion, or a spot paired afresh) must see about the flux it last
# saw of it: a reflection's brightness has nothing to do with the LED's. The LED's own changes slowly: its distance
# to a camera varies by under 15 % across the cavity (under 0.3 in log flux); a fibre tip's broad cone keeps its
# flux within a factor of 2 of where it was; an equator LED's emission also turns with the eye (cosine of up to
# about 60 degrees), within a factor of 3. Beyond, the spot is not the LED's (|log flux ratio|).
FLUX_LOG_TIP = float(np.log(2.0))
FLUX_LOG_EQUATOR = float(np.log(3.0))
# Blocks of this many frames or more are associated at once (Tracker._associate_at_once) before the loop takes over.
VECTOR_BLOCK = 16
# An LED fixed a frame ago that lost its spots looks again this many gates out (see Tracker._second_chance).
SECOND_GATE = 3.0
# ... and keeps what it finds there only if its fix then lies within this many sigmas of its prediction.
SECOND_SIGMAS = 3.0
# A tip held on one camera's ray and fixed again from two cameras is confirmed in that exposure if its two rays meet
# as closely as the tip's own fixes do: its squared reprojection residual (summed over the two cameras: one degree
# of freedom, the distance from the epipolar line) within EPIPOLAR_CHI2 (4 sigma) of the centroid noise the tip's
# fixes show (each fix's squared residuals summed over its n cameras, over their 2n - 3 degrees of freedom: a
# running mean over about RESIDUAL_MEMORY fixes, once RESIDUAL_WARMUP have been seen, each sample at most
# RESIDUAL_CLIP means). A reflection that lands in the gate lies on the epipolar line only by chance.
EPIPOLAR_CHI2 = 16.0
RESIDUAL_MEMORY = 64
RESIDUAL_WARMUP = 8
RESIDUAL_CLIP = 25.0
# A tip's fix whose squared residuals, summed over its cameras, exceed APART_CHI2 times the tip's noise (8 sigma for
# two cameras' one degree of freedom) is not one LED's spots: two cameras' rays pass within the 2-px residual limit
# near any epipolar line, and a third camera's spot within it may be a reflection of the tip's flux. On 72 streams
# of 6 s at 30 and 60 Hz the true fixes reached 17.8 (two cameras) and 26.4 (three); the pairs of another LED's spot
# or a reflection that missed at all, 232 and more. Stricter than EPIPOLAR_CHI2, which confirms a fix at once; this
# takes one apart.
APART_CHI2 = 64.0
# acquisition's rounds in a frame: a second looks again for an LED whose pair the first one's fixes broke up
ACQUIRE_ROUNDS = 2

TIPS = tuple(f"{trocar}_tip" for trocar in TROCARS)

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
        doubtful: LEDs found this frame but not reported (their position is None): named by the geometry alone,
            without a history, from two cameras, where a reflection could look the same; reported from the next
            frame on if found again where they should be.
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
    doubtful: list[str] = field(default_factory=list)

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
            **({"doubtful": self.doubtful} if self.doubtful else {}),
        }


def _unplace(tr, i: int) -> None:
    """Take LED ``i``'s position out of a triangulation (not placed, no camera used)."""
    tr.p_mm[i] = np.nan
    tr.method[i] = METHOD_NONE
    tr.used[i] = False
    tr.residual_px[i] = np.nan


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
        self._contact_mm = sum(rig.instruments[rig.mount[t]].radius_mm for t in TROCARS)
        # the equator LEDs' angle about the eye's centre (the eye is rigid: the same in every frame)
        self._equator_angle = correspond._angle(rig.leds[EQUATOR_LEDS[0]] - rig.eye_center_mm,
                                                rig.leds[EQUATOR_LEDS[1]] - rig.eye_center_mm)
        from mechanical.transforms import T_from_rt, invert_T

        self._centers = [invert_T(T_from_rt(c.model.rt_cam_ref()))[:3, 3] for c in rig.cameras]
        self._last: dict[str, np.ndarray] = {}
        # motion model: per LED its velocity (mm/s) from its last two fixes, frames missed, its last fix (p, t)
        self._vel: dict[str, np.ndarray] = {}
        self._misses: dict[str, int] = dict.fromkeys(self.names, 0)
        self._prev_fix: dict[str, tuple[np.ndarray, float]] = {}
        self._tentative: set[str] = set()  # LEDs acquired by the geometry alone, not yet confirmed
        # a tip seen by one camera only: its ray this frame (camera centre, unit direction), and when its prediction
        # was last put back on such a ray (it is held there, not fixed: see track)
        self._rays: dict[str, tuple[np.ndarray, np.ndarray, int]] = {}  # (camera centre, direction, camera)
        self._anchor_t: dict[str, float] = {}
        # the camera whose ray last held each such tip, until its next fix
        self._ray_camera: dict[str, int] = {}
        # for the batched path: the last frame's time, each LED's image velocity (L, C, 2) px/s, the cameras used
        self._t_prev_frame: float | None = None
        self._uv_vel = np.zeros((len(self.names), len(self.sizes), 2))
        self._whole_block = False  # whether the last block was tracked to its end (see _track_block)
        self._views_last: dict[str, list[int]] = {}
        # each LED's flux as each camera last saw it in a fix (L, C); NaN where never
        self._flux = np.full((len(self.names), len(self.sizes)), np.nan)
        self._flux_tol = np.array([FLUX_LOG_EQUATOR if n in EQUATOR_LEDS else FLUX_LOG_TIP for n in self.names])
        # each tip's centroid noise as its fixes show it: (fixes seen, mean squared residual per degree of freedom)
        self._noise: dict[str, tuple[int, float]] = {}
        # the cameras that saw each LED last (its last reported fix, or the one camera whose ray held it), and when
        self._seen_by: dict[str, tuple[frozenset[int], float]] = {}

    def reset(self) -> None:
        """Forget the history (the next frame is acquired from scratch)."""
        self._expected, self._R = None, None
        self._last, self._vel = {}, {}
        self._misses = dict.fromkeys(self.names, 0)
        self._prev_fix = {}
        self._tentative = set()
        self._rays, self._anchor_t, self._ray_camera = {}, {}, {}
        self._t_prev_frame = None
        self._uv_vel = np.zeros((len(self.names), len(self.sizes), 2))
        self._whole_block = False  # whether the last block was tracked to its end (see _track_block)
        self._views_last = {}
        self._flux[:] = np.nan
        self._noise = {}
        self._seen_by = {}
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
            if self._all_good(s, c):
                out.append(s)  # the common case: every spot good, three numpy calls
                continue
            w, h = self.sizes[c]
            u, v = s[:, 0], s[:, 1]
            ok = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5) & np.isfinite(s[:, 2:]).all(axis=1)
            if ok.all():
                out.append(s)
            else:
                rejected += int(np.count_nonzero(~ok))
                out.append(s[ok])
        return out, rejected, missing

    def _all_good(self, s: np.ndarray, c: int) -> bool:
        """Whether every one of the (N >= 1, 4) spots ``s`` of camera ``c`` lies in its image and is finite."""
        w, h = self.sizes[c]
        lo, hi = s[:, :2].min(axis=0), s[:, :2].max(axis=0)
        # Comparisons with NaN are false, so a NaN or infinite centroid fails the bounds by itself.
        return bool(lo[0] >= -0.5 and lo[1] >= -0.5 and hi[0] <= w - 0.5 and hi[1] <= h - 0.5 and
                    np.isfinite(s).all())

    def _clean_many(self, frames: list[list[np.ndarray | None]]) -> list[tuple[list[np.ndarray], int, list[int]]]:
        """:meth:`_clean` of each frame's spots (one array or None per camera), as one check per camera where every
        frame's spots are (N, 4) float64 arrays that all lie in the image and are finite (the common case: a block
        of a replay); frame by frame otherwise."""
        whole = all(isinstance(s, np.ndarray) and s.dtype == np.float64 and s.ndim == 2 and s.shape[1] == 4
                    for spots in frames for s in spots)
        if whole:
            for c in range(len(self.sizes)):
                s = np.concatenate([spots[c] for spots in frames])
                if len(s) and not self._all_good(s, c):
                    whole = False
                    break
        if whole:
            return [(list(spots), 0, []) for spots in frames]
        return [self._clean(spots) for spots in frames]

    def track(self, frame: int, t: float, spots: list[np.ndarray | None]) -> TrackedFrame:
        """Track one exposure.

        Each LED is looked for where its motion model puts it (:meth:`_predict`), within a gate that grows with its
        speed and with each frame it was missed; every camera's spots go to the LEDs by a global assignment (the
        smallest total normalised distance, so two LEDs whose images cross are not swapped). An LED whose
        triangulation breaks the rig's geometry gives its spots back; an LED tracked by some cameras is looked for
        again in the others at its projection, in the same frame; any LED still unaccounted for is acquired from
        every spot left, by epipolar geometry, and named by the rig's geometry and its prediction.

        Args:
            frame: exposure number.
            t: mid-exposure time, s.
            spots: per camera, its (N, 4) spots [u, v, flux, area], or None if the camera sent nothing.
        """
        if len(spots) != len(self.sizes):
            raise ValueError(f"spots: expected {len(self.sizes)} cameras, got {len(spots)}")
        clean, rejected, missing = self._clean(spots)
        L, C = len(self.names), len(clean)
        self._rays = {}
        assigned = np.full((L, C), -1, dtype=int)
        predicted = self._predict(t)
        if np.isfinite(predicted).any():
            expected, gates = self._expectations(predicted, t)
            for c in range(C):
                assigned[:, c] = correspond.assign(expected[:, c], gates[:, c], clean[c])
            self._drop_foreign(assigned, clean)
            self._second_chance(assigned, expected, gates, clean, predicted, t)
        tr = self._solve(clean, assigned)
        if self._release_implausible(tr, assigned, predicted) | self._keep_ray_camera(tr, assigned, t):
            tr = self._solve(clean, assigned)
        if self._join_at_projection(tr, clean, assigned):
            tr = self._solve(clean, assigned)
        if self._release_unmet_pairs(tr, assigned):
            tr = self._solve(clean, assigned)
        if self._exchange_at_outlier(tr, clean, assigned):
            tr = self._solve(clean, assigned)
        doubtful: set[str] = set()
        if self._swap_tips(tr, assigned, predicted, doubtful, t):
            tr = self._solve(clean, assigned)
        need = [i for i in range(L) if not np.isfinite(tr.p_mm[i, 0]) or tr.method[i] == METHOD_SPHERE]
        tentative: set[str] = set()
        for i, name in enumerate(self.names):
            # a tip held on one camera's ray since its last fix, fixed again from two cameras by its (wide) gate:
            # the second spot could be a reflection near the ray's epipolar line (its depth along the ray is unknown,
            # so the prediction cannot tell); unless the two rays meet as the tip's own do (_rays_meet), held back
            # until the next frame finds it again, as acquisition does
            if name not in EQUATOR_LEDS and i not in need and name in self._ray_camera \
                    and int(tr.used[i].sum()) == 2 and not self._rays_meet(name, float(tr.residual_px[i])):
                tentative.add(name)
        for round_ in range(ACQUIRE_ROUNDS):
            if round_:
                # an LED acquired or joined in the round before may have taken a spot that a needy LED's pair was
                # made with (tips side by side pair across), leaving that LED's own spots free: looked for again
                need = [i for i in range(L) if not np.isfinite(tr.p_mm[i, 0]) or tr.method[i] == METHOD_SPHERE]
            if not need:
                break
            # every spot not held by an LED already tracked: the partial assignments of those in need are offered again
            own = assigned.copy()  # each needy LED's own spots, before they are offered again
            held = assigned.copy()
            held[need] = -1
            held[(held >= 0) & ~tr.used] = -1  # a spot an LED's fix left out (an outlier there) is not held by it
            free = [np.delete(clean[c], held[:, c][held[:, c] >= 0], axis=0) for c in range(C)]
            keep = [np.setdiff1d(np.arange(len(clean[c])), held[:, c]) for c in range(C)]
            cands = correspond.acquire(self.tri, free)
            sigma = self._sigma(t)
            # an equator LED placed on the sphere from one camera this frame (at its partner's angle) is where that
            # puts it, within PLAUSIBLE_MM: a pair elsewhere is not it (a reflection with its own spot)
            place = {self.names[i]: predicted[i] for i in need if np.isfinite(predicted[i, 0])}
            within = {n: SECOND_SIGMAS * float(sigma[self.names.index(n)]) for n in EQUATOR_LEDS}
            for i in need:
                if self.names[i] in EQUATOR_LEDS and tr.method[i] == METHOD_SPHERE and np.isfinite(tr.p_mm[i, 0]):
                    place[self.names[i]], within[self.names[i]] = tr.p_mm[i].copy(), PLAUSIBLE_MM
            named = correspond.label(cands, self.rig, self._shaft, rotation=self._R, predicted=place,
                                     rays={n: ray[:2] for n, ray in self._rays.items() if self.names.index(n) in need},
                                     ray_mm=RAY_MM, within_mm=within)
            changed = False
            for name, cand in named.items():
                i = self.names.index(name)
                if name in TIPS and sum(s >= 0 for s in cand.spots) == 2 and self._rays_apart(name, cand.residual_px):
                    continue  # two rays that do not meet as the tip's own do are not one tip (see _release_unmet_pairs)
                if i in need and sum(s >= 0 for s in cand.spots) < 3 and name not in EQUATOR_LEDS and \
                        (not np.isfinite(predicted[i, 0]) or (self._stale(name, t) and not any(
                            s >= 0 and keep[c][s] == own[i, c] for c, s in enumerate(cand.spots)))) and \
                        not self._rays_meet(name, cand.residual_px):
                    # a tip named by the geometry alone from two cameras: a reflection on its epipolar line, anywhere
                    # inside the eye, would look the same; held back until the next frame finds it where it should
                    # be (an equator LED must lie on the sphere at its partner's angle: a reflection does not); so is
                    # one whose prediction was only held on one camera's ray for a while, unless it takes that spot;
                    # either, unless its two rays meet as its own fixes' do (_rays_meet)
                    tentative.add(name)
                spots_i = [keep[c][s] if s >= 0 and self._own_flux(i, c, clean[c][keep[c][s], 2]) else -1
                           for c, s in enumerate(cand.spots)]
                if i in need and sum(s >= 0 for s in spots_i) >= 2:
                    for j in range(L):  # a spot it takes is no longer another LED's (a needy one's, or an outlier)
                        for c, s_ in enumerate(spots_i):
                            if j != i and s_ >= 0 and assigned[j, c] == s_:
                                assigned[j, c] = -1
                    assigned[i] = spots_i
                    changed = True
            if changed:
                tr = self._solve(clean, assigned)
                # an LED acquired now is looked for at its projection in its other cameras too: a spot there that
                # only made another LED's pair is its (that pair's two rays met by chance)
                if self._join_at_projection(tr, clean, assigned):
                    tr = self._solve(clean, assigned)
                if self._swap_tips(tr, assigned, predicted, doubtful, t):
                    tr = self._solve(clean, assigned)
            if not changed:
                break
        if self._drop_unmet_camera(tr, clean, assigned):
            tr = self._solve(clean, assigned)
        before = {n: self._last[n] for n in doubtful if n in self._last}
        out = self._frame(frame, t, clean, assigned, tr, rejected, missing)
        self._last.update(before)  # a doubtful fix does not move the motion model: it predicts on from before
        self._update_motion(t, out, skip=doubtful)
        self._hold_on_rays(t, out, predicted, doubtful)
        for name in self._tentative - tentative:  # last frame's tentative LEDs, found again where predicted
            self._tentative.discard(name)
        for name in tentative:
            if out.leds[name] is not None:
                self._tentative.add(name)
        self._image_motion(t, out)
        for name in self._tentative | doubtful:
            if out.leds[name] is not None:
                out.doubtful.append(name)
                out.leds[name] = None
                out.views[name] = []
                out.residual_px[name] = None
                out.method[name] = None
                out.tools.pop(name.removesuffix("_tip"), None)
        self._remember_flux(out, clean, assigned)
        self._note_noise(out)
        self._note_seen(out)
        return out

    def _note_seen(self, out: TrackedFrame) -> None:
        for name, views in out.views.items():
            if views and out.leds.get(name) is not None:
                self._seen_by[name] = (frozenset(views), out.t)

    def _note_noise(self, out: TrackedFrame) -> None:
        """Each LED fixed from two cameras or more adds its squared residual per degree of freedom to its noise's
        running mean (see :data:`EPIPOLAR_CHI2`)."""
        for name in self.names:
            r, n = out.residual_px.get(name), len(out.views.get(name, ()))
            if r is not None and n >= 2:
                self._noise[name] = _noise_after(self._noise.get(name, (0, 0.0)), r, n)

    def _rays_meet(self, name: str, residual_px: float) -> bool:
        """Whether a two-camera fix of tip ``name`` with this RMS residual meets as the tip's own fixes do
        (:data:`EPIPOLAR_CHI2`); False until its noise is known."""
        k, mean = self._noise.get(name, (0, 0.0))
        return k >= RESIDUAL_WARMUP and 2.0 * residual_px * residual_px <= EPIPOLAR_CHI2 * mean

    def _rays_apart(self, name: str, residual_px: float, n: int = 2) -> bool:
        """Whether a fix of tip ``name`` from ``n`` cameras with this RMS residual misses as the tip's own fixes do
        not (:data:`APART_CHI2`, once its noise is known): its spots are not one LED's."""
        return _apart(self._noise.get(name, (0, 0.0)), residual_px, n)

    def _drop_unmet_camera(self, tr, clean: list[np.ndarray], assigned: np.ndarray) -> bool:
        """An LED fixed from three cameras or more whose rays do not meet as its own fixes' do (:meth:`_rays_apart`):
        one camera's spot, within the residual limit of its projection, is a reflection of the LED's flux there, or
        another LED's (or, for an equator LED, a reflection where a camera does not see it at all, with no flux of
        the LED's there to compare); the camera farthest from the fix's projection is left out (True if any)."""
        out = False
        for i, name in enumerate(self.names):
            n = int(tr.used[i].sum())
            if n < 3 or not np.isfinite(tr.p_mm[i, 0]) or not self._rays_apart(name, float(tr.residual_px[i]), n):
                continue
            q = self.tri.project(tr.p_mm[i][None])[0]
            cams = np.nonzero(tr.used[i])[0]
            err = [float(np.linalg.norm(clean[c][assigned[i, c], :2] - q[c])) for c in cams]
            assigned[i, cams[int(np.argmax(err))]] = -1
            out = True
        return out

    def _exchange_at_outlier(self, tr, clean: list[np.ndarray], assigned: np.ndarray) -> bool:
        """A tip fixed from some cameras that left its spot in another camera out as an outlier, where the other tip,
        unfixed, holds a spot in that camera with which the fix's rays do meet: the fix is the other tip's (the
        tips side by side, one hidden from the fix's cameras, where its gates took the visible one's spots). The
        camera that sees both tips apart tells them: the fix's spots go to the other tip, and the tip keeps its own
        spot in that camera alone (True if any)."""
        out = False
        for name, other in (TIPS, TIPS[::-1]):
            i, k = self.names.index(name), self.names.index(other)
            if not np.isfinite(tr.p_mm[i, 0]) or tr.method[i] == METHOD_SPHERE or np.isfinite(tr.p_mm[k, 0]):
                continue
            cams = [c for c in range(assigned.shape[1]) if assigned[i, c] >= 0 and not tr.used[i, c]
                    and assigned[k, c] >= 0]
            if len(cams) != 1:
                continue
            c = cams[0]
            mine = [int(d) for d in np.nonzero(tr.used[i])[0]]
            q = np.full((1, assigned.shape[1], 2), np.nan)
            for d in mine:
                q[0, d] = clean[d][assigned[i, d], :2]
            q[0, c] = clean[c][assigned[k, c], :2]
            fix = self.tri.triangulate(q, refine=True, max_residual_px=self.max_residual_px)
            n = len(mine) + 1
            if int(fix.used[0].sum()) != n or self._rays_apart(other, float(fix.residual_px[0]), n) or \
                    self._rays_apart(name, float(fix.residual_px[0]), n):
                continue
            own = assigned[i, c]
            assigned[k, mine] = assigned[i, mine]
            assigned[i] = -1
            assigned[i, c] = own
            out = True
        return out

    def _release_unmet_pairs(self, tr, assigned: np.ndarray) -> bool:
        """A tip fixed from two cameras whose rays do not meet as its own fixes' do (:meth:`_rays_apart`): two
        cameras' rays always pass within the residual limit near the epipolar line, so its gates took another LED's
        spot or a reflection in one of them; both spots go back to acquisition (True if any)."""
        out = False
        for name in TIPS:
            i = self.names.index(name)
            if np.isfinite(tr.p_mm[i, 0]) and tr.method[i] != METHOD_SPHERE and int(tr.used[i].sum()) == 2 and \
                    self._rays_apart(name, float(tr.residual_px[i])):
                assigned[i, tr.used[i]] = -1
                out = True
        return out

    def _own_flux(self, i: int, c: int, flux: float) -> bool:
        """Whether a spot of ``flux`` in camera ``c`` can be LED ``i``'s by its brightness: within the LED's tolerance
        (:data:`FLUX_LOG_TIP`, :data:`FLUX_LOG_EQUATOR`) of the flux that camera last saw of it, if it ever did."""
        ref = self._flux[i, c]
        if not (ref > 0.0 and flux > 0.0):
            return True
        return abs(float(np.log(flux / ref))) <= self._flux_tol[i]

    def _drop_foreign(self, assigned: np.ndarray, clean: list[np.ndarray]) -> None:
        """Give back each spot an LED took whose flux is not the LED's (:meth:`_own_flux`): a reflection in its gate,
        where a camera lost it (hidden this exposure, or taken up again), is not the LED. Every camera's is checked,
        those that saw the LED last too: an LED can vanish from a camera at any exposure."""
        for i in range(len(self.names)):
            for c in np.nonzero(assigned[i] >= 0)[0].tolist():
                if not self._own_flux(i, c, clean[c][assigned[i, c], 2]):
                    assigned[i, c] = -1

    def _second_chance(self, assigned: np.ndarray, expected: np.ndarray, gates: np.ndarray,
                       clean: list[np.ndarray], predicted: np.ndarray, t: float) -> None:
        """An LED fixed in the last frame that the assignment left with fewer than two cameras (it turned faster
        than its gate allows) looks again in each camera it lost, within :data:`SECOND_GATE` gates, at the spots no
        LED took and those taken by an LED only held on one camera's ray (:meth:`_stale`): a tip whose depth along
        its ray is unknown pairs with any spot on that ray's epipolar line, the other tip's included, while an LED
        fixed a frame ago has the better claim. The nearest such spot of the LED's own flux is taken, if the LED
        then triangulates (two cameras at least, within the residual) within :data:`SECOND_SIGMAS` of its
        prediction's uncertainty."""
        L, C = assigned.shape
        stale = [self._stale(n, t) for n in self.names]
        sigma = None
        for i, name in enumerate(self.names):
            if stale[i] or self._misses[name] or int((assigned[i] >= 0).sum()) >= 2 or \
                    not np.isfinite(predicted[i, 0]):
                continue
            trial = assigned.copy()
            took = False  # a spot from an LED held on a ray: without one, acquisition names the free spots
            for c in range(C):
                if trial[i, c] >= 0 or not np.isfinite(expected[i, c, 0]) or len(clean[c]) == 0:
                    continue
                owners = np.full(len(clean[c]), -1)
                for j in range(L):
                    if trial[j, c] >= 0:
                        owners[trial[j, c]] = j
                d = np.linalg.norm(clean[c][:, :2] - expected[i, c], axis=1)
                for s in np.argsort(d).tolist():
                    if d[s] > SECOND_GATE * gates[i, c]:
                        break
                    if (owners[s] < 0 or stale[owners[s]]) and self._own_flux(i, c, clean[c][s, 2]):
                        if owners[s] >= 0:
                            trial[owners[s], c] = -1
                            took = True
                        trial[i, c] = s
                        break
            if not took or int((trial[i] >= 0).sum()) < 2:
                continue
            tr = self._solve(clean, trial)
            if sigma is None:
                sigma = self._sigma(t)
            p = tr.p_mm[i]
            if np.isfinite(p[0]) and tr.method[i] != METHOD_SPHERE and int(tr.used[i].sum()) >= 2 and \
                    float(np.linalg.norm(p - predicted[i])) <= SECOND_SIGMAS * sigma[i]:
                assigned[:] = trial

    def _remember_flux(self, out: TrackedFrame, clean: list[np.ndarray], assigned: np.ndarray) -> None:
        """Keep the flux of each spot that went into a fix, per LED and camera (only a flux that could be the LED's:
        a spot of another flux, taken because it lay at the fix's projection, does not replace what that camera
        last saw of the LED)."""
        for i, name in enumerate(self.names):
            for c in out.views.get(name, ()):
                j = assigned[i, c]
                if j >= 0 and self._own_flux(i, c, clean[c][j, 2]):
                    self._flux[i, c] = clean[c][j, 2]

    def _image_motion(self, t: float, out: TrackedFrame) -> None:
        """For the batched path: each LED's velocity in every image (its 3-D velocity projected), px/s."""
        self._t_prev_frame = t
        self._views_last = {n: list(v) for n, v in out.views.items()}
        self._uv_vel = None  # computed when a block needs it (the live path never does)
        self._whole_block = False

    def _image_velocities(self) -> np.ndarray:
        """Each LED's velocity in every image (L, C, 2) px/s, from its 3-D velocity."""
        out = np.zeros((len(self.names), len(self.sizes), 2))
        names = [n for n in self.names if n in self._vel and n in self._last and not self._misses[n]]
        if not names:
            return out
        p = np.array([self._last[n] for n in names])
        v = np.array([self._vel[n] for n in names])
        h = 1e-3
        duv = (self.tri.project(np.concatenate([p + v * h, p])) / h)
        duv = duv[:len(names)] - duv[len(names):]
        for k, n in enumerate(names):
            out[self.names.index(n)] = np.where(np.isfinite(duv[k]), duv[k], 0.0)
        return out

    def _swap_tips(self, tr, assigned: np.ndarray, predicted: np.ndarray, doubtful: set[str], t: float) -> bool:
        """Check the tips' labels against their predictions: tips passing close to each other, far from both
        trocars, look alike in every camera. Where the exchanged labels fit the predictions clearly better
        (:data:`SWAP_CHI2`, each distance over its prediction's uncertainty: a fresh prediction is held to a tighter
        fit than one of a tip missed for a while), exchange the spots (or give a tip's spots to the other tip, lost,
        whose prediction it fits); where neither fits clearly better, both are doubtful (reported as such, not
        guessed). True if the assignment changed."""
        a, b = self.names.index("light_tip"), self.names.index("tool_tip")
        p, q = tr.p_mm[a], tr.p_mm[b]
        pa, pb = predicted[a], predicted[b]
        if not (np.isfinite(pa[0]) and np.isfinite(pb[0])):
            # one tip alone with a history: a fix far from its prediction while the other tip is unaccounted for
            # may be the other tip's
            for i, x, px, other in ((a, p, pa, q), (b, q, pb, p)):
                if np.isfinite(x[0]) and np.isfinite(px[0]) and not np.isfinite(other[0]) and \
                        np.linalg.norm(x - px) > LONE_TIP_MM:
                    doubtful.add(self.names[i])
            return False
        have_a, have_b = bool(np.isfinite(p[0])), bool(np.isfinite(q[0]))
        as_before = False  # one tip fixed: whether the cameras that saw the tips last tell it (below)
        if have_a and have_b:
            # two shafts cannot pass through each other: labels whose shafts (trocar to tip) come closer than the
            # shafts' radii together are wrong, where the exchanged ones do not
            troc = correspond.trocar_positions(self.rig, self._R)
            if segment_distance(troc["light"], p, troc["tool"], q) < self._contact_mm <= \
                    segment_distance(troc["light"], q, troc["tool"], p):
                assigned[[a, b]] = assigned[[b, a]]
                return True
        sa, sb = self._sigma(t)[[a, b]]

        def chi2(x, px, s):
            # twice the negative log-likelihood of a fix under its prediction: a 3-D Student t with SWAP_NU degrees
            # of freedom (a hand's jerks make the misses' tail heavier than a Gaussian's)
            return (SWAP_NU + 3.0) * np.log1p(float(np.sum((x - px) ** 2)) / (SWAP_NU * s**2)) + 6.0 * np.log(s)

        if have_a and have_b:
            kept = chi2(p, pa, sa) + chi2(q, pb, sb)
            swapped = chi2(q, pa, sa) + chi2(p, pb, sb)
        elif have_a or have_b:
            x = p if have_a else q
            i = a if have_a else b
            other = b if have_a else a
            off_ray = False
            ray = self._rays.get(self.names[other])
            if ray is not None:
                # the other tip is seen by one camera this frame: it is on that camera's ray, so the fix, if it were
                # the other tip's, would lie on the ray too
                centre, u, _ = ray
                off = x - centre
                off_ray = float(np.linalg.norm(off - (off @ u) * u)) > RAY_MM
            as_before = self._seen_as_before(i, other, np.nonzero(tr.used[i])[0].tolist(), t)
            if int((assigned[i] >= 0).sum()) > int(tr.used[i].sum()) and not as_before:
                # its spots did not all meet: the pair that did may be the other tip's, which is not fixed
                doubtful.add(self.names[i])
                return False
            kept = chi2(x, pa, sa) if have_a else chi2(x, pb, sb)
            swapped = np.inf if off_ray else (chi2(x, pb, sb) if have_a else chi2(x, pa, sa))
        else:
            return False
        if swapped + (SWAP_CHI2 if have_a and have_b else SWAP_ONE_CHI2) < kept:
            assigned[[a, b]] = assigned[[b, a]]
            return True
        if have_a and have_b and kept + SWAP_CHI2 >= swapped:
            # the motion cannot tell: the labelling whose shafts (trocar to tip) pass further apart, if clearly.
            # The true shafts are the sides of the quadrilateral trocar, tip, tip, trocar; the exchanged ones its
            # diagonals, which cross (nearly: it is not quite flat): crossed instruments are the rare exception
            troc = correspond.trocar_positions(self.rig, self._R)
            clear_kept = segment_distance(troc["light"], p, troc["tool"], q)
            clear_swapped = segment_distance(troc["light"], q, troc["tool"], p)
            if clear_swapped > clear_kept + CLEARANCE_MARGIN_MM:
                assigned[[a, b]] = assigned[[b, a]]
                return True
            if clear_kept > clear_swapped + CLEARANCE_MARGIN_MM:
                return False
        # the kept labelling fits its predictions within SWAP_MIN_SIGMA (the t term alone, without the sigmas'):
        # tips side by side, either labelling as good, the labels are kept; but with one tip lost this frame, a fix
        # that fits the lost one's prediction as closely may as well be that one's: doubtful
        fit = kept - 6.0 * np.log(sa * sb if have_a and have_b else (sa if have_a else sb))
        near = fit <= SWAP_MIN_SIGMA**2
        if near and have_a != have_b:
            near = swapped - 6.0 * np.log(sb if have_a else sa) > SWAP_MIN_SIGMA**2
        if kept + SWAP_CHI2 >= swapped and not near:
            # the motion cannot tell: each instrument reaches in from its own side (the labelling that needs the
            # smaller total insertion depth), if that tells clearly
            if have_a and have_b:
                troc = correspond.trocar_positions(self.rig, self._R)
                depth_kept = np.linalg.norm(p - troc["light"]) + np.linalg.norm(q - troc["tool"])
                depth_swapped = np.linalg.norm(q - troc["light"]) + np.linalg.norm(p - troc["tool"])
                if depth_swapped + SIDE_MARGIN_MM < depth_kept:
                    assigned[[a, b]] = assigned[[b, a]]
                    return True
                if depth_kept + SIDE_MARGIN_MM < depth_swapped:
                    return False
            elif as_before:
                # one tip fixed by the cameras that saw it a frame ago, which had not seen the other tip (two of
                # them at least): for it to be the other's, the one would have vanished from every camera at the
                # moment the other appeared in two (an occlusion lasts longer than an exposure)
                return False
            if have_a:
                doubtful.add("light_tip")
            if have_b:
                doubtful.add("tool_tip")
        return False

    def _seen_as_before(self, i: int, other: int, cams: list[int], t: float) -> bool:
        """Whether a fix of tip ``i`` from cameras ``cams`` is seen as ``i`` was and not as ``other`` was: labelled
        ``i``, the tips' visibility changed in at least two (camera, tip) pairs fewer than labelled ``other`` (each
        tip against the cameras that saw it last, in its last reported fix or on a ray, within :data:`PREDICT_S`; the
        other tip seen now by its ray's camera only, if it has a ray). An occlusion lasts longer than an exposure: a
        tip rarely vanishes from every camera at the moment the other appears in two."""
        a, b = self.names[i], self.names[other]
        if a not in self._seen_by or b not in self._seen_by:
            return False
        (seen_a, ta), (seen_b, tb) = self._seen_by[a], self._seen_by[b]
        if t - ta > PREDICT_S or t - tb > PREDICT_S:
            return False
        fix = frozenset(cams)
        ray = frozenset((self._rays[b][2],)) if b in self._rays else frozenset()
        kept = len(seen_a ^ fix) + len(seen_b ^ ray)
        swapped = len(seen_a ^ ray) + len(seen_b ^ fix)
        return swapped >= kept + 2

    def _predict(self, t: float) -> np.ndarray:
        """Where each LED will be at ``t`` (L, 3) mm, rig frame, by constant velocity from its last two fixes; an
        equator LED stays on the eye sphere. NaN for an LED never fixed, or missed for longer than
        :data:`PREDICT_S`."""
        c, R = self.rig.eye_center_mm, self.rig.eye_radius_mm
        out = np.full((len(self.names), 3), np.nan)
        for i, name in enumerate(self.names):
            p = self._last.get(name)
            if p is None:
                continue
            fix = self._prev_fix.get(name)
            t0 = max(fix[1] if fix is not None else t, self._anchor_t.get(name, -np.inf))
            dt = t - t0
            if dt > PREDICT_S:
                continue
            v = self._vel.get(name)
            q = p + v * dt if v is not None else p.copy()
            if name in EQUATOR_LEDS:
                d = q - c
                q = c + d * (R / np.linalg.norm(d))
            out[i] = q
        self._predict_from_partner(out)
        return out

    def _predict_from_partner(self, out: np.ndarray) -> None:
        """An equator LED with no prediction of its own (missed too long) whose partner has one: the eye is rigid,
        so it is where the eye's last known rotation, turned the least way that takes the partner to its prediction,
        puts it (the two are predicted together through the eye's rotation about its centre)."""
        if self._R is None:
            return
        c = self.rig.eye_center_mm
        for name, partner in (EQUATOR_LEDS, EQUATOR_LEDS[::-1]):
            i, k = self.names.index(name), self.names.index(partner)
            if np.isfinite(out[i, 0]) or not np.isfinite(out[k, 0]):
                continue
            R = eye_rotation({partner: out[k]}, self.rig.leds, c, self._R)
            out[i] = c + R @ (self.rig.leds[name] - c)

    def _stale(self, name: str, t: float) -> bool:
        """Whether ``name`` has had no fix for longer than :data:`PREDICT_S` (its prediction only held on rays)."""
        fix = self._prev_fix.get(name)
        return fix is None or t - fix[1] > PREDICT_S

    def _hold_on_rays(self, t: float, out: TrackedFrame, predicted: np.ndarray, doubtful: set[str]) -> None:
        """A tip that only one camera sees cannot be placed, but it lies on that camera's ray through its spot: its
        prediction is put back on the ray (the point of the ray nearest to it), so it follows the tip across the
        image instead of running on from the last fix, and stays alive while the tip is seen at all. It is not a
        fix: the prediction's uncertainty (:meth:`_sigma`) still grows from the last fix."""
        for name, (C, u, cam) in self._rays.items():
            i = self.names.index(name)
            if out.method.get(name) is not None or name in doubtful or not np.isfinite(predicted[i, 0]):
                continue
            self._last[name] = C + float((predicted[i] - C) @ u) * u
            self._anchor_t[name] = t
            self._ray_camera[name] = cam
            self._seen_by[name] = (frozenset((cam,)), t)  # seen, by that camera alone
            self._vel.pop(name, None)  # its motion along the ray is not seen: held where it is, not run on

    def _sigma(self, t: float) -> np.ndarray:
        """Each LED's prediction uncertainty at ``t`` (L,) mm, 1 sigma: :data:`SIGMA0_MM` plus what
        :data:`ACCEL_MM_S2` adds since its last fix (inf for an LED never fixed)."""
        out = np.full(len(self.names), np.inf)
        for i, name in enumerate(self.names):
            fix = self._prev_fix.get(name)
            if fix is not None:
                dt = max(t - fix[1], 0.0)
                out[i] = min(SIGMA0_MM + 0.5 * ACCEL_MM_S2 * dt * dt, SIGMA_MAX_MM)
        return out

    def _expectations(self, predicted: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The predictions in every camera (L, C, 2) px, and each one's gate (L, C) px: :attr:`gate_px`, plus the
        motion expected since the last fix (a constant-velocity guess errs by about as much as the move when the
        hand changes direction), doubled for every frame missed."""
        known = np.isfinite(predicted[:, 0])
        expected = np.full((len(self.names), len(self.sizes), 2), np.nan)
        gates = np.full((len(self.names), len(self.sizes)), self.gate_px)
        if not known.any():
            return expected, gates
        last = np.array([self._last.get(n, np.full(3, np.nan)) for n in self.names])
        both = self.tri.project(np.concatenate([np.where(known[:, None], predicted, 0.0),
                                                np.where(known[:, None] & np.isfinite(last), last, 0.0)]))
        L = len(self.names)
        expected[known] = both[:L][known]
        moved = np.linalg.norm(both[:L] - both[L:], axis=2)
        moved = np.where(np.isfinite(moved), moved, 0.0)
        misses = np.array([self._misses[n] for n in self.names], dtype=float)
        gates = np.minimum((self.gate_px + MOTION_GATE * moved) * (2.0 ** np.minimum(misses, 4))[:, None],
                           MAX_GATE_PX)
        return expected, gates

    def _release_implausible(self, tr, assigned: np.ndarray, predicted: np.ndarray) -> bool:
        """Give back the spots of every LED whose triangulation the rig rules out (an equator LED off the eye
        sphere; a tip outside the eye, beyond its shaft's reach, or whose shaft turned further from the predicted
        one than a hand can turn it in a frame: the other tip's spots); True if any."""
        c, R = self.rig.eye_center_mm, self.rig.eye_radius_mm
        trocars = correspond.trocar_positions(self.rig, self._R)
        out = False
        for i, name in enumerate(self.names):
            p = tr.p_mm[i]
            if not np.isfinite(p[0]) or tr.method[i] == METHOD_SPHERE:
                continue
            r = float(np.linalg.norm(p - c))
            if name in EQUATOR_LEDS:
                bad = abs(r - R) > PLAUSIBLE_MM
            else:
                trocar = trocars[name.removesuffix("_tip")]
                bad = r > R + PLAUSIBLE_MM or float(np.linalg.norm(p - trocar)) > \
                    self._shaft[name.removesuffix("_tip")] + PLAUSIBLE_MM
                if not bad and np.isfinite(predicted[i, 0]):
                    bad = correspond._angle(p - trocar, predicted[i] - trocar) > correspond.MAX_AXIS_TURN_RAD
            if bad:
                assigned[i] = -1
                out = True
        # the equator LEDs lie at the rig's angle about the eye's centre: a pair of them that does not was given a
        # wrong spot; the one seen by fewer cameras gives its spots back (both, if as many)
        ia, ib = (self.names.index(n) for n in EQUATOR_LEDS)
        pa, pb = tr.p_mm[ia], tr.p_mm[ib]
        if np.isfinite(pa[0]) and np.isfinite(pb[0]) and tr.method[ia] != METHOD_SPHERE and \
                tr.method[ib] != METHOD_SPHERE and (assigned[ia] >= 0).any() and (assigned[ib] >= 0).any():
            if abs(correspond._angle(pa - c, pb - c) - self._equator_angle) * R > PLAUSIBLE_MM:
                na, nb = int(tr.used[ia].sum()), int(tr.used[ib].sum())
                for i, n_i, n_o in ((ia, na, nb), (ib, nb, na)):
                    if n_i <= n_o:
                        assigned[i] = -1
                out = True
        return out

    def _keep_ray_camera(self, tr, assigned: np.ndarray, t: float) -> bool:
        """A tip held only on one camera's ray since its last fix is the spot that camera has followed: a fix from
        other cameras that leaves that camera's spot out as an outlier (it does not lie on the fix's projection), or
        spots that do not triangulate with it at all, are another LED's, the other tip's or a reflection on the ray's
        epipolar lines; the tip keeps the ray camera's spot alone (True if any)."""
        out = False
        for name, k in self._ray_camera.items():
            i = self.names.index(name)
            if assigned[i, k] < 0 or tr.used[i, k] or int((assigned[i] >= 0).sum()) < 2:
                continue
            keep = assigned[i, k]
            assigned[i] = -1
            assigned[i, k] = keep
            out = True
        return out

    def _join_at_projection(self, tr, clean: list[np.ndarray], assigned: np.ndarray) -> bool:
        """For every LED triangulated from two or more cameras, take up a free spot at its projection in each camera
        that has none for it (an LED back from an occlusion, or one that left its gate), or one another LED farther
        from that camera took (two LEDs on one line of sight: the nearer hides the other); True if any was joined."""
        ok = np.isfinite(tr.p_mm[:, 0]) & (tr.method != METHOD_SPHERE)
        if not ok.any():
            return False
        q = self.tri.project(np.where(ok[:, None], tr.p_mm, 0.0))
        views = tr.used.sum(axis=1)
        joined = False
        for c in range(len(clean)):
            if len(clean[c]) == 0:
                continue
            owner = {int(j): k for k, j in enumerate(assigned[:, c].tolist()) if j >= 0}
            depth = np.linalg.norm(tr.p_mm - self._centers[c], axis=1)  # NaN where not fixed
            for i in np.nonzero(ok & (assigned[:, c] < 0))[0]:
                if not np.all(np.isfinite(q[i, c])):
                    continue
                d = np.linalg.norm(clean[c][:, :2] - q[i, c], axis=1)
                for j in np.argsort(d):
                    if d[j] > correspond.JOIN_PX:
                        break
                    k = owner.get(int(j))
                    # two LEDs on one line of sight: the spot is the nearer one's, which hides the other
                    nearer = k is not None and depth[i] < depth[k]
                    if k is not None and not (views[k] == 2 and tr.used[k, c]) and not nearer:
                        continue
                    if k is None and any(ok[m] and m != i and assigned[m, c] < 0 and depth[m] < depth[i] and
                                         np.linalg.norm(clean[c][j, :2] - q[m, c]) <= correspond.JOIN_PX
                                         for m in range(len(ok))):
                        continue  # left to the nearer LED at whose projection it lies as well
                    if not self._own_flux(i, c, clean[c][j, 2]):
                        continue
                    # a free spot; or one that only makes another LED's pair: two cameras' spots always meet
                    # somewhere, a third camera's spot at the projection confirms, so the pair's LED gives it up
                    if k is not None:
                        assigned[k, c] = -1
                    assigned[i, c] = int(j)
                    owner[int(j)] = int(i)
                    joined = True
                    break
        return joined

    def _update_motion(self, t: float, out: TrackedFrame, skip: set[str] = frozenset()) -> None:
        """The motion model after a frame: each LED's velocity from this fix and the last (within
        :data:`PREDICT_S`), its frames missed."""
        for name in self.names:
            p = self._last.get(name)
            if out.method.get(name) is None or p is None or name in skip:
                self._misses[name] += 1
                continue
            prev, tp = self._prev_fix.get(name, (None, None))
            if prev is not None and 0 < t - tp <= PREDICT_S:
                self._vel[name] = (p - prev) / (t - tp)
            else:
                self._vel.pop(name, None)
            self._misses[name] = 0
            self._prev_fix[name] = (p.copy(), t)
            self._ray_camera.pop(name, None)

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
        """The steady frames at the head of ``chunk``, tracked together: each LED is looked for in each camera where
        its image's own motion (constant velocity in pixels) puts it, within a gate grown by that motion. The block
        ends before the first frame that needs :meth:`track`'s care: two spots in one gate or one spot in two gates
        (a crossing, a reflection), or (at its start) any LED not fully held (missed, doubtful). An LED a camera
        does not see is left to the others (and taken up again where it reappears within its gate)."""
        L, C = len(self.names), len(self.sizes)
        if self._tentative or any(self._misses[n] for n in self.names) or self._t_prev_frame is None:
            return []
        exp = self._expected.tolist()
        expected = [[exp[i][c] for i in range(L)] for c in range(C)]
        if self._uv_vel is None:
            self._uv_vel = self._image_velocities()
        vel = [[list(self._uv_vel[i][c]) for i in range(L)] for c in range(C)]
        seen = [[bool(np.all(np.isfinite(self._expected[i, c]))) for i in range(L)] for c in range(C)]
        prev_seen = [[c in self._views_last.get(n, ()) for n in self.names] for c in range(C)]
        t_prev = self._t_prev_frame
        # the flux each camera last saw of each LED (as track's _own_flux and _remember_flux keep it) and each LED's
        # tolerance: a spot in the gate of another flux (a reflection where the LED is hidden) is track()'s to judge
        ref = self._flux.T.tolist()
        lo, hi = np.exp(-self._flux_tol).tolist(), np.exp(self._flux_tol).tolist()
        for _, _, spots in chunk:
            if len(spots) != C:
                raise ValueError(f"spots: expected {C} cameras, got {len(spots)}")
        cleaned = self._clean_many([spots for _, _, spots in chunk])
        times, spots_c = [t for _, t, _ in chunk], [cl for cl, _, _ in cleaned]
        state = (expected, vel, ref, prev_seen)
        block_assigned: list[list[list[int]]] = []
        n_spots: list[int] = []
        q_parts: list[np.ndarray] = []
        k, stopped = 0, False
        if len(chunk) >= VECTOR_BLOCK and self._whole_block:
            # after a block tracked to its end (steady tracking), a long block's frames at once (see
            # _associate_at_once: a few fixed costs a block, which blocks cut short by crossings and occlusions do not
            # repay); the loop goes on from the first frame whose assignment it did not foresee, or not at all where
            # that frame is track()'s
            k, stopped, a_head, q_head, n_head, after = self._associate_at_once(t_prev, times, spots_c, *state, seen,
                                                                                lo, hi)
            block_assigned.extend(a_head)
            n_spots.extend(n_head)
            q_parts.append(q_head)
            if k:
                state, t_prev = after, times[k - 1]
        if not stopped:
            k_loop, _, a_loop, q_loop, n_loop, state = self._associate_loop(t_prev, times[k:], spots_c[k:], *state,
                                                                            seen, lo, hi)
            block_assigned.extend(a_loop)
            n_spots.extend(n_loop)
            q_parts.append(q_loop)
            k += k_loop
        vel = state[1]
        prepared = cleaned[:k]
        if not prepared:
            return []
        # (frames, LEDs, cameras) spot indices; each frame's (L, C) rows are views
        assigned_all = np.array(block_assigned, dtype=int).transpose(0, 2, 1)
        prepared = [(clean, assigned_all[j], rejected, missing, n_spots[j])
                    for j, (clean, rejected, missing) in enumerate(prepared)]
        q = np.concatenate(q_parts) if len(q_parts) > 1 else q_parts[0]
        tr = self.tri.triangulate(q, refine=True,
                                  sphere=(self.rig.eye_center_mm, self.rig.eye_radius_mm),
                                  max_residual_px=self.max_residual_px)
        # the block ends before a frame with a tip whose rays miss as its own do not (track() takes the fix apart:
        # _release_unmet_pairs, _drop_unmet_camera), and with a frame where a fix left a spot out as an outlier (the
        # fluxes checked in the block's later frames were compared with it, where track() compares with the flux of
        # the LED's last fix)
        n = self._pairs_meet_frames(tr, len(prepared))
        left_out = (np.isfinite(q[:, :, 0]) & ~tr.used).reshape(len(prepared), -1).any(axis=1)
        if left_out.any():
            n = min(n, int(np.argmax(left_out)) + 1)
        if n == 0:
            return []
        if n < len(prepared):
            prepared = prepared[:n]
            tr = _Slice(tr, 0, n * L)
        done = self._block_frames(chunk[:len(prepared)], prepared, tr, assigned_all[:len(prepared)])
        if done:
            self._after_block(done, [[vel[c][i] for c in range(C)] for i in range(L)])
            self._whole_block = len(done) == len(chunk)
            for f in done:
                self._note_noise(f)
            self._note_seen(done[-1])
            # the last fix's flux of each LED in each camera, as track would leave it, from the block's end back
            # (frame by frame forward costs the batched path 3-4 %)
            left = {(i, c) for i in range(L) for c in range(C)}
            for j in range(len(done) - 1, -1, -1):
                clean, assigned = prepared[j][0], prepared[j][1]
                for i, name in enumerate(self.names):
                    for c in done[j].views[name]:
                        if (i, c) in left and assigned[i, c] >= 0:
                            self._flux[i, c] = clean[c][assigned[i, c], 2]
                            left.discard((i, c))
                if not left:
                    break
        return done

    def _associate_loop(self, t_prev, times, cleaned, expected, vel, ref, prev_seen, seen, lo, hi):
        """:meth:`_track_block`'s association frame by frame, from the state ``expected`` (C lists of L [u, v] px),
        ``vel`` (px/s, alike), ``ref`` (C lists of L fluxes) and ``prev_seen`` (C lists of L bools) after ``t_prev``;
        up to the first frame that is :meth:`track`'s (see there). Plain lists: a handful of numbers per camera,
        where numpy's per-call cost dominates.

        Returns:
            (k frames done, whether it stopped before the end, their assignments (k lists of C lists of L spot
            indices), their pixels (k * L, C, 2), their spot counts, and the state after them as given).
        """
        L, C = len(self.names), len(self.sizes)
        expected = [[list(e) for e in ex_c] for ex_c in expected]
        vel = [[list(v) for v in vel_c] for vel_c in vel]
        ref = [list(r) for r in ref]
        base, grow = self.gate_px, MOTION_GATE
        unseen = (float("nan"), float("nan"))
        rows: list = []
        assigned_frames, n_spots = [], []
        for t, clean in zip(times, cleaned, strict=True):
            dt = t - t_prev
            frame_rows = [[unseen] * C for _ in range(L)]
            assigned = []
            pending = []  # the frame's new positions, velocities and fluxes, kept once every camera has passed
            steady = True
            total = 0
            for c in range(C):
                rows_c = clean[c].tolist()  # [u, v, flux, area] a spot
                n = len(rows_c)
                total += n
                spots_c = [(k, r[0], r[1]) for k, r in enumerate(rows_c)]
                a = [-1] * L
                owner = [-1] * n
                taken = 0
                lost = False
                ex_c, vel_c, seen_c, ref_c = expected[c], vel[c], seen[c], ref[c]
                for i in range(L):
                    if not seen_c[i]:
                        continue
                    eu, ev = ex_c[i]
                    vu, vv = vel_c[i]
                    pu, pv = eu + vu * dt, ev + vv * dt
                    g = base + grow * (abs(vu) + abs(vv)) * dt
                    g2 = g * g
                    hit = -1
                    for k, x, y in spots_c:
                        if (x - pu) * (x - pu) + (y - pv) * (y - pv) <= g2:
                            if hit >= 0:
                                steady = False
                                break
                            hit = k
                    if not steady:
                        break
                    if hit < 0:
                        lost = True  # not seen by this camera (occluded): the others triangulate it
                        continue
                    if owner[hit] >= 0:
                        steady = False
                        break
                    f, r = rows_c[hit][2], ref_c[i]
                    if r > 0.0 and f > 0.0 and not (r * lo[i] <= f <= r * hi[i]):
                        steady = False
                        break
                    a[i] = hit
                    owner[hit] = i
                    taken += 1
                if not steady:
                    break
                if lost and n > taken:
                    # an LED this camera lost and a spot no LED took: it may be back, outside its gate; the
                    # per-frame path looks at its projection
                    steady = False
                    break
                prev_c = prev_seen[c]
                for i, k in enumerate(a):
                    if k >= 0:
                        u, v, f = rows_c[k][:3]
                        uv = [u, v]
                        frame_rows[i][c] = uv
                        old = ex_c[i]
                        new_vel = [(u - old[0]) / dt, (v - old[1]) / dt] if dt > 0 and prev_c[i] else None
                        pending.append((c, i, uv, new_vel, f))
                assigned.append(a)
            if not steady:
                break
            for c, i, uv, new_vel, f in pending:
                expected[c][i] = uv
                if new_vel is not None:
                    vel[c][i] = new_vel
                ref[c][i] = f
            prev_seen = [[a_[i] >= 0 for i in range(L)] for a_ in assigned]
            t_prev = t
            rows.extend(frame_rows)
            assigned_frames.append(assigned)
            n_spots.append(total)
        k = len(assigned_frames)
        q = np.array(rows, dtype=float).reshape(k * L, C, 2)
        return k, k < len(times), assigned_frames, q, n_spots, (expected, vel, ref, prev_seen)

    def _associate_at_once(self, t_prev, times, cleaned, expected, vel, ref, prev_seen, seen, lo, hi):
        """:meth:`_track_block`'s association of a block's frames, vectorised: the same tests on the same numbers,
        so the same outcome, for the frames up to the first one it cannot vouch for.

        Each LED's spot in each camera is first guessed for the whole block (frame 0's from its gate, then each
        frame's the spot nearest the one guessed in the frame before); from the guesses follow, frame by frame, the
        image positions, velocities and fluxes the loop would have kept, and from those every frame's gates, tested
        as the loop tests them. Up to the first frame where the gates do not confirm the guesses (the loop takes it
        from there) or fail the loop's checks (the block ends there), the guesses are the loop's assignments.

        Returns:
            (k frames done, whether the block ends at frame k, their assignments (k lists of C lists of L spot
            indices), their pixels (k * L, C, 2), their spot counts, and the loop's state after them: expected,
            vel, ref and prev_seen as the loop keeps them).
        """
        L, C, B = len(self.names), len(self.sizes), len(times)
        counts = [[len(cl[c]) for c in range(C)] for cl in cleaned]
        n_spots = np.array(counts, dtype=np.intp).reshape(B, C)
        S = max(1, int(n_spots.max()))
        sp = np.full((B, C, S, 3), np.nan)
        for c in range(C):
            n_c = n_spots[:, c]
            if n_c.any():
                frame = np.repeat(np.arange(B), n_c)
                slot = np.arange(len(frame)) - np.repeat(np.cumsum(n_c) - n_c, n_c)
                sp[frame, c, slot] = np.concatenate([cl[c] for cl in cleaned])[:, :3]
        X, Y, F = sp[..., 0], sp[..., 1], sp[..., 2]  # (B, C, S)
        bi, ci = np.arange(B)[:, None, None], np.arange(C)[None, :, None]
        t = np.array(times, dtype=float)
        dt = np.diff(np.concatenate([[t_prev], t]))
        ex0 = np.array(expected, dtype=float)  # (C, L, 2)
        vel0 = np.array(vel, dtype=float)
        ref0 = np.array(ref, dtype=float)  # (C, L)
        seen_a = np.array(seen, dtype=bool)
        prev0 = np.array(prev_seen, dtype=bool)
        lo_a, hi_a = np.array(lo), np.array(hi)
        base, grow = self.gate_px, MOTION_GATE

        def gates(ex, v, d, xs, ys):
            """Which spots lie in each LED's gate: (..., C, L, S), as the loop's test computes it."""
            pu = ex[..., 0] + v[..., 0] * d
            pv = ex[..., 1] + v[..., 1] * d
            g = base + grow * (np.abs(v[..., 0]) + np.abs(v[..., 1])) * d
            du = xs[..., None, :] - pu[..., None]
            dv = ys[..., None, :] - pv[..., None]
            return (du * du + dv * dv <= (g * g)[..., None]) & seen_a[..., None]

        # the guesses: frame 0 from its gates (a unique spot, else none), then the nearest spot to the last guess
        inside0 = gates(ex0, vel0, dt[0], X[0], Y[0])
        a = np.where(inside0.sum(-1) == 1, np.argmax(inside0, -1), -1).tolist()
        guess = [a]
        if B > 1:
            d2 = (X[1:, :, :, None] - X[:-1, :, None, :]) ** 2 + (Y[1:, :, :, None] - Y[:-1, :, None, :]) ** 2
            d2 = np.where(np.isnan(d2), np.inf, d2)  # (B - 1, C, S next, S before)
            near = np.where(np.isfinite(d2.min(axis=2)), np.argmin(d2, axis=2), -1).tolist()
            for j in range(1, B):
                nj = near[j - 1]
                a = [[nj[c][k] if k >= 0 else -1 for k in a[c]] for c in range(C)]
                guess.append(a)
        A = np.array(guess, dtype=np.intp)  # (B, C, L)
        valid = A >= 0
        Ai = np.where(valid, A, 0)
        picked = np.where(valid[..., None], sp[bi, ci, Ai], np.nan)  # (B, C, L, 3)
        UV, Fa = picked[..., :2], picked[..., 2]

        rows = np.arange(B + 1)[:, None, None]

        def carried(first, values, kept):
            """The value before each frame (B + 1 rows: before frame 0 .. after the last): ``first``, replaced by
            ``values[j]`` after each frame j where ``kept[j]``."""
            allv = np.concatenate([first[None], values])
            src = np.where(np.concatenate([np.ones((1, C, L), bool), kept]), rows, 0)
            last = np.maximum.accumulate(src, axis=0)
            return np.take_along_axis(allv, last[..., None] if allv.ndim == 4 else last, axis=0)

        ex_rows = carried(ex0, UV, valid)
        prev = np.concatenate([prev0[None], valid[:-1]])
        with np.errstate(invalid="ignore", divide="ignore"):
            v_new = (UV - ex_rows[:-1]) / dt[:, None, None, None]
        vel_rows = carried(vel0, v_new, valid & (dt > 0)[:, None, None] & prev)
        ref_rows = carried(ref0, Fa, valid)

        # every frame's gates from the state the guesses give, tested as the loop tests them
        inside = gates(ex_rows[:-1], vel_rows[:-1], dt[:, None, None], X, Y)
        hits = inside.sum(-1)
        uniq = hits == 1
        hit = np.argmax(inside, -1)
        f = F[bi, ci, hit]
        r = ref_rows[:-1]
        with np.errstate(invalid="ignore"):
            flux_bad = uniq & (r > 0.0) & (f > 0.0) & ~((r * lo_a <= f) & (f <= r * hi_a))
        unsteady = ((hits >= 2).any(axis=(1, 2)) | ((inside & uniq[..., None]).sum(axis=2) >= 2).any(axis=(1, 2))
                    | flux_bad.any(axis=(1, 2))
                    | ((seen_a & (hits == 0)).any(axis=2) & (n_spots > uniq.sum(axis=2))).any(axis=1))
        unforeseen = (np.where(uniq, hit, -1) != A).any(axis=(1, 2))
        bad = unsteady | unforeseen
        k = int(np.argmax(bad)) if bad.any() else B
        stopped = k < B and bool(unsteady[k])
        q = UV[:k].transpose(0, 2, 1, 3).reshape(k * L, C, 2)
        after = (ex_rows[k].tolist(), vel_rows[k].tolist(), ref_rows[k].tolist(),
                 valid[k - 1].tolist() if k else prev0.tolist())
        return k, stopped, guess[:k], q, n_spots[:k].sum(axis=1).tolist(), after

    def _pairs_meet_frames(self, tr, B: int) -> int:
        """How many of a block's ``B`` frames, from its start, have no LED whose fix's rays miss as its own do not
        (:meth:`_rays_apart`: a tip's fix from two cameras or more, :meth:`_release_unmet_pairs` and
        :meth:`_drop_unmet_camera`; an equator LED's from three or more, :meth:`_drop_unmet_camera`), its noise kept
        frame by frame as :meth:`_note_noise` would."""
        L, C = len(self.names), len(self.sizes)
        used = tr.used.reshape(B, L, C).sum(axis=2)
        res_a = tr.residual_px.reshape(B, L)
        noise = [self._noise.get(n, (0, 0.0)) for n in self.names]
        fewest = [2 if n in TIPS else 3 for n in self.names]  # the fewest cameras whose fix track() takes apart
        # at once where no frame can fail: a warm noise's running mean falls by at most 1 / RESIDUAL_MEMORY of itself
        # a fix, so each frame's bound is the block's start's, shrunk that much a frame
        shrink = (1.0 - 1.0 / RESIDUAL_MEMORY) ** np.arange(1, B + 1)
        x = np.where(used >= np.array(fewest), used * res_a * res_a, 0.0)
        x = np.where(np.isfinite(x), x, 0.0)
        if all(noise[k][0] >= RESIDUAL_WARMUP and bool(np.all(x[:, k] <= APART_CHI2 * noise[k][1] * shrink))
               or noise[k][0] + B < RESIDUAL_WARMUP for k in range(L)):
            return B
        res = res_a.tolist()
        used_l = used.tolist()
        for j in range(B):
            for k in range(L):
                r, n = res[j][k], used_l[j][k]
                if n < 2 or r != r:
                    continue
                if n >= fewest[k] and _apart(noise[k], r, n):
                    return j
                noise[k] = _noise_after(noise[k], r, n)
        return B

    def _after_block(self, done: list[TrackedFrame], uv_vel: list) -> None:
        """The motion model after a block: as if its frames had gone through :meth:`track` one by one."""
        t = done[-1].t
        for name in self.names:
            p = done[-1].leds[name]
            if p is None:
                self._misses[name] += 1
                continue
            prev = done[-2] if len(done) > 1 else None
            if prev is not None and prev.leds[name] is not None and t > prev.t:
                self._vel[name] = (p - prev.leds[name]) / (t - prev.t)
            else:
                pf = self._prev_fix.get(name)
                if pf is not None and 0 < t - pf[1] <= PREDICT_S:
                    self._vel[name] = (p - pf[0]) / (t - pf[1])
            self._prev_fix[name] = (np.asarray(p, dtype=float).copy(), t)
            self._misses[name] = 0
        self._t_prev_frame = t
        self._uv_vel = np.array(uv_vel, dtype=float)
        self._views_last = {n: list(v) for n, v in done[-1].views.items()}

    def _block_frames(self, chunk, prepared, tr, assigned_all: np.ndarray) -> list[TrackedFrame]:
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
            tools[trocar] = (list(tip), list(troc), list(d / depth[:, None]), depth.tolist())
        used_l, res_l, meth_l = used.tolist(), res.tolist(), meth.tolist()
        # the spots each frame's fixes used (views that are the LED's own assigned spots)
        n_used_l = np.count_nonzero(used & (assigned_all >= 0), axis=(1, 2)).tolist()
        rows_p = list(p.reshape(B * L, 3))
        names = self.names
        out: list[TrackedFrame] = []
        for j, (frame, t, _) in enumerate(chunk):
            clean, assigned, rejected, missing, n_spots = prepared[j]
            if not fast[j]:
                part = _Slice(tr, j * L, (j + 1) * L)
                self._fix_sphere(part)
                if not np.all(np.isfinite(part.p_mm[:, 0])):
                    break
                out.append(self._frame(frame, t, clean, assigned, part, rejected, missing, project=False))
                continue
            leds = dict(zip(names, rows_p[j * L:(j + 1) * L], strict=True))
            used_j = used_l[j]
            views = {n: [k for k in range(C) if used_j[i][k]] for i, n in enumerate(names)}
            poses = {tr_: ToolPose(tip_mm=v[0][j], axis=v[2][j], depth_mm=v[3][j], trocar_mm=v[1][j])
                     for tr_, v in tools.items()}
            out.append(TrackedFrame(
                frame=frame, t=t, leds=leds, views=views,
                residual_px=dict(zip(names, res_l[j], strict=True)),
                method={n: METHOD_NAMES[m] for n, m in zip(names, meth_l[j], strict=True)},
                R_rig_eye=R[j], tools=poses, rejected_spots=rejected,
                unmatched_spots=n_spots - n_used_l[j], missing_cameras=missing, q_wxyz=quat[j]))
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
                cam = int(np.nonzero(tr.used[i])[0][0])
                C = self._centers[cam]
                u = (tr.p_mm[i] - C) / np.linalg.norm(tr.p_mm[i] - C)
                self._rays[name] = (C.copy(), u, cam)
                _unplace(tr, i)  # a tip is inside the eye: one camera cannot place it
            else:
                k = self.names.index(EQUATOR_LEDS[1] if name == EQUATOR_LEDS[0] else EQUATOR_LEDS[0])
                partner = tr.p_mm[k] if np.isfinite(tr.p_mm[k, 0]) and tr.method[k] != METHOD_SPHERE else None
                root = self._sphere_root(name, int(np.nonzero(tr.used[i])[0][0]), tr.p_mm[i], partner)
                if root is None:  # the spot cannot be this LED's: it is not where the partner puts it
                    _unplace(tr, i)
                else:
                    tr.p_mm[i] = root

    def _sphere_root(self, name: str, camera: int, p: np.ndarray,
                     partner: np.ndarray | None = None) -> np.ndarray | None:
        """Of the two places a camera ray meets the eye sphere, the one where the equator LED can be; None if
        neither.

        The ray usually crosses the transparent lower shell before reaching an LED on the far side, so the nearer
        intersection is not always right. Where the other equator LED is triangulated in the same frame, the two
        lie at the rig's angle about the eye's centre (the eye is rigid): the root at that angle, within
        :data:`correspond.SPHERE_TOLERANCE_MM` on the sphere, and None if neither root is (the spot is a reflection's,
        or another LED's). Otherwise the root nearest the LED's last position, or, without a history, the one
        nearest the equator of the last known eye rotation.
        """
        C = self._centers[camera]
        c, R = self.rig.eye_center_mm, self.rig.eye_radius_mm
        u = (p - C) / np.linalg.norm(p - C)
        m = C - c
        b = float(m @ u)
        disc = max(b * b - (float(m @ m) - R * R), 0.0)
        roots = [C + (-b - np.sqrt(disc)) * u, C + (-b + np.sqrt(disc)) * u]
        if partner is not None:
            off = [abs(correspond._angle(r - c, partner - c) - self._equator_angle) * R for r in roots]
            best = int(np.argmin(off))
            return roots[best] if off[best] <= correspond.SPHERE_TOLERANCE_MM else None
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


def _apart(noise: tuple[int, float], r: float, n: int) -> bool:
    """Whether a tip's fix from ``n`` cameras with RMS residual ``r`` px misses by more than :data:`APART_CHI2` times
    its noise (fixes counted, running mean), once the noise is known."""
    k, mean = noise
    return k >= RESIDUAL_WARMUP and n * r * r > APART_CHI2 * mean


def _noise_after(noise: tuple[int, float], r: float, n: int) -> tuple[int, float]:
    """A tip's noise (fixes counted, running mean) after a fix from ``n`` cameras with RMS residual ``r`` px."""
    x = r * r * n / (2 * n - 3)
    k, mean = noise
    if k < RESIDUAL_WARMUP:
        return k + 1, mean + (x - mean) / (k + 1)
    return k + 1, mean + (min(x, RESIDUAL_CLIP * mean) - mean) / RESIDUAL_MEMORY


class _Slice:
    """Rows [a, b) of a :class:`Triangulation`, as views (edits write through)."""

    def __init__(self, tr, a: int, b: int):
        self.p_mm, self.used = tr.p_mm[a:b], tr.used[a:b]
        self.residual_px, self.method = tr.residual_px[a:b], tr.method[a:b]
