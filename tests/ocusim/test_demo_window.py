"""``ocusim demo --window``: the live microscope view under a real X server (Xvfb), real time, and the run's end
when the window goes away."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ocusim.cli import main
from ocusim.config import apply, load_config
from ocusim.demo import run_demo
from tracking.stream import stream_info

SMALL = {"render": {"width": 160, "height": 120, "snapshots_at_s": [], "video": False}}


def test_demo_window_runs_in_real_time(xdisplay, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwidth = 160\nheight = 120\nvideo = false\nsnapshots_at_s = []\n")
    env = dict(os.environ, DISPLAY=xdisplay)
    p = subprocess.run([sys.executable, "-m", "ocusim", "demo", "--window", "--duration", "0.6", "--json",
                        "--quiet", "--out", str(tmp_path / "out"), "--config", str(cfg)],
                       capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["window"]["mode"] == "side_by_side"
    renders = {t["stage"]: t["calls"] for t in s["stages"]}["render"]
    assert s["window"]["shown"] + s["window"]["dropped"] == renders == 18  # 0.6 s at 30 Hz
    assert s["window"]["shown"] >= 9
    assert s["wall_s"] >= 0.6 * 0.98  # never ahead of the wall clock
    assert s["stopped_by"] is None


def _viewer_pids() -> list[int]:
    me = os.getpid()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == me and b"render.viewer" in cmd:
            out.append(int(d.name))
    return out


def test_window_lost_ends_the_run_and_keeps_the_stream(xdisplay, tmp_path, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    config = apply(load_config(None), SMALL | {"render": SMALL["render"] | {"window": "two"},
                                               "demo": {"duration_s": 3.0}}, "test")
    killed = []

    def progress(done: float, total: float) -> None:
        if done >= 0.3 and not killed:
            pids = _viewer_pids()
            assert len(pids) == 1
            os.kill(pids[0], signal.SIGKILL)  # a viewer that crashed, or was killed
            killed.append(time.perf_counter())

    result = run_demo(config, tmp_path, {"command": "test"}, progress)
    # Not the user's close: a lost window says how it went.
    assert killed and result.interrupted
    assert result.stopped_by == "window lost: the viewer process ended with code -9 (signal 9)"
    assert 0.3 <= result.simulated_s < 1.0
    info = stream_info(result.stream)
    assert info["complete"] and info["frames"] == result.frames > 0
    assert not _viewer_pids()


def test_window_without_display_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DISPLAY", ":9875")
    code = main(["demo", "--window", "--duration", "0.1", "--quiet", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1
    assert "window: could not open" in err and "DISPLAY=':9875'" in err


def test_window_with_no_render_is_a_usage_error(tmp_path, capsys):
    assert main(["demo", "--window", "--no-render", "--out", str(tmp_path)]) == 2
    assert "--window with --no-render" in capsys.readouterr().err


def test_window_mode_and_render_off_are_checked(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwindow = \"three\"\n")
    assert main(["demo", "--config", str(cfg), "--out", str(tmp_path)]) == 1
    assert f"{cfg}: [render] window = 'three': must be one of '', 'side_by_side', 'two'" in capsys.readouterr().err
    cfg.write_text("[render]\nenabled = false\n")
    assert main(["demo", "--window", "two", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert "a window (two) shows the render, which is off" in capsys.readouterr().err
