"""Every key of a rig file, a maneuver file and the ``[sensor]`` table: a wrong type and an out-of-range value each
raise one error whose one-line message names the file and the key (table-driven)."""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import pytest

from mechanical.errors import MechanicalError
from mechanical.maneuvers import ManeuverError, load_maneuver
from mechanical.rig import RigError, default_rig_path, load_rig
from mechanical.settings import SettingsError
from mechanical.virtual_cameras import SensorSpec, load_sensor


def _set_key(text: str, table: str, key: str, value: str, nth: int = 0) -> str:
    """``text`` with ``key = ...`` of the ``nth`` ``[table]`` (or ``[[table]]``) section set to ``value``, or added
    to it where the section lacks the key."""
    lines = text.split("\n")
    headers = [i for i, line in enumerate(lines) if line.strip() in (f"[{table}]", f"[[{table}]]")]
    start = headers[nth] + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("[")), len(lines))
    for i in range(start, end):
        if re.match(rf"{re.escape(key)}\s*=", lines[i]):
            lines[i] = f"{key} = {value}"
            break
    else:
        lines.insert(start, f"{key} = {value}")
    return "\n".join(lines)


def _assert_names(err: pytest.ExceptionInfo, path: Path, *names: str) -> None:
    message = str(err.value)
    assert "\n" not in message, message
    assert str(path) in message, message
    for name in names:
        assert name in message, message
    assert isinstance(err.value, MechanicalError)


# --- rig.toml -----------------------------------------------------------------------------------------------------

# (table, key, wrong type, out of range): values as TOML text. The out-of-range values break what the rig file
# documents (README *Files*, mechanical.rig): lengths > 0, LEDs and trocars on the eye sphere, LEDs on the equator,
# gimbal stops within a quarter turn, a cone half-angle within pi, a tilt within +-pi/2, a shaft thinner than the eye,
# a jaw or port within the shaft, known instrument kinds, the light pipe in the light trocar, existing model files.
RIG_CASES = [
    ("eye", "radius_mm", '"12"', "-12.0"),
    ("eye", "center_mm", '"origin"', "[nan, 0.0, 0.0]"),
    ("gimbal", "stiffness_nmm_per_rad", '"stiff"', "[30.0, -1.0, 20.0]"),
    ("gimbal", "damping_nmms_per_rad", "true", "[-0.1, 0.48, 0.3578]"),
    ("gimbal", "inertia_kgmm2", "[3.0, 3.0]", "[0.0, 3.0, 2.5]"),
    ("gimbal", "limits_rad", '"tight"', "[0.35, 0.35, 4.0]"),
    ("leds", "eye_a", '"front"', "[18.0, -8.5, 0.0]"),
    ("leds", "eye_b", '[1.0, 2.0, "3"]', "[-8.485281, -8.485281, 3.0]"),
    ("leds", "emission_half_angle_rad", '"wide"', "4.0"),
    ("leds", "tilt_rad", "[1.0]", "2.0"),
    ("trocars", "light", '"here"', "[0.0, 0.0, 20.0]"),
    ("trocars", "tool", "nan", "[0.0, 0.0, 0.0]"),
    ("mount", "light", "1", '"vitrector"'),
    ("mount", "tool", "false", '"scalpel"'),
    ("instruments.forceps", "kind", "3", '"laser"'),
    ("instruments.forceps", "length_mm", '"32"', "-32.0"),
    ("instruments.forceps", "radius_mm", "[0.32]", "12.0"),
    ("instruments.forceps", "jaw_length_mm", '"1.2"', "40.0"),
    ("instruments.vitrector", "port_offset_mm", "{ mm = 0.3 }", "-0.3"),
    ("instruments.light_pipe", "length_mm", "inf", "0.0"),
]


@pytest.fixture
def rig_copy(tmp_path: Path) -> Path:
    d = tmp_path / "rig"
    shutil.copytree(default_rig_path().parent, d)
    return d / "rig.toml"


