"""The HTML progress report (jinja2 + plotly): per user, the curriculum's progress, scores over time per exercise
(plots), every session with its result (passed, failed, or incomplete: the exercise did not reach its end, and why)
and what cost its points, and the last sessions' key moments (contacts, tears, breaks, burns in forbidden zones or
past the RPE's vaporisation, targets reached) read back from the session file: over the tool tip's path, or, for a
photocoagulation session (its exercise's mode, or its ``laser_shot`` events; the slit lamp has no tracked tool), with
burns or none, over a map of the fundus about the fovea (:func:`fundus_map`: every burn where it fell, the
exercise's forbidden zones and targets). Every session file's SHA-256 is checked first against the one recorded with
it: a tampered or missing file is said on its row and counted in the report's summary, and its moments are
refused."""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from training.metrics import ruptured

__all__ = ["KEY_EVENTS", "MOMENTS", "FileCheck", "Report", "check_file", "fundus_map", "fundus_xy", "write_report"]

MOMENTS = 3  # the last sessions whose key moments are shown
KEY_EVENTS = {"retina_contact_start": lambda d: f"retina touched ({1e3 * d['force_n']:.1f} mN)",
              "retina_contact_end": lambda d: f"contact ended (peak {1e3 * d['peak_force_n']:.1f} mN, "
                                              f"{d['duration_s']:.2f} s)",
              "tear": lambda d: f"membrane tore ({d['length_mm']:.2f} mm)",
              "retinal_break": lambda d: f"retinal break ({d['size_mm']:.2f} mm, {d['region']})",
              "target_reached": lambda d: f"target {d['target']} reached ({d['distance_mm']:.2f} mm)",
              "grasp": lambda d: f"grasp ({d['nodes']} nodes)",
              "laser_shot": lambda d: " and ".join(
                  ([f"laser burn in the {d['zone']}"] if d.get("zone") in ("fovea", "disc", "vessel") else [])
                  + ([f"rupture (RPE +{d['peak_rise_k']:.0f} K)"] if ruptured(d) else [])) or "laser shot"}
FUNDUS_TEXTURE_PX = 1024  # the retina texture the photocoagulation mode finds its zones in (its runs' texture_px)
GRADE_COLOURS = {"barely_visible": "#c9b458", "light": "#e3c46f", "moderate": "#f2efe6", "intense": "#ffffff",
                 "none": "#888888"}


def _key(e) -> bool:
    """Whether the event ``e`` is a key moment: a laser shot only where it burned a forbidden zone or ruptured."""
    if e.kind not in KEY_EVENTS:
        return False
    return e.kind != "laser_shot" or e.data.get("zone") in ("fovea", "disc", "vessel") or ruptured(e.data)


@dataclass(frozen=True)
class FileCheck:
    """A recorded session file checked against its record: ``state`` ``ok``, ``tampered`` (its SHA-256 differs from
    the recorded one), ``missing`` (no file at the recorded path) or ``unreadable``; ``note`` says so in a line
    naming the file (empty when ok)."""

    state: str
    note: str = ""

    @property
    def ok(self) -> bool:
        return self.state == "ok"


def check_file(rec) -> FileCheck:
    """The session file of the record ``rec`` (``training.records`` ``SessionRecord``) against its SHA-256."""
    from training.session_data import file_sha256

    path = Path(rec.path)
    try:
        actual = file_sha256(path)
    except FileNotFoundError:
        return FileCheck("missing", f"{path}: missing (no file where it was recorded)")
    except OSError as e:
        return FileCheck("unreadable", f"{path}: cannot be read ({e.strerror or e})")
    if actual != rec.sha256:
        return FileCheck("tampered", f"{path}: changed since it was recorded (SHA-256 differs): tampered, refused")
    return FileCheck("ok")


@dataclass
class Report:
    """A written report: its ``page`` (``index.html``), how many session files were checked, and the notes of those
    that failed the check (``tampered``; ``missing``: missing or unreadable)."""

    page: Path
    checked: int = 0
    tampered: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)


