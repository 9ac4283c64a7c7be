"""Metrics of a session, each a documented function with its unit, computed from the session's events and the
instruments' tracked poses (never from the twin's truth: a live session has none).

A :class:`SessionData` is what every metric reads: the events (``ocusim.events.Event``, in time order) and a
:class:`PoseTrack` (the instruments' tips in the EYE frame at the camera rate, as the exercise stage saw them in
``sim.instruments``, NaN where tracking had lost one). It comes from a live run
(``training.exercise_run.ExerciseStage``) or from a session file (``training.session_data.read_session``); both give
the same numbers.

:data:`METRICS` names every metric with its unit and function; :func:`compute_metrics` evaluates them all.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mechanical.settings import plural
from ocusim.laser_exercise import tangent_basis

__all__ = ["BODY_C", "END_TOLERANCE_S", "FORBIDDEN_ZONES", "IDLE_MOVE_MM", "IDLE_WINDOW_S", "METRICS", "Metric",
           "MetricContext", "PoseTrack", "RPE_VAPORISATION_C", "RPE_VAPORISATION_RISE_K", "Ring", "SessionData",
           "completion", "compute_metrics", "ruptured"]

# Idle motion: the tip's mean position over consecutive windows of IDLE_WINDOW_S moves less than IDLE_MOVE_MM.
# Averaging over a window of 0.25 s spans 1.5-3 cycles of physiological tremor (6-12 Hz), so tremor does not count
# as motion, and a tip held still while the surgeon hesitates counts as idle (0.15 mm: about half the 23-gauge
# instrument's diameter, 0.64 mm).
IDLE_WINDOW_S = 0.25
IDLE_MOVE_MM = 0.15
# Zones a laser burn must never land in (the photocoagulation mode's laser_shot zones).
FORBIDDEN_ZONES = ("fovea", "disc", "vessel")
# An exercise ran its whole duration when its exercise_end came at most this long before duration_s: the stage's last
# tick is one period before the run's end (4 ms at 250 Hz, 10 ms at the cohorts' 100 Hz, 20 ms at the slit lamp's
# recorder rate of 50 Hz).
END_TOLERANCE_S = 0.05
# Where a laser shot ruptures the retina: the RPE vaporises at 180-190 C (Sramek et al. 2009, J Biomed Opt 14:034007,
# "vaporization (rupture) takes place at 180-190 C"; the README's and biomech.laser.burns's rupture threshold). The
# burn model (biomech.laser) names no threshold of its own, only the body temperature its rises are over
# (biomech.laser.thermal.BODY_C, 37 C; repeated here so that the metrics need not import the tissue package, a test
# checks they agree). The range's lower end is taken: a shot whose RPE reaches 180 C may already have ruptured Bruch's
# membrane. Its peak_rise_k at or above RPE_VAPORISATION_RISE_K (143 K) is a rupture.
BODY_C = 37.0
RPE_VAPORISATION_C = 180.0
RPE_VAPORISATION_RISE_K = RPE_VAPORISATION_C - BODY_C


@dataclass
class PoseTrack:
    """The instruments' tips over a session, EYE frame.

    Attributes:
        t: (N,) s, increasing. tool: (N, 3) the tool trocar's tip, mm (NaN rows: not tracked). light: (N, 3) the
            light pipe's tip, mm (NaN rows: not tracked).
    """

    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tool: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    light: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        self.tool = np.asarray(self.tool, dtype=float).reshape(-1, 3)
        self.light = np.asarray(self.light, dtype=float).reshape(-1, 3)
        if not (len(self.t) == len(self.tool) == len(self.light)):
            raise ValueError(f"PoseTrack: t has {len(self.t)} samples, tool {len(self.tool)}, light {len(self.light)}")


@dataclass
class SessionData:
    """One session as the metrics read it: ``events`` (``ocusim.events.Event`` in time order) and ``poses``."""

    events: list
    poses: PoseTrack = field(default_factory=PoseTrack)

    def of(self, kind: str) -> list:
        """The events of ``kind``, in time order."""
        return [e for e in self.events if e.kind == kind]


@dataclass(frozen=True)
class Ring:
    """A barrage target of a laser exercise (``ocusim.laser_exercise``, kind ``barrage``): the break's centre on the
    retina (eye frame, mm), the ring's radius (mm of arc along the retina from that centre) and its band's width (mm:
    burns within ``ring_radius_mm`` +- ``band_mm / 2`` of arc from the centre lie on it)."""

    center_mm: tuple[float, float, float]
    ring_radius_mm: float
    band_mm: float


@dataclass(frozen=True)
class MetricContext:
    """What some metrics need besides the session: the tool's tip radius (mm, for the injured area), a laser
    exercise's wanted burn grades and edge-to-edge spacing (in burn widths) and its barrage rings (:class:`Ring`, from
    its ``[laser] exercise`` file: ``training.curriculum``), the eye's centre in the eye frame (mm: the rig's, for the
    round of a break) and its radius (mm), and where the exercise ends (the length its runs last, s: its
    ``duration_s``, a photocoagulation exercise's at most its laser exercise file's; inf: none known; and whether it
    ends once every target is reached: :func:`completion`)."""

    tip_radius_mm: float = 0.32
    wanted_grades: tuple[str, ...] = ("light", "moderate")
    spacing_widths: tuple[float, float] = (0.5, 1.0)
    eye_center_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration_s: float = math.inf
    end_when_targets_reached: bool = False
    rings: tuple[Ring, ...] = ()
    eye_radius_mm: float = 12.0


@dataclass(frozen=True)
class Metric:
    """A metric: its ``name``, ``unit``, one-line ``doc`` and ``fn(session, context) -> float``; ``needs``, where
    set, the count metric that must be above zero for a score to credit it (a quality of the treatment's burns, or
    the time the treatment took, says nothing of a treatment that burned nothing: ``training.scoring``);
    ``accrues``: the metric only grows as the run goes on (time, path, idle time), so a rule that wants little of it
    says little of a run stopped before the exercise's end (``training.scoring`` says why it still credits it: such a
    run never passes)."""

    name: str
    unit: str
    doc: str
    fn: Callable[[SessionData, MetricContext], float]
    needs: str | None = None
    accrues: bool = False


def task_time_s(s: SessionData, c: MetricContext) -> float:
    """Task time, s: from ``exercise_start`` to ``exercise_end`` (without them: ``run_start`` to ``run_end``, else
    the first to the last pose or event)."""
    start = s.of("exercise_start") or s.of("run_start")
    end = s.of("exercise_end") or s.of("run_end")
    times = [e.t for e in s.events] + list(s.poses.t)
    t0 = start[0].t if start else (min(times) if times else 0.0)
    t1 = end[-1].t if end else (max(times) if times else 0.0)
    return max(0.0, t1 - t0)


def completion(s: SessionData, c: MetricContext) -> tuple[bool, str]:
    """Whether the session reached its exercise's end, and how or why not (a phrase).

    The exercise's end (``training.curriculum``): every target reached, for an exercise that ends so
    (``end_when_targets_reached``), or its whole ``duration_s`` run: ``exercise_end`` at least ``duration_s`` less
    :data:`END_TOLERANCE_S` after ``exercise_start``. Anything else is incomplete: a run stopped early (Ctrl-C, a
    signal, a window closed, a ``--duration`` shorter than the exercise's, a source that ran out) or cut off before its
    ``exercise_end`` (killed).
    """
    start, end = s.of("exercise_start"), s.of("exercise_end")
    if not start or not end:
        return False, "cut off before the exercise's end (no exercise_start and exercise_end)"
    n = int(start[0].data["targets"])
    reached = len({e.data["target"] for e in s.of("target_reached")})
    if c.end_when_targets_reached and n and reached >= n:
        return True, f"every target reached ({n})"
    ran = end[-1].t - start[0].t
    if ran >= c.duration_s - END_TOLERANCE_S:
        return True, f"ran its {c.duration_s:g} s"
    stops = [e.data["stopped_by"] for e in s.of("run_end") if e.data["stopped_by"]]
    why = f"stopped ({stops[-1]})" if stops else "ended"
    of = f" of its {c.duration_s:g} s" if math.isfinite(c.duration_s) else " (no exercise duration to reach)"
    targets = f", {reached} of {plural(n, 'target')} reached" if n else ""
    return False, f"{why} at {ran:.2f} s{of}{targets}"


def exercise_completed(s: SessionData, c: MetricContext) -> float:
    """Exercise completed, 1 or 0: 1 when the session reached the exercise's end (every target reached where the
    exercise ends so, else its whole duration: :func:`completion`), 0 for a run stopped early or cut off."""
    return 1.0 if completion(s, c)[0] else 0.0


def _presses(s: SessionData) -> list:
    """Every press of the laser's pedal: the slit lamp's (``laser_shot``) and the endolaser's (``endolaser_shot``:
    the same ``position_mm``, ``grade``, ``diameter_um`` and ``zone``), in time order, the aiming beam's included."""
    return [e for e in s.events if e.kind in ("laser_shot", "endolaser_shot")]


