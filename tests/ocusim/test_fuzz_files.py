"""Mutated files as a user's editor, a bad copy or a full disk would leave them (issue 11).

A valid ``config.toml``, the built-in ``rig.toml`` (as ``ocusim rig export`` writes it) and a maneuver file, changed
one way at a time: a value replaced by one of another type, a huge, negative, NaN or infinite number, an empty or a
long string; a key deleted, or an unknown one added; the file cut at a byte, random bytes inserted, or made binary.
Each is run as a user runs it - ``ocusim rig check RIG.toml``; ``ocusim demo --config C.toml`` or ``--maneuver
M.toml --duration 0.1 --no-render`` - in-process through ``ocusim.cli.main`` to keep it fast, and must either succeed
or exit 1 with exactly one line on stderr naming the file (and the key, where the mutation is on a key), never a
traceback.

The default run is derandomised (the same examples every time) and takes well under a minute. For a longer, random
search set ``OCUSIM_FUZZ_EXAMPLES``: ``OCUSIM_FUZZ_EXAMPLES=2000 pytest tests/ocusim/test_fuzz_files.py`` tries that
many examples of each file. No example database is written (``database=None``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import re
import shutil
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from biomech import MembraneParams, MembraneSolverParams, VitreousParams
from ocusim.cli import main
from ocusim.config import Config, apply, to_toml

EXAMPLES = int(os.environ.get("OCUSIM_FUZZ_EXAMPLES", "0") or 0)


def fuzz(default_examples: int):
    """Hypothesis settings: ``default_examples`` derandomised, or ``OCUSIM_FUZZ_EXAMPLES`` random ones."""
    return settings(max_examples=EXAMPLES or default_examples, derandomize=not EXAMPLES, deadline=None,
                    database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


# --- the files ----------------------------------------------------------------------------------------------------

def _config_text() -> str:
    """Every key of the configuration, the membrane's and the vitreous' included, at valid values. Two differ from
    the defaults to keep a run that succeeds cheap (about 0.2 s instead of 0.4 s): a coarser membrane (0.5 mm
    lattice, some 130 nodes) and a 250 Hz physics tick; no raw frames."""
    membrane = {k: v for k, v in dataclasses.asdict(MembraneParams()).items() if not k.startswith("_")}
    membrane |= dataclasses.asdict(MembraneSolverParams())
    membrane["spacing_mm"] = 0.5
    config = apply(Config(), {"loop": {"physics_hz": 250}, "demo": {"images_every_s": 0.0}, "membrane": membrane,
                              "vitreous": dataclasses.asdict(VitreousParams())}, "fuzz")
    return to_toml(config)


MANEUVER = (Path(__file__).parents[1] / "data" / "probe_maneuver.toml").read_text()


@pytest.fixture(scope="module")
def place(tmp_path_factory) -> Path:
    """A folder to work in: the exported rig, and the current directory of every run (relative paths a mutation
    writes into a file resolve there, not in the checkout)."""
    d = tmp_path_factory.mktemp("fuzz")
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["rig", "export", str(d / "rig")]) == 0
    return d


@pytest.fixture(autouse=True)
def _in_place(place, monkeypatch):
    monkeypatch.chdir(place)


# --- mutations ----------------------------------------------------------------------------------------------------

KEY_LINE = re.compile(r"^([A-Za-z0-9_]+)\s*=\s*(.*)$")
UNKNOWN_KEY = "fuzz_unknown_key"


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's (\", \\, \n, \uXXXX); DEL is the one control character JSON leaves raw
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_float(x: float) -> str:
    return {"inf": "inf", "-inf": "-inf", "nan": "nan"}.get(repr(x), repr(x))


# Replacement values, as TOML text: other types, the edges of numbers, empty and long strings.
SPECIAL = ['""', _toml_string("x" * 100_000), "true", "false", "[]", "[1, 2]", "[[1], [2]]", "{}", "{ a = 1 }",
           "0", "-1", "1", "1.5", "-1.5", "0.0", "1e300", "-1e300", "nan", "-nan", "inf", "-inf",
           "9223372036854775807", "-9223372036854775808", "1979-05-27T07:32:00Z", "07:32:00",
           "[nan, 0.0, 0.0]", "[1e300, 0.0, 0.0]", "[-inf, 0.0, 0.0]", '["a", "b", "c"]', '"forceps"', '"peel"']
VALUES = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(min_value=1e12, allow_infinity=False).map(_toml_float),
    st.floats(max_value=-1e12, allow_infinity=False).map(_toml_float),
    st.integers(min_value=10**12, max_value=2**63 - 1).map(str),
    st.integers(min_value=-(2**63), max_value=-(10**12)).map(str),
    st.text(st.characters(exclude_categories=("Cs",)), max_size=40).map(_toml_string),
    st.lists(st.floats(), min_size=0, max_size=4).map(lambda xs: "[" + ", ".join(map(_toml_float, xs)) + "]"),
)


@dataclass(frozen=True)
class Mutation:
    """What was changed: ``how``, the key it was on (None for a change of the file as a whole), the new bytes."""

    how: str
    key: str | None
    data: bytes

    def __repr__(self) -> str:  # hypothesis prints the failing example: say what was done, not 100 kB of it
        return f"Mutation({self.how!r}, key={self.key!r}, {len(self.data)} bytes: {self.data[:200]!r}...)"


def key_lines(text: str) -> list[int]:
    return [i for i, line in enumerate(text.split("\n")) if KEY_LINE.match(line)]


def on_key(text: str, i: int, how: str, value: str = "") -> Mutation:
    """The mutation ``how`` (``replace`` with ``value``, ``delete``, ``add`` an unknown key beside it) of line ``i``."""
    lines = text.split("\n")
    key = KEY_LINE.match(lines[i]).group(1)
    if how == "replace":
        lines[i] = f"{key} = {value}"
    elif how == "delete":
        del lines[i]
    else:
        lines.insert(i + 1, f"{UNKNOWN_KEY} = 1")
        key = UNKNOWN_KEY
    out = "\n".join(lines)
    tomllib.loads(out)  # still TOML: what is wrong is the key's value, which the message must name
    return Mutation(how, key, out.encode())


@st.composite
def mutations(draw, text: str) -> Mutation:
    data = text.encode()
    how = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "truncate", "insert", "binary"]))
    if how in ("replace", "delete", "add"):
        i = draw(st.sampled_from(key_lines(text)))
        return on_key(text, i, how, draw(VALUES) if how == "replace" else "")
    if how == "truncate":
        cut = draw(st.integers(min_value=0, max_value=len(data) - 1))
        return Mutation(f"cut at byte {cut}", None, data[:cut])
    if how == "insert":
        at = draw(st.integers(min_value=0, max_value=len(data)))
        junk = draw(st.binary(min_size=1, max_size=32))
        return Mutation(f"{len(junk)} bytes inserted at byte {at}", None, data[:at] + junk + data[at:])
    kind = draw(st.sampled_from(["random", "utf-16", "nul", "gzip"]))
    if kind == "random":
        return Mutation("binary", None, draw(st.binary(min_size=1, max_size=4096)))
    if kind == "utf-16":
        return Mutation("binary (UTF-16)", None, text.encode("utf-16"))
    if kind == "nul":
        return Mutation("binary (NUL bytes)", None, data.replace(b"\n", b"\x00\n"))
    import gzip

    return Mutation("binary (gzip)", None, gzip.compress(data, mtime=0))


# --- running and judging ------------------------------------------------------------------------------------------

# What Python shows on stderr by default (DeprecationWarning and its kin are hidden outside __main__).
HIDDEN_WARNINGS = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``ocusim ARGV`` in this process: the exit code, stdout and stderr, with the warnings a command line would
    print there (pytest would catch them otherwise: an overflow warning is a second line of stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("default")
        code = main(argv)
    shown = [f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}" for w in seen
             if not issubclass(w.category, HIDDEN_WARNINGS)]
    return code, out.getvalue(), "".join(line + "\n" for line in shown) + err.getvalue()


def judge(code: int, err: str, path: Path, mutation: Mutation) -> None:
    """Success (with no warning on stderr), or exit 1 with one line naming the file (and the key of a mutation on a
    key)."""
    if code == 0:
        assert "Warning: " not in err, err
        return
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1, (code, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    line = lines[0]
    assert line.startswith("ocusim: error: ") and str(path) in line, line
    if mutation.key is not None:
        assert mutation.key in line, (mutation.key, line)
    assert len(line) < 1000, line  # one readable line, even with a 100 kB value in the file


def demo(option: str, path: Path, out: Path) -> tuple[int, str, str]:
    return run_cli(["demo", option, str(path), "--duration", "0.1", "--no-render", "--quiet", "--out", str(out),
                    "--force"])


# --- the tests ----------------------------------------------------------------------------------------------------

CONFIG = _config_text()


def test_the_unmutated_files_are_valid(place):
    """Each file as it stands passes: a failure below is the mutation's."""
    config, maneuver = place / "config.toml", place / "maneuver.toml"
    config.write_text(CONFIG)
    maneuver.write_text(MANEUVER)
    assert run_cli(["rig", "check", str(place / "rig" / "rig.toml")])[0] == 0
    for option, path in (("--config", config), ("--maneuver", maneuver)):
        code, _, err = demo(option, path, place / "out")
        assert code == 0, err
    # every key is in the files to be mutated: each field of each section (the membrane's two, the vitreous), and rig
    # and device
    from mechanical.endolaser import EndolaserSettings
    from mechanical.virtual_cameras import SensorSpec
    from ocusim.config import DemoConfig, LoopConfig, RenderConfig
    from ocusim.state import ControlValues

    sections = (LoopConfig, DemoConfig, SensorSpec, RenderConfig, ControlValues, MembraneParams, MembraneSolverParams,
                VitreousParams, EndolaserSettings)
    fields = sum(len([f for f in dataclasses.fields(c) if not f.name.startswith("_")]) for c in sections)
    assert len(key_lines(CONFIG)) == fields + 2
    assert len(key_lines(MANEUVER)) == 2 + 3 + 2 * 5


