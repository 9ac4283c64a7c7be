"""Tracking at webcam rates and fast moves (issue 12): the brisk maneuver at 30, 60 and 250 Hz with occlusion episodes
and reflections, scored against the twin's truth and a maximum-likelihood triangulation of the same observations;
images that cross; an LED hidden from one camera for 40 exposures; the global assignment against brute force."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest

from mechanical.maneuvers import brisk
from ocusim.bench.fast_moves import MISLABEL_MM, evaluate, ml_reference, simulate, speeds
from tracking.correspond import assign


@functools.cache
def _simulated(hz: float, seconds: float, seed: int) -> tuple:
    """The default rig's brisk exposures, simulated once a module run (the tests only read them)."""
    from mechanical.rig import default_rig

    return tuple(simulate(default_rig(), hz, seconds, seed=seed))


@functools.cache
def _reference(hz: float, seconds: float, seed: int) -> np.ndarray:
    """The maximum-likelihood points of :func:`_simulated`'s observations, computed once for the live and the batched
    test of a stream."""
    from mechanical.rig import default_rig

    return ml_reference(default_rig(), list(_simulated(hz, seconds, seed)))


def test_the_brisk_maneuver_is_brisk(rig):
    """The data is hard: at 30 Hz the tips move up to 3 mm between exposures and the equator LEDs about 1 mm."""
    ex = simulate(rig, 30, 6.0, seed=4, spurious=0.0, episodes_per_s=0.0)
    s = speeds(ex)
    assert min(s["light_tip"]["max_mm"], s["tool_tip"]["max_mm"]) > 2.5
    assert max(s["eye_a"]["max_mm"], s["eye_b"]["max_mm"]) > 0.8
    assert brisk(rig.eye_radius_mm, seed=4).duration_s >= 6.0


def _crossings(rig, exposures, px: float = 15.0) -> list[int]:
    """Frames where the two tips' true images lie within ``px`` of each other in some camera."""
    from tracking.triangulate import Triangulator

    tri = Triangulator([c.model for c in rig.cameras])
    out = []
    for e in exposures:
        q = tri.project(np.array([e.truth["light_tip"], e.truth["tool_tip"]]))
        if np.nanmin(np.linalg.norm(q[0] - q[1], axis=1)) < px:
            out.append(e.frame)
    return out


@pytest.mark.parametrize(("hz", "seed", "share"), [(30, 4, 0.995), (30, 7, 0.995), (60, 5, 0.999), (60, 9, 0.999)])
@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_webcam_rates_hold_on(rig, hz, seed, share, batched):
    """Tips up to 3 mm between exposures, per-camera occlusion episodes of up to 40 exposures, a reflection per camera
    and exposure: no LED given a wrong spot, the error that of maximum-likelihood triangulation, and nearly every
    observation that two cameras saw tracked (the few withheld are those the tracker calls doubtful: at 30 Hz the tips
    pass each other within a frame's move more often, and where the motion cannot tell them apart they are withheld,
    not guessed)."""
    ex = list(_simulated(hz, 6.0, seed))
    r = evaluate(rig, ex, batched=batched, reference=_reference(hz, 6.0, seed))
    assert r["mislabels"] == 0, r["worst_error_mm"]
    assert r["worst_error_mm"] < MISLABEL_MM
    assert r["ratio"] < 1.10
    assert r["tracked_share"] >= share, r["missed"]


def test_tips_whose_images_cross_keep_their_labels(rig):
    """Frames where the two tips' images come within 15 px in some camera (they pass each other): each tip tracked
    there is at its own place."""
    ex = list(_simulated(30, 6.0, 4))
    frames = _crossings(rig, ex)
    assert len(frames) >= 3
    for batched in (False, True):
        tracked = evaluate(rig, ex, batched=batched, reference=False)["tracked"]
        held = 0
        for f in frames:
            for name in ("light_tip", "tool_tip"):
                p = tracked[f].leds[name]
                if p is not None:
                    held += 1
                    assert np.linalg.norm(p - ex[f].truth[name]) < 0.05, (f, name)
        assert held >= len(frames)


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_an_equator_led_one_camera_sees_lies_at_its_partners_angle(rig, batched):
    """A camera's ray meets the eye sphere twice; where the other equator LED is triangulated, the root taken is the
    one at the rig's angle from it, and a spot at neither is no equator LED. Seed 15 at 60 Hz (not one the tracker
    was tuned on) has an exposure where only one camera sees eye_b and the root nearer its last position is the
    wrong one, 9.8 mm off: taken, it was followed for 19 exposures. Now no equator LED is ever off its truth."""
    ex = list(_simulated(60, 6.0, 15))
    tracked = evaluate(rig, ex, batched=batched, reference=False)["tracked"]
    single = 0
    for e, tr in zip(ex, tracked, strict=True):
        for name in ("eye_a", "eye_b"):
            p = tr.leds[name]
            if p is not None:
                assert np.linalg.norm(p - e.truth[name]) < MISLABEL_MM, (e.frame, name, tr.method[name])
                single += tr.method[name] == "sphere"
    assert single >= 20  # the case is there: equator LEDs placed from one camera


