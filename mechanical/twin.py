"""The virtual twin of the rig: the gimbal eye driven by a maneuver, instruments in their trocars, LED positions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mechanical.gimbal import GimbalError, GimbalEye, GimbalState
from mechanical.instruments import InstrumentPose, PoseError, pivot_pose
from mechanical.maneuvers import Maneuver, ManeuverError, ManeuverSample
from mechanical.rig import Rig
from mechanical.transforms import apply_T, quat_from_matrix


@dataclass(frozen=True)
class RigState:
    """The rig at one instant, rig frame, mm.

    Attributes:
        t: time, s.
        gimbal: gimbal angles and rates.
        T_rig_eye: 4x4 eye -> rig.
        q_rig_eye: the eye's rotation as a quaternion (w, x, y, z).
        instruments: trocar name (``light``, ``tool``) -> the instrument's pose.
        leds: LED name -> position (3,), mm, for every LED that exists.
    """

    t: float
    gimbal: GimbalState
    T_rig_eye: np.ndarray
    q_rig_eye: np.ndarray
    instruments: dict[str, InstrumentPose]
    leds: dict[str, np.ndarray]


def rig_state(rig: Rig, eye: GimbalEye, t: float, gimbal: GimbalState, sample: ManeuverSample,
              tool: str) -> RigState:
    """Assemble the rig state from gimbal angles and the scripted tips (eye frame).

    Raises:
        PoseError: an instrument tip outside the eye, or otherwise impossible.
    """
    T = eye.T_rig_eye(gimbal.angles_rad)
    c, R = rig.eye_center_mm, rig.eye_radius_mm
    light_spec = rig.instruments[rig.mount["light"]]
    tool_spec = rig.instruments[tool]
    instruments = {
        "light": pivot_pose(light_spec, apply_T(T, rig.trocars["light"]), apply_T(T, sample.light_tip_mm), c, R),
        "tool": pivot_pose(tool_spec, apply_T(T, rig.trocars["tool"]), apply_T(T, sample.tool_tip_mm), c, R,
                           jaw_opening=min(max(sample.jaw, 0.0), 1.0)),
    }
    leds = {name: apply_T(T, p) for name, p in rig.leds.items()}
    leds["light_tip"] = instruments["light"].tip_mm
    leds["tool_tip"] = instruments["tool"].tip_mm
    return RigState(t=t, gimbal=gimbal, T_rig_eye=T, q_rig_eye=quat_from_matrix(T[:3, :3]), instruments=instruments,
                    leds=leds)


class VirtualRig:
    """The rig's twin running a maneuver: ``step(dt)`` advances the gimbal and returns the new :class:`RigState`.

    Args:
        rig: the rig description.
        maneuver: what the virtual surgeon does.
    """

    def __init__(self, rig: Rig, maneuver: Maneuver):
        if maneuver.tool not in rig.instruments:
            raise ManeuverError(f"maneuver {maneuver.name!r}: tool {maneuver.tool!r} is not an instrument of the rig "
                                f"({', '.join(rig.instruments)})")
        self.rig, self.maneuver = rig, maneuver
        self.eye = GimbalEye(rig.gimbal, rig.eye_center_mm)
        first = maneuver.sample(0.0)
        self._gimbal = GimbalState(first.eye_rad.copy(), first.eye_rate_rad_s.copy())
        self.t = 0.0
        self.state = self._assemble(first)

    def validate(self, dt: float = 1e-3) -> None:
        """Check the whole maneuver kinematically (eye at its target angles) before running it.

        Raises:
            ManeuverError: naming the first time at which a tip leaves the eye or the eye passes a stop.
        """
        for t in np.arange(0.0, self.maneuver.duration_s + dt / 2, dt):
            s = self.maneuver.sample(float(t))
            if np.any(np.abs(s.eye_rad) > self.rig.gimbal.limits_rad):
                raise ManeuverError(f"maneuver {self.maneuver.name!r} at t = {t:.3f} s: eye angles "
                                    f"{np.round(np.degrees(s.eye_rad), 2).tolist()} deg pass the gimbal stops")
            try:
                rig_state(self.rig, self.eye, float(t), GimbalState(s.eye_rad, s.eye_rate_rad_s), s,
                          self.maneuver.tool)
            except PoseError as e:
                raise ManeuverError(f"maneuver {self.maneuver.name!r} at t = {t:.3f} s: {e}") from e

    def step(self, dt: float) -> RigState:
        """Advance by ``dt`` seconds; the hands drive the eye towards the maneuver's angles at the step's end.

        Raises:
            ManeuverError: the step reaches an impossible pose; the message names the time.
        """
        t = self.t + dt
        s = self.maneuver.sample(t)
        try:
            self._gimbal = self.eye.step(self._gimbal, dt, target_rad=s.eye_rad, target_rate_rad_s=s.eye_rate_rad_s)
        except GimbalError as e:
            raise ManeuverError(f"maneuver {self.maneuver.name!r} at t = {t:.3f} s: {e}") from e
        self.t = t
        self.state = self._assemble(s)
        return self.state

    def _assemble(self, s: ManeuverSample) -> RigState:
        try:
            return rig_state(self.rig, self.eye, self.t, self._gimbal, s, self.maneuver.tool)
        except PoseError as e:
            raise ManeuverError(f"maneuver {self.maneuver.name!r} at t = {self.t:.3f} s: {e}") from e
