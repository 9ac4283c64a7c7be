"""ocusim.stages.vitreous.VitreousStage: the gel's ticks as the run's events, driven by the rig's vitrector and the
console's controls. The traction events are checked against the gel's own status tick by tick."""

from __future__ import annotations

import numpy as np

from biomech.vitreous import suction_force_mn
from ocusim.loop import Tick
from ocusim.stages.vitreous import TRACTION_EVENT_SHARE, VitreousStage
from ocusim.state import InstrumentPose, SimState
from tests.biomech.vitreous.conftest import on_sphere


def test_traction_events_are_real_pulls_named_where_they_pull(rig):
    """The vitrector at full vacuum, the cutter off, brought down onto the attached posterior cortex and held there,
    then at the vitreous base: every tick the gel is taut, the refused pull is at least the half of the port's pull
    that a pull the gel half follows leaves (its direction was lost once, and with it the force, while events still
    fired, named after the attachments' passive strain), and the attachments bear it: their pulls add up to at least
    it; each event's force is past a tenth of the break threshold; the first
    hold's events name the posterior retina, and the hold at the base gives one of its own although the gel never
    went slack between them."""
    r = rig.eye_radius_mm
    stage = VitreousStage(rig, {"enabled": True, "lattice": 20, "tick_hz": 1000.0, "pvd": "attached"})
    sim = SimState()
    sim.controls.set(0.0, "test", vacuum_mmhg=650.0, cut_rate_cpm=0.0)
    stage.open(sim)
    h = 2 * (r - 0.1) / 20
    posterior = on_sphere(180.0, 0.0, r - 0.1 - 1.6 * h) + [2.0, 0.0, 0.0]
    base = on_sphere(60.0, 90.0, r - 0.1 - 1.6 * h)
    down = np.array([0.0, 0.0, -1.0])
    # down onto the posterior cortex from 4 mm above it over 80 ms, held there, then at the base
    holds = [("posterior", posterior + [0.0, 0.0, 4.0 * max(0.0, 1.0 - k / 80)], down) for k in range(100)] + \
        [("base", base, base / np.linalg.norm(base))] * 60
    pull = suction_force_mn(stage.vitreous.vitrector)  # the console's 650 mmHg over the port
    weak, borne, taut, where = 0, [], 0, []
    for k, (name, tip, axis) in enumerate(holds):
        sim.instruments.poses["tool"] = InstrumentPose("tool", "vitrector", "vitrector", tip, axis, 4.0, 0.0)
        before = len(sim.events)
        stage.run(Tick(k, k * 1e-3, k, 1e-3), sim)
        st = stage.vitreous.status()
        taut += st.taut
        weak += st.taut and st.refused_pull_mn < 0.5 * pull - 1e-6
        if st.taut:
            borne.append(sum(st.traction_mn.values()) / st.refused_pull_mn)
        where += [(name, e) for e in sim.events.since(before) if e.kind == "traction"]
    assert taut > 20 and weak == 0, (taut, weak)
    assert min(borne) >= 0.99, sorted(borne)[:10]  # (float32 sums)
    threshold = TRACTION_EVENT_SHARE * stage.vitreous.params.break_traction_mn
    assert where and all(e.data["force_mn"] >= threshold for _, e in where)
    assert {e.data["region"] for name, e in where if name == "posterior"} == {"posterior"}
    assert "base" in {e.data["region"] for name, e in where if name == "base"}
