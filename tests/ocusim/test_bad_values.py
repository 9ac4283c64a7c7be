"""Every key of the configuration, table by table: a wrong type and an out-of-range value each end in exit 1 and one
line on stderr naming the file and the key, never a traceback (issue 10's table-driven test).

The cases are made from the settings' own declarations (``mechanical.settings``): for each key a value of the wrong
type, and for each key with a declared range a value just outside it (or not among its choices, or NaN). A key
without a range (a free text) gets only the wrong type. The rig's and the maneuver's keys are tried through
``ocusim rig check`` and ``ocusim demo --maneuver`` in ``test_bad_files.py`` of ``tests/mechanical`` and below.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from biomech import MembraneParams, MembraneSolverParams
from mechanical.virtual_cameras import SensorSpec
from ocusim.cli import main
from ocusim.config import Config, DemoConfig, LoopConfig, RenderConfig
from ocusim.state import ControlValues

SECTIONS = {"loop": LoopConfig, "demo": DemoConfig, "sensor": SensorSpec, "render": RenderConfig,
            "controls": ControlValues, "membrane": MembraneParams, "membrane ": MembraneSolverParams}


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
                 "0.002", "--quiet"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert str(path) in lines[0] and key in lines[0], lines[0]


def test_every_declared_section_is_tried():
    declared = {f.name for f in dataclasses.fields(Config)} - {"sources", "rig", "device"}
    assert declared == {s.strip() for s in SECTIONS}


@pytest.mark.parametrize(("args", "what"), [
    (["--duration", "1e300"], "duration_s"), (["--duration", "0"], "duration_s"), (["--seed", "-1"], "seed"),
    (["--images-every", "-1"], "images_every_s"), (["--duration", "nan"], "duration_s"),
])
def test_command_line_numbers(args, what, tmp_path, capsys):
    code = main(["demo", "--out", str(tmp_path / "out"), "--no-render", "--quiet", *args])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and "command line" in err and what in err, err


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
