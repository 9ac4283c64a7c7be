"""The curriculum: the shipped exercises load; bad exercise files are refused in one line naming the file and key;
exercises whose mode or stage is not built are listed and refused, not hidden."""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest

from training.curriculum import (
    CURRICULUM_DIR,
    available,
    check_available,
    exercise_sha256,
    find_exercise,
    load_curriculum,
    load_exercise,
    parse_exercise,
)
from training.errors import CurriculumError, UnavailableExercise

GOOD = (CURRICULUM_DIR / "01_navigation.toml").read_text()

ISSUE_EXERCISES = {"navigation", "forceps", "erm_peel", "ilm_peel", "core_vitrectomy", "pvd_induction",
                   "peripheral_shaving", "endolaser_retinopexy", "slit_lamp_barrage", "panretinal_laser"}


def test_the_shipped_curriculum():
    c = load_curriculum()
    assert set(c) == ISSUE_EXERCISES
    assert list(c) == sorted(c, key=lambda n: c[n].order)
    for ex in c.values():
        total = sum(cat.weight for cat in ex.categories)
        assert total > 0 and all(cat.source for cat in ex.categories), ex.name
        assert all(p.source for p in ex.penalties), ex.name


def test_unbuilt_exercises_are_listed_and_refused():
    c = load_curriculum()
    laser_built = importlib.util.find_spec("ocusim.modes.photocoagulation") is not None
    for name in ("slit_lamp_barrage", "panretinal_laser"):
        assert available(c[name]) == laser_built
        assert c[name].laser_exercise.endswith(".toml")
    with pytest.raises(UnavailableExercise, match=r"^exercise 'ilm_peel': not available yet: needs the "
                                                  r"stain stage \(ocusim/stages/stain.py\), not built"):
        check_available(c["ilm_peel"])
    with pytest.raises(UnavailableExercise, match=r"needs the stain stage \(ocusim/stages/stain.py\)"):
        check_available(c["ilm_peel"])
    with pytest.raises(UnavailableExercise, match=r"needs the hyaloid stage"):
        check_available(c["pvd_induction"])
    for name in ("navigation", "forceps", "erm_peel", "core_vitrectomy", "peripheral_shaving",
                 "endolaser_retinopexy"):
        check_available(c[name])
    from training.exercise_run import start_exercise

    with pytest.raises(UnavailableExercise, match="ilm_peel"):
        start_exercise("ilm_peel")
    with pytest.raises(CurriculumError, match=r"exercise 'nope': not in the curriculum \(known: navigation, "):
        find_exercise("nope", c)


def test_a_laser_exercise_names_its_targets_file(tmp_path):
    text = (CURRICULUM_DIR / "09_slit_lamp_barrage.toml").read_text()
    f = tmp_path / "x.toml"
    f.write_text(text.replace('exercise = "laser/slit_lamp_barrage.toml"\n', ""))
    with pytest.raises(CurriculumError, match=r"x.toml: \[laser\] exercise: missing: the photocoagulation mode's"):
        load_exercise(f)
    f.write_text(text.replace("laser/slit_lamp_barrage.toml", "laser/none.toml"))
    with pytest.raises(CurriculumError, match=r"x.toml: \[laser\] exercise = 'laser/none.toml': no such file"):
        load_exercise(f)
    (tmp_path / "bad.toml").write_text('name = "b"\nduration_s = 10.0\ncolour = 1\n')
    f.write_text(text.replace("laser/slit_lamp_barrage.toml", "bad.toml"))
    with pytest.raises(CurriculumError, match=r"x.toml: \[laser\] exercise: .*bad.toml.*colour"):
        load_exercise(f)


