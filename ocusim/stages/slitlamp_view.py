"""The slit-lamp view stage of the photocoagulation mode: the binocular's two views (``render.slitlamp``) at the
display rate, into a side-by-side stereo video and PNG snapshots.

Each frame: the eye turned to the patient's pose, the contact lens's views (its mirrors, the central lens, the front
face: ``render.slitlamp.lens_views`` of the run's ``mechanical.three_mirror.LensGeometry``) moved with it, the slit
lamp's two eyepieces (its microscope's objectives :data:`STEREO_BASE_MM` apart, looking down its axis from the
objective, :data:`mechanical.slitlamp.WORKING_DISTANCE_MM` above the focal plane), the slit from the settings (width,
height, angle in mm on the focal plane; the lamp's power), the depth of field about the focal plane, and the aiming
beam where the laser's central ray lands (traced through the lens as the shot will be). The burns are in the
renderer's retina layer, which the laser stage paints (the renderer uploads only what changed).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mechanical.slitlamp import STEREO_REDUCED_DEG, WORKING_DISTANCE_MM, SlitLampSettings, stereo_base_mm
from ocusim.events import EventLog
from ocusim.loop import Tick
from ocusim.stages.live_view import LiveViewStage
from ocusim.state import Controls, InstrumentPoses, SimState

__all__ = ["APERTURE_MM", "FOV_DEG", "STEREO_BASE_MM", "STEREO_REDUCED_BASE_MM", "SlitLampDraw", "SlitLampSnapshot",
           "SlitLampViewStage", "SlitLampViewThread", "draw_views", "gallery_views", "laser_status", "view_label",
           "with_status"]

# The binocular's objectives apart (mechanical.slitlamp.stereo_base_mm), and with the stereo variator
# (SlitLampSettings.stereo_reduced)
STEREO_BASE_MM = stereo_base_mm(False)
STEREO_REDUCED_BASE_MM = stereo_base_mm(True)
FOV_DEG = 22.0  # the field at magnification 5 (the lowest)
APERTURE_MM = 4.0  # the microscope's entrance pupil, for the depth of field


class SlitLampViewStage:
    """Draws the slit-lamp view at its rate (see the module docstring).

    Args:
        renderer: a ``render.slitlamp.SlitLampRenderer`` (its ``retina`` is the layer the laser paints).
        slitlamp: the run's ``SlitLampStage``. laser: the run's ``LaserStage`` (its lens and its trace).
        out_dir: where ``stereo.mkv`` and the snapshots go; None for neither.
        fps: the video's frame rate. snapshots_at_s: simulated times of the PNG snapshots.
    """

    name = "render"

    def __init__(self, renderer, slitlamp, laser, out_dir: Path | None, fps: float = 30.0,
                 snapshots_at_s: tuple[float, ...] = (2.0, 6.0, 10.0)):
        self.renderer, self.slitlamp, self.laser = renderer, slitlamp, laser
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.fps = fps
        self.snapshots_at_s = sorted(snapshots_at_s)
        self.snapshots: list[Path] = []
        self.video = None
        self.frames = 0

    def open(self, sim: SimState) -> None:
        from render.sinks import VideoWriter

        if self.out_dir is not None:
            self.video = VideoWriter(self.out_dir / "stereo.mkv", self.fps)

    def views(self, t: float) -> dict[str, np.ndarray]:
        """The left and right views at ``t`` (s, the tick the slit-lamp stage last ran at): (H, W, 3) uint8 each."""
        return draw_views(self.renderer, self.laser.geometry, self.slitlamp.center_mm, self.slitlamp.settings,
                          self.slitlamp.T_rig_eye)

    def run(self, tick: Tick, sim: SimState) -> None:
        from render.sinks import write_png

        views = self.views(tick.t)
        self.frames += 1
        sim.views = views
        if self.video is not None:
            self.video.write(views)
        while self.out_dir is not None and self.snapshots_at_s and tick.t + 1e-9 >= self.snapshots_at_s[0]:
            at = self.snapshots_at_s.pop(0)
            for side, img in views.items():
                self.snapshots.append(write_png(self.out_dir / f"snapshot_{at:.2f}s_{side}.png", img))

    def close(self) -> None:
        try:
            if self.video is not None:
                self.video.close()
        finally:
            self.renderer.close()


def draw_views(renderer, geometry, center_mm: np.ndarray, s: SlitLampSettings,
               T_rig_eye: np.ndarray, info: dict | None = None) -> dict[str, np.ndarray]:
    """The slit lamp's two views (see the module docstring): ``{"left", "right"}`` (H, W, 3) uint8.

    Args:
        renderer: a ``render.slitlamp.SlitLampRenderer``. geometry: the contact lens
            (``mechanical.three_mirror.LensGeometry``; its pose is set here from the settings' joystick).
        center_mm: (3,) the eye centre, rig frame, mm. s: the slit lamp's settings.
        T_rig_eye: (4, 4) the patient's eye pose (its rotation about ``center_mm``).
        info: a dict to fill, or None: ``aim_view`` the view the aiming beam reaches the retina through
            (``central``, ``mirror_1`` ..), or None where it reaches none (off the lens, the iris); ``aim_seen``
            side -> whether that eye sees the aiming spot (:attr:`render.slitlamp.SlitLampFrame.aim_px`).
    """
    from mechanical.slitlamp import laser_beam
    from mechanical.three_mirror import LensPose
    from mechanical.transforms import invert_T
    from render.dof import ThinLens
    from render.slit import SlitBeam
    from render.slitlamp import AimBeam, lamp_camera, lens_views

    r = renderer
    w, h = r.settings.width, r.settings.height
    c = np.asarray(center_mm, float)
    R = T_rig_eye[:3, :3]
    r.set_eye(R)
    T_world_eye = np.eye(4)
    T_world_eye[:3, :3] = R
    T_world_eye[:3, 3] = -R @ c
    # the aiming beam traced through the lens as the laser stage traces a shot (ocusim.stages.laser.LaserStage.trace)
    geometry.pose = LensPose(s.lens_latitude_rad, s.lens_longitude_rad, s.lens_spin_rad)
    beam = laser_beam(s, None)
    T = invert_T(np.asarray(T_rig_eye, float))
    tr = geometry.trace(T[:3, :3] @ beam.origin_mm + T[:3, 3], T[:3, :3] @ beam.direction)
    mirrors, central, front = lens_views(geometry, T_world_eye)
    aim = None
    if tr.retina_mm is not None:
        aim = AimBeam(tr.retina_mm - c, tr.view, max(s.laser_spot_um * 1e-3, 0.05), 0.8)
    if info is not None:
        info["aim_view"] = tr.view if tr.retina_mm is not None else None
    out = {}
    base = stereo_base_mm(s.stereo_reduced)
    for side, dx in (("left", -base / 2), ("right", base / 2)):
        pos = (s.x_mm - c[0] + dx, s.y_mm - c[1], s.z_mm - c[2] + WORKING_DISTANCE_MM)
        cam = lamp_camera(w, h, pos, FOV_DEG, s.magnification / 5.0)
        px_per_mm = cam.fx / WORKING_DISTANCE_MM
        # Each objective converges on the lamp's axis at the focal plane: an off-axis frustum (the principal
        # point moved), so the axis and the slit on it are at the image's centre in both views.
        cam = dataclasses.replace(cam, name=side, cx=cam.cx + dx * px_per_mm)
        slit = SlitBeam(max(s.slit_width_mm * px_per_mm, 1.0), max(s.slit_height_mm * px_per_mm, 1.0),
                        s.slit_angle_rad, ((w - 1) / 2, (h - 1) / 2), s.lamp,
                        edge_px=max(2.0, 0.15 * s.slit_width_mm * px_per_mm))
        lens = ThinLens(APERTURE_MM, WORKING_DISTANCE_MM, cam.fx)
        frame = r.render(cam, slit, lens, mirrors, central, front, aim)
        out[side] = frame.image
        if info is not None:
            info.setdefault("aim_seen", {})[side] = frame.aim_px is not None
    return out


def gallery_views(rig, width: int, height: int, texture_px: int) -> list:
    """The slit-lamp views of ``ocusim gallery`` (``render.gallery.GalleryView``, each a stereo pair): the scripted
    barrage's slit lamp (:func:`ocusim.laser_script.script_settings`) aimed as its script aims (``aim``) at the
    posterior pole through the central lens, at the built-in exercise's tear through the 73-degree mirror with the
    stereo variator on, and there again without it (each eye another part of the fundus).

    Raises:
        ConfigError: the built-in exercise unreadable (it ships with the package).
    """
    from mechanical.three_mirror import EyeFront, LensGeometry
    from ocusim.laser_exercise import load_exercise, sphere_point
    from ocusim.laser_script import aim, script_settings
    from render.gallery import GalleryView
    from render.slitlamp import SlitLampRenderer
    from render.slitlamp import SlitLampSettings as ViewSettings

    c, radius = np.asarray(rig.eye_center_mm, float), float(rig.eye_radius_mm)
    geometry = LensGeometry(EyeFront.for_radius(radius), c)
    base = script_settings()
    tear = next(t for t in load_exercise(None, radius, c).targets if t.kind == "barrage")
    pole = aim(geometry, base, sphere_point(6.0, 200.0, radius, c))
    mirror = aim(geometry, base, np.asarray(tear.center_mm, float))
    central = "Slit lamp: the posterior pole through the central lens, the slit 6 x 12 mm at x8, the aiming beam"
    if pole is not None and pole.stereo_reduced:
        central += " (the stereo variator on: at 13 degrees one eye would look past the pupil's edge)"
    shots = [("slitlamp_central", central, pole),
             ("slitlamp_mirror", "Slit lamp: the tear through the 73-degree mirror, the stereo variator on (4.5 "
              "degrees): both eyes see the fundus and the aiming beam", mirror),
             ("slitlamp_mirror_13deg", "The same without the stereo variator (13 degrees): the eyes' lines of sight "
              "are further apart at the mirror than it is wide, each sees another part", None if mirror is None
              else mirror.replace(stereo_reduced=False))]
    out = []
    with SlitLampRenderer(settings=ViewSettings(width, height, texture_px)) as r:
        for name, caption, s in shots:
            if s is None:
                continue
            views = draw_views(r, geometry, c, s, np.eye(4))
            out.append(GalleryView(name, caption, views["left"], views["right"]))
    return out


def view_label(view: str | None) -> str:
    """The view the aiming beam goes through as the trainee names it: ``central lens``, ``73 deg mirror`` (the
    mirror's inclination, as the lens is engraved), ``off the lens`` for none."""
    from mechanical.three_mirror import CENTRAL, MIRRORS

    if view == CENTRAL:
        return "central lens"
    for m in MIRRORS:
        if m.name == view:
            return f"{m.inclination_deg:g} deg mirror"
    return "off the lens"


def laser_status(s: SlitLampSettings, aim_view: str | None) -> str:
    """The laser console's line under the slit-lamp view: READY or STANDBY, FIRE while the pedal is down, the
    power, the exposure, the spot, the pattern (n x m, when not single shots), the view the aiming beam lands
    through (:func:`view_label`), the magnification and, when on, the stereo variator; ASCII only (the window's
    Hershey font has no µ or °)."""
    state = "READY" if s.laser_ready else "STANDBY"
    if s.fire:
        state += " FIRE" if s.laser_ready else " aim only"
    parts = [state, f"{s.laser_power_mw:.0f} mW", f"{s.laser_duration_ms:.0f} ms", f"{s.laser_spot_um:.0f} um"]
    if s.pattern_rows * s.pattern_cols > 1:
        parts.append(f"{s.pattern_rows}x{s.pattern_cols}")
    parts += [f"aim: {view_label(aim_view)}", f"x{s.magnification:g}"]
    if s.stereo_reduced:
        parts.append(f"stereo {STEREO_REDUCED_DEG:g} deg")
    return "  ".join(parts)


READY_RGB = (120, 255, 120)  # the console's ready lamp: green
STANDBY_RGB = (255, 220, 80)  # standby: the amber of the band over the view


def with_status(views: dict, text: str, ready: bool) -> dict:
    """Copies of the views with ``text`` on a dark band along the bottom of each (the laser console's line: below
    the slit, where the lens body is black), in green while the laser is ready, amber in standby; the text is
    shrunk to fit the view's width rather than cut."""
    import cv2

    out = {}
    for name, img in views.items():
        img = img.copy()
        h, w = img.shape[:2]
        scale = max(0.35, w / 1400.0)
        while scale > 0.3 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > w - 8:
            scale = max(0.3, 0.95 * scale)  # the font's width is not proportional to its scale: step down
        band = min(h, int(24 * max(0.35, w / 1400.0) / 0.45))
        img[h - band:] //= 3
        cv2.putText(img, text, (4, h - int(7 * scale / 0.45)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    READY_RGB if ready else STANDBY_RGB, 1, cv2.LINE_AA)
        out[name] = img
    return out


@dataclass
class SlitLampSnapshot(SimState):
    """What the slit-lamp view's thread draws from, copied at the tick that hands it a frame.

    Attributes:
        settings: the slit lamp's settings at that tick (``instruments.T_rig_eye`` is the patient's eye pose).
        retina_region: the retina's texels written since the last frame handed over, ``(x, y, w, h)``; None for
            none. retina_rgb: those texels, (h, w, 3) uint8.
    """

    settings: SlitLampSettings | None = None
    retina_region: tuple[int, int, int, int] | None = None
    retina_rgb: np.ndarray | None = None


class SlitLampDraw:
    """The slit-lamp view as the view thread's stage (``ocusim.stages.live_view.LiveViewStage``'s ``inner``): a
    renderer, a contact lens and a window of its own, made in the thread at :meth:`open`; each frame copies the
    retina's changed texels into its own texture, then draws (:func:`draw_views`) and shows the pair. The run's
    stages are never touched from the thread.

    Args:
        width, height: pixels per eye. window: ``side_by_side`` or ``two`` (``render.WindowSink``), None for none.
        texture_px: the retina texture's side (the run's: the texels are copied region for region).
        radius_mm: the eye's radius. center_mm: (3,) the eye centre, rig frame, mm.
        keep_digests: keep the SHA-256 of the retina's texels as each frame drew them (:attr:`digests`; costs
            some ms a frame: for tests).

    Attributes:
        frames: frames drawn. shown_t: the simulated time of the last frame, s (None before).
        digests: ``(t, hex digest)`` per frame, with ``keep_digests``. overlay: a line written over both views.
        status: the laser console's line of the last frame (:func:`laser_status`), written along the bottom of
            both views in the window (:func:`with_status`): the trainee sees the power, exposure, spot, pattern,
            READY/STANDBY and which view of the lens the aiming beam goes through.
    """

    name = "render"

    def __init__(self, width: int, height: int, window: str | None, texture_px: int, radius_mm: float,
                 center_mm, keep_digests: bool = False):
        self.size, self.window_mode, self.texture_px = (int(width), int(height)), window, int(texture_px)
        self.radius_mm, self.center_mm = float(radius_mm), np.asarray(center_mm, float)
        self.keep_digests = keep_digests
        self.renderer = self.geometry = self.window = None
        self.frames = 0
        self.shown_t: float | None = None
        self.digests: list[tuple[float, str]] = []
        self.overlay = ""
        self.status = ""

    def open(self, sim: SimState) -> None:
        from mechanical.three_mirror import EyeFront, LensGeometry
        from render.eye import EyeAnatomy
        from render.sinks import WindowSink
        from render.slitlamp import SlitLampRenderer
        from render.slitlamp import SlitLampSettings as ViewSettings

        if self.window_mode:  # first: a missing display is said before the scene's build
            self.window = WindowSink(*self.size, mode=self.window_mode, title="ocusim slit lamp")
        self.renderer = SlitLampRenderer(EyeAnatomy.for_radius(self.radius_mm), ViewSettings(
            width=self.size[0], height=self.size[1], texture_px=self.texture_px))
        self.geometry = LensGeometry(EyeFront.for_radius(self.radius_mm), self.center_mm)
        # One frame drawn and dropped: the GL programs compile and the retina texture goes up here, before the run's
        # clock starts, not in its first second (on the loaded 2-core machine that first frame took more than the
        # 2 s of a short run, whose view then drew one frame)
        draw_views(self.renderer, self.geometry, self.center_mm, SlitLampSettings(), np.eye(4))

    def run(self, tick: Tick, sim: SlitLampSnapshot) -> None:
        retina = self.renderer.retina
        if sim.retina_region is not None:
            retina.write(sim.retina_region, sim.retina_rgb)
        if self.keep_digests:
            self.digests.append((tick.t, hashlib.sha256(np.ascontiguousarray(retina.texture.source[..., :3]))
                                 .hexdigest()))
        info: dict = {}
        views = draw_views(self.renderer, self.geometry, self.center_mm, sim.settings, sim.instruments.T_rig_eye,
                           info)
        sim.views = views
        self.frames += 1
        self.shown_t = tick.t
        self.status = laser_status(sim.settings, info.get("aim_view"))
        if self.window is not None:
            band = self.band(sim.settings)
            if band:
                from ocusim.stages.render import _with_overlay  # the vitrectomy view's band, same package

                views = _with_overlay(views, band)
            views = with_status(views, self.status, sim.settings.laser_ready)
            if not self.window.show(views):
                failure = self.window.failure
                sim.request_stop("window closed" if failure is None else f"window lost: {failure}")

    def band(self, settings: SlitLampSettings) -> str:
        """The line over the window's views: the laser's standby (its pedal fires the aiming beam only) before the
        pacing's :attr:`overlay`, so a trainee who pressed H is not left wondering why no shot burns."""
        standby = "" if settings.laser_ready else "laser STANDBY (H: ready): the pedal fires the aiming beam only"
        return "   ".join(x for x in (standby, self.overlay) if x)

    def close(self) -> None:
        try:
            if self.window is not None:
                self.window.close()
        finally:
            if self.renderer is not None:
                self.renderer.close()


class SlitLampViewThread(LiveViewStage):
    """The slit-lamp view off the loop's thread: ``ocusim.stages.live_view.LiveViewStage`` (at most the display rate,
    the newest state, frames dropped never queued, the thread's priority lowered after its first frame) over a
    :class:`SlitLampDraw`, handing it a :class:`SlitLampSnapshot`: the settings, the eye's pose, and the retina's
    texels written since the last frame (all of them at the first frame of each run, so a replay that runs again
    from the start after a seek shows the burns of its own time, never those of the run before).

    Args:
        inner: the :class:`SlitLampDraw` (not opened: the thread opens it).
        slitlamp: the run's ``SlitLampStage`` (its settings). layer: the retina layer the run's laser burns
            (``render.RetinaLayer``; its changed region is taken at each frame: nothing else may take it).
        latency, display_hz, nice: as ``LiveViewStage``.
    """

    def __init__(self, inner: SlitLampDraw, slitlamp, layer, latency=None, display_hz: float | None = None,
                 nice: int = 0):
        super().__init__(inner, latency, display_hz, nice)
        self.bind(slitlamp, layer)

    def bind(self, slitlamp, layer) -> None:
        """Draw another run's slit lamp and retina from its next frame on (a replay's run after a seek); the
        whole retina goes with that frame."""
        self.slitlamp, self.layer = slitlamp, layer
        self._full = True

    def open(self, sim: SimState) -> None:
        super().open(sim)
        self._full = True

    def _snapshot(self, sim: SimState) -> SlitLampSnapshot:
        ins = sim.instruments
        layer = self.layer
        region = layer.take_dirty()
        if self._full:
            rows, cols = layer.shape
            region = (0, 0, cols, rows)
            self._full = False
        return SlitLampSnapshot(controls=Controls(sim.controls.values, "view"),
                                instruments=InstrumentPoses(t=ins.t, T_rig_eye=np.array(ins.T_rig_eye),
                                                            eye_tracked=ins.eye_tracked, poses={}),
                                events=EventLog(), settings=self.slitlamp.settings, retina_region=region,
                                retina_rgb=None if region is None else layer.read(region))
