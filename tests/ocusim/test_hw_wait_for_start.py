"""``ocusim hw emulate --wait-for-start`` says what it waited for and how long, as the host's own clock measures it:
over a real pty pair, a host that sends START after a wait it times itself, and one that never sends it (the
emulator stopped by SIGTERM while it waits). It used to print "frames sent in 0.00 s (0.000 s of device time)" after
seconds of heartbeats, the wait counted nowhere."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from mechanical.link import LinkReader, Opcode, load_link_description

OCUSIM = [sys.executable, "-m", "ocusim"]
PEEL = Path(__file__).resolve().parents[1] / "data" / "peel_short.mcap"  # 100 exposures at 250 Hz: 0.4 s
WAIT_S = 1.5  # how long the host holds START back


def _hello(reader: LinkReader, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(e.kind == "device_hello" for e in reader.poll().events):
            return
        time.sleep(0.005)
    raise AssertionError("no hello from the emulator")


def _emulator(link: Path) -> subprocess.Popen:
    return subprocess.Popen([*OCUSIM, "hw", "emulate", "--link", f"pty:{link}", "--stream", str(PEEL), "--quiet",
                             "--json", "--wait-for-start"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _host(tmp_path: Path, act) -> tuple[int, str, str, float]:
    """An emulator waiting for START over a real pty pair, and a host that does ``act(reader, emu)`` once the
    emulator's hello came: the emulator's return code, stdout, stderr, and how long the host saw it wait (s, from
    the hello to the end of ``act``)."""
    link = tmp_path / "tty"
    reader = LinkReader(str(link), load_link_description(), n_cameras=3, wait_for_port=True).open()
    emu = _emulator(link)
    try:
        _hello(reader)
        seen = time.monotonic()  # the emulator is waiting from before its hello
        act(reader, emu)
        held = time.monotonic() - seen
        out, err = emu.communicate(timeout=60)
    finally:
        if emu.poll() is None:
            emu.kill()
        reader.close()
    return emu.returncode, out, err, held


def test_the_wait_for_start_is_said_as_long_as_the_host_held_it(tmp_path):
    def start_later(reader, emu) -> None:
        time.sleep(WAIT_S)
        reader.command(Opcode.START)

    code, out, err, held = _host(tmp_path, start_later)
    assert code == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["started"] is True and report["device_s"] > 0.3
    # at least as long as the host saw it wait; not more than the start-up before its hello besides
    assert held - 0.05 <= report["waited_for_start_s"] <= held + 5.0, (held, report)
    summary = next(x for x in err.splitlines() if " frames sent in " in x)
    m = re.search(r"frames sent in (\d+\.\d+) s \(waited (\d+\.\d+) s for the host's START, then streamed "
                  r"(\d+\.\d+) s of device time in (\d+\.\d+) s\)", summary)
    assert m, summary
    total, waited, device, streamed = map(float, m.groups())
    assert waited >= held - 0.05 and device == round(report["device_s"], 3)
    # the parts add up; held to real time, the stream took no less wall time than its device time
    assert abs(total - (waited + streamed)) <= 0.011 and streamed >= device - 0.05


def test_a_start_that_never_comes_is_said_so_with_the_wait(tmp_path):
    def never(reader, emu) -> None:
        time.sleep(WAIT_S)
        emu.send_signal(signal.SIGTERM)

    code, out, err, held = _host(tmp_path, never)
    assert code == 143, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["started"] is False and report["device_s"] == 0.0 and "centroids" not in report["sent"]
    assert held - 0.05 <= report["waited_for_start_s"] <= held + 5.0, (held, report)
    lines = err.splitlines()
    m = re.search(r"^(\d+) frames sent in (\d+\.\d+) s \(waited (\d+\.\d+) s for the host's START, which never "
                  r"came: nothing streamed, 0 s of device time\)", lines[-2])
    assert m, err
    assert int(m.group(1)) == sum(report["sent"].values()) and float(m.group(3)) >= held - 0.05
    assert re.search(r"^stopped by SIGTERM at 0\.000 s of device time, \d+\.\d\d s into the wait for the host's "
                     r"START$", lines[-1]), err


def test_a_start_then_a_stop_is_still_a_start_that_came(tmp_path):
    """The review's case: a host that sends START, takes frames, then STOP before the stream's end. The emulator's
    streaming state at the end is False again; its line and JSON had said START "never came", with frames sent."""
    def start_then_stop(reader, emu) -> None:
        time.sleep(0.3)
        reader.command(Opcode.START)
        deadline = time.monotonic() + 30
        while not reader.poll().exposures:  # frames came: it streams
            assert time.monotonic() < deadline, "no centroid packet after START"
            time.sleep(0.002)
        reader.command(Opcode.STOP)

    code, out, err, _ = _host(tmp_path, start_then_stop)
    assert code == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["started"] is True and report["sent"].get("centroids", 0) > 0, report
    assert report["not_sent"].get("stopped", 0) > 0, report  # the STOP took: frames were held back after it
    assert "then streamed" in err and "never came" not in err, err
