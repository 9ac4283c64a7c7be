"""One membrane simulation: the solver in substeps, the instruments (grasp, suction, shafts), tearing, and outputs.

Everything is in the eye frame (mm, s, kg, mN). Each :meth:`MembraneSim.step` takes the instruments' poses at the
end of the step; grasped nodes move at constant velocity to their place in the jaws over the step, so a tool that
jumps between camera frames drags the tissue through the substeps rather than teleporting it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from biomech import kernels_membrane as K
from biomech.contact import tip_retina_force_mn
from biomech.membrane import make_solver, record
from biomech.model import MAX_SHAFTS, Model
from biomech.tearing import Tearing

INSTRUMENT_KINDS = ("light_pipe", "vitrector", "forceps")


@dataclass(frozen=True)
class SimParams:
    """How the membrane is stepped and how the instruments act on it.

    Attributes:
        integrator: ``implicit`` (implicit Euler + CG, unconditionally stable) or ``euler`` (semi-implicit Euler).
        substeps: solver steps per :meth:`MembraneSim.step`; 0 for the default (5 for euler, stable to about 1.5x
            the default stiffness in 1 ms steps; 1 for implicit).
        cg_iterations, cg_tolerance: the implicit solver's CG limits (see ``SolverImplicit``). Two iterations by
            default: that is what fits the CPU's budget for 1,500 nodes (0.5 ms a simulated ms), and against a
            converged solve over a 600 ms peel it gave the same tears, one more node detached, positions within
            6 µm and a peak forceps force 1.4 % high (symplectic Euler with 5 substeps: 2.3 % high, 0.6 mm off).
            Raise it where accuracy matters more than time (the tests that check forces use 40).
        grasp_radius_mm: nodes this close to the closing jaws are held, mm.
        jaw_closed_below: jaw opening (0 closed .. 1 open) below which the forceps hold.
        suction_force_mn: the vitrector's pull at its port at full suction, mN.
        suction_radius_mm: how far the suction reaches, mm.
        retina_stiffness_mn_per_mm: how hard the retina pushes back on an instrument tip pressed into it, mN/mm.
        tearing: whether springs tear.
        use_graph: replay each step as a captured graph (CUDA graphs; Warp's APIC graphs on the CPU), which removes
            Python's launch overhead (about 4-20 µs a kernel). The CG's stopping test runs on the device, so a graph
            stops at ``cg_tolerance`` as a direct launch does.
    """

    integrator: str = "implicit"
    substeps: int = 0
    cg_iterations: int = 2
    cg_tolerance: float = 1e-3
    grasp_radius_mm: float = 0.25
    jaw_closed_below: float = 0.3
    suction_force_mn: float = 0.5
    suction_radius_mm: float = 0.6
    retina_stiffness_mn_per_mm: float = 50.0
    tearing: bool = True
    use_graph: bool = True

    @property
    def steps(self) -> int:
        """Substeps per step."""
        return self.substeps or (5 if self.integrator == "euler" else 1)


@dataclass(frozen=True)
class Instrument:
    """One instrument in the eye, eye frame.

    Attributes:
        kind: ``light_pipe``, ``vitrector`` or ``forceps``.
        tip_mm: (3,) tip, mm. axis: (3,) unit vector from the trocar towards the tip.
        radius_mm: shaft radius, mm. length_mm: shaft length from the tip, mm.
        jaw_opening: forceps, 0 closed .. 1 open. jaw_length_mm: forceps jaw length, mm.
        port_offset_mm: vitrector port distance from the tip, mm. suction: vitrector suction, 0 .. 1.
    """

    kind: str
    tip_mm: np.ndarray
    axis: np.ndarray
    radius_mm: float
    length_mm: float
    jaw_opening: float = 1.0
    jaw_length_mm: float = 0.0
    port_offset_mm: float = 0.0
    suction: float = 0.0

    def check(self, what: str) -> None:
        """Raise ValueError (starting with ``what``) for a non-finite or impossible pose."""
        tip, axis = np.asarray(self.tip_mm, float), np.asarray(self.axis, float)
        if tip.shape != (3,) or axis.shape != (3,):
            raise ValueError(f"{what}: tip and axis must be 3-vectors, got shapes {tip.shape}, {axis.shape}")
        numbers = [*tip, *axis, self.radius_mm, self.length_mm, self.jaw_opening, self.suction]
        if not all(math.isfinite(x) for x in numbers):
            raise ValueError(f"{what}: pose is not finite (tip {tip.tolist()}, axis {axis.tolist()}, "
                             f"jaw {self.jaw_opening}, suction {self.suction})")
        if abs(np.linalg.norm(axis) - 1.0) > 1e-3:
            raise ValueError(f"{what}: axis {axis.tolist()} is not a unit vector")
        if self.kind not in INSTRUMENT_KINDS:
            raise ValueError(f"{what}: kind {self.kind!r} is not one of {', '.join(INSTRUMENT_KINDS)}")


def _quat_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w: Warp's order) of the smallest rotation taking unit ``a`` to unit ``b``."""
    # written out: np.cross costs ~10 µs, a tenth of the CPU's budget for a step
    c = np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    w = 1.0 + float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
    if w < 1e-8:  # opposite: half a turn about any axis across a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return np.array([*axis, 0.0])
    q = np.array([*c, w])
    return q / np.linalg.norm(q)


class MembraneSim:
    """The membrane, stepped with instruments.

    Args:
        model: the finalized membrane (eye frame).
        params: stepping and instrument settings.
        eye_radius_mm: the retina's radius for the tip contact force (0: no tip contact).

    Attributes:
        state: the current :class:`~biomech.model.State`. control: the :class:`~biomech.model.Control`.
        grasp_force_mn: (3,) the force the forceps exert on what they hold after the last step, mN.
        contact_force_mn: instrument name -> the tip's force on the retina after the last step, mN.
        grasped_count: nodes held by the forceps.
    """

    def __init__(self, model: Model, params: SimParams = SimParams(), eye_radius_mm: float = 0.0):
        if params.steps < 1:
            raise ValueError(f"substeps = {params.substeps}: must be >= 0")
        self.model, self.params, self.eye_radius_mm = model, params, float(eye_radius_mm)
        opts = {"iterations": params.cg_iterations, "tolerance": params.cg_tolerance} \
            if params.integrator == "implicit" else {}
        self.solver = make_solver(model, params.integrator, **opts)
        self.state, self._spare = model.state(), model.state()
        self.control = model.control()
        self.control.suction_radius_mm = float(params.suction_radius_mm)
        self.tearing = Tearing(model)
        d, n = model.device, model.particle_count
        self._cpu = d.is_cpu
        self._grasped = wp.zeros(n, dtype=int, device=d)
        self._offset = wp.zeros(n, dtype=wp.vec3, device=d)
        self._tool = wp.zeros(1, dtype=wp.vec3, device=d)
        self._tool_rot = wp.array([[0.0, 0.0, 0.0, 1.0]], dtype=wp.quat, device=d)
        self._held = wp.zeros(1, dtype=wp.vec3, device=d)
        self._held_host = self._held.numpy() if self._cpu else None  # a view on the CPU
        self._count = wp.zeros(1, dtype=int, device=d)
        self._holding = False
        self._axis0 = np.array([0.0, 0.0, -1.0])
        self.grasped_count = 0
        self.grasp_force_mn = np.zeros(3)
        self.contact_force_mn: dict[str, float] = {}
        self._views: dict = {}
        self._cmds: dict = {}
        self._cmd_dt: dict = {}
        self._graphs: dict = {}
        self._final_of: dict = {}
        self._steps_done = 0
        self._graph_ok = params.use_graph

    # --- instruments ---

    def _upload(self, arr: wp.array, values) -> None:
        if self._cpu:
            view = self._views.get(id(arr))
            if view is None:
                view = self._views[id(arr)] = arr.numpy()  # a view: no copy, no launch (kept: making one costs µs)
            view[...] = values
        else:
            arr.assign(np.asarray(values))

    def _set_instruments(self, tool: Instrument | None, light: Instrument | None) -> None:
        p = self.params
        a = np.zeros((MAX_SHAFTS, 3), np.float32)
        b = np.zeros((MAX_SHAFTS, 3), np.float32)
        r = np.zeros(MAX_SHAFTS, np.float32)
        for c, ins in enumerate((tool, light)):
            if ins is None:
                continue
            tip, axis = np.asarray(ins.tip_mm, float), np.asarray(ins.axis, float)
            a[c], b[c], r[c] = tip, tip - ins.length_mm * axis, ins.radius_mm
        # the forceps' shaft does not push away what its jaws hold: the capsule stops behind the jaws
        if tool is not None and tool.kind == "forceps":
            a[0] = np.asarray(tool.tip_mm) - max(tool.jaw_length_mm, p.grasp_radius_mm) * np.asarray(tool.axis)
        self._upload(self.control.shaft_a, a)
        self._upload(self.control.shaft_b, b)
        self._upload(self.control.shaft_radius, r)
        suction, port = 0.0, np.zeros(3)
        if tool is not None and tool.kind == "vitrector":
            suction = p.suction_force_mn * min(max(tool.suction, 0.0), 1.0)
            port = np.asarray(tool.tip_mm) - tool.port_offset_mm * np.asarray(tool.axis)
        self._upload(self.control.suction_force, [suction])
        self._upload(self.control.suction_port, port.reshape(1, 3))
        self._grasp(tool if tool is not None and tool.kind == "forceps" else None)
        self.contact_force_mn = {}
        if self.eye_radius_mm > 0:
            for name, ins in (("tool", tool), ("light", light)):
                if ins is not None:
                    self.contact_force_mn[name] = tip_retina_force_mn(
                        ins.tip_mm, ins.radius_mm, self.eye_radius_mm, p.retina_stiffness_mn_per_mm)

    def _grasp(self, forceps: Instrument | None) -> None:
        d = self.model.device
        closed = forceps is not None and forceps.jaw_opening < self.params.jaw_closed_below
        if closed and not self._holding:
            tip, axis = np.asarray(forceps.tip_mm, float), np.asarray(forceps.axis, float)
            self._count.zero_()
            jaw_back = tip - max(forceps.jaw_length_mm, 1e-3) * axis
            record(K.grasp_select, self.model.particle_count,
                   [self.state.particle_q, self.model.particle_fixed, wp.vec3(*tip), wp.vec3(*jaw_back),
                    self.params.grasp_radius_mm], [self._grasped, self._count], d).launch()
            self._axis0 = axis
            record(K.grasp_offsets, self.model.particle_count,
                   [self.state.particle_q, self._grasped, wp.vec3(*tip), wp.quat(0.0, 0.0, 0.0, 1.0)],
                   [self._offset], d).launch()
            self.grasped_count = int(self._count.numpy()[0])
            self._holding = True
        elif not closed and self._holding:
            self._grasped.zero_()
            self._holding = False
            self.grasped_count = 0
        if self._holding:
            self._upload(self._tool, np.asarray(forceps.tip_mm, np.float32).reshape(1, 3))
            self._upload(self._tool_rot, _quat_between(self._axis0, np.asarray(forceps.axis, float)).reshape(1, 4))

    def grasp_nodes(self, indices: np.ndarray, tip_mm: np.ndarray) -> None:
        """Hold ``indices`` as if the forceps had closed on them with the tip at ``tip_mm`` (tests, scripted
        scenes); they follow the tip given to later steps until :meth:`release`."""
        g = np.zeros(self.model.particle_count, np.int32)
        g[np.asarray(indices)] = 1
        self._grasped.assign(g)
        record(K.grasp_offsets, self.model.particle_count,
               [self.state.particle_q, self._grasped, wp.vec3(*np.asarray(tip_mm, float)),
                wp.quat(0.0, 0.0, 0.0, 1.0)], [self._offset], self.model.device).launch()
        self._holding, self.grasped_count, self._axis0 = True, int(g.sum()), np.array([0.0, 0.0, -1.0])

    def release(self) -> None:
        """Let go of whatever the forceps hold."""
        self._grasped.zero_()
        self._holding, self.grasped_count = False, 0

    # --- stepping ---

    def step(self, dt: float, tool: Instrument | None = None, light: Instrument | None = None) -> None:
        """Advance ``dt`` seconds with the instruments where they are at the end of the step (eye frame).

        Raises:
            ValueError: a non-finite or impossible instrument pose, or a non-positive ``dt``.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt = {dt}: must be > 0 and finite")
        for name, ins in (("tool", tool), ("light", light)):
            if ins is not None:
                ins.check(name)
        if tool is None:
            self._tool_hold_free()
        self._set_instruments(tool, light)
        key = (id(self.state), float(dt))
        graph = self._graphs.get(key)
        if graph is not None:
            wp.capture_launch(graph)
            self._after_replay(key)
        elif self._graph_ok and self._steps_done > 0:
            with wp.ScopedCapture(device=self.model.device) as cap:
                final = self._run(dt)
            self._graphs[key] = cap.graph
            self._final_of[key] = final
            wp.capture_launch(cap.graph)
            self._after_replay(key)
        else:
            self.state, self._spare = self._run(dt)
        self._steps_done += 1
        held = (self._held_host if self._cpu else self._held.numpy())[0] if self._holding else np.zeros(3)
        self.grasp_force_mn = np.asarray(held, dtype=float)

    def _tool_hold_free(self) -> None:
        if self._holding:
            self.release()

    def _after_replay(self, key) -> None:
        self.state, self._spare = self._final_of[key]

    def _run(self, dt: float):
        """Launch one step's kernels (outside or inside a graph capture); return (current, spare) states after."""
        m = self.model
        n = self.params.steps
        h = dt / n
        cur, spare = self.state, self._spare
        cmds = self._cmds.get(id(cur))
        if cmds is None:
            cmds = self._cmds[id(cur)] = [
                record(K.kinematic_targets, m.particle_count,
                       [cur.particle_q, m.particle_q0, m.particle_fixed, self._grasped, self._offset, self._tool,
                        self._tool_rot, dt], [self.control.kinematic, self.control.kinematic_qd], m.device),
                record(K.held_force, m.particle_count, [self.solver.particle_f, self._grasped], [self._held],
                       m.device)]
            self._cmd_dt[id(cur)] = dt
        if self._cmd_dt.get(id(cur)) != dt:
            cmds[0].set_param_at_index(7, dt)
            self._cmd_dt[id(cur)] = dt
        cmds[0].launch()
        for _ in range(n):
            self.solver.step(cur, spare, self.control, h)
            cur, spare = spare, cur
        if self.params.tearing:
            self.tearing.apply(cur)
        self._held.zero_()
        cmds[1].launch()
        return cur, spare

    # --- outputs ---

    def vertices(self) -> np.ndarray:
        """(N, 3) float32 node positions, eye frame, mm."""
        return self.state.particle_q.numpy().copy()

    def triangles(self) -> np.ndarray:
        """(M', 3) int32 intact triangles."""
        return self.tearing.intact_triangles()

    def detached(self) -> np.ndarray:
        """(N,) float32: 1 for nodes whose adhesion has let go (or never held), 0 for nodes still held."""
        return (1 - self.state.adhesion_intact.numpy()).astype(np.float32)

    def energy(self) -> float:
        """Kinetic + elastic + adhesion - gravity work of the current state, mN·mm (µJ)."""
        return energy(self.model, self.state)


def energy(model: Model, state) -> float:
    """Total mechanical energy (mN·mm): kinetic, springs, intact adhesions, minus the work of gravity."""
    q = state.particle_q.numpy().astype(float)
    v = state.particle_qd.numpy().astype(float)
    m = model.particle_mass_np
    e = 0.5 * float(np.sum(m * np.sum(v * v, axis=1)))
    s = model.spring_indices_np
    ok = state.spring_intact.numpy().astype(bool)
    length = np.linalg.norm(q[s[:, 1]] - q[s[:, 0]], axis=1)
    e += 0.5 * float(np.sum((model.spring_stiffness_np * (length - model.spring_rest_np) ** 2)[ok]))
    adh = state.adhesion_intact.numpy().astype(bool)
    d = q - model.particle_q0_np.astype(float)
    e += 0.5 * float(np.sum((model.adhesion_stiffness_np * np.sum(d * d, axis=1))[adh]))
    g = np.array([model.gravity[0], model.gravity[1], model.gravity[2]], dtype=float)
    e -= float(np.sum(m * (q @ g)))
    return e