def _bad(text, match):
    with pytest.raises(CurriculumError, match=match) as e:
        parse_exercise(text, "ex.toml")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("edit, match", [
    (lambda s: "colour = 'red'\n" + s, r"^ex.toml: colour: unknown key \(known: name, "),
    (lambda s: s.replace("radius_mm = 0.4", "radius_mm = 0.4\nwidth = 1", 1),
     r"^ex.toml: \[\[targets\]\] #0 width: unknown key \(known: "),
    (lambda s: s.replace('metric = "task_time_s"', 'metric = "speed"'),
     r"rules\[0\] metric = 'speed': unknown metric \(known: task_time_s, "),
    (lambda s: s.replace("weight = 40.0", 'weight = "heavy"'), r"#0 weight = 'heavy': expected a number"),
    (lambda s: s.replace("weight = 40.0", "weight = -1.0"), r"#0 weight = -1: must be in \(0, 1000\]"),
    (lambda s: s.replace('mode = "vitrectomy"', 'mode = "cataract"'), r"mode = 'cataract': must be one of"),
    (lambda s: s.replace("height_mm = 0.6", "height_mm = 12.5", 1),
     r"\[targets\] #0\] height_mm = 12.5: out of range|height_mm = 12.5"),
    (lambda s: s.replace("height_mm = 0.6", "height_mm = 12.0", 1),
     r"\[\[targets\]\] #0 height_mm = 12: unreachable: the point would be past the eye's centre"),
    (lambda s: s.replace('metric = "retinal_breaks"', 'metric = "retinal_contact_time_s"'),
     r"metric = 'retinal_contact_time_s': already scored in a category"),
    (lambda s: s.replace('{ metric = "targets_reached_share", full = 1.0, zero = 0.0 }',
                         '{ metric = "tears", full = 0.0, zero = 3.0 }'),
     r"the exercise has targets but no rule scores targets_reached_share"),
    (lambda s: s.replace("full = 1.0, zero = 0.0", "full = 1.0, zero = 1.0"), r"zero = 1: must differ from full"),
    (lambda s: s.replace("[config]\n", "[config]\nloop = { camera_hz = -5.0 }\n"), r"\[config\].*camera_hz"),
    (lambda s: s.replace('name = "navigation"', 'name = "Navigation!"'), r"name = 'Navigation!': 1-64 characters"),
    (lambda s: s.replace("[pass]\nscore = 70.0", "[pass]\nscore = 170.0"), r"\[pass\] score = 170: must be in"),
    (lambda s: s.replace("[pass]", "[pass]\nmood = 1"), r"\[pass\] mood: unknown key"),
    (lambda s: s + "\n[laser]\nwanted_grades = ['scorched']\n", r"\[laser\] wanted_grades\[0\] = 'scorched'"),
    (lambda s: s.replace("duration_s = 30.0", ""), r"^ex.toml: duration_s: missing$"),
    (lambda s: s + "\n[[[", r"^ex.toml: not TOML"),
    (lambda s: s.replace('void_without = "target achievement"', 'void_without = "luck"', 1),
     r"#1 void_without = 'luck': not another category of the exercise"),
])
def test_bad_exercise_files(edit, match):
    _bad(edit(GOOD), match)


def test_a_target_beyond_the_instrument_is_unreachable():
    from mechanical.rig import default_rig

    rig = default_rig()
    short = dataclasses.replace(rig.instruments["vitrector"], length_mm=10.0)
    rig = dataclasses.replace(rig, instruments={**rig.instruments, "vitrector": short})
    import numpy as np

    # the first target: 0.6 mm above the posterior pole; the tool trocar from the rig
    reach = np.linalg.norm(np.array([0.0, 0.0, -(rig.eye_radius_mm - 0.6)]) - rig.trocars["tool"])
    with pytest.raises(CurriculumError, match=rf"\[\[targets\]\] #0: unreachable: {reach:.1f} mm from the tool "
                                              r"trocar, beyond the vitrector's 10 mm"):
        parse_exercise(GOOD, "ex.toml", rig)


def test_files_named_in_errors(tmp_path):
    with pytest.raises(CurriculumError, match=r"nothere.toml: no such exercise file"):
        load_exercise(tmp_path / "nothere.toml")
    (tmp_path / "a.toml").write_text(GOOD)
    (tmp_path / "b.toml").write_text(GOOD)
    with pytest.raises(CurriculumError, match=r"b.toml: name = 'navigation': also the name of .*a.toml"):
        load_curriculum(tmp_path)


def test_exercise_check_command(tmp_path, user_env, cli):
    bad = tmp_path / "bad.toml"
    bad.write_text("extra = 1\n" + GOOD)
    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    code, out, err = cli("exercise", "check", bad)
    assert code == 1 and err.startswith(f"ocusim: error: {bad}: extra: unknown key (known: name, title")
    assert len(err.strip().splitlines()) == 1
    from training.records import open_records

    r = open_records()
    assert [(a.user, a.action, a.allowed) for a in r.audit_log()][-1] == ("root", "exercise.check", False)
    r.close()
    code, out, err = cli("exercise", "check", CURRICULUM_DIR / "01_navigation.toml")
    assert code == 0 and "exercise navigation (vitrectomy, 4 targets" in out
    code, out, _ = cli("exercise", "list")
    lines = dict(line.split("\t")[0:3:2] for line in out.strip().splitlines())
    assert set(lines) == ISSUE_EXERCISES and lines["ilm_peel"] == "not available yet"


