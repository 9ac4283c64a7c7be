"""Shader programs: our shaders (``render/shaders``) where we have them, the uniforms a program holds, and the
program of each primitive, worked out once.

A program keeps its uniforms between draws and frames, so what is set once stays: the sampler units and the ambient
light until they change, the lamps once a frame, the camera once a view, a material's constants only when the
program's last draw had another material; ``M`` alone is set every draw. Locations are looked up once.

Importing this module imports pyrender and OpenGL (after :func:`render.platform.ensure_offscreen_platform`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from render.platform import ensure_offscreen_platform

ensure_offscreen_platform()  # before pyrender imports OpenGL

import pyrender  # noqa: E402
from OpenGL import GL  # noqa: E402
from pyrender.constants import BufFlags, TexFlags  # noqa: E402
from pyrender.shader_program import ShaderProgramCache  # noqa: E402

from render.gl import RawGL  # noqa: E402

__all__ = ["MIN_SHININESS", "Program", "ProgramCache", "ShaderCache", "View", "material_constants", "pack_uniforms"]

SHADER_DIR = Path(__file__).with_name("shaders")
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
        # a translucent sheet's dye (PREMULTIPLY): what it lets through of what lies behind, per channel, where it is
        # opaque (0: nothing, the plain alpha blend); mesh.frag's frag_transmit
        "sheet_transmittance": np.asarray(sheet_transmittance(material), np.float32),
    }


def sheet_transmittance(material: Any) -> tuple[float, float, float]:
    """A translucent material's dye: its ``transmittance`` (RGB 0..1, display values) if set, else black."""
    t = getattr(material, "transmittance", None)
    return (0.0, 0.0, 0.0) if t is None else tuple(float(x) for x in t)


