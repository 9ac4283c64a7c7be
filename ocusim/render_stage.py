"""The render stage of the vitrectomy loop: poses the scene from the tracker and draws the stereo pair.

Each call (the display rate, e.g. 30 Hz): the eye from ``sim.tracked.R_rig_eye``, the instruments from
``sim.tracked.tools`` (the last pose is held while a tool is not tracked; one never tracked is hidden), the tool's
kind and the forceps jaw from ``sim.rig.instruments["tool"]``, the membrane from ``sim.tissue``; writes
``sim.views`` and, with an output folder, appends to ``stereo.mp4`` (side by side) and writes
``snapshot_<t>s_{left,right}.png`` at the given times; with ``window``, shows the pair live (a closed window raises
:class:`WindowClosed`, which ends the run as Ctrl-C does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mechanical.rig import Rig
from ocusim.loop import Tick


class WindowClosed(Exception):
    """The live window is gone: the user closed it (``failure`` None) or its viewer ended otherwise (``failure``
    says how). The run stops; everything so far is kept."""

    def __init__(self, failure: str | None):
        super().__init__("the window was closed" if failure is None else f"the window was lost: {failure}")
        self.failure = failure


class RenderStage:
    """Draws the stereo microscope view (see the module docstring).

    Args:
        rig: the rig.
        out_dir: where the video and snapshots go; None for neither.
        width, height: pixels per eye.
        shadows: the light pipe's shadows.
        video: write ``stereo.mp4`` in ``out_dir``.
        snapshots_at_s: simulated times (s) at which PNG snapshots are written (the first frame at or after each).
        fps: the video's frame rate (the rate the stage runs at).
        window: ``side_by_side`` or ``two`` for a live window (:class:`render.sinks.WindowSink`), None for none.

    Raises:
        ValueError: an unknown window mode.
        render.sinks.WindowError: the window could not be opened (no display).
    """

    name = "render"

    def __init__(self, rig: Rig, out_dir: Path | None, width: int = 640, height: int = 480, shadows: bool = True,
                 video: bool = True, snapshots_at_s: list[float] | tuple[float, ...] = (1.0, 2.5, 4.0),
                 fps: float = 30.0, window: str | None = None):
        from render.microscope import Microscope, MicroscopeSettings
        from render.renderer import ensure_offscreen_platform

        ensure_offscreen_platform()
        from render.scene import EyeScene
        from render.stereo import RenderSettings, StereoRenderer

        self.rig = rig
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.scene = EyeScene(rig, Microscope(MicroscopeSettings(width=width, height=height), rig.eye_radius_mm,
                                              rig.eye_center_mm))
        self.renderer = StereoRenderer(self.scene, RenderSettings(shadows=shadows))
        self.video = None
        if self.out_dir is not None and video:
            from render.sinks import VideoWriter

            self.video = VideoWriter(self.out_dir / "stereo.mp4", fps)
        self.window = None
        if window:
            from render.sinks import WindowSink

            try:
                self.window = WindowSink(width, height, mode=window)
            except BaseException:
                self.close()
                raise
        self._snapshots = sorted(float(t) for t in snapshots_at_s) if self.out_dir is not None else []
        self.snapshots: list[Path] = []
        self.frames = 0

    def run(self, tick: Tick, sim: Any) -> None:
        """Pose the scene from ``sim`` and render; writes ``sim.views``."""
        sc = self.scene
        tracked = sim.tracked
        if tracked is not None and tracked.R_rig_eye is not None:
            sc.set_eye(tracked.R_rig_eye)
        if sim.rig is not None:
            tool = sim.rig.instruments["tool"]
            sc.set_tool(tool.name)
            sc.set_jaw(tool.jaw_opening)
        if tracked is not None:
            for trocar, pose in tracked.tools.items():
                name = sc.light_name if trocar == "light" else sc.tool_name
                sc.set_instrument(name, pose.tip_mm, pose.axis)
        if sim.tissue is not None:
            self.renderer.set_membrane(sim.tissue)
        views = self.renderer.render()
        sim.views = views
        self.frames += 1
        if self.video is not None:
            self.video.write(views)
        if self.window is not None and not self.window.show(views):
            raise WindowClosed(self.window.failure)
        while self._snapshots and tick.t + 1e-9 >= self._snapshots[0]:
            from render.sinks import write_png

            t = self._snapshots.pop(0)
            for eye in ("left", "right"):
                self.snapshots.append(write_png(self.out_dir / f"snapshot_{t:.2f}s_{eye}.png", views[eye]))

    def close(self) -> None:
        """Finish the video, close the window and free the GL context."""
        if self.window is not None:
            self.window.close()
        if self.video is not None:
            self.video.close()
        self.renderer.close()

