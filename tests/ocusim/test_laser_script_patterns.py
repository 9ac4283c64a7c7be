"""The scripted barrage's patterns land where they are aimed: every spot of a 3x3 (or 2x2) pattern through the view the
pattern was aimed through, in the panretinal target, clear of the fovea, the disc and the vessels; a place where the
whole pattern does not land takes none. ``ocusim demo --mode photocoagulation`` on an exercise whose target lies where
a mirror's pattern straddles the central lens (polar 22-36 degrees: some of its spots went through the central lens,
9 mm away, onto the disc) burns nothing forbidden."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.reader import make_reader

from ocusim.cli import main

ROOT = Path(__file__).resolve().parents[2]

# a panretinal target between the central lens's reach and the mirrors' (a reviewer's exercise)
GAP_EXERCISE = """name = "gap2"
duration_s = 6.0
[[targets]]
name = "prp"
kind = "panretinal"
polar_deg = [22.0, 36.0]
azimuth_deg = [-20.0, 20.0]
"""


def _events(stream) -> list[dict]:
    with open(stream, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/events"])]


def test_the_demo_s_patterns_land_through_their_view_in_the_target(tmp_path, capsys):
    exercise = tmp_path / "gap2.toml"
    exercise.write_text(GAP_EXERCISE)
    out = tmp_path / "d"
    capsys.readouterr()
    assert main(["demo", "--mode", "photocoagulation", "--exercise", str(exercise), "--no-render", "--out", str(out),
                 "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    score = summary["score"]
    assert score["forbidden"] == {"fovea": 0, "disc": 0, "vessel": 0}, score
    events = _events(out / "stream.mcap")
    patterns = {e["data"]["pattern"]: e["data"] for e in events if e["kind"] == "laser_pattern"}
    spots = [e["data"] for e in events if e["kind"] == "laser_shot" and e["data"]["pattern"] is not None]
    assert patterns and spots, events
    for s in spots:
        # each spot through the view its pattern says, on the target: none through the central lens of a mirror's
        assert s["view"] == patterns[s["pattern"]]["view"] and s["zone"] == "target", (s, patterns[s["pattern"]])
    assert sum(p["shots"] for p in patterns.values()) == len(spots)


def test_every_scripted_pattern_lands_where_it_is_aimed_on_the_shipped_and_a_gap_exercise(tmp_path):
    """The script's own patterns traced with the eye at rest (the plan): on the curriculum's panretinal exercise (whose
    3x3 patterns put spots outside the target before) and on the gap exercise, every spot lands through its pattern's
    view, in the target."""
    import numpy as np

    from biomech.laser import pattern_offsets_mm
    from mechanical.rig import default_rig
    from mechanical.slitlamp import laser_beam
    from mechanical.three_mirror import EyeFront, LensGeometry, LensPose
    from ocusim.laser_exercise import Zones, load_exercise
    from ocusim.laser_script import scripted_barrage
    from ocusim.stages.laser import TexelStore
    from render.eye import retina_texture
    from render.retina import RetinaLayer

    gap = tmp_path / "gap2.toml"
    gap.write_text(GAP_EXERCISE)
    rig = default_rig()
    center, radius = np.asarray(rig.eye_center_mm, float), float(rig.eye_radius_mm)
    texels = RetinaLayer(TexelStore(retina_texture(1024)), center).texture.source[..., :3].copy()
    for path in (ROOT / "training/exercises/laser/panretinal.toml", gap):
        exercise = load_exercise(path, radius, center)
        zones = Zones(exercise, texels, radius, center)
        geometry = LensGeometry(EyeFront.for_radius(radius), center)
        script = scripted_barrage(exercise, geometry, zones)
        fired = [k.settings for a, k in zip(script.keyframes, script.keyframes[1:], strict=False)
                 if k.settings.fire and not a.settings.fire and k.settings.pattern]
        assert fired, path
        for s in fired:
            geometry.pose = LensPose(s.lens_latitude_rad, s.lens_longitude_rad, s.lens_spin_rad)
            b = laser_beam(s)
            view = geometry.trace(b.origin_mm, b.direction).view
            assert view != "none"
            for off in pattern_offsets_mm(s.pattern_rows, s.pattern_cols, s.pattern_spacing, s.laser_spot_um):
                b = laser_beam(s, off)
                tr = geometry.trace(b.origin_mm, b.direction)
                assert tr.view == view and tr.retina_mm is not None, (path, s, off, tr.view)
                assert zones.zone(tr.retina_mm) == "target", (path, off, zones.zone(tr.retina_mm))
