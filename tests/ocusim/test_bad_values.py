"""Bad values where they enter: every key of the configuration (issue 10's table-driven test), the keys that only make
sense together, every number of the command line, the device, and the outputs (issue 11). Each ends in one line on
stderr naming the file, key or option and what is allowed, never a traceback: exit 1 for a file, a device or an
output, 2 for a command-line value (as argparse's own usage errors).

The config cases are made from the settings' own declarations (``mechanical.settings``): for each key a value of the
wrong type, and for each key with a declared range a value just outside it (or not among its choices, or NaN). A key
without a range (a free text) gets only the wrong type. The rig's and the maneuver's keys are tried in
``tests/mechanical/test_file_keys.py``; mutated files of all three kinds in ``test_fuzz_files.py``.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from biomech import MembraneParams, MembraneSolverParams, VitreousParams
from mechanical.endolaser import EndolaserSettings
from mechanical.virtual_cameras import SensorSpec
from ocusim.cli import main
from ocusim.config import Config, DemoConfig, LoopConfig, RenderConfig
from ocusim.state import ControlValues

SECTIONS = {"loop": LoopConfig, "demo": DemoConfig, "sensor": SensorSpec, "render": RenderConfig,
            "controls": ControlValues, "membrane": MembraneParams, "membrane ": MembraneSolverParams,
            "vitreous": VitreousParams, "endolaser": EndolaserSettings}


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def _wrong_type(default):
    if isinstance(default, bool):
        return "yes"
    if isinstance(default, int | float):
        return "lots"
    if isinstance(default, str):
        return 5
    return "x"


def _outside(f: dataclasses.Field, default):
    rng = f.metadata.get("range")
    if rng is None:
        return None
    if rng.choices is not None:
        return "nonsense" if isinstance(default, str) else None
    if rng.items:
        return [(rng.lo if rng.lo is not None else 0.0) - 1.0]
    if rng.lo is not None:
        return rng.lo - 1 if isinstance(default, int) and not isinstance(default, bool) else rng.lo - 1.0
    if rng.hi is not None:
        return rng.hi + 1 if isinstance(default, int) else rng.hi * 2.0 + 1.0
    return float("nan")


def _cases():
    for section, cls in SECTIONS.items():
        table = section.strip()
        instance = cls()
        for f in dataclasses.fields(cls):
            if f.name.startswith("_"):
                continue
            default = getattr(instance, f.name)
            yield pytest.param(table, f.name, _wrong_type(default), id=f"{table}.{f.name}-type")
            bad = _outside(f, default)
            if bad is not None:
                yield pytest.param(table, f.name, bad, id=f"{table}.{f.name}-range")
            if isinstance(default, float) and not isinstance(default, bool):
                yield pytest.param(table, f.name, float("nan"), id=f"{table}.{f.name}-nan")
    for key, bad in (("device", "tpu"), ("device", 3), ("rig", 7)):
        yield pytest.param(None, key, bad, id=f"{key}-{bad!r}")


@pytest.mark.parametrize(("section", "key", "value"), list(_cases()))
def test_every_config_key(section, key, value, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(f"{key} = {_toml(value)}\n" if section is None else f"[{section}]\n{key} = {_toml(value)}\n")
    code = main(["demo", "--config", str(path), "--out", str(tmp_path / "out"), "--no-render", "--duration",
                 "0.004", "--quiet"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert str(path) in lines[0] and key in lines[0], lines[0]


def test_every_declared_section_is_tried():
    declared = {f.name for f in dataclasses.fields(Config)} - {"sources", "rig", "device"}
    assert declared == {s.strip() for s in SECTIONS}


@pytest.mark.parametrize("content", [b"\x00\x01\xff\xfe binary", None])
def test_a_config_that_is_not_a_text_file(content, tmp_path, capsys):
    path = tmp_path / "c.toml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    code = main(["demo", "--config", str(path), "--out", str(tmp_path / "out"), "--no-render", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and str(path) in err, err


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --- command-line numbers (issue 11) ------------------------------------------------------------------------------

LIVE = ["--camera", "a.avi", "--camera", "b.avi", "--camera", "c.avi"]  # refused before any source is opened

# (command, options, the message after "ocusim: error: "). The ranges are the config keys' the options set (README
# *Files*): a run in (0, a day], a seed of 32 bits, raw frames 0 or >= 0, reflections 0..1000 a frame, rates
# (0, 100 kHz]; a live capture of one exposure or more, its sync tolerance within a second.
OPTION_CASES = [
    ("demo", ["--duration", "1e300"], "--duration 1e+300: out of range: must be in (0, 86400] s (at most a day of "
                                      "simulated time)"),
    ("demo", ["--duration", "86401"], "--duration 86401: out of range: must be in (0, 86400] s"),
    ("demo", ["--duration", "0"], "--duration 0: out of range: must be in (0, 86400] s"),
    ("demo", ["--duration", "-2"], "--duration -2: out of range"),
    ("demo", ["--duration", "nan"], "--duration nan: must be finite, in (0, 86400] s"),
    ("demo", ["--duration", "inf"], "--duration inf: must be finite"),
    ("demo", ["--seed", "-1"], "--seed -1: out of range: must be in [0, 4294967295]"),
    ("demo", ["--seed", str(2**32)], f"--seed {2**32}: out of range: must be in [0, 4294967295]"),
    ("demo", ["--images-every", "-1"], "--images-every -1: out of range: must be in [0, 86400] s (0: no raw frames)"),
    ("record", ["--spurious", "-1"], "--spurious -1: out of range: must be in [0, 1000]"),
    ("record", ["--spurious", "nan"], "--spurious nan: must be finite, in [0, 1000]"),
    ("record", ["--spurious", "5000"], "--spurious 5000: out of range: must be in [0, 1000]"),
    ("record", [*LIVE, "--camera-hz", "0"], "--camera-hz 0: out of range: must be in (0, 100000] Hz"),
    ("record", [*LIVE, "--camera-hz", "-30"], "--camera-hz -30: out of range: must be in (0, 100000] Hz"),
    ("record", [*LIVE, "--camera-hz", "nan"], "--camera-hz nan: must be finite"),
    ("record", [*LIVE, "--camera-hz", "1e6"], "--camera-hz 1e+06: out of range: must be in (0, 100000] Hz"),
    ("record", [*LIVE, "--frames", "0"], "--frames 0: out of range: must be in [1, inf)"),
    ("record", [*LIVE, "--frames", "-3"], "--frames -3: out of range: must be in [1, inf)"),
    ("record", [*LIVE, "--sync-tolerance", "-1"], "--sync-tolerance -1: out of range: must be in [0, 1000] ms"),
    ("record", [*LIVE, "--sync-tolerance", "nan"], "--sync-tolerance nan: must be finite, in [0, 1000] ms"),
    ("record", [*LIVE, "--sync-tolerance", "5000"], "--sync-tolerance 5000: out of range: must be in [0, 1000] ms"),
    ("record", [*LIVE, "--duration", "-1"], "--duration -1: out of range: must be in (0, 86400] s"),
    ("record", [*LIVE, "--images-every", "-1"], "--images-every -1: out of range"),
    # an option of the other way of recording would be ignored without a word
    ("record", ["--camera-hz", "60"], "--camera-hz: only with --camera (live capture)"),
    ("record", ["--frames", "10"], "--frames: only with --camera (live capture)"),
    ("record", ["--sync-tolerance", "2"], "--sync-tolerance: only with --camera (live capture)"),
    ("record", [*LIVE, "--spurious", "2"], "--spurious: not with --camera (the virtual rig)"),
    ("record", [*LIVE, "--seed", "2"], "--seed: not with --camera (the virtual rig)"),
    ("record", [*LIVE, "--maneuver", "peel"], "--maneuver: not with --camera (the virtual rig)"),
    # one source per camera of the rig, as ocusim run asks (it was exit 1, "1 camera sources for a rig of 3 cameras")
    ("record", LIVE[:2], "--camera given once: give it 3 times, one per camera of the rig"),
    # one exposure at the default 250 Hz lasts 1/250 = 0.004 s
    ("demo", ["--duration", "1e-6"], "--duration 1e-06: shorter than one exposure: must be at least 0.004 s (one "
                                     "exposure at [loop] camera_hz = 250 Hz)"),
    ("record", ["--duration", "0.0039"], "--duration 0.0039: shorter than one exposure: must be at least 0.004 s"),
    ("demo", ["--images-every", "0.001"], "--images-every 0.001: shorter than one exposure: 0 (no raw frames) or at "
                                          "least 0.004 s"),
]


@pytest.mark.parametrize(("command", "options", "message"), OPTION_CASES,
                         ids=[f"{c} {' '.join(o[-2:] if o[-1] != 'peel' else o[-2:])}" for c, o, _ in OPTION_CASES])
def test_command_line_numbers(command, options, message, tmp_path, capsys):
    out = tmp_path / ("out" if command == "demo" else "out.mcap")
    code = main([command, "--out", str(out), "--quiet", *(["--no-render"] if command == "demo" else []), *options])
    line = _one_line(capsys)
    assert code == 2, line
    assert line.startswith("ocusim: error: " + message), line
    assert not out.exists()  # refused before any work


# --- run's and calibrate's option values: usage errors, exit 2 (README's exit codes, calibrate's own --help) ------

RUN_OPTION_CASES = [
    (["--emulate", "--faults", "drop=2"], "--faults 'drop=2': a probability must be in [0, 1]"),
    (["--emulate", "--faults", "drop=-0.1"], "--faults 'drop=-0.1': a probability must be in [0, 1]"),
    (["--emulate", "--faults", "foo=0.1"], "--faults 'foo=0.1': unknown fault 'foo' (known: drop,"),
    (["--emulate", "--faults", "drop"], "--faults 'drop': expected key=value"),
    (["--mode", "photocoagulation", "--emulate", "--faults", "flip=2"], "--faults 'flip=2': a probability"),
    # an empty URL would have run the virtual rig instead, without a word
    (["--link", ""], "--link '': name the port or pyserial URL to read"),
]


@pytest.mark.parametrize(("options", "message"), RUN_OPTION_CASES, ids=[" ".join(o) for o, _ in RUN_OPTION_CASES])
def test_run_option_values_are_usage_errors(options, message, tmp_path, capsys):
    session = tmp_path / "s.mcap"
    code = main(["run", "--session", str(session), "--no-render", "--duration", "1", "--quiet", *options])
    line = _one_line(capsys)
    assert code == 2, line
    assert line.startswith("ocusim: error: " + message), line
    assert not session.exists()


CORNERS = ["cam0/", "cam1/"]  # never read: the options are refused first
BOARD = ["--board", "9x6", "--square", "25"]
CALIBRATE_OPTION_CASES = [
    ([], "the board is needed: --board WxH --square MM, or --board-file BOARD.toml"),
    ([*CORNERS, "--board", "9x6"], "the board is needed"),
    ([*CORNERS, "--square", "-25"], "--square -25: out of range: must be in [0.1, 1000] mm"),
    ([*CORNERS, "--board", "9x6", "--square", "nan"], "--square nan: must be finite, in [0.1, 1000] mm"),
    ([*CORNERS, "--board", "9by6", "--square", "25"], "--board '9by6': expected inner corners as WxH, e.g. 11x8"),
    ([*CORNERS, "--board", "1x6", "--square", "25"], "--board 1x6: at least 2x2 inner corners"),
    ([*CORNERS, *BOARD, "--charuco"], "--charuco needs --marker MM"),
    ([*CORNERS, *BOARD, "--charuco", "--marker", "30"], "--marker 30: must be smaller than --square 25 (mm)"),
    ([*CORNERS, *BOARD, "--charuco", "--marker", "10", "--dictionary", "DICT_NOPE"],
     "--dictionary DICT_NOPE: not an ArUco dictionary OpenCV knows"),
    ([*CORNERS, *BOARD, "--marker", "10"], "--marker: only with --charuco"),
    ([*CORNERS, *BOARD, "--lensmodel", "LENSMODEL_NOPE"], "lens model LENSMODEL_NOPE: unknown"),
    # these ran on to a solve that never converged (--focal -5), to mrcal's or Python's traceback, or to no limit
    ([*CORNERS, *BOARD, "--focal", "-5"], "--focal -5: out of range: must be in [1, 1e+06] px"),
    ([*CORNERS, *BOARD, "--focal", "nan"], "--focal nan: must be finite"),
    ([*CORNERS, *BOARD, "--max-rms", "-1"], "--max-rms -1: out of range: must be in (0, inf) px"),
    ([*CORNERS, *BOARD, "--max-rms", "nan"], "--max-rms nan: must be finite"),
    ([*CORNERS, *BOARD, "--rest-frames", "0"], "--rest-frames 0: out of range: must be in [1, inf)"),
    ([*CORNERS, *BOARD, "--corners-cache", "c.vnl", "--imagersize", "-1", "0"],
     "--imagersize -1: out of range: must be in [1, 100000] px"),
    ([*CORNERS, *BOARD, "--imagersize", "640", "480"], "--imagersize: only with --corners-cache"),
    (["--demo", "--views", "0"], "--views 0: out of range: must be in [6, inf) (a calibration needs at least 6"),
    (["--demo", "--seed", "-1"], "--seed -1: out of range: must be in [0, 4294967295]"),
]


@pytest.mark.parametrize(("options", "message"), CALIBRATE_OPTION_CASES,
                         ids=[" ".join(o[2:] if o[:2] == CORNERS else o) or "no board" for o, _ in
                              CALIBRATE_OPTION_CASES])
def test_calibrate_option_values_are_usage_errors(options, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the sources and corners named are relative: nothing there
    out = tmp_path / "out"
    code = main(["calibrate", *options, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("ocusim calibrate: error: " + message), err
    assert not out.exists()  # refused before --out is made


def test_the_shortest_run_is_one_exposure(tmp_path, capsys):
    """The minimum the message names is honest: at it, the run holds exactly one exposure (at t = 0), and a config's
    own camera rate sets it."""
    assert main(["demo", "--out", str(tmp_path / "a"), "--no-render", "--quiet", "--json", "--duration", "0.004"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 1 and summary["simulated_s"] == pytest.approx(0.004)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[loop]\ncamera_hz = 10.0\n")
    code = main(["demo", "--out", str(tmp_path / "b"), "--no-render", "--quiet", "--config", str(cfg), "--duration",
                 "0.05"])
    line = _one_line(capsys)
    # the file's rate is as much at fault as the option: exit 1, as for a file
    assert code == 1 and f"must be at least 0.1 s (one exposure at [loop] camera_hz of {cfg} = 10 Hz)" in line, line


def test_a_recording_sets_the_shortest_run(tmp_path, capsys):
    """With --source the exposure is the stream's: its frames over its span (stream info, independent of the run)."""
    from tracking.stream import stream_info

    stream = Path(__file__).parents[1] / "data" / "peel_short.mcap"
    info = stream_info(stream)
    exposure = info["duration_s"] / (info["frames"] - 1)
    code = main(["demo", "--source", str(stream), "--duration", f"{exposure / 2:g}", "--out", str(tmp_path / "out"),
                 "--no-render", "--quiet"])
    line = _one_line(capsys)
    assert code == 1 and f"shorter than one exposure: must be at least {exposure:g} s" in line, line
    assert f"--source {stream}" in line, line
    assert not (tmp_path / "out").exists()