def test_tips_that_meet_head_on_and_stop_keep_their_labels(rig):
    """Seed 12 at 30 Hz (held out from the tuning): the tips rush at each other (1.0 and 0.7 mm an exposure), stop
    1.3 mm apart and stay there for four exposures. Constant velocity carries each prediction past the other tip, so
    the motion favours exchanged labels (which were then kept for 44 exposures); the shafts decide: the true ones,
    trocar to tip, pass 1.3 mm apart, the exchanged ones cross within 0.6 mm."""
    ex = list(_simulated(30, 6.0, 12))
    met = [e.frame for e in ex if np.linalg.norm(e.truth["light_tip"] - e.truth["tool_tip"]) < 1.5]
    assert len(met) >= 4
    for batched in (False, True):
        tracked = evaluate(rig, ex, batched=batched, reference=False)["tracked"]
        held = 0
        for f in range(met[0] - 3, met[-1] + 10):
            for name in ("light_tip", "tool_tip"):
                p = tracked[f].leds[name]
                if p is not None:
                    held += 1
                    assert np.linalg.norm(p - ex[f].truth[name]) < MISLABEL_MM, (batched, f, name)
        assert held >= len(met) + 20


def _true_shafts(rig, e, exchanged: bool = False) -> float:
    """The distance between the two shafts (trocar to tip) in exposure ``e``, from the twin's truth; ``exchanged``: the
    shafts the exchanged labels would give."""
    from mechanical.occlusion import segment_distance
    from tracking.correspond import trocar_positions
    from tracking.poses import eye_rotation

    R = eye_rotation({n: e.truth[n] for n in ("eye_a", "eye_b")}, rig.leds, rig.eye_center_mm, None)
    troc = trocar_positions(rig, R)
    a, b = ("tool_tip", "light_tip") if exchanged else ("light_tip", "tool_tip")
    return segment_distance(troc["light"], e.truth[a], troc["tool"], e.truth[b])


def _exchange_tips(tracker) -> None:
    """Exchange everything the tracker remembers of the two tips: a label swap, as if it had been made."""
    a, b = "light_tip", "tool_tip"
    for d in (tracker._last, tracker._vel, tracker._prev_fix, tracker._misses, tracker._anchor_t, tracker._ray_camera):
        va, vb = d.get(a), d.get(b)
        for name, v in ((a, vb), (b, va)):
            if v is None:
                d.pop(name, None)
            else:
                d[name] = v
    ia, ib = tracker.names.index(a), tracker.names.index(b)
    tracker._flux[[ia, ib]] = tracker._flux[[ib, ia]]
    tracker._expected[[ia, ib]] = tracker._expected[[ib, ia]]


def test_a_label_swap_is_undone_where_the_shafts_would_pass_through_each_other(rig):
    """Two shafts cannot pass through each other. In the twin's truth they never come within their radii of each other
    (0.32 + 0.32 mm), while the shafts the exchanged labels would give (the quadrilateral's diagonals) do so in a fifth
    of the exposures or more. A swap made by the tracker (its memory of the two tips exchanged mid-stream) is undone
    within a few exposures; before this rule the motion model followed the exchanged labels for 12 to 92 exposures."""
    from tracking.tracker import Tracker

    ex = list(_simulated(30, 6.0, 4))
    contact = sum(rig.instruments[rig.mount[t]].radius_mm for t in ("light", "tool"))
    assert min(_true_shafts(rig, e) for e in ex) > contact
    assert np.mean([_true_shafts(rig, e, exchanged=True) < contact for e in ex]) > 0.15
    for start in (20, 60, 100, 140):
        tracker = Tracker(rig)
        wrong = []
        for e in ex:
            if e.frame == start:
                _exchange_tips(tracker)
            tr = tracker.track(e.frame, e.t, e.spots)
            if e.frame >= start and any(tr.leds[n] is not None and np.linalg.norm(tr.leds[n] - e.truth[n]) > MISLABEL_MM
                                        for n in ("light_tip", "tool_tip")):
                wrong.append(e.frame)
        assert not wrong or wrong == list(range(start, wrong[-1] + 1)), (start, wrong)
        assert len(wrong) <= 5, (start, wrong)


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_reflection_on_a_lone_tips_epipolar_line_is_not_taken_for_it(rig, batched):
    """Seed 5 at 30 Hz: the tool tip seen by one camera only for a quarter of a second, and in another camera a
    reflection that lies on that tip's epipolar line (the pair triangulates inside the eye within a pixel): both
    would look alike to the geometry, and the pair was taken for the tip, 7 mm off. The reflection's flux is not what
    that camera last saw of the tip (7,091 against about 20,000 counts): now never taken."""
    from tracking.triangulate import Triangulator

    ex = list(_simulated(30, 6.0, 5))
    tri = Triangulator([c.model for c in rig.cameras])
    cases = 0
    for e in ex:
        for name in ("light_tip", "tool_tip"):
            seen = [c for c in range(3) if name in e.labels[c]]
            if len(seen) != 1:
                continue
            a = seen[0]
            u = e.spots[a][e.labels[a].index(name), :2]
            for b in set(range(3)) - {a}:
                for j, lab in enumerate(e.labels[b]):
                    if lab != "spurious":
                        continue
                    q = np.full((1, 3, 2), np.nan)
                    q[0, a], q[0, b] = u, e.spots[b][j, :2]
                    t = tri.triangulate(q, refine=True)
                    p = t.p_mm[0]
                    if np.isfinite(p[0]) and t.residual_px[0] < 1.0 and \
                            np.linalg.norm(p - rig.eye_center_mm) < rig.eye_radius_mm:
                        cases += 1
    assert cases >= 1
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert r["mislabels"] == 0, r["worst_error_mm"]
    assert r["tracked_share"] >= 0.99, r["missed"]


