"""``ocusim hw``: the emulator and the monitor as real subprocesses, over a pty and a localhost socket; a recorded
stream played over the link reaches the tracker unchanged; bad input is one line."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mechanical.link import LinkReader, Opcode, load_link_description
from ocusim.commands.hw import spawn_emulator
from tracking.replay import read_frames, rig_from_stream
from tracking.stream import ScanResult
from tracking.tracker import Tracker

OCUSIM = [sys.executable, "-m", "ocusim"]
DATA = Path(__file__).resolve().parents[1] / "data"
PEEL = DATA / "peel_short.mcap"      # 100 exposures of 3 cameras at 250 Hz
DROPOUT = DATA / "dropout.mcap"      # camera 1 sends nothing for 20 of them


def ocusim(args, check=True, timeout=120):
    p = subprocess.run([*OCUSIM, *args], capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"ocusim {args} exited {p.returncode}:\n{p.stdout}\n{p.stderr}")
    return p


def stream_frames(path: Path):
    result = ScanResult()
    rig = {}

    def n() -> int:
        rig["rig"] = rig_from_stream(result, path, None)
        return len(rig["rig"].cameras)

    frames = list(read_frames(path, result, n))
    return frames, rig["rig"]


def collect(reader: LinkReader, until, timeout_s=20.0):
    ex, events = [], []
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        u = reader.poll()
        ex += u.exposures
        events += u.events
        if until(ex, events):
            break
        time.sleep(0.005)
    return ex, events


@pytest.mark.parametrize("args", [["hw"], ["hw", "emulate"], ["hw", "monitor"]])
def test_help_is_instant(args):
    code = (f"import sys, runpy; sys.argv = ['ocusim', *{args!r}, '--help']\n"
            "try:\n    runpy.run_module('ocusim', run_name='__main__')\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('mrcal', 'serial', 'cobs', 'scipy', 'mcap', 'numpy') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "usage: ocusim hw" in p.stdout and time.perf_counter() - t0 < 5.0


@pytest.mark.parametrize("stream", [PEEL, DROPOUT])
def test_a_stream_over_the_link_reaches_the_tracker_unchanged(tmp_path, stream):
    """``hw emulate --stream`` in a subprocess over a pty; every exposure comes, camera by camera as recorded (the
    spots as float32 holds them; a camera that sent nothing is None), and the tracker's LEDs agree with the
    stream's own replay to 1e-3 mm."""
    link = tmp_path / "tty"
    reader = LinkReader(str(link), load_link_description(), n_cameras=3, wait_for_port=True).open()
    emu = subprocess.Popen([*OCUSIM, "hw", "emulate", "--link", f"pty:{link}", "--stream", str(stream), "--quiet",
                            "--json", "--wait-for-start"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    collect(reader, lambda ex, ev: any(e.kind == "device_hello" for e in ev), 20)
    start = reader.command(Opcode.START)
    out, err = emu.communicate(timeout=60)
    assert emu.returncode == 0, err
    ex, _ = collect(reader, lambda ex, ev: len(ex) >= 100, 5)
    reader.close()
    ex += reader.poll().exposures
    report = json.loads(out.strip().splitlines()[-1])
    frames, rig = stream_frames(stream)
    st = reader.stats
    # the device waited for START: nothing it streamed was flushed at the reader's open, nothing lost
    assert (st.lost, st.corrupt, st.repeated) == (0, 0, 0) and report["not_sent"] == {}
    assert report["sent"]["centroids"] == st.by_type["centroids"] == sum(x is not None for f in frames for x in f.spots)
    assert report["commands"] == {"IDENTIFY": 1, "START": 1} and start == 0
    assert [e.frame for e in ex] == [f.frame for f in frames]
    for e, f in zip(ex, frames, strict=True):
        assert e.t == pytest.approx(f.t, abs=1e-6)
        for a, b in zip(e.spots, f.spots, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                assert np.array_equal(a, b.astype(np.float32).astype(np.float64))
    ours = Tracker(rig).track_many([(e.frame, e.t, e.spots) for e in ex])
    theirs = Tracker(rig).track_many([(f.frame, f.t, f.spots) for f in frames])
    for a, b in zip(ours, theirs, strict=True):
        assert a.leds.keys() == b.leds.keys()
        for name in a.leds:
            assert (a.leds[name] is None) == (b.leds[name] is None), (a.frame, name)
            if a.leds[name] is not None:
                assert np.abs(np.asarray(a.leds[name]) - np.asarray(b.leds[name])).max() < 1e-3
    if stream == DROPOUT:
        assert st.incomplete_exposures == 20 and st.missing_packets == 20


def test_faults_from_the_command_line_are_logged_and_counted_exactly(tmp_path):
    link, log = tmp_path / "tty", tmp_path / "faults.jsonl"
    reader = LinkReader(str(link), load_link_description(), n_cameras=3, wait_for_port=True).open()
    p = ocusim(["hw", "emulate", "--link", f"pty:{link}", "--stream", str(PEEL), "--quiet", "--seed", "7",
                "--faults", "drop=0.05,dup=0.05,flip=0.05,garbage=0.05,reorder=0.05", "--faults-log", str(log)])
    collect(reader, lambda ex, ev: False, 0.3)
    reader.close()
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert lines[0]["kind"] == "stamp" and "--faults" in lines[0]["command"]
    kinds = {x["kind"] for x in lines}
    assert {"drop", "dup", "flip", "garbage", "reorder", "delivery"} <= kinds
    order = [x["seq"] for x in lines if x["kind"] == "delivery" and x["intact"]]
    # the reader counts from the first frame it received (what came before it opened the pty was not read)
    order = order[order.index(reader.parser.sequence.start):]
    seen, top, rep, ooo = set(), None, 0, 0
    for s in order:
        if s in seen:
            rep += 1
            continue
        ooo += top is not None and s < top
        seen.add(s)
        top = s if top is None else max(top, s)
    lost = sum(1 for s in range(order[0], top + 1) if s not in seen)
    st = reader.stats
    assert (st.frames_ok, st.lost, st.repeated, st.out_of_order) == (len(seen), lost, rep, ooo)
    assert "faults:" in p.stderr and "drop" in p.stderr


def test_the_emulator_on_a_localhost_socket_and_the_monitor_as_subprocesses():
    emu = subprocess.Popen([*OCUSIM, "hw", "emulate", "--link", "socket://127.0.0.1:0", "--maneuver", "navigate",
                            "--duration", "3", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = emu.stderr.readline()
    m = re.match(r"listening on (socket://127\.0\.0\.1:(\d+)) \(localhost only; the protocol authenticates no one\)",
                 line)
    assert m, line
    mon = ocusim(["hw", "monitor", "--link", m.group(1), "--duration", "1", "--json", "--quiet"])
    emu.send_signal(signal.SIGTERM)
    _, err = emu.communicate(timeout=30)
    assert emu.returncode == 143, err
    # the summary, then the line that says it was stopped (it read as a run that ended by itself)
    assert re.search(r"^stopped by SIGTERM at \d+\.\d{3} s of device time$", err.splitlines()[-1]), err
    out = json.loads(mon.stdout.strip().splitlines()[-1])
    assert out["exposures"] > 10 and out["stats"]["corrupt"] == 0 and out["stats"]["lost"] == 0
    assert out["hello"]["n_cameras"] == 3 and out["hello"]["name"].endswith("navigate")
    assert out["sensors"]["jaw"] == pytest.approx(1.0, abs=1e-3)  # navigate holds a vitrector: no jaw moves it
    # the text report says the same values, in their units
    said = re.search(r"^sensors: (.*)$", mon.stderr, flags=re.M)
    assert said, mon.stderr
    values = dict(item.split(" ", 1) for item in said.group(1).split(", "))
    assert set(values) == set(out["sensors"])
    assert float(values["jaw"]) == pytest.approx(out["sensors"]["jaw"], rel=1e-3)
    assert values["slit_lamp_x_mm"].endswith(" mm")


def test_spawn_emulator_gives_a_pty_url_for_the_run():
    proc = spawn_emulator(["--maneuver", "peel", "--duration", "5"])
    reader = LinkReader(proc.url, load_link_description(), n_cameras=3).open()
    ex, events = collect(reader, lambda ex, ev: len(ex) >= 20, 15)
    reader.close()
    code = proc.stop()
    assert len(ex) >= 20 and code == 143
    assert any(e.kind == "device_hello" for e in events)
    assert all(e.complete for e in ex[1:])  # the first may have begun before the reader opened
    assert sum(len(s) for s in ex[-1].spots) >= 6  # the three cameras see the rig's LEDs


@pytest.mark.parametrize(("args", "code", "message"), [
    (["--link", "socket://0.0.0.0:0"], 2, "listens on localhost only"),
    (["--link", "socket://127.0.0.1"], 2, "expected socket://HOST:PORT"),
    (["--link", "pty", "--faults", "drop=2"], 2, "--faults 'drop=2': a probability must be in [0, 1]"),
    (["--link", "pty", "--faults", "bogus=1"], 2, "unknown fault 'bogus'"),
    (["--link", "pty", "--faults", "silence=1"], 2, "expected silence=AT:FOR"),
    (["--link", "pty", "--duration", "0"], 2, "--duration 0: out of range"),
    (["--link", "pty", "--seed", "-1"], 2, "--seed -1: out of range"),
    (["--link", "pty", "--stream", "nothere.mcap"], 1, "--stream nothere.mcap: no such file"),
    (["--link", "pty", "--maneuver", "nothere"], 1, "--maneuver nothere: no such file"),
    (["--link", "pty", "--stream", str(PEEL), "--camera-hz", "100"], 2, "--camera-hz: not with --stream"),
    (["--link", "/nonexistent/port"], 1, "/nonexistent/port: cannot open the device's end of the link"),
    (["--link", "pty", "--link-config", "nothere.toml"], 1, "--link-config nothere.toml: no such file"),
])
def test_bad_emulate_input_is_one_line(args, code, message, capsys):
    """In this process (``ocusim.cli.main``, the path a subprocess takes; the tests above run real ones)."""
    from ocusim.cli import main

    got = main(["hw", "emulate", *args, "--duration", "1"] if "--duration" not in args else ["hw", "emulate", *args])
    err = capsys.readouterr().err
    assert got == code, err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and message in lines[0], err


def test_a_bad_link_description_is_one_line(tmp_path, capsys):
    from ocusim.cli import main

    bad = tmp_path / "link.toml"
    bad.write_text('[[sensors]]\nname = "x"\nchannel = 300\nkind = "pedal"\nraw = [0, 4095]\nrange = [0, 1]\n')
    assert main(["hw", "emulate", "--link", "pty", "--link-config", str(bad), "--duration", "1"]) == 1
    assert capsys.readouterr().err.strip() == (f"ocusim: error: {bad}: [[sensors]] #0 (x) channel = 300: expected "
                                               "an integer in [0, 255]")


def test_monitor_of_a_missing_port_and_of_a_silent_one(tmp_path):
    p = ocusim(["hw", "monitor", "--link", str(tmp_path / "none"), "--duration", "0.2"], check=False)
    assert p.returncode == 1 and p.stderr.strip().endswith("cannot open the link ([Errno 2] could not open port "
                                                           f"{tmp_path / 'none'}: [Errno 2] No such file or "
                                                           f"directory: '{tmp_path / 'none'}')")
    from mechanical.link import PtyPort
    port = PtyPort()
    p = ocusim(["hw", "monitor", "--link", port.url, "--duration", "0.5", "--json"], check=False)
    port.close()
    assert p.returncode == 1 and "nothing intact received in 0.5 s" in p.stderr.splitlines()[-1]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert [e["kind"] for e in out["events"]] == ["input_lost"]
