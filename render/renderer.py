"""The offscreen renderer: a GL context (:mod:`render.platform`) and the passes that draw pyrender scenes into it
(:mod:`render.passes`), behind one object that makes the context current before every call.

This module imports neither OpenGL nor pyrender at import time (they are imported when an :class:`OffscreenGL` is
made, after the platform is chosen), so ``import render`` works on a machine with no display. How the passes are
made fast is in :mod:`render.passes`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from render.errors import SceneError
from render.hints import DrawHints
from render.platform import OffscreenContext, ensure_offscreen_platform

__all__ = ["OffscreenGL", "ensure_offscreen_platform"]


class OffscreenGL:
    """An offscreen GL context (EGL on a GPU or on Mesa llvmpipe; OSMesa if ``PYOPENGL_PLATFORM=osmesa``) and the
    renderer that draws pyrender scenes into it.

    Args:
        width, height: image size per view, pixels.
        msaa_samples: multisampling (0: none; 4 is pyrender's default, affordable on a GPU).
        shadow_map_px: spot-light shadow-map side, pixels (a power of two).

    Attributes:
        renderer: the :class:`render.passes.FastRenderer` (its ``hints`` and ``msaa_samples`` may be changed
            between frames).

    Raises:
        SceneError: a size that is not positive, a shadow map that is not a power of two.
        GLError: no offscreen platform (OpenGL imported for another one first).

    The EGL device is ``EGL_DEVICE_ID`` (default 0), as in pyrender.
    """

    def __init__(self, width: int, height: int, msaa_samples: int = 0, shadow_map_px: int = 512):
        if width <= 0 or height <= 0:
            raise SceneError(f"image size {width}x{height}: must be positive")
        if shadow_map_px <= 0 or shadow_map_px & (shadow_map_px - 1):
            raise SceneError(f"shadow_map_px = {shadow_map_px}: must be a positive power of two")
        if msaa_samples < 0:
            raise SceneError(f"msaa_samples = {msaa_samples}: must be >= 0")
        ensure_offscreen_platform()
        self._context: OffscreenContext | None = OffscreenContext(width, height)
        from render.passes import FastRenderer

        self.renderer: Any = FastRenderer(width, height, msaa_samples, shadow_map_px)
        self.width, self.height = width, height

    def _current(self) -> Any:
        if self._context is None:
            raise SceneError("the renderer is closed")
        self._context.make_current()
        return self.renderer

    def gl_renderer_name(self) -> str:
        """The GL_RENDERER string (``llvmpipe (...)`` on the CPU, the GPU's name otherwise)."""
        from OpenGL import GL

        self._current()
        return GL.glGetString(GL.GL_RENDERER).decode()

    def make_current(self) -> None:
        """Make this context current."""
        self._current()

    def set_hints(self, hints: DrawHints) -> None:
        """Draw with ``hints`` from the next frame on."""
        self.renderer.hints = hints

    def render(self, scene: Any, flags: int, shadow_pass: bool = True) -> np.ndarray:
        """Render ``scene`` from its main camera; colour (H, W, 3) uint8, row 0 at the top."""
        return self._current().render_view(scene, flags, shadow_pass)

    def render_views(self, scene: Any, flags: int, camera_nodes: list) -> list[np.ndarray]:
        """Render ``scene`` from each of ``camera_nodes`` (any number; one shadow pass for all); colours (H, W, 3)
        uint8, row 0 at the top. The scene's main camera is left as it was."""
        return self._current().render_views(scene, flags, camera_nodes)

    def render_segmentation(self, scene: Any, seg_node_map: dict) -> np.ndarray:
        """A segmentation image (H, W, 3) uint8 of the nodes in ``seg_node_map`` (node -> RGB), others black."""
        from pyrender.constants import RenderFlags

        r = self._current()
        r._update_context(scene, RenderFlags.SEG)
        return r._forward_pass(scene, RenderFlags.SEG | RenderFlags.OFFSCREEN, seg_node_map=seg_node_map)

    def update_mesh(self, mesh: Any, positions: np.ndarray, normals: np.ndarray | None = None,
                    colors: np.ndarray | None = None, triangles: np.ndarray | None = None) -> None:
        """See :meth:`render.passes.FastRenderer.update_mesh`."""
        self._current().update_mesh(mesh, positions, normals, colors, triangles)

    def update_texture(self, texture: Any, image: np.ndarray,
                       region: tuple[int, int, int, int] | None = None) -> None:
        """See :meth:`render.passes.FastRenderer.update_texture`."""
        self._current().update_texture(texture, image, region)

    def close(self) -> None:
        """Free the GL resources and the context (once; later calls do nothing)."""
        if self._context is None:
            return
        self._context.make_current()
        self.renderer.delete()
        self._context.delete()
        self._context = None

    def __enter__(self) -> OffscreenGL:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
