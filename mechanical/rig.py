"""The rig description: ``rig.toml`` and the mrcal camera models it names.

Every length is in millimetres. ``[eye]`` and ``[[cameras]]`` extrinsics are in the ``rig`` frame; ``[leds]`` and
``[trocars]`` are in the ``eye`` frame (equal to ``rig`` at rest). The keys DESIGN.md promises are always present;
the loader refuses a file that lacks one, naming the file and the key.
"""

from __future__ import annotations

import io
import math
import posixpath
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mechanical.errors import MechanicalError
from mechanical.settings import NAME_CHARS, show, show_key
from mechanical.textfile import read_text_file

LED_NAMES = ("eye_a", "eye_b", "light_tip", "tool_tip")
EQUATOR_LEDS = ("eye_a", "eye_b")
TROCARS = ("light", "tool")
INSTRUMENT_KINDS = ("light_pipe", "vitrector", "forceps", "endolaser")
SUPPORTED_LENSMODELS = ("LENSMODEL_PINHOLE", "LENSMODEL_OPENCV4", "LENSMODEL_OPENCV5", "LENSMODEL_OPENCV8")

# How far (mm) a marker or trocar may sit off the eye sphere before the rig is refused: the LEDs are glued on the
# shell and the trocars pierce it, so anything further is a typing error, not a build tolerance.
ON_SPHERE_TOLERANCE_MM = 0.5
# The longest instrument shaft, mm: hand-held vitreoretinal instruments are some 30 mm; a metre is a typing error (and
# a shaft that long would reach past every camera, 110 mm from the eye, in the occlusion test).
MAX_INSTRUMENT_MM = 1000.0
# Every position and the eye's radius, mm, within a metre of the rig's origin: the rig sits on a table (the cameras
# are 110 mm from the eye); further is a typing error, and at 1e300 mm the geometry's arithmetic overflows.
MAX_RIG_MM = 1000.0
# The gimbal's springs, dampers (per axis, N·mm/rad and N·mm·s/rad) at most, and its inertia (kg·mm²) within: the
# built-in rig has 30, 0.48 and 3. At every corner of these ranges the gimbal's exact step stays finite from dt = 1e-5
# to 1 s (checked: 50 steps towards the stops with numpy's warnings as errors); beyond, it overflows.
MAX_GIMBAL = 1e6
INERTIA_RANGE_KGMM2 = (1e-3, 1e6)
# mrcal's reason for refusing a camera model is quoted up to this many characters (it may hold the whole path).
REASON_CHARS = 200
# The names of a model's first four intrinsics, in every lens model ocusim supports (pinhole, OpenCV, splined).
CORE_INTRINSICS = ("fx", "fy", "cx", "cy")
# Two cameras closer than this (mm) have no baseline to triangulate from: one model file copied for two cameras.
MIN_CAMERA_SEPARATION_MM = 1.0
# How far (rad) the direction mrcal unprojects from a point's pixel may turn from the point's own before the pixel is
# taken as outside the lens model's valid field: beyond it a polynomial distortion folds back, so a point far off the
# axis can land inside the image. The built-in rig's round trip is good to 1e-9 rad.
ROUND_TRIP_RAD = 1e-3
# Tracking triangulates: it needs the eye in at least this many cameras.
MIN_CAMERAS_SEEING_EYE = 2

# The keys a rig file may hold, table by table (anything else is refused: a misspelt optional key would otherwise be
# dropped without a word). ``instruments`` holds one table an instrument, ``cameras`` an array of tables.
RIG_TABLES = {
    "eye": ("radius_mm", "center_mm"),
    "gimbal": ("stiffness_nmm_per_rad", "damping_nmms_per_rad", "inertia_kgmm2", "limits_rad"),
    "leds": (*EQUATOR_LEDS, "emission_half_angle_rad", "tilt_rad"),
    "trocars": TROCARS,
    "mount": TROCARS,
    "instruments": (),
    "cameras": (),
}
INSTRUMENT_KEYS = ("kind", "length_mm", "radius_mm")
KIND_KEYS = {"forceps": ("jaw_length_mm",), "vitrector": ("port_offset_mm",), "light_pipe": (), "endolaser": ()}
CAMERA_KEYS = ("name", "model")