@pytest.mark.parametrize("kind", ["wrong type", "out of range"])
@pytest.mark.parametrize(("table", "key", "wrong", "out"), RIG_CASES, ids=[f"{t}.{k}" for t, k, _, _ in RIG_CASES])
def test_rig_key(rig_copy, table, key, wrong, out, kind):
    rig_copy.write_text(_set_key(rig_copy.read_text(), table, key, wrong if kind == "wrong type" else out))
    with pytest.raises(RigError) as err:
        load_rig(rig_copy)
    _assert_names(err, rig_copy, f"[{table}]", key)


@pytest.mark.parametrize(("key", "wrong", "out"), [
    ("model", "5", '"cameras/9.cameramodel"'),
    ("name", "7", None),  # any string names a camera
])
def test_rig_camera_key(rig_copy, key, wrong, out):
    for value in (wrong, out):
        if value is None:
            continue
        rig_copy.write_text(_set_key(rig_copy.read_text(), "cameras", key, value, nth=1))
        with pytest.raises(RigError) as err:
            load_rig(rig_copy)
        _assert_names(err, rig_copy, "[cameras[1]]", key)


@pytest.mark.parametrize(("table", "text"), [
    ("eye", "eye = 12.0"),
    ("instruments", "[instruments]\nforceps = 3"),
    ("cameras", "cameras = [1, 2]"),
])
def test_rig_table_of_the_wrong_type(rig_copy, table, text):
    doc = rig_copy.read_text()
    if table == "eye":
        doc = doc.replace("[eye]\nradius_mm = 12.0\ncenter_mm = [0.0, 0.0, 0.0]\n", text + "\n")
    elif table == "instruments":
        doc = re.sub(r"\[instruments\.forceps\]\n(.+\n)+", "", doc).replace("[instruments.light_pipe]",
                                                                            text + "\n\n[instruments.light_pipe]")
        doc = doc.replace('tool = "forceps"', 'tool = "vitrector"')
    else:
        doc = doc.split("[[cameras]]")[0] + text + "\n"
    rig_copy.write_text(doc)
    with pytest.raises(RigError) as err:
        load_rig(rig_copy)
    _assert_names(err, rig_copy, table)


@pytest.mark.parametrize("what", ["binary", "directory", "not toml", "empty", "missing"])
def test_rig_file_that_is_no_rig(tmp_path, what):
    path = tmp_path / "rig.toml"
    if what == "binary":
        path.write_bytes(bytes(range(256)) * 4)
    elif what == "directory":
        path.mkdir()
    elif what == "not toml":
        path.write_text("[eye\nradius_mm = 12")
    elif what == "empty":
        path.write_text("")
    with pytest.raises(RigError) as err:
        load_rig(path)
    _assert_names(err, path)


# --- maneuver files -----------------------------------------------------------------------------------------------

MANEUVER = (Path(__file__).parents[1] / "data" / "probe_maneuver.toml").read_text()

# (table or "" for the top level, key, wrong type, out of range), values as TOML text. Ranges: see
# mechanical.maneuvers.load_maneuver and Tremor (tremor >= 0 and small, a band within (0, 100] Hz with low < high,
# times from 0 increasing, eye angles within +-90 deg, finite tips, jaw 0..1).
MANEUVER_CASES = [
    ("", "name", "5", '""'),
    ("", "tool", "3", '""'),
    ("tremor", "tip_rms_mm", '"small"', "-0.01"),
    ("tremor", "eye_rms_rad", "[0.1]", "nan"),
    ("tremor", "band_hz", "6.0", "[12.0, 6.0]"),
    ("keyframes", "t", '"0"', "-1.0"),
    ("keyframes", "eye_deg", "[0.0, 0.0]", "[0.0, 0.0, 120.0]"),
    ("keyframes", "light_tip", '"x"', "[nan, 0.0, 0.0]"),
    ("keyframes", "tool_tip", "[1.0, 2.0, true]", "[inf, 0.0, 0.0]"),
    ("keyframes", "jaw", '"open"', "5"),
]


def _maneuver_text(table: str, key: str, value: str, nth: int = 0) -> str:
    if table == "":
        return re.sub(rf"^{key} = .*$", f"{key} = {value}", MANEUVER, count=1, flags=re.M)
    return _set_key(MANEUVER, table, key, value, nth)


