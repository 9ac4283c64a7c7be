"""mrcal's projection uncertainty over a camera's image and over a volume, with where it is unavailable and why.

mrcal propagates the corner noise through the solve to the projection of a point (:func:`mrcal.projection_uncertainty`,
https://mrcal.secretsauce.net/uncertainty.html). It measures the sampling error of the calibration data, and it has
no value, or no meaning, in some places; each cell of the image grid (and each point of a volume) gets a status:

- ``ok``: mrcal's value, where boards were observed.
- ``too few observations``: no board of any view covered the cell (and no corner fell in it): mrcal's number there
  is an extrapolation of the lens model (the corners of the image blow up with a lean model); it is left out of
  the figures, as mrcal-calibrate-cameras leaves such regions out of its valid-intrinsics region.
- ``unprojectable``: the lens model maps no ray to the pixel (:func:`mrcal.unproject` fails, or its ray does not
  project back to the pixel within :data:`ROUND_TRIP_PX`): beyond a splined model's ``fov_x_deg``, or where a
  model folds over at the edge of the data (mrcal's docs: "Uglyness at the edges").
- ``behind the camera``: the ray or point is behind the camera, which the lens model cannot project.
- ``outside the image`` (points only): the point projects outside the imager.
- ``no value from mrcal``: the propagation itself gave no finite number.

Only ``ok`` cells enter the median and maximum; the summary gives the share of each status, so a report says how
much of the image has no uncertainty and why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The statuses of a cell of the image grid; STATUS[0] is the only one with a reported value.
STATUS = ("ok", "too few observations", "unprojectable", "behind the camera", "no value from mrcal")
# The statuses of a point of a volume.
POINT_STATUS = ("ok", "outside the image", "behind the camera", "no value from mrcal")
WHY = {
    "too few observations": "no board was seen there, so mrcal's value would only extrapolate the lens model",
    "unprojectable": "the lens model maps no ray to these pixels (beyond a splined model's fov_x_deg, or where the "
                     "model folds over away from the data)",
    "behind the camera": "the ray is behind the camera, which this lens model cannot project",
    "outside the image": "these points project outside the image",
    "no value from mrcal": "mrcal's uncertainty propagation gave no finite value",
}
# Grid cells across the image (the rows follow the aspect ratio).
GRID_WIDTH = 40
# A pixel whose unprojected ray projects back further than this (px) is unprojectable: mrcal's iterative
# unprojection did not converge there.
ROUND_TRIP_PX = 0.01


@dataclass
class UncertaintyMap:
    """mrcal's projection uncertainty (worst direction) on a grid over one camera's image.

    Attributes:
        q: (ny, nx, 2) pixel of each grid point, px (mrcal.sample_imager: corner to corner).
        stdev_px: (ny, nx) worst-direction standard deviation, px, where mrcal gives a finite value (``ok`` and
            ``too few observations`` cells); NaN elsewhere. Use it with ``status``.
        status: (ny, nx) index into :data:`STATUS`.
        coverage: (ny, nx) how many views' boards cover each grid point.
        distance_mm: the range the grid's rays are evaluated at, mm.
    """

    q: np.ndarray
    stdev_px: np.ndarray
    status: np.ndarray
    coverage: np.ndarray
    distance_mm: float

    @property
    def ok(self) -> np.ndarray:
        """(ny, nx) bool: the cells with a reported value."""
        return self.status == 0

    def summary(self) -> dict:
        """The figures of the report: ``median`` and ``max`` px over the ``ok`` cells (None if there are none),
        ``distance_mm``, ``grid`` [nx, ny], ``available_share`` and, per status other than ok, its ``unavailable``
        share of the image (0..1)."""
        return summarize(self.stdev_px, self.status, STATUS) | {
            "distance_mm": float(self.distance_mm), "grid": [int(self.q.shape[1]), int(self.q.shape[0])]}


def summarize(stdev_px: np.ndarray, status: np.ndarray, labels: tuple[str, ...]) -> dict:
    """Median and max of ``stdev_px`` where ``status == 0``, and the share of every other status (``labels``)."""
    ok = status == 0
    vals = stdev_px[ok]
    n = status.size
    return {"median": float(np.median(vals)) if vals.size else None,
            "max": float(np.max(vals)) if vals.size else None,
            "available_share": float(ok.sum() / n),
            "unavailable": {label: float(np.sum(status == k) / n) for k, label in enumerate(labels) if k}}


def _observations(model) -> list[np.ndarray]:
    """The inlier corners (M, 2) px of each view of this model's camera in its solve."""
    inputs = model.optimization_inputs()
    obs = inputs["observations_board"]
    cams = inputs["indices_frame_camintrinsics_camextrinsics"][:, 1]
    out = []
    for k in np.flatnonzero(cams == model.icam_intrinsics()):
        m = obs[k, ..., 2] > 0
        out.append(obs[k][m][:, :2])
    return out


