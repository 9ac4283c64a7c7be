"""The offscreen GL renderer: an EGL context and a pyrender renderer trimmed for a stereo pair at interactive rates.

pyrender's stock ``OffscreenRenderer`` measured about 340 ms a view at 800x600 with spot shadows on Mesa llvmpipe
(about 1.5 stereo frames/s). Where that time goes, and what this renderer does instead (``ocusim bench render``
shows each one's share):

- a 4x multisampled framebuffer, resolved by a blit every view: samples are a setting here, 0 on the CPU;
- a 2048x2048 shadow map rendered from every mesh, once per view, so twice per stereo frame: here once per stereo
  frame (the light and the geometry are the same for both eyes), at ``shadow_map_px`` (1024 by default), and only
  from the meshes that cast shadows (the instruments; the eye shell receives them but never shadows itself from a
  light inside it);
- a 3x3 PCF of bilinear shadow taps (36 depth fetches a fragment) and a full PBR BRDF: our shaders
  (``render/shaders``) take 4 fetches and a Blinn-Phong lobe;
- the depth buffer read back and linearised in numpy for every view though nobody asked for it: colour only here;
- a per-vertex matrix inverse for normals: poses are rigid, so the rotation part is used.

Scenes are plain pyrender data (:class:`pyrender.Scene`, nodes, meshes, lights, cameras); the renderer owns the GL
state and uploads a mesh once, when it first appears. OpenGL is imported only here, inside functions, so
``import render`` works on a machine with no display.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

SHADER_DIR = Path(__file__).with_name("shaders")
MAX_LIGHTS_PER_KIND = 2  # directional, spot and point lights each


def ensure_offscreen_platform() -> str:
    """Select PyOpenGL's offscreen platform (``egl`` unless ``PYOPENGL_PLATFORM`` names ``osmesa``) and return it.

    Raises:
        RuntimeError: OpenGL was already imported for another platform (PyOpenGL fixes it at import).
    """
    if "PYOPENGL_PLATFORM" not in os.environ and "OpenGL" in sys.modules:
        raise RuntimeError("OpenGL was imported before render chose its platform: set PYOPENGL_PLATFORM=egl "
                           "(or osmesa) before importing OpenGL, or import render's renderer first")
    platform = os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if platform not in ("egl", "osmesa"):
        raise RuntimeError(f"PYOPENGL_PLATFORM={platform!r}: offscreen rendering needs egl or osmesa")
    return platform


def _renderer_class() -> type:
    """The pyrender ``Renderer`` subclass (built lazily: pyrender imports OpenGL)."""
    import pyrender
    from OpenGL import GL
    from pyrender.constants import RenderFlags
    from pyrender.shader_program import ShaderProgramCache

    class _ShaderCache(ShaderProgramCache):
        """Our shaders where we have them (forward and shadow passes), pyrender's for the rest (segmentation)."""

        own = True  # False: pyrender's stock shaders (the benchmark's comparison)

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            def pick(name):
                if name is None:
                    return None
                ours = SHADER_DIR / name
                if not self.own:
                    return str(Path(pyrender.__file__).with_name("shaders") / name)
                return str(ours) if ours.exists() else str(Path(pyrender.__file__).with_name("shaders") / name)

            return super().get_program(pick(vertex_shader), pick(fragment_shader), pick(geometry_shader), defines)

    class FastRenderer(pyrender.Renderer):
        """pyrender's renderer with settable multisampling and shadow-map size, one shadow pass per stereo frame,
        shadow casters chosen, fixed light clip planes and colour-only readback."""

        def __init__(self, width: int, height: int, msaa_samples: int, shadow_map_px: int):
            super().__init__(width, height)
            self._program_cache = _ShaderCache()
            self.msaa_samples = int(msaa_samples)
            self.shadow_map_px = int(shadow_map_px)
            self.shadow_casters: set | None = None
            self.light_clip_mm: dict[int, tuple[float, float]] = {}
            self.read_depth = False
            self.readback_rgba = True
            self.draw_order: dict | None = None
            self._compare_textures: set[int] = set()
            self.last_depth: np.ndarray | None = None

        # -- passes ---------------------------------------------------------------------------------------------
        def render_view(self, scene, flags: int, shadow_pass: bool) -> np.ndarray:
            """Render one view into the offscreen framebuffer and return its colour (H, W, 3) uint8."""
            for light in scene.lights:
                if isinstance(light, pyrender.SpotLight) and light.shadow_texture is None:
                    light._generate_shadow_texture(size=self.shadow_map_px)
            self._update_context(scene, flags)
            for light in scene.lights:
                tex = getattr(light, "shadow_texture", None)
                if tex is not None and tex._texid not in self._compare_textures:
                    self._setup_shadow_texture(tex)
            if shadow_pass and flags & RenderFlags.SHADOWS_SPOT:
                for ln in scene.spot_light_nodes:
                    self._shadow_pass(scene, ln)
            return self._forward_pass(scene, flags | RenderFlags.OFFSCREEN)

        def _setup_shadow_texture(self, tex) -> None:
            # Hardware depth comparison with bilinear filtering: a 2x2 PCF in one fetch. Outside the map the
            # border (depth 1) compares as lit.
            tex._bind()
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_COMPARE_MODE, GL.GL_COMPARE_REF_TO_TEXTURE)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_COMPARE_FUNC, GL.GL_LEQUAL)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_S, GL.GL_CLAMP_TO_BORDER)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_T, GL.GL_CLAMP_TO_BORDER)
            GL.glTexParameterfv(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_BORDER_COLOR, np.ones(4, np.float32))
            tex._unbind()
            self._compare_textures.add(tex._texid)

        def _shadow_pass(self, scene, light_node) -> None:
            light = light_node.light
            if self._shadow_fb is None:
                self._shadow_fb = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._shadow_fb)
            light.shadow_texture._bind()
            light.shadow_texture._bind_as_depth_attachment()
            GL.glDrawBuffer(GL.GL_NONE)
            GL.glReadBuffer(GL.GL_NONE)
            size = light.shadow_texture.width
            GL.glViewport(0, 0, size, size)
            GL.glClear(GL.GL_DEPTH_BUFFER_BIT)
            GL.glEnable(GL.GL_DEPTH_TEST)
            GL.glDepthMask(GL.GL_TRUE)
            GL.glDepthFunc(GL.GL_LESS)
            GL.glDisable(GL.GL_CULL_FACE)
            GL.glDisable(GL.GL_BLEND)
            # Slope-scaled bias against shadow acne on grazing surfaces.
            GL.glEnable(GL.GL_POLYGON_OFFSET_FILL)
            GL.glPolygonOffset(1.5, 4.0)
            V, P = self._get_light_cam_matrices(scene, light_node, 0)
            program = None
            for node in scene.mesh_nodes:
                mesh = node.mesh
                if not mesh.is_visible or mesh.is_transparent:
                    continue
                if self.shadow_casters is not None and mesh not in self.shadow_casters:
                    continue
                pose = scene.get_pose(node)
                for primitive in mesh.primitives:
                    program = self._get_primitive_program(primitive, 0, 0)
                    program._bind()
                    program.set_uniform("V", V)
                    program.set_uniform("P", P)
                    program.set_uniform("M", pose)
                    primitive._bind()
                    n = primitive.indices.size if primitive.indices is not None else len(primitive.positions)
                    if primitive.indices is not None:
                        GL.glDrawElementsInstanced(primitive.mode, n, GL.GL_UNSIGNED_INT, GL.ctypes.c_void_p(0), 1)
                    else:
                        GL.glDrawArraysInstanced(primitive.mode, 0, n, 1)
                    primitive._unbind()
            if program is not None:
                program._unbind()
            GL.glDisable(GL.GL_POLYGON_OFFSET_FILL)

        def _get_light_cam_matrices(self, scene, light_node, flags):
            # Fixed clip planes per light (pyrender scales them with the scene's bounding box, which moves with the
            # instruments): stable shadow depth precision from frame to frame.
            light = light_node.light
            near, far = self.light_clip_mm.get(id(light), (0.2, 50.0))
            fov = min(2.0 * light.outerConeAngle + 0.1, np.pi - 0.05)
            f = 1.0 / np.tan(fov / 2.0)
            P = np.zeros((4, 4))
            P[0, 0] = P[1, 1] = f
            P[2, 2] = (far + near) / (near - far)
            P[2, 3] = 2.0 * far * near / (near - far)
            P[3, 2] = -1.0
            V = np.linalg.inv(scene.get_pose(light_node))
            return V, P

        def _sorted_mesh_nodes(self, scene):
            # pyrender draws opaque meshes far to near, the most overdraw there is. Opaque ones go first in the
            # given order (occluders such as the iris before the retina behind them, so early depth tests reject
            # hidden fragments), then the translucent ones far to near.
            order = self.draw_order or {}
            cam = scene.get_pose(scene.main_camera_node)[:3, 3]
            solid, clear = [], []
            for node in scene.mesh_nodes:
                (clear if node.mesh.is_transparent else solid).append(node)

            def dist(n):
                return float(np.linalg.norm(scene.get_pose(n)[:3, 3] - cam))

            solid.sort(key=lambda n: (order.get(n.name, 0), dist(n)))
            clear.sort(key=lambda n: -dist(n))
            return solid + clear

        def _compute_max_n_lights(self, flags):
            # pyrender sizes the light arrays by the free texture units (26 spot lights with shadows), and every
            # fragment then carries 26 shadow samplers; our scenes have one lamp.
            return [MAX_LIGHTS_PER_KIND] * 3

        # -- framebuffer ------------------------------------------------------------------------------------------
        def _configure_main_framebuffer(self):
            dims = (self.viewport_width, self.viewport_height)
            if self._main_fb is not None and self._main_fb_dims == dims:
                return
            self._delete_main_framebuffer()
            w, h = dims
            self._main_cb, self._main_db = GL.glGenRenderbuffers(2)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_cb)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA8, w, h)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_db)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT24, w, h)
            self._main_fb = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
            GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER,
                                         self._main_cb)
            GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER,
                                         self._main_db)
            if self.msaa_samples > 0:
                self._main_cb_ms, self._main_db_ms = GL.glGenRenderbuffers(2)
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_cb_ms)
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, self.msaa_samples, GL.GL_RGBA8, w, h)
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_db_ms)
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, self.msaa_samples,
                                                    GL.GL_DEPTH_COMPONENT24, w, h)
                self._main_fb_ms = GL.glGenFramebuffers(1)
                GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb_ms)
                GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER,
                                             self._main_cb_ms)
                GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER,
                                             self._main_db_ms)
            else:
                self._main_fb_ms = self._main_fb
            self._main_fb_dims = dims

        def _delete_main_framebuffer(self):
            fbs = {x for x in (self._main_fb, self._main_fb_ms) if x is not None}
            rbs = [x for x in (self._main_cb, self._main_db, self._main_cb_ms, self._main_db_ms) if x is not None]
            if fbs:
                GL.glDeleteFramebuffers(len(fbs), list(fbs))
            if rbs:
                GL.glDeleteRenderbuffers(len(rbs), rbs)
            self._main_fb = self._main_cb = self._main_db = None
            self._main_fb_ms = self._main_cb_ms = self._main_db_ms = None
            self._main_fb_dims = (None, None)

        def _read_main_framebuffer(self, scene, flags):
            w, h = self._main_fb_dims
            if self._main_fb_ms != self._main_fb:
                GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
                GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
                bits = GL.GL_COLOR_BUFFER_BIT | (GL.GL_DEPTH_BUFFER_BIT if self.read_depth else 0)
                GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, bits, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
            GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
            if self.readback_rgba:
                # The framebuffer's own layout: a copy, where RGB asks the driver to repack every pixel.
                buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
                color = np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 4)[::-1, :, :3]
            else:
                buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
                color = np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)[::-1]
            if self.read_depth:
                z = np.frombuffer(GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT),
                                  dtype=np.float32).reshape(h, w)[::-1]
                cam = scene.main_camera_node.camera
                n, f = cam.znear, cam.zfar
                ndc = 2.0 * z - 1.0
                depth = (2.0 * n * f) / (f + n - ndc * (f - n))
                self.last_depth = np.where(z >= 1.0, 0.0, depth).astype(np.float32)
            return np.ascontiguousarray(color)

    return FastRenderer


