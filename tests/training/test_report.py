"""The HTML report from a few scripted sessions, opened in the system's headless Chromium (Playwright): the plots are
drawn, and the numbers on the page (the table and the plotted points) equal the database's; the xAPI statements."""

from __future__ import annotations

import json
import os
import re
import uuid
from datetime import datetime
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")


def _browser():
    if not CHROMIUM.exists():
        if os.environ.get("OCUSIM_REQUIRE_CHROMIUM") == "1":
            pytest.fail(f"OCUSIM_REQUIRE_CHROMIUM=1 but no {CHROMIUM}")
        pytest.skip(f"no {CHROMIUM} (.ci/run installs chromium)")
    from playwright.sync_api import sync_playwright

    return sync_playwright()


@pytest.fixture
def trained(user_env, tmp_path, write_session, cli):
    """An expert (eve) with a student (sam) who did three navigation sessions and one core vitrectomy."""
    from training.auth import hash_password
    from training.curriculum import find_exercise
    from training.records import open_records, record_session
    from training.scoring import score_session
    from training.session_data import read_session

    r = open_records()
    r.add_user("eve", "expert", hash_password("evepass12"))
    r.add_user("sam", "student", "x", expert="eve")
    r.close()
    sessions = []
    for i, (ex, n_targets) in enumerate([("navigation", 4), ("navigation", 4), ("core_vitrectomy", 3),
                                         ("navigation", 4)]):
        events = [(0.0, "exercise_start", {"exercise": ex, "targets": n_targets})]
        events += [(0.5 + k, "target_reached", {"target": k, "distance_mm": 0.1}) for k in range(1 + i % 4)]
        if i == 1:
            events += [(1.2, "retina_contact_start", {"trocar": "tool", "force_n": 0.004}),
                       (1.5, "retina_contact_end", {"trocar": "tool", "peak_force_n": 0.006, "duration_s": 0.3})]
        if ex == "core_vitrectomy":
            events += [(1.0, "cut", {"elements": 10, "volume_mm3": 12.0, "total_volume_mm3": 12.0})]
        events.sort(key=lambda e: e[0])
        events.append((6.0 - i, "exercise_end", {"exercise": ex, "peeled_fraction": 0.0, "targets_reached": 1}))
        t = [0.1 * k for k in range(50)]
        tool = [[0.05 * k * (i + 1), 0.02 * k, -11.0] for k in range(50)]
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        path = write_session(folder / "session.mcap", events, t, tool)
        if i == 1:  # the run's view wrote microscope snapshots beside its session file
            import cv2
            import numpy as np

            for ts in (1.0, 4.0):
                cv2.imwrite(str(folder / f"snapshot_{ts:.2f}s_left.png"), np.full((48, 64, 3), 40 * ts, np.uint8))
        score = score_session(find_exercise(ex), read_session(path).data).to_json()
        sessions.append(record_session(None, "sam", path, ex, score, "w"))
    assert cli("login", "eve", "--password-stdin", stdin="evepass12\n")[0] == 0
    return sessions


