"""The render passes: pyrender's ``Renderer`` with our shadow and lit passes, stacked views and pooled readback.

pyrender's stock ``OffscreenRenderer`` measured about 340 ms a view at 800x600 with spot shadows on Mesa llvmpipe
(about 1.5 stereo frames/s). On a CPU rasteriser the fragment shader is the cost that counts, then the pixels
drawn twice; where that time went, and what this renderer does instead (``ocusim bench render`` shows each one's
share):

- a 4x multisampled framebuffer, resolved by a blit every view: samples are a setting here, 0 on the CPU;
- a 2048x2048 shadow map rendered from every mesh, once per view, so twice per stereo frame: here once per frame
  of any number of views (the light and the geometry are the same for every view), at ``shadow_map_px`` (512 by
  default), and only from the meshes that cast shadows (the instruments; the eye shell receives them but never
  shadows itself from a light inside it);
- a full PBR BRDF per fragment with a 3x3 PCF of bilinear shadow taps (36 depth fetches) for each of 26 possible
  spot lights: our shaders (``render/shaders``, :mod:`render.programs`) are compiled for the lamps that are on,
  take one hardware depth comparison with bilinear filtering (a 2x2 PCF in one fetch) at a shadow coordinate
  interpolated from the vertices, and a Blinn-Phong lobe compiled in for glossy materials only (a CPU rasteriser
  runs both sides of a branch); the large meshes that no lamp lights to a sharp spot (``vertex_lit``: iris, sclera,
  lens rim) are lit per vertex, and those that face away from every lamp (``unshadowed``) skip the shadow fetch;
- opaque meshes drawn far to near with blending on: here without blending, in the scene's ``draw_order``
  (instruments, then the iris, then the retina behind it), so the depth test rejects hidden fragments before they
  are shaded; and the retina seen only through the pupil: per view, only the patches the pupil can show are drawn
  (``cullers``, :mod:`render.culling`);
- each view with its own framebuffer set-up, clear and readback, the CPU rasteriser idle while the next view
  is prepared: here the views are stacked in one framebuffer (``render_views``), each flushed before the next is
  set up;
- uniforms looked up by name and set, every draw, through PyOpenGL's wrappers, which convert each numpy argument
  and check ``glGetError`` after each call (about 11-13 us for one ``glUniformMatrix4fv``, measured on this
  project's CPU; a frame makes a few hundred such calls): here locations are looked up once, a program's
  uniforms are set only when they change (:class:`render.programs.Program`), and the calls of the draw loop go
  through ctypes with addresses (:class:`render.gl.RawGL`, about 1-2 us a call), errors checked once a pass;
- pyrender's scene walk for every ``get_pose`` (several times a node a frame): here once a node a frame;
- the depth buffer read back and linearised in numpy for every view though nobody asked for it, the colour
  flipped bottom to top by a copy: colour only here, RGB, rendered upside down so that ``glReadPixels`` returns
  the rows top first, each view a contiguous part of the one array read back, into pooled arrays.

With every effect on (issue 16: the chandelier, soft shadows, the flap, the stained ILM and vitreous, the depth of
field) a frame on llvmpipe was mostly fragments again, the retina's shadowed ones first. What this renderer does
about it (each a flag, so ``ocusim bench render`` shows what it pays where):

- the iris and sclera are drawn before the instruments (``draw_order``): two thirds of the shafts' fragments,
  lit and shadowed per fragment, lie inside the eye outside the pupil, and the depth test now rejects them;
- meshes lit per vertex that take no shadow interpolate their whole colour, one varying instead of the lamps'
  sixteen numbers (``lit_vertex_color``; the iris and sclera are three quarters of a frame's fragments);
- the retina's patches that no caster's shadow can reach are drawn without the comparisons (``shadow_culling``,
  :mod:`render.footprint`: a small footprint of the casters a lamp a frame; exact: the same image);
- the chandelier's shadow comes from a coarse map (``coarse_lamps``: 256 px, a texel about its penumbra) by a
  pair of bilinear comparisons instead of the light pipe's taps;
- the chandelier's diffuse and specular terms on the retina worked out per vertex and interpolated, two numbers a
  vertex (``gouraud_lamps`` on the hints' ``dense`` meshes; its shadow stays per fragment): the image within a
  grey level of the per-fragment one;
- the depth of field's levels at half resolution (:mod:`render.dof`, ``"half"``).

Light-scattering points (a material with ``additive`` set true: the stained vitreous' specks,
:class:`render.vitreous.VitreousLayer`) are drawn after every other mesh as light added to what lies behind them
(render/shaders/speck.vert: lit by the lamps from either side, no ambient term, blended as a screen, depth-tested
against the scene but writing no depth, casting no shadow): a speck only ever brightens a pixel, and one outside the
beams adds (almost) nothing. Their colour is worked out once a point.

In the live look (issue 15: the light pipe's shadow, the membrane, the stained vitreous; 640x480, LP_NUM_THREADS 1)
the retina was 21 of 56 ms of CPU a stereo frame, its triangles as much as its pixels: llvmpipe transforms and bins
them on the main thread and shades every 4x4 block a triangle touches, and the 72 x 128 grid's triangles were
slivers of some 12 pixels near the pole. Its mesh is now of even triangles 0.48 mm apart
(:func:`render.eye.retina_mesh_even`, within 0.0051 mm of its sphere): 3864 faces drawn a frame instead of 9848, the
frame 56.7 -> 49.3 ms of CPU (medians of four alternating processes each, load 3.5-7). The light pipe's terms on the
retina come per vertex when it is 6 mm or more from it (``RenderSettings.light_pipe_per_vertex_mm``: within 4 grey
levels there; 4 ms of CPU a frame). What the lit passes' main thread does is llvmpipe's vertex work, not Python's:
77 draw calls a stereo frame, the draw loop's own Python 1-2 ms a view under cProfile (its overhead included).

On a GPU the per-draw calls were the cost that counted: on one H100 at 1280x1024 per eye with 4x MSAA a stereo frame
took 9.9 ms before the last three changes and 5.9 ms after (``ocusim bench render``, same machine, same run;
5.7 ms in a later run).

Scenes are plain pyrender data; the renderer owns the GL state: it uploads a mesh when it first appears, and only
it changes what is uploaded (:meth:`FastRenderer.update_mesh`, :meth:`FastRenderer.update_texture`).

Importing this module imports pyrender and OpenGL (after :func:`render.platform.ensure_offscreen_platform`).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import Any

import numpy as np

from render.platform import ensure_offscreen_platform

ensure_offscreen_platform()  # before pyrender imports OpenGL

import pyrender  # noqa: E402
from OpenGL import GL  # noqa: E402
from pyrender.constants import BufFlags, RenderFlags  # noqa: E402

from render.culling import chunk_runs  # noqa: E402
from render.errors import SceneError  # noqa: E402
from render.footprint import MASK_PX, Footprint, penumbra_share_of, reach_texels  # noqa: E402
from render.gl import RawGL, check, debug_enabled  # noqa: E402
from render.hints import DrawHints  # noqa: E402
from render.programs import (  # noqa: E402
    TEXTURE_UNIT_BASE_COLOR,
    TEXTURE_UNIT_EMISSIVE,
    TEXTURE_UNIT_SHADOW,
    ProgramCache,
    ShaderCache,
    View,
)

__all__ = ["FastRenderer", "MAX_SPOT_LIGHTS"]

MAX_LIGHTS_PER_KIND = 2  # directional, spot and point lights each, in pyrender's segmentation pass
MAX_SPOT_LIGHTS = 2  # lamps that are on, in our lit pass (render/shaders/mesh.frag unrolls them)
READBACK_POOL = 4  # readback arrays kept for reuse
DEFAULT_LIGHT_CLIP_MM = (0.2, 50.0)


def _shadow_bias_matrix(bias: float) -> np.ndarray:
    """Light clip coordinates -> shadow-map texture coordinates and depth (``[0, 1]``), the depth less ``bias``."""
    B = np.diag([0.5, 0.5, 0.5, 1.0])
    B[:3, 3] = [0.5, 0.5, 0.5 - bias]
    return B


# Depth bias in normalised light depth; the shadow pass also applies a slope-scaled polygon offset.
SHADOW_BIAS = 2e-5
SHADOW_BIAS_MATRIX = _shadow_bias_matrix(SHADOW_BIAS)
# The lit pass renders upside down (image row 0 at GL row 0) so that glReadPixels returns the rows top first, as
# images are stored: no flip, no copy. The mirror turns the winding, so front faces are clockwise.
FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])


def _additive(mesh) -> bool:
    """Whether ``mesh`` is drawn as light added to what lies behind it: a material of its with ``additive`` set true
    (the stained vitreous' specks, :class:`render.vitreous.VitreousLayer`)."""
    return any(getattr(p.material, "additive", False) for p in mesh.primitives)


def _reference_counts(arrays: list[np.ndarray]) -> list[int]:
    """``sys.getrefcount`` of each array in ``arrays`` (the list's reference and this function's included)."""
    return [sys.getrefcount(a) for a in arrays]


def _halve(a: np.ndarray) -> np.ndarray:
    """The next mipmap level of ``a`` (2h, 2w, C) uint8, filtered as Mesa's ``glGenerateMipmap`` does (llvmpipe,
    measured texel for texel): each row's pairs averaged rounding up, then the two rows' averages, rounding up."""
    x = a.astype(np.uint16)
    top = (x[0::2, 0::2] + x[0::2, 1::2] + 1) >> 1
    bottom = (x[1::2, 0::2] + x[1::2, 1::2] + 1) >> 1
    return ((top + bottom + 1) >> 1).astype(np.uint8)


def _framebuffer(w: int, h: int, formats: tuple[int, ...], samples: int = 0) -> tuple[int, list[int]]:
    """A framebuffer of ``w`` x ``h`` renderbuffers, one of each of ``formats`` (``GL_DEPTH_COMPONENT24`` the depth
    attachment, any other the colour attachment), multisampled when ``samples`` > 0; (its name, the
    renderbuffers' names in the order of ``formats``). Left bound for drawing."""
    fb = int(GL.glGenFramebuffers(1))
    GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
    rbs = []
    for fmt in formats:
        rb = int(GL.glGenRenderbuffers(1))
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
        if samples > 0:
            GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, w, h)
        else:
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, w, h)
        attachment = GL.GL_DEPTH_ATTACHMENT if fmt == GL.GL_DEPTH_COMPONENT24 else GL.GL_COLOR_ATTACHMENT0
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, attachment, GL.GL_RENDERBUFFER, rb)
        rbs.append(rb)
    return fb, rbs


