"""What does not change between frames is not drawn or uploaded again, and the image is the same to the bit.

- A lamp whose casters, pose and beam are as they were keeps its shadow map and footprint
  (``FastRenderer.keep_still_shadows``): every frame of a sequence of states (nothing moved, the forceps moved,
  the light pipe moved, the flap's caster refilled, the eye turned with and without the flap, the tool changed,
  its jaw opened, a caster hidden) is drawn keeping what it may keep and again with every map redrawn; the two
  images are equal, pixel for pixel, and the maps were kept exactly where no caster or lamp changed.
- A membrane or gel handed over unchanged uploads nothing (``MembraneLayer.update``, ``VitreousLayer.update``
  return None), also after the caller changed its array in place and back; hidden and shown again it shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from render import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.maneuvers import retina_point  # noqa: E402
from render import EyeScene, Microscope, MicroscopeSettings, RenderSettings, StereoRenderer  # noqa: E402
from render.tissue import MembraneArrays, flap_disc  # noqa: E402


@dataclass
class Gel:
    positions_mm: np.ndarray
    rest_mm: np.ndarray
    spacing_mm: float


@pytest.fixture(scope="module")
def still(rig):
    """A renderer (shadows on) of the pupil view at 320x240, the light pipe and the forceps over the macula, a
    lifted flap (a screen-door caster) and stained specks."""
    sc = EyeScene(rig, Microscope(MicroscopeSettings(320, 240), rig.eye_radius_mm, rig.eye_center_mm),
                  texture_px=512)
    sc.stain_vitreous(True)
    with StereoRenderer(sc, RenderSettings(shadows=True)) as r:
        yield r


def _aim(sc, rig, name, polar, azimuth, lift, target=(0.0, 0.0, 0.0)):
    R = rig.eye_radius_mm
    tip = retina_point(R, polar, azimuth, lift)
    axis = retina_point(R, *target) - tip
    sc.set_instrument(name, tip, axis / np.linalg.norm(axis))


def test_still_shadow_maps_are_kept_and_the_image_is_the_same(still, rig):
    r = still
    sc, fr = r.scene, r.gl.renderer
    R = rig.eye_radius_mm
    _aim(sc, rig, sc.light_name, 12.0, 170.0, 6.0)
    _aim(sc, rig, sc.tool_name, 10.0, 20.0, 4.0, (2.0, 0.0, 0.0))
    r.set_membrane(flap_disc(R, lift_deg=60.0))
    r.set_membrane(flap_disc(R, lift_deg=60.0))  # the node made, then filled (its caster too)
    assert fr.keep_still_shadows and fr.shadow_culling  # llvmpipe: the footprints are kept too
    eye_turned = np.array([[np.cos(0.05), 0.0, np.sin(0.05)], [0.0, 1.0, 0.0], [-np.sin(0.05), 0.0, np.cos(0.05)]])
    other_tool = next(k for k in sc.kind_of if k != sc.tool_name and sc.kind_of[k] != sc.kind_of[sc.light_name])
    steps = [
        ("first frame", lambda: None, False),
        ("nothing moved", lambda: None, True),
        ("the forceps moved", lambda: _aim(sc, rig, sc.tool_name, 10.5, 22.0, 4.0, (2.0, 0.0, 0.0)), False),
        ("still again", lambda: None, True),
        ("the light pipe moved", lambda: _aim(sc, rig, sc.light_name, 12.0, 172.0, 6.0), False),
        ("the flap lifted further", lambda: r.set_membrane(flap_disc(R, lift_deg=80.0)), False),
        ("the flap handed over unchanged", lambda: r.set_membrane(flap_disc(R, lift_deg=80.0)), True),
        ("the eye turned, the flap's caster (in the eye's frame) with it", lambda: sc.set_eye(eye_turned), False),
        ("the flap hidden (a caster fewer)", lambda: r.set_membrane(None), False),
        ("the eye turned back: only receivers moved", lambda: sc.set_eye(np.eye(3)), True),
        ("the jaw opened", lambda: sc.set_jaw(0.8), False),
        ("another tool mounted", lambda: sc.set_tool(other_tool), False),
        ("the forceps back", lambda: sc.set_tool(next(k for k in sc.kind_of if sc.kind_of[k] == "forceps")), False),
        ("the light dimmed (its depths are the same)", lambda: sc.set_light(0.5), True),
    ]
    kept_where = []
    for what, change, keeps in steps:
        change()
        kept = fr.shadow_maps_kept
        fr.keep_still_shadows = True
        views = r.render()
        kept_where.append(fr.shadow_maps_kept > kept)
        fr.keep_still_shadows = False
        redrawn = r.render()  # every map and footprint drawn again from this state
        fr.keep_still_shadows = True
        for eye in ("left", "right"):
            assert np.array_equal(views[eye], redrawn[eye]), f"{what}: the {eye} view differs"
        assert views["left"].max() > 0, what
        assert kept_where[-1] == keeps, f"{what}: kept {kept_where[-1]}, expected {keeps}"
    assert sum(kept_where) == sum(k for *_, k in steps) > 0


def test_a_sheet_or_gel_handed_over_unchanged_uploads_nothing(still, rig):
    r = still
    sc = r.scene
    R = rig.eye_radius_mm
    _aim(sc, rig, sc.light_name, 12.0, 170.0, 6.0)
    flap = flap_disc(R, lift_deg=50.0)
    r.set_membrane(flap)
    before = r.render()
    same = MembraneArrays(flap.vertices_mm.copy(), flap.triangles.copy(), flap.detached.copy(), flap.topology)
    assert sc.set_membrane(same) is None and sc.membrane.shadow_update is None
    v = flap.vertices_mm
    v += 0.2  # the caller's array changed in place: a change, uploaded
    moved = sc.set_membrane(flap)
    assert moved is not None
    r.gl.update_mesh(*moved)
    r.gl.update_mesh(*sc.membrane.shadow_update)
    assert not np.array_equal(r.render()["left"], before["left"])
    v[...] = same.vertices_mm  # and back
    r.set_membrane(flap)
    assert np.array_equal(r.render()["left"], before["left"])
    sc.set_membrane(None)  # hidden, then the same sheet again: shown
    hidden = r.render()
    assert not np.array_equal(hidden["left"], before["left"])
    assert sc.set_membrane(same) is None
    assert np.array_equal(r.render()["left"], before["left"])

    s = 0.6
    g = np.arange(-3.0, 3.01, s)
    rest = np.stack(np.meshgrid(g, g, [-R + 3.0]), -1).reshape(-1, 3)
    pos = rest + np.random.default_rng(3).normal(0.0, 0.05, rest.shape)
    r.set_vitreous(Gel(pos, rest, s))
    with_gel = r.render()
    assert sc.set_vitreous(Gel(pos.copy(), rest.copy(), s)) is None  # the same specks: nothing to upload
    pos[:, 0] += 0.3
    assert sc.set_vitreous(Gel(pos, rest, s)) is not None  # moved in place: uploaded
    pos[:, 0] = rest[:, 0] + np.random.default_rng(3).normal(0.0, 0.05, rest.shape)[:, 0]  # and back
    r.set_vitreous(Gel(pos, rest, s))
    assert np.array_equal(r.render()["left"], with_gel["left"])
    sc.stain_vitreous(False)
    r.set_vitreous(Gel(pos, rest, s))
    assert sc.vitreous.mesh.is_visible is False
    sc.stain_vitreous(True)
    assert sc.set_vitreous(Gel(pos, rest, s)) is not None  # shown again: its specks handed over again
    assert sc.vitreous.mesh.is_visible
    keep = rest[:, 0] <= 0.0  # elements cut: the specks of the others stay (their placement is the rest's)
    from render.vitreous import speck_offsets

    carries, off = speck_offsets(rest[keep], s)
    np.testing.assert_array_equal(sc.vitreous.positions(Gel(pos[keep], rest[keep], s)),
                                  (pos[keep][carries] + off[carries]).astype(np.float32))