class OffscreenGL:
    """An offscreen GL context (EGL on a GPU or on Mesa llvmpipe; OSMesa if ``PYOPENGL_PLATFORM=osmesa``) and the
    renderer that draws pyrender scenes into it.

    Args:
        width, height: image size per view, pixels.
        msaa_samples: multisampling (0: none; 4 is pyrender's default, affordable on a GPU).
        shadow_map_px: spot-light shadow-map side, pixels (a power of two).

    The EGL device is ``EGL_DEVICE_ID`` (default 0), as in pyrender.
    """

    def __init__(self, width: int, height: int, msaa_samples: int = 0, shadow_map_px: int = 1024):
        if width <= 0 or height <= 0:
            raise ValueError(f"image size {width}x{height}: must be positive")
        if shadow_map_px <= 0 or shadow_map_px & (shadow_map_px - 1):
            raise ValueError(f"shadow_map_px = {shadow_map_px}: must be a positive power of two")
        platform = ensure_offscreen_platform()
        if platform == "egl":
            from pyrender.platforms import egl

            device = egl.get_device_by_index(int(os.environ.get("EGL_DEVICE_ID", "0")))
            self._platform = egl.EGLPlatform(width, height, device=device)
        else:
            from pyrender.platforms.osmesa import OSMesaPlatform

            self._platform = OSMesaPlatform(width, height)
        self._platform.init_context()
        self._platform.make_current()
        self.renderer: Any = _renderer_class()(width, height, msaa_samples, shadow_map_px)
        self.width, self.height = width, height

    def gl_renderer_name(self) -> str:
        """The GL_RENDERER string (``llvmpipe (...)`` on the CPU, the GPU's name otherwise)."""
        from OpenGL import GL

        self._platform.make_current()
        return GL.glGetString(GL.GL_RENDERER).decode()

    def make_current(self) -> None:
        """Make this context current (before uploading buffers by hand)."""
        self._platform.make_current()

    def render(self, scene: Any, flags: int, shadow_pass: bool = True) -> np.ndarray:
        """Render ``scene`` from its main camera; colour (H, W, 3) uint8, row 0 at the top."""
        self._platform.make_current()
        return self.renderer.render_view(scene, flags, shadow_pass)

    def render_segmentation(self, scene: Any, seg_node_map: dict) -> np.ndarray:
        """A segmentation image (H, W, 3) uint8 of the nodes in ``seg_node_map`` (node -> RGB), others black."""
        from pyrender.constants import RenderFlags

        self._platform.make_current()
        self.renderer._update_context(scene, RenderFlags.SEG)
        return self.renderer._forward_pass(scene, RenderFlags.SEG | RenderFlags.OFFSCREEN, seg_node_map=seg_node_map)

    def close(self) -> None:
        """Free the GL resources and the context."""
        if self._platform is None:
            return
        self._platform.make_current()
        self.renderer.delete()
        self._platform.delete_context()
        self._platform = None

    def __enter__(self) -> OffscreenGL:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
