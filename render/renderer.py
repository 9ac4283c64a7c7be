"""The offscreen GL renderer: an EGL context and a lean forward pass for a stereo pair at interactive rates.

pyrender's stock ``OffscreenRenderer`` measured about 340 ms a view at 800x600 with spot shadows on Mesa llvmpipe
(about 1.5 stereo frames/s). On a CPU rasteriser the fragment shader is the cost that counts, then the pixels
drawn twice; where that time went, and what this renderer does instead (``ocusim bench render`` shows each one's
share):

- a 4x multisampled framebuffer, resolved by a blit every view: samples are a setting here, 0 on the CPU;
- a 2048x2048 shadow map rendered from every mesh, once per view, so twice per stereo frame: here once per stereo
  frame (the light and the geometry are the same for both eyes), at ``shadow_map_px`` (512 by default), and only
  from the meshes that cast shadows (the instruments; the eye shell receives them but never shadows itself from a
  light inside it);
- a full PBR BRDF per fragment with a 3x3 PCF of bilinear shadow taps (36 depth fetches) for each of 26 possible
  spot lights: our shaders (``render/shaders``) are compiled for the lamps that are on, take one hardware depth
  comparison with bilinear filtering (a 2x2 PCF in one fetch) at a shadow coordinate interpolated from the
  vertices, and a Blinn-Phong lobe compiled in for glossy materials only (a CPU rasteriser runs both sides of a
  branch); the large meshes that no lamp lights to a sharp spot (``vertex_lit``: iris, sclera, lens rim) are lit
  per vertex, and those that face away from every lamp (``unshadowed``) skip the shadow fetch;
- opaque meshes drawn far to near with blending on: here without blending, in the scene's ``draw_order``
  (instruments, then the iris, then the retina behind it), so the depth test rejects hidden fragments before they
  are shaded; and the retina seen only through the pupil: per view, only the patches the pupil can show are drawn
  (``cullers``, :mod:`render.culling`);
- two views, each with its own framebuffer set-up, clear and readback, the CPU rasteriser idle while the next view
  is prepared: here side by side in one framebuffer (``render_views``), each flushed before the next is set up;
- uniforms looked up by name and set one call each, per draw: locations are cached, per-view values set once per
  program;
- the depth buffer read back and linearised in numpy for every view though nobody asked for it: colour only here,
  RGB into a preallocated buffer.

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
MAX_LIGHTS_PER_KIND = 2  # directional, spot and point lights each, in pyrender's segmentation pass
MAX_SPOT_LIGHTS = 2  # lamps that are on, in our forward pass (render/shaders/mesh.frag unrolls them)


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


def _shadow_bias_matrix(bias: float) -> np.ndarray:
    """Light clip coordinates -> shadow-map texture coordinates and depth (``[0, 1]``), the depth less ``bias``."""
    B = np.diag([0.5, 0.5, 0.5, 1.0])
    B[:3, 3] = [0.5, 0.5, 0.5 - bias]
    return B


# Depth bias in normalised light depth; the shadow pass also applies a slope-scaled polygon offset.
SHADOW_BIAS = 2e-5
SHADOW_BIAS_MATRIX = _shadow_bias_matrix(SHADOW_BIAS)
MIN_SHININESS = 8.0  # a duller Blinn-Phong lobe is left out (matte)
TEXTURE_UNIT_BASE_COLOR = 0
TEXTURE_UNIT_EMISSIVE = 1
TEXTURE_UNIT_SHADOW = 2  # and up, one a spot light


def material_constants(material: Any) -> dict[str, Any]:
    """The per-draw uniforms of a pyrender ``MetallicRoughnessMaterial``, derived as pyrender's shader derives them
    per fragment: a Blinn-Phong exponent from the roughness (``2 / alpha^2 - 2``, ``alpha = roughness^2``), its
    normalisation, the diffuse weight ``1 - metallic`` and the untextured ``f0``; arrays float32."""
    metallic = float(np.clip(material.metallicFactor, 0.0, 1.0))
    alpha = max(float(material.roughnessFactor) ** 2, 0.03)
    shininess = float(np.clip(2.0 / (alpha * alpha) - 2.0, 1.0, 1024.0))
    base = np.asarray(material.baseColorFactor, np.float32)
    return {
        "base_color_factor": base,
        "emissive_factor": np.asarray(material.emissiveFactor, np.float32),
        "diffuse_factor": np.full(3, 1.0 - metallic, np.float32),
        "f0_factor": (0.04 * (1.0 - metallic) + base[:3] * metallic).astype(np.float32),
        "metallic": metallic,
        "shininess": shininess,
        "spec_norm": (shininess + 8.0) / 25.13,
    }


def _renderer_class() -> type:
    """The pyrender ``Renderer`` subclass (built lazily: pyrender imports OpenGL)."""
    import pyrender
    from OpenGL import GL
    from pyrender.constants import BufFlags, RenderFlags, TexFlags
    from pyrender.shader_program import ShaderProgramCache

    class _ShaderCache(ShaderProgramCache):
        """Our shaders where we have them (forward and shadow passes), pyrender's for the rest (segmentation)."""

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            def pick(name):
                if name is None:
                    return None
                ours = SHADER_DIR / name
                return str(ours) if ours.exists() else str(Path(pyrender.__file__).with_name("shaders") / name)

            return super().get_program(pick(vertex_shader), pick(fragment_shader), pick(geometry_shader), defines)

    class _Uniforms:
        """A linked program's uniform locations, looked up once; setters that skip what the program lacks."""

        def __init__(self, program):
            self.program = program
            self._loc: dict[str, int] = {}

        def loc(self, name: str) -> int:
            loc = self._loc.get(name)
            if loc is None:
                loc = self._loc[name] = GL.glGetUniformLocation(self.program._program_id, name)
            return loc

        def mat4(self, name: str, m: np.ndarray) -> None:
            loc = self.loc(name)
            if loc >= 0:
                m = np.ascontiguousarray(m, np.float32)
                GL.glUniformMatrix4fv(loc, m.size // 16, GL.GL_TRUE, m)

        def vec(self, name: str, v: np.ndarray) -> None:
            """A vecN or an array of them: ``v`` (N,) or (K, N), N in 2..4."""
            loc = self.loc(name)
            if loc >= 0:
                v = np.ascontiguousarray(v, np.float32)
                fn = {2: GL.glUniform2fv, 3: GL.glUniform3fv, 4: GL.glUniform4fv}[v.shape[-1]]
                fn(loc, v.size // v.shape[-1], v)

        def float(self, name: str, x: float) -> None:
            loc = self.loc(name)
            if loc >= 0:
                GL.glUniform1f(loc, x)

        def ints(self, name: str, xs: list[int]) -> None:
            loc = self.loc(name)
            if loc >= 0:
                GL.glUniform1iv(loc, len(xs), np.asarray(xs, np.int32))

    class FastRenderer(pyrender.Renderer):
        """pyrender's renderer with our forward and shadow passes (see the module docstring): settable
        multisampling and shadow-map size, one shadow pass per stereo frame from the chosen casters, per-vertex
        lighting for the chosen meshes, a front-to-back draw order, fixed light clip planes and colour-only
        readback into a preallocated buffer. Segmentation images still go through pyrender's pass."""

        def __init__(self, width: int, height: int, msaa_samples: int, shadow_map_px: int):
            super().__init__(width, height)
            self._program_cache = _ShaderCache()
            self.msaa_samples = int(msaa_samples)
            self.shadow_map_px = int(shadow_map_px)
            self.shadow_casters: set | None = None  # None: every opaque mesh casts
            self.vertex_lit: set = set()  # meshes lit per vertex
            self.unshadowed: set = set()  # meshes that receive no shadows (they never face a lamp that could cast)
            # mesh -> object whose face_runs(camera centre (3,) in the mesh's frame) lists (first face, n faces) to
            # draw (render.culling.PortalCuller); the mesh's one primitive holds its faces in that order.
            self.cullers: dict = {}
            self.light_clip_mm: dict[int, tuple[float, float]] = {}
            self.draw_order: dict | None = None
            self._compare_textures: set[int] = set()
            self._uniforms: dict[int, _Uniforms] = {}
            # id(material) -> (material, its uniforms): materials are not changed once drawn (the scene changes
            # poses, vertex arrays and visibility).
            self._materials: dict[int, tuple[Any, dict[str, Any]]] = {}
            self._pixels: dict[int, np.ndarray] = {}  # readback buffers by width
            self.max_views = 2  # views side by side in the framebuffer

        # -- passes ---------------------------------------------------------------------------------------------
        def render_view(self, scene, flags: int, shadow_pass: bool) -> np.ndarray:
            """Render one view into the offscreen framebuffer and return its colour (H, W, 3) uint8."""
            lamps, shadows = self._prepare(scene, flags, shadow_pass)
            self._clear(scene)
            self._lit_pass(scene, lamps, shadows, 0)
            return self._read_main_framebuffer(scene, flags)

        def render_views(self, scene, flags: int, camera_nodes: list) -> list[np.ndarray]:
            """Render the views of ``camera_nodes`` side by side into one framebuffer (one shadow pass, one clear,
            one readback) and return their colours, each (H, W, 3) uint8. Each view is flushed before the next is
            set up, so a CPU rasteriser's threads draw one while the main thread prepares the next."""
            if len(camera_nodes) > self.max_views:
                raise ValueError(f"{len(camera_nodes)} views: the framebuffer holds {self.max_views}")
            lamps, shadows = self._prepare(scene, flags, True)
            self._clear(scene)
            main = scene.main_camera_node
            try:
                for k, node in enumerate(camera_nodes):
                    scene.main_camera_node = node
                    self._lit_pass(scene, lamps, shadows, k)
                    GL.glFlush()
            finally:
                scene.main_camera_node = main
            pixels = self._read_pixels(len(camera_nodes) * self.viewport_width)
            w = self.viewport_width
            return [pixels[::-1, k * w:(k + 1) * w].copy() for k in range(len(camera_nodes))]

        def _prepare(self, scene, flags: int, shadow_pass: bool):
            """Upload what is new, render the shadow maps; the lamps that are on and whether they cast."""
            if scene.directional_light_nodes or scene.point_light_nodes:
                raise ValueError("scene: directional and point lights are not drawn by the ocusim renderer "
                                 "(spot lights and ambient only)")
            for light in scene.lights:
                if isinstance(light, pyrender.SpotLight) and light.shadow_texture is None:
                    light._generate_shadow_texture(size=self.shadow_map_px)
            self._update_context(scene, flags)
            for light in scene.lights:
                tex = getattr(light, "shadow_texture", None)
                if tex is not None and tex._texid not in self._compare_textures:
                    self._setup_shadow_texture(tex)
            lamps = [ln for ln in scene.spot_light_nodes if ln.light.intensity > 0.0]
            if len(lamps) > MAX_SPOT_LIGHTS:
                raise ValueError(f"scene: {len(lamps)} spot lights on, the ocusim renderer draws {MAX_SPOT_LIGHTS}")
            shadows = bool(flags & RenderFlags.SHADOWS_SPOT)
            if shadow_pass and shadows:
                for ln in lamps:
                    self._shadow_pass(scene, ln)
            return lamps, shadows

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

        def _material_constants(self, material) -> dict[str, Any]:
            entry = self._materials.get(id(material))
            if entry is None or entry[0] is not material:
                entry = self._materials[id(material)] = (material, material_constants(material))
            return entry[1]

        def _uniforms_of(self, program) -> _Uniforms:
            u = self._uniforms.get(program._program_id)
            if u is None:
                u = self._uniforms[program._program_id] = _Uniforms(program)
            return u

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
                M = scene.get_pose(node)
                for primitive in mesh.primitives:
                    p = self._get_primitive_program(primitive, 0, 0)
                    if p is not program:
                        program = p
                        program._bind()
                        u = self._uniforms_of(program)
                        u.mat4("V", V)
                        u.mat4("P", P)
                    u.mat4("M", M)
                    self._draw(primitive)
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

        def _lamp_uniforms(self, scene, lamps, shadows: bool) -> dict[str, np.ndarray]:
            """The spot lights' per-view uniforms, arrays over ``lamps`` (pyrender's cone convention)."""
            out: dict[str, list] = {k: [] for k in ("spot_position", "spot_direction", "spot_radiance", "spot_cone",
                                                    "spot_shadow_matrix")}
            for ln in lamps:
                light = ln.light
                pose = scene.get_pose(ln)
                scale = 1.0 / max(0.001, np.cos(light.innerConeAngle) - np.cos(light.outerConeAngle))
                out["spot_position"].append(pose[:3, 3])
                out["spot_direction"].append(-pose[:3, 2])
                out["spot_radiance"].append(np.asarray(light.color) * light.intensity)
                out["spot_cone"].append([scale, -np.cos(light.outerConeAngle) * scale])
                V, P = self._get_light_cam_matrices(scene, ln, 0)
                out["spot_shadow_matrix"].append(SHADOW_BIAS_MATRIX @ P @ V)
            return {k: np.asarray(v, np.float32) for k, v in out.items()}

        def _mesh_program(self, primitive, n_lamps: int, shadows: bool, vertex_lit: bool):
            # Attribute locations in the order pyrender's primitive lays out its buffers.
            defines: dict[str, int] = {}
            loc = 1
            for flag, name in ((BufFlags.NORMAL, "NORMAL_LOC"), (BufFlags.TANGENT, None),
                               (BufFlags.TEXCOORD_0, "TEXCOORD_0_LOC"), (BufFlags.TEXCOORD_1, None),
                               (BufFlags.COLOR_0, "COLOR_0_LOC"), (BufFlags.JOINTS_0, None),
                               (BufFlags.WEIGHTS_0, None)):
                if primitive.buf_flags & flag:
                    if name is not None:
                        defines[name] = loc
                    loc += 1
            defines["INST_M_LOC"] = loc
            defines["N_SPOT_LIGHTS"] = n_lamps
            if shadows:
                defines["SPOT_LIGHT_SHADOWS"] = 1
            if vertex_lit:
                defines["VERTEX_LIGHTING"] = 1
            if self._material_constants(primitive.material)["shininess"] >= MIN_SHININESS:
                defines["SPECULAR"] = 1
            tf = primitive.material.tex_flags
            if tf & TexFlags.BASE_COLOR:
                defines["HAS_BASE_COLOR_TEX"] = 1
            if tf & TexFlags.EMISSIVE:
                defines["HAS_EMISSIVE_TEX"] = 1
            program = self._program_cache.get_program("mesh.vert", "mesh.frag", defines=defines)
            if not program._in_context():
                program._add_to_context()
            return program

        def _clear(self, scene) -> None:
            self._configure_main_framebuffer()
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb_ms)
            GL.glDepthMask(GL.GL_TRUE)
            GL.glClearColor(*scene.bg_color)
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)

        def _lit_pass(self, scene, lamps, shadows: bool, slot: int) -> None:
            """Draw the scene from its main camera into the framebuffer's ``slot``-th view (left to right)."""
            self._configure_forward_pass_viewport(RenderFlags.OFFSCREEN)
            GL.glViewport(slot * self.viewport_width, 0, self.viewport_width, self.viewport_height)
            if self.msaa_samples > 0:
                GL.glEnable(GL.GL_MULTISAMPLE)
            GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
            V, P = self._get_camera_matrices(scene)
            cam_pos = scene.get_pose(scene.main_camera_node)[:3, 3]
            view = self._lamp_uniforms(scene, lamps, shadows)
            view_set: set[int] = set()
            if shadows:
                for i, ln in enumerate(lamps):
                    GL.glActiveTexture(GL.GL_TEXTURE0 + TEXTURE_UNIT_SHADOW + i)
                    GL.glBindTexture(GL.GL_TEXTURE_2D, ln.light.shadow_texture._texid)
            program = None
            blend = None
            for node in self._sorted_mesh_nodes(scene):
                mesh = node.mesh
                if not mesh.is_visible:
                    continue
                M = scene.get_pose(node)
                runs = None
                culler = self.cullers.get(mesh)
                if culler is not None:
                    runs = culler.face_runs(np.linalg.solve(M, np.append(cam_pos, 1.0))[:3])
                    if not runs:
                        continue
                for primitive in mesh.primitives:
                    p = self._mesh_program(primitive, len(lamps), shadows and mesh not in self.unshadowed,
                                           mesh in self.vertex_lit)
                    if p is not program:
                        program = p
                        program._bind()
                    u = self._uniforms_of(program)
                    if program._program_id not in view_set:
                        view_set.add(program._program_id)
                        u.mat4("V", V)
                        u.mat4("P", P)
                        u.vec("cam_pos", cam_pos)
                        u.vec("ambient_light", scene.ambient_light)
                        if lamps:
                            for name, value in view.items():
                                if name == "spot_shadow_matrix":
                                    u.mat4(name, value)
                                else:
                                    u.vec(name, value)
                        u.ints("base_color_texture", [TEXTURE_UNIT_BASE_COLOR])
                        u.ints("emissive_texture", [TEXTURE_UNIT_EMISSIVE])
                        u.ints("spot_shadow_map", [TEXTURE_UNIT_SHADOW + i for i in range(len(lamps))])
                    u.mat4("M", M)
                    material = primitive.material
                    for name, value in self._material_constants(material).items():
                        if isinstance(value, float):
                            u.float(name, value)
                        else:
                            u.vec(name, value)
                    if material.baseColorTexture is not None:
                        GL.glActiveTexture(GL.GL_TEXTURE0 + TEXTURE_UNIT_BASE_COLOR)
                        GL.glBindTexture(GL.GL_TEXTURE_2D, material.baseColorTexture._texid)
                    if material.emissiveTexture is not None:
                        GL.glActiveTexture(GL.GL_TEXTURE0 + TEXTURE_UNIT_EMISSIVE)
                        GL.glBindTexture(GL.GL_TEXTURE_2D, material.emissiveTexture._texid)
                    want_blend = material.alphaMode == "BLEND"
                    if want_blend != blend:
                        blend = want_blend
                        if blend:
                            GL.glEnable(GL.GL_BLEND)
                            GL.glBlendFunc(GL.GL_SRC_ALPHA, GL.GL_ONE_MINUS_SRC_ALPHA)
                        else:
                            GL.glDisable(GL.GL_BLEND)
                    if material.doubleSided:
                        GL.glDisable(GL.GL_CULL_FACE)
                    else:
                        GL.glEnable(GL.GL_CULL_FACE)
                        GL.glCullFace(GL.GL_BACK)
                    self._draw(primitive, runs)
            if program is not None:
                program._unbind()
            GL.glDisable(GL.GL_BLEND)
            GL.glActiveTexture(GL.GL_TEXTURE0)

        @staticmethod
        def _draw(primitive, runs: list[tuple[int, int]] | None = None) -> None:
            """Draw ``primitive`` (triangles, indexed, when ``runs`` of (first face, n faces) are given)."""
            primitive._bind()
            n_instances = 1 if primitive.poses is None else len(primitive.poses)
            if runs is not None:
                for first, n in runs:
                    GL.glDrawElementsInstanced(primitive.mode, 3 * n, GL.GL_UNSIGNED_INT,
                                               GL.ctypes.c_void_p(12 * first), n_instances)
            elif primitive.indices is not None:
                GL.glDrawElementsInstanced(primitive.mode, primitive.indices.size, GL.GL_UNSIGNED_INT,
                                           GL.ctypes.c_void_p(0), n_instances)
            else:
                GL.glDrawArraysInstanced(primitive.mode, 0, len(primitive.positions), n_instances)
            primitive._unbind()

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
            # fragment then carries 26 shadow samplers; its segmentation pass is all that still asks.
            return [MAX_LIGHTS_PER_KIND] * 3

        # -- framebuffer ------------------------------------------------------------------------------------------
        def _configure_main_framebuffer(self):
            dims = (self.max_views * self.viewport_width, self.viewport_height)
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
            # The first view (pyrender's segmentation pass and render_view draw there).
            return self._read_pixels(self.viewport_width)[::-1].copy()

        def _read_pixels(self, w: int) -> np.ndarray:
            """The framebuffer's ``w`` leftmost columns (H, w, 3) uint8, bottom row first (a reused buffer)."""
            h = self.viewport_height
            if self._main_fb_ms != self._main_fb:
                GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
                GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
                GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
            GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
            pixels = self._pixels.get(w)
            if pixels is None or pixels.shape != (h, w, 3):
                pixels = self._pixels[w] = np.empty((h, w, 3), np.uint8)
            # RGB from the driver (it packs at memory speed), flipped by whole rows by the caller: dropping the
            # alpha in numpy (a strided copy) took 20 times as long.
            GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, pixels)
            return pixels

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

    def __init__(self, width: int, height: int, msaa_samples: int = 0, shadow_map_px: int = 512):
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

    def render_views(self, scene: Any, flags: int, camera_nodes: list) -> list[np.ndarray]:
        """Render ``scene`` from each of ``camera_nodes`` (at most two; one shadow pass for all); colours (H, W, 3)
        uint8, row 0 at the top. The scene's main camera is left as it was."""
        self._platform.make_current()
        return self.renderer.render_views(scene, flags, camera_nodes)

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
