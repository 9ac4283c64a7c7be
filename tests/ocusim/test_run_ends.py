"""How ``ocusim run`` ends: what a stage adds as the run closes reaches the session file, before ``run_end`` (the
vitrectomy mode's link's last ``link_errors``, the slit-lamp laser's ``laser_exercise_end`` of a run interrupted
mid-exercise), and ``--input`` is refused with a source that takes no hands input."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys

import pytest

from ocusim.cli import main
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import read_session
from tests.ocusim.procs import signal_when

ERROR_KEYS = ("corrupt", "skipped", "repeated", "out_of_order", "stale", "malformed", "resets", "unsupported")


@pytest.fixture(autouse=True)
def wide(monkeypatch):
    """Lines as wide as they are: rich wraps at 80 columns off a terminal."""
    monkeypatch.setenv("COLUMNS", "1000")


def _events(session) -> list[dict]:
    return read_session(session).topic(EVENTS_TOPIC)


def test_the_vitrectomy_link_s_events_add_up_to_its_counts(capsys, tmp_path):
    session = tmp_path / "s.mcap"
    capsys.readouterr()
    code = main(["run", "--emulate", "--faults", "drop=0.05,dup=0.02", "--no-render", "--duration", "2.5",
                 "--session", str(session), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    s = json.loads(out)
    line = next((n for n in s["notes"] if n.startswith("link: ")), None)
    assert line is not None, s["notes"]
    m = re.match(r"link: (\d+) frames, (\d+) corrupt, (\d+) lost, (\d+) repeated, (\d+) out of order", line)
    assert m is not None, line
    frames, corrupt, _, repeated, out_of_order = (int(x) for x in m.groups())
    assert frames > 0 and repeated > 0  # the faults were met
    events = _events(session)
    errors = [e["data"] for e in events if e["kind"] == "link_errors"]
    summed = {k: sum(e.get(k, 0) for e in errors) for k in ERROR_KEYS}
    assert (summed["corrupt"], summed["repeated"], summed["out_of_order"]) == (corrupt, repeated, out_of_order)
    link = s["inputs"]["link"]  # the link's totals, every kind the events count
    assert summed == {k: link[k] for k in ERROR_KEYS} and link["skipped"] > 0
    assert (link["frames"], link["repeated"]) == (frames, repeated)
    assert events[-1]["kind"] == "run_end" and [e["kind"] for e in events].count("run_end") == 1
    assert main(["session", "replay", str(session), "--check"]) == 0


def test_an_interrupted_scripted_barrage_writes_its_exercise_end(tmp_path):
    """SIGINT from another process mid-barrage: the laser's ``laser_exercise_end``, added as it closes, is in the
    file, before ``run_end``."""
    session = tmp_path / "s.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "ocusim", "run", "--mode", "photocoagulation", "--script",
                             "--no-render", "--duration", "60", "--session", str(session), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ | {"COLUMNS": "1000"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # named as the clock starts: the run's signal handlers are in place
    out, err, _ = signal_when(proc, session.exists, "the run never started its clock", settle_s=1.5)
    assert proc.returncode == 130, err
    s = json.loads(out)
    assert s["stopped_by"] == "interrupt" and s["simulated_s"] < 30, s["simulated_s"]
    kinds = [e["kind"] for e in _events(session)]
    assert "laser_exercise_end" in kinds, kinds
    assert kinds[-1] == "run_end" and kinds.count("laser_exercise_end") == 1
    assert main(["session", "replay", str(session), "--check"]) == 0


@pytest.mark.parametrize(("argv", "says"), [
    (["--link", "loop://"], "--input keyboard with --link"),
    (["--emulate"], "--input keyboard with --emulate"),
    (["--camera", "0", "--camera", "1", "--camera", "2"], "--input keyboard with --camera"),
    (["--maneuver", "peel"], "--input keyboard with --maneuver"),
    (["--mode", "photocoagulation", "--script"], "--input keyboard with --script"),
    (["--mode", "photocoagulation", "--link", "loop://"], "--input keyboard with --link"),
    (["--mode", "photocoagulation", "--emulate"], "--input keyboard with --emulate"),
])
def test_input_with_a_source_that_takes_no_hands_is_refused_in_one_line(capsys, tmp_path, argv, says):
    session = tmp_path / "s.mcap"
    capsys.readouterr()
    code = main(["run", "--duration", "1", "--no-render", "--session", str(session), "--input", "keyboard", *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and says in err, err
    assert not session.exists() and not list(tmp_path.iterdir())


def test_without_input_the_mode_takes_its_default_devices(monkeypatch, tmp_path):
    from ocusim.commands import run as run_command

    seen = {}

    def fake(config, options, stamp, **kw):
        seen["devices"] = options.devices
        raise SystemExit(0)

    monkeypatch.setattr("ocusim.live.run_live", fake)
    with pytest.raises(SystemExit):
        main(["run", "--no-render", "--duration", "1", "--session", str(tmp_path / "s.mcap")])
    assert seen["devices"] == list(run_command.DEVICE_NAMES)
    with pytest.raises(SystemExit):
        main(["run", "--no-render", "--duration", "1", "--session", str(tmp_path / "s.mcap"), "--input", "gamepad"])
    assert seen["devices"] == ["gamepad"]