def _shots(s: SessionData) -> list:
    """The laser's shots, in time order: the pedal's presses that fired the treatment beam (not those of a laser in
    standby, which show the aiming beam only: reason ``aiming_only``)."""
    return [e for e in _presses(s) if e.data.get("reason") != "aiming_only"]


def treatment_time_s(s: SessionData, c: MetricContext) -> float:
    """Treatment time, s: from the exercise's start (``exercise_start``, else ``laser_exercise_start``, else
    ``run_start``) to its last laser shot that fired (0 without shots; a press in standby, the aiming beam only, is
    none): a laser exercise runs on after the last burn."""
    shots = _shots(s)
    if not shots:
        return 0.0
    start = s.of("exercise_start") or s.of("laser_exercise_start") or s.of("run_start")
    return max(0.0, shots[-1].t - (start[0].t if start else 0.0))


def _odometer(t: np.ndarray, p: np.ndarray) -> float:
    ok = np.isfinite(p).all(axis=1)
    if ok.sum() < 2:
        return 0.0
    # only steps between consecutive tracked samples: a tip lost and found again does not travel the gap
    both = ok[1:] & ok[:-1]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return float(steps[both].sum())


def path_length_mm(s: SessionData, c: MetricContext) -> float:
    """Instrument path length ("odometer"), mm: the tool tip's distance travelled, summed over consecutive tracked
    samples (tremor included: a shaky hand travels further)."""
    return _odometer(s.poses.t, s.poses.tool)


