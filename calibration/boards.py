"""Calibration boards: their geometry, finding their corners in images, and mrcal's ``corners.vnl`` cache.

A board is a chessboard (found with OpenCV's ``findChessboardCornersSB``) or a ChArUco board (``CharucoDetector``,
which also finds a board that is only partly in view). Corners are refined to sub-pixel accuracy with
``cornerSubPix`` in a window scaled to the squares' size in the image, and each corner gets a weight (mrcal's
``observations[..., 2]``: 1 for a corner as sharp as the view's typical one, lower for a low-contrast corner, -1 for
a corner not seen). Pixel coordinates follow mrcal and OpenCV: the centre of the top-left pixel is (0, 0).

Corners are indexed as mrcal indexes its calibration object: ``(height_n, width_n)``, row ``j`` and column ``i`` at
``(i * spacing, j * spacing, 0)`` mm in the board frame (:func:`mrcal.ref_calibration_object`).
"""

from __future__ import annotations

import glob as globlib
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from mechanical.textfile import read_text_file

BOARD_KINDS = ("chessboard", "charuco")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
# A view of a ChArUco board with fewer than this share of its corners is skipped: too few to pin the board's pose.
MIN_CORNER_SHARE = 0.5
# A corner whose contrast is below this share of the view's median is kept, with its weight floored here.
MIN_WEIGHT = 0.2
# cornerSubPix moving a corner further than this (px) from the detector's estimate means it locked onto something
# else (a neighbouring edge, a marker); the detector's estimate is kept instead.
MAX_REFINE_SHIFT_PX = 1.0
# The side of a square (and of a ChArUco marker) a real board can have, mm: a board printed for a microscope to one
# on a wall. Beyond it the solve's numbers leave floating point's comfortable range (OpenCV and mrcal fail there).
SPACING_RANGE_MM = (0.1, 1000.0)


