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
    with pytest.raises(CurriculumError, match=r"x.toml: \[laser\] exercise: = 'laser/none.toml': no such file"):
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
     r"^ex.toml: \[\[targets\]\] #0\] width: unknown key|ex.toml: \[\[targets\] #0\] width: unknown key"),
    (lambda s: s.replace('metric = "task_time_s"', 'metric = "speed"'),
     r"rules\[0\]: metric: = 'speed': unknown metric \(known: task_time_s, "),
    (lambda s: s.replace("weight = 40.0", 'weight = "heavy"'), r"#0: weight: = 'heavy': expected a number"),
    (lambda s: s.replace("weight = 40.0", "weight = -1.0"), r"#0: weight: = -1: must be in \(0, 1000\]"),
    (lambda s: s.replace('mode = "vitrectomy"', 'mode = "cataract"'), r"mode: = 'cataract': must be one of"),
    (lambda s: s.replace("height_mm = 0.6", "height_mm = 12.5", 1),
     r"\[targets\] #0\] height_mm = 12.5: out of range|height_mm = 12.5"),
    (lambda s: s.replace("height_mm = 0.6", "height_mm = 12.0", 1),
     r"\[\[targets\]\] #0: height_mm = 12: unreachable: the point would be past the eye's centre"),
    (lambda s: s.replace('metric = "retinal_breaks"', 'metric = "retinal_contact_time_s"'),
     r"metric: = 'retinal_contact_time_s': already scored in a category"),
    (lambda s: s.replace('{ metric = "targets_reached_share", full = 1.0, zero = 0.0 }',
                         '{ metric = "tears", full = 0.0, zero = 3.0 }'),
     r"the exercise has targets but no rule scores targets_reached_share"),
    (lambda s: s.replace("full = 1.0, zero = 0.0", "full = 1.0, zero = 1.0"), r"zero: = 1: must differ from full"),
    (lambda s: s.replace("[config]\n", "[config]\nloop = { camera_hz = -5.0 }\n"), r"\[config\].*camera_hz"),
    (lambda s: s.replace('name = "navigation"', 'name = "Navigation!"'), r"name: = 'Navigation!': 1-64 characters"),
    (lambda s: s.replace("[pass]\nscore = 70.0", "[pass]\nscore = 170.0"), r"\[pass\]: score: = 170: must be in"),
    (lambda s: s.replace("[pass]", "[pass]\nmood = 1"), r"\[pass\] mood: unknown key"),
    (lambda s: s + "\n[laser]\nwanted_grades = ['scorched']\n", r"\[laser\] wanted_grades\[0\]: = 'scorched'"),
    (lambda s: s.replace("duration_s = 30.0", ""), r"^ex.toml: duration_s: missing$"),
    (lambda s: s + "\n[[[", r"^ex.toml: not TOML"),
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
