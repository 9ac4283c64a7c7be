"""The joint mrcal calibration of the rig's cameras: checks, seeding, staged optimisation, outlier rejection.

Stages, as ``mrcal-calibrate-cameras`` runs them: a seed (per camera, a focal length from OpenCV's
``initCameraMatrix2D``; then :func:`mrcal.seed_stereographic` for board and camera poses), a geometry-only solve, a
solve of the intrinsics core of a stereographic model, then the requested lens model with every variable free and
mrcal's outlier rejection. Views whose residuals stay far above the others' (a board that moved during the exposure,
a wrong detection) are then dropped, and a final solve adds the board's warp. Camera 0 is the reference frame;
lengths are mm (the board's spacing). :mod:`calibration.registration` puts the result in the ``rig`` frame.

Input errors are raised before any solve (:class:`CalibrationError`); a final solve that does not fit the
observations raises :class:`ConvergenceError` with the residuals (:class:`ResidualLimitError`, with the calibration,
where it converged to an RMS above the limit).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.boards import Board, Detection, DetectionSet
from calibration.errors import CalibrationError
from mechanical.settings import plural

DEFAULT_LENSMODEL = "LENSMODEL_OPENCV8"
LENSMODEL_FAMILIES = ("LENSMODEL_PINHOLE", "LENSMODEL_OPENCV4", "LENSMODEL_OPENCV5", "LENSMODEL_OPENCV8",
                      "LENSMODEL_OPENCV12", "LENSMODEL_SPLINED_STEREOGRAPHIC_")
# The fewest usable views per camera: OPENCV8 has 12 intrinsics, each view adds 6 pose unknowns; fewer views leave
# the distortion unconstrained away from where the board was.
MIN_VIEWS_PER_CAMERA = 6
# A view whose RMS residual exceeds this many times the median view's (and at least VIEW_RMS_FLOOR_PX) is dropped.
VIEW_RMS_FACTOR = 4.0
VIEW_RMS_FLOOR_PX = 1.0
# A view left with fewer inliers than this share of its corners after outlier rejection is dropped.
MIN_INLIER_SHARE = 0.5
# A final solve with an RMS residual above this (px) did not converge to something that explains the corners.
MAX_RMS_PX = 2.0


class ConvergenceError(CalibrationError, RuntimeError):
    """The solve ended without fitting the observations; ``residuals`` has per-camera RMS and worst residuals."""

    def __init__(self, message: str, residuals: dict):
        super().__init__(message)
        self.residuals = residuals


class ResidualLimitError(ConvergenceError):
    """The solve converged, but a camera's RMS residual is above the limit asked for.

    Attributes:
        calibration: the solved :class:`Calibration` (for a report of the failed solve).
        camera: the camera with the largest RMS.
        rms_px: its RMS residual, px.
        limit_px: the limit, px.
    """

    def __init__(self, message: str, residuals: dict, calibration: Calibration, camera: int, rms_px: float,
                 limit_px: float):
        super().__init__(message, residuals)
        self.calibration = calibration
        self.camera = camera
        self.rms_px = rms_px
        self.limit_px = limit_px


@dataclass
class Rejected:
    """A view left out of the calibration, or corners of it marked as outliers.

    Attributes:
        path: the image.
        camera: camera index.
        frame: capture number.
        stage: ``detection`` (never reached the solve) or ``solve``.
        reason: why.
        corners: how many corners this concerns (0 for a view never detected).
    """

    path: str
    camera: int
    frame: int
    stage: str
    reason: str
    corners: int = 0


@dataclass
class Calibration:
    """A solved calibration. Camera 0's frame is the reference; lengths in mm.

    Attributes:
        board: the board.
        lensmodel: the mrcal lens model of every camera.
        models: per camera, the ``mrcal.cameramodel`` (with its ``optimization_inputs``, so mrcal can compute its
            projection uncertainty); ``rt_cam_ref`` is relative to camera 0.
        optimization_inputs: mrcal's final optimisation inputs (observations with outliers marked weight < 0).
        paths: the image of each observation, in the order of ``optimization_inputs['observations_board']``.
        frames: the capture number of each observation.
        rms_px: per camera, RMS residual of the inliers, px (norm of the 2-D residual).
        worst_px: per camera, the largest inlier residual norm, px.
        worst_view: per camera, (path, RMS px) of its worst view.
        rejected: the views (and corners) left out, and why.
        n_outliers: corners mrcal marked as outliers in the final solve.
        observed_pixel_uncertainty_px: the corner noise the residuals imply, px per axis (mrcal's estimate, used in
            the uncertainty propagation).
        solve_s: wall time of the solves, s.
        stages: (stage name, RMS px) in the order they ran.
    """

    board: Board
    lensmodel: str
    models: list[Any]
    optimization_inputs: dict
    paths: list[str]
    frames: list[int]
    rms_px: list[float]
    worst_px: list[float]
    worst_view: list[tuple[str, float]]
    rejected: list[Rejected] = field(default_factory=list)
    n_outliers: int = 0
    observed_pixel_uncertainty_px: float = 0.0
    solve_s: float = 0.0
    stages: list[tuple[str, float]] = field(default_factory=list)

    @property
    def n_cameras(self) -> int:
        return len(self.models)

    def residuals_px(self) -> np.ndarray:
        """Board residuals (N, height_n, width_n, 2), px: mrcal's projection minus the observed corner, unweighted;
        NaN for the corners that are outliers or were not seen."""
        return board_residuals_px(self.optimization_inputs)


def board_residuals_px(inputs: dict) -> np.ndarray:
    """Unweighted residuals (N, height_n, width_n, 2) px of every board corner of an mrcal problem; NaN at outliers."""
    import mrcal

    obs = inputs["observations_board"]
    x = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)[1]
    i0 = mrcal.measurement_index_boards(0, **inputs)
    r = x[i0:i0 + obs[..., 0].size * 2].reshape(obs.shape[:-1] + (2,))
    w = obs[..., 2]
    return np.where((w > 0)[..., None], r / np.where(w > 0, w, 1.0)[..., None], np.nan)


def check_lensmodel(lensmodel: str) -> str:
    """The lens model's canonical name.

    Raises:
        CalibrationError: not a model mrcal knows, or one ocusim cannot calibrate (no intrinsics core).
    """
    import mrcal

    if not lensmodel.startswith("LENSMODEL_"):
        lensmodel = "LENSMODEL_" + lensmodel
    if not any(lensmodel == f or (f.endswith("_") and lensmodel.startswith(f)) for f in LENSMODEL_FAMILIES):
        raise CalibrationError(f"lens model {lensmodel}: unknown or not calibrated by ocusim (use one of "
                               "LENSMODEL_OPENCV8 (default), OPENCV4, OPENCV5, PINHOLE, "
                               "SPLINED_STEREOGRAPHIC_order=3_Nx=..._Ny=..._fov_x_deg=...)")
    try:
        mrcal.lensmodel_num_params(lensmodel)
    except Exception as e:  # mrcal raises bare Exception for a malformed configuration
        raise CalibrationError(f"lens model {lensmodel}: mrcal does not accept it ({e})") from e
    return lensmodel


def spline_fov_needed_deg(lensmodel: str, intrinsics_core: np.ndarray, imagersize) -> float:
    """The ``fov_x_deg`` (degrees) a splined model needs for its spline to span the whole image of a camera whose
    stereographic fit has ``intrinsics_core`` (fx, fy, cx, cy px) and ``imagersize`` (W, H) px.

    mrcal defines the spline over stereographic coordinates u = (q - c) / f with |u_x| <= 2 tan(fov_x_deg / 4), and
    |u_y| over the share (Ny - 1) / (Nx - 1) of that; beyond it "the projection function will use the nearest spline
    patch ... very aphysical projection behavior" (mrcal's lens-model docs), where mrcal cannot unproject.
    """
    import mrcal

    cfg = mrcal.lensmodel_metadata_and_config(lensmodel)
    fx, fy, cx, cy = (float(x) for x in intrinsics_core[:4])
    W, H = (float(x) for x in imagersize)
    ux = max(abs(0 - cx), abs(W - 1 - cx)) / fx
    uy = max(abs(0 - cy), abs(H - 1 - cy)) / fy * (cfg["Nx"] - 1) / (cfg["Ny"] - 1)
    return float(np.degrees(4 * np.arctan(max(ux, uy) / 2)))


def check_spline_covers_images(lensmodel: str, intrinsics: np.ndarray, imagersizes: np.ndarray) -> None:
    """Refuse a splined model whose ``fov_x_deg`` leaves part of a camera's image outside the spline.

    Raises:
        CalibrationError: naming the camera, the span of its image and the ``fov_x_deg`` to use.
    """
    import mrcal

    fov = float(mrcal.lensmodel_metadata_and_config(lensmodel)["fov_x_deg"])
    for c, (core, size) in enumerate(zip(intrinsics, imagersizes, strict=True)):
        need = spline_fov_needed_deg(lensmodel, core, size)
        if need > fov:
            use = int(np.ceil(need * 1.05 / 5) * 5)
            raise CalibrationError(
                f"lens model {lensmodel}: fov_x_deg={fov:g} does not cover camera {c}'s image, which spans about "
                f"{need:.0f} degrees (its stereographic fit: focal {core[0]:.0f} px); beyond fov_x_deg mrcal "
                f"extrapolates the spline and cannot unproject: use fov_x_deg={use} or more")


def check_inputs(detections: DetectionSet, lensmodel: str, min_views: int = MIN_VIEWS_PER_CAMERA) -> str:
    """Refuse input a solve cannot use, before any solve; return the canonical lens model name.

    Raises:
        CalibrationError: an unknown lens model; a view whose image size is unknown, or with a corner outside its
            image; images of one camera with different sizes; a camera with fewer than
            ``min_views`` usable views; a camera that shares no capture with the others (its pose could not be tied
            to theirs).
    """
    lensmodel = check_lensmodel(lensmodel)
    C = detections.n_cameras
    if C == 0:
        raise CalibrationError("no images")
    for d in detections.usable():
        if d.imagersize is None:
            raise CalibrationError(f"camera {d.camera}: the size of {d.path} is unknown (the image is not at hand); "
                                   "give the image size")
    for c in range(C):
        mine = [d for d in detections.detections if d.camera == c and d.imagersize is not None]
        sizes = sorted({d.imagersize for d in mine})
        if len(sizes) > 1:
            a = next(d for d in mine if d.imagersize == sizes[0])
            b = next(d for d in mine if d.imagersize == sizes[1])
            raise CalibrationError(f"camera {c}: images of different sizes: {a.path} is {sizes[0][0]}x{sizes[0][1]}, "
                                   f"{b.path} is {sizes[1][0]}x{sizes[1][1]}")
        for d in (d for d in detections.usable() if d.camera == c):
            q = d.observations[..., :2][d.observations[..., 2] > 0]
            w, h = d.imagersize
            out = (q[:, 0] < -0.5) | (q[:, 0] > w - 0.5) | (q[:, 1] < -0.5) | (q[:, 1] > h - 0.5)
            if out.any():
                x, y = q[np.argmax(out)]
                raise CalibrationError(f"camera {c}: {d.path} has a corner at ({x:.1f}, {y:.1f}) px, outside its "
                                       f"{w}x{h} image (a wrong image size?)")
        n = sum(d.usable for d in detections.detections if d.camera == c)
        if n < min_views:
            total = sum(1 for d in detections.detections if d.camera == c)
            raise CalibrationError(f"camera {c}: {plural(n, 'usable view')} of {plural(total, 'image')}; a "
                                   "calibration needs at least "
                                   f"{min_views} (the board was not found or only partly seen in the others)")
    if C > 1:
        frames = [{d.frame for d in detections.usable() if d.camera == c} for c in range(C)]
        linked, todo = {0}, True
        while todo:
            todo = False
            for c in range(C):
                if c not in linked and any(frames[c] & frames[k] for k in linked):
                    linked.add(c)
                    todo = True
        if len(linked) < C:
            lost = min(set(range(C)) - linked)
            raise CalibrationError(f"camera {lost}: no capture in which it and another camera both see the whole "
                                   "board, so its pose relative to the others is unknown")
    return lensmodel


def _focal_seed(views: list[Detection], board: Board, size: tuple[int, int]) -> float:
    """A focal length (px) for the seed, from OpenCV's closed-form estimate over a camera's views."""
    import cv2

    obj, img = [], []
    for d in views:
        m = d.observations[..., 2] > 0
        obj.append(board.points_mm()[m].astype(np.float32))
        img.append(d.observations[..., :2][m].astype(np.float32))
    K = cv2.initCameraMatrix2D(obj, img, size)
    f = float(0.5 * (K[0, 0] + K[1, 1]))
    if not np.isfinite(f) or f <= 0:
        raise CalibrationError(f"camera {views[0].camera}: OpenCV could not estimate a focal length from its corners "
                               "to seed the solve; give a focal length seed (px; --focal on the command line)")
    return f


def _expand(intrinsics_core: np.ndarray, lensmodel: str) -> np.ndarray:
    import mrcal

    n = mrcal.lensmodel_num_params(lensmodel)
    out = np.zeros((len(intrinsics_core), n))
    out[:, :4] = intrinsics_core[:, :4]
    return out


def calibrate(detections: DetectionSet, lensmodel: str = DEFAULT_LENSMODEL, focal_px: float | None = None,
              min_views: int = MIN_VIEWS_PER_CAMERA, max_rms_px: float = MAX_RMS_PX,
              solve_warp: bool = True, progress=None) -> Calibration:
    """Calibrate every camera jointly from board detections.

    Args:
        detections: per image, the corners found (views not found or partly seen are skipped and reported).
        lensmodel: mrcal lens model of every camera (``LENSMODEL_OPENCV8``; ``LENSMODEL_SPLINED_STEREOGRAPHIC_...``).
        focal_px: focal length seed, px; None: estimated per camera from the views.
        min_views: fewest usable views per camera.
        max_rms_px: a camera's final RMS residual (px, its inliers after mrcal's outlier rejection) above this raises
            :class:`ResidualLimitError`, which holds the calibration.
        solve_warp: solve the board's warp (mrcal ``calobject_warp``) in the final stage.
        progress: called with a stage name as each stage starts.

    Raises:
        CalibrationError: input that cannot be solved (see :func:`check_inputs`).
        ConvergenceError: the final solve does not explain the corners (no finite residual).
        ResidualLimitError: it converged, but a camera's RMS is above ``max_rms_px``.
    """
    import mrcal

    lensmodel = check_inputs(detections, lensmodel, min_views)
    board = detections.board
    C = detections.n_cameras
    rejected = [Rejected(d.path, d.camera, d.frame, "detection", d.reason) for d in detections.skipped()]
    views = detections.usable()
    imagersizes = np.array([next(d.imagersize for d in views if d.camera == c) for c in range(C)], dtype=np.int32)
    t0 = time.perf_counter()
    stages: list[tuple[str, float]] = []

    def say(stage: str) -> None:
        if progress is not None:
            progress(stage)

    if focal_px is None:
        focal = [_focal_seed([d for d in views if d.camera == c], board, tuple(imagersizes[c])) for c in range(C)]
    else:
        focal = [float(focal_px)] * C

    def problem(views: list[Detection]):
        frame_ids = sorted({d.frame for d in views})
        index = {f: i for i, f in enumerate(frame_ids)}
        obs = np.array([d.observations for d in views], dtype=float)
        ifc = np.array([(index[d.frame], d.camera) for d in views], dtype=np.int32)
        return obs, ifc

    say("seed")
    obs, ifc = problem(views)
    intr, rt_cam_ref, rt_ref_frame = mrcal.seed_stereographic(
        imagersizes=imagersizes, focal_estimate=focal, indices_frame_camera=ifc, observations=obs,
        object_spacing=board.spacing_mm)
    inputs = dict(intrinsics=intr, rt_cam_ref=rt_cam_ref, rt_ref_frame=rt_ref_frame, points=None,
                  observations_board=obs,
                  indices_frame_camintrinsics_camextrinsics=np.column_stack([ifc, ifc[:, 1] - 1]).astype(np.int32),
                  observations_point=None, indices_point_camintrinsics_camextrinsics=None,
                  lensmodel="LENSMODEL_STEREOGRAPHIC", imagersizes=imagersizes, calobject_warp=None,
                  do_optimize_intrinsics_core=False, do_optimize_intrinsics_distortions=False,
                  do_optimize_extrinsics=True, do_optimize_frames=True, do_optimize_calobject_warp=False,
                  calibration_object_spacing=board.spacing_mm, do_apply_outlier_rejection=False,
                  do_apply_regularization=False, verbose=False)
    say("geometry")
    stages.append(("geometry (stereographic, fixed intrinsics)", _rms(mrcal.optimize(**inputs))))
    say("intrinsics core")
    inputs["do_optimize_intrinsics_core"] = True
    stages.append(("intrinsics core (stereographic)", _rms(mrcal.optimize(**inputs))))

    splined = lensmodel.startswith("LENSMODEL_SPLINED")
    if splined:
        check_spline_covers_images(lensmodel, inputs["intrinsics"], imagersizes)
    inputs.update(intrinsics=_expand(inputs["intrinsics"], lensmodel), lensmodel=lensmodel,
                  do_optimize_intrinsics_core=not splined, do_optimize_intrinsics_distortions=True,
                  do_apply_outlier_rejection=True, do_apply_regularization=True)
    say(f"full ({lensmodel})")
    stats = mrcal.optimize(**inputs)
    stages.append((f"all variables ({lensmodel}), outlier rejection", _rms(stats)))

    # Views the model cannot explain: drop them and solve again.
    keep = _bad_views(inputs, stats, views, rejected)
    if len(keep) < len(views):
        for c in range(C):
            n = sum(d.camera == c for d in keep)
            if n < min_views:
                raise CalibrationError(f"camera {c}: only {plural(n, 'view')} left after dropping those the solve "
                                       "could not "
                                       f"explain (need {min_views}); see the rejected views")
        views = keep
        obs, ifc = problem(views)
        old_frames = sorted({d.frame for d in detections.usable()})
        new_frames = sorted({d.frame for d in views})
        inputs["rt_ref_frame"] = inputs["rt_ref_frame"][[old_frames.index(f) for f in new_frames]]
        inputs["observations_board"] = obs
        inputs["indices_frame_camintrinsics_camextrinsics"] = np.column_stack([ifc, ifc[:, 1] - 1]).astype(np.int32)
        say("without the rejected views")
        stats = mrcal.optimize(**inputs)
        stages.append(("without the rejected views", _rms(stats)))

    if solve_warp:
        inputs.update(calobject_warp=np.zeros(2), do_optimize_calobject_warp=True)
    say("final")
    stats = mrcal.optimize(**inputs)
    stages.append(("final" + (" with board warp" if solve_warp else ""), _rms(stats)))
    if solve_warp and not _observable(inputs):
        # One camera's views can leave the warp unobservable (it trades against the boards' distances): the
        # covariance would be singular, so solve the board flat and say so in the stages.
        inputs.update(calobject_warp=None, do_optimize_calobject_warp=False)
        stats = mrcal.optimize(**inputs)
        stages.append(("final, board flat (its warp is not observable from these views)", _rms(stats)))
    solve_s = time.perf_counter() - t0

    obs = inputs["observations_board"]
    n_out = int(np.sum(obs[..., 2] < 0)) - int(sum(np.sum(d.observations[..., 2] < 0) for d in views))
    for k, d in enumerate(views):
        marked = int(np.sum((obs[k, ..., 2] < 0) & (d.observations[..., 2] > 0)))
        if marked:
            rejected.append(Rejected(d.path, d.camera, d.frame, "solve",
                                     f"{marked} corner(s) marked as outliers by mrcal", marked))
    models = [mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=c) for c in range(C)]
    cal = Calibration(board=board, lensmodel=lensmodel, models=models, optimization_inputs=inputs,
                      paths=[d.path for d in views], frames=[d.frame for d in views], rms_px=[], worst_px=[],
                      worst_view=[], rejected=rejected, n_outliers=n_out, solve_s=solve_s, stages=stages)
    _fill_residual_stats(cal, [d.camera for d in views])
    cal.observed_pixel_uncertainty_px = float(np.std(mrcal.measurements_board(inputs, x=stats["x"]).ravel()))
    residuals = {f"camera {c}": {"rms_px": cal.rms_px[c], "worst_px": cal.worst_px[c]} for c in range(C)}
    if not np.all(np.isfinite(cal.rms_px)):
        lost = int(np.flatnonzero(~np.isfinite(cal.rms_px))[0])
        raise ConvergenceError(f"the solve did not converge to a fit of the corners: camera {lost} has no finite RMS "
                               "residual", residuals)
    worst = int(np.argmax(cal.rms_px))
    if cal.rms_px[worst] > max_rms_px:
        raise ResidualLimitError(f"camera {worst} RMS {cal.rms_px[worst]:.2f} px exceeds the limit of {max_rms_px:g} "
                                 f"px (worst view {cal.worst_view[worst][0]} at {cal.worst_view[worst][1]:.2f} px)",
                                 residuals, cal, worst, cal.rms_px[worst], max_rms_px)
    return cal


def _observable(inputs: dict) -> bool:
    """Whether every state variable is constrained: J^T J at the optimum has full rank."""
    import mrcal

    J = mrcal.optimizer_callback(**inputs, no_factorization=True)[2]
    w = np.linalg.eigvalsh((J.T @ J).toarray())
    return bool(w[0] > 1e-9 * w[-1])


def _rms(stats: dict) -> float:
    return float(stats["rms_reproj_error__pixels"])


def _view_rms(inputs: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per observation, RMS residual norm of its inliers (px) and its inlier share."""
    obs = inputs["observations_board"]
    r = board_residuals_px(inputs)
    inl = obs[..., 2] > 0
    e2 = np.where(inl, np.sum(np.nan_to_num(r) ** 2, axis=-1), 0.0).reshape(len(obs), -1)
    n = inl.reshape(len(obs), -1).sum(axis=1)
    return np.sqrt(e2.sum(axis=1) / np.maximum(n, 1)), n / inl[0].size