def board_coverage(model, q: np.ndarray) -> np.ndarray:
    """For each grid point of ``q`` (ny, nx, 2), how many views of the camera's solve observed it: its point lies
    inside the view's board outline (the convex hull of the inlier corners), or one of the view's corners is nearer
    to it than to any other grid point."""
    import cv2

    ny, nx = q.shape[:2]
    W, H = (float(x) for x in model.imagersize())
    pts = q.reshape(-1, 2)
    count = np.zeros(ny * nx, int)
    for corners in _observations(model):
        seen = np.zeros(ny * nx, bool)
        if len(corners) >= 3:
            hull = cv2.convexHull(corners.astype(np.float32)).reshape(-1, 2).astype(float)
            if len(hull) >= 3:
                edges = np.roll(hull, -1, axis=0) - hull
                rel = pts[None, :, :] - hull[:, None, :]
                cross = edges[:, None, 0] * rel[..., 1] - edges[:, None, 1] * rel[..., 0]
                seen |= np.all(cross >= 0, axis=0) | np.all(cross <= 0, axis=0)
        j = np.clip(np.rint(corners[:, 0] / (W - 1) * (nx - 1)).astype(int), 0, nx - 1)
        i = np.clip(np.rint(corners[:, 1] / (H - 1) * (ny - 1)).astype(int), 0, ny - 1)
        seen[i * nx + j] = True
        count += seen
    return count.reshape(ny, nx)


def image_uncertainty(model, distance_mm: float, grid_width: int = GRID_WIDTH) -> UncertaintyMap:
    """mrcal's projection uncertainty over ``model``'s image, with every cell's status (see the module).

    Args:
        model: an ``mrcal.cameramodel`` with its ``optimization_inputs`` (a model of :func:`calibration.calibrate`).
        distance_mm: the range at which each pixel's ray is evaluated, mm (> 0).
        grid_width: grid points across the image.
    """
    import mrcal

    if not np.isfinite(distance_mm) or distance_mm <= 0:
        raise ValueError(f"distance_mm must be a positive number, got {distance_mm}")
    W, H = (int(x) for x in model.imagersize())
    nx = int(grid_width)
    ny = max(2, int(round(H / W * nx)))
    q = mrcal.sample_imager(nx, ny, W, H)
    lensmodel, intrinsics = model.intrinsics()
    meta = mrcal.lensmodel_metadata_and_config(lensmodel)
    v = mrcal.unproject(q, lensmodel, intrinsics, normalize=True)
    finite = np.all(np.isfinite(v), axis=-1)
    q_back = np.full_like(q, np.inf)
    q_back[finite] = mrcal.project(v[finite], lensmodel, intrinsics)
    err = np.linalg.norm(np.where(np.isfinite(q_back), q_back - q, np.inf), axis=-1)
    status = np.zeros((ny, nx), np.int8)
    status[~(err <= ROUND_TRIP_PX)] = STATUS.index("unprojectable")
    behind = (status == 0) & (v[..., 2] <= 0) & (not meta["can_project_behind_camera"])
    status[behind] = STATUS.index("behind the camera")
    stdev = np.full((ny, nx), np.nan)
    todo = status == 0
    if todo.any():
        stdev[todo] = mrcal.projection_uncertainty(v[todo] * distance_mm, model=model, what="worstdirection-stdev")
    status[todo & ~np.isfinite(stdev)] = STATUS.index("no value from mrcal")
    coverage = board_coverage(model, q)
    status[(status == 0) & (coverage == 0)] = STATUS.index("too few observations")
    return UncertaintyMap(q=q, stdev_px=stdev, status=status, coverage=coverage, distance_mm=float(distance_mm))


def point_uncertainty(model, p_cam_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mrcal's projection uncertainty (worst direction, px) of points (N, 3) in the camera's frame, mm.

    Returns:
        (stdev_px (N,), status (N,)): status indexes :data:`POINT_STATUS`; stdev_px is NaN where it is not ok.
    """
    import mrcal

    p = np.asarray(p_cam_mm, float).reshape(-1, 3)
    lensmodel, intrinsics = model.intrinsics()
    meta = mrcal.lensmodel_metadata_and_config(lensmodel)
    W, H = (float(x) for x in model.imagersize())
    status = np.zeros(len(p), np.int8)
    behind = ~(p[:, 2] > 0) & (not meta["can_project_behind_camera"])
    status[behind] = POINT_STATUS.index("behind the camera")
    front = status == 0
    qp = np.full((len(p), 2), np.inf)
    if front.any():
        qp[front] = mrcal.project(p[front], lensmodel, intrinsics)
    inside = np.all(np.isfinite(qp), axis=-1) & (qp[:, 0] >= 0) & (qp[:, 0] <= W - 1) & (qp[:, 1] >= 0) \
        & (qp[:, 1] <= H - 1)
    status[front & ~inside] = POINT_STATUS.index("outside the image")
    stdev = np.full(len(p), np.nan)
    todo = status == 0
    if todo.any():
        stdev[todo] = mrcal.projection_uncertainty(p[todo], model=model, what="worstdirection-stdev")
    status[todo & ~np.isfinite(stdev)] = POINT_STATUS.index("no value from mrcal")
    return stdev, status