def _result(score, why: str | None = None) -> tuple[str, str]:
    """A recorded score's result and its CSS class: passed, failed, incomplete (the exercise did not reach its end;
    ``why``, where known: ``training.metrics.completion``'s phrase), or, for a score from before completion was
    scored, failed/passed "(completion not scored: ocusim rescore)"."""
    done = (score.metrics or {}).get("exercise_completed")
    if done is not None and done < 1.0:
        return ("incomplete" + (f": {why}" if why else ""), "fail")
    shown = "passed" if score.passed else "failed"
    if done is None:
        shown += " (completion not scored: ocusim rescore)"
    return shown, "pass" if score.passed else "fail"


def _why_incomplete(rec, checked: FileCheck, exercise) -> str:
    """Why the recorded session ``rec`` is incomplete (``training.metrics.completion``'s phrase, read from its file's
    events with ``exercise``'s context), or, where the file or exercise cannot say, why that is not known."""
    from training.errors import TrainingError
    from training.metrics import completion
    from training.session_data import read_session

    if not checked.ok:
        return f"why not known: the session file is {checked.state}"
    if exercise is None:
        return f"why not known: the exercise {rec.exercise} is not in the curriculum"
    try:
        data = read_session(rec.path).data
    except (OSError, TrainingError) as e:
        return f"why not known: {e}"
    return completion(data, exercise.context)[1]


def _lost(exercise: str, score) -> list[tuple[str, float]]:
    from training.scoring import ScoreResult

    r = ScoreResult(exercise, score.score, score.passed, score.categories, score.penalties, score.metrics)
    return r.lost_points()


def _snapshots(rec, times: list[float], out_dir: Path) -> list[dict]:
    """The run's microscope snapshots (``snapshot_<t>s_left.png`` beside the session file, as a run with the view
    writes them) nearest to the key moments' ``times`` (s), copied into the report's ``moments/`` folder."""
    import re
    import shutil

    found = []
    for png in Path(rec.path).parent.glob("snapshot_*s_left.png"):
        m = re.fullmatch(r"snapshot_([0-9.]+)s_left\.png", png.name)
        if m:
            found.append((float(m.group(1)), png))
    if not found or not times:
        return []
    picked = {min(found, key=lambda f: abs(f[0] - t)) for t in times}
    out = []
    (out_dir / "moments").mkdir(exist_ok=True)
    for t, png in sorted(picked):
        dst = out_dir / "moments" / f"{rec.id}_{png.name}"
        shutil.copyfile(png, dst)
        out.append({"t": t, "src": f"moments/{dst.name}"})
    return out


def _map_frame(fovea_mm, center_mm, radius_mm: float):
    """The fundus map's frame: the eye's centre, the unit vector to the fovea and the map's x and y axes (unit, at
    right angles to it: x the eye frame's +x where the fovea allows, else +y)."""
    c = np.asarray(center_mm, float)
    f = (np.asarray(fovea_mm, float) - c) / radius_mm
    e1 = np.array([1.0, 0.0, 0.0]) - f[0] * f
    if np.linalg.norm(e1) < 1e-9:
        e1 = np.array([0.0, 1.0, 0.0]) - f[1] * f
    e1 /= np.linalg.norm(e1)
    return c, f, e1, np.cross(e1, f)


def fundus_xy(points_mm, fovea_mm, center_mm, radius_mm: float) -> np.ndarray:
    """(N, 2) mm: retina points (N, 3, eye frame) on the azimuthal equidistant map about the fovea: each point at its
    distance along the retina from the fovea (mm of arc), in its direction from there; with the fovea at the
    posterior pole the map's x and y are the eye frame's (x towards +x, y towards +y: as the microscope sees the
    fundus from the front)."""
    c, f, e1, e2 = _map_frame(fovea_mm, center_mm, radius_mm)
    u = np.asarray(points_mm, float).reshape(-1, 3) - c
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cos = np.clip(u @ f, -1.0, 1.0)
    v = u - cos[:, None] * f
    norm = np.linalg.norm(v, axis=1)
    scale = np.where(norm > 1e-12, radius_mm * np.arccos(cos) / np.where(norm > 1e-12, norm, 1.0), 0.0)
    return np.column_stack([(v @ e1) * scale, (v @ e2) * scale])