@fuzz(300)
@given(data=st.data())
def test_mutated_rig(place, data):
    original = (place / "rig" / "rig.toml").read_text()
    mutation = data.draw(mutations(original))
    folder = place / "rig-mutated"
    if not folder.exists():
        shutil.copytree(place / "rig", folder)
    path = folder / "rig.toml"
    path.write_bytes(mutation.data)
    code, out, err = run_cli(["rig", "check", str(path)])
    judge(code, err, path, mutation)
    if code == 0:
        assert out.startswith(f"{path}: ok"), out


def demo_mutated(place: Path, data, option: str, original: str, name: str) -> None:
    """``ocusim demo OPTION FILE`` on a mutation of ``original`` written to ``place / name``: judged, and a run that
    succeeds left a stream."""
    mutation = data.draw(mutations(original))
    path = place / name
    path.write_bytes(mutation.data)
    code, _, err = demo(option, path, place / "out")
    judge(code, err, path, mutation)
    if code == 0:
        assert (place / "out" / "stream.mcap").stat().st_size > 0


@fuzz(200)
@given(data=st.data())
def test_mutated_config(place, data):
    demo_mutated(place, data, "--config", CONFIG, "config.toml")


@fuzz(200)
@given(data=st.data())
def test_mutated_maneuver(place, data):
    demo_mutated(place, data, "--maneuver", MANEUVER, "maneuver.toml")


