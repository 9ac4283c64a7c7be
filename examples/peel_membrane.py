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
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from mechanical.maneuvers import peel
    from mechanical.rig import default_rig
    from mechanical.twin import VirtualRig
    from ocusim.loop import Loop
    from ocusim.membrane_stage import MembraneStage
    from ocusim.vitrectomy import RigStage, SimState

    rig = default_rig()
    config = {"integrator": args.integrator}
    if args.test:
        config.update(radius_mm=2.0, spacing_mm=0.2)
    vrig = VirtualRig(rig, peel(rig.eye_radius_mm, seed=1))
    stage = MembraneStage(rig, config, device=args.device)
    loop = Loop(1000)
    loop.add(RigStage(vrig), 1000)
    loop.add(stage, 1000)
    sim = SimState()
    ticks = int(vrig.maneuver.duration_s * 1000)
    peak_grasp = 0.0
    for k in range(0, ticks, 200):
        loop.run(min(200, ticks - k), sim)
        t = sim.tissue
        f = float(np.linalg.norm(t["grasp_force_n"])) * 1e3
        peak_grasp = max(peak_grasp, f)
        if not args.test:
            print(f"t = {loop.t:4.1f} s  held {t['grasped_nodes']:3d} nodes  off the retina "
                  f"{100 * t['detached'].mean():5.1f} %  forceps {f:5.2f} mN  tip on retina "
                  f"{1e3 * t['contact_force_n']:5.2f} mN  torn springs {t['torn_springs']}")
    t = sim.tissue
    ok = bool(np.all(np.isfinite(t["vertices"])) and t["detached"].mean() > 0.01 and peak_grasp > 0.1)
    timing = {s.name: s.mean_ms for s in loop.timings()}
    print(f"membrane: {stage.model.particle_count} nodes, {args.integrator}, {timing['membrane']:.2f} ms a tick; "
          f"peak forceps force {peak_grasp:.2f} mN; {100 * t['detached'].mean():.1f} % off the retina; "
          f"{'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