# --- keys that only make sense together (issue 11) ----------------------------------------------------------------

@pytest.mark.parametrize(("text", "args", "names"), [
    # the cameras and the view cannot run faster than the physics tick they run on (the view only where it is drawn)
    ("[loop]\ncamera_hz = 5000.0\n", [], ["[loop] camera_hz = 5000.0: above [loop] physics_hz = 1000 Hz"]),
    ("[loop]\nphysics_hz = 10\ncamera_hz = 5.0\n", ["--render"],
     ["[loop] physics_hz = 10: below [render] display_hz = 30 Hz (the default)"]),
    ("[loop]\nphysics_hz = 100\ncamera_hz = 50.0\n[render]\ndisplay_hz = 200.0\n", ["--render"],
     ["[render] display_hz = 200.0: above [loop] physics_hz = 100 Hz"]),
    ("[demo]\nduration_s = 1e-6\n", [], ["[demo] duration_s = 1e-06: shorter than one exposure: must be at least "
                                          "0.004 s"]),
    ("[demo]\nimages_every_s = 0.001\n", ["--duration", "0.1"], ["[demo] images_every_s = 0.001: shorter than one "
                                                                  "exposure"]),
    ('[demo]\nmaneuver = ""\n', [], ["[demo] maneuver = '': neither a built-in maneuver"]),
    ('[demo]\nmaneuver = "nowhere.toml"\n', [], ["[demo] maneuver = 'nowhere.toml'"]),
    ('rig = "nowhere.toml"\n', [], ["rig = 'nowhere.toml': no such rig file"]),
    ('rig = "' + "r" * 5000 + '"\n', [], ["rig = 'rrrr", "(5000 characters): File name too long"]),
])
def test_keys_checked_together(text, args, names, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    render = ["--duration", "1"] if args == ["--render"] else ["--no-render", *args]
    code = main(["demo", "--config", str(cfg), "--out", str(tmp_path / "out"), "--quiet", *render])
    line = _one_line(capsys)
    assert code == 1 and line.startswith(f"ocusim: error: {cfg}: "), line
    assert all(n in line for n in names) and len(line) < 300, line
    assert not (tmp_path / "out").exists()


# --- the rows of issue 11, each as a new user tried it ------------------------------------------------------------

MANEUVER = (Path(__file__).parents[1] / "data" / "probe_maneuver.toml").read_text()


@pytest.mark.parametrize(("option", "text", "names"), [
    ("--config", "[loop]\ncamera_hz = 0\n", ["[loop] camera_hz = 0.0", "(0, 100000] Hz"]),
    ("--config", "[loop]\nphysics_hz = -1000\n", ["[loop] physics_hz = -1000", "[1, 100000] Hz"]),
    ("--config", "[membrane]\nstiffness = -5\n", ["[membrane] stiffness: unknown key", "stiffness_n_per_m"]),
    ("--config", "[membrane]\nstiffness_n_per_m = -5\n", ["[membrane] stiffness_n_per_m = -5.0", "[0, 1000] N/m"]),
    ("--config", "[membrane]\nstiffness_n_per_m = nan\n", ["[membrane] stiffness_n_per_m = nan", "finite"]),
    ("--config", 'device = "tpu"\n', ["device = 'tpu': must be one of 'cpu', 'cuda'"]),
    ("--config", "[sensor]\nbits = 0\n", ["[sensor] bits = 0", "[1, 16] bits"]),
    ("--config", "[sensor]\nflux_e = -60000.0\n", ["[sensor] flux_e = -60000.0", "(0, 1e+09] e"]),
    ("--config", "[render]\nwidth = 0\n", ["[render] width = 0", "[16, 8192] px"]),
    ("--maneuver", MANEUVER.replace("tip_rms_mm = 0.01", 'tip_rms_mm = "lots"'),
     ["[tremor] tip_rms_mm = 'lots'", "expected a number"]),
    ("--maneuver", MANEUVER.replace("jaw = 1.0", "jaw = 5"), ["[[keyframes]] #1 jaw = 5", "[0, 1]"]),
    ("--rig", None, ["not a text file"]),
    ("--rig", "folder", ["a folder, not a file"]),
])
def test_issue_11_rows(option, text, names, tmp_path, capsys):
    path = tmp_path / "file.toml"
    if text is None:
        path.write_bytes(bytes(range(256)) * 8)
    elif text == "folder":
        path.mkdir()
    else:
        path.write_text(text)
    code = main(["demo", option, str(path), "--out", str(tmp_path / "out"), "--no-render", "--quiet",
                 "--duration", "0.1"])
    line = _one_line(capsys)
    assert code == 1 and str(path) in line and all(n in line for n in names), line
    assert not (tmp_path / "out").exists()


# --- the device (issue 11) ----------------------------------------------------------------------------------------

def _has_cuda_driver() -> bool:
    for name in ("libcuda.so.1", "libcuda.so"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


@pytest.mark.skipif(_has_cuda_driver(), reason="this machine has a CUDA driver")
@pytest.mark.parametrize("how", ["option", "config", "bench"])
def test_cuda_on_a_machine_without_one(how, tmp_path):
    """One line on the real stderr: Warp's own warning (its C library's, on file descriptor 2) is held back."""
    cfg = tmp_path / "c.toml"
    cfg.write_text('device = "cuda"\n')
    if how == "bench":
        command = ["bench", "membrane", "--quick", "--device", "cuda"]
    else:
        command = ["demo", *(["--device", "cuda"] if how == "option" else ["--config", str(cfg)]), "--out",
                   str(tmp_path / "out"), "--no-render", "--quiet", "--duration", "0.1"]
    p = subprocess.run([sys.executable, "-m", "ocusim", *command], capture_output=True, text=True, timeout=300)
    what = f"{cfg}: device = 'cuda'" if how == "config" else "--device cuda"
    assert p.returncode == 1 and p.stderr == f"ocusim: error: {what}: no CUDA device on this machine\n", p.stderr
    assert not (tmp_path / "out").exists()


def test_a_cpu_run_prints_no_warp_warning(tmp_path):
    p = subprocess.run([sys.executable, "-m", "ocusim", "demo", "--out", str(tmp_path / "out"), "--no-render",
                        "--quiet", "--json", "--duration", "0.02"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "Warp" not in p.stderr and "Warp" not in p.stdout, p.stderr
    assert json.loads(p.stdout)["frames"] == 5


# --- outputs (issue 11) -------------------------------------------------------------------------------------------

def _command(kind: str, out: Path, force: bool = False) -> list[str]:
    more = ["--force"] if force else []
    if kind == "demo":
        return ["demo", "--out", str(out), "--no-render", "--quiet", "--duration", "0.02", *more]
    if kind == "record":
        return ["record", "--out", str(out), "--quiet", "--duration", "0.02", *more]
    if kind == "record live":  # checked before the sources are opened (these do not exist)
        return ["record", "--out", str(out), "--quiet", *LIVE, *more]
    return ["rig", "export", str(out), *more]


@pytest.mark.parametrize("kind", ["demo", "record", "record live", "rig export"])
@pytest.mark.parametrize("where", ["under a file", "under /proc"])
def test_an_output_that_cannot_be_written(kind, where, tmp_path, capsys):
    """We run as root: the permission bits allow everything, so an unwritable place is one under a regular file or
    under /proc (which refuses new files)."""
    if where == "under /proc" and not Path("/proc/self").exists():
        pytest.skip("no /proc")
    blocker = tmp_path / "file.txt"
    blocker.write_text("keep me\n")
    base = blocker if where == "under a file" else Path("/proc")
    out = base / ("out.mcap" if kind.startswith("record") else "out")
    code = main(_command(kind, out))
    line = _one_line(capsys)
    option = "rig export" if kind == "rig export" else "--out"
    assert code == 1 and line.startswith(f"ocusim: error: {option} {out}: "), line
    assert blocker.read_text() == "keep me\n"


@pytest.mark.parametrize("kind", ["demo", "record", "rig export"])
def test_an_existing_output_needs_force(kind, tmp_path, capsys):
    out = tmp_path / ("out.mcap" if kind == "record" else "out")
    if kind == "record":
        out.write_bytes(b"an older recording")
        kept = out
    else:
        out.mkdir()
        kept = out / ("notes.txt" if kind == "demo" else "rig.toml")
        kept.write_bytes(b"an older file")
    code = main(_command(kind, out))
    line = _one_line(capsys)
    assert code == 1 and "pass --force" in line and str(out) in line, line
    assert kept.read_bytes() == b"an older file" if kind != "record" else kept.read_bytes() == b"an older recording"
    assert main(_command(kind, out, force=True)) == 0
    capsys.readouterr()
    if kind == "demo":
        assert kept.read_bytes() == b"an older file"  # --force writes the run's own files, and only those
        assert (out / "stream.mcap").stat().st_size > 0
    else:
        assert kept.read_bytes().startswith(b"#" if kind == "rig export" else b"\x89MCAP")


def test_rig_export_into_a_folder_of_other_files(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["rig", "export", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / "rig.toml"), *(str(tmp_path / "cameras" / f"{i}.cameramodel") for i in range(3))]
    (tmp_path / "rig.toml").unlink()  # a camera model left from before is as much an existing output
    assert main(["rig", "export", str(tmp_path)]) == 1
    assert f"rig export {tmp_path / 'cameras' / '0.cameramodel'}: exists; pass --force" in _one_line(capsys)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
@pytest.mark.parametrize("kind", ["demo poses", "demo stream", "record"])
def test_a_write_that_fails_during_the_run(kind, tmp_path, capsys):
    """A disk that fills during the run (/dev/full answers every write with ENOSPC): one line naming the output,
    exit 1, and the other outputs complete and readable."""
    from tracking.stream import stream_info

    if kind == "record":
        out = tmp_path / "x.mcap"
        out.symlink_to("/dev/full")
        args = ["record", "--out", str(out), "--force", "--quiet", "--duration", "0.2"]
    else:
        out = tmp_path / "out"
        out.mkdir()
        (out / ("poses.jsonl" if kind == "demo poses" else "stream.mcap")).symlink_to("/dev/full")
        args = ["demo", "--out", str(out), "--force", "--no-render", "--quiet", "--duration", "0.2"]
    code = main(args)
    line = _one_line(capsys)
    assert code == 1 and str(out) in line and "No space left on device" in line, line
    if kind == "demo poses":
        info = stream_info(out / "stream.mcap")
        # the run stops at the write that failed; every exposure before it is in the stream, which is complete
        assert info["complete"] and 0 < info["frames"] <= 50, info