def light_path_length_mm(s: SessionData, c: MetricContext) -> float:
    """The light pipe's path length, mm (as :func:`path_length_mm`)."""
    return _odometer(s.poses.t, s.poses.light)


def idle_time_s(s: SessionData, c: MetricContext) -> float:
    """Idle motion, s: time the tool tip stays put (its mean position over consecutive windows of
    :data:`IDLE_WINDOW_S` moves less than :data:`IDLE_MOVE_MM` from the previous window's), between the exercise's
    start and end: hesitations."""
    t, p = s.poses.t, s.poses.tool
    if len(t) < 2:
        return 0.0
    start = s.of("exercise_start")
    end = s.of("exercise_end")
    t0 = start[0].t if start else t[0]
    t1 = end[-1].t if end else t[-1]
    edges = np.arange(t0, t1 + 1e-12, IDLE_WINDOW_S)
    idle, prev = 0.0, None
    for a, b in zip(edges[:-1], edges[1:], strict=False):
        sel = (t >= a) & (t < b) & np.isfinite(p).all(axis=1)
        if not sel.any():
            prev = None
            continue
        centre = p[sel].mean(axis=0)
        if prev is not None and np.linalg.norm(centre - prev) < IDLE_MOVE_MM:
            idle += b - a
        prev = centre
    return float(idle)


def retinal_contacts(s: SessionData, c: MetricContext) -> float:
    """Retinal contacts, count: ``retina_contact_start`` events of either instrument."""
    return float(len(s.of("retina_contact_start")))


def retinal_contact_time_s(s: SessionData, c: MetricContext) -> float:
    """Time in contact with the retina, s: from each ``retina_contact_start`` to its ``retina_contact_end`` (a
    contact still open at the end of the session counts up to its last event)."""
    return float(sum(t1 - t0 for t0, t1, _ in _contacts(s)))


def _contacts(s: SessionData) -> list[tuple[float, float, str]]:
    """(start s, end s, trocar) of every contact, those left open ending at the last event."""
    out, open_ = [], {}
    for e in s.events:
        if e.kind == "retina_contact_start":
            open_[e.data["trocar"]] = e.t
        elif e.kind == "retina_contact_end" and e.data["trocar"] in open_:
            out.append((open_.pop(e.data["trocar"]), e.t, e.data["trocar"]))
    last = s.events[-1].t if s.events else 0.0
    out += [(t0, last, trocar) for trocar, t0 in open_.items()]
    return out