def _custom_barrage(folder, laser_duration: float = 5.0):
    """The slit-lamp barrage as an expert adds it: named ``barrage_custom``, its laser exercise file
    ``laser/short.toml`` beside it (named relative to it) lasting ``laser_duration`` s."""
    (folder / "laser").mkdir(parents=True)
    laser = (CURRICULUM_DIR / "laser" / "slit_lamp_barrage.toml").read_text()
    assert "\nduration_s = 60.0\n" in laser
    (folder / "laser" / "short.toml").write_text(laser.replace("\nduration_s = 60.0\n",
                                                               f"\nduration_s = {laser_duration}\n"))
    text = (CURRICULUM_DIR / "09_slit_lamp_barrage.toml").read_text()
    text = text.replace('name = "slit_lamp_barrage"', 'name = "barrage_custom"')
    text = text.replace('exercise = "laser/slit_lamp_barrage.toml"', 'exercise = "laser/short.toml"')
    (folder / "barrage_custom.toml").write_text(text)
    return folder / "barrage_custom.toml"


def test_an_added_exercise_holds_its_laser_file(db_url, user_env, tmp_path, cli, monkeypatch):
    """``exercise add`` keeps what ``check`` validated, self-contained: the laser exercise file (named relative to
    the exercise file) is held in the records' text and hashed with it, so that another machine sharing the records,
    without the file, lists, runs and replays the exercise, and an edit of the file changes nothing."""
    import hashlib
    import shutil

    from training.records import open_records

    monkeypatch.chdir(tmp_path)
    _custom_barrage(tmp_path / "ex")
    short = (tmp_path / "ex" / "laser" / "short.toml").read_text()
    db = ["--db", db_url]
    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", *db, stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", *db, stdin="rootpass1\n")[0] == 0
    assert cli("user", "add", "eve", "--role", "expert", "--password-stdin", *db, stdin="evepass12\n")[0] == 0
    assert cli("login", "eve", "--password-stdin", *db, stdin="evepass12\n")[0] == 0
    code, out, err = cli("exercise", "check", "ex/barrage_custom.toml", *db)
    assert code == 0 and ": ok, available" in out, err
    code, out, err = cli("exercise", "add", "ex/barrage_custom.toml", *db)
    assert code == 0 and "added to the records" in out, err
    (tmp_path / "ex" / "laser" / "short.toml").write_text(short.replace("duration_s = 5.0", "duration_s = 50.0"))
    r = open_records(db_url)
    try:
        text = r.exercise_texts()["barrage_custom"]
    finally:
        r.close()
    held = parse_exercise(text, "records: exercise barrage_custom")
    assert held.laser_text == short and held.context.duration_s == 5.0  # as added, not as edited after
    assert exercise_sha256(held) == hashlib.sha256(text.encode()).hexdigest() and short in text
    # another machine: the same records, no exercise folder, another data folder
    shutil.rmtree(tmp_path / "ex")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "elsewhere"))
    code, out, err = cli("exercise", "list", *db)
    assert code == 0 and "barrage_custom\tphotocoagulation\tavailable\t" in out and err == "", err
    code, out, err = cli("exercise", "show", "barrage_custom", *db)
    assert code == 0 and "ring_coverage" in out, err
    session = tmp_path / "custom.mcap"
    code, out, err = cli("run", "--mode", "photocoagulation", "--exercise", "barrage_custom", "--script",
                         "--no-render", "--duration", "1", "--session", session, "--quiet", *db)
    assert code == 0, err
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "third"))  # replayed where no copy of the file was made
    code, _, err = cli("session", "replay", session, "--check", "--quiet")
    assert code == 0, err


