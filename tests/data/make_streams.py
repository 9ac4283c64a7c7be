"""Write the small recorded streams of tests/data and their expected replay outputs.

Run ``python tests/data/make_streams.py`` to regenerate them after a deliberate change of the tracker's output; the
replay regression tests compare against the committed files, and against the truth the streams carry.

- ``peel_short.mcap``: 0.4 s of the peel maneuver, all cameras, default noise.
- ``dropout.mcap``: 0.4 s with spurious spots (reflections), camera 1 sending nothing for frames 30-49, camera 2
  losing ``tool_tip`` for frames 60-79 and camera 0 losing ``eye_a`` for frames 70-89, and two out-of-image
  centroids in camera 0 at frame 5.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent.parent))

from mechanical.maneuvers import load_maneuver  # noqa: E402
from mechanical.rig import default_rig  # noqa: E402
from mechanical.twin import VirtualRig  # noqa: E402
from mechanical.virtual_cameras import SensorSpec, VirtualCameras  # noqa: E402
from tracking.replay import replay  # noqa: E402
from tracking.stream import StreamWriter  # noqa: E402

FRAMES = 100


def write(path: Path, seed: int, sensor: SensorSpec, damage) -> None:
    rig = default_rig()
    vrig = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=seed))
    cams = VirtualCameras(rig, sensor, seed=seed)
    with StreamWriter(path, rig.to_toml(), rig.camera_model_texts(), {"command": "tests/data/make_streams.py"}) as w:
        for k in range(FRAMES):
            if k:
                for _ in range(4):
                    vrig.step(1e-3)
            t = k / 250.0
            frames = cams.observe(vrig.state, k, t)
            visible = {n: [] for n in vrig.state.leds}
            for f in frames:
                spots = damage(k, f)
                if spots is None:
                    continue
                w.spots(f.camera, k, t, spots)
                for n in visible:
                    if f.reason[n] == "visible" and n in [f.truth_labels[j] for j in range(len(f.spots))]:
                        visible[n].append(f.camera)
            w.truth(k, t, vrig.state.leds, visible)


def no_damage(k, f):
    return f.spots


def dropout_damage(k, f):
    if f.camera == 1 and 30 <= k < 50:
        return None
    keep = [j for j, lab in enumerate(f.truth_labels)
            if not (f.camera == 2 and lab == "tool_tip" and 60 <= k < 80)
            and not (f.camera == 0 and lab == "eye_a" and 70 <= k < 90)]
    spots = f.spots[keep].copy()
    if f.camera == 0 and k == 5:
        spots = np.vstack([spots, [5000.0, 12.0, 100.0, 4.0], [-40.0, 300.0, 100.0, 4.0]])
    return spots


def main() -> None:
    write(HERE / "peel_short.mcap", 1, SensorSpec(), no_damage)
    write(HERE / "dropout.mcap", 2, SensorSpec(spurious_per_frame=1.5), dropout_damage)
    for name in ("peel_short", "dropout"):
        result = replay(HERE / f"{name}.mcap", HERE / f"{name}.expected.jsonl")
        print(name, result.frames, result.truth["all_tracked_share"])


if __name__ == "__main__":
    main()