def test_maneuver_fixture_is_valid(tmp_path):
    path = tmp_path / "probe.toml"
    path.write_text(MANEUVER)
    m = load_maneuver(str(path), 12.0)
    assert (m.name, m.tool, m.duration_s) == ("probe", "vitrector", 1.0)


@pytest.mark.parametrize("kind", ["wrong type", "out of range"])
@pytest.mark.parametrize(("table", "key", "wrong", "out"), MANEUVER_CASES,
                         ids=[f"{t or 'top'}.{k}" for t, k, _, _ in MANEUVER_CASES])
def test_maneuver_key(tmp_path, table, key, wrong, out, kind):
    path = tmp_path / "m.toml"
    path.write_text(_maneuver_text(table, key, wrong if kind == "wrong type" else out))
    with pytest.raises(ManeuverError) as err:
        load_maneuver(str(path), 12.0)
    _assert_names(err, path, key, *(["[[keyframes]] #0"] if table == "keyframes" else
                                    ["[tremor]"] if table == "tremor" else []))


@pytest.mark.parametrize(("text", "names"), [
    (_maneuver_text("keyframes", "t", "1.0", nth=1).replace("t = 0.0", "t = 0.5"), ["[[keyframes]] #0", "t"]),
    (_maneuver_text("keyframes", "t", "0.0", nth=1), ["[[keyframes]] #1", "t", "increase"]),
    (_maneuver_text("tremor", "band_hz", "[0.0, 12.0]"), ["[tremor]", "band_hz"]),
    (_maneuver_text("tremor", "band_hz", "[6.0, 12.0, 20.0]"), ["[tremor]", "band_hz"]),
    (_maneuver_text("tremor", "gain", "2.0"), ["[tremor]", "gain", "unknown key"]),
    (_maneuver_text("keyframes", "speed", "2.0"), ["[[keyframes]] #0", "speed", "unknown key"]),
    (MANEUVER.replace("jaw = 0.0\n", "", 1), ["[[keyframes]] #0", "jaw", "missing"]),
    (MANEUVER.replace('tool = "vitrector"\n', ""), ["tool", "missing"]),
    ("keyframe = 3\n" + MANEUVER, ["keyframe", "unknown key"]),
    (MANEUVER.replace("[tremor]", "tremor = 3\n[unused]"), ["tremor"]),
    (MANEUVER.split("[[keyframes]]")[0] + "keyframes = [1, 2]\n", ["keyframes"]),
])
def test_maneuver_structure(tmp_path, text, names):
    path = tmp_path / "m.toml"
    path.write_text(text)
    with pytest.raises(ManeuverError) as err:
        load_maneuver(str(path), 12.0)
    _assert_names(err, path, *names)


@pytest.mark.parametrize("what", ["binary", "directory", "not toml"])
def test_maneuver_file_that_is_no_maneuver(tmp_path, what):
    path = tmp_path / "m.toml"
    if what == "binary":
        path.write_bytes(bytes(range(256)) * 4)
    elif what == "directory":
        path.mkdir()
    else:
        path.write_text("[[keyframes]\nt = 0")
    with pytest.raises(ManeuverError) as err:
        load_maneuver(str(path), 12.0)
    _assert_names(err, path)


# --- [sensor] -----------------------------------------------------------------------------------------------------

# (key, wrong type, out of range): bits 1..16 (uint16 frames), counts and electrons >= 0, sigmas and distances > 0.
SENSOR_CASES = [
    ("bits", 12.5, 17),
    ("gain_e_per_count", "2", 0.0),
    ("background_e", [120.0], -1.0),
    ("read_noise_e", True, math.nan),
    ("psf_sigma_px", "wide", 0.1),
    ("flux_e", None, -60000.0),
    ("tip_flux_ratio", {}, 0.0),
    ("reference_distance_mm", "far", -110.0),
    ("window_radius_px", 5.0, 0),
    ("detect_sigma", "6", math.inf),
    ("spurious_per_frame", [0], -0.5),
    ("spurious_flux_e", "x", 0.0),
]


