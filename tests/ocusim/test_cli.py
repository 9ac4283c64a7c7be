"""The command line end to end: help, demo, stream info, rig export, Ctrl-C, determinism, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mechanical.rig import load_rig
from tests.ocusim.procs import OCUSIM_TTY, TERMINAL_SIGINT, signal_when
from tracking.stream import stream_info

OCUSIM = [sys.executable, "-m", "ocusim"]


def run(args, cwd=None, check=True, **kw):
    p = subprocess.run([*OCUSIM, *args], cwd=cwd, capture_output=True, text=True, timeout=600, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"ocusim {args} exited {p.returncode}:\n{p.stdout}\n{p.stderr}")
    return p


@pytest.mark.parametrize("args", [[], ["demo"], ["record"], ["replay"], ["bench"], ["calibrate"], ["stream"],
                                  ["stream", "info"], ["rig"], ["rig", "export"], ["rig", "check"]])
def test_help_is_instant_and_imports_nothing_heavy(args):
    code = (f"import sys, runpy; sys.argv = ['ocusim', *{args!r}, '--help']\n"
            "try:\n    runpy.run_module('ocusim', run_name='__main__')\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('mrcal', 'cv2', 'warp', 'torch', 'pyrender', 'scipy', 'mcap') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    start = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "usage: ocusim" in p.stdout
    assert time.perf_counter() - start < 5.0


def test_demo_stream_info_and_summary(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nsnapshots_at_s = [0.2]\nwidth = 320\nheight = 240\n")
    out = tmp_path / "out"  # a new folder: an --out holding files (c.toml) would need --force
    p = run(["demo", "--out", str(out), "--duration", "0.4", "--images-every", "0.2", "--json", "--quiet",
             "--config", str(cfg)])
    summary = json.loads(p.stdout)  # nothing but the JSON on stdout (no library banners)
    assert summary["frames"] == 100
    assert [s["stage"] for s in summary["stages"]] == ["rig", "cameras", "tracking", "truth", "instruments", "poses",
                                                      "membrane", "render", "recorder"]
    assert {s["stage"]: s["calls"] for s in summary["stages"]} == {"rig": 400, "cameras": 100, "tracking": 100,
                                                                   "truth": 100, "instruments": 100, "poses": 100,
                                                                   "membrane": 400, "render": 12, "recorder": 100}
    # The microscope view: a side-by-side stereo video and PNG snapshots of each eye.
    import cv2

    video = cv2.VideoCapture(summary["video"])
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    ok, frame = video.read()
    assert ok and frame.shape == (240, 640, 3)
    assert sorted(Path(p).name for p in summary["snapshots"]) == ["snapshot_0.20s_left.png", "snapshot_0.20s_right.png"]
    for snap in summary["snapshots"]:
        img = cv2.imread(snap)
        assert img.shape == (240, 320, 3) and img.std() > 10  # a picture, not a blank
    poses = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert len(poses) == 100 and set(poses[0]) >= {"frame", "t", "leds", "views", "eye_rotation", "tools"}
    assert summary["tracking"]["all_tracked_share"] == 1.0
    assert max(e["rms_inplane_mm"] for e in summary["tracking"]["leds"].values()) < 0.01
    info = run(["stream", "info", str(out / "stream.mcap"), "--json"])
    info = json.loads(info.stdout)
    assert info["cameras"] == [0, 1, 2] and info["frames"] == 100 and info["complete"]
    assert info["channels"]["/cameras/1/image"]["messages"] == 2
    assert info["duration_s"] == pytest.approx(99 / 250)
    assert "rig.toml" in info["attachments"]
    table = run(["stream", "info", str(out / "stream.mcap")]).stdout
    assert "/cameras/2/spots" in table and "frames: 100" in table


def _contents(path):
    """Every message (topic, log time, bytes), attachment and metadata record of an MCAP file, by the official reader.
    (The chunking is not compared: a recorder writes its chunk out at least once a wall-clock second.)"""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        msgs = [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in r.iter_messages(log_time_order=False)]
        atts = [(a.name, a.data) for a in r.iter_attachments()]
        meta = [(m.name, m.metadata) for m in r.iter_metadata()]
    return msgs, atts, meta


def test_same_seed_same_contents_other_seed_other_contents(tmp_path):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        (tmp_path / name).mkdir()
        run(["demo", "--out", "out", "--duration", "0.3", "--seed", str(seed), "--images-every", "0.1", "--quiet",
             "--no-render"], cwd=tmp_path / name)
    a, b, c = (_contents(tmp_path / n / "out" / "stream.mcap") for n in "abc")
    assert len(a[0]) > 300 and a == b
    assert a[0] != c[0]


def test_rig_export_and_check(tmp_path):
    p = run(["rig", "export", str(tmp_path)])
    assert "rig.toml" in p.stdout
    rig = load_rig(tmp_path / "rig.toml")
    assert len(rig.cameras) == 3
    assert run(["rig", "export", str(tmp_path)], check=False).returncode == 1
    run(["rig", "export", str(tmp_path), "--force"])
    assert "ok" in run(["rig", "check", str(tmp_path / "rig.toml")]).stdout
    (tmp_path / "cameras" / "0.cameramodel").write_text("not a model")
    p = run(["rig", "check", str(tmp_path / "rig.toml")], check=False)
    assert p.returncode == 1 and "cameras/0.cameramodel" in p.stderr and "not a valid mrcal camera model" in p.stderr
    p = run(["demo", "--rig", str(tmp_path / "rig.toml"), "--out", str(tmp_path / "o"), "--quiet"], check=False)
    assert p.returncode == 1 and "not a valid mrcal camera model" in p.stderr
    assert "Traceback" not in p.stderr


def test_bad_config_and_maneuver_are_named(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[demo]\nduraton_s = 3\n")
    p = run(["demo", "--config", str(cfg), "--out", str(tmp_path)], check=False)
    assert p.returncode == 1 and "[demo] duraton_s: unknown key" in p.stderr
    p = run(["demo", "--maneuver", "pirouette", "--out", str(tmp_path)], check=False)
    assert p.returncode == 1 and "pirouette" in p.stderr and "Traceback" not in p.stderr


def _whole_poses(path: Path) -> list[dict]:
    """The whole lines of a growing ``poses.jsonl`` (none while it does not exist yet), parsed."""
    if not path.exists():
        return []
    data = path.read_bytes()
    return [json.loads(line) for line in data[:data.rfind(b"\n") + 1].splitlines()]


def _sigint_unblocked(pid: int) -> list[str]:
    """The threads of a process that could take a SIGINT sent to it, by the kernel's account (``/proc``): those whose
    mask does not block it, each as ``TID (where it waits)``."""
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            status = (task / "status").read_text()
            wchan = (task / "wchan").read_text()
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that ended meanwhile
        blocked = int(next(line for line in status.splitlines() if line.startswith("SigBlk:")).split()[1], 16)
        if not blocked & (1 << (signal.SIGINT - 1)):
            found.append(f"{task.name} ({wchan})")
    return found


def _ctrl_c_demo(tmp_path: Path, args: list[str], ready, what: str, poll_s: float, before_signal=None,
                 env: dict | None = None):
    """``ocusim demo --out TMP_PATH --duration 60 ARGS`` started as from a terminal and sent one SIGINT as soon as
    ``ready()`` returns something true (polled every ``poll_s``; 240 s at most, ``what`` naming what never came),
    after ``before_signal(proc)``. Checks what every Ctrl-C must leave: exit 130, "interrupted" and no traceback on
    stderr, the stream complete, its summary section readable by the official reader.

    Returns:
        (stderr, the stream's info, what ``ready`` returned, the reader's summary).
    """
    from mcap.reader import make_reader

    proc = subprocess.Popen([*OCUSIM_TTY, "demo", "--out", str(tmp_path), "--duration", "60", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _, err, seen = signal_when(proc, ready, f"the demo never {what}", poll_s, before=before_signal)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    info = stream_info(tmp_path / "stream.mcap")
    assert info["complete"], info
    with open(tmp_path / "stream.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return err, info, seen, summary


def test_ctrl_c_leaves_a_readable_stream(tmp_path):
    # Signalled once the run really runs: poses.jsonl (written as the loop goes, at least once a second) has reached
    # 0.3 s simulated, so the session's handlers are in place and the stream holds frames. No sleep: a loaded
    # machine takes as long as it takes to get there.
    def running():
        seen = _whole_poses(tmp_path / "poses.jsonl")
        return seen if seen and seen[-1]["t"] >= 0.3 else None

    def one_thread_takes_sigint(proc):
        # Every thread blocks SIGINT, the main one first, but the one that waits for it (mrcal's calls reset its
        # disposition to the default while they run: a SIGINT taken by any other thread in one of them would kill
        # the process, -2). The waiting thread shows SIGINT unblocked while inside sigtimedwait, and for a moment
        # after it wakes, before it runs again on a loaded machine.
        unblocked = _sigint_unblocked(proc.pid)
        assert len(unblocked) <= 1 and not any(u.startswith(f"{proc.pid} ") for u in unblocked), unblocked

    _, info, seen, summary = _ctrl_c_demo(tmp_path, ["--images-every", "0.5", "--no-render"], running,
                                          "reached 0.3 s simulated", 0.05, one_thread_takes_sigint,
                                          os.environ | {"COLUMNS": "120"})
    poses = _whole_poses(tmp_path / "poses.jsonl")
    assert (tmp_path / "poses.jsonl").read_bytes().endswith(b"\n")
    # stopped at a tick's end: every exposure up to it recorded and tracked (a pose line each), the ones seen
    # before the signal among them
    assert len(seen) <= info["frames"] == len(poses) < 60 * 250
    # The official reader agrees, using the summary section that the interrupted run still wrote.
    assert summary.statistics.message_count > 0


def test_ctrl_c_before_the_loop_still_leaves_a_readable_stream(tmp_path):
    # Ctrl-C the moment the stream is created, while the run is still being built (loading the physics): the
    # command says it was interrupted, exits 130, and the stream it had begun is a finished, readable file.
    _, info, _, _ = _ctrl_c_demo(tmp_path, ["--no-render"], (tmp_path / "stream.mcap").exists,
                                 "created its stream", 0.002)
    assert info["frames"] < 60 * 250, info


# A process busy in mrcal's numpysane-wrapped calls, as a run's tracking is: each call sets SIGINT to SIG_DFL while
# it runs. Every KeyboardInterrupt is counted and the work goes on; "ready" once the work has begun.
MRCAL_LOOP = TERMINAL_SIGINT + """
import sys
relay = sys.argv[1] == "relay"
if relay:
    from ocusim.interrupts import relay_sigint
    guard = relay_sigint().__enter__()