def _bad_views(inputs: dict, stats: dict, views: list[Detection], rejected: list[Rejected]) -> list[Detection]:
    rms, share = _view_rms(inputs)
    limit = max(VIEW_RMS_FACTOR * float(np.median(rms)), VIEW_RMS_FLOOR_PX)
    keep = []
    for k, d in enumerate(views):
        if share[k] < MIN_INLIER_SHARE:
            rejected.append(Rejected(d.path, d.camera, d.frame, "solve",
                                     f"only {share[k]:.0%} of its corners are inliers", d.observations[..., 0].size))
        elif rms[k] > limit:
            rejected.append(Rejected(d.path, d.camera, d.frame, "solve",
                                     f"RMS residual {rms[k]:.2f} px, more than {limit:.2f} px "
                                     f"({VIEW_RMS_FACTOR:g} x the median view)", d.observations[..., 0].size))
        else:
            keep.append(d)
    return keep


def _fill_residual_stats(cal: Calibration, cameras: list[int]) -> None:
    inputs = cal.optimization_inputs
    obs = inputs["observations_board"]
    norm = np.linalg.norm(board_residuals_px(inputs), axis=-1)
    inl = obs[..., 2] > 0
    vr, _ = _view_rms(inputs)
    cams = np.array(cameras)
    for c in range(cal.n_cameras):
        m = (cams == c)[:, None, None] & inl
        cal.rms_px.append(float(np.sqrt(np.mean(norm[m] ** 2))) if m.any() else float("nan"))
        cal.worst_px.append(float(norm[m].max()) if m.any() else float("nan"))
        k = np.flatnonzero(cams == c)
        worst = int(k[np.argmax(vr[k])])
        cal.worst_view.append((cal.paths[worst], float(vr[worst])))
