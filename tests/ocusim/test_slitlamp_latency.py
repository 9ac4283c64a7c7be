"""Input to frame in the slit-lamp mode: ``ocusim run --mode photocoagulation`` in the window (Xvfb), its keys sent as
the window's viewer sends them (datagrams into the run's key socket), measures each key's arrival to the first view
frame that shows it, prints the latency line as the vitrectomy mode does, and records it on ``/session/latency``."""

from __future__ import annotations

import glob
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ocusim.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_window_keys_are_measured_from_arrival_to_frame(xdisplay, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwidth = 160\nheight = 120\n")
    session = tmp_path / "k.mcap"
    short = tempfile.mkdtemp(prefix="okl")  # the key socket's folder (a Unix socket's path is short)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "ocusim", "run", "--mode", "photocoagulation", "--input",
                                 "keyboard", "--duration", "6", "--session", str(session), "--config", str(cfg)],
                                cwd=ROOT, env=dict(os.environ, DISPLAY=xdisplay, TMPDIR=short),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sent = 0
        try:
            deadline = time.monotonic() + 240
            while not (session.exists() and (found := glob.glob(os.path.join(short, "ocusim-keys-*", "events")))):
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "no published session and key socket in 240 s"
                time.sleep(0.05)
            path = found[0]
            for k in range(6):  # the base moved (held D) and the magnification stepped (M, N): each shows in the view
                for key, held in (("D", 0.25), ("M" if k % 2 == 0 else "N", 0.05)):
                    out.sendto(f"key_press {key}".encode(), path)
                    time.sleep(held)
                    out.sendto(f"key_release {key}".encode(), path)
                    time.sleep(0.15)
                    sent += 1
            stdout, stderr = proc.communicate(timeout=300)
        finally:
            out.close()
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    finally:
        shutil.rmtree(short, ignore_errors=True)
    assert proc.returncode == 0, stderr
    err = " ".join(stderr.split())
    assert "input to frame: median" in err and "ms over" in err, err
    from ocusim.sessionfile import LATENCY_TOPIC, read_session

    sf = read_session(session)
    measured = [x for m in sf.topic(LATENCY_TOPIC) for x in m["input_to_frame_ms"]]
    # every press changes the settings (a press and its release may share a frame: at least one input a press)
    assert len(measured) >= sent // 2, (len(measured), sent)
    assert all(0 < x < 60_000 for x in measured), measured
    capsys.readouterr()
    assert main(["session", "info", str(session), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["input_to_frame"]["inputs"] == len(measured)
    assert main(["session", "replay", str(session), "--check"]) == 0