def test_report_in_a_real_browser(trained, cli, tmp_path):
    from training.records import open_records

    out = tmp_path / "report"
    code, stdout, err = cli("report", "sam", "--out", out, "--xapi")
    assert code == 0, err
    r = open_records()
    db = {s.id: s for s in r.sessions()}
    r.close()
    with _browser() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page()
        page.goto((out / "index.html").as_uri())
        page.wait_for_function("document.querySelectorAll('.js-plotly-plot .main-svg').length >= 5", timeout=20000)
        # two exercises' score plots, the last three sessions' key-moment plots: each drawn (an SVG inside)
        plots = page.eval_on_selector_all(".js-plotly-plot", "els => els.map(e => [e.id, !!e.querySelector('svg')])")
        ids = sorted(i for i, drawn in plots if drawn)
        assert ids == sorted(["scores-sam-navigation", "scores-sam-core_vitrectomy",
                              *(f"moments-{i}" for i in sorted(db)[-3:])])
        # the plotted points are the database's scores, in order
        ys = page.evaluate("document.getElementById('scores-sam-navigation').data[0].y")
        nav = [s.scores[-1].score for s in db.values() if s.exercise == "navigation"]
        assert ys == nav
        # the table's numbers
        cells = page.eval_on_selector_all("td.score", "els => els.map(e => [e.dataset.session, e.textContent])")
        assert {int(k): float(v) for k, v in cells} == {i: round(s.scores[-1].score, 2) for i, s in db.items()}
        best = page.text_content("table.progress tr[data-exercise='navigation'] td.best")
        assert float(best) == round(max(nav), 2)
        assert page.text_content("table.progress tr[data-exercise='navigation'] td.sessions") == "3"
        assert page.text_content("table.progress tr[data-exercise='ilm_peel'] td:last-child") == "not available yet"
        # the session with a contact says what it cost, and shows the microscope nearest to the contact (1.2 s)
        touched = page.text_content(f"tr[data-session='{sorted(db)[1]}']")
        assert "retina touched x1: −5.0" in touched
        imgs = page.eval_on_selector_all(f"div.moment[data-session='{sorted(db)[1]}'] img",
                                         "els => els.map(e => [e.getAttribute('src'), e.naturalWidth])")
        assert imgs == [[f"moments/{sorted(db)[1]}_snapshot_1.00s_left.png", 64]]
        browser.close()
    # xAPI 1.0.3 statements: one a session, scaled = raw / 100 within [0, 1], ids UUIDs, ISO 8601 times
    statements = json.loads((out / "xapi.json").read_text())
    assert len(statements) == len(db)
    for st, s in zip(statements, db.values(), strict=True):
        uuid.UUID(st["id"])
        assert st["actor"] == {"objectType": "Agent", "account": {"homePage": "https://ocusim.org", "name": "sam"}}
        assert st["verb"]["id"] == ("http://adlnet.gov/expapi/verbs/passed" if s.scores[-1].passed
                                    else "http://adlnet.gov/expapi/verbs/failed")
        res = st["result"]["score"]
        assert res["raw"] == s.scores[-1].score and res["min"] <= res["raw"] <= res["max"]
        assert res["scaled"] == pytest.approx(res["raw"] / 100, abs=1e-6) and 0 <= res["scaled"] <= 1
        assert re.fullmatch(r"PT\d+(\.\d+)?S", st["result"]["duration"])
        assert datetime.fromisoformat(st["timestamp"]).tzinfo is not None
        assert st["object"]["id"] == f"https://ocusim.org/exercises/{s.exercise}"


def test_expert_report_covers_students_and_refuses_tampered_moments(trained, cli, tmp_path):
    from training.records import open_records

    r = open_records()
    last = r.sessions()[-1]
    r.close()
    p = Path(last.path)
    p.write_bytes(p.read_bytes() + b"\0")
    out = tmp_path / "report"
    assert cli("report", "--out", out)[0] == 0  # an expert's own report: their students
    html = (out / "index.html").read_text()
    assert 'data-user="sam"' in html
    assert f"{p}: changed since it was recorded (SHA-256 differs): tampered, refused" in html
    code, _, err = cli("report", "--out", out)
    assert code == 1 and "--out" in err and "not empty; pass --force" in err


def test_an_admin_s_own_report_says_how_to_report_a_trainee(trained, cli, tmp_path):
    from training.auth import hash_password
    from training.records import open_records

    r = open_records()
    r.add_user("ada", "admin", hash_password("adapass12"))
    r.close()
    assert cli("login", "ada", "--password-stdin", stdin="adapass12\n")[0] == 0
    code, out, err = cli("report", "--out", tmp_path / "own")
    assert code == 0 and out.startswith("report of ada -> "), (out, err)
    assert "the report of ada alone (an admin trains no one): `ocusim report USER`" in err, err
    code, out, err = cli("report", "sam", "--out", tmp_path / "sam")
    assert code == 0 and out.startswith("report of sam -> ") and "note" not in err, (out, err)