def test_250hz_loses_nothing(rig):
    ex = simulate(rig, 250, 3.0, seed=4)
    reference = ml_reference(rig, ex)
    for batched in (False, True):
        r = evaluate(rig, ex, batched=batched, reference=reference)
        assert r["mislabels"] == 0 and r["tracked_share"] >= 0.999 and r["ratio"] < 1.05, (batched, r["missed"])
    with pytest.raises(ValueError, match="ml_reference of other exposures"):  # a reference of another stream
        evaluate(rig, ex[:-1], batched=True, reference=reference)


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_lost_in_one_camera_for_40_exposures_is_taken_up_at_once(rig, batched):
    """An equator LED hidden from one camera for 40 exposures is used by that camera again in the first exposure
    where it reappears."""
    ex = simulate(rig, 60, 2.0, seed=6, spurious=0.0, episodes_per_s=0.0)
    name, cam, start, stop = "eye_a", None, 30, 70
    for c in range(3):
        if all(name in e.labels[c] for e in ex[start:stop + 5]):
            cam = c
            break
    assert cam is not None
    for e in ex[start:stop]:
        k = e.labels[cam].index(name)
        e.spots[cam] = np.delete(e.spots[cam], k, axis=0)
        e.labels[cam] = e.labels[cam][:k] + e.labels[cam][k + 1:]
    r = evaluate(rig, ex, batched=batched, reference=False)
    tracked = r["tracked"]
    assert all(cam not in tracked[f].views[name] for f in range(start, stop))
    assert all(tracked[f].leds[name] is not None for f in range(start, stop + 5))
    assert cam in tracked[stop].views[name]


def _brute(expected, gates, spots):
    """The best assignment by enumeration: most pairs within their gates, then the least total d²/gate²."""
    L, N = len(expected), len(spots)
    best = None
    for perm in itertools.product([-1, *range(N)], repeat=L):
        used = [j for j in perm if j >= 0]
        if len(used) != len(set(used)):
            continue
        cost, ok = 0.0, True
        for i, j in enumerate(perm):
            if j < 0:
                cost += 1.0
                continue
            d2 = float(np.sum((expected[i] - spots[j, :2]) ** 2)) / gates[i] ** 2
            if not np.isfinite(d2) or d2 > 1.0:
                ok = False
                break
            cost += d2
        if ok and (best is None or cost < best[0] - 1e-12):
            best = (cost, perm)
    return best


def test_global_assignment_is_the_best_one_and_greedy_is_not():
    # Two LEDs moving right, their images crossing: nearest-first gives B the spot A reached.
    expected = np.array([[100.0, 100.0], [105.0, 100.0]])
    spots = np.array([[104.0, 100.0, 1, 1], [111.0, 100.0, 1, 1]])
    gates = np.array([12.0, 12.0])
    got = assign(expected, gates, spots)
    assert got.tolist() == [0, 1]
    from tracking.correspond import associate

    assert associate(expected, spots, 12.0).tolist() == [1, 0]  # what the greedy association did
    rng = np.random.default_rng(3)
    for _ in range(300):
        L, N = int(rng.integers(1, 5)), int(rng.integers(0, 6))
        expected = rng.uniform(0, 60, (L, 2))
        expected[rng.uniform(size=L) < 0.15] = np.nan
        spots = np.column_stack([rng.uniform(0, 60, (N, 2)), np.ones((N, 2))])
        gates = rng.uniform(5, 30, L)
        got = assign(expected, gates, spots)
        best = _brute(expected, gates, spots)
        cost = sum(1.0 if j < 0 else float(np.sum((expected[i] - spots[j, :2]) ** 2)) / gates[i] ** 2
                   for i, j in enumerate(got))
        assert cost == pytest.approx(best[0], abs=1e-9)
        used = [j for j in got if j >= 0]
        assert len(used) == len(set(used))


