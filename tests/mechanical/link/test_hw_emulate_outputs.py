"""``ocusim hw emulate``'s outputs: ``--faults-log`` is a new file unless ``--force`` and is on disk as the run goes
(a SIGKILL leaves it up to its last second); ``sent`` counts the frames that went out, frames no host took or that
found the output full are "not sent", never faults, and the faults are only those asked for, counted as injected.

Real components: the emulator as a subprocess, its pty pair read by this test (os.open of the slave's path) or its
localhost socket left unconnected; the emulator in this process over a real pty (os.openpty) that nobody reads until
it is full. What went out is counted here with the link's deframer, from the bytes read."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mechanical.link import Emulator, MsgType, PtyPort, frames_source, parse_faults
from mechanical.link.framing import Deframer

from .test_link_pty import N_CAMERAS, description, synthetic_frames

OCUSIM = [sys.executable, "-m", "ocusim"]


def read_all(fd: int, stop: threading.Event, got: list, quiet_s: float = 0.0) -> None:
    """Read ``fd`` (non-blocking) into ``got`` as (arrival, bytes) until ``stop`` and ``quiet_s`` without data, or
    the other end is gone."""
    last = time.monotonic()
    while True:
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            if stop.is_set() and time.monotonic() - last >= quiet_s:
                return
            time.sleep(0.002)
            continue
        except OSError:  # EIO: the emulator closed its master
            return
        if not data:
            return
        last = time.monotonic()
        got.append((last, data))


def wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.is_symlink():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout_s, "the emulator's pty did not come"
        time.sleep(0.01)


def log_lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


# --- defect 1: --faults-log -------------------------------------------------------------------------------------

def test_an_existing_faults_log_is_refused_without_force_and_replaced_with_it(tmp_path):
    log = tmp_path / "a.mcap"
    session = os.urandom(452_000)  # a recorded session's bytes, say
    log.write_bytes(session)
    args = [*OCUSIM, "hw", "emulate", "--link", "socket://127.0.0.1:0", "--faults-log", str(log), "--duration",
            "0.3", "--quiet"]
    p = subprocess.run(args, capture_output=True, text=True, timeout=120)
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 1 and len(lines) == 1, p.stderr
    assert "--faults-log" in lines[0] and "exists" in lines[0] and "--force" in lines[0]
    assert log.read_bytes() == session  # nothing touched, and nothing listened
    p = subprocess.run([*args, "--force"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    got = log_lines(log)
    assert got[0]["kind"] == "stamp" and "--force" in got[0]["command"] and got[-1]["kind"] == "end"


def test_a_killed_emulator_leaves_its_faults_log_up_to_its_last_second(tmp_path):
    link, log = tmp_path / "tty", tmp_path / "faults.jsonl"
    proc = subprocess.Popen([*OCUSIM, "hw", "emulate", "--link", f"pty:{link}", "--maneuver", "navigate",
                             "--duration", "60", "--faults", "drop=0.05", "--faults-log", str(log), "--quiet"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    got: list = []
    stop = threading.Event()
    try:
        wait_for(link, proc)
        fd = os.open(link, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        reader = threading.Thread(target=read_all, args=(fd, stop, got))
        reader.start()
        time.sleep(3.5)
        assert proc.poll() is None, proc.communicate()
        killed = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    reader.join(10)
    os.close(fd)
    deframer, seen = Deframer(), []
    for t, data in got:
        seen += [(t, f.seq) for f in deframer.feed(data)]
    early = {s for t, s in seen if t < killed - 1.0}
    assert len(early) > 1000  # about 2.5 s of exposures, sensor samples and heartbeats
    lines = log_lines(log)  # every line whole, though killed
    assert lines[0]["kind"] == "stamp" and all(x["kind"] != "end" for x in lines)
    logged = {x["seq"] for x in lines if x["kind"] == "delivery" and x["intact"]}
    assert early <= logged, sorted(early - logged)[:10]
    drops = {x["seq"] for x in lines if x["kind"] == "drop"}
    assert drops and not drops & {s for _, s in seen}
    # every frame numbered before the last one read a second before the kill is either delivered or dropped
    assert set(range(max(early) + 1)) <= logged | drops


# --- defect 2: what went out, what did not, what was injected --------------------------------------------------

@pytest.mark.parametrize("faults", ["", "drop=0.1,dup=0.1,reorder=0.1:3"])
def test_a_full_pty_counts_only_the_frames_that_went_out(faults):
    """The emulator in this process, unpaced, over a pty nobody reads until it ends: most frames find the pty full.
    What this test then reads from the pty is exactly what the report says was sent."""
    desc = description(camera_hz=500.0, sensor_hz=250.0)
    port = PtyPort(write_wait_s=0.005)
    src = frames_source(synthetic_frames(400, 500.0, 5), N_CAMERAS, 500.0, desc)
    emu = Emulator(src, port, desc, parse_faults(faults), seed=3, realtime=False, keep_log=True)
    report = emu.run()
    got: list = []
    fd = os.open(port.tty, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        done = threading.Event()
        done.set()
        read_all(fd, done, got, quiet_s=0.3)  # stops once nothing came for 0.3 s
    finally:
        os.close(fd)
        port.disconnect()
    wire = b"".join(d for _, d in got)
    frames = Deframer().feed(wire)
    assert len(wire) == report.bytes
    assert report.not_sent["overflow"] > report.frames // 2  # the pty was full for most of the run
    # sent: frames that went out whole, by type; the rest of those numbered found the output full or were dropped
    assert sum(report.sent.values()) == len(frames) < report.frames
    by_type = {}
    for f in frames:
        name = MsgType(f.type).name.lower()
        by_type[name] = by_type.get(name, 0) + 1
    assert by_type == report.sent
    injected = {}
    for r in emu.injector.log if emu.injector is not None else ():
        injected[r.kind] = injected.get(r.kind, 0) + 1
    assert report.faults == injected and set(injected) <= {"drop", "dup", "reorder"}
    copies = injected.get("dup", 0)
    assert report.frames + copies == sum(report.sent.values()) + report.not_sent["overflow"] + injected.get("drop", 0)


@pytest.mark.parametrize(("link", "faults"), [
    ("socket", "drop=0.02"),
    ("socket", "drop=0.02,disconnect=0.4:0.3"),
    ("pty", "drop=0.02"),
])
def test_the_summary_says_what_went_out_and_which_faults_were_injected(tmp_path, link, faults):
    """A socket no host connects to, or a pty nobody reads: nothing or little goes out, and the summary says why
    apart from the faults, which are what --faults asked for, counted as the log has them."""
    log = tmp_path / "faults.jsonl"
    url = "socket://127.0.0.1:0" if link == "socket" else f"pty:{tmp_path / 'tty'}"
    p = subprocess.run([*OCUSIM, "hw", "emulate", "--link", url, "--maneuver", "navigate", "--duration", "1.5",
                        "--faults", faults, "--faults-log", str(log), "--json", "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout.strip().splitlines()[-1])
    summary = p.stderr.strip().splitlines()[-1]
    lines = log_lines(log)
    logged = {}
    for x in lines[1:-1]:
        logged[x["kind"]] = logged.get(x["kind"], 0) + 1
    sent = sum(report["sent"].values())
    assert sent == sum(1 for x in lines if x["kind"] == "delivery" and x["intact"])
    ns = report["not_sent"]
    m = re.search(r"^(\d+) frames sent in .*; not sent \(no host connected: (\d+); output full: (\d+)\)", summary)
    assert m, summary
    assert (int(m[1]), int(m[2]), int(m[3])) == (sent, ns.get("no_host", 0), ns.get("overflow", 0))
    if link == "socket":
        assert sent == 0 and ns["no_host"] > 1000 and "overflow" not in ns
    else:
        assert 0 < sent < 400 and ns["overflow"] > 1000 and "no_host" not in ns
    asked = {k.split("=")[0] for k in faults.split(",")}
    assert set(report["faults"]) == asked, summary
    assert report["faults"]["drop"] == logged["drop"] > 0
    assert re.search(rf"; faults: .*drop {logged['drop']}\b", summary), summary
    assert "overflow" not in summary.split("; faults:")[1] and "no_host" not in summary
    if "disconnect" in asked:
        assert report["faults"]["disconnect"] == logged["disconnect"] == 1
        assert f"disconnect 1 ({ns['disconnect']} frames withheld)" in summary and ns["disconnect"] > 200
    assert report["frames"] == sent + sum(ns.values()) + report["faults"]["drop"]