def test_a_laser_sessions_moments_map_its_burns_on_the_fundus(user_env, tmp_path, write_session, cli):
    """A photocoagulation session has no tool path (the slit lamp is not a tracked instrument): its key-moment plot
    maps the burns from the shots' own positions on the fundus about the fovea (each at its distance along the retina
    from it, in its direction: worked out here from the events), the burn in the fovea marked there, with the
    exercise's forbidden zones and its target band."""
    import math

    import numpy as np

    from ocusim.laser_exercise import load_exercise
    from training.auth import hash_password
    from training.curriculum import find_exercise
    from training.records import open_records, record_session
    from training.scoring import score_session
    from training.session_data import read_session

    ex = find_exercise("slit_lamp_barrage")
    R = 12.0
    lx = load_exercise(ex.laser_exercise, R, np.zeros(3))
    [target] = lx.targets
    assert lx.fovea == (0.0, 0.0, 0.75)  # at the posterior pole: the map's centre, its x and y the eye frame's
    n = target.center_mm / R
    a = np.cross(n, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    g = target.ring_radius_mm / R
    ring = [R * (math.cos(g) * n + math.sin(g) * (math.cos(f) * a + math.sin(f) * b))
            for f in np.radians(np.arange(0.0, 360.0, 30.0))]

    def shot(k, t, p, zone):
        return (t, "laser_shot", {"shot": k, "pattern": None, "view": "mirror_1", "position_mm": [float(x) for x in p],
                                  "power_mw": 300.0, "duration_ms": 150.0, "spot_um": 200.0, "focus_mm": 0.0,
                                  "beam_um": 216.0, "peak_rise_k": 90.0, "grade": "moderate", "diameter_um": 340.0,
                                  "zone": zone, "reason": None})

    events = [(0.0, "exercise_start", {"exercise": ex.name, "targets": 0})]
    events += [shot(k + 1, 0.5 + 0.65 * k, p, "target") for k, p in enumerate(ring)]
    events += [shot(13, 9.0, [0.0, 0.0, -R], "fovea")]
    events += [(12.0, "exercise_end", {"exercise": ex.name, "peeled_fraction": 0.0, "targets_reached": 0})]
    path = write_session(tmp_path / "laser.mcap", events)  # no /exercise/poses tips: the slit lamp has none
    r = open_records()
    r.add_user("eve", "expert", hash_password("evepass12"))
    r.add_user("sam", "student", "x", expert="eve")
    r.close()
    score = score_session(ex, read_session(path).data).to_json()
    rec_id = record_session(None, "sam", path, ex.name, score, "w")
    assert cli("login", "eve", "--password-stdin", stdin="evepass12\n")[0] == 0
    out = tmp_path / "report"
    code, _, err = cli("report", "sam", "--out", out)
    assert code == 0, err

    def on_map(p):  # the azimuthal equidistant map about the posterior pole, by hand
        p = np.asarray(p, float)
        theta = math.acos(-p[2] / np.linalg.norm(p))
        az = math.atan2(p[1], p[0])
        return R * theta * math.cos(az), R * theta * math.sin(az)

    expected = [on_map(e[2]["position_mm"]) for e in events if e[1] == "laser_shot"]
    with _browser() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page()
        page.goto((out / "index.html").as_uri())
        div = f"moments-{rec_id}"
        page.wait_for_function(f"document.querySelector('#{div} .main-svg') !== null", timeout=20000)
        traces = page.evaluate(f"document.getElementById('{div}').data.filter(t => t.type !== 'heatmap').map("
                               f"t => ({{name: t.name, x: Array.from(t.x), "
                               f"y: Array.from(t.y), text: t.text ? Array.from(t.text) : []}}))")
        # the vessels' map as plotly drew it (its full data: the arrays decoded), texels marked
        vessels = page.evaluate(f"document.getElementById('{div}')._fullData.filter(t => t.type === 'heatmap')"
                                f".map(t => [t.name, Array.from(t.z).reduce((n, r) => n + Array.from(r)"
                                f".filter(v => v > 0).length, 0)])")
        html = page.content()
        browser.close()
    by = {t["name"]: t for t in traces}
    burns = [xy for t in traces if t["name"].startswith("burns") for xy in zip(t["x"], t["y"], strict=True)]
    assert len(burns) == 13
    gap = np.linalg.norm(np.asarray(burns)[:, None] - np.asarray(expected)[None], axis=2)
    assert np.allclose(gap.min(axis=0), 0.0, atol=1e-6) and np.allclose(gap.min(axis=1), 0.0, atol=1e-6)
    # the key moment, the burn in the fovea, where it fell (the map's centre) and said
    keys = by["key moments"]
    assert np.allclose([keys["x"], keys["y"]], [[0.0], [0.0]], atol=1e-6)
    assert len(keys["text"]) == 1 and "laser burn in the fovea" in keys["text"][0]
    assert "t = 9.00 s: laser burn in the fovea" in html
    # the forbidden zones: the fovea's disc 0.75 mm of retina round the map's centre, the optic disc, the vessels
    fovea = np.hypot(by["fovea (forbidden)"]["x"], by["fovea (forbidden)"]["y"])
    assert np.allclose(fovea, 0.75, atol=1e-6)
    assert len(by["optic disc (forbidden)"]["x"]) > 10
    [(name, marked)] = vessels
    assert name == "large vessels (forbidden)" and marked > 100
    # the barrage's band: the ring's burns lie between its two edges, along each burn's direction from the break
    bands = [t for t in traces if t["name"] == "target band: tear"]
    assert len(bands) == 2
    centre = np.array(on_map(target.center_mm))
    for t in bands:
        d = np.hypot(np.array(t["x"]) - centre[0], np.array(t["y"]) - centre[1])
        assert d.min() > 0.5 and d.max() < 2.5  # round the break, near the ring's 1.2 mm


def test_a_photocoagulation_session_without_burns_is_drawn_on_the_fundus(user_env, tmp_path, write_session, cli):
    """A photocoagulation session with no burn: its key moments are the fundus map with the exercise's forbidden
    zones and its target band (there is no tool tip to draw), not an empty plot of the tool tip."""
    from training.auth import hash_password
    from training.curriculum import find_exercise
    from training.records import open_records, record_session
    from training.scoring import score_session
    from training.session_data import read_session

    r = open_records()
    r.add_user("sam", "student", hash_password("sampass12"))
    r.close()
    events = [(0.0, "run_start", {"mode": "photocoagulation", "source": "test"}),
              (0.0, "laser_exercise_start", {"exercise": "barrage", "targets": ["tear"]}),
              (0.0, "exercise_start", {"exercise": "slit_lamp_barrage", "targets": 0}),
              (3.0, "run_end", {"stopped_by": None, "simulated_s": 3.0}),
              (3.0, "exercise_end", {"exercise": "slit_lamp_barrage", "peeled_fraction": 0.0, "targets_reached": 0})]
    path = write_session(tmp_path / "idle.mcap", events)
    ex = find_exercise("slit_lamp_barrage")
    sid = record_session(None, "sam", path, "slit_lamp_barrage", score_session(ex, read_session(path).data).to_json(),
                         "w")
    assert cli("login", "sam", "--password-stdin", stdin="sampass12\n")[0] == 0
    code, _, err = cli("report", "--out", tmp_path / "rep")
    assert code == 0, err
    html = (tmp_path / "rep" / "index.html").read_text()
    plot = html.split(f'id="moments-{sid}"')[1].split("</script>")[0]
    assert "the tool tip seen from the microscope" not in plot
    assert "the burns on the fundus" in plot
    for trace in ("fovea (forbidden)", "optic disc (forbidden)", "large vessels (forbidden)", "target band: tear"):
        assert trace in plot, trace
