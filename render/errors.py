"""The render package's errors: one base, :class:`RenderError`, under the project's :class:`OcusimError`.

Each class keeps the builtin it derived from before (``ValueError``, ``RuntimeError``) as a second base, so callers
that catch those still do.
"""

from __future__ import annotations

from mechanical.errors import OcusimError

__all__ = ["GLError", "RenderError", "SceneError", "WindowError"]


class RenderError(OcusimError):
    """An error of the render package: a scene input it cannot draw, a GL failure, a window it cannot open."""


class SceneError(RenderError, ValueError):
    """An input the scene or the renderer cannot draw (a wrong shape, a non-finite value, an unknown name); the
    message names the argument."""


class GLError(RenderError, RuntimeError):
    """OpenGL reported an error; the message names the pass (or, with ``OCUSIM_GL_DEBUG=1``, the call) and the
    frame."""


class WindowError(RenderError, RuntimeError):
    """A window that could not be opened (no display, no GL); the message says why."""
