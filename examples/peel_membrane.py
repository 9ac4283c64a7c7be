"""Peel the epiretinal membrane: the scripted ``peel`` maneuver drives the forceps through the loop at 1 kHz.

The virtual rig's twin gives the instruments' poses (no cameras, so it runs fast); the membrane stage grasps the
membrane when the jaws close at 2.6 s and peels it off as the forceps pull 2.5 mm along the retina. Prints, every
0.2 s, the nodes held, the share of the membrane off the retina, the force on the forceps and the tip's force on the
retina.

    python examples/peel_membrane.py [--integrator implicit|euler] [--device cpu|cuda] [--test]

``--test`` runs a small membrane headless and checks that the peel happened (exit code 1 if not).
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--integrator", choices=("implicit", "euler"), default="implicit")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--test", action="store_true", help="a small membrane, checked, quiet")
    args = ap.parse_args(argv)

    import numpy as np

    from mechanical.maneuvers import peel
    from mechanical.rig import TROCARS, default_rig
    from mechanical.twin import VirtualRig
    from ocusim.loop import Loop
    from ocusim.stages.membrane import MembraneStage
    from ocusim.stages.twin import RigStage
    from ocusim.state import InstrumentPose, SimState

    class TwinInstruments:
        """The instruments straight from the twin's truth (an example's shortcut: a run takes them from tracking)."""

        name = "instruments"

        def open(self, sim):
            pass

        def run(self, tick, sim):
            state = sim.truth.rig
            T = state.T_rig_eye
            R, t = T[:3, :3], T[:3, 3]
            sim.instruments.T_rig_eye, sim.instruments.eye_tracked = T, True
            for trocar in TROCARS:
                ins = state.instruments[trocar]
                sim.instruments.poses[trocar] = InstrumentPose(trocar, ins.name, ins.kind, R.T @ (ins.tip_mm - t),
                                                               R.T @ ins.axis, 0.0, tick.t)

        def close(self):
            pass

    rig = default_rig()
    table = {"integrator": args.integrator}
    if args.test:
        table.update(radius_mm=2.0, spacing_mm=0.2)
    vrig = VirtualRig(rig, peel(rig.eye_radius_mm, seed=1))
    stage = MembraneStage(rig, table, "example", device=args.device)
    loop = Loop(1000)
    for s in (RigStage(vrig), TwinInstruments(), stage):
        loop.add(s, 1000)
    sim = SimState()
    for s in loop.stages:
        s.open(sim)
    ticks = int(vrig.maneuver.duration_s * 1000)
    peak_grasp = 0.0
    membrane = stage.membrane
    for k in range(0, ticks, 200):
        loop.run(min(200, ticks - k), sim)
        st, view = membrane.status(), membrane.view()
        f = float(np.linalg.norm(st.grasp_force_mn))
        peak_grasp = max(peak_grasp, f)
        if not args.test:
            print(f"t = {loop.t:4.1f} s  held {st.grasped_nodes:3d} nodes  off the retina "
                  f"{100 * view.detached.mean():5.1f} %  forceps {f:5.2f} mN  tip on retina "
                  f"{st.contact_force_mn.get('tool', 0.0):5.2f} mN  torn springs {st.torn_springs}")
    view = membrane.view()
    ok = bool(np.all(np.isfinite(view.vertices_mm)) and view.detached.mean() > 0.01 and peak_grasp > 0.1)
    timing = {s.name: s.mean_ms for s in loop.timings()}
    grasps = sim.events.count("grasp")
    print(f"membrane: {len(view.vertices_mm)} nodes, {args.integrator}, {timing['membrane']:.2f} ms a tick; "
          f"peak forceps force {peak_grasp:.2f} mN; {100 * view.detached.mean():.1f} % off the retina; "
          f"{grasps} grasp event(s); {'ok' if ok and grasps else 'FAILED'}")
    return 0 if ok and grasps else 1


if __name__ == "__main__":
    sys.exit(main())
