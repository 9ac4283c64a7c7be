"""The Goldmann three-mirror contact lens on the patient's eye: pure geometry (000_..., section 4.2).

The lens is a cone standing on the cornea: a central lens that shows the posterior pole, and three plane mirrors on
its inner wall, 120 degrees apart, each inclined to the lens's front plane at its own angle (:data:`MIRRORS`). As
in the seed, the central lens is approximated by a planar circle and each mirror by a plane and the four points of
its outline; rays are straight lines in the eye frame (the refraction of the cornea, neutralised by the lens, and
of the crystalline lens is left out, as the seed's model does), so a mirror's image is the fundus reflected in its
plane (an orthogonal symmetry) and what a ray reaches is plain line geometry.

Frames, mm (DESIGN.md): the EYE frame has the eye centre at ``center_mm``, the visual axis along +z (towards the slit
lamp), the posterior pole at ``center - R z``. The LENS frame has its origin at the cornea's centre of curvature,
+z along the lens's axis out of the eye, +x towards mirror 1's meridian at ``spin = 0``. The lens slides on the
cornea, so its pose is a rotation about that centre: the axis tilted by ``latitude`` towards the azimuth
``longitude`` (the seed's spherical coordinates of its 3-axis joystick), then turned by ``spin`` about its own axis:
``R_eye_lens = Rz(lon) Ry(lat) Rz(-lon) Rz(spin)``. Past the stops (:data:`LATITUDE_STOP_RAD`, and |longitude|,
|spin| <= pi) a pose is refused.

The mirrors (Goldmann three-mirror lens, e.g. Haag-Streit 903; Kanski, *Clinical Ophthalmology*, "Goldmann
three-mirror examination"): the largest, oblong, equatorial mirror at 73 degrees shows from about 30 degrees to the
equator; the intermediate, square, peripheral mirror at 67 degrees shows the equator to the ora serrata; the
smallest, dome-shaped gonioscopy mirror at 59 degrees the extreme periphery and the chamber angle. A mirror shows
the fundus opposite it. (The inclinations are quoted as 59, 67 and 73 degrees in the clinical texts we could read;
some catalogues give 66 for the middle one: it is one constant here.) The seed numbers them 2, 3, 4 after the
central lens; here they are ``mirror_1`` (73), ``mirror_2`` (67) and ``mirror_3`` (59), at meridians 0, 120 and
240 degrees of the lens frame.

Each mirror's centre is placed so that a ray along the lens axis reflected there crosses the iris plane at the
pupil's centre (that is what makes the mirror usable through a dilated pupil); its height above the cornea follows
from its inclination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mechanical.errors import MechanicalError

__all__ = ["CENTRAL", "LATITUDE_STOP_RAD", "MIRRORS", "VIEWS", "EyeFront", "LensError", "LensGeometry", "LensPose",
           "MirrorSpec", "MirrorView", "Trace", "reflect_points", "retina_hit"]

LATITUDE_STOP_RAD = math.radians(20.0)  # the lens's tilt on the cornea before the lids and the fornix stop it
CENTRAL = "central"


@dataclass(frozen=True)
class MirrorSpec:
    """One mirror: ``name``, inclination to the front plane (deg), meridian in the lens frame (deg), the radius of
    its centre from the lens axis (mm), and its outline: ``length_mm`` along its slope, ``width_mm`` across."""

    name: str
    inclination_deg: float
    meridian_deg: float
    radius_mm: float
    length_mm: float
    width_mm: float


MIRRORS: tuple[MirrorSpec, ...] = (
    MirrorSpec("mirror_1", 73.0, 0.0, 6.5, 7.0, 6.0),  # equatorial: the largest, oblong
    MirrorSpec("mirror_2", 67.0, 120.0, 7.0, 5.0, 5.0),  # peripheral: intermediate, square
    MirrorSpec("mirror_3", 59.0, 240.0, 7.5, 3.5, 4.0),  # gonioscopy: the smallest
)
VIEWS = (CENTRAL, *(m.name for m in MIRRORS))


class LensError(MechanicalError, ValueError):
    """A lens pose past its stops or not finite; the message names the angle and its range."""


@dataclass(frozen=True)
class EyeFront:
    """The front of the eye the lens rides on, eye frame (mm, relative to the eye centre, along +z).

    Attributes:
        radius_mm: the retina sphere's radius (the rig's ``[eye] radius_mm``).
        cornea_radius_mm: the cornea's radius of curvature (7.8 mm in an adult eye).
        apex_z_mm: the cornea's apex above the eye centre.
        iris_z_mm: the iris plane above the eye centre.
        pupil_radius_mm: the dilated pupil.

    The renderer's eye (``render.eye.EyeAnatomy``) takes its radius, pupil and iris plane, and their scaling, from
    here.
    """

    radius_mm: float = 12.0
    cornea_radius_mm: float = 7.8
    apex_z_mm: float = 12.5
    iris_z_mm: float = 9.5
    pupil_radius_mm: float = 4.0

    @staticmethod
    def for_radius(radius_mm: float) -> EyeFront:
        """The default front scaled to an eye of ``radius_mm`` (every length in proportion)."""
        s = radius_mm / 12.0
        return EyeFront(radius_mm, 7.8 * s, 12.5 * s, 9.5 * s, 4.0 * s)

    @property
    def cornea_center_z_mm(self) -> float:
        """The cornea's centre of curvature above the eye centre, mm (the lens turns about it)."""
        return self.apex_z_mm - self.cornea_radius_mm

    @property
    def iris_outer_mm(self) -> float:
        """The iris root's radius, mm (where the iris plane meets the retina sphere)."""
        return math.sqrt(max(self.radius_mm**2 - self.iris_z_mm**2, 0.0))


