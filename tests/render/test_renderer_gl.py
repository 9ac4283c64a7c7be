"""The renderer's GL plumbing: stacked views, frames owned by the caller, GL errors reported with where they
happened (offscreen EGL; Mesa llvmpipe on a CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from render.renderer import ensure_offscreen_platform

ensure_offscreen_platform()

from mechanical.maneuvers import retina_point  # noqa: E402
from render.microscope import Microscope, MicroscopeSettings  # noqa: E402
from render.scene import EyeScene  # noqa: E402
from render.stereo import RenderSettings, StereoRenderer  # noqa: E402


def _renderer(rig, width: int = 160, height: int = 120) -> StereoRenderer:
    scene = EyeScene(rig, Microscope(MicroscopeSettings(width, height), rig.eye_radius_mm, rig.eye_center_mm),
                     texture_px=256)
    R = rig.eye_radius_mm
    for trocar, name, tip in (("light", "light_pipe", retina_point(R, 16.0, 120.0, 5.0)),
                              ("tool", "forceps", retina_point(R, 3.0, 0.0, 1.5))):
        p = rig.trocars[trocar]
        scene.set_instrument(name, tip, (tip - p) / np.linalg.norm(tip - p))
    return StereoRenderer(scene, RenderSettings(shadows=True))


def _move_tool(r: StereoRenderer, rig, polar_deg: float) -> None:
    tip = retina_point(rig.eye_radius_mm, polar_deg, 30.0, 1.5)
    p = rig.trocars["tool"]
    r.scene.set_instrument("forceps", tip, (tip - p) / np.linalg.norm(tip - p))


def test_stacked_views_match_single_views(rig):
    # The pair is drawn into two stacked halves of one framebuffer and read back at once; each half must be the
    # image that view renders alone (in the first half), but for the odd edge pixel that the viewport's offset
    # rounds to the other side of its centre (fixed-point rasterisation).
    with _renderer(rig) as r:
        pair = r.render()
        for eye in ("left", "right"):
            alone = r.render_eye(eye)
            assert alone.shape == (120, 160, 3) and alone.flags.c_contiguous
            assert pair[eye].flags.c_contiguous
            diff = np.abs(pair[eye].astype(int) - alone).max(axis=2)
            assert (diff > 1).mean() < 1e-3 and diff.mean() < 0.05, (eye, np.count_nonzero(diff > 1))
        assert np.abs(pair["left"].astype(int) - pair["right"]).mean() > 1.0  # two viewpoints, not one twice


def test_frames_are_the_callers_and_memory_is_reused_once_released(rig):
    with _renderer(rig) as r:
        first = r.render()
        kept = {k: v.copy() for k, v in first.items()}
        _move_tool(r, rig, 10.0)
        second = r.render()
        # Rendering again changed nothing the caller holds, and the new frame shows the move.
        for k in kept:
            np.testing.assert_array_equal(first[k], kept[k])
        assert np.abs(second["left"].astype(int) - kept["left"]).mean() > 0.05
        assert first["left"].base is not second["left"].base
        # Once a frame's images are dropped, its memory serves a later frame.
        freed = first["left"].base.ctypes.data
        del first
        third = r.render()
        assert third["left"].base.ctypes.data == freed
        np.testing.assert_array_equal(third["left"], second["left"])  # same scene, same image


def test_gl_error_in_the_draw_path_names_the_pass(rig):
    with _renderer(rig, 64, 48) as r:
        r.render()
        r.settings = RenderSettings(shadows=False)
        r.render()  # every program compiled (a compile mid-pass is a PyOpenGL call: it would raise first)
        for p in r.gl.renderer.programs.programs.values():
            p.M = 987_654  # no such uniform location: glUniformMatrix4fv fails with GL_INVALID_OPERATION
        with pytest.raises(RuntimeError, match=r"OpenGL error 0x0502 in the lit pass of view 0 of frame 3"):
            r.render()
        r.settings = RenderSettings(shadows=True, shadow_culling=False)
        r.gl.renderer.keep_still_shadows = False  # the shadow map drawn again though nothing moved
        with pytest.raises(RuntimeError, match=r"OpenGL error 0x0502 in the shadow pass of frame 4"):
            r.render()
        r.settings = RenderSettings(shadows=True, shadow_culling=True)  # the footprints are drawn first
        with pytest.raises(RuntimeError, match=r"OpenGL error 0x0502 in the footprint pass of frame 5"):
            r.render()


def test_gl_debug_mode_names_the_call(rig, monkeypatch):
    monkeypatch.setenv("OCUSIM_GL_DEBUG", "1")
    with _renderer(rig, 64, 48) as r:
        r.render()
        # the lit programs only: the shadow pass's program is drawn through pyrender's own checked calls, and its
        # programs are shared with whatever ran before in the process (poisoning it made the test depend on order)
        fr = r.gl.renderer
        lit = {entry[1]._program_id for key, entry in fr.programs.primitive_programs.items() if key[-1] != "depth"}
        for pid in lit:
            fr.programs.programs[pid].M = 987_654
        with pytest.raises(RuntimeError, match=r"OpenGL error 0x0502 in glUniformMatrix4fv\(987654, 1, 1, "):
            r.render()


def test_a_failed_pass_leaves_gl_as_pyrender_expects(rig):
    # pyrender's segmentation pass runs in the same context after ours: a lit pass that fails half way must not
    # leave it with our clockwise front faces (it would cull the front of every mesh), blending or a bound program.
    from OpenGL import GL

    with _renderer(rig) as r:
        r.render()
        nodes = {"forceps/shaft": (255, 0, 0), "eye/retina": (0, 255, 0)}
        before = r.segmentation("left", nodes)
        fr = r.gl.renderer
        lit = {entry[1]._program_id for key, entry in fr.programs.primitive_programs.items() if key[-1] != "depth"}
        kept = {pid: fr.programs.programs[pid].M for pid in lit}
        for pid in lit:
            fr.programs.programs[pid].M = 987_654
        with pytest.raises(RuntimeError, match="in the lit pass of view 0"):
            r.render()
        for pid, loc in kept.items():
            fr.programs.programs[pid].M = loc
        assert GL.glGetIntegerv(GL.GL_FRONT_FACE) == GL.GL_CCW
        assert not GL.glIsEnabled(GL.GL_BLEND)
        assert GL.glGetIntegerv(GL.GL_CURRENT_PROGRAM) == 0
        np.testing.assert_array_equal(r.segmentation("left", nodes), before)
