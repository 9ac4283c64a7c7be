"""What a calibration is worth: residuals, rejected views, mrcal's projection uncertainty and what it means in mm.

A calibration is judged by its uncertainty, not by its RMS alone (mrcal's lesson). The report gives, per camera: the
RMS and worst residuals and the worst view; the views and corners left out and why; the standard deviations of the
intrinsics core and of the camera positions (from the solve's covariance, sigma^2 (J^T J)^-1 with sigma the corner
noise the residuals imply, as mrcal propagates it); and mrcal's projection uncertainty (worst direction, px) across
the image at the working distance, with the share of the image where it has none and why
(:mod:`calibration.uncertainty`). With a rig (its eye centre known in the calibration's frame) it adds the rig's
figures: the projection uncertainty over the tracking volume, and the triangulation uncertainty (mm) of a point at the
eye centre for each camera pair, split into in-plane (across the viewing direction) and depth (along it). Without
one, the report says they were not computed and why. No figure is NaN: what has no value is None in ``report.json``
and named in ``report.txt``. Plots: :mod:`calibration.plots`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from calibration.solve import Calibration, Rejected
from calibration.uncertainty import POINT_STATUS, WHY, image_uncertainty, point_uncertainty, summarize
from mechanical.settings import plural

# The tracking volume: a cube of this side (mm) centred on the eye (DESIGN.md: the 30 mm working volume).
VOLUME_SIDE_MM = 30.0
# The centroid noise of a tracked LED (px): what the triangulation's observation-time uncertainty is computed for
# (mechanical.virtual_cameras.SensorSpec gives about 0.01-0.02 px for the default sensor).
TRACKING_CENTROID_PX = 0.02
NO_RIG = ("no rig: the eye centre is not known in the calibration's frame (pass --rig RIG.toml, and --register "
          "SWEEP.mcap to fit the rig frame)")


@dataclass
class CameraReport:
    """One camera's figures (px unless said); None where a figure has no value.

    Attributes:
        rms_px, worst_px: inlier residuals.
        worst_view: (image, RMS px) of the worst view.
        views: views used.
        fx, fy, cx, cy: the intrinsics core, px; ``*_stdev``: their standard deviations, px.
        position_mm: the camera centre in the output frame (3,), mm; ``position_stdev_mm`` per axis.
        uncertainty_image_px: mrcal's projection uncertainty (worst direction) over the image at the working
            distance (``distance_mm``: to the eye centre with a rig, else the median distance of this camera's
            boards): ``median`` and ``max`` px where it has a value (None if nowhere), ``available_share`` of the
            image, and per reason the ``unavailable`` share (see :mod:`calibration.uncertainty`).
        uncertainty_volume_px: the same over the tracking volume (a cube of ``VOLUME_SIDE_MM`` around the eye
            centre); None without a rig.
    """

    rms_px: float
    worst_px: float
    worst_view: tuple[str, float]
    views: int
    fx: float
    fy: float
    cx: float
    cy: float
    fx_stdev: float | None
    fy_stdev: float | None
    cx_stdev: float | None
    cy_stdev: float | None
    position_mm: list[float]
    position_stdev_mm: list[float | None]
    uncertainty_image_px: dict = field(default_factory=dict)
    uncertainty_volume_px: dict | None = None


@dataclass
class Report:
    """The whole report; :meth:`to_json` for ``report.json``, :meth:`to_text` for the console and ``report.txt``.

    ``eye_center_mm`` (camera 0's frame, mm) and ``eye_center_from`` (how it is known) are None without a rig;
    ``not_computed`` says which figures were left out and why.
    """

    lensmodel: str
    board: str
    cameras: list[CameraReport]
    rejected: list[dict]
    n_outliers: int
    observed_pixel_uncertainty_px: float
    stages: list[tuple[str, float]]
    solve_s: float
    eye_center_mm: list[float] | None
    frame: str
    triangulation: list[dict]
    registration: dict | None = None
    plots: list[str] = field(default_factory=list)
    command: str | None = None
    eye_center_from: str | None = None
    not_computed: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)

    def to_text(self) -> str:
        lines = [f"calibration: {plural(len(self.cameras), 'camera')}, {self.lensmodel}, board {self.board}",
                 f"corner noise implied by the residuals: {self.observed_pixel_uncertainty_px:.3f} px; "
                 f"{plural(self.n_outliers, 'outlier corner')}; solve {self.solve_s:.1f} s; extrinsics in the "
                 f"{self.frame} frame"]
        if self.eye_center_mm is not None:
            lines.append("eye centre " + ", ".join(f"{x:.2f}" for x in self.eye_center_mm)
                         + f" mm (camera 0's frame; from {self.eye_center_from})")
        for i, c in enumerate(self.cameras):
            lines.append(f"camera {i}: {plural(c.views, 'view')}, RMS {c.rms_px:.3f} px, worst {c.worst_px:.2f} px "
                         f"(worst view {c.worst_view[0]}: {c.worst_view[1]:.2f} px)")
            lines.append(f"  fx {c.fx:.2f} ± {_f(c.fx_stdev, 2)}, fy {c.fy:.2f} ± {_f(c.fy_stdev, 2)}, "
                         f"cx {c.cx:.2f} ± {_f(c.cx_stdev, 2)}, cy {c.cy:.2f} ± {_f(c.cy_stdev, 2)} px")
            reference = i == 0 and all(s is not None and s == 0.0 for s in c.position_stdev_mm)
            remark = ""
            if reference:
                remark = (" (the solve's reference: every camera's ± is relative to it"
                          + (", without the registration's error)" if self.frame != "camera 0" else ")"))
            lines.append("  position " + ", ".join(f"{p:.3f} ± {_f(s, 3)}" for p, s in
                                                 zip(c.position_mm, c.position_stdev_mm, strict=True)) + " mm"
                         + remark)
            u = c.uncertainty_image_px
            lines.append(f"  projection uncertainty over the image at {u['distance_mm']:.0f} mm: "
                         + _uncertainty_text(u, "the image"))
            if c.uncertainty_volume_px is not None:
                lines.append("  projection uncertainty over the tracking volume: "
                             + _uncertainty_text(c.uncertainty_volume_px, "the volume's points"))
        for t in self.triangulation:
            why = f" ({t['why']})" if t.get("why") else ""
            lines.append(f"triangulation at the eye centre, cameras {t['cameras'][0]}+{t['cameras'][1]}: calibration "
                         f"in-plane {_f(t['calibration_inplane_mm'], 4)} mm, depth {_f(t['calibration_depth_mm'], 4)} "
                         f"mm; observation ({TRACKING_CENTROID_PX} px) in-plane {_f(t['observation_inplane_mm'], 4)} "
                         f"mm, depth {_f(t['observation_depth_mm'], 4)} mm{why}")
        if self.registration:
            r = self.registration
            lines.append(f"registration: gimbal centre fitted from {plural(r['frames'], 'frame')}, sphere residual "
                         f"{r['rms_mm']:.4f} mm RMS, LED radii {', '.join(f'{x:.3f}' for x in r['radii_mm'])} mm")
        lines += [f"not computed: {x}" for x in self.not_computed]
        if self.rejected:
            lines.append(f"{plural(len(self.rejected), 'view or corner', 'views or corners')} left out:")
            lines += [f"  {r['path']} (camera {r['camera']}): {r['reason']}" for r in self.rejected]
        return "\n".join(lines)


def _f(x: float | None, digits: int) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _uncertainty_text(u: dict, what: str) -> str:
    gone = {k: v for k, v in u["unavailable"].items() if v > 0}
    if u["median"] is None:
        text = f"none anywhere in {what}"
    else:
        text = f"median {u['median']:.3f}, max {u['max']:.3f} px"
        if gone:
            text += f" over the {100 * u['available_share']:.1f} % of {what} where it has a value"
    if gone:
        text += "; none over " + ", ".join(f"{100 * v:.1f} % ({k}: {WHY[k]})" for k, v in gone.items())
    return text


def _num(x) -> float | None:
    """A finite float (negative zero made positive), or None."""
    x = float(x)
    return x + 0.0 if math.isfinite(x) else None


def _stdev(variance) -> float | None:
    """The standard deviation of a variance; None where the variance is not a finite number >= 0 (a round-off
    below zero, under 1e-12 of a unit squared, counts as 0)."""
    v = float(variance)
    if not math.isfinite(v) or v < -1e-12:
        return None
    return math.sqrt(max(v, 0.0))


def check_finite(value, where: str = "report") -> None:
    """Refuse a NaN or infinity anywhere in ``value`` (nested dicts, lists, tuples of numbers and strings).

    Raises:
        CalibrationError: naming the key path of the first non-finite number.
    """
    if isinstance(value, dict):
        for k, v in value.items():
            check_finite(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_finite(v, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise CalibrationError(f"{where} is {value}: a figure without a value must be None, never NaN or infinity")


def parameter_covariance(inputs: dict, sigma_px: float) -> np.ndarray:
    """Covariance of mrcal's (unpacked) state vector: sigma^2 (J^T J)^-1, with J the Jacobian at the optimum.

    This is the propagation mrcal's uncertainty rests on: independent corner noise of ``sigma_px`` per axis
    (scaled by each corner's weight), regularisation included. Index it with ``mrcal.state_index_*``.
    """
    import mrcal

    b, _, J, _ = mrcal.optimizer_callback(**inputs, no_factorization=True)
    JtJ = (J.T @ J).toarray()
    V = np.linalg.inv(JtJ) * sigma_px**2
    scale = np.ones(len(b))
    mrcal.unpack_state(scale, **inputs)
    return V * np.outer(scale, scale)


def camera_position_covariance(inputs: dict, V: np.ndarray, camera: int) -> np.ndarray:
    """Covariance (3, 3) mm^2 of camera ``camera``'s centre in the reference frame (camera 0: zeros)."""
    import mrcal

    if camera == 0:
        return np.zeros((3, 3))
    i0 = mrcal.state_index_extrinsics(camera - 1, **inputs)
    rt = inputs["rt_cam_ref"][camera - 1]

    def centre(x: np.ndarray) -> np.ndarray:
        return mrcal.invert_rt(x)[3:]

    G = np.zeros((3, 6))
    for k in range(6):
        h = 1e-6 * max(1.0, abs(rt[k]))
        d = np.zeros(6)
        d[k] = h
        G[:, k] = (centre(rt + d) - centre(rt - d)) / (2 * h)
    return G @ V[i0:i0 + 6, i0:i0 + 6] @ G.T


def board_distance_mm(cal: Calibration, camera: int) -> float:
    """The median distance (mm) from camera ``camera`` to the centre of the boards it observed in the solve."""
    import mrcal

    inputs = cal.optimization_inputs
    ifc = inputs["indices_frame_camintrinsics_camextrinsics"]
    centre = cal.board.points_mm().reshape(-1, 3).mean(axis=0)
    rt_cam_ref = cal.models[camera].rt_cam_ref()
    frames = inputs["rt_ref_frame"][ifc[ifc[:, 1] == camera, 0]]
    p = mrcal.transform_point_rt(rt_cam_ref, mrcal.transform_point_rt(frames, centre))
    return float(np.median(np.linalg.norm(p, axis=-1)))


def _volume_points(centre: np.ndarray, side_mm: float = VOLUME_SIDE_MM, n: int = 5) -> np.ndarray:
    g = np.linspace(-side_mm / 2, side_mm / 2, n)
    return centre + np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


def make_report(cal: Calibration, eye_center_ref_mm: np.ndarray | None = None, out_dir: Path | None = None,
                registration: dict | None = None, output_models: list | None = None, frame: str = "camera 0",
                command: str | None = None, eye_center_from: str | None = None) -> Report:
    """Compute the report of a calibration, and write its plots into ``out_dir`` (if given).

    Args:
        cal: the calibration (models in camera 0's frame, with their optimisation inputs).
        eye_center_ref_mm: the eye centre in camera 0's frame (3,), mm, where a rig says it is; None: no rig, so no
            tracking-volume or triangulation figures (the report says so).
        out_dir: where the PNG plots go; None: no plots.
        registration: the registration's figures to include (see :mod:`calibration.registration`).
        output_models: the models as written (for the positions reported); default ``cal.models``.
        frame: the name of the output models' reference frame.
        command: the command line that made this.
        eye_center_from: how the eye centre is known (e.g. ``registration``), for the report.

    Raises:
        CalibrationError: ``eye_center_ref_mm`` is not 3 finite numbers.
    """
    import mrcal

    from calibration.plots import plot_residuals, plot_uncertainty

    models = cal.models
    centre = None
    if eye_center_ref_mm is not None:
        centre = np.asarray(eye_center_ref_mm, float).reshape(-1)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise CalibrationError(f"eye centre {eye_center_ref_mm!r}: expected 3 finite numbers, mm")
    sigma = cal.observed_pixel_uncertainty_px
    V = parameter_covariance(cal.optimization_inputs, sigma)
    out_models = output_models or models
    cams_of_obs = cal.optimization_inputs["indices_frame_camintrinsics_camextrinsics"][:, 1]
    cameras, plots = [], []
    for c, m in enumerate(models):
        i0 = mrcal.state_index_intrinsics(c, **cal.optimization_inputs)
        sd = [_stdev(x) for x in np.diag(V)[i0:i0 + 4]] if i0 is not None else [None] * 4
        P = camera_position_covariance(cal.optimization_inputs, V, c)
        rt_ref_cam_out = mrcal.invert_rt(out_models[c].rt_cam_ref())
        # Rotate the position covariance into the output frame (same rotation as ref -> out for every camera).
        R_out_ref = mrcal.R_from_r(rt_ref_cam_out[:3]) @ mrcal.R_from_r(m.rt_cam_ref()[:3])
        P = R_out_ref @ P @ R_out_ref.T
        if centre is not None:
            distance = float(np.linalg.norm(mrcal.transform_point_rt(m.rt_cam_ref(), centre)))
        else:
            distance = board_distance_mm(cal, c)
        umap = image_uncertainty(m, distance)
        volume = None
        if centre is not None:
            unc, status = point_uncertainty(m, mrcal.transform_point_rt(m.rt_cam_ref(), _volume_points(centre)))
            volume = summarize(unc, status, POINT_STATUS) | {"side_mm": VOLUME_SIDE_MM, "points": int(len(status))}
        intr = m.intrinsics()[1]
        cameras.append(CameraReport(
            rms_px=cal.rms_px[c], worst_px=cal.worst_px[c], worst_view=cal.worst_view[c],
            views=int(np.sum(cams_of_obs == c)), fx=_num(intr[0]), fy=_num(intr[1]), cx=_num(intr[2]),
            cy=_num(intr[3]), fx_stdev=sd[0], fy_stdev=sd[1], cx_stdev=sd[2], cy_stdev=sd[3],
            position_mm=[_num(x) for x in rt_ref_cam_out[3:]],
            position_stdev_mm=[_stdev(x) for x in np.diag(P)],
            uncertainty_image_px=umap.summary(), uncertainty_volume_px=volume))
        if out_dir is not None:
            plots.append(str(plot_residuals(cal, c, Path(out_dir) / f"residuals-{c}.png")))
            plots.append(str(plot_uncertainty(umap, c, Path(out_dir) / f"uncertainty-{c}.png", m.imagersize())))
    not_computed = []
    triangulation: list[dict] = []
    if centre is None:
        not_computed.append(f"the projection uncertainty over the tracking volume and the triangulation uncertainty "
                            f"at the eye centre: {NO_RIG}")
    elif len(models) < 2:
        not_computed.append("the triangulation uncertainty at the eye centre: one camera (triangulation needs two)")
    else:
        triangulation = triangulation_uncertainty(models, centre)
    if registration is None:
        not_computed.append("the rig registration: no --register SWEEP.mcap (extrinsics stay relative to camera 0)")
    rejected = [asdict(r) for r in cal.rejected]
    return Report(lensmodel=cal.lensmodel, board=cal.board.describe(), cameras=cameras, rejected=rejected,
                  n_outliers=cal.n_outliers, observed_pixel_uncertainty_px=sigma, stages=cal.stages,
                  solve_s=cal.solve_s, eye_center_mm=None if centre is None else [_num(x) for x in centre],
                  frame=frame, triangulation=triangulation, registration=registration, plots=plots, command=command,
                  eye_center_from=None if centre is None else (eye_center_from or "given"),
                  not_computed=not_computed)


def triangulation_uncertainty(models: list, p_ref_mm: np.ndarray,
                              centroid_px: float = TRACKING_CENTROID_PX) -> list[dict]:
    """Standard deviation (mm) of a point at ``p_ref_mm`` (camera 0's frame) triangulated by each camera pair.

    ``calibration_*``: from the calibration's own uncertainty (mrcal.triangulate with the solve's residuals as the
    corner noise); ``observation_*``: from ``centroid_px`` of centroid noise at tracking time. ``inplane`` is the
    RMS over the two directions across the pair's mean viewing direction, ``depth`` the one along it. A pair that
    cannot see the point (behind a camera, outside an image) or for which mrcal gives no finite covariance has
    None figures and a ``why``.
    """
    import mrcal

    out = []
    for i, j in combinations(range(len(models)), 2):
        mi, mj = models[i], models[j]
        row: dict = {"cameras": [i, j]}
        p_cams = [mrcal.transform_point_rt(m.rt_cam_ref(), p_ref_mm) for m in (mi, mj)]
        _, status = zip(*(point_uncertainty(m, p) for m, p in zip((mi, mj), p_cams, strict=True)), strict=True)
        unseen = [(k, POINT_STATUS[int(s[0])]) for k, s in zip((i, j), status, strict=True)
                  if POINT_STATUS[int(s[0])] in ("behind the camera", "outside the image")]
        V = {}
        if not unseen:
            q = np.array([mrcal.project(p, *m.intrinsics()) for m, p in zip((mi, mj), p_cams, strict=True)])
            _, v_cal, v_obs, _ = mrcal.triangulate(q, (mi, mj), q_calibration_stdev=-1,
                                                   q_observation_stdev=centroid_px, stabilize_coords=True)
            V = {"calibration": np.asarray(v_cal).reshape(3, 3), "observation": np.asarray(v_obs).reshape(3, 3)}
        # Covariances are in camera i's frame; the viewing direction is the mean of the two optical axes there.
        R_i_ref = mrcal.R_from_r(mi.rt_cam_ref()[:3])
        R_j_ref = mrcal.R_from_r(mj.rt_cam_ref()[:3])
        axis = R_i_ref @ (R_i_ref[2] + R_j_ref[2])
        axis /= np.linalg.norm(axis)
        for name in ("calibration", "observation"):
            Vp = V.get(name)
            ok = Vp is not None and np.all(np.isfinite(Vp))
            depth = float(axis @ Vp @ axis) if ok else math.nan
            inplane = (float(np.trace(Vp)) - depth) / 2.0 if ok else math.nan
            row[f"{name}_depth_mm"] = _stdev(max(depth, 0.0)) if ok else None
            row[f"{name}_inplane_mm"] = _stdev(max(inplane, 0.0)) if ok else None
        if unseen:
            row["why"] = "; ".join(f"the eye centre is {why} of camera {k}" for k, why in unseen)
        elif row["calibration_depth_mm"] is None or row["observation_depth_mm"] is None:
            row["why"] = "mrcal gave no finite triangulation covariance"
        out.append(row)
    return out


def write_report(report: Report, out_dir: Path, extra: dict | None = None, error: str | None = None) -> dict:
    """Write ``report.json`` (the report, with ``extra`` keys added) and ``report.txt`` into ``out_dir``; return what
    ``report.json`` holds.

    ``report.json`` has ``status``: ``ok``, or ``failed`` with ``error`` (why) where ``error`` is given (a solve
    whose residuals are above the limit asked for: its figures, to see why); ``report.txt`` then starts with the
    reason.

    Raises:
        CalibrationError: a NaN or infinity in the report (named by its key).
        OSError: a file could not be written.
    """
    out_dir = Path(out_dir)
    status = {"status": "ok"} if error is None else {"status": "failed", "error": error}
    payload = status | report.to_json() | (extra or {})
    check_finite(payload, "report.json")
    (out_dir / "report.json").write_text(json.dumps(payload, indent=1, allow_nan=False) + "\n")
    head = f"# made by: {report.command}\n" if report.command else ""
    failed = f"calibration FAILED: {error}\n" if error is not None else ""
    (out_dir / "report.txt").write_text(head + failed + report.to_text() + "\n")
    return payload


def write_failure(out_dir: Path, error: str, command: str | None, rejected: list[Rejected]) -> dict:
    """Write the ``report.json`` and ``report.txt`` of a run that failed before a solve could be reported on: the
    reason (``error``) and the views left out so far (``rejected``, with their reasons); return what ``report.json``
    holds (``status`` ``failed``, ``error``, ``command``, ``rejected``).

    Raises:
        OSError: a file could not be written.
    """
    out_dir = Path(out_dir)
    payload = {"status": "failed", "error": error, "command": command, "rejected": [asdict(r) for r in rejected]}
    (out_dir / "report.json").write_text(json.dumps(payload, indent=1, allow_nan=False) + "\n")
    lines = [f"# made by: {command}"] if command else []
    lines.append(f"calibration FAILED: {error}")
    if rejected:
        lines.append(f"{plural(len(rejected), 'view')} left out:")
        lines += [f"  {r.path} (camera {r.camera}): {r.reason}" for r in rejected]
    (out_dir / "report.txt").write_text("\n".join(lines) + "\n")
    return payload