def _wrong(rig, ex, frames, names=("light_tip", "tool_tip"), batched=False,
           tracked=None) -> list[tuple[int, str, float]]:
    """The tips reported more than MISLABEL_MM from the truth in ``frames`` (``tracked``: ``ex`` as a test already
    tracked it, else tracked here)."""
    if tracked is None:
        tracked = evaluate(rig, ex, batched=batched, reference=False)["tracked"]
    out = []
    for f in frames:
        for n in names:
            p = tracked[f].leds[n]
            if p is not None and np.linalg.norm(p - ex[f].truth[n]) > MISLABEL_MM:
                out.append((f, n, round(float(np.linalg.norm(p - ex[f].truth[n])), 2)))
    return out


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_tip_held_on_a_ray_does_not_take_the_other_tips_spot_from_it(rig, batched):
    """Seed 13 at 30 Hz, exposure 111: the tool tip seen by one camera only for 0.6 s (its depth along that camera's
    ray unknown, its gate the widest), the light tip turning faster than its gate allows in both of its cameras. The
    tool tip's wide gate took the light tip's spot in camera 2, which pairs with the tool's own spot in camera 1 (it
    lies on that ray's epipolar line): the tool tip was reported 7.6 mm off. The light tip, fixed a frame ago, has
    the better claim: it looks again three gates out, and keeps the spots if its fix then fits its prediction."""
    ex = list(_simulated(30, 6.0, 13))
    e = ex[111]
    assert [c for c in range(3) if "tool_tip" in e.labels[c]] == [1]
    assert [c for c in range(3) if "light_tip" in e.labels[c]] == [1, 2]
    tracked = evaluate(rig, ex, batched=batched, reference=False)["tracked"]
    assert _wrong(rig, ex, range(len(ex)), tracked=tracked) == []
    assert np.linalg.norm(tracked[111].leds["light_tip"] - e.truth["light_tip"]) < 0.05


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_reflection_in_a_ray_held_tips_wide_gate_is_withheld(rig, batched):
    """Seed 14 at 60 Hz, exposure 143: the light tip seen by camera 2 alone for 0.1 s; in camera 0 a reflection with a
    tip's flux (18,542 counts against the 20,000 camera 0 last saw) on that ray's epipolar line, inside the tip's wide
    gate. Neither the geometry nor the brightness can tell it from the tip coming back: it was reported 2.8 mm off. A
    tip held on a ray that two cameras fix again is withheld (doubtful) until the next exposure finds it again."""
    ex = list(_simulated(60, 6.0, 14))
    e = ex[143]
    assert [c for c in range(3) if "light_tip" in e.labels[c]] == [2]
    assert "spurious" in e.labels[0]
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert _wrong(rig, ex, range(len(ex)), tracked=r["tracked"]) == []
    assert r["tracked"][143].leds["light_tip"] is None
    assert r["tracked_share"] >= 0.998, r["missed"]


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_tips_side_by_side_with_one_lost_are_withheld_not_guessed(rig, batched):
    """Seed 21 at 60 Hz, exposure 287: the tips 0.6 mm apart, each turning where the other's prediction goes; the light
    tip's spots went to the tool tip's gate in two cameras and nothing else fixed it. The one fix fits both
    predictions within three sigmas: it was given to the tool tip, 0.71 mm off; then withheld as doubtful. Now the
    camera that sees the tips apart tells them (camera 2: the tool tip's fix from cameras 0 and 1 left its own spot
    there out, where the light tip's meets those rays, :meth:`Tracker._exchange_at_outlier`): the tool tip is fixed
    from its own spots, and the light tip, whose fix the motion cannot tell from the tool tip's, is doubtful."""
    ex = list(_simulated(60, 6.0, 21))
    e = ex[287]
    assert np.linalg.norm(e.truth["light_tip"] - e.truth["tool_tip"]) < 1.0
    assert [c for c in range(3) if "tool_tip" in e.labels[c]] == [0, 2]
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert _wrong(rig, ex, range(len(ex)), tracked=r["tracked"]) == []
    assert r["tracked"][287].views["tool_tip"] == [0, 2] and _near_truth(r, ex, 287, "tool_tip")
    assert r["tracked"][287].leds["light_tip"] is None and "light_tip" in r["tracked"][287].doubtful
    assert r["tracked_share"] >= 0.999, r["missed"]


def test_an_equator_led_lost_for_long_is_found_again_through_its_partner(rig):
    """Seed 17 at 60 Hz: eye_a hidden long enough that its own prediction lapsed (PREDICT_S). One equator LED alone
    cannot be named by the geometry, and it stayed lost for 160 exposures that two cameras saw it in. The eye is rigid:
    the partner's prediction and the eye's last rotation put it where it is, and it is taken up again at once."""
    ex = list(_simulated(60, 6.0, 17))
    for batched in (False, True):
        r = evaluate(rig, ex, batched=batched, reference=False)
        lost = [f for f, n in r["missed"] if n == "eye_a"]
        assert len(lost) <= 2, lost
        assert r["mislabels"] == 0


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_ray_held_tip_whose_two_rays_meet_as_its_own_is_taken_up_at_once(rig, batched):
    """Seed 14 at 60 Hz: the light tip is held on camera 2's ray twice. At exposure 143 the second camera's spot is the
    reflection of the test above: its rays miss each other hundreds of times worse than the tip's own fixes' do, and it
    stays withheld. At exposure 166 the tip comes back in camera 0 and the two rays meet within the tip's noise: it is
    reported in that exposure (it used to be held back one exposure, as every ray-held tip fixed from two cameras)."""
    ex = list(_simulated(60, 6.0, 14))
    e = ex[166]
    assert [c for c in range(3) if "light_tip" in e.labels[c]] == [0, 2]
    assert [c for c in range(3) if "light_tip" in ex[165].labels[c]] == [2]
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert r["tracked"][143].leds["light_tip"] is None
    p = r["tracked"][166].leds["light_tip"]
    assert p is not None and np.linalg.norm(p - e.truth["light_tip"]) < 0.01
    assert r["tracked"][166].views["light_tip"] == [0, 2]


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_lone_fix_seen_by_the_cameras_that_saw_its_tip_is_kept(rig, batched):
    """Seed 22 at 30 Hz, exposure 16: the light tip jumps 3 mm (3.4 sigmas of its prediction) and out of its gates; the
    tool tip, lost, has a prediction as wide as the eye. The light tip's fix from all three cameras fits both, and was
    withheld for seven exposures. The three cameras that see it saw the light tip a frame ago and had not seen the tool
    tip: labelled the tool's, the one would have vanished from every camera as the other appeared in three."""
    ex = list(_simulated(30, 6.0, 22))
    e = ex[16]
    assert np.linalg.norm(e.truth["light_tip"] - ex[15].truth["light_tip"]) > 2.5
    assert [c for c in range(3) if "tool_tip" in ex[15].labels[c]] == [0]
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert r["mislabels"] == 0
    for f in range(16, 23):
        p = r["tracked"][f].leds["light_tip"]
        assert p is not None and np.linalg.norm(p - ex[f].truth["light_tip"]) < 0.01, f


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_two_tips_on_one_line_of_sight_give_the_spot_to_the_nearer(rig, batched):
    """Seed 6 at 30 Hz, exposure 23: in camera 1 the tool tip is hidden behind the light tip, its projection within
    the 2-px residual of the light tip's spot. The tool tip's gate took that spot (the light tip had turned out of its
    own) and its fix was 0.05 mm off, 10 times the error of maximum likelihood on what the cameras saw. The spot lies on
    both tips' lines of sight: it is the nearer one's, which hides the other."""
    ex = list(_simulated(30, 6.0, 6))
    e = ex[23]
    assert [c for c in range(3) if "tool_tip" in e.labels[c]] == [0, 2]
    r = evaluate(rig, ex, batched=batched, reference=_reference(30, 6.0, 6))
    tr = r["tracked"][23]
    assert tr.views["tool_tip"] == [0, 2] and tr.views["light_tip"] == [0, 1, 2]
    for name in ("light_tip", "tool_tip"):
        assert np.linalg.norm(tr.leds[name] - e.truth[name]) < 0.005
    assert r["ratio"] < 1.01


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_withheld_fix_and_a_ray_are_what_was_seen_last(rig, batched):
    """Seed 29 at 30 Hz, exposures 80-85: both tips seen by camera 1 alone for a while, then a fix from two cameras
    that fits both tips' predictions. The cameras that saw a tip last are those of its last reported fix, or of the ray
    that held it since; a withheld fix's are nobody's. Taken from a fix four exposures old, or from a withheld one, the
    fix went to the tool tip, 1.4-1.8 mm off: it is withheld instead."""
    ex = list(_simulated(30, 6.0, 29))
    assert [c for c in range(3) if "tool_tip" in ex[80].labels[c]] == [1]
    assert [c for c in range(3) if "light_tip" in ex[80].labels[c]] == [1]
    assert _wrong(rig, ex, range(len(ex)), batched=batched) == []