def max_contact_force_n(s: SessionData, c: MetricContext) -> float:
    """The largest contact force on the retina, N (``retina_contact_end`` peaks and ``_start`` forces)."""
    forces = [e.data["peak_force_n"] for e in s.of("retina_contact_end")]
    forces += [e.data["force_n"] for e in s.of("retina_contact_start")]
    return float(max(forces, default=0.0))


def injured_retina_area_mm2(s: SessionData, c: MetricContext) -> float:
    """Injured retina, mm²: the footprint of the tool tip on the retina while in contact: for each contact of the
    tool, the tip's path during it times the tip's diameter, plus the tip's disc (π r²) where it touched down. The
    light pipe's contacts are counted by ``retinal_contacts`` only; retinal breaks apart (``retinal_breaks``)."""
    r = c.tip_radius_mm
    t, p = s.poses.t, s.poses.tool
    area = 0.0
    for t0, t1, trocar in _contacts(s):
        if trocar != "tool":
            continue
        area += math.pi * r * r
        sel = (t >= t0) & (t <= t1)
        area += 2.0 * r * _odometer(t[sel], p[sel])
    return float(area)


def peeled_fraction(s: SessionData, c: MetricContext) -> float:
    """Peeled fraction, 0..1: the membrane's share lifted off the retina at the end (``exercise_end``, else the
    last ``peel_progress``; 0 without either)."""
    end = s.of("exercise_end")
    if end:
        return float(end[-1].data["peeled_fraction"])
    prog = s.of("peel_progress")
    return float(prog[-1].data["peeled_fraction"]) if prog else 0.0


def tears(s: SessionData, c: MetricContext) -> float:
    """Membrane tears, count: ticks in which membrane springs tore (``tear`` events)."""
    return float(len(s.of("tear")))


def tear_length_mm(s: SessionData, c: MetricContext) -> float:
    """The size of the tears, mm: the rest length of every spring torn, summed."""
    return float(sum(e.data["length_mm"] for e in s.of("tear")))


def grasps(s: SessionData, c: MetricContext) -> float:
    """Grasps of the membrane, count (a re-grasp after losing hold counts again)."""
    return float(len(s.of("grasp")))


def vitreous_removed_mm3(s: SessionData, c: MetricContext) -> float:
    """Vitreous removed, mm³: the largest ``total_volume_mm3`` of the ``cut`` events."""
    return float(max((e.data["total_volume_mm3"] for e in s.of("cut")), default=0.0))


def traction_events(s: SessionData, c: MetricContext) -> float:
    """Traction events, count: times the gel went taut and pulled on the retina."""
    return float(len(s.of("traction")))


def attached_gel_cuts(s: SessionData, c: MetricContext) -> float:
    """Cuts into gel held to the retina, count (``cut_attached_gel`` events)."""
    return float(len(s.of("cut_attached_gel")))


def retinal_breaks(s: SessionData, c: MetricContext) -> float:
    """Retinal breaks, count."""
    return float(len(s.of("retinal_break")))


def retinal_break_size_mm(s: SessionData, c: MetricContext) -> float:
    """The retinal breaks' diameters, summed, mm."""
    return float(sum(e.data["size_mm"] for e in s.of("retinal_break")))


def targets_reached_share(s: SessionData, c: MetricContext) -> float:
    """Targets reached, 0..1: distinct targets of ``target_reached`` over ``exercise_start``'s target count (0 for an
    exercise without targets)."""
    start = s.of("exercise_start")
    n = start[0].data["targets"] if start else 0
    if not n:
        return 0.0
    return len({e.data["target"] for e in s.of("target_reached")}) / n


def tracking_lost_s(s: SessionData, c: MetricContext) -> float:
    """Time an instrument or the eye was not tracked, s (``tracking_recovered`` durations): instruments held where
    the cameras cannot see them."""
    return float(sum(e.data["lost_s"] for e in s.of("tracking_recovered")))


def _burns(s: SessionData, treatment: bool = True) -> list:
    """Visible burns; with ``treatment``, those outside the forbidden zones (a burn in a forbidden zone is scored by
    its penalty alone, once)."""
    return [e for e in _shots(s) if e.data["grade"] != "none" and e.data["position_mm"] is not None
            and not (treatment and e.data["zone"] in FORBIDDEN_ZONES)]


def ruptured(data: dict) -> bool:
    """Whether a shot (its ``laser_shot`` or ``endolaser_shot`` event data) heated the RPE past vaporisation: its
    ``peak_rise_k`` at or above :data:`RPE_VAPORISATION_RISE_K`."""
    return float(data.get("peak_rise_k") or 0.0) >= RPE_VAPORISATION_RISE_K


