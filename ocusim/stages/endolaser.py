"""The endolaser stage of the vitrectomy mode: a laser probe in the tool trocar fires through the vitreous cavity
with the slit lamp's burn model, burns the retina texture the microscope view shows, and makes each shot an event.

Each physics tick (after the render stage, so the view is open and its retina layer is the one burned):

- a scripted maneuver's controls (:class:`ControlScript`: the pedal ``laser_fire``, ``laser_power_mw``,
  ``laser_duration_ms``) are set, source ``maneuver``, where it has them;
- the retinal breaks the vitreous tore (``retinal_break`` events) join the breaks the stage knows (with those of
  its exercise: each barrage target of ``[endolaser] exercise`` is a break of diameter
  ``2 (ring_radius_mm - band_mm)``, painted into the retina at the start);
- the pedal's press (``laser_fire`` going true) with the endolaser probe in the tool trocar latches the probe's
  tracked pose (``sim.instruments``: a pose held since tracking lost it fires where it was last seen), the power
  and the duration (checked against the console's ranges, ``mechanical.endolaser``: an error naming the control);
  at the exposure's end the beam is traced from the tip along the shaft's axis to the eye wall
  (``mechanical.endolaser.aim``) and burned there (``ocusim.stages.laser.Photocoagulator``: the fundus's
  pigmentation read from the texture under the spot, the thermal model, the burn painted and whitening over the
  first second) with the spot the probe's divergence makes at that distance (``biomech.laser.endolaser_beam``);
  the pedal is ignored while an exposure lasts, as a console does;
- every shot is an ``endolaser_shot`` event: the tip, the aim, the distance, the settings, the grade and size, the
  zone (with an exercise), the distance to the nearest break's edge; a beam that meets the wall in front of the
  ora serrata (``missed_retina``) or a tip beyond ``[endolaser] max_distance_mm`` (``too_far``) burns nothing.

The probe's motion during an exposure is not followed (the burn is where the beam pointed at the press). The
delivered share of the burn model is the slit lamp's fit (``biomech.laser.TissueOptics.media_transmission``); an
endoprobe loses less on its way (no cornea, lens or contact lens), so a real probe burns at lower powers than
this one: not fitted here for want of a clinical anchor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mechanical.endolaser import EndolaserError, EndolaserSettings, aim, check_laser
from mechanical.rig import Rig
from ocusim.errors import StageError
from ocusim.loop import Tick
from ocusim.state import SimState

__all__ = ["ControlScript", "EndolaserStage", "RetinalBreak", "ShotPainter", "TEXTURE_PX", "case_breaks"]

TEXTURE_PX = 2048  # a headless run's retina texture: the render stage's own size (the same texels, the same burns)


@dataclass(frozen=True)
class RetinalBreak:
    """A break the retinopexy surrounds: its centre on the retina (3,), eye frame, mm, and its diameter, mm."""

    center_mm: np.ndarray
    size_mm: float


class ControlScript:
    """Controls over time: ``keyframes`` of (t s, {control: value}), each held from its time until the next changes
    it (a scripted surgeon's pedal and console).

    Raises:
        StageError: times not finite, negative or not increasing.
    """

    def __init__(self, keyframes: list[tuple[float, dict]], name: str = "maneuver"):
        ts = [float(t) for t, _ in keyframes]
        if not all(math.isfinite(t) and t >= 0 for t in ts) or any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise StageError(f"{name}: control keyframe times must be finite, >= 0 and increasing, got {ts}")
        self.keyframes = [(float(t), dict(v)) for t, v in keyframes]
        self.name = name
        self._next = 0

    def due(self, t: float) -> dict:
        """The controls whose keyframes came due by ``t`` (s) since the last call, merged in order."""
        out: dict = {}
        while self._next < len(self.keyframes) and self.keyframes[self._next][0] <= t + 1e-9:
            out.update(self.keyframes[self._next][1])
            self._next += 1
        return out


def case_breaks(exercise, layer, radius_mm: float, where: str) -> list[RetinalBreak]:
    """The breaks of a laser exercise (``ocusim.laser_exercise.Exercise``): each barrage target's centre, of
    diameter ``2 (ring_radius_mm - band_mm)``, painted into ``layer`` (``render.RetinaLayer``).

    Raises:
        StageError: a barrage whose ring is no wider than its band (no break inside), named with ``where``.
    """
    from render.damage import paint_break

    out = []
    for t in exercise.targets:
        if t.kind != "barrage":
            continue
        size = 2.0 * (t.ring_radius_mm - t.band_mm)
        if not size > 0.0:
            raise StageError(f"{where} = {exercise.source!r}: target {t.name!r}: ring_radius_mm {t.ring_radius_mm:g} "
                             f"must exceed band_mm {t.band_mm:g} (the break inside the ring has a diameter of twice "
                             f"their difference)")
        out.append(RetinalBreak(np.asarray(t.center_mm, float), size))
        paint_break(layer, t.center_mm, size, radius_mm)
    return out


class ShotPainter:
    """What the endolaser did, painted into another retina layer from the run's events alone: for a view drawn in a
    thread of its own (``ocusim.stages.live_view``), whose texture the endolaser stage does not write. At its
    making the case's breaks (``[endolaser] exercise``); :meth:`paint` burns an ``endolaser_shot`` event's burn
    with the same model on this layer's texels (from its position, distance and settings); :meth:`update` whitens
    them as the stage does.

    Args:
        layer: the view's retina layer (``render.RetinaLayer``). rig: the rig. settings: the ``[endolaser]`` settings.
    """

    def __init__(self, layer, rig: Rig, settings: EndolaserSettings):
        from ocusim.stages.laser import Photocoagulator

        center, radius = np.asarray(rig.eye_center_mm, float), float(rig.eye_radius_mm)
        self.photo = Photocoagulator(layer, radius, center)
        self.optics = settings.optics
        self.breaks: list[RetinalBreak] = []
        if settings.exercise:
            from ocusim.laser_exercise import load_exercise

            self.breaks = case_breaks(load_exercise(settings.exercise, radius, center), layer, radius,
                                      "[endolaser] exercise")

    def paint(self, event) -> bool:
        """Burn the shot of ``event`` (an ``ocusim.events.Event``; other kinds, and shots that burned nothing, are
        left); whether it painted."""
        from biomech.laser import Exposure, endolaser_beam

        d = event.data
        if event.kind != "endolaser_shot" or d["position_mm"] is None:
            return False
        beam = endolaser_beam(float(d["distance_mm"]), self.optics.fibre_um, self.optics.numerical_aperture)
        self.photo.burn_at(np.asarray(d["position_mm"], float),
                           lambda pig: Exposure(float(d["power_mw"]), float(d["duration_ms"]), beam, pig), event.t)
        return True

    def update(self, t: float) -> int:
        """Whiten the young burns to ``t`` (s); the texels written."""
        return self.photo.update(t)


@dataclass
class _Pending:
    t0: float
    tip: np.ndarray
    axis: np.ndarray
    power_mw: float
    duration_ms: float


class EndolaserStage:
    """Fires the endolaser (see the module docstring).

    Args:
        rig: the rig (the eye's radius and centre).
        settings: the ``[endolaser]`` settings.
        render: the run's render stage (its retina layer is burned, and it is attached at the opening:
            ``RenderStage.attach_endolaser``, so it draws the aiming beam), or None for a headless texture of
            ``texture_px``.
        script: a maneuver's controls, or None.
        source: who set the settings (for messages: the configuration file).
        layer: the retina layer to burn (``render.RetinaLayer``); None: the view's, else a headless one.

    Attributes:
        shots: every ``endolaser_shot`` event's data, in order.
        breaks: the breaks known so far.
        layer: the retina layer burned (``render.RetinaLayer``), once open.
    """

    name = "endolaser"

    def __init__(self, rig: Rig, settings: EndolaserSettings, render=None, texture_px: int = TEXTURE_PX,
                 script: ControlScript | None = None, source: str = "config", layer=None):
        self.rig, self.settings, self.render = rig, settings, render
        self.texture_px = int(texture_px)
        self.script = script
        self.source = source
        self.center_mm = np.asarray(rig.eye_center_mm, float)
        self.radius_mm = float(rig.eye_radius_mm)
        self.optics = settings.optics
        self.shots: list[dict] = []
        self.breaks: list[RetinalBreak] = []
        self.layer, self.photo, self.zones = layer, None, None
        self._pending: _Pending | None = None
        self._pedal = False
        self._events_seen = 0

    def open(self, sim: SimState) -> None:
        """The retina layer (the view's, else a headless one), the burn model, the exercise's zones and breaks."""
        from ocusim.stages.laser import Photocoagulator, TexelStore
        from render.retina import RetinaLayer

        if self.layer is None and self.render is not None and getattr(self.render, "scene", None) is not None:
            self.layer = self.render.scene.retina
        if self.layer is None:
            from render.eye import retina_texture

            self.layer = RetinaLayer(TexelStore(retina_texture(self.texture_px)), self.center_mm)
        self.photo = Photocoagulator(self.layer, self.radius_mm, self.center_mm)
        if self.settings.exercise:
            self._open_exercise(self.settings.exercise)
        self._events_seen = len(sim.events)
        attach = getattr(self.render, "attach_endolaser", None)
        if attach is not None:  # the view shows the aiming beam (and paints the shots, if its texture is not this)
            attach(self)

    def _open_exercise(self, path: str) -> None:
        from ocusim.laser_exercise import Zones, load_exercise

        lx = load_exercise(path, self.radius_mm, self.center_mm)
        self.zones = Zones(lx, self.layer.texture.source[..., :3].copy(), self.radius_mm, self.center_mm)
        self.breaks.extend(case_breaks(lx, self.layer, self.radius_mm, f"{self.source}: [endolaser] exercise"))

    def run(self, tick: Tick, sim: SimState) -> None:
        t = tick.t
        if self.script is not None:
            due = self.script.due(t)
            if due:
                sim.controls.set(t, self.script.name, **due)
        for e in sim.events.since(self._events_seen):
            if e.kind == "retinal_break":
                self.breaks.append(RetinalBreak(np.asarray(e.data["position_mm"], float), float(e.data["size_mm"])))
        self._events_seen = len(sim.events)
        fire = bool(sim.controls.laser_fire)
        if fire and not self._pedal and self._pending is None:
            self._press(t, sim)
        self._pedal = fire
        p = self._pending
        if p is not None and t + 1e-9 >= p.t0 + p.duration_ms * 1e-3:
            self._pending = None
            data = self.shot(len(self.shots) + 1, p.tip, p.axis, p.power_mw, p.duration_ms, p.t0)
            self.shots.append(data)
            sim.events.add(t, "endolaser_shot", **data)
        self.photo.update(t)

    def _press(self, t: float, sim: SimState) -> None:
        pose = sim.instruments.poses.get("tool")
        if pose is None or pose.kind != "endolaser":  # no probe in the tool trocar: nothing to fire
            return
        c = sim.controls.values
        try:
            check_laser(c.laser_power_mw, c.laser_duration_ms, f"endolaser at t = {t:.3f} s: control")
        except EndolaserError as e:
            raise StageError(str(e)) from None
        self._pending = _Pending(t, np.asarray(pose.tip_mm, float).copy(), np.asarray(pose.axis, float).copy(),
                                 float(c.laser_power_mw), float(c.laser_duration_ms))

    def aiming(self, sim: SimState):
        """Where the aiming beam falls now (``mechanical.endolaser.Aim``), or None without a probe in the tool
        trocar."""
        pose = sim.instruments.poses.get("tool")
        if pose is None or pose.kind != "endolaser":
            return None
        return aim(pose.tip_mm, pose.axis, self.center_mm, self.radius_mm)

    def nearest_break(self, p: np.ndarray) -> tuple[float | None, RetinalBreak | None]:
        """(distance from ``p`` (3,) on the retina to the nearest known break's edge along the retina, mm, negative
        inside it; that break), or (None, None) without breaks."""
        if not self.breaks:
            return None, None
        q = (np.asarray(p, float) - self.center_mm) / self.radius_mm
        best = None
        for b in self.breaks:
            r = (b.center_mm - self.center_mm) / np.linalg.norm(b.center_mm - self.center_mm)
            arc = self.radius_mm * math.acos(max(-1.0, min(1.0, float(q @ r) / float(np.linalg.norm(q)))))
            edge = arc - 0.5 * b.size_mm
            if best is None or edge < best[0]:
                best = (edge, b)
        return float(best[0]), best[1]

    def shot(self, n: int, tip_mm: np.ndarray, axis: np.ndarray, power_mw: float, duration_ms: float,
             t0_s: float) -> dict:
        """Fire shot ``n`` from ``tip_mm`` (3,) along ``axis`` (3,), eye frame, mm, for ``duration_ms`` at
        ``power_mw`` from ``t0_s`` (s): the ``endolaser_shot`` event's data (the burn painted and whitening from
        the exposure's end).

        Raises:
            StageError: a tip outside the eye, a pose that is not finite, settings out of the console's ranges.
        """
        from biomech.laser import Exposure, endolaser_beam
        from render.eye import ORA_POLAR_DEG

        try:
            check_laser(power_mw, duration_ms)
            a = aim(tip_mm, axis, self.center_mm, self.radius_mm)
        except EndolaserError as e:
            raise StageError(f"{e} (shot {n} at t = {t0_s:.3f} s)") from None
        d = a.point_mm - tip_mm
        data = {"shot": n, "tip_mm": [float(x) for x in tip_mm], "axis": [float(x) for x in d / np.linalg.norm(d)],
                "aim_mm": [float(x) for x in a.point_mm], "distance_mm": a.distance_mm, "position_mm": None,
                "power_mw": float(power_mw), "duration_ms": float(duration_ms),
                "spot_um": self.optics.spot_um(a.distance_mm), "beam_um": 0.0, "peak_rise_k": 0.0, "grade": "none",
                "diameter_um": 0.0, "zone": None, "reason": None}
        if a.polar_deg > ORA_POLAR_DEG:
            data["reason"] = "missed_retina"
        elif a.distance_mm > self.settings.max_distance_mm:
            data["reason"] = "too_far"
        else:
            beam = endolaser_beam(a.distance_mm, self.optics.fibre_um, self.optics.numerical_aperture)
            b = self.photo.burn_at(a.point_mm, lambda pig: Exposure(power_mw, duration_ms, beam, pig),
                                   t0_s + duration_ms * 1e-3)
            data.update(position_mm=[float(x) for x in a.point_mm], beam_um=float(b.beam_um),
                        peak_rise_k=float(b.peak_rise_k), grade=b.grade, diameter_um=float(b.diameter_um))
            if self.zones is not None:
                data["zone"] = self.zones.zone(a.point_mm, b.diameter_um * 0.5e-3)
        edge, near = self.nearest_break(a.point_mm)
        data.update(break_distance_mm=edge, break_size_mm=None if near is None else float(near.size_mm),
                    break_mm=None if near is None else [float(x) for x in near.center_mm])
        return data

    def close(self) -> None:
        pass