def _near_truth(r, ex, f: int, name: str, mm: float = 0.01) -> bool:
    p = r["tracked"][f].leds[name]
    return p is not None and float(np.linalg.norm(p - ex[f].truth[name])) < mm


def _left_out_cleanly(rig, stream: tuple[float, int], f: int, name: str, views: list[int], batched: bool) -> None:
    """The stream (``_simulated(hz, 6.0, seed)``) tracked with no mislabel, LED ``name`` at exposure ``f`` fixed from
    ``views`` alone within 5 um, and the stream's RMS error within 5 % of maximum likelihood's: a spot that is not the
    LED's left out."""
    ex = list(_simulated(stream[0], 6.0, stream[1]))
    r = evaluate(rig, ex, batched=batched, reference=_reference(stream[0], 6.0, stream[1]))
    assert r["mislabels"] == 0
    assert r["tracked"][f].views[name] == views and _near_truth(r, ex, f, name, 0.005)
    assert r["ratio"] < 1.05


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_spot_another_fix_left_out_is_free_for_acquisition(rig, batched):
    """Seed 12 at 30 Hz, exposure 177: camera 2 sees only the tool tip, and the light tip's gate there took its spot;
    the light tip's fix (cameras 0 and 1) left it out as an outlier, but it stayed the light tip's, so acquisition
    could not pair the tool tip's spots of cameras 0 and 2 and the tool tip, seen by two cameras, was lost."""
    ex = list(_simulated(30, 6.0, 12))
    e = ex[177]
    assert [c for c in range(3) if "tool_tip" in e.labels[c]] == [0, 2]
    assert e.labels[2] == ["tool_tip"]
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert r["mislabels"] == 0
    assert r["tracked"][177].views["tool_tip"] == [0, 2] and _near_truth(r, ex, 177, "tool_tip")
    assert _near_truth(r, ex, 177, "light_tip")


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_an_led_whose_pair_an_acquired_one_took_is_acquired_again(rig, batched):
    """Seed 21 at 60 Hz, exposure 292: the tips 0.96 mm apart, seen by all three cameras, their spots 4-30 px apart.
    Acquisition paired each tip's spot of one camera with the other's of another (their rays meet by chance within
    0.01 px); the light tip's pair then took its own spots at its projection, breaking the tool tip's pair, whose own
    three spots were left free: a second round of acquisition in the same exposure finds it."""
    ex = list(_simulated(60, 6.0, 21))
    e = ex[292]
    assert np.linalg.norm(e.truth["light_tip"] - e.truth["tool_tip"]) < 1.0
    assert all("tool_tip" in e.labels[c] and "light_tip" in e.labels[c] for c in range(3))
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert r["mislabels"] == 0
    for name in ("light_tip", "tool_tip"):
        assert r["tracked"][292].views[name] == [0, 1, 2] and _near_truth(r, ex, 292, name), name


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_reflection_in_the_gate_of_a_camera_that_saw_the_led_is_not_it(rig, batched):
    """Seed 32 at 60 Hz, exposure 167: an occlusion episode hides the light tip from camera 1, which saw it a frame
    ago; a reflection of a third of its flux lies in its gate there. Only cameras taking an LED up again used to check
    a spot's flux, so the reflection went into the fix (0.06 mm off, the stream's RMS error 2.5 times maximum
    likelihood's): every camera's spot must have the LED's flux."""
    ex = list(_simulated(60, 6.0, 32))
    e = ex[167]
    assert "light_tip" in e.hidden[1] and "light_tip" in ex[166].labels[1]
    reflections = [s[2] for lab, s in zip(e.labels[1], e.spots[1], strict=True) if lab == "spurious"]
    assert len(reflections) == 1
    assert reflections[0] < 0.5 * ex[166].spots[1][ex[166].labels[1].index("light_tip"), 2]
    _left_out_cleanly(rig, (60, 32), 167, "light_tip", [0, 2], batched)


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_two_rays_that_do_not_meet_as_the_tips_own_are_not_its_fix(rig, batched):
    """Seed 40 at 30 Hz, exposures 40-58: the tool tip held on camera 2's ray; at exposure 43 its gates took the light
    tip's spot in camera 1 and its own in camera 2, two rays that passed within the 2-px residual limit (as any two
    cameras' rays near an epipolar line do) but missed by far more than the tool tip's own fixes ever do. That fix,
    given to the light tip, swapped the tips' labels for 15 exposures (up to 8.9 mm off); the two spots go back to
    acquisition instead."""
    ex = list(_simulated(30, 6.0, 40))
    assert [c for c in range(3) if "tool_tip" in ex[43].labels[c]] == [2]
    assert all("light_tip" in ex[43].labels[c] for c in range(3))
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert _wrong(rig, ex, range(len(ex)), tracked=r["tracked"]) == []
    assert _near_truth(r, ex, 43, "light_tip") and r["tracked"][43].views["light_tip"] == [0, 1, 2]


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_reflection_at_a_tips_projection_in_a_third_camera_is_left_out(rig, batched):
    """Seed 19 at 30 Hz, exposure 139: camera 2 does not see the tool tip, but a reflection of about its flux lies
    within the 2-px residual limit of its projection there. Taken into the fix, it put the tip 0.09 mm off and the
    stream's RMS error at 5.3 times maximum likelihood's: the three cameras' residuals are far beyond the tip's own
    noise, so the camera farthest from the fix's projection is left out."""
    ex = list(_simulated(30, 6.0, 19))
    e = ex[139]
    assert [c for c in range(3) if "tool_tip" in e.labels[c]] == [0, 1] and "spurious" in e.labels[2]
    _left_out_cleanly(rig, (30, 19), 139, "tool_tip", [0, 1], batched)


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_fix_whose_third_camera_sees_the_other_tip_there_is_the_other_tips(rig, batched):
    """Seed 36 at 30 Hz, exposures 33-37: the tips side by side, the tool tip hidden from cameras 0 and 1, where its
    gates took the light tip's spots; camera 2 sees both tips 20 px apart. The tool tip's fix from cameras 0 and 1
    left its own spot of camera 2 out, while those rays meet the light tip's spot there: they are the light tip's.
    Before, the light tip, seen by all three cameras, was lost for five exposures (then withheld as doubtful)."""
    ex = list(_simulated(30, 6.0, 36))
    for f in range(33, 38):
        assert [c for c in range(3) if "tool_tip" in ex[f].labels[c]] == [2], f
        assert all("light_tip" in ex[f].labels[c] for c in range(3)), f
    r = evaluate(rig, ex, batched=batched, reference=False)
    assert r["mislabels"] == 0
    for f in range(33, 38):
        assert r["tracked"][f].views["light_tip"] == [0, 1, 2] and _near_truth(r, ex, f, "light_tip"), f
        assert r["tracked"][f].leds["tool_tip"] is None  # one camera cannot place it


