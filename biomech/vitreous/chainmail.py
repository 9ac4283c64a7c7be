"""Enhanced ChainMail on Warp: a displaced element moves its neighbours just enough to satisfy their links, then an
elastic relaxation brings the gel back towards rest.

Why the result does not depend on the order. Every link limit bounds the difference of one coordinate between two
elements (``model.py``), so each axis is a system of difference constraints ``q_b - q_a <= w``. Given the elements
held where they are (attachments, and the sponsors an instrument moves), the feasible values of a free element's
coordinate form an interval ``[L, U]`` (the longest / shortest paths from the held elements), and the move that
takes every element the least distance is ``clamp(q, L, U)`` element by element: ChainMail's "just enough". Two
fronts compute it: the upward one starts at ``q`` and only rises (to ``max(q, L)``), the downward one only falls (to
``min(q, U)``); each is a monotone fixed point on integers, reached by any order of updates, sequential (the
reference, largest violation first, ``reference.py``), blockwise sweeps on the CPU, or thousands of GPU threads
updating in place with stale reads. Where a front moved a coordinate it takes that front's value.

Moves that cannot all be met (a sponsor pulled past what the attachments allow: the chain is taut) show as a fixed
element the fronts would push; the propagation is then undone and retried with the sponsors' moves halved, up to
:data:`RETRIES` times, and otherwise the sponsors stay. What was refused is the traction the attachments bear.

Blocks (``model.BLOCK``³ elements) that no front reached are never visited; the relaxation visits only blocks that
are displaced, a checkerboard colour at a time so that every link still holds after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from biomech.vitreous import kernels as K
from biomech.vitreous.model import Model, State
from biomech.vitreous.replay import Launches

__all__ = ["RETRIES", "ChainMail", "Propagation"]

RETRIES = 3  # halvings of a refused move before the sponsors stay where they are
MAX_SHAFTS = 4  # instrument shafts the relaxation keeps gel out of
PASSES = 4  # updates of an element in one parallel sweep (a front crosses a block in one launch)


@dataclass(frozen=True)
class Propagation:
    """What one propagation did.

    Attributes:
        accepted: the share of the sponsors' moves carried out (1, 1/2, 1/4 ... or 0 when refused).
        refused_units: how far the first attempt pushed the attachments past their hold at most (0: not taut).
        blocked_total_units: the sum of those pushes over every held element of the first attempt.
        sweeps: the sweeps of the accepted attempt (serial: until nothing changed).
        conflicts: element coordinates both fronts moved in the accepted attempt (always 0: a check).
    """

    accepted: float
    refused_units: int
    blocked_total_units: int
    sweeps: int
    conflicts: int


class ChainMail:
    """Enhanced ChainMail bound to one model: :meth:`propagate` the sponsors' moves, :meth:`relax` towards rest.

    Args:
        model: the lattice.
        serial: one thread walks the blocks (the CPU's way) or one thread an element (a GPU's); None: by device.
        sponsor_capacity: how many elements one propagation may move at once.

    Attributes:
        fixed: (n³,) int32, bit 1 for elements held to the retina, bit 2 for this propagation's sponsors.
        blocked: (n³,) int32, how far the last refused pull pushed each held element past its hold, units.
        displaced: (blocks,) int32, blocks with an element off its rest position.
        max_disp_units: the largest displacement after the last :meth:`relax`, units.
        sponsor_elems, sponsor_targets, sponsor_count: the sponsors (index, target in units; ``count[0]`` of them).
    """

    def __init__(self, model: Model, serial: bool | None = None, sponsor_capacity: int = 8192):
        d = self.device = model.device
        self.model = model
        self.serial = d.is_cpu if serial is None else bool(serial)
        m, nb = model.count, model.block_count
        self.up = wp.zeros(m, dtype=wp.vec3i, device=d)
        self.dn = wp.zeros(m, dtype=wp.vec3i, device=d)
        self.fixed = wp.zeros(m, dtype=wp.int32, device=d)
        self.blocked = wp.zeros(m, dtype=wp.int32, device=d)
        self.dirty = wp.zeros((3, nb), dtype=wp.int32, device=d)
        self.touched = wp.zeros(nb, dtype=wp.int32, device=d)
        self.displaced = wp.zeros(nb, dtype=wp.int32, device=d)
        self.still = wp.zeros(nb, dtype=wp.int32, device=d)
        self.counters = wp.zeros(K.COUNTERS, dtype=wp.int32, device=d)  # see kernels.py for the layout
        c = self.counters
        self._changed, self._sweeps = _view(c, K.C_CHANGED, 3), _view(c, K.C_SWEEPS, 1)
        self._excess, self._conflicts = _view(c, K.C_EXCESS, 3), _view(c, K.C_CONFLICTS, 1)
        self._going, self._max_disp = _view(c, K.C_GOING, 1), _view(c, K.C_MAX_DISP, 1)
        self._span = _view(c, K.C_SPAN, 2)
        self.sponsor_elems = wp.zeros(sponsor_capacity, dtype=wp.int32, device=d)
        self.sponsor_targets = wp.zeros(sponsor_capacity, dtype=wp.vec3i, device=d)
        self.sponsor_count = wp.zeros(2, dtype=wp.int32, device=d)
        self.max_disp_units = 0
        self.launches = Launches()  # the kernels launched each tick, recorded (shared with the tissue)
        self._shaft_ends = wp.zeros(2 * MAX_SHAFTS, dtype=wp.vec3, device=d)
        self._shaft_r = wp.zeros(MAX_SHAFTS, dtype=wp.float32, device=d)
        self._nshafts = 0
        self._host = None if not d.is_cpu else c.numpy()
        self._fronts_state = None
        # a parallel propagation on CUDA replays as one graph (the sweeps in a conditional loop) where the driver
        # has conditional nodes; one graph for each state, record flag and number of retries
        self._graphs: dict[tuple[int, bool, int], object] = {}
        self.use_graphs = d.is_cuda and wp.is_conditional_graph_supported()
        self.graph_error = ""  # why a capture failed (the propagation then runs eagerly, with the same result)

    # --- fronts ---

    def _sync_fronts(self, state: State) -> None:
        """The fronts equal the positions outside a propagation; set them once per state."""
        if self._fronts_state is not state:
            wp.copy(self.up, state.pos)
            wp.copy(self.dn, state.pos)
            self._fronts_state = state

    def reset(self, state: State) -> None:
        """Forget everything about earlier positions (call after writing ``state.pos`` from outside)."""
        self._fronts_state = None
        self._sync_fronts(state)
        self.displaced.fill_(1)

    def _counters(self) -> np.ndarray:
        if self._host is not None:
            return self._host
        return self.counters.numpy()

    # --- propagation ---

    def set_sponsors(self, elems, targets_units) -> None:
        """Make ``elems`` (indices) the sponsors of the next :meth:`propagate`, moved to ``targets_units`` ((k, 3)
        integers, eye frame)."""
        elems = np.asarray(elems, np.int32).reshape(-1)
        targets = np.asarray(targets_units, np.int64).reshape(-1, 3)
        k = len(elems)
        if k > self.sponsor_elems.shape[0]:
            raise ValueError(f"{k} sponsors: at most {self.sponsor_elems.shape[0]}")
        if k:
            self.sponsor_elems[:k].assign(elems)
            self.sponsor_targets[:k].assign(targets.astype(np.int32))
        self.sponsor_count.assign(np.array([k, 0], np.int32))

    def propagate(self, state: State, record_blocked: bool = False, retries: int = RETRIES) -> Propagation:
        """Move the sponsors (:meth:`set_sponsors`, or a kernel that filled them) and propagate through ``state``,
        halving a move the attachments refuse (see the module docstring). Everything runs on the device; the only
        read back is the outcome (one small copy).

        Args:
            state: positions and which elements exist; ``pos`` is updated in place.
            record_blocked: write :attr:`blocked` from the first attempt (the traction of a refused pull).
            retries: halvings of a refused move before the sponsors stay (0 to :data:`RETRIES`).
        """
        if not 0 <= retries <= RETRIES:
            raise ValueError(f"retries = {retries}: must be in [0, {RETRIES}]")
        self._sync_fronts(state)
        m, d = self.model, self.device
        record = bool(record_blocked)
        if self.serial:
            self.launches.launch(K.propagate_serial, 1,
                      inputs=[self.sponsor_elems, self.sponsor_targets, self.sponsor_count, state.alive, m.link_lo,
                              m.link_hi, m.link_sh, m.n, m.blocks_per_axis, int(retries), int(record),
                              self._max_sweeps()],
                      outputs=[state.pos, self.up, self.dn, self.fixed, self.dirty, self.touched, self.displaced,
                               self.blocked, self.counters, self._changed, self._sweeps, self._excess,
                               self._conflicts, self._span], device=d)
        elif self.use_graphs:
            key = (id(state), record, retries)
            graph = self._graphs.get(key)
            if graph is None:
                self._parallel(state, record, retries)  # eagerly; it loads the modules outside the capture
                try:
                    with wp.ScopedCapture(device=d) as capture:
                        self._parallel(state, record, retries)  # recorded, not run
                    self._graphs[key] = capture.graph
                except RuntimeError as e:  # a driver that cannot capture it: the same launches, eagerly
                    self.use_graphs, self.graph_error = False, f"{type(e).__name__}: {e}"
            else:
                wp.capture_launch(graph)
        else:
            self._parallel(state, record, retries)
        c = self._counters()
        taken = int(c[K.C_ACCEPTED])
        accepted = 0.0 if taken < 0 else 1.0 / (1 << taken)
        return Propagation(accepted, int(c[K.C_REFUSED]), int(c[K.C_TOTAL]), int(c[K.C_SWEEPS_TAKEN]) if taken >= 0
                           else 0, int(c[K.C_CONFLICTS]) if taken >= 0 else 0)

    def _max_sweeps(self) -> int:
        return 8 * self.model.n + 64

    def _parallel(self, state: State, record: bool, retries: int = RETRIES) -> None:
        """The parallel propagation's launches (one thread an element; no read back, so that it can be captured):
        ``retries`` + 1 attempts, each skipped once one was taken."""
        m, d = self.model, self.device
        limits = [m.link_lo, m.link_hi, m.link_sh]
        dim = m.block_count * K.BLOCK**3
        maxs = self._max_sweeps()
        sweep_in = [self.up, self.dn, state.alive, self.fixed, *limits, m.n, m.blocks_per_axis]
        sweep_out = [self.dirty, self.touched, self._changed]

        def sweeps():
            for row in range(3):
                wp.launch(K.sweep, dim, inputs=[*sweep_in, row, PASSES], outputs=sweep_out, device=d)
            wp.launch(K.sweep_check, 1, inputs=[maxs], outputs=[self._changed, self._sweeps, self._going], device=d)

        def attempt_body(attempt: int):
            wp.launch(K.set_sponsors, 1, inputs=[self.sponsor_elems, self.sponsor_targets, self.sponsor_count, 1,
                                                 1 << attempt, m.n, m.blocks_per_axis, self.counters],
                      outputs=[state.pos, self.up, self.dn, self.fixed, self.dirty, self.touched, self._span], device=d)
            wp.capture_while(self._going, sweeps)
            wp.launch(K.clear_rows, m.block_count, inputs=[m.block_count], outputs=[self.dirty], device=d)
            wp.launch(K.fixed_excess, dim, inputs=[state.pos, self.up, self.dn, state.alive, self.fixed, *limits,
                                                   self.touched, m.n, m.blocks_per_axis, int(record and attempt == 0)],
                      outputs=[self._excess, self.blocked], device=d)
            wp.launch(K.decide, 1, inputs=[attempt, maxs], outputs=[self.counters], device=d)
            wp.launch(K.combine, dim, inputs=[m.n, m.blocks_per_axis, self.touched, self.counters],
                      outputs=[state.pos, self.up, self.dn, state.alive, self.fixed, self.displaced, self._conflicts],
                      device=d)
            wp.launch(K.clear_flags, m.block_count, outputs=[self.touched], device=d)

        for attempt in range(retries + 1):
            # a retry runs only while no attempt was taken (begin_attempt says so in _going)
            wp.launch(K.begin_attempt, 1, inputs=[attempt], outputs=[self.counters], device=d)
            if attempt == 0:
                attempt_body(0)
            else:
                wp.capture_if(self._going, attempt_body, attempt=attempt)
        wp.launch(K.clear_sponsors, 1, inputs=[self.sponsor_elems, self.sponsor_count], outputs=[self.fixed],
                  device=d)

    # --- relaxation ---

    def set_shafts(self, capsules_units) -> None:
        """The instruments' shafts the relaxation keeps gel out of: (a, b, radius) each, units, eye frame; at most
        :data:`MAX_SHAFTS`."""
        k = len(capsules_units)
        if k > MAX_SHAFTS:
            raise ValueError(f"{k} shafts: at most {MAX_SHAFTS}")
        ends = np.zeros((2 * MAX_SHAFTS, 3), np.float32)
        radii = np.zeros(MAX_SHAFTS, np.float32)
        for s, (a, b, r) in enumerate(capsules_units):
            ends[2 * s], ends[2 * s + 1], radii[s] = a, np.asarray(b) - np.asarray(a), r
        self._shaft_ends.assign(ends)
        self._shaft_r.assign(radii)
        self._nshafts = k

    def relax(self, state: State, alpha: float, kappa: float = 0.5, port_units=None, hold_units: float = 0.0) -> int:
        """One elastic relaxation step of the displaced blocks (see ``kernels.relax``): each free element a share
        ``alpha`` (0..1) of the way towards rest plus ``kappa`` times its neighbours' mean displacement, within its
        links and outside the shafts (:meth:`set_shafts`); elements within ``hold_units`` of ``port_units`` (the
        suction's hold) stay. Returns the largest displacement left, units."""
        m, d = self.model, self.device
        self._sync_fronts(state)
        port = wp.vec3(*(np.zeros(3) if port_units is None else np.asarray(port_units, float)))
        self._max_disp.zero_()
        args = [m.n, m.blocks_per_axis]
        rest = [float(alpha), float(kappa), m.origin_units, m.h_units, port, float(hold_units), self.displaced,
                state.alive, self.fixed, m.link_lo, m.link_hi, m.link_sh, self._shaft_ends, self._shaft_r,
                self._nshafts]
        outs = [state.pos, self.up, self.dn, self.still, self._max_disp]
        if self.serial:
            self.launches.launch(K.relax, 1, inputs=[*args, 1, 0, *rest], outputs=outs, device=d)
        else:
            dim = m.block_count * K.BLOCK**3
            for colour in range(2):
                self.launches.launch(K.relax, dim, inputs=[*args, 0, colour, *rest], outputs=outs, device=d)
        self.launches.launch(K.take_still, m.block_count, inputs=[m.block_count], outputs=[self.displaced, self.still],
                             device=d)
        self.max_disp_units = int(self._counters()[K.C_MAX_DISP])
        return self.max_disp_units


def _view(arr: wp.array, start: int, n: int) -> wp.array:
    return wp.array(ptr=arr.ptr + 4 * start, dtype=arr.dtype, shape=(n,), device=arr.device, copy=False)