class RigError(MechanicalError, ValueError):
    """A rig description that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class GimbalSpec:
    """The gimbal's three rotational axes (x, y, z of the rig frame, applied ``Rx Ry Rz``).

    Attributes:
        stiffness_nmm_per_rad: return-spring stiffness per axis (3,), N·mm/rad.
        damping_nmms_per_rad: viscous damping per axis (3,), N·mm·s/rad.
        inertia_kgmm2: moment of inertia per axis (3,), kg·mm².
        limits_rad: mechanical stop per axis (3,), rad (symmetric).
    """

    stiffness_nmm_per_rad: np.ndarray
    damping_nmms_per_rad: np.ndarray
    inertia_kgmm2: np.ndarray
    limits_rad: np.ndarray


@dataclass(frozen=True)
class InstrumentSpec:
    """One instrument's shaft.

    Attributes:
        name: key in ``[instruments]``.
        kind: one of ``light_pipe``, ``vitrector``, ``forceps``, ``endolaser`` (a laser probe: its tip is the
            fibre's face, its optics ``mechanical.endolaser``).
        length_mm: shaft length from the tip to the hand piece, mm.
        radius_mm: shaft radius, mm (23 G is 0.32 mm).
        jaw_length_mm: forceps jaw length, mm (0 for other kinds).
        port_offset_mm: vitrector port distance from the tip, mm (0 for other kinds).
    """

    name: str
    kind: str
    length_mm: float
    radius_mm: float
    jaw_length_mm: float = 0.0
    port_offset_mm: float = 0.0


@dataclass(frozen=True)
class CameraSpec:
    """A tracking camera: its name and its mrcal model (extrinsics ``rt_cam_ref`` relative to the rig frame, mm)."""

    name: str
    model_path: str
    model: Any = field(repr=False)

    @property
    def imagersize(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        w, h = self.model.imagersize()
        return int(w), int(h)


@dataclass(frozen=True)
class Rig:
    """The whole rig. Build with :func:`load_rig` or :func:`default_rig`.

    Attributes:
        eye_radius_mm: radius of the eye sphere, mm.
        eye_center_mm: centre of the eye sphere in the rig frame (3,), mm; the gimbal turns about it.
        gimbal: the gimbal's springs, damping and inertia.
        leds: equator LEDs, name -> position (3,) in the eye frame, mm.
        led_emission_half_angle_rad: half-angle of the equator LEDs' emission cone, rad.
        led_tilt_rad: how far below the horizontal the equator LEDs point, rad.
        trocars: trocar name (``light``, ``tool``) -> position (3,) in the eye frame, mm.
        instruments: instrument name -> spec.
        mount: trocar name -> the instrument name inserted there at start.
        cameras: the tracking cameras, in index order.
        source: the ``rig.toml`` this was read from, or None for the built-in default.
    """

    eye_radius_mm: float
    eye_center_mm: np.ndarray
    gimbal: GimbalSpec
    leds: dict[str, np.ndarray]
    led_emission_half_angle_rad: float
    led_tilt_rad: float
    trocars: dict[str, np.ndarray]
    instruments: dict[str, InstrumentSpec]
    mount: dict[str, str]
    cameras: list[CameraSpec]
    source: Path | None = None

    def with_cameras(self, cameras: list[CameraSpec]) -> Rig:
        """The same rig with other camera models (after a calibration, say)."""
        return replace(self, cameras=cameras)

    def to_toml(self) -> str:
        """The ``rig.toml`` text of this rig; camera models are referenced as ``cameras/<i>.cameramodel``."""
        return _to_toml(self)

    def camera_model_texts(self) -> dict[str, str]:
        """``cameras/<i>.cameramodel`` -> the model's text, as written by mrcal."""
        out = {}
        for i, cam in enumerate(self.cameras):
            buf = io.StringIO()
            cam.model.write(buf, note=f"ocusim camera {i} ({cam.name}); extrinsics rt_cam_ref are rt_cam_rig, mm")
            out[f"cameras/{i}.cameramodel"] = buf.getvalue()
        return out

    def save(self, directory: Path) -> Path:
        """Write ``rig.toml`` and ``cameras/<i>.cameramodel`` into ``directory``; return the ``rig.toml`` path."""
        directory = Path(directory)
        (directory / "cameras").mkdir(parents=True, exist_ok=True)
        for rel, text in self.camera_model_texts().items():
            (directory / rel).write_text(text)
        path = directory / "rig.toml"
        path.write_text(self.to_toml())
        return path


@dataclass(frozen=True)
class PointView:
    """Where a point of the rig at rest lands in one camera.

    Attributes:
        p_cam: the point in the camera frame (3,), mm (mrcal's: x right, y down, z forward).
        q: its pixel (2,) in mrcal's convention (the top-left pixel's centre is (0, 0)); NaN unless in front.
        in_front: the point is in front of the camera (z > 0).
        in_image: in front, ``q`` within the image ([-0.5, W - 0.5] x [-0.5, H - 0.5]) and within the lens model's
            valid field (``q`` unprojects back to the point's direction within ``ROUND_TRIP_RAD``).
        in_cone: for an equator LED, whether the camera's centre is inside the LED's emission cone at rest; True for
            a point that does not emit (the eye centre).
    """

    p_cam: np.ndarray
    q: np.ndarray
    in_front: bool
    in_image: bool
    in_cone: bool = True

    def describe(self, imagersize: tuple[int, int]) -> str:
        """A few words on where the point lands: its pixel and depth, or why it is not seen."""
        z = round(float(self.p_cam[2]), 1) + 0.0  # + 0.0: no -0.0 in a message
        if not self.in_front:
            return f"not in front of the camera (z = {z:.1f} mm in its frame)"
        w, h = imagersize
        if not np.all(np.isfinite(self.q)):
            return f"in front (z = {z:.1f} mm) but not projected by the lens model"
        at = f"at ({self.q[0]:.1f}, {self.q[1]:.1f}) px, z = {z:.1f} mm"
        if not self.in_image:
            inside = -0.5 <= self.q[0] <= w - 0.5 and -0.5 <= self.q[1] <= h - 0.5
            return f"{at}, beyond the lens model's valid field" if inside else f"{at}, outside the {w}x{h} image"
        if not self.in_cone:
            return f"{at}, but the camera is outside its emission cone"
        return at


@dataclass(frozen=True)
class CameraView:
    """What one camera sees of the rig at rest (the eye frame equal to the rig frame).

    Attributes:
        name: the camera's name.
        index: its index in ``[[cameras]]``.
        imagersize: (width, height), px.
        points: ``eye_center`` and each equator LED -> where it lands.
    """

    name: str
    index: int
    imagersize: tuple[int, int]
    points: dict[str, PointView]

    @property
    def sees_eye(self) -> bool:
        """The eye centre is in front of the camera and inside its image."""
        return self.points["eye_center"].in_image


def led_normal_eye(rig: Rig, name: str) -> np.ndarray:
    """Emission direction (3,) of an equator LED in the eye frame (fixed on the eyeball: a caller may keep it)."""
    radial = rig.leds[name] - rig.eye_center_mm
    radial = radial / np.linalg.norm(radial)
    return np.cos(rig.led_tilt_rad) * radial - np.sin(rig.led_tilt_rad) * np.array([0.0, 0.0, 1.0])


def camera_views(rig: Rig) -> list[CameraView]:
    """Project the eye centre and the equator LEDs, at rest, through every camera of ``rig`` with mrcal.

    Returns:
        One :class:`CameraView` a camera, in index order.
    """
    import mrcal

    names = ("eye_center", *EQUATOR_LEDS)
    p_rig = np.array([rig.eye_center_mm, *(rig.leds[n] for n in EQUATOR_LEDS)])
    views = []
    for i, cam in enumerate(rig.cameras):
        rt = np.asarray(cam.model.rt_cam_ref(), dtype=float)
        lensmodel, intrinsics = cam.model.intrinsics()
        w, h = cam.imagersize
        centre = mrcal.invert_rt(rt)[3:]
        p_cam = mrcal.transform_point_rt(rt, p_rig)
        points = {}
        for name, p_r, p_c in zip(names, p_rig, p_cam, strict=True):
            in_front = bool(p_c[2] > 0)
            q = np.full(2, np.nan)
            in_image = False
            if in_front:
                q = mrcal.project(p_c, lensmodel, intrinsics)
                if np.all(np.isfinite(q)) and -0.5 <= q[0] <= w - 0.5 and -0.5 <= q[1] <= h - 0.5:
                    v = mrcal.unproject(q, lensmodel, intrinsics, normalize=True)
                    cos = float(v @ p_c) / float(np.linalg.norm(p_c))
                    in_image = bool(np.all(np.isfinite(v)) and cos >= math.cos(ROUND_TRIP_RAD))
            in_cone = True
            if name in EQUATOR_LEDS:
                to_camera = centre - p_r
                in_cone = bool(led_normal_eye(rig, name) @ to_camera
                               >= math.cos(rig.led_emission_half_angle_rad) * np.linalg.norm(to_camera))
            points[name] = PointView(p_cam=p_c, q=q, in_front=in_front, in_image=in_image, in_cone=in_cone)
        views.append(CameraView(name=cam.name, index=i, imagersize=(w, h), points=points))
    return views


def view_problems(rig: Rig, views: list[CameraView] | None = None) -> list[str]:
    """Why the rig cannot track, one line a camera: empty when at least two cameras see the eye centre at rest.

    Each line names the rig file, the camera (its name and ``[cameras[i]]`` entry) and where the eye centre lands.
    """
    views = camera_views(rig) if views is None else views
    n_seeing = sum(v.sees_eye for v in views)
    if n_seeing >= MIN_CAMERAS_SEEING_EYE:
        return []
    centre = [float(x) for x in rig.eye_center_mm]
    return [f"{rig.source}: camera {v.name} ([cameras[{v.index}]] model = {show(rig.cameras[v.index].model_path)}): "
            f"the eye centre ([eye] center_mm = {centre}) is {v.points['eye_center'].describe(v.imagersize)}; "
            f"{n_seeing} of {len(views)} cameras see it and tracking needs {MIN_CAMERAS_SEEING_EYE}"
            for v in views if not v.sees_eye]


def require_eye_in_view(rig: Rig) -> None:
    """Refuse a rig in which fewer than two cameras see the eye centre at rest (nothing could be triangulated).

    Raises:
        RigError: one line naming the rig file and each camera that does not see the eye centre, and why.
    """
    views = camera_views(rig)
    n_seeing = sum(v.sees_eye for v in views)
    if n_seeing >= MIN_CAMERAS_SEEING_EYE:
        return
    blind = "; ".join(f"{v.name} [cameras[{v.index}]]: {v.points['eye_center'].describe(v.imagersize)}"
                      for v in views if not v.sees_eye)
    raise RigError(f"{rig.source}: {n_seeing} of {len(views)} cameras see the eye centre ([eye] center_mm = "
                   f"{[float(x) for x in rig.eye_center_mm]}) at rest, and tracking needs {MIN_CAMERAS_SEEING_EYE}: "
                   f"{blind}; camera extrinsics must be rt_cam_rig in mm (`ocusim calibrate --register` writes them "
                   f"so), not relative to camera 0; `ocusim rig check` reports each camera")


def default_rig_path() -> Path:
    """Path of the ``rig.toml`` shipped in the package."""
    return Path(str(resources.files("mechanical") / "data" / "rig.toml"))


def default_rig() -> Rig:
    """The rig shipped with ocusim (eye radius 12 mm, two trocars, three cameras under the eye)."""
    return load_rig(default_rig_path())


def load_rig(path: str | Path, require_views: bool = True) -> Rig:
    """Read and check a ``rig.toml``; camera ``model`` paths are relative to its folder.

    Args:
        path: the ``rig.toml``.
        require_views: refuse a rig in which fewer than two cameras see the eye centre at rest (see
            :func:`require_eye_in_view`); ``ocusim rig check`` turns it off to report every camera itself.

    Raises:
        RigError: a missing or malformed key, a marker or trocar off the eye sphere, a camera model that does not
            parse or whose intrinsics are unusable, a camera beyond 1000 mm, two cameras with one name or one model
            file, fewer than two cameras seeing the eye; the message names the file and key (or camera).
    """
    path = Path(path)
    return parse_rig(read_text_file(path, RigError, "rig file"), source=path, require_views=require_views)


def parse_rig(text: str, source: Path, model_texts: dict[str, str] | None = None,
              require_views: bool = True) -> Rig:
    """Parse ``rig.toml`` text (see :func:`load_rig`).

    Args:
        text: the TOML text.
        source: names the file in errors; camera model paths are relative to its folder.
        model_texts: ``model path -> text`` to use instead of files (a stream's attachments); a path missing from
            it is an error rather than a silent read from disk.
        require_views: as in :func:`load_rig`.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigError(f"{source}: not valid TOML: {e}") from e
    r = _Reader(doc, source)
    for key in doc:
        if key not in RIG_TABLES:
            raise RigError(f"{source}: {show_key(key)}: unknown table or key (known: {', '.join(RIG_TABLES)})")
    for table, keys in RIG_TABLES.items():
        if keys and isinstance(doc.get(table), dict):
            r.known(table, doc[table], keys)

    radius = r.positive("eye", "radius_mm", hi=MAX_RIG_MM)
    center = r.vec3("eye", "center_mm", bound=MAX_RIG_MM)
    gimbal = GimbalSpec(
        stiffness_nmm_per_rad=r.positive_vec3("gimbal", "stiffness_nmm_per_rad", hi=MAX_GIMBAL),
        damping_nmms_per_rad=r.nonnegative_vec3("gimbal", "damping_nmms_per_rad", hi=MAX_GIMBAL),
        inertia_kgmm2=r.positive_vec3("gimbal", "inertia_kgmm2", lo=INERTIA_RANGE_KGMM2[0],
                                      hi=INERTIA_RANGE_KGMM2[1]),
        limits_rad=r.positive_vec3("gimbal", "limits_rad", hi=math.pi / 2),
    )
    leds = {name: r.vec3("leds", name, bound=MAX_RIG_MM) for name in EQUATOR_LEDS}
    for name, p in leds.items():
        _check_on_sphere(source, "leds", name, p, center, radius)
        if abs(p[2] - center[2]) > ON_SPHERE_TOLERANCE_MM:
            raise RigError(f"{source}: [leds] {name} = {p.tolist()} is not on the equator (its z must be the eye "
                           f"centre's, [eye] center_mm = {center.tolist()}, within {ON_SPHERE_TOLERANCE_MM} mm)")
    if np.linalg.norm(np.cross(leds["eye_a"] - center, leds["eye_b"] - center)) < 1e-3 * radius**2:
        raise RigError(f"{source}: [leds] eye_a and eye_b are collinear with the eye centre ([eye] center_mm = "
                       f"{center.tolist()}): the eye's rotation could not be recovered from them")
    half_angle = r.positive("leds", "emission_half_angle_rad", hi=math.pi)
    tilt = r.number("leds", "tilt_rad", lo=-math.pi / 2, hi=math.pi / 2)
    trocars = {name: r.vec3("trocars", name, bound=MAX_RIG_MM) for name in TROCARS}
    for name, p in trocars.items():
        _check_on_sphere(source, "trocars", name, p, center, radius)

    instruments = {}
    for name, spec in r.table("instruments").items():
        key = f"instruments.{show_key(name)}"
        if not 0 < len(name) <= NAME_CHARS:
            raise RigError(f"{source}: [{key}]: an instrument's name is 1 to {NAME_CHARS} characters")
        if not isinstance(spec, dict):
            raise RigError(f"{source}: [instruments] {show_key(name)} = {show(spec)}: expected a table [{key}]")
        kind = r.string(key, "kind", spec)
        if kind not in INSTRUMENT_KINDS:
            raise RigError(f"{source}: [{key}] kind = {show(kind)}: must be one of {', '.join(INSTRUMENT_KINDS)}")
        for k in KIND_KEYS[kind]:
            if k not in spec:
                raise RigError(f"{source}: [{key}] {k}: missing key (a {kind} has one; kind = {kind!r})")
        for k in spec:
            if k not in INSTRUMENT_KEYS + KIND_KEYS[kind]:
                other = [c for c, keys in KIND_KEYS.items() if k in keys]
                why = (f"only a {other[0]} has one (kind = {kind!r})" if other else
                       f"unknown key (known: {', '.join(INSTRUMENT_KEYS + KIND_KEYS[kind])})")
                raise RigError(f"{source}: [{key}] {show_key(k)}: {why}")
        length = r.positive(key, "length_mm", spec, hi=MAX_INSTRUMENT_MM)
        # A shaft as thick as the eye could not pass a trocar; a jaw or port beyond the shaft's length is no tip.
        instruments[name] = InstrumentSpec(
            name=name, kind=kind, length_mm=length,
            radius_mm=r.positive(key, "radius_mm", spec, hi=radius, hi_open=True, hi_name="[eye] radius_mm"),
            jaw_length_mm=(r.positive(key, "jaw_length_mm", spec, hi=length, hi_name="length_mm")
                           if kind == "forceps" else 0.0),
            port_offset_mm=(r.positive(key, "port_offset_mm", spec, hi=length, hi_name="length_mm")
                            if kind == "vitrector" else 0.0),
        )
    mount = {t: r.string("mount", t) for t in TROCARS}
    for t, name in mount.items():
        if name not in instruments:
            raise RigError(f"{source}: [mount] {t} = {show(name)}: no such instrument in [instruments] "
                           f"({', '.join(show_key(n) for n in instruments)})")
    if mount["tool"] == mount["light"]:
        raise RigError(f"{source}: [mount] tool = {show(mount['tool'])}: the light trocar holds that instrument "
                       "already; one instrument cannot be in both trocars")
    light = instruments[mount["light"]]
    if light.kind != "light_pipe":
        raise RigError(f"{source}: [mount] light = {mount['light']!r}: the light trocar holds a light_pipe, and "
                       f"[instruments.{show_key(light.name)}] kind = {light.kind!r}")

    cams = doc.get("cameras")
    if cams is not None and not isinstance(cams, list):
        raise RigError(f"{source}: cameras = {show(cams)}: expected [[cameras]] tables, each with a model path")
    if not cams:
        raise RigError(f"{source}: [[cameras]]: missing (at least two camera entries with a model path)")
    if len(cams) < 2:
        raise RigError(f"{source}: [[cameras]]: {len(cams)} camera; triangulation needs at least two")
    cameras: list[CameraSpec] = []
    names: dict[str, int] = {}
    files: dict[str, int] = {}
    centres: list[np.ndarray] = []
    for i, entry in enumerate(cams):
        key = f"cameras[{i}]"
        if not isinstance(entry, dict):
            raise RigError(f"{source}: [[cameras]] #{i} = {show(entry)}: expected a table with a model path")
        r.known(key, entry, CAMERA_KEYS)
        rel = r.string(key, "model", entry)
        if not rel:
            raise RigError(f"{source}: [{key}] model = '': expected the path of a .cameramodel file")
        name = r.string(key, "name", entry) if "name" in entry else f"cam{i}"
        if not 0 < len(name) <= NAME_CHARS:
            raise RigError(f"{source}: [{key}] name = {show(name)}: expected a name of 1 to {NAME_CHARS} characters "
                           f"(or no name key: cam{i})")
        if name in names:
            given = "" if "name" in entry else " (no name key: the default)"
            raise RigError(f"{source}: [{key}] name = {show(name)}{given}: cameras[{names[name]}] has that name "
                           f"already; each camera needs a name of its own")
        names[name] = i
        # One file is one camera's pose: two cameras reading it would sit at one place, with no baseline.
        same = posixpath.normpath(rel) if model_texts is not None else str((source.parent / rel).resolve())
        if same in files:
            raise RigError(f"{source}: [{key}] model = {show(rel)}: cameras[{files[same]}] uses that model file "
                           f"too; each camera needs its own (one model is one camera's pose: two cameras at one place "
                           f"give no baseline to triangulate from)")
        files[same] = i
        model = _load_model(source, key, rel, model_texts)
        centre = _camera_centre(source, key, rel, model)
        for j, other in enumerate(centres):
            if np.linalg.norm(centre - other) < MIN_CAMERA_SEPARATION_MM:
                raise RigError(f"{source}: [{key}] model = {show(rel)}: the camera sits "
                               f"{np.linalg.norm(centre - other):.3f} mm from cameras[{j}] (model = "
                               f"{show(cameras[j].model_path)}), closer than {MIN_CAMERA_SEPARATION_MM} mm: two "
                               f"cameras at one place give no baseline to triangulate from")
        centres.append(centre)
        cameras.append(CameraSpec(name=name, model_path=rel, model=model))
    rig = Rig(eye_radius_mm=radius, eye_center_mm=center, gimbal=gimbal, leds=leds,
              led_emission_half_angle_rad=half_angle, led_tilt_rad=tilt, trocars=trocars,
              instruments=instruments, mount=mount, cameras=cameras, source=source)
    if require_views:
        require_eye_in_view(rig)
    return rig


def _camera_centre(source: Path, key: str, rel: str, model: Any) -> np.ndarray:
    """The camera's optical centre (3,) in the rig frame, mm, refused beyond ``MAX_RIG_MM`` like every position."""
    import mrcal

    centre = mrcal.invert_rt(np.asarray(model.rt_cam_ref(), dtype=float))[3:]
    if not np.all(np.abs(centre) <= MAX_RIG_MM):
        at = [round(float(x), 3) + 0.0 for x in centre]  # + 0.0: no -0.0 in the message
        raise RigError(f"{source}: [{key}] model = {show(rel)}: its rt_cam_ref puts the camera at {at} mm in the rig "
                       f"frame, out of range: each coordinate must be in [{-MAX_RIG_MM:g}, {MAX_RIG_MM:g}] mm (the "
                       f"cameras are some 110 mm from the eye)")
    return centre


def load_camera_model(path_or_text: str | Path, what: str = "camera model") -> Any:
    """Read an mrcal ``.cameramodel`` from a path or from its text, refusing unsupported or broken models.

    Raises:
        RigError: the model does not parse, has no image size, or uses a lens model ocusim does not project.
    """
    import mrcal

    try:
        if isinstance(path_or_text, Path):
            model = mrcal.cameramodel(str(path_or_text))
        else:
            model = mrcal.cameramodel(io.StringIO(path_or_text))
    except FileNotFoundError as e:
        raise RigError(f"{what}: no such file") from e
    except Exception as e:  # mrcal raises bare Exception for every parse failure
        first = " ".join(str(e).split(". Errors for each attempt")[0].split())
        if len(first) > REASON_CHARS:  # mrcal's reason may quote the whole path or text it was given
            first = first[:REASON_CHARS] + "..."
        raise RigError(f"{what}: not a valid mrcal camera model ({first})") from e
    lensmodel = model.intrinsics()[0]
    if lensmodel not in SUPPORTED_LENSMODELS and not lensmodel.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC"):
        raise RigError(f"{what}: lens model {lensmodel} is not supported")
    _check_intrinsics(model, what)
    rt = np.asarray(model.rt_cam_ref(), dtype=float)
    if not np.all(np.isfinite(rt)):
        raise RigError(f"{what}: rt_cam_ref = {[float(x) for x in rt]}: expected six finite numbers")
    return model


def _check_intrinsics(model: Any, what: str) -> None:
    """Refuse intrinsics nothing can be projected or unprojected with, naming the value."""
    w, h = (int(x) for x in model.imagersize())
    if w <= 0 or h <= 0:
        raise RigError(f"{what}: imagersize = [{w}, {h}]: width and height must be > 0")
    intrinsics = np.asarray(model.intrinsics()[1], dtype=float)
    for k, v in enumerate(intrinsics):
        if not math.isfinite(v):
            name = CORE_INTRINSICS[k] if k < len(CORE_INTRINSICS) else f"distortion {k - len(CORE_INTRINSICS)}"
            raise RigError(f"{what}: intrinsics[{k}] ({name}) = {v}: expected a finite number")
    for k, name in enumerate(CORE_INTRINSICS[:2]):
        if intrinsics[k] <= 0:
            raise RigError(f"{what}: intrinsics[{k}] ({name}) = {intrinsics[k]:g}: a focal length must be > 0 px")
    for k, name, size in ((2, "cx", w), (3, "cy", h)):
        if not -0.5 <= intrinsics[k] <= size - 0.5:
            raise RigError(f"{what}: intrinsics[{k}] ({name}) = {intrinsics[k]:g}: the principal point must lie in "
                           f"the {w}x{h} image ([-0.5, {size - 0.5:g}] px)")


def _load_model(source: Path, key: str, rel: str, model_texts: dict[str, str] | None) -> Any:
    what = f"{source}: [{key}] model = {show(rel)}"
    if model_texts is None:
        return load_camera_model(source.parent / rel, what)
    if rel not in model_texts:
        raise RigError(f"{what}: not among the attached camera models ({', '.join(sorted(model_texts)) or 'none'})")
    return load_camera_model(model_texts[rel], what)


def _check_on_sphere(source: Path, table: str, key: str, p: np.ndarray, center: np.ndarray, radius: float) -> None:
    d = float(np.linalg.norm(p - center))
    if abs(d - radius) > ON_SPHERE_TOLERANCE_MM:
        raise RigError(f"{source}: [{table}] {key} = {[float(x) for x in p]} is {d:.3f} mm from the eye centre "
                       f"([eye] center_mm = {center.tolist()}); it must lie on the eye sphere ([eye] radius_mm = "
                       f"{radius}, within {ON_SPHERE_TOLERANCE_MM} mm)")


class _Reader:
    """Typed access to a parsed TOML document, raising :class:`RigError` that names file and key."""

    def __init__(self, doc: dict, source: Path):
        self.doc, self.source = doc, source

    def known(self, table: str, t: dict, keys: tuple[str, ...]) -> None:
        for key in t:
            if key not in keys:
                raise RigError(f"{self.source}: [{table}] {show_key(key)}: unknown key (known: {', '.join(keys)})")

    def _get(self, table: str, key: str, within: dict | None) -> Any:
        t = within if within is not None else self.doc.get(table)
        if t is None:
            raise RigError(f"{self.source}: [{table}]: missing table")
        if not isinstance(t, dict):
            raise RigError(f"{self.source}: {table} = {show(t)}: expected a table [{table}]")
        if key not in t:
            raise RigError(f"{self.source}: [{table}] {key}: missing key")
        return t[key]

    def table(self, table: str) -> dict:
        t = self.doc.get(table)
        if t is not None and not isinstance(t, dict):
            raise RigError(f"{self.source}: {table} = {show(t)}: expected a table [{table}]")
        if not t:
            raise RigError(f"{self.source}: [{table}]: missing table")
        return t

    def number(self, table: str, key: str, within: dict | None = None, lo: float = -math.inf,
               hi: float = math.inf) -> float:
        v = self._get(table, key, within)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise RigError(f"{self.source}: [{table}] {key} = {show(v)}: expected a finite number")
        if not lo <= v <= hi:
            raise RigError(f"{self.source}: [{table}] {key} = {v}: out of range: must be in [{lo:g}, {hi:g}]")
        return float(v)

    def positive(self, table: str, key: str, within: dict | None = None, hi: float = math.inf,
                 hi_open: bool = False, hi_name: str = "") -> float:
        v = self.number(table, key, within)
        if v <= 0:
            raise RigError(f"{self.source}: [{table}] {key} = {v}: must be > 0")
        if v > hi or (hi_open and v == hi):
            limit = f" ({hi_name})" if hi_name else ""
            raise RigError(f"{self.source}: [{table}] {key} = {v}: out of range: must be {'<' if hi_open else '<='} "
                           f"{hi:g}{limit}")
        return v

    def string(self, table: str, key: str, within: dict | None = None) -> str:
        v = self._get(table, key, within)
        if not isinstance(v, str):
            raise RigError(f"{self.source}: [{table}] {key} = {show(v)}: expected a string")
        return v

    def vec3(self, table: str, key: str, within: dict | None = None, bound: float = math.inf) -> np.ndarray:
        v = self._get(table, key, within)
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            raise RigError(f"{self.source}: [{table}] {key} = {show(v)}: expected three finite numbers")
        if not all(abs(x) <= bound for x in v):
            raise RigError(f"{self.source}: [{table}] {key} = {show(v)}: out of range: each must be in "
                           f"[{-bound:g}, {bound:g}] mm")
        return np.array(v, dtype=float)

    def positive_vec3(self, table: str, key: str, hi: float = math.inf, lo: float = 0.0) -> np.ndarray:
        v = self.vec3(table, key)
        if np.any(v <= 0):
            raise RigError(f"{self.source}: [{table}] {key} = {v.tolist()}: every value must be > 0")
        if np.any(v < lo) or np.any(v > hi):
            raise RigError(f"{self.source}: [{table}] {key} = {v.tolist()}: out of range: each must be in "
                           f"[{lo:g}, {hi:g}]" if lo > 0 else
                           f"{self.source}: [{table}] {key} = {v.tolist()}: out of range: each must be <= {hi:g}")
        return v

    def nonnegative_vec3(self, table: str, key: str, hi: float = math.inf) -> np.ndarray:
        v = self.vec3(table, key)
        if np.any(v < 0):
            raise RigError(f"{self.source}: [{table}] {key} = {v.tolist()}: every value must be >= 0")
        if np.any(v > hi):
            raise RigError(f"{self.source}: [{table}] {key} = {v.tolist()}: out of range: each must be <= {hi:g}")
        return v


def _fmt(v: Any) -> str:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(float(v))


def _to_toml(rig: Rig) -> str:
    g = rig.gimbal
    lines = [
        "# ocusim rig description. Lengths in mm; [eye] and camera extrinsics in the rig frame,",
        "# [leds] and [trocars] in the eye frame (equal to the rig frame at rest).",
        "",
        "[eye]",
        f"radius_mm = {_fmt(rig.eye_radius_mm)}",
        f"center_mm = {_fmt(rig.eye_center_mm)}",
        "",
        "# Gimbal axes x, y, z (R = Rx Ry Rz): return springs, damping and inertia per axis.",
        "[gimbal]",
        f"stiffness_nmm_per_rad = {_fmt(g.stiffness_nmm_per_rad)}",
        f"damping_nmms_per_rad = {_fmt(g.damping_nmms_per_rad)}",
        f"inertia_kgmm2 = {_fmt(g.inertia_kgmm2)}",
        f"limits_rad = {_fmt(g.limits_rad)}",
        "",
        "[leds]",
        *(f"{name} = {_fmt(p)}" for name, p in rig.leds.items()),
        f"emission_half_angle_rad = {_fmt(rig.led_emission_half_angle_rad)}",
        f"tilt_rad = {_fmt(rig.led_tilt_rad)}",
        "",
        "[trocars]",
        *(f"{name} = {_fmt(p)}" for name, p in rig.trocars.items()),
        "",
        "[mount]",
        *(f"{t} = {_fmt(name)}" for t, name in rig.mount.items()),
    ]
    for name, ins in rig.instruments.items():
        lines += ["", f"[instruments.{name}]", f"kind = {_fmt(ins.kind)}", f"length_mm = {_fmt(ins.length_mm)}",
                  f"radius_mm = {_fmt(ins.radius_mm)}"]
        if ins.kind == "forceps":
            lines.append(f"jaw_length_mm = {_fmt(ins.jaw_length_mm)}")
        if ins.kind == "vitrector":
            lines.append(f"port_offset_mm = {_fmt(ins.port_offset_mm)}")
    for i, cam in enumerate(rig.cameras):
        lines += ["", "[[cameras]]", f"name = {_fmt(cam.name)}", f'model = "cameras/{i}.cameramodel"']
    return "\n".join(lines) + "\n"
