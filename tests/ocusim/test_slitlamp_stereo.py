"""The slit lamp's stereo variator (SlitLampSettings.stereo_reduced): through a mirror of the contact lens the fundus
lies some 40 mm behind the mirror's edge, so at the binocular's full convergence the two eyes' lines of sight to one
point of the fundus are further apart there than the mirror is wide; with the variator both pass through it. Each
eye sees the aiming spot exactly where its own line of sight to the spot's mirror image crosses the mirror inside
its outline and, reflected, passes the pupil: worked out here with plane geometry, against what the renderer draws
(``render.slitlamp.SlitLampFrame.aim_px``), for the shots through a mirror of the scripted barrage's ring: with the
variator on (as the script aims) both eyes see most of them, with it off few."""

from __future__ import annotations

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.default_rig import build_default_rig  # noqa: E402
from mechanical.slitlamp import WORKING_DISTANCE_MM, laser_beam  # noqa: E402
from mechanical.three_mirror import EyeFront, LensGeometry, LensPose  # noqa: E402
from ocusim.laser_exercise import load_exercise  # noqa: E402
from ocusim.laser_script import aim, barrage_ring, burn_width_mm, script_settings  # noqa: E402
from ocusim.stages.slitlamp_view import STEREO_BASE_MM, STEREO_REDUCED_BASE_MM, draw_views  # noqa: E402
from render.slitlamp import SlitLampRenderer, SlitLampSettings, lens_views  # noqa: E402

MARGIN_MM = 0.3  # a line of sight this near an edge (the mirror's, the pupil's) is not predicted either way


def _inside(q: np.ndarray, poly: np.ndarray, normal: np.ndarray) -> float:
    """The signed distance (mm, > 0 inside) of ``q`` in the plane of the convex polygon ``poly`` (N, 3) from its
    nearest edge."""
    c = poly.mean(axis=0)
    best = np.inf
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        e = (b - a) / np.linalg.norm(b - a)
        inward = np.cross(normal, e)
        if inward @ (c - a) < 0:
            inward = -inward
        best = min(best, float((q - a) @ inward))
    return best


def _predicted(eye_mm, point_mm, mirror, front_mm, anatomy) -> bool | None:
    """Whether an eye at ``eye_mm`` sees ``point_mm`` (world) through ``mirror``: its line of sight to the point's
    mirror image crosses the lens's front face (``front_mm``, its outline) and the mirror inside their outlines and,
    reflected, passes the pupil. None when it passes within :data:`MARGIN_MM` of an edge."""
    image = mirror.reflect(point_mm)
    d = image - eye_mm

    def crossing(point, normal):
        return eye_mm + ((point - eye_mm) @ normal) / (d @ normal) * d

    q = crossing(mirror.point_mm, mirror.normal)
    in_mirror = _inside(q, mirror.outline_mm, mirror.normal)
    n = np.cross(front_mm[1] - front_mm[0], front_mm[2] - front_mm[0])
    n /= np.linalg.norm(n)
    in_front = _inside(crossing(front_mm[0], n), front_mm, n)
    # reflected at q towards the point: where it crosses the iris plane
    u = point_mm - q
    k = (anatomy.iris_z_mm - q[2]) / u[2]
    in_pupil = anatomy.pupil_radius_mm - float(np.hypot(*(q + k * u)[:2]))
    if min(abs(in_mirror), abs(in_front), abs(in_pupil)) < MARGIN_MM:
        return None
    return in_mirror > 0 and in_front > 0 and in_pupil > 0


@pytest.fixture(scope="module")
def scene():
    """The built-in exercise's barrage ring, each burn aimed as the scripted barrage aims it
    (``ocusim.laser_script.aim``: through the mirror opposite, the variator on)."""
    rig = build_default_rig()
    c = np.asarray(rig.eye_center_mm, float)
    radius = float(rig.eye_radius_mm)
    geometry = LensGeometry(EyeFront.for_radius(radius), c)
    exercise = load_exercise(None, radius, c)
    base = script_settings()
    target = next(t for t in exercise.targets if t.kind == "barrage")
    ring = barrage_ring(target.center_mm, target.ring_radius_mm, burn_width_mm(base), c, radius)
    shots = [s for s in (aim(geometry, base, p) for p in ring[:8]) if s is not None]
    with SlitLampRenderer(settings=SlitLampSettings(320, 240, 1024)) as r:
        yield r, geometry, c, shots


def test_both_eyes_see_the_aiming_spot_through_a_mirror_with_the_stereo_variator_only(scene):
    r, geometry, c, shots = scene
    assert len(shots) >= 6 and all(s.stereo_reduced for s in shots)  # aimed through a mirror, the variator on
    seen = {True: [], False: []}
    checked = 0
    for s in shots:
        geometry.pose = LensPose(s.lens_latitude_rad, s.lens_longitude_rad, s.lens_spin_rad)
        beam = laser_beam(s, None)
        tr = geometry.trace(beam.origin_mm, beam.direction)
        assert tr.retina_mm is not None and tr.view != "central"
        T = np.eye(4)
        T[:3, 3] = -c
        mirrors, _, front = lens_views(geometry, T)
        mirror = next(m for m in mirrors if m.name == tr.view)
        point = tr.retina_mm - c
        for reduced in (True, False):
            info = {}
            draw_views(r, geometry, c, s.replace(stereo_reduced=reduced), np.eye(4), info)
            base = STEREO_REDUCED_BASE_MM if reduced else STEREO_BASE_MM
            both = []
            for side, dx in (("left", -base / 2), ("right", base / 2)):
                eye = np.array([s.x_mm - c[0] + dx, s.y_mm - c[1], s.z_mm - c[2] + WORKING_DISTANCE_MM])
                want = _predicted(eye, point, mirror, front, r.anatomy)
                if want is not None:
                    assert info["aim_seen"][side] == want, (s, reduced, side)
                    checked += 1
                both.append(info["aim_seen"][side])
            seen[reduced].append(all(both))
    assert checked >= 16
    assert sum(seen[True]) >= len(seen[True]) * 3 // 4  # (the script's aim keeps 0.8 mm inside the mirror, not more)
    assert sum(seen[False]) <= len(seen[False]) // 4


@pytest.mark.parametrize(("polar", "azimuth"), [(0.0, 0.0), (4.0, 90.0), (6.0, 200.0), (10.0, 300.0)])
def test_through_the_central_lens_the_variator_is_left_off_only_where_both_eyes_see_the_spot(scene, polar, azimuth):
    """The script's aim through the central lens keeps full convergence only where both eyes' lines of sight pass the
    pupil: there both eyes see the aiming spot as drawn; where it turns the variator on, both see it with it."""
    from ocusim.laser_exercise import sphere_point

    r, geometry, c, _ = scene
    s = aim(geometry, script_settings(), sphere_point(polar, azimuth, 12.0, c))
    geometry.pose = LensPose(s.lens_latitude_rad, s.lens_longitude_rad, s.lens_spin_rad)
    tr = geometry.trace(*(lambda b: (b.origin_mm, b.direction))(laser_beam(s, None)))
    assert tr.view == "central"
    info = {}
    draw_views(r, geometry, c, s, np.eye(4), info)
    assert info["aim_seen"] == {"left": True, "right": True}, (polar, azimuth, s.stereo_reduced)