@dataclass(frozen=True)
class LensPose:
    """The lens's orientation on the cornea: ``latitude_rad`` (tilt of its axis from the visual axis, 0 ..
    :data:`LATITUDE_STOP_RAD`), ``longitude_rad`` (the azimuth it tilts towards, from the eye's +x towards +y,
    [-pi, pi]) and ``spin_rad`` (about its own axis, [-pi, pi]).

    Raises:
        LensError: an angle past its stop or not finite (named, with its range).
    """

    latitude_rad: float = 0.0
    longitude_rad: float = 0.0
    spin_rad: float = 0.0

    def __post_init__(self):
        for name, value, lo, hi in (("latitude_rad", self.latitude_rad, 0.0, LATITUDE_STOP_RAD),
                                    ("longitude_rad", self.longitude_rad, -math.pi, math.pi),
                                    ("spin_rad", self.spin_rad, -math.pi, math.pi)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise LensError(f"lens {name} = {value!r}: expected a finite number in [{lo:.4g}, {hi:.4g}] rad")
            if not lo <= value <= hi:
                raise LensError(f"lens {name} = {value:.4g} rad: past the lens's stop, must be in "
                                f"[{lo:.4g}, {hi:.4g}] rad")

    @property
    def R_eye_lens(self) -> np.ndarray:
        """(3, 3) the lens frame's axes in the eye frame (see the module docstring)."""
        return _rz(self.longitude_rad) @ _ry(self.latitude_rad) @ _rz(-self.longitude_rad) @ _rz(self.spin_rad)


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class Trace:
    """A ray traced through the lens into the eye (eye frame, mm).

    Attributes:
        view: ``central``, ``mirror_1`` .. ``mirror_3``, or ``none`` (it never reached the eye through the lens).
        reason: None when it reached the retina; else ``off_lens`` (it missed the lens's front or its contact
            surface), ``iris`` (stopped by the iris), ``missed_retina``.
        points: (K, 3) the path: entry on the front face, the mirror point (if any), the exit through the contact
            surface, the iris-plane crossing, the retina point (as far as it got).
        retina_mm: (3,) where it met the retina, or None.
        direction: (3,) its unit direction at the end of its path.
        path_mm: the length of the path from the ray's origin to its last point (unfolded through the mirror).
        mirror_point_mm: (3,) where it met the mirror, or None.
    """

    view: str
    reason: str | None
    points: np.ndarray
    retina_mm: np.ndarray | None
    direction: np.ndarray
    path_mm: float
    mirror_point_mm: np.ndarray | None = None


@dataclass(frozen=True)
class MirrorView:
    """How a camera sees through one mirror (eye frame, 4x4, mm).

    Attributes:
        H: the reflection in the mirror's plane (det -1): what the mirror shows of a point ``p`` is ``H p``.
        T_eye_virtual_raw: ``H @ T_eye_cam``, the viewing camera reflected in the mirror (a left-handed frame).
        T_eye_virtual: a proper camera pose (det +1) at the reflected camera's centre: the image through the mirror
            is this camera's image inverted along ``meridian_image``, through the principal point.
        meridian_image: (2,) unit vector, the mirror's meridian as it runs in the real camera's image (x right, y
            down).
    """

    H: np.ndarray
    T_eye_virtual_raw: np.ndarray
    T_eye_virtual: np.ndarray
    meridian_image: np.ndarray


@dataclass
class LensGeometry:
    """The lens on an eye: its dimensions, the eye's front, and the planes and outlines at a pose.

    Args:
        front: the eye's front (:class:`EyeFront`).
        center_mm: (3,) the eye centre in the eye frame (the rig's ``[eye] center_mm``).
        height_mm: the front face above the cornea's apex, mm. front_radius_mm: the front face's radius.
        central_radius_mm: the central lens's radius on the front face. contact_radius_mm: the contact surface's
            optical zone (its radius about the lens axis).
        pose: the lens's orientation.
    """

    front: EyeFront = field(default_factory=EyeFront)
    center_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    height_mm: float = 14.0
    front_radius_mm: float = 9.0
    central_radius_mm: float = 4.5
    contact_radius_mm: float = 5.8
    pose: LensPose = field(default_factory=LensPose)

    def __post_init__(self):
        self.center_mm = np.asarray(self.center_mm, float).reshape(3)

    # ----- frames
    @property
    def origin_mm(self) -> np.ndarray:
        """(3,) the lens frame's origin (the cornea's centre of curvature), eye frame."""
        return self.center_mm + np.array([0.0, 0.0, self.front.cornea_center_z_mm])

    @property
    def T_eye_lens(self) -> np.ndarray:
        """(4, 4) lens-frame points to eye-frame points."""
        T = np.eye(4)
        T[:3, :3] = self.pose.R_eye_lens
        T[:3, 3] = self.origin_mm
        return T

    @property
    def axis(self) -> np.ndarray:
        """(3,) the lens's axis (unit, out of the eye), eye frame."""
        return self.pose.R_eye_lens[:, 2]

    def _to_eye(self, p_lens: np.ndarray) -> np.ndarray:
        return np.asarray(p_lens, float) @ self.pose.R_eye_lens.T + self.origin_mm

    @property
    def front_z_lens(self) -> float:
        """The front face's height in the lens frame, mm."""
        return self.front.cornea_radius_mm + self.height_mm

    @property
    def pupil_z_lens(self) -> float:
        """The iris plane's height in the lens frame at rest, mm (the mirrors are placed for it)."""
        return self.front.iris_z_mm - self.front.cornea_center_z_mm

    # ----- mirrors, lens frame
    def _mirror_lens(self, spec: MirrorSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centre, normal (into the lens, up), slope and across unit vectors of a mirror, lens frame."""
        b = math.radians(spec.inclination_deg)
        phi = math.radians(spec.meridian_deg)
        u = np.array([math.cos(phi), math.sin(phi), 0.0])
        t = np.array([-math.sin(phi), math.cos(phi), 0.0])
        z = np.array([0.0, 0.0, 1.0])
        n = -math.sin(b) * u + math.cos(b) * z
        s = math.cos(b) * u + math.sin(b) * z
        # An axial ray (-z) reflects to (-sin 2b u + cos 2b z): from the centre it crosses the iris plane on the axis.
        height = self.pupil_z_lens + spec.radius_mm * (-math.cos(2 * b)) / math.sin(2 * b)
        return spec.radius_mm * u + height * z, n, s, t

    def mirror_plane(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Mirror ``name``'s plane in the eye frame: a point (3,) on it (its centre) and its unit normal (3,),
        pointing into the lens (towards the axis and the slit lamp)."""
        c, n, _, _ = self._mirror_lens(_spec(name))
        return self._to_eye(c), self.pose.R_eye_lens @ n

    def outline(self, name: str, segments: int = 48) -> np.ndarray:
        """The outline of a view in the eye frame, (K, 3), mm: a mirror's four corners (in order round it), or the
        central lens's circle on the front face (``segments`` points)."""
        if name == CENTRAL:
            a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
            r = self.central_radius_mm
            return self._to_eye(np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, self.front_z_lens)], 1))
        c, _, s, t = self._mirror_lens(_spec(name))
        h, w = _spec(name).length_mm / 2, _spec(name).width_mm / 2
        return self._to_eye(np.stack([c - h * s - w * t, c - h * s + w * t, c + h * s + w * t, c + h * s - w * t]))

    def meridian(self, name: str) -> np.ndarray:
        """(3,) unit vector, eye frame: mirror ``name``'s meridian (from the lens axis out towards its centre, in the
        plane across the lens axis)."""
        phi = math.radians(_spec(name).meridian_deg)
        return self.pose.R_eye_lens @ np.array([math.cos(phi), math.sin(phi), 0.0])

    def reflection(self, name: str) -> np.ndarray:
        """(4, 4) the reflection in mirror ``name``'s plane, eye frame: ``p -> p - 2 ((p - c) . n) n``."""
        c, n = self.mirror_plane(name)
        H = np.eye(4)
        H[:3, :3] -= 2.0 * np.outer(n, n)
        H[:3, 3] = 2.0 * np.dot(c, n) * n
        return H

    def mirror_view(self, name: str, T_eye_cam: np.ndarray) -> MirrorView:
        """The camera ``T_eye_cam`` (4x4, camera to eye; mrcal axes: x right, y down, z forward) as it sees through
        mirror ``name`` (see :class:`MirrorView`)."""
        T = np.asarray(T_eye_cam, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise LensError(f"mirror_view: T_eye_cam must be a finite 4x4 matrix, got shape {T.shape}")
        H = self.reflection(name)
        raw = H @ T
        m_cam = T[:3, :3].T @ self.meridian(name)
        m = m_cam[:2]
        if np.linalg.norm(m) < 1e-9:  # the camera looks along the meridian: any image direction will do
            m = np.array([0.0, 1.0])
        m = m / np.linalg.norm(m)
        F = np.eye(4)
        F[:2, :2] -= 2.0 * np.outer(m, m)
        return MirrorView(H, raw, raw @ F, m)

    # ----- tracing
    def trace(self, origin_mm: np.ndarray, direction: np.ndarray) -> Trace:
        """Trace a ray from ``origin_mm`` (3,) along ``direction`` (3,) (eye frame, mm) through the lens into the
        eye; see :class:`Trace`.

        The ray must cross the front face (within its radius); inside, the first of a mirror (within its outline)
        and the contact surface it meets decides the view; a mirror reflects it once, and it must then leave
        through the contact surface's optical zone. In the eye it must cross the iris plane inside the pupil, then
        it meets the retina sphere.

        Raises:
            LensError: a non-finite origin or a zero or non-finite direction.
        """
        o = np.asarray(origin_mm, float).reshape(3)
        d = np.asarray(direction, float).reshape(3)
        nd = np.linalg.norm(d)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d)) and nd > 0):
            raise LensError(f"trace: the ray needs a finite origin and direction, got {o.tolist()}, {d.tolist()}")
        d = d / nd
        R = self.pose.R_eye_lens
        ol, dl = R.T @ (o - self.origin_mm), R.T @ d  # lens frame
        pts: list[np.ndarray] = []
        if dl[2] >= 0 or ol[2] < self.front_z_lens:
            return self._stop("none", "off_lens", pts, d, 0.0)
        s = (ol[2] - self.front_z_lens) / -dl[2]
        entry = ol + s * dl
        pts.append(self._to_eye(entry))
        if math.hypot(entry[0], entry[1]) > self.front_radius_mm:
            return self._stop("none", "off_lens", pts, d, s)
        view, p, q, travelled = CENTRAL, entry, dl, s
        mirror_pt = None
        hit = self._first_mirror(p, q)
        t_contact = self._contact(p, q)
        if hit is not None and (t_contact is None or hit[1] < t_contact):
            spec, t_m, n = hit
            p = p + t_m * q
            travelled += t_m
            q = q - 2.0 * np.dot(q, n) * n
            view, mirror_pt = spec.name, self._to_eye(p)
            pts.append(mirror_pt)
            t_contact = self._contact(p, q)
        if t_contact is None:
            return self._stop("none", "off_lens", pts, R @ q, travelled)
        p = p + t_contact * q
        travelled += t_contact
        pts.append(self._to_eye(p))
        # In the eye frame from here on: the iris plane and the retina sphere do not move with the lens.
        pe, de = self._to_eye(p), R @ q
        rel = pe - self.center_mm
        if de[2] >= 0:
            return self._stop(view, "missed_retina", pts, de, travelled, mirror_pt)
        t_iris = (self.front.iris_z_mm - rel[2]) / de[2]
        if t_iris >= 0:
            at_iris = rel + t_iris * de
            pts.append(at_iris + self.center_mm)
            travelled_iris = travelled + t_iris
            if math.hypot(at_iris[0], at_iris[1]) > self.front.pupil_radius_mm:
                return self._stop(view, "iris", pts, de, travelled_iris, mirror_pt)
        hit_r = retina_hit(pe, de, self.center_mm, self.front.radius_mm)
        if hit_r is None:
            return self._stop(view, "missed_retina", pts, de, travelled, mirror_pt)
        point, t_r = hit_r
        if point[2] - self.center_mm[2] > self.front.iris_z_mm:
            return self._stop(view, "missed_retina", pts, de, travelled, mirror_pt)
        pts.append(point)
        return Trace(view, None, np.array(pts), point, de, travelled + t_r, mirror_pt)

    @staticmethod
    def _stop(view: str, reason: str, pts: list, d: np.ndarray, path: float, mirror_pt=None) -> Trace:
        return Trace(view, reason, np.array(pts).reshape(-1, 3), None, np.asarray(d, float), float(path), mirror_pt)

    def _first_mirror(self, p: np.ndarray, q: np.ndarray):
        """The first mirror the lens-frame ray ``p + t q`` (t > 0) meets inside its outline: (spec, t, normal)."""
        best = None
        for spec in MIRRORS:
            c, n, s_ax, t_ax = self._mirror_lens(spec)
            den = float(np.dot(q, n))
            if den >= 0:  # from behind, or along it: a mirror reflects from its face only
                continue
            t = float(np.dot(c - p, n)) / den
            if t <= 1e-9:
                continue
            x = p + t * q - c
            if abs(np.dot(x, s_ax)) <= spec.length_mm / 2 and abs(np.dot(x, t_ax)) <= spec.width_mm / 2:
                if best is None or t < best[1]:
                    best = (spec, t, n)
        return best

    def _contact(self, p: np.ndarray, q: np.ndarray) -> float | None:
        """Where the lens-frame ray leaves through the contact surface (the cornea's sphere about the origin, within
        the optical zone), as a distance along it, or None."""
        r = self.front.cornea_radius_mm
        b = float(np.dot(p, q))
        disc = b * b - (float(np.dot(p, p)) - r * r)
        if disc < 0:
            return None
        t = -b - math.sqrt(disc)  # entering the sphere from outside (the lens sits outside the cornea)
        if t <= 1e-9:
            return None
        x = p + t * q
        if x[2] <= 0 or math.hypot(x[0], x[1]) > self.contact_radius_mm:
            return None
        return t


