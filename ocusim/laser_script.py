"""The scripted barrage of a photocoagulation exercise: the slit lamp's settings that aim the laser at a retina
point through the three-mirror lens (:func:`aim`), the burns a barrage plans (:func:`burn_width_mm`,
:func:`barrage_ring`), and the controls over time of a competent barrage (:func:`scripted_barrage`), which
``ocusim demo --mode photocoagulation`` runs (``training.cohorts`` plans its laser runs' rings with the same two).
"""

from __future__ import annotations

import math

import numpy as np

from ocusim.errors import ConfigError
from ocusim.laser_exercise import Exercise, Zones, sphere_point, tangent_basis

__all__ = ["PATTERN_POWER_FACTOR", "SCRIPT_LASER", "aim", "barrage_ring", "burn_width_mm", "configured_laser_note",
           "script_settings", "scripted_barrage"]

# The competent barrage's own laser: its single burns (a light to moderate grey-white burn of the thermal model, whose
# width spaces the barrage's ring), and its patterns' spots (PATTERN_DURATION_MS_SCRIPT at PATTERN_POWER_FACTOR times
# the single burns' power, one width apart). The script fires these whatever [controls] says: the configured
# settings (1000 mW, 500 ms, 500 um in a reviewer's file) would burn intense and wide, off the ring it plans, and
# the defaults would move every scripted run's burns (the cohorts', the demo's); configured_laser_note says so.
SCRIPT_LASER = {"laser_spot_um": 200.0, "laser_power_mw": 300.0, "laser_duration_ms": 150.0}
PATTERN_POWER_FACTOR = 2.2
PATTERN_DURATION_MS_SCRIPT = 20.0


def aim(geometry, base, target_mm: np.ndarray, tolerance_mm: float = 0.01):
    """Settings (``mechanical.slitlamp.SlitLampSettings``, from ``base``) whose beam lands on ``target_mm`` (3,)
    through the lens ``geometry`` (``mechanical.three_mirror.LensGeometry``) with the eye at rest, in focus: the
    central lens near the posterior pole, else the mirror opposite the target, the lens tilted on the cornea as
    needed. The beam stays along the slit lamp's axis (no micromanipulator tilt); the slit lamp's x, y are solved
    (Gauss-Newton) and its height set so that the unfolded path's focus lies on the retina; the microscope's
    stereo variator (``stereo_reduced``) is on through a mirror, and through the central lens where at full
    convergence one eye would look past the pupil, as a clinician sets it to see with both eyes.

    Returns:
        The settings, or None when no view reaches the target.
    """
    from mechanical.slitlamp import laser_beam
    from mechanical.three_mirror import LATITUDE_STOP_RAD, MIRRORS, LensPose

    c = geometry.center_mm
    q = (np.asarray(target_mm, float) - c) / geometry.front.radius_mm
    polar = math.degrees(math.acos(max(-1.0, min(1.0, -q[2]))))
    az = math.atan2(q[1], q[0])

    def wrap(a: float) -> float:
        return (a + math.pi) % (2 * math.pi) - math.pi

    candidates = []
    if polar < 18.0:
        candidates.append(("central", 0.0, 0.0, 0.0, np.asarray(target_mm, float)[:2] - c[:2]))
    for m in MIRRORS:
        spin = wrap(az + math.pi - math.radians(m.meridian_deg))
        for lat in np.linspace(0.0, LATITUDE_STOP_RAD, 9):
            for lon in (wrap(az), wrap(az + math.pi)):
                candidates.append((m.name, float(lat), lon if lat > 0 else 0.0, spin, None))
    found = []
    for view, lat, lon, spin, start in candidates:
        geometry.pose = LensPose(lat, lon, spin)
        if start is None:
            start = geometry.mirror_plane(view)[0][:2] - c[:2]
        xy = np.array(start, float)

        def land(v: np.ndarray, view=view):
            s = base.replace(x_mm=float(v[0] + c[0]), y_mm=float(v[1] + c[1]))
            b = laser_beam(s)
            tr = geometry.trace(b.origin_mm, b.direction)
            return (tr.retina_mm if tr.retina_mm is not None and tr.view == view else None), tr, b

        ok = False
        for _ in range(15):
            if not np.all(np.abs(xy) < 49.0):
                break
            p, tr, b = land(xy)
            if p is None:
                break
            err = p - target_mm
            if np.linalg.norm(err) < tolerance_mm:
                ok = True
                break
            J = np.empty((3, 2))
            for k in range(2):
                dv = np.zeros(2)
                dv[k] = 1e-3
                pk = land(xy + dv)[0]
                if pk is None:
                    break
                J[:, k] = (pk - p) / 1e-3
            else:
                xy = xy - np.linalg.lstsq(J, err, rcond=None)[0]
                continue
            break
        if not ok:
            continue
        s = base.replace(x_mm=float(xy[0] + c[0]), y_mm=float(xy[1] + c[1]), lens_latitude_rad=lat,
                         lens_longitude_rad=lon, lens_spin_rad=spin)
        z = s.z_mm - (tr.path_mm - b.focus_distance_mm)  # the path grows one for one with the lamp's height
        if not -45.0 <= z <= 45.0:
            continue
        # How far inside its view the beam passes: the margin a pattern or the patient's motion has.
        if view == "central":
            margin = geometry.front.pupil_radius_mm - float(np.hypot(*tr.points[-2][:2] - c[:2]))
        else:
            corners = geometry.outline(view)
            margin = min(_edge_distances(tr.mirror_point_mm, corners))
        # The stereo variator on where a clinician would: through a mirror (both eyes see the fundus through it),
        # and through the central lens where at full convergence an eye's line of sight would pass the iris.
        reduced = view != "central" or not _both_eyes_through_pupil(geometry, s.x_mm, s.y_mm, np.asarray(target_mm,
                                                                                                       float))
        found.append((margin, s.replace(z_mm=float(z), stereo_reduced=reduced)))
        if len(found) >= 12 or margin > 0.8:
            break
    if found:
        return max(found, key=lambda f: f[0])[1]
    return None


