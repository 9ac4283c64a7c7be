"""The vitrectomy loop's membrane stage: the instruments' tracked poses drive the epiretinal membrane.

Runs at the loop's physics rate (1 kHz); the solver's substeps happen inside. The membrane is simulated in the eye
frame (it is attached to the eyeball); instruments are brought into it with the eye's pose, and the surface goes
back out in the rig frame for drawing. Tracking runs at the camera rate (250 Hz), so between exposures the last
tracked pose holds; a pose that is not finite stops the run with an error naming the tick, and so does a tool that
has gone untracked for longer than ``hold_missing_s``.
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np

from mechanical.rig import Rig


class MembraneStageError(ValueError):
    """The membrane cannot be driven at a tick (named): a non-finite or missing instrument pose."""


STAGE_KEYS = {"hold_missing_s", "suction"}


class MembraneStage:
    """Steps the membrane each physics tick and writes ``sim.tissue`` (see ``ocusim.vitrectomy.SimState``).

    Args:
        rig: the rig (eye sphere, instruments and their mounting).
        config: optional settings, every key optional: those of ``biomech.tissue.MembraneParams`` (the tissue),
            of ``biomech.simulation.SimParams`` (``integrator``, ``substeps``, ``cg_iterations``, ...), and
            ``hold_missing_s`` (how long an untracked tool keeps its last pose, s; default 0.1) and ``suction``
            (the vitrector's suction level 0..1 until a pedal reports it; default 0.5). Unknown keys are refused.
        device: Warp device, ``cpu`` or ``cuda[:i]``.
    """

    name = "membrane"

    def __init__(self, rig: Rig, config: dict | None = None, device: str = "cpu"):
        from biomech.simulation import MembraneSim, SimParams
        from biomech.tissue import MembraneParams, build_membrane

        config = dict(config or {})
        tissue_keys = {f.name for f in fields(MembraneParams)}
        sim_keys = {f.name for f in fields(SimParams)}
        unknown = set(config) - tissue_keys - sim_keys - STAGE_KEYS
        if unknown:
            raise MembraneStageError(f"[membrane] {', '.join(sorted(unknown))}: unknown key(s) (known: "
                                     f"{', '.join(sorted(tissue_keys | sim_keys | STAGE_KEYS))})")
        self.rig = rig
        self.hold_missing_s = float(config.get("hold_missing_s", 0.1))
        self.suction = float(config.get("suction", 0.5))
        params = MembraneParams.from_dict({k: v for k, v in config.items() if k in tissue_keys})
        sim_params = SimParams(**{k: v for k, v in config.items() if k in sim_keys})
        self.model, self.uv = build_membrane(rig.eye_radius_mm, params, device)
        self.sim = MembraneSim(self.model, sim_params, eye_radius_mm=rig.eye_radius_mm)
        self._last: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
        self._triangles: np.ndarray | None = None
        self._torn_seen = -1

    def _pose(self, tick, sim, trocar: str) -> tuple[np.ndarray, np.ndarray] | None:
        """Tip and axis (rig frame) of the instrument in ``trocar``: tracked when tracking runs, else the twin's."""
        where = f"membrane at tick {tick.index} (t = {tick.t:.3f} s)"
        if sim.tracked is not None:
            pose = sim.tracked.tools.get(trocar)
            if pose is not None:
                tip, axis = np.asarray(pose.tip_mm, float), np.asarray(pose.axis, float)
                if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(axis))):
                    raise MembraneStageError(f"{where}: the {trocar} instrument's tracked pose is not finite "
                                             f"(tip {tip.tolist()}, axis {axis.tolist()})")
                self._last[trocar] = (tick.t, tip, axis)
                return tip, axis
            last = self._last.get(trocar)
            if last is None or tick.t - last[0] > self.hold_missing_s:
                since = "never tracked" if last is None else f"untracked since t = {last[0]:.3f} s"
                raise MembraneStageError(f"{where}: the {trocar} instrument is {since} (held at most "
                                         f"{self.hold_missing_s} s)")
            return last[1], last[2]
        if sim.rig is None:
            raise MembraneStageError(f"{where}: neither tracking nor the rig's twin gives the instruments' poses")
        ins = sim.rig.instruments[trocar]
        tip, axis = np.asarray(ins.tip_mm, float), np.asarray(ins.axis, float)
        if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(axis))):
            raise MembraneStageError(f"{where}: the {trocar} instrument's pose is not finite")
        return tip, axis

    def _T_rig_eye(self, tick, sim) -> np.ndarray:
        if sim.tracked is not None and sim.tracked.R_rig_eye is not None:
            R = np.asarray(sim.tracked.R_rig_eye, float)
            c = np.asarray(self.rig.eye_center_mm, float)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, c - R @ c
        elif sim.rig is not None:
            T = np.asarray(sim.rig.T_rig_eye, float)
        else:
            raise MembraneStageError(f"membrane at tick {tick.index} (t = {tick.t:.3f} s): the eye's pose is unknown")
        if not np.all(np.isfinite(T)):
            raise MembraneStageError(f"membrane at tick {tick.index} (t = {tick.t:.3f} s): the eye's pose is not "
                                     "finite")
        return T

    def _instrument(self, sim, trocar: str, tip_rig, axis_rig, T: np.ndarray):
        from biomech.simulation import Instrument

        R, t = T[:3, :3], T[:3, 3]
        spec = self.rig.instruments[self.rig.mount[trocar]]
        kind = spec.kind
        jaw = 1.0
        if sim.rig is not None and trocar in sim.rig.instruments:
            live = sim.rig.instruments[trocar]
            spec = self.rig.instruments.get(live.name, spec)
            kind = live.kind
            jaw = float(live.jaw_opening) if kind == "forceps" else 1.0
        axis = R.T @ np.asarray(axis_rig, float)
        norm = float(np.linalg.norm(axis))
        return Instrument(kind=kind, tip_mm=R.T @ (np.asarray(tip_rig, float) - t), axis=axis / norm,
                          radius_mm=spec.radius_mm, length_mm=spec.length_mm, jaw_opening=jaw,
                          jaw_length_mm=spec.jaw_length_mm, port_offset_mm=spec.port_offset_mm,
                          suction=self.suction if kind == "vitrector" else 0.0)

    def run(self, tick, sim: Any) -> None:
        """Advance the membrane by ``tick.dt`` and write ``sim.tissue``.

        Raises:
            MembraneStageError: a non-finite or missing instrument or eye pose; the message names the tick.
        """
        T = self._T_rig_eye(tick, sim)
        tools = {}
        for trocar in ("tool", "light"):
            tip, axis = self._pose(tick, sim, trocar)
            if not math.isfinite(float(np.linalg.norm(axis))) or np.linalg.norm(axis) < 1e-9:
                raise MembraneStageError(f"membrane at tick {tick.index} (t = {tick.t:.3f} s): the {trocar} "
                                         f"instrument's axis {np.asarray(axis).tolist()} has no direction")
            tools[trocar] = self._instrument(sim, trocar, tip, axis, T)
        try:
            self.sim.step(tick.dt, tools["tool"], tools["light"])
        except ValueError as e:
            raise MembraneStageError(f"membrane at tick {tick.index} (t = {tick.t:.3f} s): {e}") from e
        q_eye = self.sim.vertices().astype(float)
        vertices = (q_eye @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        torn = self.sim.tearing.torn_count()
        if torn != self._torn_seen or self._triangles is None:
            self._triangles, self._torn_seen = self.sim.triangles(), torn
        force = self.sim.contact_force_mn
        sim.tissue = {
            "vertices": vertices,
            "triangles": self._triangles,
            "detached": self.sim.detached(),
            "contact_force_n": 1e-3 * float(force.get("tool", 0.0)),
            "contact_force_light_n": 1e-3 * float(force.get("light", 0.0)),
            "grasp_force_n": (1e-3 * (T[:3, :3] @ self.sim.grasp_force_mn)).astype(np.float32),
            "grasped_nodes": int(self.sim.grasped_count),
            "torn_springs": int(torn),
        }