def laser_shots(s: SessionData, c: MetricContext) -> float:
    """Laser shots fired, count (``laser_shot`` and ``endolaser_shot`` events, burned or not; presses in standby,
    the aiming beam only, are ``aiming_presses``)."""
    return float(len(_shots(s)))


def aiming_presses(s: SessionData, c: MetricContext) -> float:
    """Pedal presses in standby, count: ``laser_shot`` events of reason ``aiming_only`` (the aiming beam only: no
    shot, no burn, no treatment time)."""
    return float(len(_presses(s)) - len(_shots(s)))


def laser_burns(s: SessionData, c: MetricContext) -> float:
    """Visible laser burns of the treatment, count (shots whose grade is not ``none``, outside forbidden zones)."""
    return float(len(_burns(s)))


def target_burns(s: SessionData, c: MetricContext) -> float:
    """Burns in the target, count: the treatment's burns whose zone is the exercise's ``target`` (a barrage's band,
    a panretinal zone), outside forbidden zones."""
    return float(sum(e.data["zone"] == "target" for e in _burns(s)))


def distinct_target_burns(s: SessionData, c: MetricContext) -> float:
    """Distinct burns in the target, count: :func:`target_burns`, in time order, less those that overlap a burn
    already counted (centres closer than their mean diameter: it treats no new retina), so that a heap of burns on
    one spot counts once and burns spaced apart each count."""
    counted: list[tuple[np.ndarray, float]] = []
    for e in _burns(s):
        if e.data["zone"] != "target":
            continue
        p, d = np.asarray(e.data["position_mm"], float), e.data["diameter_um"] * 1e-3
        if all(float(np.linalg.norm(p - q)) >= 0.5 * (d + dq) for q, dq in counted):
            counted.append((p, d))
    return float(len(counted))


def rupture_shots(s: SessionData, c: MetricContext) -> float:
    """Ruptures, count: shots whose RPE rose past vaporisation (``peak_rise_k`` at or above
    :data:`RPE_VAPORISATION_RISE_K`, 143 K over body temperature: 180 C, Sramek et al. 2009), whatever their grade
    or zone: Bruch's membrane ruptures, the retina bleeds."""
    return float(sum(ruptured(e.data) for e in _shots(s)))


def grade_on_target_share(s: SessionData, c: MetricContext) -> float:
    """Grade mix, 0..1: the share of the treatment's burns (outside forbidden zones) whose grade is one the exercise
    wants (context ``wanted_grades``) and that did not rupture (:func:`rupture_shots`: however it looks, a burn
    past vaporisation is never a wanted one); 0 without burns."""
    b = _burns(s)
    return sum(e.data["grade"] in c.wanted_grades and not ruptured(e.data) for e in b) / len(b) if b else 0.0


def intense_burn_share(s: SessionData, c: MetricContext) -> float:
    """The share of the treatment's burns graded ``intense``, 0..1 (0 without burns)."""
    b = _burns(s)
    return sum(e.data["grade"] == "intense" for e in b) / len(b) if b else 0.0


def spaced_burns(s: SessionData, c: MetricContext) -> float:
    """Burns whose spacing is judged, count: the treatment's burns where there are at least two (each has a nearest
    neighbour), else 0: one burn or none is no spacing at all, not a perfect one."""
    n = len(_burns(s))
    return float(n) if n >= 2 else 0.0


def spacing_error_widths(s: SessionData, c: MetricContext) -> float:
    """Spacing error, burn widths: for each of the treatment's burns (outside forbidden zones), the edge-to-edge gap
    to its nearest burn (centre distance less the two radii) over their mean diameter; the mean distance of that gap
    outside the wanted range (context ``spacing_widths``). 0 with fewer than two burns, where a score credits it
    nothing (it needs ``spaced_burns``: nothing spaced is no spacing)."""
    b = _burns(s)
    if len(b) < 2:
        return 0.0
    p = np.array([e.data["position_mm"] for e in b], dtype=float)
    d_mm = np.array([e.data["diameter_um"] for e in b], dtype=float) * 1e-3
    dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    np.fill_diagonal(dist, np.inf)
    j = dist.argmin(axis=1)
    i = np.arange(len(b))
    mean_d = 0.5 * (d_mm[i] + d_mm[j])
    gap = (dist[i, j] - 0.5 * (d_mm[i] + d_mm[j])) / np.where(mean_d > 0, mean_d, np.nan)
    lo, hi = c.spacing_widths
    err = np.where(gap < lo, lo - gap, np.where(gap > hi, gap - hi, 0.0))
    return float(np.nanmean(err)) if np.isfinite(err).any() else 0.0