@pytest.mark.parametrize("batched", [False, True], ids=["live", "batched"])
def test_a_reflection_at_an_equator_leds_projection_in_a_third_camera_is_left_out(rig, batched):
    """Seed 33 at 60 Hz, exposure 129: camera 0 has not seen eye_a for 48 exposures, and a reflection lies 2.2 px
    from its projection there, within the residual limit, its flux within the factor 3 that an equator LED's
    emission may turn by since camera 0 last saw it. It went into the fix, 0.035 mm off, and the stream's RMS error
    was 1.6 times maximum likelihood's. The three cameras' residuals are far beyond the LED's own noise: as for a
    tip, the camera farthest from the fix's projection is left out."""
    ex = list(_simulated(60, 6.0, 33))
    e = ex[129]
    assert [c for c in range(3) if "eye_a" in e.labels[c]] == [1, 2]
    last = max(f for f in range(129) if "eye_a" in ex[f].labels[0])
    assert last == 81
    seen = ex[last].spots[0][ex[last].labels[0].index("eye_a"), 2]
    near = [s for lab, s in zip(e.labels[0], e.spots[0], strict=True) if lab == "spurious" and
            np.linalg.norm(s[:2] - ex[last].spots[0][ex[last].labels[0].index("eye_a"), :2]) < 40]
    assert len(near) == 1 and seen / 3 < near[0][2] < seen
    _left_out_cleanly(rig, (60, 33), 129, "eye_a", [1, 2], batched)