import numpy as np
import mrcal
p = np.random.default_rng(0).normal(size=(200_000, 3))
rt = np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
mrcal.transform_point_rt(rt, p)
print("ready", guard.unguarded if relay else -1, flush=True)
interrupts = 0
while True:
    try:
        while True:
            mrcal.transform_point_rt(rt, p)
    except KeyboardInterrupt:
        interrupts += 1
        print("interrupted", interrupts, flush=True)
        if interrupts == int(sys.argv[2]):
            break
"""


@pytest.mark.parametrize("relay", [False, True])
def test_ctrl_c_inside_mrcal_calls(relay):
    # Without the relay, a SIGINT that lands inside one of those calls kills the process outright (-2): the hazard
    # is real, and this load finds it within a few signals. With it, every one of 25 SIGINTs, sent while nearly
    # all the time is spent inside them, becomes a KeyboardInterrupt, and the process ends on its own.
    signals = 25
    proc = subprocess.Popen([sys.executable, "-c", MRCAL_LOOP, "relay" if relay else "plain", str(signals)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=Path(__file__).parents[2])
    try:
        ready = proc.stdout.readline().split()
        assert ready and ready[0] == "ready", proc.communicate()
        if relay:
            assert ready[1] == "0"  # entered before numpy started its threads: none can take SIGINT
        sent = 0
        while sent < signals:
            time.sleep(0.01)  # into the middle of a call (each takes milliseconds)
            proc.send_signal(signal.SIGINT)
            sent += 1
            line = proc.stdout.readline()
            if not line:
                break  # it died
            assert line.split() == ["interrupted", str(sent)], line
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if relay:
        assert proc.returncode == 0 and sent == signals, proc.stderr.read()
    else:
        assert proc.returncode == -signal.SIGINT and sent < signals


RELAYED_HANDLER = TERMINAL_SIGINT + """
import signal, sys, time
from ocusim.interrupts import relay_sigint
with relay_sigint() as relay:
    signal.signal(signal.SIGINT, {"ignore": signal.SIG_IGN, "default": signal.SIG_DFL}[sys.argv[1]])
    print("ready", flush=True)
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        time.sleep(0.01)
print("survived", relay.relayed, flush=True)
"""


def _sigint_once_ready(script: str, *args: str) -> tuple[int, str, str]:
    """Run ``script`` in a child, send it one SIGINT once it prints ``ready``; its exit status, stdout, stderr."""
    return _sigint_once([sys.executable, "-c", script, *args], lambda proc: proc.stdout.readline() == "ready\n")


def _sigint_once(argv: list[str], ready, timeout_s: float = 30) -> tuple[int, str, str]:
    """Run ``argv``, send it one SIGINT once ``ready(proc)`` (which reads its pipes) returns true; its exit status,
    stdout, stderr."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[2])
    try:
        assert ready(proc), proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


