"""The render stage: poses the scene from the instruments' poses and draws the stereo microscope view.

Each call (the display rate, e.g. 30 Hz): the eye from ``sim.instruments.T_rig_eye``, each instrument from its pose
(a held pose stays where it was; one never tracked is hidden), the tool's kind and the forceps' jaw from the
controls, the light pipe's intensity from the ``light`` control, the microscope's zoom from ``magnification`` (10:
zoom 1), the vitrector's port opening and closing at the cut rate and duty cycle (averaged over the frame's
interval, as a camera's exposure would: a flicker at low rates, a steady half-covered port at high ones), the
membrane's view pulled from its layer (eye frame), the stained gel's specks from the vitreous' view (pulled only
when staining is on), contact damage painted where a retinal contact began and where it ended (with its peak
force), retinal breaks where the vitreous tore them; with the run's endolaser attached
(:meth:`RenderStage.attach_endolaser`), the aiming beam's spot where the probe in the tool trocar points
(``EndolaserStage.aiming``: the beam's size at that distance) and, where the endolaser burns another texture than
this view's (a view drawn in a thread of its own), its shots painted from the ``endolaser_shot`` events into this
one (``ShotPainter``: the same model, whitening over the first second); writes ``sim.views`` and, with an output folder,
appends to ``stereo.mkv`` (side by side; each frame written out at once, so a killed run leaves a video readable up
to its last whole frame: :class:`render.VideoWriter`) and writes ``snapshot_<t>s_{left,right}.png`` at the given
times; with ``window``, shows the pair live. A window the user closed, or lost otherwise, requests the run's stop
(``window closed`` or ``window lost: <how>``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mechanical.rig import Rig
from ocusim.loop import Tick
from ocusim.state import SimState

__all__ = ["RenderStage", "port_opening"]


class RenderStage:
    """Draws the stereo microscope view (see the module docstring).

    Args:
        rig: the rig.
        out_dir: where the video and snapshots go; None for neither.
        width, height: pixels per eye.
        shadows: the light pipe's shadows.
        video: write ``stereo.mkv`` in ``out_dir``.
        snapshots_at_s: simulated times (s) at which PNG snapshots are written (the first frame at or after each).
        fps: the video's frame rate (the rate the stage runs at).
        window: ``side_by_side`` or ``two`` for a live window (:class:`render.WindowSink`), None for none.
        texture_px: the retina texture's side, px (``render.EyeScene``; building it is most of the view's start:
            2048 took 9.1 s and 1024 1.7 s on the 2-core machine under load).
        viewing: the viewing system (``pupil``, ``wide``, ``macular``: :class:`render.MicroscopeSettings`).
        light_pipe: the light pipe's beam (``standard``, ``wide``); chandelier: add the chandelier.
        depth_of_field: blur about the microscope's focus (:mod:`render.dof`).
        stain_vitreous: the gel stained with triamcinolone (its specks drawn); ilm_stain: the ILM's dye (``bbg``,
            ``icg`` or None) for a run that draws an ILM.
        msaa_samples: multisampling (0 on the CPU).
        shadow_taps: the soft shadow's depth comparisons over its penumbra (``render.RenderSettings.shadow_taps``;
            None: by renderer).

    Raises:
        render.WindowError: the window could not be opened (no display).
    """

    name = "render"

    def __init__(self, rig: Rig, out_dir: Path | None, width: int = 640, height: int = 480, shadows: bool = True,
                 video: bool = True, snapshots_at_s: list[float] | tuple[float, ...] = (1.0, 2.5, 4.0),
                 fps: float = 30.0, window: str | None = None, texture_px: int = 2048, viewing: str = "pupil",
                 light_pipe: str = "standard", chandelier: bool = False, depth_of_field: bool = False,
                 stain_vitreous: bool = True, ilm_stain: str | None = None, msaa_samples: int = 0,
                 shadow_taps: int | None = None):
        self.rig = rig
        self.texture_px = int(texture_px)
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.settings = (width, height, shadows, video, fps, window)
        self.look = {"viewing": viewing, "light_pipe": light_pipe, "chandelier": chandelier,
                     "depth_of_field": depth_of_field, "stain_vitreous": stain_vitreous, "ilm_stain": ilm_stain,
                     "msaa_samples": msaa_samples, "shadow_taps": shadow_taps}
        self._events_seen = 0
        self._zoom = 1.0
        self._last_t: float | None = None
        self.damage_marks = 0
        self._snapshots = sorted(float(t) for t in snapshots_at_s) if self.out_dir is not None else []
        self.snapshots: list[Path] = []
        self.frames = 0
        self.scene = self.renderer = self.video = self.window = None
        self.endolaser = None  # the run's endolaser stage (attach_endolaser), or None
        self.shots = None  # a ShotPainter on this view's retina, where the endolaser burns another texture
        self._shots_checked = False
        # A line written over both eyes' views (video and window): what a live run tells the trainee, such as a
        # stage that does not keep real time; empty for none.
        self.overlay = ""

    def open(self, sim: SimState) -> None:
        """Build the scene, the GL context, the video writer and the window."""
        from render import (
            EyeScene,
            Microscope,
            MicroscopeSettings,
            RenderSettings,
            StereoRenderer,
            VideoWriter,
            WindowSink,
            ensure_offscreen_platform,
        )

        width, height, shadows, video, fps, window = self.settings
        if window:  # first: a missing display is said before seconds of building the scene
            self.window = WindowSink(width, height, mode=window)
        ensure_offscreen_platform()
        rig = self.rig
        look = self.look
        self.scene = EyeScene(rig, Microscope(MicroscopeSettings(width=width, height=height, viewing=look["viewing"]),
                                              rig.eye_radius_mm, rig.eye_center_mm), texture_px=self.texture_px,
                              light_pipe=look["light_pipe"], chandelier=look["chandelier"])
        self.scene.stain_vitreous(look["stain_vitreous"])
        self.scene.stain_ilm(look["ilm_stain"])
        self.renderer = StereoRenderer(self.scene, RenderSettings(shadows=shadows, msaa_samples=look["msaa_samples"],
                                                                  depth_of_field=look["depth_of_field"],
                                                                  shadow_taps=look["shadow_taps"]))
        if self.out_dir is not None and video:
            self.video = VideoWriter(self.out_dir / "stereo.mkv", fps)

    def run(self, tick: Tick, sim: SimState) -> None:
        """Pose the scene from ``sim`` and render; writes ``sim.views``."""
        sc = self.scene
        ins = sim.instruments
        T = ins.T_rig_eye
        R, t = T[:3, :3], T[:3, 3]
        if ins.eye_tracked:
            sc.set_eye(R)
        tool = ins.poses.get("tool")
        sc.set_tool(tool.instrument if tool is not None else (sim.controls.tool or self.rig.mount["tool"]))
        sc.set_jaw(sim.controls.jaw)
        for trocar, pose in ins.poses.items():
            name = sc.light_name if trocar == "light" else sc.tool_name
            sc.set_instrument(name, R @ pose.tip_mm + t, R @ pose.axis)
        controls = sim.controls.values
        sc.set_light(float(controls.light))
        zoom = float(controls.magnification) / 10.0
        if zoom != self._zoom:
            self._zoom = zoom
            sc.set_microscope(sc.microscope.with_settings(zoom=zoom))
        sc.set_port(port_opening(tick.t if self._last_t is None else self._last_t, tick.t,
                                 float(controls.cut_rate_cpm), str(controls.duty_cycle)))
        self._last_t = tick.t
        self._laser(sim)
        self._damage(sim)
        if self.shots is not None:
            self.shots.update(tick.t)
        membrane = sim.tissues.get("membrane")
        if membrane is not None:
            self.renderer.set_membrane(membrane.view())
        vitreous = sim.tissues.get("vitreous")
        if vitreous is not None and self.look["stain_vitreous"]:
            self.renderer.set_vitreous(vitreous.view())
        views = self.renderer.render()
        sim.views = views
        self.frames += 1
        if self.overlay:
            views = _with_overlay(views, self.overlay)
        if self.video is not None:
            self.video.write(views)
        if self.window is not None and not self.window.show(views):
            failure = self.window.failure
            sim.request_stop("window closed" if failure is None else f"window lost: {failure}")
        while self._snapshots and tick.t + 1e-9 >= self._snapshots[0]:
            from render import write_png

            snap_t = self._snapshots.pop(0)
            for eye in ("left", "right"):
                self.snapshots.append(write_png(self.out_dir / f"snapshot_{snap_t:.2f}s_{eye}.png", views[eye]))

    @property
    def viewing(self) -> str:
        """The viewing system in use (``pupil``, ``wide``, ``macular``)."""
        return self.look["viewing"] if self.scene is None else self.scene.microscope.settings.viewing

    def set_viewing(self, viewing: str | None = None) -> str:
        """Look through another viewing system from the next frame (the window's key calls this): ``viewing`` by
        name, or None for the next in ``render.VIEWING_SYSTEMS``; the zoom stays. Returns the system now in use.

        Raises:
            render.SceneError: an unknown name.
        """
        from render import VIEWING_SYSTEMS

        if viewing is None:
            viewing = VIEWING_SYSTEMS[(VIEWING_SYSTEMS.index(self.viewing) + 1) % len(VIEWING_SYSTEMS)]
        if self.scene is not None:
            mic = self.scene.microscope
            self.scene.set_microscope(mic.with_settings(viewing=viewing, field_deg=None))
        elif viewing not in VIEWING_SYSTEMS:
            from render import SceneError

            raise SceneError(f"microscope: viewing {viewing!r}: one of {', '.join(VIEWING_SYSTEMS)}")
        self.look["viewing"] = viewing
        return viewing

    @property
    def events_seen(self) -> int:
        """How many of the run's events the view has read (painted what they did)."""
        return self._events_seen

    def restart(self, retina_rgb: np.ndarray) -> None:
        """Begin the run again from the next frame (a tape's seek replays from the start): the retina's texels set to
        ``retina_rgb`` (as they were before anything was painted), the events read from the run's first, the port's
        clock started again, no endolaser (nor its painter) until one is attached."""
        rows, cols = retina_rgb.shape[:2]
        self.scene.retina.write((0, 0, cols, rows), retina_rgb)
        self._events_seen = 0
        self._last_t = None
        self.damage_marks = 0
        self.endolaser = None
        self.shots = None
        self._shots_checked = False

    def attach_endolaser(self, stage) -> None:
        """Show the endolaser ``stage``'s (``ocusim.stages.endolaser.EndolaserStage``) aiming beam from the next
        frame and, if the texture it burns is not this view's retina, paint its shots here from their events (the
        endolaser stage calls this when it opens with this stage as its ``render``; a live view's owner calls it for
        the view's own render stage)."""
        self.endolaser = stage
        self._shots_checked = False

    def _laser(self, sim: SimState) -> None:
        """The aiming spot, and the shot painter once the endolaser's texture is known (its stage open)."""
        from mechanical.endolaser import EndolaserError

        endo = self.endolaser
        if endo is None:
            return
        sc = self.scene
        if not self._shots_checked and endo.layer is not None:
            self._shots_checked = True
            if endo.layer is not sc.retina:  # the endolaser burns a texture of its own: paint its shots here too
                from ocusim.stages.endolaser import ShotPainter

                self.shots = ShotPainter(sc.retina, self.rig, endo.settings)
        try:
            a = endo.aiming(sim)
        except EndolaserError:  # a tip not inside the eye (a pose in the trocar's mouth): no beam on the retina
            a = None
        if a is None:
            sc.set_aim(None)
        else:
            sc.set_aim(a.point_mm, 1e-3 * endo.optics.spot_um(a.distance_mm))

    def _damage(self, sim: SimState) -> None:
        """Paint what the events since the last frame did to the retina: contacts at the instrument's tip (eye
        frame; only its direction from the eye centre counts), breaks where the vitreous made them."""
        events = sim.events.since(self._events_seen)
        self._events_seen += len(events)
        for e in events:
            if e.kind in ("retina_contact_start", "retina_contact_end"):
                pose = sim.instruments.poses.get(e.data.get("trocar", ""))
                if pose is None:
                    continue
                force = float(e.data.get("force_n", e.data.get("peak_force_n", 0.0)))
                self.scene.mark_contact(pose.tip_mm, force)
                self.damage_marks += 1
            elif e.kind == "retinal_break":
                self.scene.mark_break(np.asarray(e.data["position_mm"], float), float(e.data["size_mm"]))
                self.damage_marks += 1
            elif e.kind == "endolaser_shot" and self.shots is not None and self.shots.paint(e):
                self.damage_marks += 1

    def close(self) -> None:
        """Finish the video, close the window and free the GL context (whatever was opened)."""
        if self.window is not None:
            self.window.close()
        if self.video is not None:
            self.video.close()
        if self.renderer is not None:
            self.renderer.close()


DUTY_OPEN = {"biased_open": 0.7, "50_50": 0.5, "biased_closed": 0.3}  # the port's open share of a cut cycle
PORT_SAMPLES = 16  # samples of the port's opening over a frame's interval (and at least over a cycle)


def port_opening(t0: float, t1: float, cut_rate_cpm: float, duty_cycle: str) -> float:
    """The vitrector's port opening (0 closed .. 1 open) seen in a frame spanning ``t0`` .. ``t1`` (s): the cutter's
    guillotine cycle (``cut_rate_cpm`` cuts a minute; open for the duty cycle's share of each, the edges taking a
    tenth of the cycle each way) averaged over the interval, as an exposure would (a frame of no length samples
    ``t1``)."""
    if cut_rate_cpm <= 0.0:
        return 1.0
    period = 60.0 / cut_rate_cpm
    duty = DUTY_OPEN.get(duty_cycle, 0.5)
    edge = 0.1
    # PORT_SAMPLES a cycle at least, so a frame longer than a cycle does not alias it.
    n = int(min(4096, max(PORT_SAMPLES, np.ceil(PORT_SAMPLES * (t1 - t0) / period))))
    ts = (t0 + (np.arange(n) + 0.5) / n * (t1 - t0)) if t1 > t0 else np.array([t1])
    phase = (ts / period) % 1.0
    # 0 .. edge: opening; edge .. duty: open; duty .. duty + edge: closing; beyond: closed.
    f = np.clip(np.minimum(phase / edge, (duty + edge - phase) / edge), 0.0, 1.0)
    return float(f.mean())


def _with_overlay(views: dict, text: str) -> dict:
    """Copies of the views with ``text`` on a dark band at the top of each (cv2's Hershey font)."""
    import cv2

    out = {}
    for name, img in views.items():
        img = img.copy()
        h, w = img.shape[:2]
        scale = max(0.35, w / 1400.0)
        band = int(24 * scale / 0.45)
        img[:band] //= 3
        cv2.putText(img, text, (4, band - int(7 * scale / 0.45)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 220, 80),
                    1, cv2.LINE_AA)
        out[name] = img
    return out