def _same_frames(a, b) -> None:
    """Every field of two lists of tracked frames equal (positions and poses to the bit)."""
    assert len(a) == len(b)
    for fa, fb in zip(a, b, strict=True):
        assert (fa.frame, fa.t, fa.views, fa.method) == (fb.frame, fb.t, fb.views, fb.method)
        assert (fa.rejected_spots, fa.unmatched_spots, fa.missing_cameras) == (
            fb.rejected_spots, fb.unmatched_spots, fb.missing_cameras)
        for name, p in fa.leds.items():
            assert (p is None) == (fb.leds[name] is None), (fa.frame, name)
            if p is not None:
                assert np.array_equal(p, fb.leds[name]), (fa.frame, name)
        assert {n: r for n, r in fa.residual_px.items() if r is not None and r == r} == {
            n: r for n, r in fb.residual_px.items() if r is not None and r == r}
        assert (fa.R_rig_eye is None) == (fb.R_rig_eye is None)
        if fa.R_rig_eye is not None:
            assert np.array_equal(fa.R_rig_eye, fb.R_rig_eye)
        assert fa.tools.keys() == fb.tools.keys()
        for k, pose in fa.tools.items():
            other = fb.tools[k]
            assert np.array_equal(pose.tip_mm, other.tip_mm) and np.array_equal(pose.axis, other.axis)
            assert pose.depth_mm == other.depth_mm and np.array_equal(pose.trocar_mm, other.trocar_mm)


@pytest.mark.parametrize(("hz", "seconds", "seed"), [(250, 3.0, 42), (60, 6.0, 5)])
def test_a_block_associated_at_once_is_the_loops_association(rig, monkeypatch, hz, seconds, seed):
    """The batched path associates the frames of a long block at once (``Tracker._associate_at_once``) and leaves
    the rest to its frame-by-frame loop from the first frame whose assignment it did not foresee. Forced on every
    block of the brisk maneuver (occlusions, reflections, crossings: both ways out are taken), it gives what the
    loop alone gives, field for field."""
    import tracking.tracker as T

    frames = [(e.frame, e.t, e.spots) for e in _simulated(hz, seconds, seed)]
    monkeypatch.setattr(T, "VECTOR_BLOCK", 10**9)
    loop = T.Tracker(rig).track_many(frames)
    monkeypatch.setattr(T, "VECTOR_BLOCK", 2)
    seen = {"frames": 0, "taken": 0, "unforeseen": 0, "stopped": 0}
    at_once = T.Tracker._associate_at_once

    def counted(self, *args):
        k, stopped, *rest = at_once(self, *args)
        n = len(args[1])
        seen["frames"] += n
        seen["taken"] += k
        seen["stopped"] += int(stopped)
        seen["unforeseen"] += int(k < n and not stopped)
        return (k, stopped, *rest)

    class Always(T.Tracker):
        _whole_block = property(lambda self: True, lambda self, value: None)

    monkeypatch.setattr(T.Tracker, "_associate_at_once", counted)
    forced = Always(rig).track_many(frames)
    _same_frames(loop, forced)
    assert seen["taken"] > len(frames) // 10 and seen["unforeseen"] > 0 and seen["stopped"] > 0, seen


def _same_state(a, b) -> bool:
    """Two association results (see ``Tracker._associate_loop``) equal to the bit, NaN where NaN."""
    (ka, sa, aa, qa, na, sta), (kb, sb, ab, qb, nb, stb) = a, b
    return ((ka, sa, aa, na) == (kb, sb, ab, nb) and np.array_equal(qa, qb, equal_nan=True)
            and all(np.array_equal(np.array(x, dtype=float), np.array(y, dtype=float), equal_nan=True)
                    for x, y in zip(sta, stb, strict=True)))


@pytest.mark.parametrize(("hz", "seconds", "seed"), [(250, 3.0, 42), (60, 6.0, 5)])
def test_the_association_at_once_keeps_the_loops_state(rig, monkeypatch, hz, seconds, seed):
    """Given the state a block starts from, the association at once followed by the loop from the first frame it did
    not foresee gives the loop's assignments, pixels and spot counts, and leaves the loop's state: image positions,
    velocities, fluxes and which cameras saw each LED (those the next frames are gated with), on every block of the
    brisk maneuver."""
    import copy

    import tracking.tracker as T

    frames = [(e.frame, e.t, e.spots) for e in _simulated(hz, seconds, seed)]
    monkeypatch.setattr(T, "VECTOR_BLOCK", 10**9)
    calls = []
    loop = T.Tracker._associate_loop

    def recorded(self, *args):
        calls.append(copy.deepcopy(args))
        return loop(self, *args)

    monkeypatch.setattr(T.Tracker, "_associate_loop", recorded)
    tracker = T.Tracker(rig)
    tracker.track_many(frames)
    monkeypatch.setattr(T.Tracker, "_associate_loop", loop)
    ways = {"whole": 0, "unforeseen": 0, "stopped": 0}
    for args in calls:
        want = tracker._associate_loop(*copy.deepcopy(args))
        t_prev, times, cleaned, *state, seen, lo, hi = copy.deepcopy(args)
        k, stopped, a, q, n, after = tracker._associate_at_once(t_prev, times, cleaned, *state, seen, lo, hi)
        if stopped:
            ways["stopped"] += 1
            got = (k, True, a, q, n, after)
        elif k == len(times):
            ways["whole"] += 1
            got = (k, False, a, q, n, after)
        else:
            ways["unforeseen"] += 1
            k2, s2, a2, q2, n2, after2 = tracker._associate_loop(times[k - 1] if k else t_prev, times[k:],
                                                                 cleaned[k:], *after, seen, lo, hi)
            got = (k + k2, s2, a + a2, np.concatenate([q, q2]), n + n2, after2)
        assert _same_state(want, got), (len(times), k, stopped)
    assert ways["unforeseen"] > 0 and ways["stopped"] > 0, ways