def _both_eyes_through_pupil(geometry, x_mm: float, y_mm: float, target_mm: np.ndarray,
                             margin_mm: float = 0.5) -> bool:
    """Whether both of the binocular's objectives at full convergence (``mechanical.slitlamp.stereo_base_mm``), the
    lamp at ``x_mm, y_mm`` and focused on ``target_mm`` (rig frame, the eye at rest), see it through the central
    lens's pupil with ``margin_mm`` to spare: their straight lines to it cross the iris plane inside the pupil."""
    from mechanical.slitlamp import WORKING_DISTANCE_MM, stereo_base_mm

    c, front = geometry.center_mm, geometry.front
    half = stereo_base_mm(False) / 2
    iris = c[2] + front.iris_z_mm
    for dx in (-half, half):
        eye = np.array([x_mm + dx, y_mm, target_mm[2] + WORKING_DISTANCE_MM])
        k = (iris - target_mm[2]) / (eye[2] - target_mm[2])
        q = target_mm + k * (eye - target_mm)
        if np.hypot(*(q[:2] - c[:2])) > front.pupil_radius_mm - margin_mm:
            return False
    return True


def burn_width_mm(settings) -> float:
    """The width (mm) of one burn of ``settings`` (``mechanical.slitlamp.SlitLampSettings``: its laser power, duration
    and spot) in the thermal model's default tissue: the whitened diameter, never less than the spot."""
    from biomech.laser import Exposure, ThermalModel, burn, slit_lamp_beam

    width = burn(ThermalModel(), Exposure(settings.laser_power_mw, settings.laser_duration_ms,
                                          slit_lamp_beam(settings.laser_spot_um, 0.0))).diameter_um * 1e-3
    return max(width, settings.laser_spot_um * 1e-3)