@pytest.mark.parametrize("handler", ["ignore", "default"])
def test_the_relay_keeps_an_ignored_or_default_sigint_as_it_was(handler):
    # Ignored, a SIGINT stays ignored; at its default, it still ends the process by SIGINT (exit status -2).
    code, out, err = _sigint_once_ready(RELAYED_HANDLER, handler)
    if handler == "ignore":
        assert code == 0 and out == "survived 1\n", (out, err)
    else:
        assert code == -signal.SIGINT and out == "", (out, err)


HELD_BLOCK = TERMINAL_SIGINT + """
import time
from ocusim.interrupts import relay_sigint, sigint_held
with relay_sigint():
    try:
        with sigint_held():
            print("ready", flush=True)
            end = time.monotonic() + 0.8
            while time.monotonic() < end:
                time.sleep(0.01)
            print("block done", flush=True)
        time.sleep(5)
        print("not interrupted", flush=True)
    except KeyboardInterrupt:
        print("interrupted after the block", flush=True)
"""


def test_a_sigint_inside_a_held_block_comes_after_it():
    code, out, err = _sigint_once_ready(HELD_BLOCK)
    assert code == 0 and out == "block done\ninterrupted after the block\n", (out, err)


def test_stream_info_on_a_truncated_file(tmp_path):
    run(["demo", "--out", str(tmp_path), "--duration", "0.4", "--quiet", "--no-render"])
    data = (tmp_path / "stream.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    p = run(["stream", "info", str(cut), "--json"], check=False)
    assert p.returncode == 1
    info = json.loads(p.stdout)
    assert not info["complete"] and info["broken_at_byte"] > 0 and 0 < info["frames"] < 100
    assert f"1 damaged byte range (the first at byte {info['broken_at_byte']})" in p.stderr
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is not mcap at all" * 10)
    p = run(["stream", "info", str(garbage)], check=False)
    assert p.returncode == 1 and "not an MCAP file" in p.stderr
    p = run(["stream", "info", str(tmp_path / "missing.mcap")], check=False)
    assert p.returncode == 1 and "no such file" in p.stderr


def test_module_entry_matches_script():
    exe = Path(sys.executable).parent / "ocusim"
    if exe.exists():
        p = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
        assert p.stdout.strip().startswith("ocusim ")


def test_an_interrupt_sent_by_a_process_names_it():
    # A SIGINT sent with kill(2) (not a terminal's Ctrl-C) ends the command as Ctrl-C does, and the one line says
    # which process sent it: an interrupt nobody asked for (CI met one in a benchmark) is traced to its sender.
    # signalled at its first progress line: the command runs
    code, _, err = _sigint_once([*OCUSIM_TTY, "bench", "laser", "--quick"], lambda proc: proc.stderr.readline(), 120)
    assert code == 130, err
    last = err.strip().splitlines()[-1]
    me = Path("/proc/self/cmdline").read_bytes().split(b"\0")[0].decode()  # as this process was started
    assert last.startswith(f"ocusim: interrupted (SIGINT from process {os.getpid()} ({me} "), last


def test_the_kernels_sigint_names_no_sender():
    from ocusim.interrupts import SI_TKILL, SI_USER, describe_sender

    assert describe_sender(os.getpid(), 0x80) is None  # SI_KERNEL: a terminal's Ctrl-C
    # kill(2) from outside this PID namespace (the kernel gives pid 0): said so, not taken for the terminal
    assert describe_sender(0, SI_USER) == "a process outside this one's PID namespace"
    for code in (SI_USER, SI_TKILL):  # kill(2), tgkill(2)
        mine = describe_sender(os.getpid(), code)
        assert mine.startswith(f"process {os.getpid()} (") and sys.executable.rsplit("/", 1)[-1] in mine, mine
    gone = subprocess.Popen(["true"])
    gone.wait()
    assert describe_sender(gone.pid, SI_USER) == f"process {gone.pid} (gone)"


def test_signals_that_are_ignored_stay_ignored():
    from ocusim.interrupts import catch_signals, restore_signals

    def handler(*_):
        pass

    before = {s: signal.getsignal(s) for s in (signal.SIGUSR1, signal.SIGUSR2)}
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    try:
        old = catch_signals({signal.SIGUSR1: handler, signal.SIGUSR2: handler})
        assert signal.getsignal(signal.SIGUSR1) == signal.SIG_IGN and signal.getsignal(signal.SIGUSR2) is handler
        assert old == {signal.SIGUSR2: before[signal.SIGUSR2]}
        restore_signals(old)
        assert signal.getsignal(signal.SIGUSR2) == before[signal.SIGUSR2]
    finally:
        for s, h in before.items():
            signal.signal(s, h)


# ocusim started with SIGINT and SIGHUP ignored, as a script's background job (or nohup) starts it: the process is
# exec'd with the dispositions in place, as a shell would leave them.
IGNORING = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "signal.signal(signal.SIGHUP, signal.SIG_IGN); os.execv(sys.executable, [sys.executable, *sys.argv[1:]])")