def _synthetic_block(frames: int = 12, hz: float = 250.0):
    """A steady block as ``Tracker._associate_loop`` takes it: four LEDs moving at constant image velocities in three
    cameras, one spot each (u, v, flux, area), and the state before it."""
    rng = np.random.default_rng(3)
    start = rng.uniform(200.0, 900.0, (3, 4, 2))
    start[0, 1] = start[0, 0] + [9.0, 0.0]  # two LEDs 9 px apart in camera 0, their gates overlapping ...
    vel = rng.uniform(-400.0, 400.0, (3, 4, 2))
    vel[0, :2] = 0.0  # ... still, so that each gate (8 px) holds its own spot alone
    times = [(j + 1) / hz for j in range(frames)]
    cleaned = []
    for t in times:
        pos = start + vel * t
        cleaned.append([np.column_stack([pos[c], np.full(4, 1000.0), np.full(4, 9.0)]) for c in range(3)])
    state = (start.tolist(), vel.tolist(), np.full((3, 4), 1000.0).tolist(), np.ones((3, 4), bool).tolist())
    lo, hi = [1 / 3] * 4, [3.0] * 4
    return 0.0, times, cleaned, state, np.ones((3, 4), bool).tolist(), lo, hi


@pytest.mark.parametrize("case", ["steady", "two_spots_in_a_gate", "one_spot_in_two_gates", "foreign_flux",
                                  "lost_with_a_spot_to_spare", "back_after_a_miss"])
def test_the_association_at_once_stops_where_the_loop_does(rig, case):
    """Hand-made blocks where frame 5 is the loop's to stop at (two spots in a gate; one spot in the gates of two
    LEDs; a spot of another flux where an LED is hidden; an LED lost in a camera that has a spot no LED took) or to
    go on from (an LED back in its gate after a miss): the association at once stops there too, or hands over, and
    with the loop gives the loop's result."""
    from tracking.tracker import Tracker

    tracker = Tracker(rig)
    t_prev, times, cleaned, state, seen, lo, hi = _synthetic_block()
    j = 5
    cam = [s.copy() for s in cleaned[j]]
    if case == "two_spots_in_a_gate":
        cam[1] = np.vstack([cam[1], cam[1][2] + [3.0, 0.0, 0.0, 0.0]])
    elif case == "one_spot_in_two_gates":  # LED 1's spot gone, LED 0's between the two predictions
        cam[0] = np.vstack([cam[0][[0]] + [4.5, 0.0, 0.0, 0.0], cam[0][2:]])
    elif case == "foreign_flux":  # LED 3 hidden in camera 2, a reflection ten times as bright where it would be
        cam[2] = cam[2].copy()
        cam[2][3, 2] = 10000.0
    elif case == "lost_with_a_spot_to_spare":
        cam[2] = np.vstack([cam[2][:3], [[50.0, 50.0, 1000.0, 9.0]]])
    elif case == "back_after_a_miss":  # LED 2 missed in camera 1 in frame 4, back in frame 5
        cleaned[4] = [s.copy() for s in cleaned[4]]
        cleaned[4][1] = cleaned[4][1][[0, 1, 3]]
    cleaned[j] = cam
    want = tracker._associate_loop(t_prev, times, cleaned, *state, seen, lo, hi)
    k, stopped, a, q, n, after = tracker._associate_at_once(t_prev, times, cleaned, *state, seen, lo, hi)
    if case == "steady" or case == "back_after_a_miss":
        assert want[0] == len(times)
    else:
        assert want[0] == j and want[1]
        assert (k, stopped) == (j, True)
    got = (k, stopped, a, q, n, after)
    if not stopped and k < len(times):
        assert case == "back_after_a_miss" and k in (j - 1, j)  # the miss (guessed as the nearest spot) or the return
        k2, s2, a2, q2, n2, after2 = tracker._associate_loop(times[k - 1], times[k:], cleaned[k:], *after, seen, lo,
                                                             hi)
        got = (k + k2, s2, a + a2, np.concatenate([q, q2]), n + n2, after2)
    assert _same_state(want, got)


def test_a_steady_stream_is_associated_at_once(rig, monkeypatch):
    """A steady 250-Hz stream (the slow peel maneuver) goes through the block association at once after the first
    block, and gives what the loop gives."""
    import tracking.tracker as T
    from ocusim.bench.tracking import _simulate

    sim = _simulate(rig, 400, seed=21)
    frames = [(k, k / 250.0, [f.spots for f in obs]) for k, (_, obs) in enumerate(sim)]
    taken = []
    at_once = T.Tracker._associate_at_once

    def counted(self, *args):
        out = at_once(self, *args)
        taken.append(out[0])
        return out

    monkeypatch.setattr(T.Tracker, "_associate_at_once", counted)
    ours = T.Tracker(rig).track_many(frames)
    assert sum(taken) >= len(frames) - 2 * 64
    monkeypatch.setattr(T, "VECTOR_BLOCK", 10**9)
    _same_frames(ours, T.Tracker(rig).track_many(frames))