def test_sensor_cases_cover_every_field():
    from dataclasses import fields

    assert sorted(k for k, _, _ in SENSOR_CASES) == sorted(f.name for f in fields(SensorSpec))


@pytest.mark.parametrize("kind", ["wrong type", "out of range"])
@pytest.mark.parametrize(("key", "wrong", "out"), SENSOR_CASES, ids=[k for k, _, _ in SENSOR_CASES])
def test_sensor_key(key, wrong, out, kind):
    with pytest.raises(SettingsError) as err:
        load_sensor({key: wrong if kind == "wrong type" else out}, "config.toml")
    _assert_names(err, Path("config.toml"), "[sensor]", key)


def test_sensor_table_overlays_the_defaults():
    s = load_sensor({"bits": 10, "psf_sigma_px": 2}, "config.toml")
    assert (s.bits, s.psf_sigma_px, s.full_scale) == (10, 2.0, 1023)
    assert s.flux_e == SensorSpec().flux_e
    with pytest.raises(SettingsError, match=r"config.toml: \[sensor\] exposure_ms: unknown key"):
        load_sensor({"exposure_ms": 1.0}, "config.toml")


# --- issue 11: what the loaders let through before -----------------------------------------------------------------

@pytest.mark.parametrize(("edit", "names"), [
    # an unknown key anywhere is refused, not dropped (a misspelt optional key would vanish without a word)
    (lambda t: "colour = 3\n" + t, ["colour", "unknown table or key"]),
    (lambda t: t.replace("[eye]\n", "[eye]\nradius_mn = 12.0\n"), ["[eye] radius_mn", "unknown key"]),
    (lambda t: _set_key(t, "cameras", "nme", '"left"', nth=1), ["[cameras[1]] nme", "unknown key"]),
    (lambda t: _set_key(t, "instruments.vitrector", "jaw_length_mm", "1.0"),
     ["[instruments.vitrector] jaw_length_mm", "only a forceps has one", "kind = 'vitrector'"]),
    (lambda t: _set_key(t, "instruments.forceps", "kind", '"vitrector"'),
     ["[instruments.forceps] port_offset_mm", "missing key", "kind = 'vitrector'"]),
    (lambda t: _set_key(t, "instruments.light_pipe", "colour", '"red"'), ["[instruments.light_pipe] colour"]),
    (lambda t: _set_key(t, "cameras", "name", '""'), ["[cameras[0]] name = ''"]),
    (lambda t: _set_key(t, "cameras", "name", '"' + "c" * 101 + '"'), ["[cameras[0]] name = 'ccc", "1 to 100"]),
    (lambda t: _set_key(t, "cameras", "model", '""', nth=2), ["[cameras[2]] model = ''"]),
    (lambda t: _set_key(t, "instruments.forceps", "length_mm", "1e300"),
     ["[instruments.forceps] length_mm = 1e+300", "<= 1000"]),
    # positions within a metre; the gimbal within the ranges where its step stays finite (test_gimbal.py)
    (lambda t: _set_key(t, "eye", "center_mm", "[1e300, 0.0, 0.0]"), ["[eye] center_mm", "[-1000, 1000] mm"]),
    (lambda t: _set_key(t, "trocars", "light", "[1001.0, 0.0, 0.0]"), ["[trocars] light", "[-1000, 1000] mm"]),
    (lambda t: _set_key(t, "eye", "radius_mm", "2000.0"), ["[eye] radius_mm = 2000.0", "<= 1000"]),
    (lambda t: _set_key(t, "gimbal", "stiffness_nmm_per_rad", "[30.0, 2e6, 20.0]"),
     ["stiffness_nmm_per_rad", "<= 1e+06"]),
    (lambda t: _set_key(t, "gimbal", "damping_nmms_per_rad", "[0.5, 0.5, 2e6]"), ["damping_nmms_per_rad", "<= 1e+06"]),
    (lambda t: _set_key(t, "gimbal", "inertia_kgmm2", "[3.0, 1e-4, 2.5]"), ["inertia_kgmm2", "[0.001, 1e+06]"]),
    # a cross-key check names both keys: the LED and the sphere it must lie on
    (lambda t: _set_key(t, "eye", "radius_mm", "11.0"), ["[leds] eye_a", "[eye] radius_mm = 11.0"]),
    (lambda t: _set_key(t, "eye", "center_mm", "[0.0, 0.0, 3.0]"),
     ["[leds] eye_a", "[eye] center_mm = [0.0, 0.0, 3.0]"]),
    (lambda t: _set_key(t, "instruments.light_pipe", "kind", '"forceps"').replace(
        "[instruments.light_pipe]\n", "[instruments.light_pipe]\njaw_length_mm = 1.0\n"),
     ["[mount] light", "[instruments.light_pipe] kind = 'forceps'"]),
    # one instrument in both trocars (rig check passed it)
    (lambda t: _set_key(t, "mount", "tool", '"light_pipe"'), ["[mount] tool = 'light_pipe'", "both trocars"]),
    # a quoted key may hold a newline: the message stays one line
    (lambda t: t.replace("[eye]\n", '[eye]\n"radius\\nmm" = 1.0\n'), ["'radius\\nmm'", "unknown key"]),
    # mrcal's own reason quotes the path it was given: cut, so the line stays readable
    (lambda t: _set_key(t, "cameras", "model", '"' + "m" * 5000 + '"'), ["[cameras[0]] model = 'mmm", "characters"]),
])
def test_rig_issue_11(rig_copy, edit, names):
    rig_copy.write_text(edit(rig_copy.read_text()))
    with pytest.raises(RigError) as err:
        load_rig(rig_copy)
    _assert_names(err, rig_copy, *names)
    assert len(str(err.value)) < 600, str(err.value)


