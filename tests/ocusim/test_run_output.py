"""What ``ocusim run`` says about its own run: an interrupt, the first frame's parts, a link that never spoke, the
options that contradict or do nothing, the slit-lamp mode's link line and its ``link_errors`` events."""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading

import pytest

from ocusim.cli import main
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import read_session
from tests.ocusim.procs import OCUSIM_TTY, signal_when

ERROR_KEYS = ("corrupt", "skipped", "repeated", "out_of_order", "stale", "malformed", "resets", "unsupported")


@pytest.fixture(autouse=True)
def wide(monkeypatch):
    """Lines as wide as they are: rich wraps at 80 columns off a terminal, paths included."""
    monkeypatch.setenv("COLUMNS", "1000")


def _run(capsys, *argv) -> tuple[int, str, str]:
    """``ocusim ARGV`` in this process: (exit code, stdout, stderr with its lines as rich wrapped them joined)."""
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, " ".join(err.split())


def _events(session) -> list[dict]:
    return read_session(session).topic(EVENTS_TOPIC)


def test_an_interrupted_run_says_so(tmp_path):
    session = tmp_path / "s.mcap"
    proc = subprocess.Popen([*OCUSIM_TTY, "run", "--no-render", "--maneuver", "peel", "--duration", "60",
                             "--session", str(session)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ | {"COLUMNS": "1000"})
    # named as the clock starts: the run's signal handlers are in place
    _, err, _ = signal_when(proc, session.exists, "the run never started its clock", settle_s=0.5)
    assert proc.returncode == 130, err
    end = [e for e in _events(session) if e["kind"] == "run_end"][-1]["data"]
    assert end["stopped_by"] == "interrupt"
    # the sender named: this test's process (ocusim.interrupts.describe_sender)
    said = re.search(rf"interrupted \(SIGINT from process {os.getpid()} \(.*\)\) at t = {end['simulated_s']:.3f} s: "
                     rf"the session is complete up to there \({re.escape(str(session))}\)\n", err)
    assert said, err


def test_the_first_frame_s_parts_add_up(capsys, tmp_path):
    code, _, err = _run(capsys, "run", "--no-window", "--maneuver", "peel", "--duration", "0.3", "--session",
                        tmp_path / "s.mcap", "--quiet")
    assert code == 0, err
    m = re.search(r"first frame ([\d.]+) s after start: interpreter and imports ([\d.]+) s \+ build ([\d.]+) s \+ "
                  r"open ([\d.]+) s \(the stages' open: [^)]*\) \+ ([\d.]+) s from the clock's start to the frame",
                  err)
    assert m is not None, err
    total, *parts = (float(x) for x in m.groups())
    assert abs(sum(parts) - total) <= 0.025, (total, parts)


@pytest.mark.parametrize("mode,held", [("vitrectomy", "the instruments held still"),
                                       ("photocoagulation", "the slit lamp held its settings")])
def test_a_link_that_never_spoke_is_named_and_the_run_exits_1(capsys, tmp_path, mode, held):
    master, slave = os.openpty()  # a real pty; nobody writes to its master
    try:
        name = os.ttyname(slave)
        os.close(slave)
        session = tmp_path / "s.mcap"
        code, _, err = _run(capsys, "run", "--mode", mode, "--link", name, "--no-render", "--duration", "1",
                            "--session", session, "--quiet")
    finally:
        os.close(master)
    assert code == 1, err
    assert re.search(rf"nothing came over the link {re.escape(name)} in [\d.]+ s: {held}; is the device connected "
                     r"and sending\?", err), err
    assert session.exists()  # the run ran: its file is complete, it holds nothing from the device


def test_a_link_that_sends_only_garbage_is_named_and_the_run_exits_1(capsys, tmp_path):
    master, slave = os.openpty()
    name = os.ttyname(slave)
    os.close(slave)
    stop = threading.Event()

    def garble() -> None:  # bytes, never one intact frame
        while not stop.wait(0.05):
            try:
                os.write(master, b"\x00not a frame\x00" * 4)
            except OSError:
                return

    writer = threading.Thread(target=garble, daemon=True)
    writer.start()
    try:
        code, _, err = _run(capsys, "run", "--link", name, "--no-render", "--duration", "1", "--session",
                            tmp_path / "s.mcap", "--quiet")
    finally:
        stop.set()
        writer.join(5.0)
        os.close(master)
    assert code == 1, err
    assert re.search(rf"nothing intact came over the link {re.escape(name)} in [\d.]+ s \(\d+ bytes, no frame among "
                     r"them\): the instruments held still", err), err


@pytest.mark.parametrize("argv,says", [
    (["--no-window", "--window", "two"], "--window two with --no-window"),
    (["--no-render", "--window", "side_by_side"], "--window side_by_side with --no-render"),
    (["--mode", "photocoagulation", "--no-window", "--window", "two"], "--window two with --no-window"),
    (["--igtl-host", "0.0.0.0"], "--igtl-host 0.0.0.0: only with --igtl"),
    (["--link", "socket://127.0.0.1:9", "--seed", "3"], "--seed with --link"),
    (["--camera", "0", "--camera", "1", "--camera", "2", "--seed", "3"], "--seed with --camera"),
    (["--emulate", "--images-every", "1"], "--images-every with --emulate"),
    (["--link", "socket://127.0.0.1:9", "--images-every", "1"], "--images-every with --link"),
    (["--camera", "0"], "--camera given once: give it three times, one per camera of the rig"),
    (["--camera", "0", "--camera", "1"], "--camera given twice"),
])
def test_contradictory_or_ignored_options_are_refused_in_one_line(capsys, tmp_path, argv, says):
    session = tmp_path / "s.mcap"
    capsys.readouterr()
    code = main(["run", "--duration", "1", "--session", str(session), *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and says in err, err
    assert not session.exists() and not list(tmp_path.iterdir())


def test_the_seed_is_taken_with_a_link_in_the_slit_lamp_mode(capsys, tmp_path):
    # the patient's eye movements are seeded whatever moves the slit lamp: past the options, to the link's open
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--link", tmp_path / "nonexistent", "--seed",
                        "3", "--no-render", "--duration", "1", "--session", tmp_path / "s.mcap")
    assert code == 1 and "cannot open the link" in err, err


def test_help_says_what_no_window_does_in_each_mode(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "the view is still drawn, headless)" not in text
    assert re.search(r"--no-window no window: the vitrectomy view is still drawn, headless .*with --mode "
                     r"photocoagulation, no view at all", text), text


def test_the_slit_lamp_mode_says_its_link_s_losses_and_its_events_add_up_to_them(capsys, tmp_path):
    session = tmp_path / "s.mcap"
    code, out, err = _run(capsys, "run", "--mode", "photocoagulation", "--emulate", "--faults",
                          "drop=0.05,flip=0.01,dup=0.02", "--no-render", "--duration", "2.5", "--session", session,
                          "--json")
    assert code == 0, err
    s = json.loads(out)
    line = next((n for n in s["notes"] if n.startswith("link: ")), None)  # as the vitrectomy mode's
    assert line is not None, s["notes"]
    m = re.match(r"link: (\d+) frames, (\d+) corrupt, (\d+) lost, (\d+) repeated, (\d+) out of order", line)
    assert m is not None, line
    frames, corrupt, _, repeated, out_of_order = (int(x) for x in m.groups())
    assert frames > 0 and corrupt + repeated > 0  # the faults were met
    events = _events(session)
    errors = [e["data"] for e in events if e["kind"] == "link_errors"]
    summed = {k: sum(e[k] for e in errors) for k in ERROR_KEYS}
    assert (summed["corrupt"], summed["repeated"], summed["out_of_order"]) == (corrupt, repeated, out_of_order)
    link = s["inputs"]["link"]  # the link's totals, every kind the events count
    assert summed == {k: link[k] for k in ERROR_KEYS}
    assert (link["frames"], link["corrupt"], link["repeated"]) == (frames, corrupt, repeated)
    assert events[-1]["kind"] == "run_end"
    assert s.get("silent_link") is None