def barrage_ring(target_mm: np.ndarray, ring_radius_mm: float, width_mm: float, center_mm: np.ndarray,
                 radius_mm: float) -> np.ndarray:
    """(n, 3) the burns (rig frame, mm) of a barrage ring around ``target_mm`` (3,) on the retina's sphere (centre
    ``center_mm`` (3,), radius ``radius_mm``): ``n = max(6, int(2 pi ring_radius_mm / (1.75 width_mm)))`` points
    on the sphere, each ``ring_radius_mm`` of arc from the target, burn ``k`` at ``2 pi k / n`` about it from the
    direction ``target x z`` (``target x x`` for a target within 25.8 degrees of the poles): burns of ``width_mm``
    three quarters of a width apart, edge to edge.
    """
    n = max(6, int(2 * math.pi * ring_radius_mm / (1.75 * width_mm)))
    c = np.asarray(target_mm, float) - center_mm
    nrm = c / np.linalg.norm(c)
    a, b = tangent_basis(nrm)
    ang = ring_radius_mm / radius_mm
    out = np.empty((n, 3))
    for k in range(n):
        phi = 2 * math.pi * k / n
        out[k] = center_mm + radius_mm * (math.cos(ang) * nrm + math.sin(ang) * (math.cos(phi) * a + math.sin(phi) * b))
    return out


def _pattern_lands(geometry, s, zones: Zones, margin_mm: float) -> bool:
    """Whether every spot of the pattern of settings ``s`` lands where the pattern is aimed, the eye at rest: on the
    retina through the view its centre's beam passes (a spot of a pattern aimed through a mirror can pass the
    central lens instead, some 9 mm away, onto the disc), each in the target zone, ``margin_mm`` (a burn's radius and
    the patient's motion) clear of the fovea and the disc, and on no large vessel (``Zones.zone``)."""
    from biomech.laser import pattern_offsets_mm
    from mechanical.slitlamp import laser_beam
    from mechanical.three_mirror import LensPose

    geometry.pose = LensPose(s.lens_latitude_rad, s.lens_longitude_rad, s.lens_spin_rad)
    b = laser_beam(s)
    view = geometry.trace(b.origin_mm, b.direction).view
    for off in pattern_offsets_mm(s.pattern_rows, s.pattern_cols, s.pattern_spacing, s.laser_spot_um):
        b = laser_beam(s, off)
        tr = geometry.trace(b.origin_mm, b.direction)
        if tr.retina_mm is None or tr.view != view or zones.zone(tr.retina_mm, margin_mm) != "target":
            return False
    return True


def _edge_distances(p: np.ndarray, corners: np.ndarray) -> list[float]:
    """Distances (mm) from ``p`` (in the polygon's plane) to each edge line of the convex polygon ``corners``."""
    out = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=False):
        e = (b - a) / np.linalg.norm(b - a)
        v = p - a
        out.append(float(np.linalg.norm(v - np.dot(v, e) * e)))
    return out


def configured_laser_note(config) -> str | None:
    """The note a scripted run (``ocusim run --mode photocoagulation --script`` or ``--emulate``, ``ocusim demo --mode
    photocoagulation``) gives when ``config``'s ``[controls]`` sets a laser setting (spot, power, duration) other than
    the script's own (:data:`SCRIPT_LASER`): the script fires its own, and which configured keys it leaves unused
    (they start the slit lamp of a run driven by hand); None when no file or option set one that differs."""
    from ocusim.config import source_of

    unused = []
    for name, own in SCRIPT_LASER.items():
        src = source_of(config, "controls", name)
        value = float(getattr(config.controls, name))
        if src != "defaults" and value != own:
            unused.append(f"[controls] {name} = {value:g} ({src})")
    if not unused:
        return None
    own = SCRIPT_LASER
    return (f"the scripted barrage fires its own laser: single burns {own['laser_power_mw']:g} mW, "
            f"{own['laser_duration_ms']:g} ms, {own['laser_spot_um']:g} um spots; 3x3 patterns of "
            f"{PATTERN_DURATION_MS_SCRIPT:g} ms spots at {PATTERN_POWER_FACTOR:g} times that power (its competent "
            f"barrage is planned on them): {', '.join(unused)} not used (they start the slit lamp of a run by hand: "
            f"keys, a gamepad, the link)")


def script_settings():
    """The scripted barrage's slit lamp before its first aim (``mechanical.slitlamp.SlitLampSettings``): its own
    laser (:data:`SCRIPT_LASER`), a slit 6 mm wide and 12 mm high, the lamp at 0.9, magnification 8."""
    from mechanical.slitlamp import SlitLampSettings

    return SlitLampSettings(**SCRIPT_LASER, slit_width_mm=6.0, slit_height_mm=12.0, lamp=0.9, magnification=8.0)