@pytest.mark.parametrize("sig", [signal.SIGTERM, None])
def test_a_run_started_ignoring_sigint_and_sighup_keeps_ignoring_them(tmp_path, sig):
    # Ctrl-C in the terminal (SIGINT to the foreground process group) must not stop a background job, nor a hangup
    # one started with nohup: the demo runs to its end, every exposure recorded. SIGTERM, not ignored, still stops it
    # (the control: the signals did arrive while the run ran).
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", IGNORING, "-m", "ocusim", "demo", "--out", str(out),
                             "--duration", "1.2", "--no-render", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not ((seen := _whole_poses(out / "poses.jsonl")) and seen[-1]["t"] >= 0.3):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the demo never reached 0.3 s simulated"
            time.sleep(0.02)
        for s in (signal.SIGINT, signal.SIGHUP, signal.SIGINT):
            proc.send_signal(s)
            time.sleep(0.05)
        if sig is not None:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    frames = stream_info(out / "stream.mcap")["frames"]
    if sig is None:
        assert proc.returncode == 0 and "interrupted" not in err, err
        assert frames == 300  # 1.2 s at 250 Hz
    else:
        assert proc.returncode == 143, err
        assert len(seen) <= frames < 300

# The commands whose every argument and sub-command's page must explain itself (run, calibrate: see their own tests).
DOCUMENTED = ("session", "report", "user", "exercise", "login", "stream", "replay")


