"""Track a recorded LED stream and compare it with the truth it carries.

Reads an LED stream (default: the small recorded ``tests/data/dropout.mcap``, with reflections, a camera that drops
out and LEDs occluded in one camera), tracks it with :class:`tracking.tracker.Tracker`, and prints per LED the RMS
error against ``/truth/leds``, split into in-plane (rig x, y) and depth (rig z), and which cameras were used at a few
frames where the occlusions switch cameras.

    python examples/track_stream.py [STREAM.mcap] [--test]

``--test`` checks that every LED was tracked in every frame within 0.01 mm RMS (exit code 1 if not).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stream", nargs="?", type=Path, default=ROOT / "tests" / "data" / "dropout.mcap")
    ap.add_argument("--test", action="store_true", help="check the result, exit 1 if it is off")
    args = ap.parse_args(argv)

    from tracking.replay import read_frames, rig_from_stream
    from tracking.stream import ScanResult
    from tracking.tracker import Tracker

    result = ScanResult()
    rig = {}

    def cameras() -> int:
        rig["rig"] = rig_from_stream(result, args.stream, None)
        return len(rig["rig"].cameras)

    frames = list(read_frames(args.stream, result, cameras))
    tracker = Tracker(rig["rig"])
    tracked = tracker.track_many([(f.frame, f.t, f.spots) for f in frames])
    worst = 0.0
    for name in tracked[0].leds:
        errs = [out.leds[name] - f.truth[name] for f, out in zip(frames, tracked, strict=True)
                if out.leds[name] is not None]
        inplane = (sum(float(e[0] ** 2 + e[1] ** 2) for e in errs) / len(errs)) ** 0.5
        depth = (sum(float(e[2] ** 2) for e in errs) / len(errs)) ** 0.5
        worst = max(worst, inplane, depth)
        print(f"{name:10s} tracked in {len(errs)}/{len(frames)} frames, RMS in-plane {inplane:.4f} mm, "
              f"depth {depth:.4f} mm")
    for out in tracked[::15]:
        print(f"frame {out.frame:3d}: cameras used {out.views}")
    complete = all(out.leds[n] is not None for out in tracked for n in out.leds)
    if args.test and not (complete and worst < 0.01):
        print("FAILED: an LED was lost or the error is over 0.01 mm", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
