"""The vitreous as a tissue of the world: the gel's response to the shared instruments (shafts push it aside, the
vitrector's suction draws it into the port, each cut removes what is in the port), elastic relaxation, traction on
the attachments and retinal breaks, and the epiretinal membrane carried by the cortical gel.

Everything is in the eye frame (mm, s, mN). The gel is stepped at its own rate (``tick_hz``) inside the world's
ticks; its whole tick is host-driven work done in :meth:`Vitreous.prepare` (the propagation's retries read the device
back), so it launches nothing inside the world's captured graph and the membrane's graph is kept.

An instrument that jumps is followed along its path in steps of half its radius (or half an element, if smaller),
so a shaft sweeps every element it passes and pushes it ahead or aside rather than leaving it behind (no
tunnelling); the propagation keeps every link within its limits whatever the jump, so nothing is flung off.

Coupling with the membrane (:meth:`Vitreous.couple`): each membrane node under cortical gel is tied to the nearest
cortex element and moves as that element moves (what the gel's tick added is added to the
node's position before the membrane's step, which then answers with its own springs and adhesion); a node whose
element is cut is freed.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from biomech.errors import ModelError, StepError
from biomech.instruments import Instruments
from biomech.vitreous import kernels as K
from biomech.vitreous.chainmail import ChainMail
from biomech.vitreous.model import BLOCK, REGION_CODE, REGIONS, UNIT_MM, Model, attached_regions
from biomech.vitreous.settings import PVD_STATES, VitreousParams
from biomech.vitreous.tissue import build_vitreous
from biomech.vitreous.view import RetinalBreak, VitreousStatus, VitreousView
from biomech.vitreous.vitrector import (
    MAX_VACUUM_MMHG,
    VitrectorSettings,
    bite_radius_mm,
    flow_mm3_per_s,
    open_share,
    port_radius_mm,
    suction_force_mn,
)

__all__ = ["MAX_DRAWS", "MAX_SHAFT_STEPS", "Vitreous", "make_vitreous"]

MAX_SHAFT_STEPS = 128  # substeps a shaft's move is followed in at most
MAX_DRAWS = 16  # elements the suction draws in one tick at most
DRAW_RETRIES = 1  # halvings of a suction's refused pull (the shafts' pushes take chainmail.RETRIES)
KAPPA = 0.5  # how much of its neighbours' displacement an element keeps while it relaxes


class Vitreous:
    """The vitreous gel, a tissue of :class:`biomech.world.World` (``world.add(vitreous)``).

    Args:
        model: the lattice (see :func:`biomech.vitreous.build_vitreous`).
        params: the gel's settings (its rate, detachment state, relaxation, break threshold).
        serial: the kernels' way (see :class:`~biomech.vitreous.chainmail.ChainMail`); None: by device.

    Attributes:
        model, params, chainmail, state. vitrector: the console's :class:`VitrectorSettings`.
        pvd: the posterior vitreous detachment state.
    """

    name = "vitreous"

    def __init__(self, model: Model, params: VitreousParams | None = None, serial: bool | None = None):
        params = VitreousParams() if params is None else params
        if not isinstance(params, VitreousParams):
            raise ModelError(f"params: expected VitreousParams, got {type(params).__name__}")
        params.check()
        self.model, self.params = model, params
        self.chainmail = ChainMail(model, serial)
        self._launches = self.chainmail.launches
        self.state = model.state()
        self.vitrector = VitrectorSettings()
        self._period = 1.0 / params.tick_hz
        self._pending = 0.0
        self._phase = 0.0
        self._carry = 0.0  # elements of flow the suction has yet to draw into the bite (a fraction between ticks)
        self._ticks = 0
        self._removed = 0
        self._broken = np.zeros(model.count, bool)
        self._capsules: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._shafts_set: list = []  # the shafts the relaxation was last given
        self._membrane = None
        self._nodes = self._node_elem = self._last = None
        self._freed = 0
        self._status = VitreousStatus(elements=int(model.inside_np.sum()))
        self.last_bite_mm = 0.0  # the radius about the port of the gel the last cut took, mm
        d = model.device
        self._best = wp.zeros(4, dtype=wp.int32, device=d)
        self._removed_k = wp.zeros(1 + len(REGIONS) + 1, dtype=wp.int32, device=d)
        self._sums = wp.zeros(2 * len(REGIONS), dtype=wp.float32, device=d)
        self._attach = wp.array(model.attach_np, dtype=wp.int32, device=d)
        self._force = wp.zeros(max(len(model.attach_np), 1), dtype=wp.vec3, device=d)
        # a refused pull's share per attachment (biomech.vitreous.kernels.taut_share) and their sum
        self._taut_weight = wp.zeros(max(len(model.attach_np), 1), dtype=wp.float32, device=d)
        self._taut_total = wp.zeros(1, dtype=wp.float32, device=d)
        self._freed_k = wp.zeros(1, dtype=wp.int32, device=d)
        # triamcinolone: a seeded share of the elements carries crystals (independent of the lacunae's field)
        rng = np.random.default_rng([params.seed, 7919])
        self._stained = (rng.uniform(size=model.count) < params.stain) & model.inside_np
        self.pvd = ""
        self.set_pvd(params.pvd)
        self.bind(Instruments(d))

    # --- the world's protocol (biomech.world.Tissue) ---

    @property
    def device(self):
        """The Warp device it runs on."""
        return self.model.device

    @property
    def use_graph(self) -> bool:
        """Nothing of it is launched inside the world's graph (its tick is in :meth:`prepare`)."""
        return True

    @property
    def jaw_clearance_mm(self) -> float:
        """Forceps do not hold gel."""
        return 0.0

    def bind(self, instruments: Instruments) -> None:
        """Read ``instruments`` (the world's) from now on."""
        self._instruments = instruments
        self._capsules.clear()

    def prepare(self, dt: float) -> None:
        """The gel's tick, when one is due (every ``1 / tick_hz`` s of simulated time, over the time since)."""
        self._pending += dt
        if self._pending + 1e-12 < self._period:
            return
        self.step(self._pending)
        self._pending = 0.0

    def graph_key(self) -> int:
        return 0

    def launch(self, dt: float):
        return None

    def finish(self, after) -> None:
        pass

    # --- settings ---

    def set_vitrector(self, settings: VitrectorSettings) -> None:
        """The vitrector console's settings from now on (gauge, cut rate, vacuum, duty cycle)."""
        if not isinstance(settings, VitrectorSettings):
            raise ModelError(f"vitrector: expected VitrectorSettings, got {type(settings).__name__}")
        self.vitrector = settings

    def set_pvd(self, pvd: str) -> None:
        """Change the posterior vitreous detachment state (``attached``, ``partial``, ``complete``): which
        attachments hold (and which membrane nodes the gel carries).

        Raises:
            ModelError: an unknown state.
        """
        if pvd not in PVD_STATES:
            raise ModelError(f"[vitreous] pvd = {pvd!r}: must be one of {', '.join(map(repr, PVD_STATES))}")
        self.pvd = pvd
        codes = [REGION_CODE[r] for r in attached_regions(pvd)]
        held = np.isin(self.model.region_np, codes) & self.state.alive.numpy().astype(bool) & ~self._broken
        self.chainmail.fixed.assign(held.astype(np.int32))
        if self._membrane is not None:
            self.couple(self._membrane)

    # --- the tick ---

    def _blocks_about(self, lo_mm, hi_mm) -> tuple[wp.vec3i, wp.vec3i, int]:
        """The box of blocks whose elements may lie in ``[lo_mm, hi_mm]`` now (widened by the largest displacement):
        (first block, span, count). Plain Python: three coordinates are cheaper so than through numpy."""
        m = self.model
        margin = self.chainmail.max_disp_units * UNIT_MM + 2 * m.spacing_mm
        size = m.spacing_mm * BLOCK
        top = m.blocks_per_axis - 1
        first, span = [], []
        for lo, hi, o in zip(lo_mm, hi_mm, m.origin_mm, strict=True):
            f = min(max(math.floor((float(lo) - margin - o + 0.5 * m.spacing_mm) / size), 0), top)
            la = min(max(math.floor((float(hi) + margin - o + 0.5 * m.spacing_mm) / size), 0), top)
            first.append(f)
            span.append(la - f + 1)
        return wp.vec3i(*first), wp.vec3i(*span), span[0] * span[1] * span[2]

    def _dim(self, blocks: int) -> int:
        return 1 if self.chainmail.serial else blocks * BLOCK**3

    def _push_shaft(self, a_mm: np.ndarray, b_mm: np.ndarray, radius_mm: float, motion_mm: np.ndarray) -> int:
        """Push every free element out of the capsule ``a``-``b`` (mm): sideways of the shaft's ``motion``, so that the
        gel parts around a moving shaft and closes behind it rather than being shoved ahead (or, where that is
        refused, and for a shaft at rest, straight out). Returns the attachments it passes through."""
        m, cm, st = self.model, self.chainmail, self.state
        lo_b, span, count = self._blocks_about(np.minimum(a_mm, b_mm) - radius_mm, np.maximum(a_mm, b_mm) + radius_mm)
        a_u, ab_u = a_mm / UNIT_MM, (b_mm - a_mm) / UNIT_MM
        pierced = 0
        moves = (motion_mm / UNIT_MM, np.zeros(3)) if np.any(motion_mm) else (np.zeros(3),)
        for motion in moves:
            cm.sponsor_count.zero_()
            self._launches.launch(K.shaft_push, self._dim(count),
                      inputs=[m.n, m.blocks_per_axis, int(cm.serial), lo_b, span, wp.vec3(*a_u), wp.vec3(*ab_u),
                              radius_mm / UNIT_MM, wp.vec3(*motion), st.pos, st.alive, cm.fixed],
                      outputs=[cm.sponsor_elems, cm.sponsor_targets, cm.sponsor_count], device=m.device)
            pushed, pierced = (int(v) for v in cm.sponsor_count.numpy())
            if pushed > cm.sponsor_elems.shape[0]:
                cm.sponsor_count.assign(np.array([cm.sponsor_elems.shape[0], pierced], np.int32))
            if not pushed or cm.propagate(st).accepted == 1.0:
                break
        return pierced

    def _shafts(self) -> int:
        h = self.model.spacing_mm
        pierced = 0
        for name in self._instruments.slots:
            ins = self._instruments.host.get(name)
            if ins is None or ins.radius_mm <= 0:
                self._capsules.pop(name, None)
                continue
            tip, axis = np.asarray(ins.tip_mm, float), np.asarray(ins.axis, float)
            a, b = tip, tip - ins.length_mm * axis
            a0, b0 = self._capsules.get(name, (a, b))
            jump = max(np.linalg.norm(a - a0), np.linalg.norm(b - b0))
            # a step under the shaft's radius keeps what it pushed ahead in front of its axis at the next step
            steps = int(min(MAX_SHAFT_STEPS, max(1, math.ceil(jump / min(0.5 * h, 0.5 * ins.radius_mm)))))
            for s in range(1, steps + 1):
                f = s / steps
                pierced += self._push_shaft(a0 + f * (a - a0), b0 + f * (b - b0), ins.radius_mm, (a - a0) / steps)
            self._capsules[name] = (a, b)
        shafts = [(a / UNIT_MM, b / UNIT_MM, self._instruments.host[name].radius_mm / UNIT_MM)
                  for name, (a, b) in self._capsules.items()]
        if not _same_shafts(shafts, self._shafts_set):
            self.chainmail.set_shafts(shafts)
            self._shafts_set = shafts
        return pierced

    def _vitrector(self):
        for name in self._instruments.slots:
            ins = self._instruments.host.get(name)
            if ins is not None and ins.kind == "vitrector":
                return ins
        return None

    def step(self, dt: float) -> VitreousStatus:
        """One gel tick of ``dt`` seconds with the instruments where they are now (call :meth:`prepare` in a world;
        this directly in tests).

        Raises:
            StepError: a non-positive or non-finite ``dt``.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise StepError(f"vitreous: dt = {dt}: must be > 0 and finite")
        m, cm, st = self.model, self.chainmail, self.state
        d = m.device
        h = m.spacing_mm
        pierced = self._shafts()
        vit = self._vitrector()
        settings = self.vitrector
        taut_force = wp.vec3(0.0, 0.0, 0.0)
        in_port, taut = 0, False
        cuts = cut_elements = 0
        cut_attached: dict[str, int] = {}
        cm.blocked.zero_()
        port_u = None
        capture_u = bite = 0.0
        if vit is not None:
            # the vacuum the pedal asks (the instrument's suction, 0..1 of 650 mmHg), up to the console's setting
            vacuum = min(settings.vacuum_mmhg, min(max(vit.suction, 0.0), 1.0) * MAX_VACUUM_MMHG)
            settings = VitrectorSettings(settings.gauge, settings.cut_rate_cpm, vacuum, settings.duty_cycle)
            tip, axis = np.asarray(vit.tip_mm, float), np.asarray(vit.axis, float)
            port = tip - vit.port_offset_mm * axis
            capture = vit.radius_mm + max(port_radius_mm(settings.gauge), 0.5 * h)
            # the suction reaches past the gel one cycle's flow holds, so that it draws the next bite in
            reach = max(capture, vit.radius_mm + bite_radius_mm(settings, 1.0, dt)) + 2.0 * h
            port_u, capture_u = port / UNIT_MM, capture / UNIT_MM
            lo_b, span, count = self._blocks_about(port - reach, port + reach)
            bite = capture
            if settings.vacuum_mmhg > 0:
                in_port, taut, taut_force, bite = self._draw(dt, settings, vit.radius_mm, port, port_u, capture,
                                                                reach, lo_b, span, count)
            else:
                self._carry = 0.0
            self._phase += settings.cut_rate_cpm / 60.0 * dt
            cuts = int(self._phase)
            self._phase -= cuts
            if cuts and settings.vacuum_mmhg > 0:  # without aspiration what a cut severs stays where it is
                self._removed_k.zero_()
                # a cut takes the bite the suction drew its flow into (see _draw)
                self.last_bite_mm = bite
                lo_c, span_c, count_c = self._blocks_about(port - bite, port + bite)
                self._launches.launch(K.cut, self._dim(count_c),
                          inputs=[m.n, m.blocks_per_axis, int(cm.serial), lo_c, span_c, wp.vec3(*port_u),
                                  bite / UNIT_MM, st.pos, m.region],
                          outputs=[st.alive, cm.fixed, self._removed_k], device=d)
                r = self._removed_k.numpy()
                cut_elements = int(r[0])
                cut_attached = {name: int(r[1 + c]) for name, c in REGION_CODE.items() if r[1 + c]}
                self._removed += cut_elements
        alpha = 1.0 - math.exp(-dt / self.params.relax_time_s)
        suction = vit is not None and settings.vacuum_mmhg > 0
        cm.relax(st, alpha, KAPPA, port_u if suction else None, bite / UNIT_MM if suction else capture_u)
        traction, peak, breaks = self._traction(taut_force, port_u)
        if self._membrane is not None and self._nodes is not None and len(self._nodes):
            self._launches.launch(K.couple, 1 if cm.serial else len(self._nodes),
                      inputs=[self._nodes, st.pos, st.alive, UNIT_MM, len(self._nodes), int(cm.serial)],
                      outputs=[self._node_elem, self._last, self._membrane.state.particle_q, self._freed_k], device=d)
            self._freed = int(self._freed_k.numpy()[0])
        self._ticks += 1
        self._status = VitreousStatus(
            ticks=self._ticks, elements=int(m.inside_np.sum()) - self._removed, removed_elements=self._removed,
            removed_volume_mm3=self._removed * m.element_volume_mm3, cuts=cuts, cut_elements=cut_elements,
            cut_attached=cut_attached, in_port=in_port, traction_mn=traction, traction_peak_mn=peak,
            breaks=tuple(breaks), taut=taut, refused_pull_mn=float(np.linalg.norm([float(v) for v in taut_force])),
            coupled_nodes=0 if self._nodes is None else len(self._nodes) - self._freed,
            freed_nodes=self._freed, pierced=pierced)
        return self._status

    def _select(self, port_u, capture_u, reach, lo_b, span, count) -> np.ndarray:
        """The nearest free element outside the port within ``reach`` (see ``kernels.draw_select``): [distance
        (units), index (1 << 30: none), elements in the port, attached ones among them]."""
        m, cm, st = self.model, self.chainmail, self.state
        self._best.assign(np.array([1 << 30, 1 << 30, 0, 0], np.int32))
        for p in ((2,) if cm.serial else (0, 1)):
            self._launches.launch(K.draw_select, self._dim(count),
                      inputs=[m.n, m.blocks_per_axis, int(cm.serial), p, lo_b, span, wp.vec3(*port_u), capture_u,
                              reach / UNIT_MM, st.pos, st.alive, cm.fixed], outputs=[self._best], device=m.device)
        return self._best.numpy()

    def _draw(self, dt, settings, shaft_mm, port, port_u, capture, reach, lo_b, span, count):
        """The suction: the tick's flow ``Q dt`` (set by the gel at the port) is drawn into the gel the next cut takes,
        the bite (the port's reach, or the sphere about it that holds one cycle's flow, :func:`bite_radius_mm`): the
        nearest free element outside the bite is drawn into it, the chain behind it follows within its links, and the
        elements that entered the bite are counted against ``Q dt / h³``, until the flow has been drawn or the gel
        refuses (taut). What the bite holds is what a cut removes, so the gel removed follows the flow while the gel
        can follow the suction (what a tick leaves of an element is carried to the next). The bite is the port's reach
        (``capture``, mm) or the sphere that holds the flow since the last removal (a cycle's, or the tick's where a
        tick holds several cuts), whichever is larger. Returns the elements in the port, taut, the pull the gel refused
        (mN, eye frame; the attachments bear it: :meth:`_traction`) and the bite's radius (mm; for the gel at the
        port, formed where none is in reach)."""
        m, cm, st = self.model, self.chainmail, self.state
        d = m.device
        capture_u = capture / UNIT_MM
        best = self._select(port_u, capture_u, reach, lo_b, span, count)
        in_port = int(best[2])
        taut_force = wp.vec3(0.0, 0.0, 0.0)
        fluid = 0.0 if best[1] >= (1 << 30) else float(m.lattice.fluidity[int(best[1])])
        bite = max(capture, shaft_mm + bite_radius_mm(settings, fluid, dt))
        if best[1] >= (1 << 30):
            self._carry = 0.0
            return in_port, False, taut_force, bite
        hold_u = bite / UNIT_MM
        if hold_u > capture_u:
            best = self._select(port_u, hold_u, reach, lo_b, span, count)
        tick_elems = flow_mm3_per_s(settings, fluid) * dt / m.element_volume_mm3
        self._carry += tick_elems
        inside = int(best[2])
        h_u = m.spacing_mm / UNIT_MM
        taut = False
        for _ in range(MAX_DRAWS):
            if self._carry < 1.0 or best[1] >= (1 << 30):
                break
            e, dist_u = int(best[1]), float(best[0])
            # into the bite by half an element, and at least the column of the flow left, up to the port
            step_u = max(dist_u - hold_u + 0.5 * h_u, min(self._carry * h_u, dist_u))
            self._launches.launch(K.draw_sponsor, 1, inputs=[self._best, wp.vec3(*port_u), step_u, st.pos],
                      outputs=[cm.sponsor_elems, cm.sponsor_targets, cm.sponsor_count], device=d)
            # a pull the gel refuses is tried at half and otherwise waits for the next tick (finer halvings cost
            # two more propagations each for a few µm; the suction pulls again every tick)
            res = cm.propagate(st, record_blocked=True, retries=DRAW_RETRIES)
            if res.refused_units > 0 and res.blocked_total_units > 0:
                taut = True
                pull = port - st.pos.numpy()[e] * UNIT_MM  # where the drawn element is (moved part way or not)
                ln = np.linalg.norm(pull)
                direction = pull / ln if ln > 0 else np.zeros(3)
                # the part of the suction's pull the gel refused, borne by the attachments that hold it
                taut_force = wp.vec3(*(direction * suction_force_mn(settings) * (1.0 - res.accepted)))
                break
            best = self._select(port_u, hold_u, reach, lo_b, span, count)
            now = int(best[2])
            self._carry -= max(now - inside, 0)
            inside = now
        # a blocked suction banks no flow, nor one the draws could not keep up with
        self._carry = min(self._carry, 1.0 if taut or best[1] >= (1 << 30) else tick_elems + 1.0)
        return in_port, taut, taut_force, bite

    def _traction(self, taut_force, port_u):
        """The gel's pull on each attachment, per region (totals and largest, mN), and the breaks it makes.

        A refused pull (``taut_force``, mN: the suction's pull the gel would not follow) is borne by the held
        attachments, shared as a point load at the port spreads over the surface it is anchored to: in Boussinesq's
        solution for an elastic half-space a point force F spreads over a plane at distance z from it as the
        stress ``3 F z³ / (2 pi D⁵)`` at distance D from the load (it integrates to F; Johnson, Contact Mechanics,
        1985, ch. 3), so the shares fall as D⁻⁵ (normalised to the refused pull; :func:`kernels.taut_share`): the
        nearest attachments bear most of a pull close to them, and a pull far from the retina spreads thin. (It was
        shared by the few chains that went taut first, however far: at 32³ 2 to 11 attachments, so a refused pull
        of 6.5 mN 6 mm from the base tore it.) The sum is a deterministic reduction (``wp.utils.array_sum``), so
        that a replay on the GPU breaks where the run did."""
        m, cm, st = self.model, self.chainmail, self.state
        na = len(m.attach_np)
        traction = dict.fromkeys(REGIONS, 0.0)
        peak = dict.fromkeys(REGIONS, 0.0)
        if na == 0:
            return traction, peak, []
        dim, serial, d = 1 if cm.serial else na, int(cm.serial), m.device
        taut = port_u is not None and any(float(v) != 0.0 for v in taut_force)
        if taut:
            port = wp.vec3(*(float(v) for v in port_u))
            self._launches.launch(K.taut_share, dim, inputs=[self._attach, st.pos, st.alive, cm.fixed, port,
                                                           0.5 * m.h_units, na, serial],
                                  outputs=[self._taut_weight], device=d)
            wp.utils.array_sum(self._taut_weight, out=self._taut_total, value_count=na)
        else:
            taut_force = wp.vec3(0.0, 0.0, 0.0)
        self._sums.zero_()
        self._launches.launch(K.traction, dim,
                  inputs=[self._attach, m.n, m.origin_units, m.h_units, UNIT_MM, st.pos, st.alive, cm.fixed,
                          m.modulus_pa, m.region, self._taut_weight, self._taut_total, taut_force, na, serial],
                  outputs=[self._force, self._sums], device=d)
        sums = self._sums.numpy()
        for i, r in enumerate(REGIONS):
            traction[r], peak[r] = float(sums[i]), float(sums[len(REGIONS) + i])
        breaks = []
        if peak["base"] > self.params.break_traction_mn:
            f = np.linalg.norm(self._force.numpy(), axis=1)
            idx = m.attach_np
            over = (f > self.params.break_traction_mn) & (m.region_np[idx] == REGION_CODE["base"]) & \
                ~self._broken[idx]
            if np.any(over):
                els = idx[over]
                centre = m.rest_mm_np[els].mean(axis=0)
                size = 2.0 * math.sqrt(len(els) * m.spacing_mm**2 / math.pi)
                breaks.append(RetinalBreak(tuple(float(v) for v in centre), size, float(f[over].max()), "base"))
                self._broken[els] = True
                fixed = cm.fixed.numpy()
                fixed[els] = 0
                cm.fixed.assign(fixed)
        return traction, peak, breaks

    # --- coupling ---

    def couple(self, membrane) -> int:
        """Carry ``membrane``'s nodes with the cortical gel they lie under (the nearest cortex element within 1.5
        spacings); returns how many. Gel still held to the retina does not move, so neither do its nodes until it is
        pulled free. A complete posterior vitreous detachment has lifted the cortex off the retina and what lies on
        it, so then no node is carried (the membrane stays on the retina, for the forceps; once a core vitrectomy in
        such an eye peeled 83 % of the membrane). Call once after both are in the world (:meth:`set_pvd` calls it
        again).

        Raises:
            ModelError: a membrane on another device.
        """
        m = self.model
        if membrane.device != m.device:
            raise ModelError(f"membrane on {membrane.device}, vitreous on {m.device}: must be one device")
        self._membrane = membrane
        q = membrane.state.particle_q.numpy().astype(float)
        alive = self.state.alive.numpy().astype(bool)
        ok = alive & m.cortex_np & (self.pvd != "complete")
        g = np.rint((q - m.origin_mm) / m.spacing_mm).astype(int)
        best_e = np.full(len(q), -1, np.int64)
        best_d = np.full(len(q), np.inf)
        pos = self.state.positions_mm()
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                for dk in (-1, 0, 1):
                    c = g + np.array([di, dj, dk])
                    valid = np.all((c >= 0) & (c < m.n), axis=1)
                    e = np.where(valid, (c[:, 0] * m.n + c[:, 1]) * m.n + c[:, 2], 0)
                    dist = np.linalg.norm(pos[e] - q, axis=1)
                    good = valid & ok[e] & (dist < 1.5 * m.spacing_mm) & (dist < best_d)
                    best_e[good], best_d[good] = e[good], dist[good]
        nodes = np.flatnonzero(best_e >= 0).astype(np.int32)
        d = m.device
        self._nodes = wp.array(nodes, dtype=wp.int32, device=d)
        self._node_elem = wp.array(best_e[nodes].astype(np.int32), dtype=wp.int32, device=d)
        self._last = wp.array(self.state.pos.numpy()[best_e[nodes]].reshape(-1, 3), dtype=wp.vec3i, device=d)
        self._freed_k.zero_()
        self._freed = 0
        return len(nodes)

    def coupled(self) -> tuple[np.ndarray, np.ndarray]:
        """(membrane node indices, their elements; -1: freed by a cut), host copies."""
        if self._nodes is None:
            return np.zeros(0, np.int32), np.zeros(0, np.int32)
        return self._nodes.numpy().copy(), self._node_elem.numpy().copy()

    # --- outputs ---

    def status(self) -> VitreousStatus:
        """What the last tick did (see :class:`VitreousStatus`)."""
        return self._status

    def view(self) -> VitreousView:
        """The elements still there now (copies from the device; see :class:`VitreousView`)."""
        m = self.model
        idx = np.flatnonzero(self.state.alive.numpy()).astype(np.int32)
        pos = (self.state.pos.numpy()[idx] * UNIT_MM).astype(np.float32)
        vit = self._vitrector()
        port = np.full(3, np.nan, np.float32)
        port_open = False
        if vit is not None:
            port[:] = np.asarray(vit.tip_mm, float) - vit.port_offset_mm * np.asarray(vit.axis, float)
            port_open = self._phase < open_share(self.vitrector.cut_rate_cpm, self.vitrector.duty_cycle)
        out = VitreousView(positions_mm=pos, rest_mm=m.rest_mm_np[idx].astype(np.float32), index=idx,
                           stained=self._stained[idx], fluidity=np.asarray(m.lattice.fluidity, np.float32)[idx],
                           cortex=m.cortex_np[idx], spacing_mm=m.spacing_mm, port_mm=port, port_open=bool(port_open))
        for a in (out.positions_mm, out.rest_mm, out.index, out.stained, out.fluidity, out.cortex, out.port_mm):
            a.setflags(write=False)
        return out


def _same_shafts(a: list, b: list) -> bool:
    return len(a) == len(b) and all(ra == rb and np.array_equal(pa, pb) and np.array_equal(qa, qb)
                                    for (pa, qa, ra), (pb, qb, rb) in zip(a, b, strict=True))


def make_vitreous(eye_radius_mm: float, params: VitreousParams | None = None, device="cpu",
                  serial: bool | None = None) -> Vitreous:
    """The vitreous of an eye of ``eye_radius_mm`` (mm) as a tissue to add to a world.

    Raises:
        ModelError: a setting out of range (named), a lattice beyond memory.
    """
    params = VitreousParams() if params is None else params
    return Vitreous(build_vitreous(eye_radius_mm, params, device), params, serial)
