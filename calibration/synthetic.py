"""A synthetic calibration set from the virtual rig: board poses, their exact corners and rendered images.

The board is held where the eye sits (the cameras all look there), tilted and moved between views as one would by
hand. For each view and camera we know the truth: the corners' exact projections through the rig's own camera
models. Images are rendered through the same models: every pixel's ray (mrcal unprojection of the pixel centre) is
intersected with the board plane and the checker pattern is integrated over the pixel's footprint (a box filter,
separable in the board's axes), then blurred slightly (optics) and given sensor noise. A test can therefore compare
a calibration with the truth, and the corner detector with the exact projections.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.boards import Board, Detection, DetectionSet
from mechanical.rig import Rig

# The default board of the rig's synthetic set: 11x8 inner corners of 2.5 mm, about 25 x 18 mm, half the field of a
# camera 110 mm away.
DEFAULT_BOARD = Board(width_n=11, height_n=8, spacing_mm=2.5)
# Intensities (8-bit counts) of black squares, white squares and paper, and of what lies behind the board.
BLACK, WHITE, BACKGROUND = 35.0, 215.0, 110.0
# The most oblique view of the board the chessboard detector is sure to find in a rendered image, degrees between the
# board's normal and the line of sight: of 360 views rendered without a limit (seeds 0-11), findChessboardCornersSB
# missed 23, all seen at 67.8 degrees or more, and none of the 312 seen at 65 or less. (--demo's limit.)
DETECTED_VIEW_ANGLE_DEG = 65.0


@dataclass
class SyntheticSet:
    """Board views seen by the rig's cameras, with the truth.

    Attributes:
        rig: the rig whose camera models are the truth (``rt_cam_ref`` = ``rt_cam_rig``, mm).
        board: the board.
        rt_rig_frame: (F, 6) board poses in the rig frame (mrcal rt, mm).
        q_true: (F, C, height_n, width_n, 2) exact corner projections, px.
        in_view: (F, C) bool: every corner of view f lies inside camera c's image (10 px margin) on the board's
            printed side.
    """

    rig: Rig
    board: Board
    rt_rig_frame: np.ndarray
    q_true: np.ndarray
    in_view: np.ndarray

    @property
    def n_views(self) -> int:
        return len(self.rt_rig_frame)

    def image_name(self, frame: int, camera: int) -> str:
        """The relative path of view ``frame`` of camera ``camera`` (``cam<c>/frame<fff>.png``)."""
        return f"cam{camera}/frame{frame:03d}.png"

    def detections(self, noise_px: float, seed: int = 0) -> DetectionSet:
        """The exact corners plus Gaussian noise (``noise_px`` per axis), as if detected; views partly out of the
        image are listed as not found, as a chessboard detector would."""
        rng = np.random.default_rng(seed)
        out = DetectionSet(self.board)
        F, C = self.in_view.shape
        for c in range(C):
            size = self.rig.cameras[c].imagersize
            for f in range(F):
                name = self.image_name(f, c)
                if not self.in_view[f, c]:
                    out.detections.append(Detection(name, c, f, size, None, "board not found"))
                    continue
                q = self.q_true[f, c] + rng.normal(0.0, noise_px, self.q_true[f, c].shape)
                obs = np.concatenate([q, np.ones(q.shape[:2] + (1,))], axis=-1)
                out.detections.append(Detection(name, c, f, size, obs))
        return out

    def render(self, frame: int, camera: int, noise_counts: float = 2.0, blur_px: float = 0.6,
               seed: int = 0) -> np.ndarray:
        """The image (H, W) uint8 camera ``camera`` takes of view ``frame``."""
        import cv2
        import mrcal

        model = self.rig.cameras[camera].model
        rays = _pixel_rays(model)
        rt_cam_frame = mrcal.compose_rt(model.rt_cam_ref(), self.rt_rig_frame[frame])
        rt_frame_cam = mrcal.invert_rt(rt_cam_frame)
        R = mrcal.R_from_r(rt_frame_cam[:3])
        o = rt_frame_cam[3:]
        d = rays @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[..., 2]
        hit = t > 0
        s = self.board.spacing_mm
        u = np.where(hit, (o[0] + t * d[..., 0]) / s, -1e3)
        w = np.where(hit, (o[1] + t * d[..., 1]) / s, -1e3)
        # Footprint of a pixel in squares: the board coordinates' change per pixel step, both image axes.
        au = 0.5 * (np.abs(np.gradient(u, axis=0)) + np.abs(np.gradient(u, axis=1))) + 1e-6
        aw = 0.5 * (np.abs(np.gradient(w, axis=0)) + np.abs(np.gradient(w, axis=1))) + 1e-6
        au, aw = np.minimum(au, 4.0), np.minimum(aw, 4.0)
        checker = -_box_square_wave(u, au) * _box_square_wave(w, aw)  # +1: black; square (-1, -1) is white
        Wn, Hn = self.board.width_n, self.board.height_n
        inside = _box_interval(u, au, -1.0, Wn) * _box_interval(w, aw, -1.0, Hn)
        paper = _box_interval(u, au, -2.0, Wn + 1.0) * _box_interval(w, aw, -2.0, Hn + 1.0)
        ink = inside * (0.5 + 0.5 * checker)
        value = BACKGROUND + paper * (WHITE - BACKGROUND) - ink * (WHITE - BLACK)
        value = value.astype(np.float32)
        if blur_px > 0:
            value = cv2.GaussianBlur(value, (0, 0), blur_px)
        rng = np.random.default_rng([seed, frame, camera])
        value += rng.normal(0.0, noise_counts, value.shape).astype(np.float32)
        return np.clip(np.rint(value), 0, 255).astype(np.uint8)

    def write_images(self, directory: str | Path, noise_counts: float = 2.0, seed: int = 0,
                     progress=None) -> list[Path]:
        """Render every view of every camera into ``directory/cam<c>/frame<fff>.png``; return the camera folders."""
        import cv2

        directory = Path(directory)
        F, C = self.in_view.shape
        folders = []
        for c in range(C):
            (directory / f"cam{c}").mkdir(parents=True, exist_ok=True)
            folders.append(directory / f"cam{c}")
            for f in range(F):
                cv2.imwrite(str(directory / self.image_name(f, c)), self.render(f, c, noise_counts, seed=seed))
                if progress is not None:
                    progress(c * F + f + 1, C * F)
        return folders


_RAYS: dict[tuple, np.ndarray] = {}


def _pixel_rays(model) -> np.ndarray:
    """Unit rays (H, W, 3) in the camera frame through every pixel centre; cached per model."""
    import mrcal

    lensmodel, intr = model.intrinsics()
    w, h = (int(x) for x in model.imagersize())
    key = (lensmodel, tuple(np.round(intr, 12)), w, h)
    if key not in _RAYS:
        q = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), axis=-1)
        _RAYS[key] = mrcal.unproject(q, lensmodel, intr, normalize=True)
    return _RAYS[key]


def _square_wave_integral(x: np.ndarray) -> np.ndarray:
    """The integral from 0 of the unit square wave (+1 on [0, 1), -1 on [1, 2), period 2): a triangle wave."""
    return 1.0 - np.abs(np.mod(x, 2.0) - 1.0)


def _box_square_wave(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The unit square wave (+1 where floor(x) is even) averaged over [x - a, x + a]; the product of two is the
    box-filtered checker, +1 on squares whose indices have the same parity (square (-1, -1), the first, is black)."""
    return (_square_wave_integral(x + a) - _square_wave_integral(x - a)) / (2.0 * a)