def test_a_long_value_is_cut_in_the_message():
    with pytest.raises(SettingsError) as err:
        load_sensor({"flux_e": "x" * 100_000}, "config.toml")
    message = str(err.value)
    # the string's length, not its quoted form's
    assert message.startswith("config.toml: [sensor] flux_e = 'xxxxxxxx") and "(100000 characters)" in message
    assert len(message) < 150, message


def test_maneuver_issue_11(tmp_path, rig):
    from mechanical.maneuvers import MAX_MANEUVER_S
    from mechanical.twin import VirtualRig

    path = tmp_path / "m.toml"
    # the last keyframe at most a day after the first (every physics tick of it is checked before a run)
    path.write_text(_maneuver_text("keyframes", "t", "86400.5", nth=1))
    with pytest.raises(ManeuverError) as err:
        load_maneuver(str(path), 12.0)
    _assert_names(err, path, "[[keyframes]] #1", "t = 86400.5", f"[0, {MAX_MANEUVER_S:g}]")
    # a name is a label of the summary and the recording: 1 to 100 characters (the summary of a 100,000-character one
    # took 80 s to print: rich wraps a long word in quadratic time)
    path.write_text(_maneuver_text("", "name", '"' + "n" * 101 + '"'))
    with pytest.raises(ManeuverError) as err:
        load_maneuver(str(path), 12.0)
    _assert_names(err, path, "name = 'nnn", "1 to 100 characters")
    # a tool the rig has not: the file and the key
    path.write_text(MANEUVER.replace('tool = "vitrector"', 'tool = "laser"'))
    with pytest.raises(ManeuverError) as err:
        VirtualRig(rig, load_maneuver(str(path), 12.0))
    _assert_names(err, path, "tool = 'laser'", "not an instrument of the rig")
    # a tremor of 1 mm RMS takes the tip out of the eye: the message says the tremor is part of it
    path.write_text(_maneuver_text("tremor", "tip_rms_mm", "1.0").replace("[-3.0, 2.0, -6.0]", "[-3.0, 2.0, -11.0]"))
    with pytest.raises(ManeuverError) as err:
        VirtualRig(rig, load_maneuver(str(path), 12.0)).validate()
    _assert_names(err, path, "light_tip", "[[keyframes]] #0", "outside the eye", "[tremor] tip_rms_mm = 1 mm")
