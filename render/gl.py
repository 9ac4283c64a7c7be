"""The GL entry points of the per-draw path, called through ctypes, and the error checks a pass.

PyOpenGL's wrappers convert every numpy argument and check ``glGetError`` after every call: 11-13 us for a
``glUniformMatrix4fv`` from a numpy array, against 2.3 us here with an address (1 us for a ``glEnable``; on
llvmpipe, this project's CPU). A frame's few hundred such calls made that the largest cost of a GPU frame. Errors of
these calls are checked once a pass instead (:func:`check`), or after every call when ``OCUSIM_GL_DEBUG=1``
(:func:`debug_enabled`), which names the call.

Importing this module imports OpenGL: :func:`render.platform.ensure_offscreen_platform` is called first.
"""

from __future__ import annotations

import ctypes as c
import os

from render.errors import GLError
from render.platform import ensure_offscreen_platform

ensure_offscreen_platform()

from OpenGL import platform as _gl_platform  # noqa: E402

__all__ = ["RawGL", "check", "debug_enabled"]


def debug_enabled() -> bool:
    """Whether ``OCUSIM_GL_DEBUG`` asks for every per-draw call to be checked (any value but empty or ``0``)."""
    return os.environ.get("OCUSIM_GL_DEBUG", "") not in ("", "0")


class RawGL:
    """The per-draw GL calls as ctypes functions taking plain integers and addresses (see the module docstring).

    Args:
        checked: check ``glGetError`` after every call and raise :class:`GLError` naming the call and its
            arguments (slow: for finding a failing call).

    Raises:
        GLError: the GL library has no such entry point.
    """

    def __init__(self, checked: bool = False):
        def entry(name: str, restype, *argtypes):
            f = getattr(_gl_platform.PLATFORM.GL, name, None)
            addr = c.cast(f, c.c_void_p).value if f is not None else None
            if not addr:
                addr = _gl_platform.PLATFORM.getExtensionProcedure(name.encode())
            if not addr:
                raise GLError(f"OpenGL: no entry point {name}")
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
                    raise GLError(f"OpenGL error 0x{err:04x} in {name}{args}")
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


def check(gl: RawGL, where: str, frame: int) -> None:
    """Raise if a GL call failed since the last check (the unchecked calls of :class:`RawGL` among them).

    Args:
        gl: the entry points.
        where: the pass, for the message (``"the shadow pass"``).
        frame: the frame's number, for the message.

    Raises:
        GLError: the first pending error, with ``where`` and ``frame``.
    """
    err = gl.error()
    if err:
        raise GLError(f"OpenGL error 0x{err:04x} in {where} of frame {frame} (OCUSIM_GL_DEBUG=1 checks every call "
                      "and names the one that failed)")