class BoardError(CalibrationError):
    """A board description, image or corners file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class Board:
    """A planar calibration board.

    Attributes:
        width_n: inner corners across the board (mrcal's ``object_width_n``).
        height_n: inner corners down the board (``object_height_n``).
        spacing_mm: the side of a square, mm.
        kind: ``chessboard`` or ``charuco``.
        marker_mm: ChArUco only: the side of an ArUco marker, mm.
        dictionary: ChArUco only: the OpenCV ArUco dictionary name (``DICT_4X4_50``, ...).
    """

    width_n: int
    height_n: int
    spacing_mm: float
    kind: str = "chessboard"
    marker_mm: float | None = None
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise BoardError(f"board kind {self.kind!r}: must be one of {', '.join(BOARD_KINDS)}")
        if self.width_n < 2 or self.height_n < 2:
            raise BoardError(f"board {self.width_n}x{self.height_n}: needs at least 2x2 inner corners")
        lo, hi = SPACING_RANGE_MM
        if not (np.isfinite(self.spacing_mm) and lo <= self.spacing_mm <= hi):
            raise BoardError(f"board spacing {self.spacing_mm:g} mm: must be in [{lo:g}, {hi:g}] mm")
        if self.kind == "charuco" and not (self.marker_mm and lo <= self.marker_mm < self.spacing_mm):
            raise BoardError(f"charuco board: marker size {self.marker_mm} mm must be at least {lo:g} mm and smaller "
                             f"than the square size {self.spacing_mm} mm")

    @property
    def n_corners(self) -> int:
        """Number of inner corners."""
        return self.width_n * self.height_n

    def points_mm(self) -> np.ndarray:
        """The corners in the board frame, (height_n, width_n, 3) mm (mrcal's calibration object)."""
        j, i = np.mgrid[0:self.height_n, 0:self.width_n]
        return np.stack([i * self.spacing_mm, j * self.spacing_mm, np.zeros_like(i, dtype=float)], axis=-1)

    def describe(self) -> str:
        """One line: kind, corners, square size."""
        extra = f", markers {self.marker_mm} mm {self.dictionary}" if self.kind == "charuco" else ""
        return f"{self.kind} {self.width_n}x{self.height_n} inner corners, {self.spacing_mm} mm squares{extra}"

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of this board (ChArUco only), in mm."""
        import cv2

        if self.kind != "charuco":
            raise BoardError("not a charuco board")
        name = self.dictionary if self.dictionary.startswith("DICT_") else f"DICT_{self.dictionary}"
        if not hasattr(cv2.aruco, name):
            raise BoardError(f"charuco board: unknown ArUco dictionary {self.dictionary!r}")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        return cv2.aruco.CharucoBoard((self.width_n + 1, self.height_n + 1), float(self.spacing_mm),
                                      float(self.marker_mm), dictionary)


def load_board(path: str | Path) -> Board:
    """Read a board from TOML: ``[board] kind, width_n, height_n, spacing_mm`` (and ``marker_mm, dictionary``).

    Raises:
        BoardError: a missing file, key or wrong type, naming the file and key.
    """
    path = Path(path)
    text = read_text_file(path, BoardError, "board file")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BoardError(f"{path}: not valid TOML: {e}") from e
    t = doc.get("board", doc)
    known = {"kind", "width_n", "height_n", "spacing_mm", "marker_mm", "dictionary"}
    unknown = sorted(set(t) - known)
    if unknown:
        raise BoardError(f"{path}: [board] {unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    for key, typ in (("width_n", int), ("height_n", int), ("spacing_mm", (int, float))):
        if key not in t:
            raise BoardError(f"{path}: [board] {key}: missing key")
        if isinstance(t[key], bool) or not isinstance(t[key], typ):
            raise BoardError(f"{path}: [board] {key} = {t[key]!r}: expected a number")
    try:
        return Board(width_n=t["width_n"], height_n=t["height_n"], spacing_mm=float(t["spacing_mm"]),
                     kind=str(t.get("kind", "chessboard")),
                     marker_mm=float(t["marker_mm"]) if "marker_mm" in t else None,
                     dictionary=str(t.get("dictionary", "DICT_4X4_50")))
    except BoardError as e:
        raise BoardError(f"{path}: {e}") from e


@dataclass
class Detection:
    """The corners found in one image.

    Attributes:
        path: the image, as named in ``corners.vnl``.
        camera: camera index.
        frame: the synchronised capture this image belongs to (the same across cameras).
        imagersize: (width, height) px, or None when the image could not be read.
        observations: (height_n, width_n, 3) x, y px and weight (-1 where the corner was not seen), or None when the
            board was not found.
        reason: ``ok``, or why the view is skipped (``board not found``, ``partly seen: ...``, ``truncated JPEG: ...``,
            ``not a readable image``).
    """

    path: str
    camera: int
    frame: int
    imagersize: tuple[int, int] | None
    observations: np.ndarray | None
    reason: str = "ok"

    @property
    def usable(self) -> bool:
        """Whether this view goes into the solve."""
        return self.observations is not None and self.reason == "ok"


@dataclass
class DetectionSet:
    """Every image of a calibration, per camera, with what was found in it."""

    board: Board
    detections: list[Detection] = field(default_factory=list)

    @property
    def n_cameras(self) -> int:
        return 1 + max((d.camera for d in self.detections), default=-1)

    def usable(self) -> list[Detection]:
        """The views that go into the solve, sorted by (frame, camera) as mrcal wants them."""
        return sorted((d for d in self.detections if d.usable), key=lambda d: (d.frame, d.camera))

    def skipped(self) -> list[Detection]:
        """The views left out, with their reasons."""
        return [d for d in self.detections if not d.usable]


def frame_number(path: str | Path) -> int:
    """The capture number of an image: the last run of digits in its file name (``left07.jpg`` -> 7).

    Raises:
        BoardError: the name has no digits.
    """
    digits = re.findall(r"\d+", Path(path).stem)
    if not digits:
        raise BoardError(f"{path}: no frame number in the file name (synchronised images are matched by the digits "
                         "in their names, e.g. cam0/frame012.png)")
    return int(digits[-1])


def images_of(source: str | Path) -> list[Path]:
    """The images of one camera: every image file in a folder, or the files a glob pattern matches, sorted.

    Raises:
        BoardError: no such folder (a name without wildcards that does not exist), or no image in it or matching.
    """
    source = str(source)
    p = Path(source)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    elif not globlib.has_magic(source) and not p.exists():
        raise BoardError(f"{source}: no such folder (expected a folder of images or a quoted glob such as "
                         "'cam0/*.png')")
    else:
        files = sorted(Path(f) for f in globlib.glob(source) if Path(f).suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise BoardError(f"{source}: no images (expected a folder of images or a glob such as 'cam0/*.png')")
    return files


def detect_corners(image: np.ndarray, board: Board) -> tuple[np.ndarray | None, str]:
    """Find the board's corners in one image.

    Args:
        image: (H, W) or (H, W, 3) uint8 or uint16 image.
        board: the board.

    Returns:
        (observations, reason): observations (height_n, width_n, 3) [x px, y px, weight] with weight -1 for a corner
        not seen, or None; reason ``ok`` or why the view is not usable.
    """
    import cv2

    gray = _gray8(image)
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCornersSB(gray, (board.width_n, board.height_n),
                                                  flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok or corners is None:
            return None, "board not found"
        q = corners.reshape(board.height_n, board.width_n, 2).astype(float)
        seen = np.ones((board.height_n, board.width_n), dtype=bool)
    else:
        detector = cv2.aruco.CharucoDetector(board.charuco_board())
        corners, ids, _, _ = detector.detectBoard(gray)
        if corners is None or ids is None or len(ids) == 0:
            return None, "board not found"
        q = np.full((board.n_corners, 2), np.nan)
        q[ids.ravel()] = corners.reshape(-1, 2)
        q = q.reshape(board.height_n, board.width_n, 2)
        seen = np.isfinite(q[..., 0])
        n = int(seen.sum())
        if n < MIN_CORNER_SHARE * board.n_corners:
            return None, (f"partly seen: {n} of {board.n_corners} corners (fewer than "
                          f"{MIN_CORNER_SHARE:.0%})")
    q = _refine(gray, q, seen)
    weight = np.where(seen, _contrast_weights(gray, q, seen), -1.0)
    return np.concatenate([np.where(seen[..., None], q, -1.0), weight[..., None]], axis=-1), "ok"


def _gray8(image: np.ndarray) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        hi = float(np.percentile(image, 99.9)) or 1.0
        image = np.clip(image.astype(np.float32) * (255.0 / hi), 0, 255).astype(np.uint8)
    return image


def _square_px(q: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Per corner, the shortest distance (px) to a seen neighbour along the grid; a scale for refinement windows."""
    d = np.full(q.shape[:2], np.inf)
    for axis in (0, 1):
        diff = np.linalg.norm(np.diff(q, axis=axis), axis=-1)
        both = np.logical_and(np.take(seen, range(q.shape[axis] - 1), axis=axis),
                              np.take(seen, range(1, q.shape[axis]), axis=axis))
        diff = np.where(both, diff, np.inf)
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        d[tuple(lo)] = np.minimum(d[tuple(lo)], diff)
        d[tuple(hi)] = np.minimum(d[tuple(hi)], diff)
    return d


def _refine(gray: np.ndarray, q: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """cornerSubPix with a window about 0.3 squares across, per group of corners of similar size in the image."""
    import cv2

    side = _square_px(q, seen)
    finite = np.isfinite(side) & seen
    half = np.where(finite, np.clip(np.round(0.3 * side), 2, 12), 0).astype(int)
    out = q.copy()
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    for w in np.unique(half[finite]):
        m = finite & (half == w)
        pts = q[m].astype(np.float32).reshape(-1, 1, 2)
        refined = cv2.cornerSubPix(gray, pts.copy(), (int(w), int(w)), (-1, -1), criteria).reshape(-1, 2)
        shift = np.linalg.norm(refined - q[m], axis=-1)
        out[m] = np.where((shift <= MAX_REFINE_SHIFT_PX)[:, None], refined, q[m])
    return out


def _contrast_weights(gray: np.ndarray, q: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Weight per corner: the intensity range (5th to 95th percentile) in a window about it, over the view's median.

    A corner in shadow, glare or blur is located less precisely; mrcal treats a weight w as noise 1/w times the
    nominal. Clipped to [MIN_WEIGHT, 1].
    """
    side = _square_px(q, seen)
    h, w = gray.shape
    contrast = np.full(q.shape[:2], np.nan)
    for j, i in zip(*np.nonzero(seen), strict=True):
        r = int(np.clip(0.35 * side[j, i], 2, 12)) if np.isfinite(side[j, i]) else 4
        x, y = int(round(q[j, i, 0])), int(round(q[j, i, 1]))
        patch = gray[max(y - r, 0):min(y + r + 1, h), max(x - r, 0):min(x + r + 1, w)]
        if patch.size:
            lo, hi = np.percentile(patch, (5, 95))
            contrast[j, i] = hi - lo
    ref = np.nanmedian(contrast[seen]) if np.any(np.isfinite(contrast[seen])) else np.nan
    if not np.isfinite(ref) or ref <= 0:
        return np.ones(q.shape[:2])
    return np.clip(np.nan_to_num(contrast / ref, nan=MIN_WEIGHT), MIN_WEIGHT, 1.0)


class ImageError(BoardError):
    """An image file that cannot be used; ``reason`` says why in a few words (``truncated JPEG: ...``)."""

    def __init__(self, path: str | Path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.reason = reason


def jpeg_defect(data: bytes) -> str | None:
    """Why a JPEG stream is broken, or None when its markers run to the end-of-image marker (FF D9).

    OpenCV decodes a truncated JPEG into an image (libjpeg fills the missing rows with grey and only warns on stderr,
    "Premature end of JPEG file"), so the end is checked here: the segments are walked by their lengths, and each
    scan's entropy-coded data (where FF is always followed by 00 or a restart marker D0-D7) to the marker after it.
    Bytes that are not a JPEG (no FF D8 start) are not judged: None.
    """
    if data[:2] != b"\xff\xd8":
        return None
    n, i = len(data), 2
    while True:
        while i < n and data[i] == 0xFF and i + 1 < n and data[i + 1] == 0xFF:
            i += 1  # fill bytes before a marker
        if i + 1 >= n:
            return "truncated JPEG: it ends before its end-of-image marker"
        if data[i] != 0xFF:
            return f"corrupt JPEG: no marker at byte {i}"
        marker = data[i + 1]
        if marker == 0xD9:
            return None
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            i += 2
            continue
        if i + 4 > n:
            return "truncated JPEG: it ends before its end-of-image marker"
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
        if marker == 0xDA:  # a scan: its entropy-coded data runs to the next marker that is not FF 00 or a restart
            while True:
                i = data.find(b"\xff", i)
                if i < 0 or i + 1 >= n:
                    return "truncated JPEG: it ends before its end-of-image marker"
                if data[i + 1] == 0x00 or 0xD0 <= data[i + 1] <= 0xD7:
                    i += 2
                    continue
                break


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as it is stored (8 or 16 bit, gray or colour).

    Raises:
        ImageError: the file cannot be read, is empty, is a truncated or corrupt JPEG, or is not an image.
    """
    import cv2

    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ImageError(path, f"cannot be read ({e.strerror or e})") from e
    if not data:
        raise ImageError(path, "empty file")
    why = jpeg_defect(data)
    if why:
        raise ImageError(path, why)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(path, "not a readable image")
    return image


def detect_views(sources: list[str | Path], board: Board, progress=None) -> DetectionSet:
    """Find the board in every image of every camera.

    Args:
        sources: per camera, a folder of images or a glob; images of one capture share the digits in their names.
        board: the board.
        progress: called with (images done, images total) after each image.

    Returns:
        The detections; an image where the board is not found, or is only partly seen, is kept with its reason.

    Raises:
        BoardError: a camera has no images, or a file name has no frame number, or two images of one camera share
            one.
    """
    files = [images_of(s) for s in sources]
    total = sum(len(f) for f in files)
    out = DetectionSet(board)
    done = 0
    for camera, paths in enumerate(files):
        frames = [frame_number(p) for p in paths]
        dup = {f for f in frames if frames.count(f) > 1}
        if dup:
            raise BoardError(f"{sources[camera]}: two images share frame number {min(dup)}")
        for path, frame in zip(paths, frames, strict=True):
            try:
                image = read_image(path)
            except ImageError as e:
                out.detections.append(Detection(str(path), camera, frame, None, None, e.reason))
            else:
                obs, reason = detect_corners(image, board)
                size = (int(image.shape[1]), int(image.shape[0]))
                out.detections.append(Detection(str(path), camera, frame, size, obs, reason))
            done += 1
            if progress is not None:
                progress(done, total)
    return out


def write_corners_vnl(path: str | Path, detections: DetectionSet, note: str | None = None) -> Path:
    """Write mrcal's corners cache: ``# filename x y weight``, ``height_n * width_n`` rows per image in mrcal's
    corner order, ``-`` for a corner not seen, and one row ``filename - - -`` for an image without a board.

    Read it back with :func:`read_corners_vnl`, or pass it to ``mrcal-calibrate-cameras --corners-cache PATH
    --corners-cache-has-weights``.
    """
    path = Path(path)
    lines = []
    if note:
        lines += [f"## {line}" for line in note.splitlines()]
    lines.append("# filename x y weight")
    for d in detections.detections:
        if d.observations is None:
            lines.append(f"{d.path} - - -")
            continue
        for x, y, w in d.observations.reshape(-1, 3):
            lines.append(f"{d.path} - - -" if w <= 0 else f"{d.path} {x:.4f} {y:.4f} {w:.4f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def read_corners_vnl(path: str | Path, board: Board, sources: list[str] | None = None,
                     imagersizes: list[tuple[int, int]] | None = None) -> DetectionSet:
    """Read a corners cache written by :func:`write_corners_vnl` (or by mrgingham with a level column).

    Args:
        path: the ``corners.vnl``.
        board: the board (its corner count must match the file's rows per image).
        sources: per camera, the glob or folder its images came from; a file name is given to the first that
            matches, and names no source matches are left out (as ``mrcal-calibrate-cameras`` does). None: one
            camera, so no two images may share a frame number.
        imagersizes: per camera (width, height) px, when the images are not at hand; otherwise each image's header
            is read (from its name, or relative to the cache's folder), and a detection whose image is not found has
            ``imagersize`` None.

    Raises:
        BoardError: a malformed row, a number that is not finite, a wrong number of corners for an image (naming the
            line); two images of one camera with one frame number (with ``sources`` None: a cache of several
            cameras); a source that no image of the cache matches.
    """
    import fnmatch

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (FileNotFoundError, NotADirectoryError) as e:
        raise BoardError(f"{path}: no such corners file") from e
    except IsADirectoryError as e:
        raise BoardError(f"{path}: a folder, not a corners file") from e
    except UnicodeDecodeError as e:
        raise BoardError(f"{path}: not a text file (a corners file is mrcal's vnl text): {e.reason} at byte "
                         f"{e.start}") from e
    rows: dict[str, list[tuple[float, float, float]]] = {}
    first_line: dict[str, int] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = line.split()
        if len(f) not in (3, 4):
            raise BoardError(f"{path}:{n}: expected 'filename x y weight', got {line!r}")
        if f[0] not in rows:
            rows[f[0]] = []
            first_line[f[0]] = n
        if f[1] == "-" or f[2] == "-" or (len(f) == 4 and f[3] == "-"):
            rows[f[0]].append((-1.0, -1.0, -1.0))
            continue
        try:
            x, y, w = float(f[1]), float(f[2]), float(f[3]) if len(f) == 4 else 1.0
        except ValueError as e:
            raise BoardError(f"{path}:{n}: not numbers: {line!r}") from e
        if not np.all(np.isfinite((x, y, w))):
            raise BoardError(f"{path}:{n}: not finite: {line!r} (a corner not seen is written '- - -')")
        rows[f[0]].append((x, y, w if w > 0 else -1.0))
    if not rows:
        raise BoardError(f"{path}: no corners in it")
    out = DetectionSet(board)
    seen_frames: dict[tuple[int, int], str] = {}
    matched = set()
    for name, r in rows.items():
        r = np.array(r)
        camera = 0
        if sources is not None:
            matches = [c for c, s in enumerate(sources)
                       if fnmatch.fnmatch(name, str(s)) or Path(name).parent == Path(s)]
            if not matches:
                continue
            camera = matches[0]
            matched.add(camera)
        try:
            frame = frame_number(name)
        except BoardError as e:
            raise BoardError(f"{path}:{first_line[name]}: {e}") from e
        other = seen_frames.setdefault((camera, frame), name)
        if other != name:
            if sources is None:
                raise BoardError(f"{path}:{first_line[name]}: {other} and {name} share frame number {frame}: a "
                                 "corners cache of several cameras needs one SOURCE per camera, in camera order (e.g. "
                                 "'left/*.jpg' 'right/*.jpg')")
            raise BoardError(f"{path}:{first_line[name]}: {other} and {name} share frame number {frame} in camera "
                             f"{camera} ({sources[camera]})")
        size = imagersizes[camera] if imagersizes is not None else _image_size(path.parent, name)
        if len(r) == 1 and r[0, 2] < 0:
            out.detections.append(Detection(name, camera, frame, size, None, "board not found"))
            continue
        if len(r) != board.n_corners:
            raise BoardError(f"{path}:{first_line[name]}: {name} has {len(r)} corners, the board {board.n_corners}")
        obs = r.reshape(board.height_n, board.width_n, 3)
        seen = int(np.sum(obs[..., 2] > 0))
        reason = "ok" if seen >= MIN_CORNER_SHARE * board.n_corners else \
            f"partly seen: {seen} of {board.n_corners} corners (fewer than {MIN_CORNER_SHARE:.0%})"
        out.detections.append(Detection(name, camera, frame, size, obs, reason))
    for c, s in enumerate(sources or ()):
        if c not in matched:
            raise BoardError(f"{path}: no image in it matches SOURCE {s} (camera {c}): its names are like "
                             f"{next(iter(rows), '(none)')}")
    return out


def _image_size(base: Path, name: str) -> tuple[int, int] | None:
    """The (width, height) px of the image ``name`` (as named, or relative to ``base``); None where none is found."""
    for p in (Path(name), base / name):
        if p.is_file():
            try:
                image = read_image(p)
            except ImageError:
                continue
            return int(image.shape[1]), int(image.shape[0])
    return None