def _hint(name: str) -> property:
    """A field of :attr:`FastRenderer.hints`, read and replaced by name (the benchmark's knobs)."""

    def get(self):
        return getattr(self.hints, name)

    def put(self, value):
        self.hints = replace(self.hints, **{name: value})

    return property(get, put, doc=f"``hints.{name}`` (setting it replaces the hints).")


class FastRenderer(pyrender.Renderer):
    """pyrender's renderer with our shadow and lit passes (see the module docstring).

    Segmentation images still go through pyrender's own pass.

    Args:
        width, height: one view's size, pixels.
        msaa_samples: multisampling (0: none).
        shadow_map_px: spot-light shadow-map side, pixels.

    Attributes:
        hints: the scene's :class:`render.hints.DrawHints` (replace them whole; the fields are also settable one
            by one as attributes of the renderer, which replaces the hints).
        msaa_samples: multisampling; the framebuffer follows it on the next frame whose size changed (set
            ``_main_fb_dims = (None, None)`` to rebuild it at once).
        stack: views the framebuffer holds (grows to the largest frame asked for).
        shadow_taps: depth comparisons a shadowed fragment takes over the penumbra (4, 8 or 16; each is a
            bilinear 2x2 PCF).
        point_size_px: the size of point primitives (the stained vitreous' specks), pixels.
            A mesh whose primitives' material has ``additive`` set true (the specks) is drawn last, as light added
            to what lies behind it (render/shaders/speck.vert; see the module docstring), and casts no shadow.
        shadow_culling: draw the patches of a chunked receiver (the retina) that no caster's shadow can reach
            without the shadow's comparisons (:mod:`render.footprint`: a small footprint pass a lamp a frame).
        lit_vertex_color: meshes lit per vertex that take no shadow, untextured and opaque, interpolate their
            whole linear colour (one varying) rather than each lamp's terms (render/shaders/mesh.vert).
        coarse_lamps: spot light -> its shadow map's side, for lamps whose map is coarse enough that a texel spans
            their penumbra: a pair of bilinear comparisons a fragment instead of ``shadow_taps`` (the chandelier on a
            CPU rasteriser); others take ``shadow_map_px``.
        gouraud_lamps: spot lights whose diffuse and specular terms are worked out per vertex and interpolated on
            the hints' ``dense`` meshes (mesh.vert's GOURAUD_LAMPS; their shadows stay per fragment): a wide lamp
            far from them (the chandelier on a CPU rasteriser).
        keep_still_shadows: a lamp whose casters, pose and beam are as they were at its last shadow map keeps that
            map and its footprint (:meth:`_depth_key`; the same depths, so the same image): a still light pipe
            and still instruments cost no shadow pass. shadow_maps_drawn / shadow_maps_kept count the lamps' maps
            drawn and kept.
    """

    shadow_casters = _hint("shadow_casters")
    vertex_lit = _hint("vertex_lit")
    unshadowed = _hint("unshadowed")
    cullers = _hint("cullers")
    draw_order = _hint("draw_order")
    light_clip_mm = _hint("light_clip_mm")
    dense = _hint("dense")

    def __init__(self, width: int, height: int, msaa_samples: int, shadow_map_px: int):
        super().__init__(width, height)
        self._program_cache = ShaderCache()
        self.msaa_samples = int(msaa_samples)
        self.shadow_map_px = int(shadow_map_px)
        self.hints = DrawHints()
        self.shadow_taps = 4
        self.point_size_px = 2.0
        self.shadow_culling = False
        self.lit_vertex_color = True
        self.coarse_lamps: dict = {}
        self.gouraud_lamps: frozenset = frozenset()
        self.stack = 2
        self._gl = RawGL(checked=debug_enabled())
        self.programs = ProgramCache(self._gl, self._program_cache,
                                     lambda primitive: self._get_primitive_program(primitive, 0, 0))
        self._compare_textures: set[int] = set()
        # A draw's model matrix, float32, staged here and passed by address (glUniform copies it at once; a
        # numpy array's address costs 2 us to ask for, a copy into this buffer 0.4 us).
        self._model = np.zeros((4, 4), np.float32)
        self._model_addr = self._model.ctypes.data
        self._frame = 0
        self._pool: list[np.ndarray] = []  # readback arrays (see _free_buffer)
        self._idle_refs: int | None = None
        self._max_rows: int | None = None
        self._mips: dict[int, tuple[Any, list[np.ndarray]]] = {}  # id(texture) -> (texture, its levels)
        # Each lamp's, from the last shadow pass (shadow_culling); None: its shadow looked up everywhere.
        self._footprints: list[Footprint | None] = []
        self._patch_flags: dict[int, tuple[Any, int, np.ndarray]] = {}  # id(mesh) -> (mesh, frame, lamp bits)
        self._mask_fb = self._mask_db = None
        # What each lamp's shadow map and footprint were drawn from (:meth:`_depth_key`): a lamp whose key is the
        # same draws neither again. Meshes' refills counted by update_mesh (mesh -> count), the key's part of them.
        self._shadow_keys: dict = {}
        self._footprint_keys: dict = {}
        self._refills: dict = {}
        # (id(primitive), buffers, lamps) -> (primitive, its additive program: speck.vert, speck.frag).
        self._additive_programs: dict[tuple, tuple[Any, Any]] = {}
        self._depth_writes_off = False  # an additive mesh drawn in this lit pass (depth writes to turn back on)
        self.shadow_maps_drawn = self.shadow_maps_kept = 0
        self.keep_still_shadows = True

    def delete(self) -> None:
        """Free the GL resources (the footprints' framebuffer too), in the context current now: the owner's
        (:meth:`render.renderer.OffscreenGL.close` makes it current first)."""
        if self._mask_fb is not None:
            GL.glDeleteFramebuffers(1, [self._mask_fb])
            GL.glDeleteRenderbuffers(1, [self._mask_db])
            self._mask_fb = self._mask_db = None
        super().delete()

    def __del__(self) -> None:
        # pyrender's Renderer.__del__ calls delete(): GL names freed in whatever context is current on the thread
        # the collector runs in -- another renderer's (names are per context: both have framebuffer 1), whose next
        # glBindFramebuffer then failed (invalid operation) when a renderer left open, a view thread's or a
        # failed test's, was collected. A renderer's objects go with its context (OffscreenGL.close, or the
        # context's own destruction when it is dropped unclosed).
        pass

    # -- what the scene changes ---------------------------------------------------------------------------------
    def update_mesh(self, mesh, positions: np.ndarray, normals: np.ndarray | None = None,
                    colors: np.ndarray | None = None, triangles: np.ndarray | None = None) -> None:
        """New vertex arrays for ``mesh`` (a pyrender ``Mesh`` of one primitive), and new triangles when the
        topology changed; uploaded at once when the mesh is in the context, else with it on the next frame.

        The same vertex count refills the buffers in place (``glBufferSubData``); another count rebuilds them.

        Args:
            mesh: the mesh.
            positions: (N, 3) float, the mesh's frame, mm.
            normals: (N, 3) float, required exactly when the primitive has normals.
            colors: (N, 4) float 0..1, required exactly when the primitive has vertex colours.
            triangles: (M, 3) integer vertex indices, M >= 1; None: the triangles stay (a primitive without
                indices, points, may change its vertex count without them).

        Raises:
            SceneError: a mesh of several primitives, an array of the wrong shape, or indices out of range.
        """
        if len(mesh.primitives) != 1:
            raise SceneError(f"update_mesh: mesh {mesh.name!r} has {len(mesh.primitives)} primitives, expected 1")
        prim = mesh.primitives[0]
        v = np.asarray(positions, np.float32)
        n_old = len(prim.positions)
        if v.ndim != 2 or v.shape[1] != 3:
            raise SceneError(f"update_mesh: positions of shape {v.shape}, expected (N, 3)")
        for name, arr, have, width in (("normals", normals, prim.normals is not None, 3),
                                       ("colors", colors, prim.color_0 is not None, 4)):
            if (arr is None) == have:
                raise SceneError(f"update_mesh: {name} {'missing' if have else 'given'}: mesh {mesh.name!r} "
                                 f"{'has' if have else 'has no'} vertex {name}")
            if arr is not None and np.shape(arr) != (len(v), width):
                raise SceneError(f"update_mesh: {name} of shape {np.shape(arr)}, expected ({len(v)}, {width})")
        if len(v) != n_old and (prim.texcoord_0 is not None or prim.texcoord_1 is not None or
                                prim.tangents is not None):
            raise SceneError(f"update_mesh: mesh {mesh.name!r} has texture coordinates or tangents: its vertex "
                             f"count cannot change ({n_old} -> {len(v)})")
        if triangles is None and len(v) != n_old and prim.indices is not None:
            raise SceneError(f"update_mesh: the vertex count changed ({n_old} -> {len(v)}) without new triangles")
        t = None
        if triangles is not None:
            t = np.asarray(triangles)
            if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or not np.issubdtype(t.dtype, np.integer):
                raise SceneError(f"update_mesh: triangles of shape {t.shape} dtype {t.dtype}, expected (M >= 1, 3) "
                                 "integers")
            if t.min() < 0 or t.max() >= len(v):
                raise SceneError(f"update_mesh: triangle indices in [{t.min()}, {t.max()}] outside [0, {len(v)})")
        self._refills[mesh] = self._refills.get(mesh, 0) + 1
        prim.positions = v
        if normals is not None:
            prim.normals = normals
        if colors is not None:
            prim.color_0 = colors
        if t is not None:
            prim.indices = t
        mesh._bounds = None
        if prim._vaid is None:
            return
        if len(v) != n_old:
            prim._remove_from_context()
            prim._add_to_context()
            return
        # One interleaved buffer, in the order pyrender lays it out.
        cols = [prim.positions, prim.normals, prim.tangents, prim.texcoord_0, prim.texcoord_1, prim.color_0]
        data = np.concatenate([a for a in cols if a is not None], axis=1, dtype=np.float32)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, prim._buffers[0])
        GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, data.nbytes, data)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)
        if t is not None:
            # The element buffer is the vertex array's state: bound with it.
            GL.glBindVertexArray(prim._vaid)
            GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, prim._buffers[-1])
            GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, 4 * t.size, np.ascontiguousarray(t, np.uint32),
                            GL.GL_DYNAMIC_DRAW)
            GL.glBindVertexArray(0)
        check(self._gl, f"update_mesh of {mesh.name!r}", self._frame)

    def update_texture(self, texture, image: np.ndarray, region: tuple[int, int, int, int] | None = None) -> None:
        """Write ``image`` into ``texture`` (a pyrender ``Texture`` with a uint8 source) at ``region``, and upload
        that part alone (``glTexSubImage2D``) when the texture is in the context, with the texels of its mipmap levels
        over that part (worked out here from a copy of the levels: regenerating a 2048x2048 texture's whole chain
        cost 35 ms on llvmpipe).

        Args:
            texture: the texture; its ``source`` (H, W, C) uint8, row 0 at the top, is written too.
            image: (h, w, C) uint8, row 0 at the top.
            region: (x, y, w, h) texels, ``x`` the column and ``y`` the row of the part's top-left texel in the
                source; None: the whole texture.

        Raises:
            SceneError: a texture without a uint8 source, an image of the wrong shape or dtype, or a region
                outside the texture.
        """
        src = texture.source
        if not isinstance(src, np.ndarray) or src.dtype != np.uint8 or src.ndim != 3:
            raise SceneError("update_texture: the texture has no (H, W, C) uint8 source")
        H, W, C = src.shape
        x, y, w, h = (0, 0, W, H) if region is None else (int(k) for k in region)
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
            raise SceneError(f"update_texture: region {(x, y, w, h)} outside the {W}x{H} texture")
        img = np.asarray(image)
        if img.shape != (h, w, C) or img.dtype != np.uint8:
            raise SceneError(f"update_texture: image of shape {img.shape} dtype {img.dtype}, expected ({h}, {w}, "
                             f"{C}) uint8")
        view = src[y:y + h, x:x + w]
        if not (img.ctypes.data == view.ctypes.data and img.strides == view.strides):
            view[...] = img
        if texture._texid is None:
            return
        fmt = {1: GL.GL_RED, 2: GL.GL_RG, 3: GL.GL_RGB, 4: GL.GL_RGBA}[C]
        levels = self._mip_levels(texture)
        GL.glBindTexture(GL.GL_TEXTURE_2D, texture._texid)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        try:
            x0, y0, x1, y1 = x, y, x + w, y + h
            for level, a in enumerate(levels or [src]):
                if level:
                    # The level's texels over the region, from the finer level's 2x2 blocks.
                    x0, y0, x1, y1 = x0 // 2, y0 // 2, -(-x1 // 2), -(-y1 // 2)
                    a[y0:y1, x0:x1] = _halve(levels[level - 1][2 * y0:2 * y1, 2 * x0:2 * x1])
                # GL's row 0 is the source's last (pyrender uploads the source flipped).
                data = np.ascontiguousarray(a[y0:y1, x0:x1][::-1])
                GL.glTexSubImage2D(GL.GL_TEXTURE_2D, level, x0, a.shape[0] - y1, x1 - x0, y1 - y0, fmt,
                                   GL.GL_UNSIGNED_BYTE, data)
            if levels is None:
                GL.glGenerateMipmap(GL.GL_TEXTURE_2D)
        finally:
            GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 4)
            GL.glBindTexture(GL.GL_TEXTURE_2D, 0)
        check(self._gl, "update_texture", self._frame)

    def _mip_levels(self, texture) -> list[np.ndarray] | None:
        """The texture's mipmap levels as this renderer keeps them on the CPU (level 0 is the source itself), so a
        region's coarser texels can be worked out and uploaded alone; None for a texture whose side is not a power
        of two (its whole mipmap chain is regenerated instead: on llvmpipe that took 35 ms for 2048x2048)."""
        entry = self._mips.get(id(texture))
        if entry is None or entry[0] is not texture or entry[1][0] is not texture.source:
            src = texture.source
            side = src.shape[0]
            if src.shape[1] != side or side & (side - 1):
                return None
            levels = [src]
            while levels[-1].shape[0] > 1:
                levels.append(_halve(levels[-1]))
            entry = self._mips[id(texture)] = (texture, levels)
        return entry[1]

    # -- passes ---------------------------------------------------------------------------------------------
    def render_view(self, scene, flags: int, shadow_pass: bool) -> np.ndarray:
        """Render one view from the scene's main camera; its colour (H, W, 3) uint8, row 0 at the top."""
        return self.render_views(scene, flags, [scene.main_camera_node], shadow_pass)[0]

    def render_views(self, scene, flags: int, camera_nodes: list, shadow_pass: bool = True) -> list[np.ndarray]:
        """Render the views of ``camera_nodes`` (any number, at least one) stacked in one framebuffer (one shadow
        pass, one clear, one readback) and return their colours, each (H, W, 3) uint8, row 0 at the top:
        contiguous parts of one new array, the caller's to keep. Each view is flushed before the next is set up,
        so a CPU rasteriser's threads draw one while the main thread prepares the next.

        Raises:
            SceneError: no views, or more than the GL's largest framebuffer holds.
            GLError: GL reported an error in the shadow pass or a view's lit pass (PyOpenGL's own ``GLError``
                for the calls it makes).
        """
        n = len(camera_nodes)
        if n == 0:
            raise SceneError("render_views: no camera nodes")
        if n > self.stack:
            if self._max_rows is None:
                self._max_rows = int(min(GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE),
                                         GL.glGetIntegerv(GL.GL_MAX_VIEWPORT_DIMS)[1]))
            if n * self.viewport_height > self._max_rows:
                raise SceneError(f"render_views: {n} views of {self.viewport_height} rows exceed this GL's "
                                 f"largest framebuffer ({self._max_rows} rows)")
            self.stack = n
        self._frame += 1
        poses: dict = {}
        lamps, shadows = self._prepare(scene, flags, shadow_pass, poses)
        self._clear(scene)
        for k, node in enumerate(camera_nodes):
            self._lit_pass(scene, node, lamps, shadows, k, poses)
            GL.glFlush()
        pixels = self._read_rows(n * self.viewport_height)
        h = self.viewport_height
        return [pixels[k * h:(k + 1) * h] for k in range(n)]

    def read_depth(self, n_views: int) -> list[np.ndarray]:
        """The window depth (0..1, 1 where nothing was drawn) of the last frame's first ``n_views`` stacked views,
        each (H, W) float32, row 0 at the top (as the colours): :func:`render.dof.linear_depth_mm` turns it into
        mm. Resolves the multisampled depth first when there is one.

        Raises:
            SceneError: more views than the framebuffer holds.
        """
        if not 0 < n_views <= self.stack:
            raise SceneError(f"read_depth: {n_views} views, the framebuffer holds {self.stack}")
        w, h = self.viewport_width, self.viewport_height
        rows = n_views * h
        self._bind_for_readback(rows, GL.GL_DEPTH_BUFFER_BIT)
        d = np.empty((rows, w), np.float32)
        GL.glReadPixels(0, 0, w, rows, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, d)
        check(self._gl, "read_depth", self._frame)
        return [d[k * h:(k + 1) * h] for k in range(n_views)]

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
            raise SceneError("scene: directional and point lights are not drawn by the ocusim renderer "
                             "(spot lights and ambient only)")
        for light in scene.lights:
            if isinstance(light, pyrender.SpotLight):
                size = self.coarse_lamps.get(light, self.shadow_map_px)
                tex = light.shadow_texture
                if tex is None or tex.width != size:
                    if tex is not None:
                        self._compare_textures.discard(tex._texid)  # GL may give its name to the next one
                    light._generate_shadow_texture(size=size)  # the old one freed by pyrender's setter
        self._update_context(scene, flags)
        for light in scene.lights:
            tex = getattr(light, "shadow_texture", None)
            if tex is not None and tex._texid not in self._compare_textures:
                self._setup_shadow_texture(tex)
        lamps = [ln for ln in scene.spot_light_nodes if ln.light.intensity > 0.0]
        if len(lamps) > MAX_SPOT_LIGHTS:
            raise SceneError(f"scene: {len(lamps)} spot lights on, the ocusim renderer draws {MAX_SPOT_LIGHTS}")
        shadows = bool(flags & RenderFlags.SHADOWS_SPOT)
        keys = {ln: self._depth_key(scene, ln, poses) for ln in lamps} if shadow_pass and shadows else {}
        if shadow_pass:
            # Before the shadow maps: reading a footprint back then waits for nothing else. A coarse lamp's pair of
            # comparisons costs less than its footprint would save (on llvmpipe 2.4 ms of CPU a frame the other way):
            # its shadow is looked up everywhere (None). A lamp whose casters and beam are as they were keeps its
            # footprint, and its shadow map (the same depths: the map's texels are left as they are).
            footprints = []
            if shadows and self.shadow_culling:
                last = dict(zip(self._footprint_keys.get("lamps", ()), self._footprints, strict=False))
                for ln in lamps:
                    if ln.light in self.coarse_lamps:
                        footprints.append(None)
                    elif self.keep_still_shadows and self._footprint_keys.get(ln) == keys[ln] \
                            and last.get(ln) is not None:
                        footprints.append(last[ln])
                    else:
                        footprints.append(self._footprint_pass(scene, ln, poses))
                        self._footprint_keys[ln] = keys[ln]
            self._footprints = footprints
            self._footprint_keys["lamps"] = tuple(lamps) if footprints else ()
        for ln in lamps if shadow_pass and shadows else ():
            if self.keep_still_shadows and self._shadow_keys.get(ln) == keys[ln]:
                self.shadow_maps_kept += 1
                continue
            self._shadow_pass(scene, ln, poses)
            self._shadow_keys[ln] = keys[ln]
            self.shadow_maps_drawn += 1
        return lamps, shadows

    def _depth_key(self, scene, light_node, poses: dict) -> tuple:
        """What the lamp's shadow map and footprint are drawn from: its map (name, side), its pose, cone, clip
        planes and beam, the casters and screen-door sets, each caster drawn (node, mesh, pose, refills) and the
        coarse lamps. Two frames with equal keys draw the same depths (meshes change only through
        :meth:`update_mesh`: the renderer owns what is uploaded)."""
        light = light_node.light
        hints = self.hints
        casters, screen_door = hints.shadow_casters, hints.screen_door
        tex = light.shadow_texture
        key = [tex._texid, tex.width, float(light.outerConeAngle), hints.light_clip_mm.get(light),
               hints.beams.get(light), light in self.coarse_lamps, casters, screen_door,
               self._pose(scene, light_node, poses).tobytes()]
        for node in scene.mesh_nodes:
            mesh = node.mesh
            if not mesh.is_visible or mesh.is_transparent or (casters is not None and mesh not in casters) \
                    or _additive(mesh):
                continue
            key.append((node, mesh, self._pose(scene, node, poses).tobytes(), self._refills.get(mesh, 0)))
        return tuple(key)

    def _setup_shadow_texture(self, tex) -> None:
        # Hardware depth comparison with bilinear filtering: a 2x2 PCF in one fetch. Outside the map the border
        # (depth 1) compares as lit.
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

    def _shadow_pass(self, scene, light_node, poses: dict) -> None:
        gl = self._gl
        light = light_node.light
        if self._shadow_fb is None:
            self._shadow_fb = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._shadow_fb)
        light.shadow_texture._bind()
        light.shadow_texture._bind_as_depth_attachment()
        VP = self._begin_depth_pass(scene, light_node, light.shadow_texture.width, poses)[2]
        # Slope-scaled bias against shadow acne on grazing surfaces.
        GL.glEnable(GL.GL_POLYGON_OFFSET_FILL)
        GL.glPolygonOffset(1.5, 4.0)
        try:
            self._shadow_draws(scene, VP, poses)
        finally:
            # Left as pyrender's passes expect it, also when a draw failed (they run after this one).
            gl.bind_vertex_array(0)
            gl.use_program(0)
            gl.disable(GL.GL_POLYGON_OFFSET_FILL)
        check(gl, "the shadow pass", self._frame)

    def _begin_depth_pass(self, scene, light_node, size: int, poses: dict) -> tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray]:
        """Set up a depth-only pass from the lamp into the bound framebuffer (``size`` px square): no colour,
        depth cleared, tested and written, no culling or blending. The lamp's view and projection matrices (4, 4)
        and their product ``P @ V`` (float32, C-contiguous)."""
        GL.glDrawBuffer(GL.GL_NONE)
        GL.glReadBuffer(GL.GL_NONE)
        GL.glViewport(0, 0, size, size)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthMask(GL.GL_TRUE)  # before the clear, which it masks
        GL.glDepthFunc(GL.GL_LESS)
        GL.glClear(GL.GL_DEPTH_BUFFER_BIT)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glDisable(GL.GL_BLEND)
        V, P = self._get_light_cam_matrices(scene, light_node, 0, poses)
        return V, P, np.ascontiguousarray(P @ V, np.float32)

    def _footprint_pass(self, scene, light_node, poses: dict) -> Footprint:
        """The lamp's footprint (:mod:`render.footprint`): the casters drawn filled and as edges into a small depth
        map of the shadow map's projection, read back."""
        gl = self._gl
        m = MASK_PX
        if self._mask_fb is None:
            self._mask_fb, (self._mask_db,) = _framebuffer(m, m, (GL.GL_DEPTH_COMPONENT24,))
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._mask_fb)
        V, P, VP = self._begin_depth_pass(scene, light_node, m, poses)
        try:
            # Filled, then as edges: a caster thinner than a texel still marks the texels its edges cross (each
            # vertex starts one of its triangle's edges, so it is marked too).
            for mode in (GL.GL_FILL, GL.GL_LINE):
                GL.glPolygonMode(GL.GL_FRONT_AND_BACK, mode)
                self._shadow_draws(scene, VP, poses, screen_door=False)
                # Before PyOpenGL's next call, which would raise on an error of ours without naming the pass.
                check(gl, "the footprint pass", self._frame)
        finally:
            GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
            gl.bind_vertex_array(0)
            gl.use_program(0)
        depth = np.empty((m, m), np.float32)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 4)
        GL.glReadPixels(0, 0, m, m, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, depth)
        check(gl, "the footprint pass", self._frame)
        beam = self.hints.beams.get(light_node.light)
        share = 0.0 if beam is None or light_node.light in self.coarse_lamps else \
            penumbra_share_of(beam.penumbra_uniform(float(P[0, 0])))
        return Footprint(SHADOW_BIAS_MATRIX @ P @ V, depth < 1.0,
                         reach_texels(light_node.light.shadow_texture.width, share))

    def _patch_groups(self, mesh, culler, pose: np.ndarray, visible: np.ndarray,
                      shadowed: bool) -> list[tuple[int | None, list[tuple[int, int]]]]:
        """A chunked mesh's visible patches as ``(shadow mask, face runs)`` groups: by the lamps whose footprints
        may reach each patch (:mod:`render.footprint`), or one group (mask None: every lamp) without them."""
        if not shadowed or not self._footprints:
            return [(None, chunk_runs(visible, culler.chunks))]
        entry = self._patch_flags.get(id(mesh))
        if entry is None or entry[0] is not mesh or entry[1] != self._frame:
            bits = np.zeros(len(culler.patch_ids), np.int64)
            for i, fp in enumerate(self._footprints):
                reached = True if fp is None else fp.may_shadow(pose, culler.vertices, culler.patch_ids)
                bits |= np.asarray(reached, np.int64) << i
            entry = self._patch_flags[id(mesh)] = (mesh, self._frame, bits)
        bits = entry[2]
        return [(int(b), chunk_runs(visible & (bits == b), culler.chunks)) for b in np.unique(bits[visible])]

    def _shadow_draws(self, scene, VP: np.ndarray, poses: dict, screen_door: bool = True) -> None:
        gl = self._gl
        casters = self.hints.shadow_casters
        screen_door = self.hints.screen_door if screen_door else frozenset()
        depth = self.programs.depth
        current = None
        for node in scene.mesh_nodes:
            mesh = node.mesh
            if not mesh.is_visible or mesh.is_transparent or _additive(mesh):
                continue
            if casters is not None and mesh not in casters:
                continue
            M = self._stage_model(self._pose(scene, node, poses))
            for primitive in mesh.primitives:
                p = depth(primitive, mesh in screen_door)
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
        near, far = self.hints.light_clip_mm.get(light, DEFAULT_LIGHT_CLIP_MM)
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
        """The spot lights' uniforms, arrays over ``lamps``: the beam of each one's :class:`render.light.Beam`
        (fall-off, penumbra), or one whose half-intensity angle is pyrender's outer cone."""
        out: dict[str, list] = {k: [] for k in ("spot_position", "spot_direction", "spot_radiance", "spot_cone",
                                                "spot_penumbra", "spot_shadow_matrix")}
        beams = self.hints.beams
        for ln in lamps:
            light = ln.light
            pose = self._pose(scene, ln, poses)
            out["spot_position"].append(pose[:3, 3])
            out["spot_direction"].append(-pose[:3, 2])
            out["spot_radiance"].append(np.asarray(light.color) * light.intensity)
            V, P = self._get_light_cam_matrices(scene, ln, 0, poses)
            beam = beams.get(light)
            if beam is None:
                out["spot_cone"].append([1.0 / (1.0 - np.cos(light.outerConeAngle)), 0.0])
                out["spot_penumbra"].append([0.0, 0.0])
            else:
                out["spot_cone"].append(beam.cone_uniform())
                out["spot_penumbra"].append(beam.penumbra_uniform(float(P[0, 0])))
            out["spot_shadow_matrix"].append(SHADOW_BIAS_MATRIX @ P @ V)
        return {k: np.ascontiguousarray(v, np.float32) for k, v in out.items()}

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
        GL.glPointSize(self.point_size_px)
        GL.glFrontFace(GL.GL_CW)
        try:
            self._lit_draws(scene, camera_node, lamps, shadows, slot, poses)
        finally:
            # Left as pyrender's passes expect it, also when a draw failed (segmentation may come next).
            gl.bind_vertex_array(0)
            gl.use_program(0)
            if self._depth_writes_off:
                GL.glDepthMask(GL.GL_TRUE)
                self._depth_writes_off = False
            gl.disable(GL.GL_BLEND)
            gl.active_texture(GL.GL_TEXTURE0)
            gl.front_face(GL.GL_CCW)
        check(gl, f"the lit pass of view {slot}", self._frame)

    def _lit_draws(self, scene, camera_node, lamps, shadows: bool, slot: int, poses: dict) -> None:
        gl = self._gl
        hints = self.hints
        cullers, unshadowed, vertex_lit, patched = hints.cullers, hints.unshadowed, hints.vertex_lit, hints.patched
        programs = self.programs
        cam_pose = self._pose(scene, camera_node, poses)
        P = camera_node.camera.get_projection_matrix(width=self.viewport_width, height=self.viewport_height)
        view = View(key=(self._frame, slot), frame=self._frame,
                    VP=np.ascontiguousarray(FLIP_Y @ P @ np.linalg.inv(cam_pose), np.float32),
                    cam_pos=np.ascontiguousarray(cam_pose[:3, 3], np.float32),
                    ambient=tuple(float(x) for x in scene.ambient_light),
                    lamps=self._lamp_uniforms(scene, lamps, poses) if lamps else {},
                    shadow_units=tuple(TEXTURE_UNIT_SHADOW + i for i in range(len(lamps))))
        one_tap = 0
        if shadows:
            for i, ln in enumerate(lamps):
                gl.active_texture(GL.GL_TEXTURE0 + TEXTURE_UNIT_SHADOW + i)
                gl.bind_texture(GL.GL_TEXTURE_2D, ln.light.shadow_texture._texid)
                if ln.light in self.coarse_lamps:
                    one_tap |= 1 << i
        gouraud = sum(1 << i for i, ln in enumerate(lamps) if ln.light in self.gouraud_lamps)
        dense = hints.dense
        current = None
        blend = cull = None
        bound = {TEXTURE_UNIT_BASE_COLOR: None, TEXTURE_UNIT_EMISSIVE: None}
        whole = [(None, None)]
        for node in self._view_order(scene, cam_pose[:3, 3], poses):
            mesh = node.mesh
            pose = self._pose(scene, node, poses)
            groups = whole
            shadowed = shadows and mesh not in unshadowed
            culler = cullers.get(mesh)
            if culler is None and node.name in patched:
                culler = patched[node.name].patches
            if culler is not None:
                visible = culler.visible(np.linalg.solve(pose, np.append(cam_pose[:3, 3], 1.0))[:3])
                if not visible.any():
                    continue
                groups = self._patch_groups(mesh, culler, pose, visible, shadowed)
            M = self._stage_model(pose)
            additive = _additive(mesh)
            if additive and not self._depth_writes_off:
                # Light added to what lies behind (drawn last: _view_order): tested against the depths drawn, writing
                # none (a speck hides neither the scene nor another speck).
                GL.glDepthMask(GL.GL_FALSE)
                self._depth_writes_off = True
            for primitive, (mask, runs) in ((pr, g) for pr in mesh.primitives for g in groups):
                if additive:
                    p = self._additive_program(primitive, len(lamps))
                else:
                    p = programs.lit(primitive, len(lamps), shadowed, mesh in vertex_lit, self.shadow_taps, mask,
                                     self.lit_vertex_color, one_tap, gouraud if node.name in dense else 0)
                if p is not current:
                    current = p
                    gl.use_program(p.pid)
                p.set_view(view)
                gl.uniform_matrix4fv(p.M, 1, 1, M)
                material = primitive.material
                p.set_material(material, programs.material(material)[2])
                for unit, tex in ((TEXTURE_UNIT_BASE_COLOR, material.baseColorTexture),
                                  (TEXTURE_UNIT_EMISSIVE, material.emissiveTexture)):
                    if tex is not None and bound[unit] != tex._texid:
                        bound[unit] = tex._texid
                        gl.active_texture(GL.GL_TEXTURE0 + unit)
                        gl.bind_texture(GL.GL_TEXTURE_2D, tex._texid)
                want_blend = "screen" if additive else material.alphaMode == "BLEND"
                if want_blend != blend:
                    blend = want_blend
                    if blend == "screen":
                        # src + dst (1 - src): light added, never darker, in any order (speck.vert says why not
                        # ONE, ONE).
                        gl.enable(GL.GL_BLEND)
                        gl.blend_func(GL.GL_ONE_MINUS_DST_COLOR, GL.GL_ONE)
                    elif blend:
                        gl.enable(GL.GL_BLEND)
                        # premultiplied (PREMULTIPLY), what lies behind passed per channel (mesh.frag's
                        # frag_transmit: 1 - alpha for an undyed sheet, as ONE_MINUS_SRC_ALPHA)
                        gl.blend_func(GL.GL_ONE, GL.GL_SRC1_COLOR)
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

    def _additive_program(self, primitive, n_lamps: int):
        """The lit pass's program of an additive ``primitive`` (render/shaders/speck.vert) with ``n_lamps`` spot
        lights, compiled once."""
        key = (id(primitive), int(primitive.buf_flags), n_lamps)
        entry = self._additive_programs.get(key)
        if entry is None or entry[0] is not primitive:
            # The instance matrix follows the primitive's other buffers, in pyrender's order.
            loc = 1 + sum(bool(primitive.buf_flags & f) for f in (
                BufFlags.NORMAL, BufFlags.TANGENT, BufFlags.TEXCOORD_0, BufFlags.TEXCOORD_1, BufFlags.COLOR_0,
                BufFlags.JOINTS_0, BufFlags.WEIGHTS_0))
            program = self._program_cache.get_program("speck.vert", "speck.frag",
                                                      defines={"INST_M_LOC": loc, "N_SPOT_LIGHTS": n_lamps})
            entry = self._additive_programs[key] = (primitive, program)
        return self.programs.program_of(entry[1])

    def _draw(self, primitive, runs: list[tuple[int, int]] | None = None) -> None:
        """Draw ``primitive`` (triangles, indexed, when ``runs`` of (first face, n faces) are given); leaves its
        vertex array bound."""
        gl = self._gl
        if primitive._vaid is None:
            raise SceneError("a primitive not added to the GL context")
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
        # there is. Opaque ones go first in the given order (occluders such as the iris before the retina behind
        # them, so early depth tests reject hidden fragments), then the translucent ones far to near, then the
        # additive ones (light added to all that lies behind them: in any order).
        order = self.hints.draw_order or {}
        shadow_only = self.hints.shadow_only
        solid, clear, added = [], [], []
        for node in scene.mesh_nodes:
            if node.mesh.is_visible and node.mesh not in shadow_only:
                if _additive(node.mesh):
                    added.append(node)
                else:
                    (clear if node.mesh.is_transparent else solid).append(node)

        def dist(n):
            return float(np.linalg.norm(self._pose(scene, n, poses)[:3, 3] - cam))

        solid.sort(key=lambda n: (order.get(n.name, 0), dist(n)))
        # Sheets at one distance (the ILM and the membrane share the eye's pose) by rank: the scene's set of nodes
        # has no order of its own, and blending is not commutative (the pair's look changed from process to process).
        clear.sort(key=lambda n: (-dist(n), order.get(n.name, 0)))
        return solid + clear + added

    def _compute_max_n_lights(self, flags):
        # pyrender sizes the light arrays by the free texture units (26 spot lights with shadows), and every
        # fragment then carries 26 shadow samplers; its segmentation pass is all that still asks.
        return [MAX_LIGHTS_PER_KIND] * 3

    # -- framebuffer ------------------------------------------------------------------------------------------
    def _configure_main_framebuffer(self):
        dims = (self.viewport_width, self.stack * self.viewport_height)
        if self._main_fb is not None and self._main_fb_dims == dims:
            return
        self._delete_main_framebuffer()
        w, h = dims
        formats = (GL.GL_RGBA8, GL.GL_DEPTH_COMPONENT24)
        self._main_fb, (self._main_cb, self._main_db) = _framebuffer(w, h, formats)
        if self.msaa_samples > 0:
            self._main_fb_ms, (self._main_cb_ms, self._main_db_ms) = _framebuffer(w, h, formats, self.msaa_samples)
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

    def _bind_for_readback(self, h: int, buffer: int = GL.GL_COLOR_BUFFER_BIT) -> None:
        """Resolve the multisampled framebuffer's ``h`` bottom rows of ``buffer`` (``GL_COLOR_BUFFER_BIT`` or
        ``GL_DEPTH_BUFFER_BIT``; when there is one) and bind the result for reading: colour rows packed without
        padding (RGB bytes), depth rows at 4 bytes (floats)."""
        w = self.viewport_width
        if self._main_fb_ms != self._main_fb:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
            GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, buffer, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1 if buffer == GL.GL_COLOR_BUFFER_BIT else 4)

    def _free_buffer(self, shape: tuple[int, int, int]) -> np.ndarray:
        """A uint8 array of ``shape`` that nobody else holds: a pooled one whose images (views of it) were all
        dropped, else a new one (pooled from then on). A frame's images are the caller's; reusing their memory
        once released saves the page faults of a new allocation every frame (a stereo pair at 1280x1024 is
        7.9 MB). Every view of a pooled array, and every view of a view, holds the array itself as its base, so
        the array's reference count says whether any image of it is alive; the count of an unheld one is measured
        once, through the same function (counts differ between Python versions)."""
        if self._idle_refs is None:
            self._idle_refs = _reference_counts([np.empty(1, np.uint8)])[0]
        for buf, refs in zip(self._pool, _reference_counts(self._pool), strict=True):
            if buf.shape == shape and refs <= self._idle_refs:
                return buf
        buf = np.empty(shape, np.uint8)
        self._pool = [b for b in self._pool if b.shape == shape][-(READBACK_POOL - 1):] + [buf]
        return buf
