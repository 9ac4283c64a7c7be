"""The membrane as a tissue of the world: its solver in substeps, its response to the shared instruments (grasp,
suction, shafts), tearing, and what it hands out (a view, a status).

Everything is in the eye frame (mm, s, kg, mN). Each tick (:meth:`biomech.world.World.step`) brings the instruments'
poses at the end of the tick; grasped nodes move at constant velocity to their place in the jaws over the tick, so a
tool that jumps between camera frames drags the tissue through the substeps rather than teleporting it.

The membrane holds with one forceps at a time: the first, in slot order (:data:`biomech.instruments.SLOTS`), whose
jaws are closed.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from biomech.errors import ModelError
from biomech.instruments import Instrument, Instruments
from biomech.membrane import kernels as K
from biomech.membrane.contact import tip_retina_force_mn
from biomech.membrane.model import Model, State
from biomech.membrane.settings import MembraneSolverParams
from biomech.membrane.solver import make_solver, record
from biomech.membrane.tearing import Tearing
from biomech.membrane.tissue import MembraneParams, build_membrane
from biomech.membrane.view import MembraneStatus, MembraneView

__all__ = ["Membrane", "energy", "make_membrane"]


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


class Membrane:
    """The epiretinal membrane, a tissue of :class:`biomech.world.World` (add it: ``world.add(membrane)``).

    Args:
        model: the finalized membrane (eye frame; see :func:`biomech.membrane.build_membrane`).
        params: stepping and instrument settings (None: the defaults).
        eye_radius_mm: the retina's radius for the tips' contact force, mm (0: no tip contact reported).

    Attributes:
        model, params, solver (``solver.step(state_in, state_out, control, dt)``), tearing.
        state: the current :class:`~biomech.membrane.model.State`. control: its
            :class:`~biomech.membrane.model.Control`, on the world's instruments once added.
        uv: (N, 2) mm, the nodes' polar-map coordinates when made by :func:`make_membrane` (else None).

    Raises:
        ModelError: an unknown integrator or a setting out of range.
    """

    name = "membrane"

    def __init__(self, model: Model, params: MembraneSolverParams | None = None, eye_radius_mm: float = 0.0):
        params = MembraneSolverParams() if params is None else params
        if not isinstance(params, MembraneSolverParams):
            raise ModelError(f"params: expected MembraneSolverParams, got {type(params).__name__}")
        self.model, self.params, self.eye_radius_mm = model, params, float(eye_radius_mm)
        self.uv = None
        opts = {"iterations": params.cg_iterations, "tolerance": params.cg_tolerance} \
            if params.integrator == "implicit" else {}
        self.solver = make_solver(model, params.integrator, **opts)
        self.state, self._spare = model.state(), model.state()
        self.tearing = Tearing(model)
        d = model.device
        self._cpu = d.is_cpu
        self._held = wp.zeros(1, dtype=wp.vec3, device=d)
        self._count = wp.zeros(1, dtype=int, device=d)
        self._holding = False
        self._axis0 = np.array([0.0, 0.0, -1.0])
        self._grasped_count = 0
        self._host_views: dict = {}
        self._cmds: dict = {}
        self._cmd_dt: dict = {}
        self._triangles: np.ndarray | None = None
        self._triangles_topology = -1
        self.bind(Instruments(d))

    # --- the world's protocol (biomech.world.Tissue) ---

    @property
    def device(self):
        """The Warp device it runs on."""
        return self.model.device

    @property
    def use_graph(self) -> bool:
        """Whether its tick may be captured in the world's graph."""
        return self.params.use_graph

    @property
    def jaw_clearance_mm(self) -> float:
        """How far in front of a forceps' shaft its jaws hold this tissue, mm (the grasp radius)."""
        return self.params.grasp_radius_mm

    def bind(self, instruments: Instruments) -> None:
        """Read ``instruments`` (the world's) from now on; drops any grasp and recorded launches."""
        self._instruments = instruments
        self.control = self.model.control(instruments)
        self.control.suction_pull_mn = float(self.params.suction_force_mn)
        self.control.suction_radius_mm = float(self.params.suction_radius_mm)
        self._holding, self._grasped_count = False, 0
        self._cmds.clear()
        self._cmd_dt.clear()

    def prepare(self, dt: float) -> None:
        """Host work before the tick's launches: the jaws closing or opening on the membrane, and their turn."""
        host = self._instruments.host
        forceps, slot = None, -1
        for c, name in enumerate(self._instruments.slots):
            ins = host.get(name)
            if ins is not None and ins.kind == "forceps":
                forceps, slot = ins, c
                break
        self._grasp(forceps, slot)

    def graph_key(self) -> int:
        """What a captured tick depends on besides ``dt``: which of its two states is current."""
        return id(self.state)

    def launch(self, dt: float):
        """Launch one tick's kernels (outside or inside a graph capture); return the (current, spare) states after,
        for :meth:`finish`."""
        m, c = self.model, self.control
        n = self.params.steps
        h = dt / n
        cur, spare = self.state, self._spare
        cmds = self._cmds.get(id(cur))
        if cmds is None:
            cmds = self._cmds[id(cur)] = [
                record(K.kinematic_targets, m.particle_count,
                       [cur.particle_q, m.particle_q0, m.particle_fixed, c.grasped, c.grasp_offset,
                        self._instruments.tip, c.grasp_slot, c.grasp_rot, dt], [c.kinematic, c.kinematic_qd],
                       m.device),
                record(K.held_force, m.particle_count, [self.solver.particle_f, c.grasped], [self._held], m.device)]
            self._cmd_dt[id(cur)] = dt
        if self._cmd_dt.get(id(cur)) != dt:
            cmds[0].set_param_at_index(8, dt)
            self._cmd_dt[id(cur)] = dt
        cmds[0].launch()
        for _ in range(n):
            self.solver.step(cur, spare, c, h)
            cur, spare = spare, cur
        if self.params.tearing:
            self.tearing.apply(cur)
        self._held.zero_()
        cmds[1].launch()
        return cur, spare

    def finish(self, after) -> None:
        """Take the states a :meth:`launch` (or its graph's replay) left."""
        self.state, self._spare = after

    # --- grasp ---

    def _upload(self, arr: wp.array, values) -> None:
        if self._cpu:
            self._read(arr)[...] = values
        else:
            arr.assign(np.asarray(values))

    def _grasp(self, forceps: Instrument | None, slot: int) -> None:
        d, c = self.model.device, self.control
        closed = forceps is not None and forceps.jaw_opening < self.params.jaw_closed_below
        if closed and not self._holding:
            tip, axis = np.asarray(forceps.tip_mm, float), np.asarray(forceps.axis, float)
            self._count.zero_()
            jaw_back = tip - max(forceps.jaw_length_mm, 1e-3) * axis
            record(K.grasp_select, self.model.particle_count,
                   [self.state.particle_q, self.model.particle_fixed, wp.vec3(*tip), wp.vec3(*jaw_back),
                    self.params.grasp_radius_mm], [c.grasped, self._count], d).launch()
            self._axis0 = axis
            record(K.grasp_offsets, self.model.particle_count,
                   [self.state.particle_q, c.grasped, wp.vec3(*tip), wp.quat(0.0, 0.0, 0.0, 1.0)],
                   [c.grasp_offset], d).launch()
            self._grasped_count = int(self._count.numpy()[0])
            self._upload(c.grasp_slot, [slot])
            self._holding = True
        elif not closed and self._holding:
            self.release()
        if self._holding:
            self._upload(c.grasp_rot, _quat_between(self._axis0, np.asarray(forceps.axis, float)).reshape(1, 4))

    def grasp_nodes(self, indices: np.ndarray, tip_mm: np.ndarray, trocar: str | None = None) -> None:
        """Hold ``indices`` as if the forceps in ``trocar`` (None: the first slot's, the tool's) had closed on them
        with the tip at ``tip_mm`` (mm, eye frame; for tests and scripted scenes); they follow that forceps' tip (its
        jaws closed) until it opens, leaves or :meth:`release`."""
        c = self.control
        g = np.zeros(self.model.particle_count, np.int32)
        g[np.asarray(indices)] = 1
        c.grasped.assign(g)
        record(K.grasp_offsets, self.model.particle_count,
               [self.state.particle_q, c.grasped, wp.vec3(*np.asarray(tip_mm, float)),
                wp.quat(0.0, 0.0, 0.0, 1.0)], [c.grasp_offset], self.model.device).launch()
        self._upload(c.grasp_slot, [0 if trocar is None else self._instruments.slot(trocar)])
        self._holding, self._grasped_count, self._axis0 = True, int(g.sum()), np.array([0.0, 0.0, -1.0])

    def release(self) -> None:
        """Let go of whatever the forceps hold."""
        self.control.grasped.zero_()
        self._holding, self._grasped_count = False, 0

    @property
    def grasped_count(self) -> int:
        """Nodes the forceps hold."""
        return self._grasped_count

    # --- outputs ---

    def _read(self, arr: wp.array) -> np.ndarray:
        """``arr`` on the host: a kept view on the CPU (no copy), a copy from a GPU."""
        if not self._cpu:
            return arr.numpy()
        kept = self._host_views.get(id(arr))
        if kept is None or kept[0] is not arr:
            kept = self._host_views[id(arr)] = (arr, arr.numpy())  # a view: no copy, no launch (making one costs µs)
        return kept[1]

    def status(self) -> MembraneStatus:
        """The grasp, the tears, the tips' contact with the retina and the grasp force after the last tick: a few
        scalars read from the device (see :class:`~biomech.membrane.view.MembraneStatus`)."""
        held = np.asarray(self._read(self._held)[0], dtype=float) if self._holding else np.zeros(3)
        contact = {}
        if self.eye_radius_mm > 0:
            for name, ins in self._instruments.host.items():
                if ins is not None:
                    contact[name] = tip_retina_force_mn(ins.tip_mm, ins.radius_mm, self.eye_radius_mm,
                                                        self.params.retina_stiffness_mn_per_mm)
        return MembraneStatus(grasped_nodes=self._grasped_count, torn_springs=int(self._read(self.tearing.torn)[0]),
                              torn_length_mm=float(self._read(self.tearing.torn_rest)[0]), contact_force_mn=contact,
                              grasp_force_mn=held.copy())

    def view(self) -> MembraneView:
        """The surface now (see :class:`~biomech.membrane.view.MembraneView`): copies of every node's position and
        adhesion from the device, the intact triangles re-read only after a tear."""
        topology = int(self._read(self.tearing.torn)[0])
        if topology != self._triangles_topology or self._triangles is None:
            tris = self.tearing.intact_triangles()
            tris.setflags(write=False)
            self._triangles, self._triangles_topology = tris, topology
        q = self.state.particle_q.numpy().copy()
        detached = (1 - self.state.adhesion_intact.numpy()).astype(np.float32)
        q.setflags(write=False)
        detached.setflags(write=False)
        return MembraneView(vertices_mm=q, triangles=self._triangles, detached=detached, topology=topology)

    def energy(self) -> float:
        """Kinetic + elastic + adhesion - gravity work of the current state, mN·mm (µJ)."""
        return energy(self.model, self.state)


def make_membrane(eye_radius_mm: float, tissue: MembraneParams | None = None,
                  solver: MembraneSolverParams | None = None, device: str = "cpu") -> Membrane:
    """The epiretinal membrane over the posterior pole of an eye of ``eye_radius_mm`` (mm), as a tissue to add to a
    world: :func:`~biomech.membrane.tissue.build_membrane` from ``tissue`` (None: the defaults), stepped with
    ``solver`` (None: the defaults), its tips' contact with the retina at ``eye_radius_mm``. Its nodes' polar-map
    coordinates (N, 2) mm are ``membrane.uv``.

    Raises:
        ModelError: a setting out of range, or an eye no larger than the membrane.
    """
    model, uv = build_membrane(eye_radius_mm, MembraneParams() if tissue is None else tissue, device)
    membrane = Membrane(model, solver, eye_radius_mm=eye_radius_mm)
    membrane.uv = uv
    return membrane


def energy(model: Model, state: State) -> float:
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