def _box_interval(x: np.ndarray, a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The share of [x - a, x + a] inside [lo, hi]."""
    return np.clip((np.minimum(x + a, hi) - np.maximum(x - a, lo)) / (2.0 * a), 0.0, 1.0)


def make_synthetic_set(rig: Rig, n_views: int = 40, board: Board = DEFAULT_BOARD, seed: int = 0,
                       max_tilt_deg: float = 45.0, max_offset_mm: tuple[float, float, float] = (5.0, 5.0, 15.0),
                       all_cameras: bool = True, max_view_angle_deg: float = 90.0) -> SyntheticSet:
    """Board views around the eye centre, as a person would hold the board for a calibration.

    Each view: the board's centre within ``max_offset_mm`` (x, y, z, mm) of the eye centre, its printed side down
    (facing the cameras), tilted by up to ``max_tilt_deg`` about a random horizontal axis and turned by up to 20
    degrees about the vertical. A camera sees a view when every corner is in its image and the board faces it within
    ``max_view_angle_deg`` of its line of sight (a set to render for the detector, as ``--demo``'s, takes
    ``DETECTED_VIEW_ANGLE_DEG``: a board seen more obliquely is not always found).

    Args:
        rig: the rig; its camera models are the truth.
        n_views: how many views to keep.
        board: the board.
        seed: seeds the poses.
        max_tilt_deg: largest tilt from horizontal, degrees.
        max_offset_mm: largest offset of the board's centre from the eye centre per rig axis, mm.
        all_cameras: keep only views that every camera sees entirely (else views that at least two cameras see).
        max_view_angle_deg: the largest angle between the board's normal and a camera's line of sight to the board's
            centre, degrees, for the camera to see the view (90: any view of the printed side;
            ``DETECTED_VIEW_ANGLE_DEG``: only views the detector finds in the rendered images).
    """
    import mrcal
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    pts = board.points_mm()
    centre = pts.reshape(-1, 3).mean(axis=0)
    models = [c.model for c in rig.cameras]
    C = len(models)
    rts, qs, views = [], [], []
    tries = 0
    while len(rts) < n_views:
        tries += 1
        if tries > 200 * n_views:
            raise RuntimeError(f"could only place {len(rts)} of {n_views} board views in the cameras' fields")
        axis_az = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(max_tilt_deg) * np.sqrt(rng.uniform(0, 1))
        R = (Rotation.from_rotvec(tilt * np.array([np.cos(axis_az), np.sin(axis_az), 0.0]))
             * Rotation.from_rotvec([0.0, 0.0, np.radians(rng.uniform(-20, 20))])).as_matrix()
        p_c = rig.eye_center_mm + rng.uniform(-1, 1, 3) * np.asarray(max_offset_mm)
        t = p_c - R @ centre
        rt_rig_frame = np.concatenate([mrcal.r_from_R(R), t])
        q = np.zeros((C,) + pts.shape[:2] + (2,))
        ok = np.zeros(C, dtype=bool)
        for c, m in enumerate(models):
            rt_cam_frame = mrcal.compose_rt(m.rt_cam_ref(), rt_rig_frame)
            p_cam = mrcal.transform_point_rt(rt_cam_frame, pts)
            q[c] = mrcal.project(p_cam, *m.intrinsics())
            w, h = (int(x) for x in m.imagersize())
            normal_cam = mrcal.R_from_r(rt_cam_frame[:3])[:, 2]
            sight = p_cam.reshape(-1, 3).mean(axis=0)
            facing = float(normal_cam @ sight) > np.cos(np.radians(max_view_angle_deg)) * np.linalg.norm(sight)
            ok[c] = bool(facing and np.all(p_cam[..., 2] > 0) and np.all(q[c, ..., 0] >= 10)
                         and np.all(q[c, ..., 0] <= w - 11) and np.all(q[c, ..., 1] >= 10)
                         and np.all(q[c, ..., 1] <= h - 11))
        if (all_cameras and not ok.all()) or ok.sum() < 2:
            continue
        rts.append(rt_rig_frame)
        qs.append(q)
        views.append(ok)
    return SyntheticSet(rig=rig, board=board, rt_rig_frame=np.array(rts), q_true=np.array(qs),
                        in_view=np.array(views))


def sweep_maneuver(rig: Rig, rest_s: float = 0.3, seed: int = 0):
    """The registration sweep: the eye at rest, then turned about each gimbal axis both ways, and back to rest.

    Instruments stay in their trocars with their tips still (in the eye frame); no tremor.
    """
    from mechanical.maneuvers import Keyframe, Maneuver, retina_point

    R = rig.eye_radius_mm
    light, tool = retina_point(R, 22.0, 150.0, 5.0), retina_point(R, 22.0, 30.0, 5.0)
    limits = np.degrees(rig.gimbal.limits_rad) * 0.75
    poses = [(0, 0, 0), (limits[0], 0, 0), (-limits[0], 0, 0), (0, limits[1], 0), (0, -limits[1], 0),
             (0, 0, limits[2]), (0, 0, -limits[2]), (limits[0] / 2, limits[1] / 2, 0), (0, 0, 0)]
    kfs = [Keyframe(0.0, np.zeros(3), light, tool, 0.0), Keyframe(rest_s, np.zeros(3), light, tool, 0.0)]
    t = rest_s
    for pose in poses[1:]:
        t += 0.4
        kfs.append(Keyframe(t, np.radians(np.array(pose, float)), light, tool, 0.0))
    return Maneuver("registration sweep", rig.mount["tool"], kfs, tremor=None, seed=seed)


def record_sweep(rig: Rig, path: str | Path, seed: int = 0, camera_hz: float = 250.0, physics_hz: int = 1000,
                 sensor=None) -> tuple[Path, int]:
    """Record the registration sweep of the virtual rig (its true cameras) as an LED stream with the truth.

    Returns:
        (the stream's path, the number of exposures at rest at its start).
    """
    from mechanical.twin import VirtualRig
    from mechanical.virtual_cameras import VirtualCameras
    from tracking.stream import StreamWriter

    maneuver = sweep_maneuver(rig, seed=seed)
    vrig = VirtualRig(rig, maneuver)
    cams = VirtualCameras(rig, sensor, seed=seed)
    every = int(round(physics_hz / camera_hz))
    ticks = int(round(maneuver.duration_s * physics_hz))
    rest = int(0.3 * camera_hz)
    path = Path(path)
    with StreamWriter(path, rig.to_toml(), rig.camera_model_texts(),
                      {"command": "calibration.synthetic.record_sweep", "seed": str(seed)}) as w:
        frame = 0
        for k in range(ticks):
            state = vrig.step(1.0 / physics_hz)
            if (k + 1) % every:
                continue
            t = (k + 1) / physics_hz
            obs = cams.observe(state, frame, t)
            for o in obs:
                w.spots(o.camera, frame, t, o.spots)
            w.truth(frame, t, state.leds, {n: [o.camera for o in obs if o.reason.get(n) == "visible"]
                                           for n in state.leds})
            frame += 1
    return path, rest
