"""The HTML progress report (jinja2 + plotly): per user, the curriculum's progress, scores over time per exercise
(plots), every session with its result (passed, failed, or incomplete: the exercise did not reach its end) and what
cost its points, and the last sessions' key moments (contacts, tears, breaks, burns in forbidden zones, targets
reached) over the tool tip's path read back from the session file. Every session file's SHA-256 is checked first
against the one recorded with it: a tampered or missing file is said on its row and counted in the report's summary,
and its moments are refused."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

__all__ = ["KEY_EVENTS", "MOMENTS", "FileCheck", "Report", "check_file", "write_report"]

MOMENTS = 3  # the last sessions whose key moments are shown
KEY_EVENTS = {"retina_contact_start": lambda d: f"retina touched ({1e3 * d['force_n']:.1f} mN)",
              "retina_contact_end": lambda d: f"contact ended (peak {1e3 * d['peak_force_n']:.1f} mN, "
                                              f"{d['duration_s']:.2f} s)",
              "tear": lambda d: f"membrane tore ({d['length_mm']:.2f} mm)",
              "retinal_break": lambda d: f"retinal break ({d['size_mm']:.2f} mm, {d['region']})",
              "target_reached": lambda d: f"target {d['target']} reached ({d['distance_mm']:.2f} mm)",
              "grasp": lambda d: f"grasp ({d['nodes']} nodes)",
              "laser_shot": lambda d: f"laser burn in the {d['zone']}"}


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


def _result(score) -> tuple[str, str]:
    """A recorded score's result and its CSS class: passed, failed, incomplete (the exercise did not reach its end),
    or, for a score from before completion was scored, failed/passed "(completion not scored: ocusim rescore)"."""
    done = (score.metrics or {}).get("exercise_completed")
    if done is not None and done < 1.0:
        return "incomplete", "fail"
    shown = "passed" if score.passed else "failed"
    if done is None:
        shown += " (completion not scored: ocusim rescore)"
    return shown, "pass" if score.passed else "fail"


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


def _moments(rec, out_dir: Path, checked: FileCheck) -> dict:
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
    events = [e for e in session.data.events if e.kind in KEY_EVENTS
              and not (e.kind == "laser_shot" and e.data.get("zone") not in ("fovea", "disc", "vessel"))]
    out["events"] = [{"t": e.t, "what": KEY_EVENTS[e.kind](e.data)} for e in events]
    out["snapshots"] = _snapshots(rec, [e.t for e in events if e.kind != "target_reached"], out_dir)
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
        sessions = [{"id": s.id, "recorded": f"{s.recorded:%Y-%m-%d %H:%M:%S}", "exercise": s.exercise,
                     "score": s.scores[-1].score, "passed": s.scores[-1].passed,
                     "result": _result(s.scores[-1])[0], "result_css": _result(s.scores[-1])[1],
                     "file": files[s.id].state, "file_note": files[s.id].note,
                     "lost": _lost(s.exercise, s.scores[-1])}
                    for s in mine]
        moments = [_moments(s, out_dir, files[s.id]) for s in mine[-MOMENTS:]]
        bad = {state: sum(f.state == state for f in files.values()) for state in ("tampered", "missing",
                                                                                   "unreadable")}
        expert = next((x.name for x in records.users() if x.id == u.expert_id), None) if u.expert_id else None
        page_users.append({"name": u.name, "role": u.role, "expert": expert, "progress": progress, "plots": plots,
                           "sessions": sessions, "moments": moments, "files_checked": len(files), "bad_files": bad,
                           "incomplete": sum(row["result"] == "incomplete" for row in sessions)})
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
