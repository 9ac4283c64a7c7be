"""The microscope's views: one offscreen context, one scene, the stereo pair (or any number of views) a frame.

The lamp's shadow map depends on the light and the instruments, not on the eye that looks, so it is rendered once
a frame; the views are drawn stacked in one framebuffer and read back at once. Before each frame the retina's
written part, if any, is uploaded; the membrane's arrays are uploaded when they are set.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from render.errors import SceneError
from render.renderer import OffscreenGL
from render.scene import EyeScene
from render.tissue import MembraneSurface


@dataclass(frozen=True)
class RenderSettings:
    """How the views are drawn.

    Attributes:
        shadows: the lamp's shadow (spot-light shadow mapping).
        msaa_samples: multisampling (0 on the CPU; 4 is affordable on a GPU).
        shadow_map_px: the shadow map's side, pixels (1024: its texels about 0.05 mm on the retina, finer than the
            macular lens shows at 640 px).
        pupil_culling: draw only the retina patches the pupil can show; None chooses by renderer: on for software
            GL (llvmpipe, where fragments are dear), off on a GPU, where the culling's CPU cost outweighs the
            fragments it saves (on an H100 at 800x600: 10.8 ms a stereo frame with it, 7.7 ms without, measured
            before the draw loop went through ctypes).
        shadow_taps: depth comparisons over the soft shadow's penumbra, 4 (their square's size dithered: a
            grainy penumbra), 8 (two squares) or 16 (four turned squares: a smooth penumbra; on llvmpipe about a
            quarter more CPU a lit pass, README's Performance); None: 4 on software GL, 8 on a GPU.
        shadow_culling: draw the retina's patches that no caster's shadow can reach without the shadow's
            comparisons (:mod:`render.footprint`); None chooses by renderer: on for software GL, off on a GPU, where
            the footprint's read-back would stall the pipeline for fragments it does not wait on.
        chandelier_shadow_px: the chandelier's shadow map side (a power of two); below ``shadow_map_px`` it takes
            a pair of bilinear comparisons a fragment (mesh.frag's ``lit_one_tap``), its soft edge a texel of the
            coarser map (256 px: a texel about the width of its penumbra on the retina, 0.75 mm of fibre some
            15 mm from the tool's shaft); None: 256 on software GL, ``shadow_map_px`` (and the pipe's taps) on a
            GPU.
        chandelier_per_vertex: the chandelier's diffuse and specular terms on the retina worked out per vertex and
            interpolated (its shadow stays per fragment): a wide lamp some 15-25 mm from a mesh whose vertices lie
            about 0.3 mm apart; None: on for software GL (where the chandelier's per-fragment lighting was a seventh
            of a frame's CPU time), off on a GPU.
        light_pipe_per_vertex_mm: the light pipe's diffuse and specular terms on the retina (and the ILM) worked out
            per vertex and interpolated, as the chandelier's, in the frames where its lamp lies at least this far
            from the retina's sphere, mm (its shadow stays per fragment); ``math.inf``: never. The terms vary over
            the lamp's distance, the mesh's vertices lie about 0.48 mm apart (render.scene.RETINA_SPACING_MM): at
            6 mm no pixel of the view was off by more than 4 grey levels (5 mm: 7; 3 mm: 20), the mean by 0.03-0.07
            (five poses of the pipe, radial and tilted up to 30 degrees, 640x480). None:
            :data:`LIGHT_PIPE_PER_VERTEX_MM` on software GL (the light pipe's lighting of the retina per fragment
            was about 4 ms of CPU of a 50 ms live stereo frame at 640x480 on llvmpipe, LP_NUM_THREADS 1, load 4),
            never on a GPU.
        depth_of_field: blur each view by its circle of confusion about the microscope's focus
            (:mod:`render.dof`, the depth buffer read back).
        dof_method: :class:`render.dof.DepthOfField`'s method; None: ``half`` (the levels at half resolution,
            OpenCV) on software GL, ``kornia`` on a GPU when torch sees CUDA (else ``box``).
        parallel_dof: the views' depth of field on the CPU blurred at once, the first view's in a thread of the
            renderer's (the same images; the rasteriser's threads are idle while it runs).
    """

    shadows: bool = True
    msaa_samples: int = 0
    shadow_map_px: int = 1024
    pupil_culling: bool | None = None
    shadow_taps: int | None = None
    shadow_culling: bool | None = None
    chandelier_shadow_px: int | None = None
    chandelier_per_vertex: bool | None = None
    light_pipe_per_vertex_mm: float | None = None
    depth_of_field: bool = False
    dof_method: str | None = None
    parallel_dof: bool = True


COARSE_CHANDELIER_PX = 256  # the chandelier's shadow map on software GL (RenderSettings.chandelier_shadow_px)
SHADOW_TAPS = (4, 8, 16)  # RenderSettings.shadow_taps's choices
LIGHT_PIPE_PER_VERTEX_MM = 6.0  # RenderSettings.light_pipe_per_vertex_mm on software GL


def _software(name: str) -> bool:
    return any(soft in name.lower() for soft in ("llvmpipe", "softpipe", "swrast"))


class StereoRenderer:
    """Renders :class:`render.scene.EyeScene` from its cameras into numpy images.

    Args:
        scene: the scene (its ``draw_hints`` are handed to the renderer).
        settings: how to draw.

    Attributes:
        gl: the :class:`render.renderer.OffscreenGL` (context and passes).
        software: whether the GL is a CPU rasteriser.

    Raises:
        SceneError: shadow taps other than 4 or 8, an unknown depth-of-field method, a chandelier shadow map that
            is not a power of two.
    """

    def __init__(self, scene: EyeScene, settings: RenderSettings = RenderSettings()):
        from render.vitreous import speck_size_px

        ms = scene.microscope.settings
        self.scene = scene
        self.gl = OffscreenGL(ms.width, ms.height, settings.msaa_samples, settings.shadow_map_px)
        self.software = _software(self.gl.gl_renderer_name())
        self.gl.renderer.point_size_px = speck_size_px(ms.width)
        self._dof = None
        self._pool = None  # the depth of field's thread (made on first use)
        self.settings = settings

    @property
    def settings(self) -> RenderSettings:
        """How the views are drawn; setting it applies the shadow taps, the culling and the depth of field."""
        return self._settings

    @settings.setter
    def settings(self, settings: RenderSettings) -> None:
        from render.dof import DOF_METHODS, DepthOfField

        taps = settings.shadow_taps if settings.shadow_taps is not None else (4 if self.software else 8)
        if taps not in SHADOW_TAPS:
            raise SceneError(f"shadow_taps = {taps!r}: one of {', '.join(map(str, SHADOW_TAPS))}")
        pipe_mm = settings.light_pipe_per_vertex_mm
        if pipe_mm is None:
            pipe_mm = LIGHT_PIPE_PER_VERTEX_MM if self.software else math.inf
        try:
            pipe_mm = float(pipe_mm)
        except (TypeError, ValueError) as e:
            raise SceneError(f"light_pipe_per_vertex_mm = {pipe_mm!r}: a distance in mm (math.inf: never)") from e
        if not pipe_mm > 0.0:
            raise SceneError(f"light_pipe_per_vertex_mm = {pipe_mm}: must be a positive distance in mm (math.inf: "
                             "never)")
        method = settings.dof_method
        if method is None:
            method = "half" if self.software else "box"
            if not self.software:
                try:
                    import torch

                    method = "kornia" if torch.cuda.is_available() else "box"
                except ImportError:
                    method = "box"
        if method not in DOF_METHODS + ("kornia",):
            raise SceneError(f"dof_method {method!r}: one of {', '.join(DOF_METHODS + ('kornia',))}")
        self._settings = settings
        self._dof_method = method
        fr = self.gl.renderer
        fr.shadow_taps = taps
        fr.shadow_culling = self.software if settings.shadow_culling is None else bool(settings.shadow_culling)
        ch_px = settings.chandelier_shadow_px
        if ch_px is None:
            ch_px = COARSE_CHANDELIER_PX if self.software else settings.shadow_map_px
        if ch_px <= 0 or ch_px & (ch_px - 1):
            raise SceneError(f"chandelier_shadow_px = {ch_px}: must be a positive power of two")
        ch = self.scene.chandelier
        fr.coarse_lamps = {ch.light: ch_px} if ch is not None and ch_px < settings.shadow_map_px else {}
        per_vertex = self.software if settings.chandelier_per_vertex is None else settings.chandelier_per_vertex
        fr.gouraud_lamps = frozenset([ch.light]) if ch is not None and per_vertex else frozenset()
        self._gouraud_fixed = fr.gouraud_lamps
        self._pipe_vertex_mm = pipe_mm
        culling = settings.pupil_culling
        if culling is None:
            culling = self.software
        hints = self.scene.draw_hints
        self.gl.set_hints(hints if culling else replace(hints, cullers={}))
        if fr.msaa_samples != settings.msaa_samples:
            fr.msaa_samples = settings.msaa_samples
            fr._main_fb_dims = (None, None)
        if settings.depth_of_field:
            if self._dof is None or self._dof.method != method:
                self._dof = DepthOfField(method, device="cuda" if method == "kornia" else "cpu")
        else:
            self._dof = None

    @property
    def flags(self) -> int:
        """The pyrender render flags in use."""
        from pyrender.constants import RenderFlags

        return RenderFlags.SHADOWS_SPOT if self.settings.shadows else RenderFlags.NONE

    def pipe_clearance_mm(self) -> float:
        """How far the light pipe's lamp lies inside the retina's sphere, mm (the eye's radius less the lamp's
        distance from its centre); ``-inf`` when the pipe is not in the eye."""
        sc = self.scene
        node = sc.nodes.get(f"{sc.light_name}/lamp")
        if node is None or sc.light_name not in sc.posed:
            return -math.inf
        p = sc.scene.get_pose(node)[:3, 3]
        c = sc.scene.get_pose(sc.nodes["eye"])[:3, 3]
        return float(sc.anatomy.radius_mm - np.linalg.norm(p - c))

    def _choose_lighting(self) -> None:
        """The light pipe's terms per vertex on the dense meshes this frame when it is far enough from the
        retina (``settings.light_pipe_per_vertex_mm``)."""
        fr = self.gl.renderer
        lamp = getattr(self.scene, "lamp", None)
        far = lamp is not None and math.isfinite(self._pipe_vertex_mm) and \
            self.pipe_clearance_mm() >= self._pipe_vertex_mm
        fr.gouraud_lamps = self._gouraud_fixed | {lamp} if far else self._gouraud_fixed

    def _upload_retina(self) -> None:
        retina = self.scene.retina
        if retina.dirty is None:
            return
        x, y, w, h = region = retina.take_dirty()
        self.gl.update_texture(retina.texture, retina.texture.source[y:y + h, x:x + w], region)

    def render_eye(self, name: str, shadow_pass: bool = True) -> np.ndarray:
        """One view (H, W, 3) uint8 from camera ``name`` (``left``, ``right`` or an added view), blurred by the depth
        of field when it is on."""
        self.scene.use_camera(name)
        self._upload_retina()
        self._choose_lighting()
        image = self.gl.render(self.scene.scene, self.flags, shadow_pass=shadow_pass)
        return image if self._dof is None else self._defocus([name], [image])[0]

    def render(self) -> dict[str, np.ndarray]:
        """The stereo pair: ``{"left": (H, W, 3) uint8, "right": ...}``, drawn stacked in one framebuffer."""
        return self.render_views(("left", "right"))

    def render_views(self, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The views ``names`` (default: every camera of the scene, in ``scene.views`` order), drawn stacked in one
        framebuffer with one shadow pass: ``{name: (H, W, 3) uint8}``, row 0 at the top, the caller's to keep.

        Raises:
            SceneError: no views, a name twice, or one the scene has no camera of.
        """
        names = list(self.scene.views if names is None else names)
        if len(set(names)) != len(names):
            raise SceneError(f"render_views: a view named twice in {names}")
        nodes = []
        for name in names:
            node = self.scene.nodes.get(f"camera/{name}")
            if node is None or node.camera is None:
                raise SceneError(f"view {name!r}: none of that name ({', '.join(self.scene.views)})")
            nodes.append(node)
        self._upload_retina()
        self._choose_lighting()
        images = self.gl.render_views(self.scene.scene, self.flags, nodes)
        if self._dof is not None:
            images = self._defocus(names, images)
        return dict(zip(names, images, strict=True))

    def depth_mm(self, n_views: int = 2) -> list[np.ndarray]:
        """The last frame's depth along each view's optical axis (mm, (H, W) float32, row 0 at the top) of its
        first ``n_views`` views; the far clip plane where nothing was drawn."""
        from render.dof import linear_depth_mm

        self.gl.make_current()
        ms = self.scene.microscope
        return [linear_depth_mm(d, ms.znear_mm, ms.settings.zfar_mm) for d in self.gl.renderer.read_depth(n_views)]

    def _defocus(self, names: list[str], images: list[np.ndarray]) -> list[np.ndarray]:
        """Each microscope view blurred about the focus (views added with ``add_camera`` stay sharp)."""
        from render.dof import ThinLens

        ms = self.scene.microscope
        self.gl.make_current()
        buffers = self.gl.renderer.read_depth(len(names))
        near, far = ms.znear_mm, ms.settings.zfar_mm
        dof = self._dof
        jobs = []
        for k, name in enumerate(names):
            cam = ms.left if name == "left" else ms.right if name == "right" else None
            if cam is not None:
                jobs.append((k, ThinLens(ms.aperture_mm, ms.focus_mm, cam.fx)))
        out = list(images)
        if len(jobs) > 1 and self._dof_method != "kornia" and self.settings.parallel_dof:
            # The eyes blurred at once, the first in a thread of ours: OpenCV and numpy's large operations release
            # the GIL, and the rasteriser's threads are idle now (the frame is read back).
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(1, thread_name_prefix="ocusim-dof")
            (k0, lens0), rest = jobs[0], jobs[1:]
            first = self._pool.submit(dof.of_depth_buffer, images[k0], buffers[k0], near, far, lens0)
            try:
                for k, lens in rest:
                    out[k] = dof.of_depth_buffer(images[k], buffers[k], near, far, lens)
            finally:
                out[k0] = first.result()
            return out
        for k, lens in jobs:
            out[k] = dof.of_depth_buffer(images[k], buffers[k], near, far, lens)
        return out

    def segmentation(self, name: str, nodes: dict[str, tuple[int, int, int]]) -> np.ndarray:
        """Segmentation image (H, W, 3) uint8 from camera ``name`` of the named nodes (name -> RGB), others black,
        drawn without occlusion by anything else."""
        self.scene.use_camera(name)
        seg = {self.scene.nodes[k]: np.array(c) for k, c in nodes.items()}
        return self.gl.render_segmentation(self.scene.scene, seg)

    def set_membrane(self, surface: MembraneSurface | Mapping[str, Any] | None) -> None:
        """Draw the membrane ``surface`` (:class:`render.tissue.MembraneSurface`, eye frame: it turns with the eye;
        None hides it); its arrays are uploaded now, its triangles only when ``surface.topology`` changed. A
        ``SimState.tissue`` dict of rig-frame arrays is still taken (see :meth:`render.scene.EyeScene.set_membrane`).

        Raises:
            SceneError: see :func:`render.tissue.check_membrane`.
        """
        update = self.scene.set_membrane(surface)
        self._apply(update, self.scene.membrane)

    def set_vitreous(self, gel) -> None:
        """Draw the stained gel's specks of ``gel`` (:class:`render.vitreous.GelView`, eye frame; None: none);
        nothing shows unless ``scene.stain_vitreous(True)``."""
        update = self.scene.set_vitreous(gel)
        if update is not None:
            self.gl.update_mesh(*update)

    def set_ilm(self, surface: MembraneSurface | None) -> None:
        """Draw the internal limiting membrane ``surface`` (clear until stained: ``scene.stain_ilm``); as
        :meth:`set_membrane`."""
        self._apply(self.scene.set_ilm(surface), self.scene.ilm)

    def _apply(self, update, layer) -> None:
        if update is not None:
            self.gl.update_mesh(*update)
        if layer.shadow_update is not None:
            self.gl.update_mesh(*layer.shadow_update)
            layer.shadow_update = None

    def close(self) -> None:
        """Free the GL context (and end the depth of field's thread)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self.gl.close()

    def __enter__(self) -> StereoRenderer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