def test_a_record_that_cannot_load_leaves_the_curriculum_working(user_env, tmp_path, cli):
    """An exercise kept in the records that cannot be loaded (added before the records held its laser file: its
    relative path no longer resolves) is left out and named in a note; the other exercises list, run, report and
    rescore as before."""
    from ocusim.commands.run import _exercise
    from ocusim.config import Config
    from training.auth import hash_password
    from training.records import open_records

    r = open_records()
    r.add_user("root", "admin", hash_password("rootpass1"))
    eve = r.add_user("eve", "expert", hash_password("evepass12"))
    old = _custom_barrage(tmp_path / "ex").read_text()  # the text as `exercise add` kept it before
    r.put_exercise("barrage_custom", old, "0" * 64, eve)
    r.close()
    assert cli("login", "eve", "--password-stdin", stdin="evepass12\n")[0] == 0
    code, out, err = cli("exercise", "list")
    assert code == 0 and "slit_lamp_barrage\tphotocoagulation\tavailable" in out and "barrage_custom" not in out
    assert err.startswith("ocusim: note: records: exercise barrage_custom: [laser] exercise = 'laser/short.toml': "
                          "no such file") and "left out of the curriculum" in err and err.count("\n") == 1, err
    code, out, err = cli("exercise", "show", "navigation")
    assert code == 0 and "navigation" in out, err
    code, _, err = cli("exercise", "show", "barrage_custom")
    assert code == 1 and err.count("\n") == 1 and "'laser/short.toml': no such file" in err, err

    class Args:
        db, exercise, mode = None, "slit_lamp_barrage", "photocoagulation"

    assert _exercise(Args, Config(), tmp_path / "unused.mcap").plan.exercise.name == "slit_lamp_barrage"
    code, out, err = cli("report", "--out", tmp_path / "report")
    assert code == 0, err
    code, out, err = cli("rescore", "--serial")
    assert code == 0, err


def test_run_of_a_broken_record_says_why(user_env, tmp_path, cli):
    """``ocusim run --exercise NAME`` of an exercise the records hold but the curriculum leaves out (its laser file no
    longer resolves) says that its record is broken and the curriculum's reason, not "not in the curriculum"."""
    from training.auth import hash_password
    from training.curriculum import curriculum_with
    from training.records import open_records

    r = open_records()
    r.add_user("root", "admin", hash_password("rootpass1"))
    eve = r.add_user("eve", "expert", hash_password("evepass12"))
    r.put_exercise("barrage_custom", _custom_barrage(tmp_path / "ex").read_text(), "0" * 64, eve)
    why = curriculum_with(r.exercise_texts()).broken["barrage_custom"]  # the curriculum's own note
    r.close()
    assert "laser/short.toml" in why
    assert cli("login", "eve", "--password-stdin", stdin="evepass12\n")[0] == 0
    session = tmp_path / "s.mcap"
    code, out, err = cli("run", "--mode", "photocoagulation", "--exercise", "barrage_custom", "--script",
                         "--no-render", "--duration", "1", "--session", session, "--quiet")
    assert code == 1 and err.count("\n") == 1 and "not in the curriculum" not in err, err
    assert err.startswith("ocusim: error: --exercise barrage_custom: its record in the training records is broken")
    assert why in err and "ocusim exercise add" in err and not session.exists()


@pytest.mark.parametrize("name", ["09_slit_lamp_barrage", "10_panretinal_laser"])
def test_exercise_check_of_a_laser_exercise_says_what_its_laser_file_asks(tmp_path, user_env, cli, name):
    """A photocoagulation exercise has no point targets: ``exercise check`` prints its laser exercise file's targets
    (a barrage's ring, a panretinal sector) and the zones to spare, as that file writes them, not "0 targets"; and
    ``show`` lists them."""
    import tomllib

    path = CURRICULUM_DIR / f"{name}.toml"
    laser = tomllib.loads((path.parent / tomllib.loads(path.read_text())["laser"]["exercise"]).read_text())
    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    code, out, err = cli("exercise", "check", path)
    assert code == 0 and out.count("\n") == 1 and ": ok, available" in out, err
    assert "0 targets" not in out and f"{len(laser['targets'])} laser target" in out, out
    for t in laser["targets"]:
        if t["kind"] == "barrage":
            want = (f"barrage {t['name']}: a ring of burns of radius {t['ring_radius_mm']:g} mm round the break at "
                    f"{t['polar_deg']:g} deg from the pole, azimuth {t['azimuth_deg']:g} deg, in a band "
                    f"{t['band_mm']:g} mm wide")
        else:
            (p0, p1), (a0, a1) = t["polar_deg"], t["azimuth_deg"]
            want = (f"panretinal {t['name']}: burns spread over {p0:g}-{p1:g} deg from the pole, azimuth {a0:g} to "
                    f"{a1:g}")
        assert want in out, out
    fovea, disc, vessels = laser["fovea"]["radius_mm"], laser["disc"]["radius_mm"], laser["vessels"]["min_width_um"]
    assert (f"sparing the fovea ({fovea:g} mm), the optic disc ({disc:g} mm) and vessels wider than {vessels:g} µm, "
            f"{laser['duration_s']:g} s a run") in out
    code, shown, err = cli("exercise", "show", tomllib.loads(path.read_text())["name"])
    assert code == 0, err
    assert sum(line.startswith("  laser target ") for line in shown.splitlines()) == len(laser["targets"]), shown