def _walk(parser, path):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _walk(child, [*path, name])
        elif not isinstance(action, argparse._HelpAction | argparse._VersionAction):
            yield path, parser, action


def test_every_argument_and_sub_command_has_help(capsys):
    """`--help` of every sub-command says what it does and what each of its arguments is; a positional argument's
    placeholder is what its help page names (not argparse's bare ``name``/``file``)."""
    import argparse
    import importlib

    from ocusim.cli import main

    top = argparse.ArgumentParser(prog="ocusim")
    sub = top.add_subparsers(dest="command")
    for name in DOCUMENTED:
        importlib.import_module(f"ocusim.commands.{name}").add_parser(sub)
    missing, undescribed = [], set()
    for path, parser, action in _walk(top, []):
        if not action.help:
            named = "/".join(action.option_strings) or action.metavar or action.dest
            missing.append(f"ocusim {' '.join(path)} {named}")
        if len(path) > 1 and not parser.description:
            undescribed.add(f"ocusim {' '.join(path)}")
    assert missing == [] and sorted(undescribed) == []
    for verb in ("info", "replay"):
        with pytest.raises(SystemExit) as stop:
            main(["session", verb, "--help"])
        page = " ".join(capsys.readouterr().out.split())
        assert stop.value.code == 0 and "FILE.mcap the session file (`ocusim run --session`)" in page, page


