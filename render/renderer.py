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
  is prepared: here stacked in one framebuffer (``render_views``), each flushed before the next is set up;
- uniforms looked up by name and set, every draw, through PyOpenGL's wrappers, which convert each numpy argument
  and check ``glGetError`` after each call (about 11-13 us for one ``glUniformMatrix4fv``, measured on this
  project's CPU; a frame makes a few hundred such calls): here locations are looked up once, a program's
  uniforms are set only when they change (samplers once, lamps once a frame, camera once a view, a material's
  constants when the program last drew another), and the calls of the draw loop go through ctypes with
  addresses (:class:`_RawGL`, about 1-2 us a call), errors checked once a frame;
- pyrender's scene walk for every ``get_pose`` (several times a node a frame): here once a node a frame;
- the depth buffer read back and linearised in numpy for every view though nobody asked for it, the colour
  flipped bottom to top by a copy: colour only here, RGB, rendered upside down so that ``glReadPixels`` returns
  the rows top first, each view a contiguous part of the one array read back.

On a GPU the per-draw calls were the cost that counted: on one H100 at 1280x1024 per eye with 4x MSAA a stereo frame
took 9.9 ms before the last three changes and 5.9 ms after (``ocusim bench render``, same machine, same run;
5.7 ms in a later run).

Scenes are plain pyrender data (:class:`pyrender.Scene`, nodes, meshes, lights, cameras); the renderer owns the GL
state and uploads a mesh once, when it first appears. OpenGL is imported only here, inside functions, so
``import render`` works on a machine with no display.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, NamedTuple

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
READBACK_POOL = 4  # readback arrays kept for reuse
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


class _RawGL:
    """The GL entry points of the per-draw path, called through ctypes with plain integer and pointer arguments.

    PyOpenGL's wrappers convert every numpy argument and check ``glGetError`` after every call: 11-13 us for a
    ``glUniformMatrix4fv`` from a numpy array, against 2.3 us here with an address (1 us for a ``glEnable``; on
    llvmpipe, this project's CPU). The frame's few hundred calls made that the largest cost of a GPU frame. Errors
    of these calls are checked once a pass instead (:meth:`error`), or after every call with ``checked``
    (``OCUSIM_GL_DEBUG=1``), which names the call.
    """

    def __init__(self, checked: bool = False):
        import ctypes as c

        from OpenGL import platform

        def entry(name: str, restype, *argtypes):
            f = getattr(platform.PLATFORM.GL, name, None)
            addr = c.cast(f, c.c_void_p).value if f is not None else None
            if not addr:
                addr = platform.PLATFORM.getExtensionProcedure(name.encode())
            if not addr:
                raise RuntimeError(f"OpenGL: no entry point {name}")
            return c.CFUNCTYPE(restype, *argtypes)(addr)

        get_error = entry("glGetError", c.c_uint)

        def fn(name: str, restype, *argtypes):
            f = entry(name, restype, *argtypes)
            if not checked:
                return f

            def call(*args):
                out = f(*args)
                err = get_error()
                if err:
                    raise RuntimeError(f"OpenGL error 0x{err:04x} in {name}{args}")
                return out

            return call

        i, u, f, p = c.c_int, c.c_uint, c.c_float, c.c_void_p
        self.uniform_matrix4fv = fn("glUniformMatrix4fv", None, i, i, c.c_ubyte, p)
        self.uniform1f = fn("glUniform1f", None, i, f)
        self.uniform1iv = fn("glUniform1iv", None, i, i, p)
        self.uniformfv = {n: fn(f"glUniform{n}fv", None, i, i, p) for n in (2, 3, 4)}
        self.use_program = fn("glUseProgram", None, u)
        self.bind_vertex_array = fn("glBindVertexArray", None, u)
        self.draw_elements_instanced = fn("glDrawElementsInstanced", None, u, i, u, p, i)
        self.draw_arrays_instanced = fn("glDrawArraysInstanced", None, u, i, i, i)
        self.active_texture = fn("glActiveTexture", None, u)
        self.bind_texture = fn("glBindTexture", None, u, u)
        self.enable = fn("glEnable", None, u)
        self.disable = fn("glDisable", None, u)
        self.blend_func = fn("glBlendFunc", None, u, u)
        self.cull_face = fn("glCullFace", None, u)
        self.front_face = fn("glFrontFace", None, u)
        self.get_error = get_error

    def error(self) -> int:
        """The first pending GL error (0: none), all of them cleared."""
        first = 0
        for _ in range(64):
            e = self.get_error()
            if not e:
                break
            first = first or e
        return first


class _View(NamedTuple):
    """One view's uniforms: ``key`` (frame, slot) tells views apart, ``frame`` frames; float32 arrays."""

    key: tuple[int, int]
    frame: int
    VP: np.ndarray  # projection times view (times the flip of the forward pass)
    cam_pos: np.ndarray
    ambient: tuple[float, ...]
    lamps: dict[str, np.ndarray]  # the spot lights' arrays (FastRenderer._lamp_uniforms)
    shadow_units: tuple[int, ...]  # texture units of the lamps' shadow maps


class _Program:
    """A linked program, its uniform locations (looked up once) and the values it holds.

    A program keeps its uniforms between draws and frames, so what is set once stays: the sampler units and the
    ambient light until they change, the lamps once a frame, the camera once a view, a material's constants only
    when the program's last draw had another material. ``M`` alone is set every draw.
    """

    def __init__(self, program, gl: _RawGL):
        from OpenGL import GL

        self.program = program
        self.pid = int(program._program_id)
        self.gl = gl
        self._gl_get = GL.glGetUniformLocation
        self._loc: dict[str, int] = {}
        self.view = None  # the view key its camera uniforms were set for
        self.frame = None  # the frame key of its lamp uniforms
        self.material = None  # the material whose constants it holds
        self.constants: dict[str, Any] = {}  # name -> value last set (samplers, ambient)
        self.M = self.loc("M")

    def loc(self, name: str) -> int:
        loc = self._loc.get(name)
        if loc is None:
            loc = self._loc[name] = int(self._gl_get(self.pid, name))
        return loc

    def mat4(self, name: str, m: np.ndarray) -> None:
        """``m`` (..., 4, 4) float32 C-contiguous, row-major (transposed by GL)."""
        loc = self.loc(name)
        if loc >= 0:
            self.gl.uniform_matrix4fv(loc, m.size // 16, 1, m.ctypes.data)

    def vec(self, name: str, v: np.ndarray) -> None:
        """A vecN or an array of them: ``v`` (N,) or (K, N) float32 C-contiguous, N in 2..4."""
        loc = self.loc(name)
        if loc >= 0:
            n = v.shape[-1]
            self.gl.uniformfv[n](loc, v.size // n, v.ctypes.data)

    def ints(self, name: str, xs: tuple[int, ...]) -> None:
        """Set once per value (samplers)."""
        if self.constants.get(name) == xs:
            return
        self.constants[name] = xs
        loc = self.loc(name)
        if loc >= 0:
            a = np.asarray(xs, np.int32)
            self.gl.uniform1iv(loc, len(xs), a.ctypes.data)

    def set_view(self, v: _View) -> None:
        """The camera's uniforms once a view, the lamps' once a frame, ambient light and samplers when they
        change."""
        if self.view == v.key:
            return
        self.view = v.key
        self.mat4("VP", v.VP)
        self.vec("cam_pos", v.cam_pos)
        if self.constants.get("ambient_light") != v.ambient:
            self.constants["ambient_light"] = v.ambient
            self.vec("ambient_light", np.asarray(v.ambient, np.float32))
        if v.lamps and self.frame != v.frame:
            self.frame = v.frame
            for name, value in v.lamps.items():
                if name == "spot_shadow_matrix":
                    self.mat4(name, value)
                else:
                    self.vec(name, value)
        self.ints("base_color_texture", (TEXTURE_UNIT_BASE_COLOR,))
        self.ints("emissive_texture", (TEXTURE_UNIT_EMISSIVE,))
        self.ints("spot_shadow_map", v.shadow_units)

    def set_material(self, material, packed: list[tuple[str, int, int, Any]]) -> None:
        """The material's constants, ``packed`` by :func:`pack_uniforms`, unless this program holds them already."""
        if self.material is material:
            return
        self.material = material
        for name, n, count, value in packed:
            loc = self.loc(name)
            if loc < 0:
                continue
            if n == 1:
                self.gl.uniform1f(loc, value)
            else:
                self.gl.uniformfv[n](loc, count, value)


def pack_uniforms(constants: dict[str, Any]) -> list[tuple[str, int, int, Any]]:
    """Uniform values as (name, components, count, float or address of float32 data) for :class:`_Program`; the
    arrays are kept alive in the returned list's owner (the caller keeps ``constants``)."""
    out = []
    for name, value in constants.items():
        if isinstance(value, float):
            out.append((name, 1, 1, value))
        else:
            n = value.shape[-1]
            out.append((name, n, value.size // n, value.ctypes.data))
    return out


def _reference_counts(arrays: list[np.ndarray]) -> list[int]:
    """``sys.getrefcount`` of each array in ``arrays`` (the list's reference and this function's included)."""
    return [sys.getrefcount(a) for a in arrays]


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

    # The forward pass renders upside down (image row 0 at GL row 0) so that glReadPixels returns the rows top
    # first, as images are stored: no flip, no copy. The mirror turns the winding, so front faces are clockwise.
    FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])

    class FastRenderer(pyrender.Renderer):
        """pyrender's renderer with our forward and shadow passes (see the module docstring): settable
        multisampling and shadow-map size, one shadow pass per stereo frame from the chosen casters, per-vertex
        lighting for the chosen meshes, a front-to-back draw order, fixed light clip planes, uniforms set only when
        they change, the per-draw calls made through :class:`_RawGL`, and colour-only readback, views stacked in
        one framebuffer and read back at once. Segmentation images still go through pyrender's pass."""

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
            self.max_views = 2  # views stacked in the framebuffer
            self._gl = _RawGL(checked=os.environ.get("OCUSIM_GL_DEBUG", "") not in ("", "0"))
            self._compare_textures: set[int] = set()
            self._programs: dict[int, _Program] = {}
            # id(material) -> (material, its uniforms, packed): materials are not changed once drawn (the scene
            # changes poses, vertex arrays and visibility).
            self._materials: dict[int, tuple[Any, dict[str, Any], list]] = {}
            # A draw's model matrix, float32, staged here and passed by address (glUniform copies it at once; a
            # numpy array's address costs 2 us to ask for, a copy into this buffer 0.4 us).
            self._model = np.zeros((4, 4), np.float32)
            self._model_addr = self._model.ctypes.data
            # (id(primitive), lamps, shadowed, vertex lit) -> (primitive, program): the defines, worked out once.
            self._primitive_programs: dict[tuple, tuple[Any, Any]] = {}
            self._frame = 0
            self._pool: list[np.ndarray] = []  # readback arrays (see _free_buffer)
            self._idle_refs: int | None = None

        # -- passes ---------------------------------------------------------------------------------------------
        def render_view(self, scene, flags: int, shadow_pass: bool) -> np.ndarray:
            """Render one view from the scene's main camera; its colour (H, W, 3) uint8, row 0 at the top."""
            return self.render_views(scene, flags, [scene.main_camera_node], shadow_pass)[0]

        def render_views(self, scene, flags: int, camera_nodes: list, shadow_pass: bool = True) -> list[np.ndarray]:
            """Render the views of ``camera_nodes`` stacked in one framebuffer (one shadow pass, one clear, one
            readback) and return their colours, each (H, W, 3) uint8, row 0 at the top: contiguous parts of one new
            array, the caller's to keep. Each view is flushed before the next is set up, so a CPU rasteriser's
            threads draw one while the main thread prepares the next.

            Raises:
                RuntimeError: GL reported an error in the shadow pass or a view's lit pass (PyOpenGL's own
                    ``GLError`` for the calls it makes).
            """
            if not 0 < len(camera_nodes) <= self.max_views:
                raise ValueError(f"{len(camera_nodes)} views: the framebuffer holds 1 to {self.max_views}")
            self._frame += 1
            poses: dict = {}
            lamps, shadows = self._prepare(scene, flags, shadow_pass, poses)
            self._clear(scene)
            for k, node in enumerate(camera_nodes):
                self._lit_pass(scene, node, lamps, shadows, k, poses)
                GL.glFlush()
            pixels = self._read_rows(len(camera_nodes) * self.viewport_height)
            h = self.viewport_height
            return [pixels[k * h:(k + 1) * h] for k in range(len(camera_nodes))]

        def _check(self, where: str) -> None:
            """Raise if a call of the per-draw path (unchecked, :class:`_RawGL`) failed since the last check."""
            err = self._gl.error()
            if err:
                raise RuntimeError(f"OpenGL error 0x{err:04x} in {where} of frame {self._frame} (OCUSIM_GL_DEBUG=1 "
                                   "checks every call and names the one that failed)")

        def _stage_model(self, pose: np.ndarray) -> int:
            """``pose`` copied into the model-matrix buffer; its address (valid until the next call)."""
            self._model[...] = pose
            return self._model_addr

        @staticmethod
        def _pose(scene, node, poses: dict) -> np.ndarray:
            """The node's world pose, once a frame (pyrender walks the tree on every ``get_pose``)."""
            pose = poses.get(node)
            if pose is None:
                pose = poses[node] = scene.get_pose(node)
            return pose

        def _prepare(self, scene, flags: int, shadow_pass: bool, poses: dict):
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
                    self._shadow_pass(scene, ln, poses)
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

        def _material(self, material) -> tuple[Any, dict[str, Any], list]:
            entry = self._materials.get(id(material))
            if entry is None or entry[0] is not material:
                constants = {k: v if isinstance(v, float) else np.ascontiguousarray(v, np.float32)
                             for k, v in material_constants(material).items()}
                entry = self._materials[id(material)] = (material, constants, pack_uniforms(constants))
            return entry

        def _material_constants(self, material) -> dict[str, Any]:
            return self._material(material)[1]

        def _program_of(self, program) -> _Program:
            p = self._programs.get(program._program_id)
            if p is None or p.program is not program:
                if not program._in_context():
                    program._add_to_context()
                p = self._programs[program._program_id] = _Program(program, self._gl)
            return p

        def _shadow_pass(self, scene, light_node, poses: dict) -> None:
            gl = self._gl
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
            V, P = self._get_light_cam_matrices(scene, light_node, 0, poses)
            try:
                self._shadow_draws(scene, np.ascontiguousarray(P @ V, np.float32), poses)
            finally:
                # Left as pyrender's passes expect it, also when a draw failed (they run after this one).
                gl.bind_vertex_array(0)
                gl.use_program(0)
                gl.disable(GL.GL_POLYGON_OFFSET_FILL)
            self._check("the shadow pass")

        def _shadow_draws(self, scene, VP: np.ndarray, poses: dict) -> None:
            gl = self._gl
            current = None
            for node in scene.mesh_nodes:
                mesh = node.mesh
                if not mesh.is_visible or mesh.is_transparent:
                    continue
                if self.shadow_casters is not None and mesh not in self.shadow_casters:
                    continue
                M = self._stage_model(self._pose(scene, node, poses))
                for primitive in mesh.primitives:
                    p = self._depth_program(primitive)
                    if p is not current:
                        current = p
                        gl.use_program(p.pid)
                        p.mat4("VP", VP)
                    gl.uniform_matrix4fv(p.M, 1, 1, M)
                    self._draw(primitive)

        def _get_light_cam_matrices(self, scene, light_node, flags, poses: dict | None = None):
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
            pose = scene.get_pose(light_node) if poses is None else self._pose(scene, light_node, poses)
            return np.linalg.inv(pose), P

        def _lamp_uniforms(self, scene, lamps, poses: dict) -> dict[str, np.ndarray]:
            """The spot lights' uniforms, arrays over ``lamps`` (pyrender's cone convention)."""
            out: dict[str, list] = {k: [] for k in ("spot_position", "spot_direction", "spot_radiance", "spot_cone",
                                                    "spot_shadow_matrix")}
            for ln in lamps:
                light = ln.light
                pose = self._pose(scene, ln, poses)
                scale = 1.0 / max(0.001, np.cos(light.innerConeAngle) - np.cos(light.outerConeAngle))
                out["spot_position"].append(pose[:3, 3])
                out["spot_direction"].append(-pose[:3, 2])
                out["spot_radiance"].append(np.asarray(light.color) * light.intensity)
                out["spot_cone"].append([scale, -np.cos(light.outerConeAngle) * scale])
                V, P = self._get_light_cam_matrices(scene, ln, 0, poses)
                out["spot_shadow_matrix"].append(SHADOW_BIAS_MATRIX @ P @ V)
            return {k: np.ascontiguousarray(v, np.float32) for k, v in out.items()}

        def _depth_program(self, primitive) -> _Program:
            key = (id(primitive), int(primitive.buf_flags), "depth")
            entry = self._primitive_programs.get(key)
            if entry is None or entry[0] is not primitive:
                entry = self._primitive_programs[key] = (primitive, self._get_primitive_program(primitive, 0, 0))
            return self._program_of(entry[1])

        def _mesh_program(self, primitive, n_lamps: int, shadows: bool, vertex_lit: bool) -> _Program:
            # The defines follow the primitive's buffers and material too (textures, gloss): both in the key.
            key = (id(primitive), id(primitive.material), int(primitive.buf_flags), n_lamps, shadows, vertex_lit)
            entry = self._primitive_programs.get(key)
            if entry is not None and entry[0] is primitive:
                return self._program_of(entry[1])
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
            self._primitive_programs[key] = (primitive, program)
            return self._program_of(program)

        def _clear(self, scene) -> None:
            self._configure_main_framebuffer()
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb_ms)
            GL.glDepthMask(GL.GL_TRUE)
            GL.glClearColor(*scene.bg_color)
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)

        def _lit_pass(self, scene, camera_node, lamps, shadows: bool, slot: int, poses: dict) -> None:
            """Draw the scene from ``camera_node`` into the framebuffer's ``slot``-th view (bottom to top)."""
            gl = self._gl
            self._configure_forward_pass_viewport(RenderFlags.OFFSCREEN)
            GL.glViewport(0, slot * self.viewport_height, self.viewport_width, self.viewport_height)
            if self.msaa_samples > 0:
                GL.glEnable(GL.GL_MULTISAMPLE)
            GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
            GL.glFrontFace(GL.GL_CW)
            try:
                self._lit_draws(scene, camera_node, lamps, shadows, slot, poses)
            finally:
                # Left as pyrender's passes expect it, also when a draw failed (segmentation may come next).
                gl.bind_vertex_array(0)
                gl.use_program(0)
                gl.disable(GL.GL_BLEND)
                gl.active_texture(GL.GL_TEXTURE0)
                gl.front_face(GL.GL_CCW)
            self._check(f"the lit pass of view {slot}")

        def _lit_draws(self, scene, camera_node, lamps, shadows: bool, slot: int, poses: dict) -> None:
            gl = self._gl
            cam_pose = self._pose(scene, camera_node, poses)
            P = camera_node.camera.get_projection_matrix(width=self.viewport_width, height=self.viewport_height)
            view = _View(key=(self._frame, slot), frame=self._frame,
                         VP=np.ascontiguousarray(FLIP_Y @ P @ np.linalg.inv(cam_pose), np.float32),
                         cam_pos=np.ascontiguousarray(cam_pose[:3, 3], np.float32),
                         ambient=tuple(float(x) for x in scene.ambient_light),
                         lamps=self._lamp_uniforms(scene, lamps, poses) if lamps else {},
                         shadow_units=tuple(TEXTURE_UNIT_SHADOW + i for i in range(len(lamps))))
            if shadows:
                for i, ln in enumerate(lamps):
                    gl.active_texture(GL.GL_TEXTURE0 + TEXTURE_UNIT_SHADOW + i)
                    gl.bind_texture(GL.GL_TEXTURE_2D, ln.light.shadow_texture._texid)
            current = None
            blend = cull = None
            bound = {TEXTURE_UNIT_BASE_COLOR: None, TEXTURE_UNIT_EMISSIVE: None}
            for node in self._view_order(scene, cam_pose[:3, 3], poses):
                mesh = node.mesh
                pose = self._pose(scene, node, poses)
                runs = None
                culler = self.cullers.get(mesh)
                if culler is not None:
                    runs = culler.face_runs(np.linalg.solve(pose, np.append(cam_pose[:3, 3], 1.0))[:3])
                    if not runs:
                        continue
                M = self._stage_model(pose)
                for primitive in mesh.primitives:
                    p = self._mesh_program(primitive, len(lamps), shadows and mesh not in self.unshadowed,
                                           mesh in self.vertex_lit)
                    if p is not current:
                        current = p
                        gl.use_program(p.pid)
                    p.set_view(view)
                    gl.uniform_matrix4fv(p.M, 1, 1, M)
                    material = primitive.material
                    p.set_material(material, self._material(material)[2])
                    for unit, tex in ((TEXTURE_UNIT_BASE_COLOR, material.baseColorTexture),
                                      (TEXTURE_UNIT_EMISSIVE, material.emissiveTexture)):
                        if tex is not None and bound[unit] != tex._texid:
                            bound[unit] = tex._texid
                            gl.active_texture(GL.GL_TEXTURE0 + unit)
                            gl.bind_texture(GL.GL_TEXTURE_2D, tex._texid)
                    want_blend = material.alphaMode == "BLEND"
                    if want_blend != blend:
                        blend = want_blend
                        if blend:
                            gl.enable(GL.GL_BLEND)
                            gl.blend_func(GL.GL_SRC_ALPHA, GL.GL_ONE_MINUS_SRC_ALPHA)
                        else:
                            gl.disable(GL.GL_BLEND)
                    want_cull = not material.doubleSided
                    if want_cull != cull:
                        cull = want_cull
                        if cull:
                            gl.enable(GL.GL_CULL_FACE)
                            gl.cull_face(GL.GL_BACK)
                        else:
                            gl.disable(GL.GL_CULL_FACE)
                    self._draw(primitive, runs)

        def _draw(self, primitive, runs: list[tuple[int, int]] | None = None) -> None:
            """Draw ``primitive`` (triangles, indexed, when ``runs`` of (first face, n faces) are given); leaves its
            vertex array bound."""
            gl = self._gl
            if primitive._vaid is None:
                raise ValueError("a primitive not added to the GL context")
            gl.bind_vertex_array(primitive._vaid)
            n_instances = 1 if primitive.poses is None else len(primitive.poses)
            if runs is not None:
                for first, n in runs:
                    gl.draw_elements_instanced(primitive.mode, 3 * n, GL.GL_UNSIGNED_INT, 12 * first, n_instances)
            elif primitive.indices is not None:
                gl.draw_elements_instanced(primitive.mode, primitive.indices.size, GL.GL_UNSIGNED_INT, None,
                                           n_instances)
            else:
                gl.draw_arrays_instanced(primitive.mode, 0, len(primitive.positions), n_instances)

        def _view_order(self, scene, cam: np.ndarray, poses: dict) -> list:
            # The visible mesh nodes in drawing order. pyrender draws opaque meshes far to near, the most overdraw
            # there is. Opaque ones go first in the given order (occluders such as the iris before the retina
            # behind them, so early depth tests reject hidden fragments), then the translucent ones far to near.
            order = self.draw_order or {}
            solid, clear = [], []
            for node in scene.mesh_nodes:
                if node.mesh.is_visible:
                    (clear if node.mesh.is_transparent else solid).append(node)

            def dist(n):
                return float(np.linalg.norm(self._pose(scene, n, poses)[:3, 3] - cam))

            solid.sort(key=lambda n: (order.get(n.name, 0), dist(n)))
            clear.sort(key=lambda n: -dist(n))
            return solid + clear

        def _compute_max_n_lights(self, flags):
            # pyrender sizes the light arrays by the free texture units (26 spot lights with shadows), and every
            # fragment then carries 26 shadow samplers; its segmentation pass is all that still asks.
            return [MAX_LIGHTS_PER_KIND] * 3

        # -- framebuffer ------------------------------------------------------------------------------------------
        def _configure_main_framebuffer(self):
            dims = (self.viewport_width, self.max_views * self.viewport_height)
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
            # pyrender's segmentation pass draws the first view right side up: flipped here.
            return self._read_rows(self.viewport_height)[::-1].copy()

        def _read_rows(self, h: int) -> np.ndarray:
            """The framebuffer's ``h`` bottom rows (h, W, 3) uint8, bottom row first, into a new array."""
            w = self.viewport_width
            self._bind_for_readback(h)
            # RGB from the driver (it packs at memory speed): dropping the alpha in numpy (a strided copy) took 20
            # times as long.
            pixels = self._free_buffer((h, w, 3))
            GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, pixels)
            return pixels

        def _bind_for_readback(self, h: int) -> None:
            """Resolve the multisampled framebuffer's ``h`` bottom rows (when there is one) and bind the result for
            reading, rows packed without padding."""
            w = self.viewport_width
            if self._main_fb_ms != self._main_fb:
                GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
                GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
                GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
            GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)

        def _free_buffer(self, shape: tuple[int, int, int]) -> np.ndarray:
            """A uint8 array of ``shape`` that nobody else holds: a pooled one whose images (views of it) were all
            dropped, else a new one (pooled from then on). A frame's images are the caller's; reusing their memory
            once released saves the page faults of a new allocation every frame (a stereo pair at 1280x1024 is
            7.9 MB). Every view of a pooled array, and every view of a view, holds the array itself as its base, so
            the array's reference count says whether any image of it is alive; the count of an unheld one is
            measured once, through the same function (counts differ between Python versions)."""
            if self._idle_refs is None:
                self._idle_refs = _reference_counts([np.empty(1, np.uint8)])[0]
            for buf, refs in zip(self._pool, _reference_counts(self._pool), strict=True):
                if buf.shape == shape and refs <= self._idle_refs:
                    return buf
            buf = np.empty(shape, np.uint8)
            self._pool = [b for b in self._pool if b.shape == shape][-(READBACK_POOL - 1):] + [buf]
            return buf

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