def scripted_barrage(exercise: Exercise, geometry, zones: Zones, base=None, dwell_s: float = 0.45):
    """The controls of a competent barrage of ``exercise`` over time (``ocusim.stages.slitlamp.SlitLampScript``):
    for each barrage target a ring of single burns spaced three quarters of a burn width apart; for each panretinal
    target 3x3 patterns (20 ms spots, one width apart) and single burns between them, in rows across the zone,
    avoiding the fovea, the disc and large vessels: a pattern is fired only where each of its spots lands through the
    view it is aimed through, in the target, a spot's width clear of the fovea and the disc (the first place along its
    row that takes the 3x3, else one that takes a 2x2, else none in that row). Each shot: aim (the lamp moved and
    focused), then the pedal pressed ``dwell_s / 2`` later for the exposure. The laser is the script's own
    (:data:`SCRIPT_LASER`, unless ``base`` is given), not the configured ``[controls]``
    (:func:`configured_laser_note`).

    Raises:
        ConfigError: a target no view of the lens reaches.
    """
    from ocusim.stages.slitlamp import Keyframe, SlitLampScript

    base = script_settings() if base is None else base
    width = burn_width_mm(base)
    frames = [Keyframe(0.0, base.replace(fire=False))]
    t = 0.3
    r = zones.radius_mm

    def shoot(point: np.ndarray, settings) -> None:
        nonlocal t
        s = aim(geometry, settings, point)
        if s is None:
            return
        duration = s.laser_duration_ms * 1e-3 * (s.pattern_rows * s.pattern_cols) + 0.05
        frames.append(Keyframe(t, s))
        frames.append(Keyframe(t + dwell_s / 2, s.replace(fire=True)))
        frames.append(Keyframe(t + dwell_s / 2 + duration, s.replace(fire=False)))
        t += dwell_s + duration

    for target in exercise.targets:
        if target.kind == "barrage":
            ring = barrage_ring(target.center_mm, target.ring_radius_mm, width, zones.center_mm, r)
            for k, p in enumerate(ring):
                if aim(geometry, base, p) is None:
                    raise ConfigError(f"{exercise.source}: target {target.name!r}: the lens reaches no point of "
                                      f"its ring at {math.degrees(2 * math.pi * k / len(ring)):.0f} degrees")
                shoot(p, base)
        else:
            pattern = base.replace(pattern_rows=3, pattern_cols=3, pattern_spacing=1.0,
                                   laser_duration_ms=PATTERN_DURATION_MS_SCRIPT,
                                   laser_power_mw=min(2000.0, base.laser_power_mw * PATTERN_POWER_FACTOR))
            # a pattern where each of its spots lands where it is aimed (its view, the target, a spot's width clear of
            # the fovea and the disc): the first place along the row that takes the 3x3, else one that takes a 2x2
            spot = burn_width_mm(pattern)
            p0, p1 = target.polar_deg
            a0, a1 = target.azimuth_deg
            for az in np.linspace(a0 + 0.2 * (a1 - a0), a1 - 0.2 * (a1 - a0), 2):
                places = [sphere_point(float(polar), float(az), r, zones.center_mm)
                          for polar in np.linspace(p0 + 0.2 * (p1 - p0), p1 - 0.2 * (p1 - p0), 5)]
                places = [p for p in places if zones.zone(p, 1.5 * width) == "target"]
                fits = next(((p, kind) for kind in (pattern, pattern.replace(pattern_rows=2, pattern_cols=2))
                             for p in places if (s := aim(geometry, kind, p)) is not None
                             and _pattern_lands(geometry, s, zones, spot)), None)
                if fits is not None:
                    shoot(*fits)
            step = math.degrees(2.0 * width / r)
            for polar in (p0 + 0.25 * (p1 - p0), p1 - 0.25 * (p1 - p0)):
                for az in np.arange(a0 + step, a1 - step / 2, step * 2.5):
                    p = sphere_point(float(polar), float(az), r, zones.center_mm)
                    if zones.zone(p, width / 2) == "target":
                        shoot(p, base)
    return SlitLampScript(frames, f"script ({exercise.name})")