def test_the_default_duration_is_the_configurations_whatever_the_maneuvers_length(tmp_path, capsys):
    """`record` and `demo` without --duration run `[demo] duration_s` (5 s), not the maneuver's length: navigate lasts
    7.2 s (its keyframes) and is recorded for 5 s; their help says so."""
    from mechanical.maneuvers import load_maneuver
    from mechanical.rig import default_rig
    from ocusim.cli import main
    from ocusim.config import load_config

    configured = load_config(None).demo.duration_s
    navigate = load_maneuver("navigate", default_rig().eye_radius_mm).duration_s
    assert configured == 5.0 and navigate > configured + 1.0
    for command in ("record", "demo"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        page = " ".join(capsys.readouterr().out.split())
        assert f"default: the configuration's [demo] duration_s, {configured:g} s, whatever the maneuver's length" \
               in page, page
    out = tmp_path / "nav.mcap"
    assert main(["record", "--maneuver", "navigate", "--out", str(out), "--images-every", "0", "--quiet"]) == 0
    capsys.readouterr()
    from mcap.reader import make_reader

    with open(out, "rb") as f:  # the official reader: one /cameras/0/spots message an exposure
        exposures = sum(1 for _, c, _ in make_reader(f).iter_messages(topics=["/cameras/0/spots"]))
    assert exposures == round(configured * load_config(None).loop.camera_hz), exposures


@pytest.mark.parametrize("command", [["run"], ["demo"], ["record"], ["hw", "emulate"]])
def test_the_help_names_every_built_in_maneuver(command, capsys):
    """`run --help` named three of the five built-in maneuvers (retinopexy ran all the same)."""
    from mechanical.maneuvers import BUILTIN
    from ocusim.cli import main

    with pytest.raises(SystemExit):
        main([*command, "--help"])
    page = " ".join(capsys.readouterr().out.split())
    start = page.rindex("--maneuver NAME|FILE.toml")  # its entry under the options, not the usage line
    assert all(name in page[start:start + 400] for name in BUILTIN), page[start:start + 400]


def test_the_readme_row_of_every_command_names_each_of_its_options():
    """The README's table of commands: a command's row (its first cell names ``ocusim COMMAND`` and, for a verb,
    the verb) mentions every option the command takes, so that an option is never only in ``--help``."""
    import re

    from ocusim.cli import _parser

    rows = [line.split(" | ") for line in (Path(__file__).parents[2] / "README.md").read_text().splitlines()
            if line.startswith("| `ocusim ")]
    options: dict[tuple[str, ...], set[str]] = {}
    for path, _, action in _walk(_parser(), []):
        options.setdefault(tuple(path), set()).update(o for o in action.option_strings if o.startswith("--"))
    unrowed, unnamed = [], []
    for path, opts in sorted(options.items()):
        command, verb = path[0], path[1] if len(path) > 1 else None
        mine = [" | ".join(r) for r in rows if re.search(rf"ocusim {command}(?![\w-])", r[0])
                and (verb is None or re.search(rf"(?<![\w-]){verb}(?![\w-])", r[0]))]
        if not mine:
            unrowed.append(" ".join(path))
        unnamed += [f"{' '.join(path)} {o}" for o in sorted(opts)
                    if not any(re.search(rf"{re.escape(o)}(?![\w-])", r) for r in mine)]
    assert unrowed == [] and unnamed == [], (unrowed, unnamed)


def test_every_value_has_a_placeholder_that_says_what_it_is():
    """No argparse default (the option's name in capitals: ``--seed SEED``, ``--config CONFIG``): every option that
    takes a value shows what to give (``N``, ``C.toml``, ``URL``) or its choices, and the same option shows the same
    placeholder in every command, unless what it takes differs (``--out``: a folder or a file; ``--exercise``: a
    curriculum name or a file; ``--source``: a stream or a session)."""
    from ocusim.cli import _parser

    defaults, shown = [], {}
    for path, _, action in _walk(_parser(), []):
        if not action.option_strings or action.nargs == 0:
            continue
        name = action.option_strings[-1]
        if action.metavar is None and action.choices is None:
            defaults.append(f"ocusim {' '.join(path)} {name}")
        shown.setdefault(name, set()).add(action.metavar if action.choices is None else "choices")
    differ = {name for name, metavars in shown.items() if len(metavars) > 1}
    assert defaults == [] and differ == {"--out", "--exercise", "--source"}, (defaults, differ)