RIG_SWEEP = ["0", "-1", "1e300", "nan", "inf", '""', _toml_string("y" * 10_000), "true", "[]", '"text"']


def test_every_rig_key_one_by_one(place):
    """Key by key, every replacement of the sweep, the key deleted, and an unknown key beside it (the rig check is
    quick enough to try them all; the config and the maneuver are sampled above). Only what the rig file allows
    passes: a tilt of 0 or -1 rad (within +-pi/2), and a camera name of up to 100 characters, or none."""
    original = (place / "rig" / "rig.toml").read_text()
    folder = place / "rig-sweep"
    shutil.copytree(place / "rig", folder)
    path = folder / "rig.toml"
    passed = []
    for i in key_lines(original):
        for mutation in (*(on_key(original, i, "replace", v) for v in RIG_SWEEP), on_key(original, i, "delete"),
                         on_key(original, i, "add")):
            path.write_bytes(mutation.data)
            code, _, err = run_cli(["rig", "check", str(path)])
            judge(code, err, path, mutation)
            if code == 0:
                line = mutation.data.decode().split("\n")[i] if mutation.how == "replace" else ""
                passed.append((mutation.how, mutation.key, line[:20]))
    assert len(key_lines(original)) == 34
    names = [("replace", "name", 'name = "text"'), ("delete", "name", "")]
    assert passed == [("replace", "tilt_rad", "tilt_rad = 0"), ("replace", "tilt_rad", "tilt_rad = -1"), *names * 3]