def _zone_hits(zone: str) -> Callable[[SessionData, MetricContext], float]:
    def hits(s: SessionData, c: MetricContext) -> float:
        return float(sum(e.data["zone"] == zone for e in _burns(s, treatment=False)))

    hits.__doc__ = f"Burns in the {zone}, count (visible burns whose laser_shot zone is {zone!r})."
    return hits


def forbidden_zone_hits(s: SessionData, c: MetricContext) -> float:
    """Hits in forbidden zones, count: visible burns in the fovea, on the disc or on a vessel."""
    return float(sum(e.data["zone"] in FORBIDDEN_ZONES for e in _burns(s, treatment=False)))


def target_zone_share(s: SessionData, c: MetricContext) -> float:
    """Burns on target, 0..1: the share of the treatment's burns (outside forbidden zones) in the exercise's target
    zone (0 without burns)."""
    b = _burns(s)
    return sum(e.data["zone"] == "target" for e in b) / len(b) if b else 0.0


def _arc_union(intervals: list[tuple[float, float]]) -> float:
    """The length (rad) of the union of arcs ``(start, length)`` on the circle (start any angle, length >= 0)."""
    two_pi = 2.0 * math.pi
    pieces = []
    for start, length in intervals:
        if length >= two_pi:
            return two_pi
        a = start % two_pi
        b = a + length
        if b > two_pi:
            pieces += [(a, two_pi), (0.0, b - two_pi)]
        else:
            pieces.append((a, b))
    total, end = 0.0, -math.inf
    for a, b in sorted(pieces):
        if a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return min(total, two_pi)


def _ring_walled(ring: Ring, burns: list, c: MetricContext) -> float:
    """The share (0..1) of ``ring``'s circumference that ``burns`` (their data) in its band wall (see
    :func:`ring_coverage`)."""
    centre = np.asarray(c.eye_center_mm, float)
    q = np.asarray(ring.center_mm, float) - centre
    radius = float(np.linalg.norm(q))
    n = q / radius
    a, b = tangent_basis(n)
    # the ring is the circle ring_radius_mm of arc from the break: its radius off the break's axis
    r_ring = radius * math.sin(ring.ring_radius_mm / radius)
    reach = 0.5 * (1.0 + c.spacing_widths[1])  # a burn's reach from its centre, in its widths
    arcs = []
    for d in burns:
        v = np.asarray(d["position_mm"], float) - centre
        arc = radius * math.acos(max(-1.0, min(1.0, float(v @ n) / float(np.linalg.norm(v)))))
        if abs(arc - ring.ring_radius_mm) > ring.band_mm / 2 or d["diameter_um"] <= 0:
            continue
        phi = math.atan2(float(v @ b), float(v @ a))
        half = math.asin(min(1.0, reach * d["diameter_um"] * 1e-3 / r_ring))
        arcs.append((phi - half, 2.0 * half))
    return _arc_union(arcs) / (2 * math.pi)


def ring_coverage(s: SessionData, c: MetricContext) -> float:
    """Ring walled, 0..1: the share of each barrage ring's circumference (context ``rings``: the exercise's breaks)
    that the treatment's burns in its band wall, the mean over the rings (0 without rings or burns). A burn whose
    centre lies in the band (``ring_radius_mm`` +- ``band_mm / 2`` of arc from the break) walls the arc of the ring,
    seen from the break, that it spans grown on each side by half the exercise's widest wanted gap (context
    ``spacing_widths[1]``, in burn widths): burns spaced as the exercise asks, or closer, wall the ring between them
    (their scars join), a wider gap leaves its excess open. A whole ring of burns spaced as wanted walls 1; a missing
    burn opens the ring by its pitch less that widest gap; one burn, or a heap of them on one spot, walls its own
    width and that gap."""
    if not c.rings:
        return 0.0
    burns = [e.data for e in _burns(s)]
    return float(np.mean([_ring_walled(r, burns, c) for r in c.rings]))


SURROUND_STEP_DEG = 2.0  # the round of a break is sampled every this many degrees
SURROUND_REACH_MM = 2.0  # burns whose centre lies within this of a break's edge surround it