def _spec(name: str) -> MirrorSpec:
    for m in MIRRORS:
        if m.name == name:
            return m
    raise LensError(f"no mirror {name!r} (mirrors: {', '.join(m.name for m in MIRRORS)})")


def retina_hit(origin_mm: np.ndarray, direction: np.ndarray, center_mm: np.ndarray,
               radius_mm: float) -> tuple[np.ndarray, float] | None:
    """Where a ray from ``origin_mm`` (3,) along the unit ``direction`` (3,) meets the retina sphere (``center_mm``,
    ``radius_mm``) from inside, eye frame, mm: (the point (3,), the distance along the ray), or None when it never
    does (it starts outside and misses the sphere).

    From inside the sphere the forward root is taken; from outside, the far side of the sphere (the ray passes in
    through the front of the eye and meets the retina opposite).
    """
    o = np.asarray(origin_mm, float) - np.asarray(center_mm, float)
    d = np.asarray(direction, float)
    b = float(np.dot(o, d))
    disc = b * b - (float(np.dot(o, o)) - radius_mm**2)
    if disc < 0:
        return None
    t = -b + math.sqrt(disc)
    if t <= 0:
        return None
    return o + t * d + np.asarray(center_mm, float), t


def reflect_points(H: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    """Points (..., 3) mapped by the 4x4 ``H`` (a mirror's :meth:`LensGeometry.reflection`), mm."""
    p = np.asarray(points_mm, float)
    return p @ H[:3, :3].T + H[:3, 3]
