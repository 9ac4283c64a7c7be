"""Session files of ``ocusim run``: read back, replayed deterministically (``ocusim session replay --check``), and
refused clearly when cut off, tampered with or of a newer format, keeping every good record before the damage.

The sessions are real runs (the virtual rig running the peel maneuver, the membrane at 1 kHz, the tracker); the
tampered files are made by rewriting a real file with the official MCAP writer (valid CRCs: only the session's
checksums can tell) or by changing one byte outside any CRC.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ocusim.cli import main
from ocusim.config import apply, load_config
from ocusim.live import LiveOptions, run_live
from ocusim.recording import EVENTS_TOPIC
from ocusim.session_replay import check_session
from ocusim.sessionfile import (
    CHECKSUM_TOPIC,
    FORMAT_KEY,
    LATENCY_TOPIC,
    TISSUE_TOPIC,
    SessionError,
    read_session,
)
from tests.ocusim.procs import signal_when

ROOT = Path(__file__).resolve().parents[2]


def _config():
    return apply(load_config(None), {"demo": {"images_every_s": 0.0}, "render": {"enabled": False}}, "test")


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("session") / "s.mcap"
    result = run_live(_config(), LiveOptions(session=path, duration_s=2.4, maneuver="peel"), {"command": "test"})
    assert result.stopped_by is None and abs(result.simulated_s - 2.4) < 1e-9
    return path


def _copy(src: Path, dst: Path, change=None, metadata=None) -> Path:
    """Rewrite ``src`` record by record with the official writer (CRCs valid); ``change(topic, msg)`` may return a
    replacement message, ``metadata(name, dict)`` a replacement record."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as out:
        r = make_reader(f)
        w = Writer(out, chunk_size=32 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="ocusim", library="test")
        for md in r.iter_metadata():
            w.add_metadata(md.name, metadata(md.name, dict(md.metadata)) if metadata else dict(md.metadata))
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schemas, channels = {}, {}
        for sch, ch, m in r.iter_messages(log_time_order=False):
            if ch.id not in channels:
                if sch.id not in schemas:
                    schemas[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schemas[sch.id], dict(ch.metadata))
            data = m.data
            if change is not None:
                new = change(ch.topic, json.loads(data))
                if new is not None:
                    data = json.dumps(new, separators=(",", ":")).encode()
            w.add_message(channels[ch.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()
    return dst


def test_session_holds_what_design_says(session):
    sf = read_session(session)
    assert sf.problem is None and sf.finished and sf.tampered is None
    assert {"rig.toml", "config.toml", "maneuver.toml", "cameras/0.cameramodel"} <= set(sf.attachments)
    assert sf.stamp[FORMAT_KEY] == "1"
    # one checksum at least a wall-clock second, the last one covering every record before it
    assert sf.checkpoints == len(sf.topic(CHECKSUM_TOPIC)) >= 2
    kinds = [e["kind"] for e in sf.topic(EVENTS_TOPIC)]
    assert kinds[0] == "run_start" and kinds[-1] == "run_end"
    tissue = sf.topic(TISSUE_TOPIC)
    assert [r["tick"] for r in tissue] == [999, 1999, 2399]  # every simulated second and the run's end
    assert len(sf.topic("/cameras/0/spots")) == 600  # 2.4 s at 250 Hz


def test_replay_check_equals_the_recording(session, capsys):
    assert main(["session", "replay", str(session), "--check", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["equal"] and out["tissue_compared"] == 3 and out["events_compared"] >= 1
    rec = read_session(session).topic(TISSUE_TOPIC)[-1]
    assert out["final_tissue"]["tissues"] == rec["tissues"]


def test_replay_check_is_as_quiet_as_a_run(session):
    """On the real file descriptors (Warp's C library writes to fd 2 itself): nothing but the JSON on stdout and the
    one result line on stderr, as ``run`` and ``demo``; it printed Warp's ``Warp CUDA warning: Could not find or load
    the NVIDIA CUDA driver`` on a machine without one."""
    p = subprocess.run([sys.executable, "-m", "ocusim", "session", "replay", str(session), "--check", "--quiet",
                        "--json"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["equal"]
    assert "Warp" not in p.stderr and "Warp" not in p.stdout, p.stderr
    assert " ".join(p.stderr.split()).startswith(f"{session}: the replay equals the recording"), p.stderr


def test_replay_names_the_first_difference(session, tmp_path):
    # the same inputs through a stiffer membrane: the tissue (and its events) must differ, and be named
    cfg = tmp_path / "c.toml"
    cfg.write_text("[membrane]\nstiffness_n_per_m = 400.0\n")
    res = check_session(session, config=cfg)
    assert not res.equal
    # the first checksum already differs (a stiffer sheet settles elsewhere), named with its time and tick
    assert res.difference.startswith("tissue membrane at t = 0.999 s (tick 999): recorded ")


def test_an_overlay_of_a_camera_rate_the_replay_cannot_take_is_refused(session, tmp_path):
    # the exposures are applied at their recorded ticks, so another [loop] camera_hz was ignored and the check said
    # "equals"; the recorded rate itself is taken
    from ocusim.config import ConfigError

    cfg = tmp_path / "c.toml"
    cfg.write_text("[loop]\ncamera_hz = 100\n")
    with pytest.raises(ConfigError, match=r"\[loop\] camera_hz = 100: the session's exposures came at 250 Hz"):
        check_session(session, config=cfg)
    cfg.write_text("[loop]\ncamera_hz = 250\n")
    assert check_session(session, config=cfg).equal


def test_info(session, capsys):
    assert main(["session", "info", str(session), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["problem"] is None and info["exposures"] == 600
    assert info["input_to_frame"] is None  # no view: no frame showed any input


def test_rewritten_file_is_refused(session, tmp_path, capsys):
    # one event moved a tenth of a millisecond, the file rewritten with valid CRCs: only the checksums tell
    sf = read_session(session)
    first = [e["t"] for e in sf.topic(EVENTS_TOPIC) if e["kind"] != "run_start"][0]

    def change(topic, msg):
        if topic == EVENTS_TOPIC and msg["t"] == first:
            return msg | {"t": msg["t"] + 1e-4}
        return None

    bad = _copy(session, tmp_path / "tampered.mcap", change)
    got = read_session(bad)
    assert got.damage == [] and got.tampered and "tampered with" in got.tampered
    assert main(["session", "replay", str(bad), "--check"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tampered with" in err[0] and str(bad) in err[0]
    assert main(["session", "info", str(bad)]) == 1


def test_tampered_chunk_keeps_every_record_before_it(session, tmp_path, capsys):
    sf = read_session(session)
    checks = sf.topic(CHECKSUM_TOPIC)
    data = bytearray(session.read_bytes())
    # a byte in the middle of what the third checkpoint covers and the second does not
    at = (checks[1]["bytes"] + checks[2]["bytes"]) // 2
    data[at] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    got = read_session(bad)
    assert got.tampered and got.proven_bytes == checks[1]["bytes"]
    assert got.proven_t == checks[1]["t"]
    kept = [(topic, t) for topic, t, _ in got.messages]
    before = [(topic, t) for topic, t, _ in sf.messages if t < checks[1]["t"] - 1e-6]
    assert set(before) <= set(kept) and len(kept) < len(sf.messages)
    assert main(["session", "replay", str(bad), "--check"]) == 1
    assert "tampered with" in capsys.readouterr().err


def test_one_byte_outside_any_crc_is_found(session, tmp_path):
    data = bytearray(session.read_bytes())
    at = data.index(b"ocusim run") if b"ocusim run" in data else data.index(b"test")
    data[at] ^= 0x20  # the command line in the metadata record: no CRC covers it
    bad = tmp_path / "byte.mcap"
    bad.write_bytes(bytes(data))
    sf = read_session(bad)
    assert sf.tampered and sf.proven_bytes == 0 and sf.messages == []


def test_records_added_after_the_last_checksum_are_found(session, tmp_path):
    sf = read_session(session)
    last = sf.topic(CHECKSUM_TOPIC)[-1]

    def change(topic, msg):
        if topic == EVENTS_TOPIC and msg["kind"] == "run_end":
            return msg | {"data": msg["data"] | {"stopped_by": "forged"}}
        return None

    bad = _copy(session, tmp_path / "late.mcap", change)
    got = read_session(bad)
    assert got.tampered and got.proven_bytes <= last["bytes"]


def test_newer_format_is_refused(session, tmp_path, capsys):
    newer = _copy(session, tmp_path / "newer.mcap",
                  metadata=lambda name, md: md | {FORMAT_KEY: "2"} if name == "ocusim" else md)
    with pytest.raises(SessionError, match="session format 2 is newer than this ocusim reads"):
        read_session(newer)
    assert main(["session", "info", str(newer)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "newer" in err[0]


def test_an_led_stream_is_not_a_session(tmp_path, capsys):
    stream = tmp_path / "stream.mcap"
    assert main(["record", "--out", str(stream), "--duration", "0.1", "--quiet", "--images-every", "0"]) == 0
    assert main(["session", "info", str(stream)]) == 1
    assert "not an ocusim session" in capsys.readouterr().err


def test_truncated_file_keeps_records_up_to_the_cut(session, tmp_path, capsys):
    data = session.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    sf = read_session(cut)
    assert not sf.finished and sf.tampered is None and sf.checkpoints >= 1
    assert "truncated" in sf.problem
    assert main(["session", "info", str(cut)]) == 1
    # every record before the cut is kept, and what survived replays up to its last tissue checksum
    whole = read_session(session)
    assert 0 < len(sf.messages) < len(whole.messages)
    assert sf.messages == whole.messages[:len(sf.messages)]
    assert sf.topic(TISSUE_TOPIC)
    # what survived replays up to its last tissue checksum that its checksums prove; a cut before the first such is
    # refused, naming it; the cuts go on to one where checkpoints prove tissue checksums
    for share in (0.7, 0.8, 0.9, 0.95, 0.99):
        cut.write_bytes(data[: int(len(data) * share)])
        sf = read_session(cut)
        if _proven_tissue(sf):
            break
        with pytest.raises(SessionError, match="cut off before its first tissue checksum that its checksums prove"):
            check_session(cut)
    assert _proven_tissue(sf) >= 1
    res = check_session(cut)
    assert res.equal and res.tissue_compared == _proven_tissue(sf)
    assert res.uncompared is not None and res.uncompared.unproven == sf.unproven  # said as cut off, with what is left
    assert any("truncated" in n for n in res.notes)  # the file's problem, as session info names it


def _proven_tissue(sf) -> int:
    """The tissue checksums of a cut-off file that come before every record its checkpoints do not prove (the
    ``sf.unproven`` records at its end, checksums not counted)."""
    i, seen = len(sf.messages), 0
    while seen < sf.unproven:
        i -= 1
        seen += sf.messages[i][0] != CHECKSUM_TOPIC
    limit = min((t for topic, t, _ in sf.messages[i:] if topic != CHECKSUM_TOPIC), default=float("inf"))
    return sum(1 for topic, t, _ in sf.messages[:i] if topic == TISSUE_TOPIC and t < limit)


def test_killed_run_reads_back_to_its_last_flush_and_replays(tmp_path):
    path = tmp_path / "killed.mcap"
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nenabled = false\n")
    p = subprocess.Popen([sys.executable, "-m", "ocusim", "run", "--maneuver", "peel", "--duration", "60",
                          "--no-render", "--session", str(path), "--config", str(cfg), "--quiet"],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def proven_tissue() -> bool:
        """A tissue checksum that a checkpoint proves: what the check of a cut-off file compares."""
        if not (path.exists() and path.stat().st_size > 0):
            return False
        try:
            return bool(_proven_tissue(read_session(path)))
        except SessionError:
            return False

    signal_when(p, proven_tissue, "no proven tissue checksum in 120 s", poll_s=0.5, settle_s=0.3,
                signum=signal.SIGKILL, wait_s=120, end_s=10)
    sf = read_session(path)
    assert not sf.finished and sf.tampered is None and sf.checkpoints >= 1
    assert sf.topic(TISSUE_TOPIC) and sf.topic("/cameras/0/spots")
    res = check_session(path)
    assert res.equal, res.difference
    assert res.tissue_compared >= 1


def test_latency_channel_schema(session):
    assert read_session(session).topic(LATENCY_TOPIC) == []


def test_scores_are_written_checked_and_read_back(tmp_path, capsys):
    from mechanical.rig import default_rig
    from ocusim.sessionfile import SCORES_TOPIC, open_session, write_score
    from ocusim.stages.recorder import RecorderStage
    from ocusim.state import SimState

    path = tmp_path / "scores.mcap"
    w = open_session(path, default_rig(), {"command": "test"}, "")
    recorder = RecorderStage(w, checksum=True)
    recorder.open(SimState())
    msg = write_score(w, 12.5, "peel", 87.5, {"efficiency": 40.0}, [{"kind": "retina_contact", "points": -2.5}])
    with pytest.raises(SessionError, match="must be a number in 0..100"):
        write_score(w, 13.0, "peel", 101.0)
    # as an older version wrote it: no t, a penalty without its points
    old = {"exercise": "navigation", "score": 50.0, "penalties": [{"complication": "retinal break", "points": None}]}
    w.message(SCORES_TOPIC, 13.0, old)
    recorder.close()  # the last checksum covers the scores
    sf = read_session(path)
    assert sf.problem is None and sf.topic(SCORES_TOPIC) == [msg, old]
    # session info says them in words too (they were in --json only)
    capsys.readouterr()
    assert main(["session", "info", str(path)]) == 0
    said = " ".join(capsys.readouterr().out.split())
    assert "score: peel 87.5 at t = 12.500 s (penalties: retina_contact -2.5)" in said, said
    assert "score: navigation 50.0 (penalties: retinal break)" in said, said


def test_session_info_says_the_last_tissue_checksum(session, capsys):
    last = read_session(session).topic(TISSUE_TOPIC)[-1]
    assert main(["session", "info", str(session)]) == 0
    said = " ".join(capsys.readouterr().out.split())
    names = ", ".join(f"{name} {digest[:16]}" for name, digest in sorted(last["tissues"].items()))
    assert f"tissue at t = {last['t']:.3f} s: {names}" in said and "score:" not in said, said


def test_replay_in_the_window_plays_to_the_end(xdisplay, session, tmp_path):
    import os

    env = dict(os.environ, DISPLAY=xdisplay)
    cfg_text = read_session(session).attachments["config.toml"].decode()
    assert "width = 640" in cfg_text  # the recorded run's view, replayed as it was configured
    p = subprocess.run([sys.executable, "-m", "ocusim", "session", "replay", str(session), "--speed", "16",
                        "--exit-at-end", "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    assert "replayed to 2.400 s" in p.stderr


def test_interrupted_run_leaves_a_complete_session(tmp_path):
    path = tmp_path / "stopped.mcap"
    # started as from a terminal, SIGINT at Python's default: a runner with SIGINT ignored (a script's background
    # job, CI) would pass it on ignored, and the run would rightly keep ignoring it
    terminal = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); import runpy; "
                "runpy.run_module('ocusim', run_name='__main__', alter_sys=True)")
    p = subprocess.Popen([sys.executable, "-c", terminal, "run", "--emulate", "--duration", "60", "--no-render",
                          "--session", str(path), "--quiet"], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            time.sleep(0.5)
            try:
                if path.exists() and read_session(path).topic(TISSUE_TOPIC):
                    break
            except SessionError:
                pass
            assert p.poll() is None, p.stderr.read().decode()
        p.send_signal(signal.SIGINT)
        code = p.wait(60)
    finally:
        if p.poll() is None:
            p.kill()
    assert code == 130
    sf = read_session(path)
    assert sf.problem is None and sf.finished
    kinds = [e["kind"] for e in sf.topic(EVENTS_TOPIC)]
    assert kinds[-1] == "run_end" and sf.topic(EVENTS_TOPIC)[-1]["data"]["stopped_by"] == "interrupt"
    res = check_session(path)
    assert res.equal, res.difference


def test_a_session_tracked_one_exposure_behind_replays_so(tmp_path, monkeypatch):
    """A run tracks its exposures in blocks, the block's size behind (``ocusim.tracking_worker.BLOCK``), and stamps
    it; a session from before the blocks (one exposure behind) replays one behind, not with today's block."""
    import ocusim.tracking_worker as worker

    monkeypatch.setattr(worker, "BLOCK", 1)
    path = tmp_path / "one.mcap"
    result = run_live(_config(), LiveOptions(session=path, duration_s=1.2, maneuver="peel"), {"command": "test"})
    monkeypatch.undo()
    assert result.stopped_by is None and worker.BLOCK > 1
    assert read_session(path).stamp["tracking_block"] == "1"
    r = check_session(path)
    assert r.equal, r.difference


@pytest.mark.parametrize("raw", ["four", "0"])
def test_a_stamp_with_a_bad_tracking_block_is_refused(session, monkeypatch, raw):
    # the stamp is under the session's checksums (a rewritten one is refused as tampered with): the check is read
    # from a real session whose stamp is changed after reading, as a future writer's mistake would give it
    import ocusim.session_replay as replay

    sf = read_session(session)
    sf.stamp["tracking_block"] = raw
    monkeypatch.setattr(replay, "read_session", lambda path: sf)
    with pytest.raises(SessionError, match=f"tracking_block = '{raw}' in its stamp: a whole number"):
        check_session(session)


SHIPPED_SESSION = ROOT / "tests" / "ocusim" / "data" / "photocoagulation_emulate_810e1dc.mcap"


def test_recovering_a_session_says_the_copy_is_no_session_and_what_to_read_instead(tmp_path, capsys):
    """A session's checksums prove the original file's bytes: a recovered copy cannot keep them (re-computing them
    would certify a file as the run's without proof), so ``stream recover`` says, on a session, that its output is
    an LED stream and that the cut file itself reads as a session up to the damage; a plain stream gets no note."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SHIPPED_SESSION.read_bytes()[:20000])  # a killed run: cut inside its data
    copy = tmp_path / "copy.mcap"
    assert main(["stream", "recover", str(cut), str(copy)]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert f"{cut} is a session of `ocusim run`: {copy} is an LED stream, no longer a session" in err, err
    assert f"`ocusim session info {cut}`" in err and f"`ocusim session replay {cut} --check`" in err
    # what the note says holds: the copy is refused as a session, the cut file keeps its proven records
    assert main(["session", "info", str(copy), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["proven_bytes"] == 0
    assert main(["session", "info", str(cut), "--json"]) == 1
    original = read_session(SHIPPED_SESSION).topic(CHECKSUM_TOPIC)
    got = json.loads(capsys.readouterr().out)
    proven = [c for c in original if c["bytes"] <= 20000]
    assert proven and got["checkpoints_verified"] == len(proven) and got["proven_bytes"] == proven[-1]["bytes"]
    assert main(["stream", "recover", str(cut), str(tmp_path / "again.mcap"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["session"] is True and "no longer a session" in out["note"]
    stream = ROOT / "tests" / "data" / "peel_short.mcap"
    assert main(["stream", "recover", str(stream), str(tmp_path / "stream.mcap"), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["session"] is False and err == ""


@pytest.mark.parametrize(("options", "named"), [
    (["--json"], "--json: only with --check"),
    (["--config", "nope.toml"], "--config: only with --check"),
    (["--check", "--speed", "2"], "--speed: only without --check (in the window)"),
    (["--check", "--window", "two"], "--window: only without --check (in the window)"),
    (["--check", "--json", "--speed", "1"], "--speed: only without --check (in the window)"),
    (["--check", "--exit-at-end"], "--exit-at-end: only without --check (in the window)"),
])
def test_session_replay_refuses_an_option_that_does_not_apply(options, named, capsys, monkeypatch):
    """Without --check the window opens, so --json and --config would be ignored (a missing --config file too);
    with it nothing is drawn, so --speed and --window would be. Each is refused in one line, exit 2, before the
    file is read or a window opened (no display is reachable here: a window would fail otherwise)."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["session", "replay", str(SHIPPED_SESSION), *options]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.strip().splitlines() == [f"ocusim: error: {named}"]


@pytest.mark.parametrize("verb", ["info", "replay"])
def test_a_missing_session_file_is_named_as_the_other_commands_name_it(verb, tmp_path, capsys):
    missing = tmp_path / "missing.mcap"
    assert main(["session", verb, str(missing)]) == 1
    assert main(["stream", "info", str(missing)]) == 1
    session_err, stream_err = capsys.readouterr().err.strip().splitlines()
    assert session_err == stream_err == f"ocusim: error: {missing}: no such file"


@pytest.mark.parametrize("size", [8, 30, 200])
def test_a_session_cut_before_its_metadata_is_called_cut_off(size, tmp_path, capsys):
    """A session cut within its first records (its header, before the metadata that names it a session) was called
    "not an ocusim session"; it is cut off, and says so (exit 1)."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SHIPPED_SESSION.read_bytes()[:size])
    assert main(["session", "info", str(cut)]) == 1
    err = " ".join(capsys.readouterr().err.split())
    assert f"{cut}: cut off ({size:,} bytes, no footer) before the metadata that names an ocusim session" in err, err
    # an LED stream, finished, is still no session
    stream = ROOT / "tests" / "data" / "peel_short.mcap"
    assert main(["session", "info", str(stream)]) == 1
    assert "not an ocusim session" in capsys.readouterr().err