def pack_uniforms(constants: dict[str, Any]) -> list[tuple[str, int, int, Any]]:
    """Uniform values as (name, components, count, float or address of float32 data) for :class:`Program`; the
    arrays must outlive the returned list (the caller keeps ``constants``)."""
    out = []
    for name, value in constants.items():
        if isinstance(value, float):
            out.append((name, 1, 1, value))
        else:
            n = value.shape[-1]
            out.append((name, n, value.size // n, value.ctypes.data))
    return out


class View(NamedTuple):
    """One view's uniforms: ``key`` (frame, slot) tells views apart, ``frame`` frames; float32 arrays."""

    key: tuple[int, int]
    frame: int
    VP: np.ndarray  # projection times view (times the flip of the forward pass)
    cam_pos: np.ndarray
    ambient: tuple[float, ...]
    lamps: dict[str, np.ndarray]  # the spot lights' arrays (render.passes.FastRenderer._lamp_uniforms)
    shadow_units: tuple[int, ...]  # texture units of the lamps' shadow maps


class Program:
    """A linked program, its uniform locations (looked up once) and the values it holds (see the module
    docstring)."""

    def __init__(self, program, gl: RawGL):
        self.program = program
        self.pid = int(program._program_id)
        self.gl = gl
        self._gl_get = GL.glGetUniformLocation
        self._loc: dict[str, int] = {}
        self.view = None  # the view key its camera uniforms were set for
        self.frame = None  # the frame key of its lamp uniforms
        self.material = None  # the material whose constants it holds
        self.packed = None  # and the packed constants it set (a new list when the material changed)
        self.constants: dict[str, Any] = {}  # name -> value last set (samplers, ambient)
        self.M = self.loc("M")

    def loc(self, name: str) -> int:
        """The uniform's location (-1: the program has none of that name)."""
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

    def set_view(self, v: View) -> None:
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
        if self.material is material and self.packed is packed:
            return
        self.material, self.packed = material, packed
        for name, n, count, value in packed:
            loc = self.loc(name)
            if loc < 0:
                continue
            if n == 1:
                self.gl.uniform1f(loc, value)
            else:
                self.gl.uniformfv[n](loc, count, value)


class ShaderCache(ShaderProgramCache):
    """Our shaders where we have them (forward and shadow passes), pyrender's for the rest (segmentation)."""

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        def pick(name):
            if name is None:
                return None
            ours = SHADER_DIR / name
            return str(ours) if ours.exists() else str(Path(pyrender.__file__).with_name("shaders") / name)

        return super().get_program(pick(vertex_shader), pick(fragment_shader), pick(geometry_shader), defines)


class ProgramCache:
    """The program of each primitive for each pass, and each material's packed constants, worked out once.

    Args:
        gl: the per-draw entry points the programs set their uniforms through.
        shaders: the compiled shaders (pyrender's cache, so ``Renderer.delete`` frees them).
        depth_program: pyrender's choice of a primitive's depth-only program (``Renderer._get_primitive_program``
            with no flags).
    """

    def __init__(self, gl: RawGL, shaders: ShaderCache, depth_program: Callable[[Any], Any]):
        self.gl = gl
        self.shaders = shaders
        self._depth_of = depth_program
        self.programs: dict[int, Program] = {}  # program id -> its uniforms
        # (id(primitive), ...) -> (primitive, pyrender program): the defines, worked out once.
        self.primitive_programs: dict[tuple, tuple[Any, Any]] = {}
        # id(material) -> (material, its uniforms, packed): materials are not changed once drawn (the scene
        # changes poses, vertex arrays and visibility).
        self._materials: dict[int, tuple[Any, dict[str, Any], list]] = {}

    def material(self, material) -> tuple[Any, dict[str, Any], list]:
        """``(material, its constants (material_constants, float32), packed (pack_uniforms))``."""
        entry = self._materials.get(id(material))
        dye = getattr(material, "transmittance", None)  # (a membrane's stain changes it on the same material)
        if entry is None or entry[0] is not material or entry[3] != dye:
            constants = {k: v if isinstance(v, float) else np.ascontiguousarray(v, np.float32)
                         for k, v in material_constants(material).items()}
            entry = self._materials[id(material)] = (material, constants, pack_uniforms(constants), dye)
        return entry[:3]

    def program_of(self, program) -> Program:
        """The :class:`Program` of a pyrender program (linked on first use)."""
        p = self.programs.get(program._program_id)
        if p is None or p.program is not program:
            if not program._in_context():
                program._add_to_context()
            p = self.programs[program._program_id] = Program(program, self.gl)
        return p

    def depth(self, primitive, screen_door: bool = False) -> Program:
        """The shadow pass's program of ``primitive``; with ``screen_door``, one that writes every other texel
        (a translucent caster: see :class:`render.hints.DrawHints`)."""
        key = (id(primitive), int(primitive.buf_flags), screen_door, "depth")
        entry = self.primitive_programs.get(key)
        if entry is None or entry[0] is not primitive:
            if screen_door:
                loc = 1 + sum(bool(primitive.buf_flags & f) for f in (
                    BufFlags.NORMAL, BufFlags.TANGENT, BufFlags.TEXCOORD_0, BufFlags.TEXCOORD_1, BufFlags.COLOR_0,
                    BufFlags.JOINTS_0, BufFlags.WEIGHTS_0))
                program = self.shaders.get_program("mesh_depth.vert", "mesh_depth.frag",
                                                   defines={"INST_M_LOC": loc, "SCREEN_DOOR": 1})
            else:
                program = self._depth_of(primitive)
            entry = self.primitive_programs[key] = (primitive, program)
        return self.program_of(entry[1])

    def lit(self, primitive, n_lamps: int, shadows: bool, vertex_lit: bool, shadow_taps: int = 4,
            shadow_mask: int | None = None, lit_vertex_color: bool = True, one_tap_mask: int = 0,
            gouraud_mask: int = 0) -> Program:
        """The lit pass's program of ``primitive`` with ``n_lamps`` spot lights, shadowed (with ``shadow_taps``
        depth comparisons over the penumbra) or not, lit per vertex or per fragment; ``shadow_mask``: the lamps
        whose shadows are looked up (bit i for lamp i; None: all of them; 0 is unshadowed); ``lit_vertex_color``:
        an unshadowed, untextured, opaque mesh lit per vertex interpolates its whole colour (mesh.vert's
        LIT_VERTEX_COLOR), else each lamp's terms; ``one_tap_mask``: the lamps (bit i for lamp i) whose shadow is
        one bilinear comparison (mesh.frag's ``lit_one_tap``); ``gouraud_mask``: the lamps (bit i for lamp i) whose
        terms are worked out per vertex and interpolated on a mesh otherwise lit per fragment (mesh.vert's
        GOURAUD_LAMPS; their shadows stay per fragment; a two-sided mesh's normal turned to the camera per vertex)."""
        if shadows and shadow_mask is not None:
            shadow_mask &= (1 << n_lamps) - 1
            if shadow_mask == (1 << n_lamps) - 1:
                shadow_mask = None
            elif shadow_mask == 0:
                shadows, shadow_mask = False, None
        elif not shadows:
            shadow_mask = None
        one_tap_mask = int(one_tap_mask) & ((1 << n_lamps) - 1) if shadows else 0
        material = primitive.material
        gouraud_mask = int(gouraud_mask) & ((1 << n_lamps) - 1)
        if vertex_lit:
            gouraud_mask = 0  # lit per vertex already
        # The defines follow the primitive's buffers and material too (textures, gloss): both in the key.
        key = (id(primitive), id(primitive.material), int(primitive.buf_flags), n_lamps, shadows, vertex_lit,
               shadow_taps, shadow_mask, lit_vertex_color, one_tap_mask, gouraud_mask)
        entry = self.primitive_programs.get(key)
        if entry is not None and entry[0] is primitive:
            return self.program_of(entry[1])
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
            defines["SHADOW_TAPS"] = int(shadow_taps)
            if shadow_mask is not None:
                defines["SHADOW_MASK"] = int(shadow_mask)
            if one_tap_mask:
                defines["ONE_TAP_MASK"] = one_tap_mask
        if gouraud_mask:
            defines["GOURAUD_LAMPS"] = gouraud_mask
            if material.doubleSided:
                defines["GOURAUD_FACING"] = 1  # the vertex's normal turned to the camera, as mesh.frag's is
        if vertex_lit:
            defines["VERTEX_LIGHTING"] = 1
            if not lit_vertex_color:
                defines["LAMPS_APART"] = 1
        if self.material(primitive.material)[1]["shininess"] >= MIN_SHININESS:
            defines["SPECULAR"] = 1
        if primitive.material.alphaMode == "BLEND":
            defines["PREMULTIPLY"] = 1
        tf = primitive.material.tex_flags
        if tf & TexFlags.BASE_COLOR:
            defines["HAS_BASE_COLOR_TEX"] = 1
        if tf & TexFlags.EMISSIVE:
            defines["HAS_EMISSIVE_TEX"] = 1
        program = self.shaders.get_program("mesh.vert", "mesh.frag", defines=defines)
        self.primitive_programs[key] = (primitive, program)
        return self.program_of(program)