def _from_map(xy: np.ndarray, fovea_mm, center_mm, radius_mm: float) -> np.ndarray:
    """The inverse of :func:`fundus_xy`: retina points (N, 3) of map points (N, 2)."""
    c, f, e1, e2 = _map_frame(fovea_mm, center_mm, radius_mm)
    r = np.hypot(xy[:, 0], xy[:, 1])
    theta = r / radius_mm
    d = np.where(r[:, None] > 1e-12, (xy[:, :1] * e1 + xy[:, 1:] * e2) / np.where(r > 1e-12, r, 1.0)[:, None], 0.0)
    return c + radius_mm * (np.cos(theta)[:, None] * f + np.sin(theta)[:, None] * d)


def _circle(centre_mm, arc_mm: float, center_mm, radius_mm: float, n: int = 73) -> np.ndarray:
    """(n, 3) retina points ``arc_mm`` of arc round ``centre_mm`` (closed: the first point again at the end)."""
    c = np.asarray(center_mm, float)
    q = (np.asarray(centre_mm, float) - c) / radius_mm
    a = np.cross(q, [0.0, 0.0, 1.0] if abs(q[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(q, a)
    g = arc_mm / radius_mm
    phi = np.linspace(0.0, 2 * math.pi, n)
    return c + radius_mm * (math.cos(g) * q + math.sin(g) * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b))


@functools.lru_cache(maxsize=4)
def _zones(laser_exercise: str, radius_mm: float, center_mm: tuple):
    """The photocoagulation exercise file's zones (``ocusim.laser_exercise.Zones``) on the retina texture its runs
    use, or None where the file cannot be read."""
    from ocusim.errors import ConfigError
    from ocusim.laser_exercise import Zones, load_exercise
    from render.eye import retina_texture

    try:
        lx = load_exercise(laser_exercise, radius_mm, np.asarray(center_mm, float))
    except (ConfigError, OSError):
        return None
    return Zones(lx, np.ascontiguousarray(retina_texture(FUNDUS_TEXTURE_PX)[..., :3]), radius_mm,
                 np.asarray(center_mm, float))


def fundus_map(events: list, exercise=None, title: str = ""):
    """A plotly figure of a photocoagulation session's burns on the fundus (:func:`fundus_xy`, mm about the fovea):
    each ``laser_shot`` that reached the retina where it fell (by grade; ruptures marked), the key moments among them
    (burns in forbidden zones, ruptures) with what happened, and, from ``exercise``'s photocoagulation file
    (``training.curriculum.Exercise.laser_exercise``; None: none known, the map is about the posterior pole), its
    forbidden zones (the fovea, the optic disc, the large vessels) and targets (a barrage's band, a panretinal
    sector)."""
    import plotly.graph_objects as go

    from ocusim.laser_exercise import sphere_point
    from training.metrics import MetricContext

    ctx = exercise.context if exercise is not None else MetricContext()
    c, R = np.asarray(ctx.eye_center_mm, float), float(ctx.eye_radius_mm)
    zones = _zones(exercise.laser_exercise, R, tuple(c)) if exercise is not None and exercise.laser_exercise else None
    fovea = zones.fovea_mm if zones is not None else c + np.array([0.0, 0.0, -R])

    def xy(points) -> np.ndarray:
        return fundus_xy(points, fovea, c, R)

    shots = [e for e in events if e.kind == "laser_shot" and e.data.get("position_mm") is not None]
    fig = go.Figure()
    outlines: list[tuple[str, np.ndarray, dict]] = []
    if zones is not None:
        lx = zones.exercise
        outlines.append(("fovea (forbidden)", xy(_circle(zones.fovea_mm, lx.fovea[2], c, R)),
                         {"fill": "toself", "fillcolor": "rgba(220,40,40,0.25)", "line": {"color": "#c0392b"}}))
        outlines.append(("optic disc (forbidden)", xy(_circle(zones.disc_mm, lx.disc_radius_mm, c, R)),
                         {"fill": "toself", "fillcolor": "rgba(240,150,30,0.3)", "line": {"color": "#d35400"}}))
        for t in lx.targets:
            if t.kind == "barrage":
                for k, edge in enumerate((t.ring_radius_mm - t.band_mm / 2, t.ring_radius_mm + t.band_mm / 2)):
                    outlines.append((f"target band: {t.name}", xy(_circle(t.center_mm, edge, c, R)),
                                     {"line": {"color": "#27ae60", "dash": "dash"}, "legendgroup": f"band {t.name}",
                                      "showlegend": k == 0}))
            else:
                (p0, p1), (a0, a1) = t.polar_deg, t.azimuth_deg
                side = np.linspace(0.0, 1.0, 25)
                corners = ([(p0 + (p1 - p0) * s, a0) for s in side] + [(p1, a0 + (a1 - a0) * s) for s in side]
                           + [(p1 - (p1 - p0) * s, a1) for s in side] + [(p0, a1 - (a1 - a0) * s) for s in side])
                pts = np.array([sphere_point(pp, aa, R, c) for pp, aa in corners])
                outlines.append((f"target zone: {t.name}", xy(pts), {"line": {"color": "#27ae60", "dash": "dash"}}))
    drawn = [xy([e.data["position_mm"] for e in shots])] if shots else []
    drawn += [o[1] for o in outlines]
    half = max([float(np.abs(d).max()) for d in drawn if len(d)] + [2.0]) + 1.0
    if zones is not None:  # the large vessels, forbidden: the zones' own vessel map sampled on the map's grid
        n = 241
        g = np.linspace(-half, half, n)
        gx, gy = np.meshgrid(g, g)
        pts = _from_map(np.column_stack([gx.ravel(), gy.ravel()]), fovea, c, R)
        from render.eye import retina_uv

        q = (pts - c) / R
        uv = retina_uv(np.arccos(np.clip(-q[:, 2], -1.0, 1.0)), np.arctan2(q[:, 1], q[:, 0]))
        size = zones.vessels.shape[0]
        col = np.clip(np.round(uv[:, 0] * size - 0.5), 0, size - 1).astype(int)
        row = np.clip(np.round((1 - uv[:, 1]) * size - 0.5), 0, size - 1).astype(int)
        mask = zones.vessels[row, col].reshape(n, n)
        fig.add_heatmap(x=g.tolist(), y=g.tolist(), z=mask.astype(np.uint8), zmin=0, zmax=1, showscale=False,
                        colorscale=[[0, "rgba(0,0,0,0)"], [1, "rgba(123,36,28,0.55)"]], hoverinfo="skip",
                        name="large vessels (forbidden)", showlegend=True)
    for name, pts, style in outlines:
        fig.add_scatter(x=pts[:, 0].tolist(), y=pts[:, 1].tolist(), mode="lines", name=name, hoverinfo="name",
                        **style)
    for grade in ("barely_visible", "light", "moderate", "intense", "none"):
        mine = [e for e in shots if e.data["grade"] == grade]
        if not mine:
            continue
        p = xy([e.data["position_mm"] for e in mine])
        fig.add_scatter(x=p[:, 0].tolist(), y=p[:, 1].tolist(), mode="markers",
                        name=f"burns: {grade.replace('_', ' ')}",
                        marker={"size": 8, "color": GRADE_COLOURS[grade], "line": {"color": "#555", "width": 1}},
                        text=[f"shot {e.data['shot']} at {e.t:.2f} s: {grade}, {e.data['diameter_um']:.0f} um, "
                              f"{e.data['zone']}, RPE +{e.data['peak_rise_k']:.0f} K" for e in mine],
                        hoverinfo="text")
    keys = [e for e in shots if _key(e)]
    if keys:
        p = xy([e.data["position_mm"] for e in keys])
        fig.add_scatter(x=p[:, 0].tolist(), y=p[:, 1].tolist(), mode="markers", name="key moments",
                        marker={"size": 12, "symbol": "x-open", "color": "#4aa3ff", "line": {"width": 2}},
                        text=[f"{e.t:.2f} s: {KEY_EVENTS[e.kind](e.data)}" for e in keys], hoverinfo="text")
    axis = {"gridcolor": "rgba(255,255,255,0.12)", "zeroline": False, "range": [-half, half]}
    fig.update_layout(title=title or "the burns on the fundus, about the fovea", height=480, width=600,
                      xaxis={**axis, "title": "mm along the retina from the fovea (x)"},
                      yaxis={**axis, "title": "mm along the retina from the fovea (y)", "scaleanchor": "x"},
                      plot_bgcolor="#3b1d14", legend={"font": {"size": 11}})
    return fig


def _moments(rec, out_dir: Path, checked: FileCheck, exercise=None) -> dict:
    import plotly.graph_objects as go

    from training.session_data import read_session

    out = {"id": rec.id, "exercise": rec.exercise, "score": rec.scores[-1].score if rec.scores else 0.0,
           "error": None, "events": [], "plot": "", "snapshots": []}
    path = Path(rec.path)
    if not checked.ok:
        out["error"] = checked.note
        return out
    try:
        session = read_session(path)
    except OSError as e:
        out["error"] = f"{path}: cannot be read ({e.strerror or e})"
        return out
    events = [e for e in session.data.events if _key(e)]
    out["events"] = [{"t": e.t, "what": KEY_EVENTS[e.kind](e.data)} for e in events]
    out["snapshots"] = _snapshots(rec, [e.t for e in events if e.kind != "target_reached"], out_dir)
    # the slit lamp's session: no tool, the burns on the fundus (with the zones and targets, even before a first burn)
    if (exercise is not None and exercise.mode == "photocoagulation"
            or any(e.kind in ("laser_shot", "laser_exercise_start") for e in session.data.events)):
        fig = fundus_map(session.data.events, exercise, f"session {rec.id}: the burns on the fundus, about the fovea")
        out["plot"] = fig.to_html(full_html=False, include_plotlyjs=False, div_id=f"moments-{rec.id}")
        return out
    p = session.data.poses
    fig = go.Figure()
    fig.add_scatter(x=p.tool[:, 0], y=p.tool[:, 1], mode="lines", name="tool tip (eye frame)")
    if len(p.t):
        import numpy as np

        marks = [(e, int(np.clip(np.searchsorted(p.t, e.t), 0, len(p.t) - 1))) for e in events]
        fig.add_scatter(x=[p.tool[i, 0] for _, i in marks], y=[p.tool[i, 1] for _, i in marks], mode="markers",
                        text=[KEY_EVENTS[e.kind](e.data) for e, _ in marks], name="key moments")
    fig.update_layout(title=f"session {rec.id}: the tool tip seen from the microscope", xaxis_title="x mm",
                      yaxis_title="y mm", height=360, width=520, yaxis_scaleanchor="x")
    out["plot"] = fig.to_html(full_html=False, include_plotlyjs=False, div_id=f"moments-{rec.id}")
    return out


def write_report(records, actor, users, out_dir: Path, curriculum: dict, xapi: bool = False) -> Report:
    """Write ``out_dir/index.html`` (and ``plotly.min.js``; with ``xapi``, ``xapi.json``) for ``users`` (the records'
    ``User`` rows the actor may see), each session file checked against its recorded SHA-256 first."""
    import jinja2
    import plotly.graph_objects as go
    from plotly.offline import get_plotlyjs

    from training.curriculum import available

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "plotly.min.js").write_text(get_plotlyjs(), encoding="utf-8")
    all_sessions = records.sessions(users)
    report = Report(out_dir / "index.html")
    page_users = []
    for u in users:
        mine = [s for s in all_sessions if s.user_id == u.id and s.scores]
        files = {s.id: check_file(s) for s in mine}
        report.checked += len(files)
        report.tampered += [f.note for f in files.values() if f.state == "tampered"]
        report.missing += [f.note for f in files.values() if f.state in ("missing", "unreadable")]
        by_ex: dict[str, list] = {}
        for s in mine:
            by_ex.setdefault(s.exercise, []).append(s)
        plots = []
        for name, ss in by_ex.items():
            fig = go.Figure()
            fig.add_scatter(x=[s.recorded.isoformat() for s in ss], y=[s.scores[-1].score for s in ss],
                            mode="lines+markers", name=name)
            ex = curriculum.get(name)
            if ex is not None:
                fig.add_hline(y=ex.pass_score, line_dash="dot", annotation_text="pass")
            fig.update_layout(title=f"{u.name}: {ex.title if ex else name}", yaxis_title="score (0-100)",
                              yaxis_range=[0, 100], height=320, width=640)
            plots.append(fig.to_html(full_html=False, include_plotlyjs=False, div_id=f"scores-{u.name}-{name}"))
        progress = []
        for name, ex in curriculum.items():
            ss = by_ex.get(name, [])
            scores = [s.scores[-1].score for s in ss]
            passed = any(s.scores[-1].passed for s in ss)
            if not available(ex):
                status, css = "not available yet", "na"
            elif passed:
                status, css = "passed", "pass"
            elif ss:
                status, css = "not passed yet", "fail"
            else:
                status, css = "not started", "na"
            progress.append({"name": name, "title": ex.title, "sessions": len(ss), "best": max(scores, default=None),
                             "last": scores[-1] if scores else None, "pass_score": ex.pass_score, "status": status,
                             "css": css})
        results = {s.id: _result(s.scores[-1], _why_incomplete(s, files[s.id], curriculum.get(s.exercise))
                                 if _result(s.scores[-1])[0] == "incomplete" else None) for s in mine}
        sessions = [{"id": s.id, "recorded": f"{s.recorded:%Y-%m-%d %H:%M:%S}", "exercise": s.exercise,
                     "score": s.scores[-1].score, "passed": s.scores[-1].passed,
                     "result": results[s.id][0], "result_css": results[s.id][1],
                     "file": files[s.id].state, "file_note": files[s.id].note,
                     "lost": _lost(s.exercise, s.scores[-1])}
                    for s in mine]
        moments = [_moments(s, out_dir, files[s.id], curriculum.get(s.exercise)) for s in mine[-MOMENTS:]]
        bad = {state: sum(f.state == state for f in files.values()) for state in ("tampered", "missing",
                                                                                   "unreadable")}
        expert = next((x.name for x in records.users() if x.id == u.expert_id), None) if u.expert_id else None
        page_users.append({"name": u.name, "role": u.role, "expert": expert, "progress": progress, "plots": plots,
                           "sessions": sessions, "moments": moments, "files_checked": len(files), "bad_files": bad,
                           "incomplete": sum(row["result"].startswith("incomplete") for row in sessions)})
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"),
                             autoescape=jinja2.select_autoescape(["html", "j2"]))
    title = users[0].name if len(users) == 1 else f"{actor.name}'s students"
    html = env.get_template("report.html.j2").render(
        title=title, made=f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC", actor=actor.name, db=records.url,
        users=page_users, checked=report.checked, tampered=report.tampered, missing=report.missing)
    report.page.write_text(html, encoding="utf-8")
    if xapi:
        from training.xapi import statements

        titles = {n: e.title for n, e in curriculum.items()}
        (out_dir / "xapi.json").write_text(json.dumps(statements([s for s in all_sessions if s.scores], titles),
                                                      indent=1), encoding="utf-8")
    return report
