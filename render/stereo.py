"""The stereo pair: one offscreen context, one scene, two views a frame.

The lamp's shadow map depends on the light and the instruments, not on the eye that looks, so it is rendered once
a stereo frame; the two views are drawn stacked in one framebuffer and read back at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from render.renderer import OffscreenGL
from render.scene import EyeScene


@dataclass(frozen=True)
class RenderSettings:
    """How the pair is drawn.

    Attributes:
        shadows: the lamp's shadow (spot-light shadow mapping).
        msaa_samples: multisampling (0 on the CPU; 4 is affordable on a GPU).
        shadow_map_px: the shadow map's side, pixels.
        pupil_culling: draw only the retina patches the pupil can show; None chooses by renderer: on for software
            GL (llvmpipe, where fragments are dear), off on a GPU, where the culling's CPU cost outweighs the
            fragments it saves (on an H100 at 800x600: 10.8 ms a stereo frame with it, 7.7 ms without, measured
            before the draw loop went through ctypes).
    """

    shadows: bool = True
    msaa_samples: int = 0
    shadow_map_px: int = 512
    pupil_culling: bool | None = None


class StereoRenderer:
    """Renders :class:`EyeScene` from both microscope cameras into numpy images."""

    def __init__(self, scene: EyeScene, settings: RenderSettings = RenderSettings()):
        ms = scene.microscope.settings
        self.scene = scene
        self.settings = settings
        self.gl = OffscreenGL(ms.width, ms.height, settings.msaa_samples, settings.shadow_map_px)
        r = self.gl.renderer
        r.shadow_casters = scene.casters
        r.vertex_lit = scene.vertex_lit
        r.unshadowed = scene.unshadowed
        culling = self.settings.pupil_culling
        if culling is None:
            name = self.gl.gl_renderer_name().lower()
            culling = any(soft in name for soft in ("llvmpipe", "softpipe", "swrast"))
        r.cullers = scene.cullers if culling else {}
        r.draw_order = scene.draw_order
        r.light_clip_mm[id(scene.lamp)] = (0.2, 4.0 * scene.rig.eye_radius_mm)

    @property
    def flags(self) -> int:
        """The pyrender render flags in use."""
        from pyrender.constants import RenderFlags

        return RenderFlags.SHADOWS_SPOT if self.settings.shadows else RenderFlags.NONE

    def render_eye(self, name: str, shadow_pass: bool = True) -> np.ndarray:
        """One view (H, W, 3) uint8 from camera ``left`` or ``right``."""
        self.scene.use_camera(name)
        return self.gl.render(self.scene.scene, self.flags, shadow_pass=shadow_pass)

    def render(self) -> dict[str, np.ndarray]:
        """Both views: ``{"left": (H, W, 3) uint8, "right": ...}``, drawn stacked in one framebuffer."""
        nodes = [self.scene.nodes[f"camera/{name}"] for name in ("left", "right")]
        left, right = self.gl.render_views(self.scene.scene, self.flags, nodes)
        return {"left": left, "right": right}

    def segmentation(self, name: str, nodes: dict[str, tuple[int, int, int]]) -> np.ndarray:
        """Segmentation image (H, W, 3) uint8 from camera ``name`` of the named nodes (name -> RGB), others black,
        drawn without occlusion by anything else."""
        self.scene.use_camera(name)
        seg = {self.scene.nodes[k]: np.array(c) for k, c in nodes.items()}
        return self.gl.render_segmentation(self.scene.scene, seg)

    def set_membrane(self, tissue: dict[str, np.ndarray] | None) -> None:
        """See :meth:`EyeScene.set_membrane`."""
        self.scene.set_membrane(tissue, self.gl)

    def close(self) -> None:
        """Free the GL context."""
        self.gl.close()

    def __enter__(self) -> StereoRenderer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