def break_surround_share(s: SessionData, c: MetricContext) -> float:
    """Break surrounded, 0..1: the share of the way round its break (``endolaser_shot`` ``break_mm``) that the
    treatment's burns within :data:`SURROUND_REACH_MM` of its edge cover, each over the angle its width spans seen
    from the break's centre (sampled every :data:`SURROUND_STEP_DEG`); the mean over the breaks burned around (0
    without any)."""
    by_break: dict[tuple, list] = {}
    for e in _burns(s):
        d = e.data
        if e.kind != "endolaser_shot" or d["break_mm"] is None or not 0.0 <= d["break_distance_mm"] \
                <= SURROUND_REACH_MM:
            continue
        by_break.setdefault(tuple(d["break_mm"]), []).append(d)
    shares = []
    phi = np.radians(np.arange(0.0, 360.0, SURROUND_STEP_DEG))
    for centre, burns in by_break.items():
        q = np.asarray(centre, float)
        axis = q - np.asarray(c.eye_center_mm, float)
        a, b = tangent_basis(axis / np.linalg.norm(axis))
        covered = np.zeros(len(phi), bool)
        for d in burns:
            v = np.asarray(d["position_mm"], float) - q
            r = float(np.hypot(v @ a, v @ b))
            if r <= 0.0:
                covered[:] = True
                continue
            theta = math.atan2(float(v @ b), float(v @ a))
            half = math.asin(min(1.0, 0.5e-3 * d["diameter_um"] / r))
            covered |= np.abs((phi - theta + math.pi) % (2 * math.pi) - math.pi) <= half
        shares.append(float(covered.mean()))
    return float(np.mean(shares)) if shares else 0.0


def _metric(fn: Callable, unit: str, name: str | None = None, needs: str | None = None,
            accrues: bool = False) -> Metric:
    doc = (fn.__doc__ or "").strip().split("\n")[0]
    return Metric(name or fn.__name__, unit, doc, fn, needs, accrues)


METRICS: dict[str, Metric] = {m.name: m for m in (
    _metric(task_time_s, "s", accrues=True), _metric(treatment_time_s, "s", needs="laser_burns", accrues=True),
    _metric(path_length_mm, "mm", accrues=True), _metric(light_path_length_mm, "mm", accrues=True),
    _metric(idle_time_s, "s", accrues=True), _metric(retinal_contacts, "count"), _metric(retinal_contact_time_s, "s"),
    _metric(max_contact_force_n, "N"), _metric(injured_retina_area_mm2, "mm²"), _metric(peeled_fraction, "0..1"),
    _metric(tears, "count"), _metric(tear_length_mm, "mm"), _metric(grasps, "count"),
    _metric(vitreous_removed_mm3, "mm³"), _metric(traction_events, "count"), _metric(attached_gel_cuts, "count"),
    _metric(retinal_breaks, "count"), _metric(retinal_break_size_mm, "mm"), _metric(targets_reached_share, "0..1"),
    _metric(tracking_lost_s, "s"), _metric(laser_shots, "count"), _metric(aiming_presses, "count"),
    _metric(laser_burns, "count"), _metric(target_burns, "count"), _metric(distinct_target_burns, "count"),
    _metric(rupture_shots, "count"),
    _metric(grade_on_target_share, "0..1", needs="laser_burns"),
    _metric(intense_burn_share, "0..1", needs="laser_burns"), _metric(spaced_burns, "count"),
    _metric(spacing_error_widths, "burn widths", needs="spaced_burns"), _metric(forbidden_zone_hits, "count"),
    _metric(target_zone_share, "0..1", needs="laser_burns"), _metric(ring_coverage, "0..1"),
    _metric(break_surround_share, "0..1", needs="laser_burns"),
    *(_metric(_zone_hits(z), "count", f"{z}_hits") for z in FORBIDDEN_ZONES),
    _metric(exercise_completed, "0 or 1"),
)}
"""Every metric by name: its unit, what it measures, its function."""


def compute_metrics(session: SessionData, context: MetricContext | None = None,
                    names: list[str] | None = None) -> dict[str, float]:
    """The metrics ``names`` (default: all of :data:`METRICS`) of ``session``, name -> value in the metric's unit."""
    context = context or MetricContext()
    return {n: METRICS[n].fn(session, context) for n in (names or METRICS)}
