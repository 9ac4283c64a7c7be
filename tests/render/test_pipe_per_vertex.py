"""The light pipe's terms per vertex on the retina far from it (RenderSettings.light_pipe_per_vertex_mm) against
the same view lit per fragment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from render.errors import SceneError

PX = (320, 240)


@pytest.fixture(scope="module")
def views(rig):
    """(scene, renderer) at :data:`PX` with the lamp's shadow, on software GL (the setting's default there)."""
    from render import EyeScene, Microscope, MicroscopeSettings, RenderSettings, StereoRenderer

    sc = EyeScene(rig, Microscope(MicroscopeSettings(*PX), rig.eye_radius_mm, rig.eye_center_mm), texture_px=1024)
    with StereoRenderer(sc, RenderSettings(shadows=True)) as r:
        if not r.software:
            pytest.skip("the per-vertex light pipe is the software GL's default; this GL is not one")
        yield sc, r


def _aim(sc, rig, polar_deg: float, azimuth_deg: float, distance_mm: float, tilt_deg: float) -> None:
    """The pipe's lamp ``distance_mm`` from the retina above the point at ``polar_deg``, ``azimuth_deg`` from the
    pole, aimed at the retina ``tilt_deg`` further out along the meridian."""
    from mechanical.maneuvers import retina_point

    R = rig.eye_radius_mm
    tip = retina_point(R, polar_deg, azimuth_deg, distance_mm)
    axis = retina_point(R, polar_deg + tilt_deg, azimuth_deg, 0.0) - tip
    sc.set_instrument("light_pipe", tip, axis / np.linalg.norm(axis))


def _pair(r, settings_far) -> tuple[dict, dict]:
    from dataclasses import replace

    base = r.settings
    r.settings = replace(base, light_pipe_per_vertex_mm=math.inf)
    exact = {k: v.copy() for k, v in r.render().items()}
    r.settings = replace(base, light_pipe_per_vertex_mm=settings_far)
    other = {k: v.copy() for k, v in r.render().items()}
    r.settings = base
    return exact, other


@pytest.mark.parametrize("polar, azimuth, tilt", [(10.0, 0.0, 0.0), (5.0, 45.0, 25.0), (20.0, 0.0, -30.0)])
def test_far_pipe_per_vertex_within_grey_levels(views, rig, polar, azimuth, tilt):
    """Just past the default distance (6 mm; 6.2 here) the view differs from the per-
    fragment one (the test compares something) by at most 5 grey levels anywhere (2 % of the range: a smooth error
    of the interpolated lobe) and a fifth of a level on average, both eyes, radial and tilted pipes."""
    from render.stereo import LIGHT_PIPE_PER_VERTEX_MM

    sc, r = views
    _aim(sc, rig, polar, azimuth, LIGHT_PIPE_PER_VERTEX_MM + 0.2, tilt)
    assert r.pipe_clearance_mm() >= LIGHT_PIPE_PER_VERTEX_MM
    exact, vertex = _pair(r, None)
    for eye in ("left", "right"):
        d = np.abs(exact[eye].astype(int) - vertex[eye].astype(int))
        assert d.any(), f"{eye}: the same picture: the pipe was not lit per vertex"
        assert d.max() <= 5, f"{eye}: a pixel off by {d.max()} grey levels"
        assert d.mean() <= 0.2, f"{eye}: mean difference {d.mean():.3f}"


def test_near_pipe_stays_per_fragment(views, rig):
    """Nearer than the distance the view is the per-fragment one, pixel for pixel (3 mm: per vertex it was off by
    up to 20 grey levels)."""
    sc, r = views
    _aim(sc, rig, 10.0, 0.0, 3.0, 0.0)
    assert r.pipe_clearance_mm() < 6.0
    exact, default = _pair(r, None)
    for eye in ("left", "right"):
        assert np.array_equal(exact[eye], default[eye])
    # The same pose lit per vertex (a distance below the pipe's) is not: the switch, not the pose, made them equal.
    _, vertex = _pair(r, 1.0)
    assert not np.array_equal(exact["left"], vertex["left"])


@pytest.mark.parametrize("value", [0.0, -2.0, float("nan"), "far"])
def test_bad_distance(views, value):
    from dataclasses import replace

    _, r = views
    base = r.settings
    with pytest.raises(SceneError, match="light_pipe_per_vertex_mm"):
        r.settings = replace(base, light_pipe_per_vertex_mm=value)
    assert r.settings == base
