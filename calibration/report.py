"""What a calibration is worth: residuals, rejected views, mrcal's projection uncertainty and what it means in mm.

A calibration is judged by its uncertainty, not by its RMS alone (mrcal's lesson). The report gives, per camera: the
RMS and worst residuals and the worst view; the views and corners left out and why; the standard deviations of the
intrinsics core and of the camera positions (from the solve's covariance, sigma^2 (J^T J)^-1 with sigma the corner
noise the residuals imply, as mrcal propagates it); mrcal's projection uncertainty (worst direction, px) across the
image at the working distance and over the tracking volume; and the triangulation uncertainty (mm) of a point at
the eye centre for each camera pair, split into in-plane (across the viewing direction) and depth (along it).
Plots are PNGs drawn with OpenCV: residual vectors per camera and uncertainty maps.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np

from calibration.solve import Calibration

# The tracking volume: a cube of this side (mm) centred on the eye (DESIGN.md: the 30 mm working volume).
VOLUME_SIDE_MM = 30.0
# The centroid noise of a tracked LED (px): what the triangulation's observation-time uncertainty is computed for
# (mechanical.virtual_cameras.SensorSpec gives about 0.01-0.02 px for the default sensor).
TRACKING_CENTROID_PX = 0.02


@dataclass
class CameraReport:
    """One camera's figures (px unless said).

    Attributes:
        rms_px, worst_px: inlier residuals.
        worst_view: (image, RMS px) of the worst view.
        views: views used.
        fx, fy, cx, cy: the intrinsics core, px; ``*_stdev``: their standard deviations, px.
        position_mm: the camera centre in the output frame (3,), mm; ``position_stdev_mm`` per axis.
        uncertainty_image_px: mrcal's projection uncertainty (worst direction) over the image at the working
            distance: median and max, px.
        uncertainty_volume_px: the same over the tracking volume: median and max, px.
    """

    rms_px: float
    worst_px: float
    worst_view: tuple[str, float]
    views: int
    fx: float
    fy: float
    cx: float
    cy: float
    fx_stdev: float
    fy_stdev: float
    cx_stdev: float
    cy_stdev: float
    position_mm: list[float]
    position_stdev_mm: list[float]
    uncertainty_image_px: dict[str, float] = field(default_factory=dict)
    uncertainty_volume_px: dict[str, float] = field(default_factory=dict)


@dataclass
class Report:
    """The whole report; :meth:`to_json` for ``report.json``, :meth:`to_text` for the console and ``report.txt``."""

    lensmodel: str
    board: str
    cameras: list[CameraReport]
    rejected: list[dict]
    n_outliers: int
    observed_pixel_uncertainty_px: float
    stages: list[tuple[str, float]]
    solve_s: float
    eye_center_mm: list[float]
    frame: str
    triangulation: list[dict]
    registration: dict | None = None
    plots: list[str] = field(default_factory=list)
    command: str | None = None

    def to_json(self) -> dict:
        return asdict(self)

    def to_text(self) -> str:
        lines = [f"calibration: {len(self.cameras)} cameras, {self.lensmodel}, board {self.board}",
                 f"corner noise implied by the residuals: {self.observed_pixel_uncertainty_px:.3f} px; "
                 f"{self.n_outliers} outlier corners; solve {self.solve_s:.1f} s; extrinsics in the {self.frame} frame"]
        for i, c in enumerate(self.cameras):
            lines.append(f"camera {i}: {c.views} views, RMS {c.rms_px:.3f} px, worst {c.worst_px:.2f} px "
                         f"(worst view {c.worst_view[0]}: {c.worst_view[1]:.2f} px)")
            lines.append(f"  fx {c.fx:.2f} ± {c.fx_stdev:.2f}, fy {c.fy:.2f} ± {c.fy_stdev:.2f}, "
                         f"cx {c.cx:.2f} ± {c.cx_stdev:.2f}, cy {c.cy:.2f} ± {c.cy_stdev:.2f} px")
            lines.append("  position " + ", ".join(f"{p:.3f} ± {s:.3f}" for p, s in
                                                 zip(c.position_mm, c.position_stdev_mm, strict=True)) + " mm")
            lines.append(f"  projection uncertainty: image median {c.uncertainty_image_px['median']:.3f}, "
                         f"max {c.uncertainty_image_px['max']:.3f} px; tracking volume median "
                         f"{c.uncertainty_volume_px['median']:.3f}, max {c.uncertainty_volume_px['max']:.3f} px")
        for t in self.triangulation:
            lines.append(f"triangulation at the eye centre, cameras {t['cameras'][0]}+{t['cameras'][1]}: calibration "
                         f"in-plane {t['calibration_inplane_mm']:.4f} mm, depth {t['calibration_depth_mm']:.4f} mm; "
                         f"observation ({TRACKING_CENTROID_PX} px) in-plane {t['observation_inplane_mm']:.4f} mm, "
                         f"depth {t['observation_depth_mm']:.4f} mm")
        if self.registration:
            r = self.registration
            lines.append(f"registration: gimbal centre fitted from {r['frames']} frames, sphere residual "
                         f"{r['rms_mm']:.4f} mm RMS, LED radii {', '.join(f'{x:.3f}' for x in r['radii_mm'])} mm")
        if self.rejected:
            lines.append(f"{len(self.rejected)} views or corners left out:")
            lines += [f"  {r['path']} (camera {r['camera']}): {r['reason']}" for r in self.rejected]
        return "\n".join(lines)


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


def volume_centre(models: list) -> np.ndarray:
    """The point (3,) nearest, in least squares, to every camera's optical axis: where the cameras look (mm)."""
    import mrcal

    A, b = np.zeros((3, 3)), np.zeros(3)
    for m in models:
        rt_ref_cam = mrcal.invert_rt(m.rt_cam_ref())
        c = rt_ref_cam[3:]
        d = mrcal.R_from_r(rt_ref_cam[:3])[:, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    return np.linalg.solve(A, b)


def _uncertainty_grid(model, distance_mm: float, n: tuple[int, int] = (24, 19)) -> tuple[np.ndarray, np.ndarray]:
    import mrcal

    w, h = (int(x) for x in model.imagersize())
    u = np.linspace(0, w - 1, n[0])
    v = np.linspace(0, h - 1, n[1])
    q = np.stack(np.meshgrid(u, v), axis=-1)
    p = mrcal.unproject(q, *model.intrinsics(), normalize=True) * distance_mm
    return q, mrcal.projection_uncertainty(p, model=model, what="worstdirection-stdev")


def _volume_points(centre: np.ndarray, side_mm: float = VOLUME_SIDE_MM, n: int = 5) -> np.ndarray:
    g = np.linspace(-side_mm / 2, side_mm / 2, n)
    return centre + np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


def make_report(cal: Calibration, eye_center_ref_mm: np.ndarray | None = None, out_dir: Path | None = None,
                registration: dict | None = None, output_models: list | None = None, frame: str = "camera 0",
                command: str | None = None) -> Report:
    """Compute the report of a calibration, and write its plots into ``out_dir`` (if given).

    Args:
        cal: the calibration (models in camera 0's frame, with their optimisation inputs).
        eye_center_ref_mm: the eye centre in camera 0's frame (3,), mm; None: where the optical axes meet (one
            camera: the mean board position).
        out_dir: where the PNG plots go; None: no plots.
        registration: the registration's figures to include (see :mod:`calibration.registration`).
        output_models: the models as written (for the positions reported); default ``cal.models``.
        frame: the name of the output models' reference frame.
        command: the command line that made this.
    """
    import mrcal

    models = cal.models
    if eye_center_ref_mm is not None:
        centre = np.asarray(eye_center_ref_mm, float)
    elif len(models) > 1:
        centre = volume_centre(models)
    else:  # one camera: where its boards were
        rt = cal.optimization_inputs["rt_ref_frame"]
        centre = np.mean(mrcal.transform_point_rt(rt, cal.board.points_mm().reshape(-1, 3).mean(axis=0)), axis=0)
    sigma = cal.observed_pixel_uncertainty_px
    V = parameter_covariance(cal.optimization_inputs, sigma)
    out_models = output_models or models
    cams_of_obs = cal.optimization_inputs["indices_frame_camintrinsics_camextrinsics"][:, 1]
    cameras, plots = [], []
    for c, m in enumerate(models):
        i0 = mrcal.state_index_intrinsics(c, **cal.optimization_inputs)
        sd = np.sqrt(np.diag(V)[i0:i0 + 4]) if i0 is not None else np.full(4, np.nan)
        P = camera_position_covariance(cal.optimization_inputs, V, c)
        rt_ref_cam_out = mrcal.invert_rt(out_models[c].rt_cam_ref())
        # Rotate the position covariance into the output frame (same rotation as ref -> out for every camera).
        R_out_ref = mrcal.R_from_r(rt_ref_cam_out[:3]) @ mrcal.R_from_r(m.rt_cam_ref()[:3])
        P = R_out_ref @ P @ R_out_ref.T
        p_cam_centre = mrcal.transform_point_rt(m.rt_cam_ref(), centre)
        distance = float(np.linalg.norm(p_cam_centre))
        q_grid, unc = _uncertainty_grid(m, distance)
        p_vol = mrcal.transform_point_rt(m.rt_cam_ref(), _volume_points(centre))
        unc_vol = mrcal.projection_uncertainty(p_vol, model=m, what="worstdirection-stdev")
        intr = m.intrinsics()[1]
        cameras.append(CameraReport(
            rms_px=cal.rms_px[c], worst_px=cal.worst_px[c], worst_view=cal.worst_view[c],
            views=int(np.sum(cams_of_obs == c)), fx=float(intr[0]), fy=float(intr[1]), cx=float(intr[2]),
            cy=float(intr[3]), fx_stdev=float(sd[0]), fy_stdev=float(sd[1]), cx_stdev=float(sd[2]),
            cy_stdev=float(sd[3]), position_mm=[float(x) for x in rt_ref_cam_out[3:]],
            position_stdev_mm=[float(x) for x in np.sqrt(np.diag(P))],
            uncertainty_image_px={"median": float(np.median(unc)), "max": float(np.max(unc)),
                                  "distance_mm": distance},
            uncertainty_volume_px={"median": float(np.median(unc_vol)), "max": float(np.max(unc_vol))}))
        if out_dir is not None:
            plots.append(str(_plot_residuals(cal, c, Path(out_dir) / f"residuals-{c}.png")))
            plots.append(str(_plot_uncertainty(m, q_grid, unc, Path(out_dir) / f"uncertainty-{c}.png", distance)))
    triangulation = triangulation_uncertainty(models, centre)
    rejected = [asdict(r) for r in cal.rejected]
    return Report(lensmodel=cal.lensmodel, board=cal.board.describe(), cameras=cameras, rejected=rejected,
                  n_outliers=cal.n_outliers, observed_pixel_uncertainty_px=sigma, stages=cal.stages,
                  solve_s=cal.solve_s, eye_center_mm=[float(x) for x in centre], frame=frame,
                  triangulation=triangulation, registration=registration, plots=plots, command=command)


def triangulation_uncertainty(models: list, p_ref_mm: np.ndarray,
                              centroid_px: float = TRACKING_CENTROID_PX) -> list[dict]:
    """Standard deviation (mm) of a point at ``p_ref_mm`` (camera 0's frame) triangulated by each camera pair.

    ``calibration_*``: from the calibration's own uncertainty (mrcal.triangulate with the solve's residuals as the
    corner noise); ``observation_*``: from ``centroid_px`` of centroid noise at tracking time. ``inplane`` is the
    RMS over the two directions across the pair's mean viewing direction, ``depth`` the one along it.
    """
    import mrcal

    out = []
    for i, j in combinations(range(len(models)), 2):
        mi, mj = models[i], models[j]
        q = np.array([mrcal.project(mrcal.transform_point_rt(m.rt_cam_ref(), p_ref_mm), *m.intrinsics())
                      for m in (mi, mj)])
        _, v_cal, v_obs, _ = mrcal.triangulate(q, (mi, mj), q_calibration_stdev=-1, q_observation_stdev=centroid_px,
                                               stabilize_coords=True)
        # Covariances are in camera i's frame; the viewing direction is the mean of the two optical axes there.
        R_i_ref = mrcal.R_from_r(mi.rt_cam_ref()[:3])
        R_j_ref = mrcal.R_from_r(mj.rt_cam_ref()[:3])
        axis = R_i_ref @ (R_i_ref[2] + R_j_ref[2])
        axis /= np.linalg.norm(axis)
        row: dict = {"cameras": [i, j]}
        for name, Vp in (("calibration", v_cal), ("observation", v_obs)):
            Vp = np.asarray(Vp).reshape(3, 3)
            depth = float(axis @ Vp @ axis)
            inplane = float(np.trace(Vp) - depth) / 2.0
            row[f"{name}_depth_mm"] = float(np.sqrt(max(depth, 0.0)))
            row[f"{name}_inplane_mm"] = float(np.sqrt(max(inplane, 0.0)))
        out.append(row)
    return out


def write_report(report: Report, out_dir: Path) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.txt`` into ``out_dir``."""
    out_dir = Path(out_dir)
    js = out_dir / "report.json"
    js.write_text(json.dumps(report.to_json(), indent=1) + "\n")
    txt = out_dir / "report.txt"
    head = f"# made by: {report.command}\n" if report.command else ""
    txt.write_text(head + report.to_text() + "\n")
    return js, txt


def _canvas(model, width: int = 800) -> tuple[np.ndarray, float]:
    w, h = (int(x) for x in model.imagersize())
    s = width / w
    return np.full((int(round(h * s)) + 40, width, 3), 255, np.uint8), s


def _plot_residuals(cal: Calibration, camera: int, path: Path, gain: float = 100.0) -> Path:
    """Residual vectors of every inlier corner of camera ``camera``, magnified ``gain`` times, coloured by size."""
    import cv2

    model = cal.models[camera]
    img, s = _canvas(model)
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
        a = (int(round(x * s)), int(round(y * s)) + 40)
        b = (int(round((x + gain * dx) * s)), int(round((y + gain * dy) * s)) + 40)
        cv2.line(img, a, b, tuple(int(k) for k in col), 1, cv2.LINE_AA)
    w, h = (int(x) for x in model.imagersize())
    cv2.rectangle(img, (0, 40), (int(w * s) - 1, img.shape[0] - 1), (0, 0, 0), 1)
    cv2.putText(img, f"camera {camera}: residuals x{gain:g}, RMS {cal.rms_px[camera]:.3f} px, "
                     f"worst {cal.worst_px[camera]:.2f} px", (8, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.imwrite(str(path), img)
    return path


def _plot_uncertainty(model, q: np.ndarray, unc: np.ndarray, path: Path, distance_mm: float) -> Path:
    """mrcal's projection uncertainty (worst direction, px) over the image, as a colour map with its range."""
    import cv2

    img, s = _canvas(model)
    h, w = img.shape[0] - 40, img.shape[1]
    lo, hi = float(unc.min()), float(unc.max())
    norm = np.clip((unc - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
    heat = cv2.applyColorMap(cv2.resize(norm, (w, h), interpolation=cv2.INTER_CUBIC), cv2.COLORMAP_VIRIDIS)
    img[40:] = heat
    for (x, y), val in zip(q.reshape(-1, 2)[::37], unc.ravel()[::37], strict=True):
        cv2.putText(img, f"{val:.3f}", (int(x * s), int(y * s) + 40), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(img, f"projection uncertainty at {distance_mm:.0f} mm: {lo:.3f} .. {hi:.3f} px (worst direction)",
                (8, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)
    return path
