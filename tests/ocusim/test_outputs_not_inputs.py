"""An output never destroys an input, and a replay that fails leaves the output it would have replaced as it was.

- a command's output that is one of its input files (``replay`` onto its stream, through a link too; ``hw emulate
  --faults-log`` onto its ``--stream``; ``run --session`` onto its ``--rig``), or a folder of outputs holding an input
  under a name the run writes there (``demo --source DIR/stream.mcap --out DIR``), is refused before anything is
  written: the input is byte for byte as it was (before, the file was cut to nothing, and a memory-mapped input
  crashed the process with a bus error);
- ``replay`` writes its output beside it and puts it in place at the end: a stream that is none, a missing one, or a
  write that fails (the file size limit, as a full disk would) leaves an existing output as it was, no new file and
  no part file, and a failed write is one line naming ``--out``.
"""

from __future__ import annotations

import hashlib
import os
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ocusim.cli import main
from ocusim.commands.common import CliError, check_output

DATA = Path(__file__).resolve().parents[1] / "data"
STREAM = DATA / "peel_short.mcap"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def stream(tmp_path) -> Path:
    p = tmp_path / "rec.mcap"
    shutil.copy(STREAM, p)
    return p


@pytest.mark.parametrize("through_link", [False, True])
def test_replay_onto_its_own_stream_is_refused_and_the_stream_kept(stream, capsys, through_link):
    before = _sha(stream)
    out = stream
    if through_link:
        out = stream.with_name("link.mcap")
        out.symlink_to(stream)
    assert main(["replay", str(stream), "--out", str(out), "--force", "--quiet"]) == 1
    assert f"is the input {stream}" in capsys.readouterr().err
    assert _sha(stream) == before
    assert sorted(p.name for p in stream.parent.iterdir()) == sorted({stream.name, out.name})


def test_a_demo_folder_holding_its_source_under_a_name_it_writes_is_refused(stream, capsys):
    folder = stream.parent
    source = folder / "stream.mcap"
    stream.rename(source)
    before = _sha(source)
    assert main(["demo", "--source", str(source), "--out", str(folder), "--force", "--no-render", "--quiet"]) == 1
    assert f"holds the input {source} (--source)" in capsys.readouterr().err
    assert _sha(source) == before and [p.name for p in folder.iterdir()] == ["stream.mcap"]


def test_a_folder_holding_an_input_under_a_name_the_run_does_not_write_is_taken(tmp_path):
    source = tmp_path / "recorded.mcap"
    shutil.copy(STREAM, source)
    inputs = [("--source", source)]
    writes = ("stream.mcap", "poses.jsonl", "*.png")
    assert check_output(tmp_path, True, "--out", folder=True, inputs=inputs, writes=writes) == tmp_path
    snapshot = tmp_path / "x.png"
    snapshot.write_bytes(b"png")
    with pytest.raises(CliError, match=f"holds the input {snapshot}"):
        check_output(tmp_path, True, "--out", folder=True, inputs=[("--rig", snapshot), *inputs], writes=writes)


def test_hw_emulate_faults_log_onto_its_stream_is_refused(stream, capsys):
    before = _sha(stream)
    code = main(["hw", "emulate", "--link", "pty", "--stream", str(stream), "--faults-log", str(stream), "--force",
                 "--duration", "0.5"])
    assert code == 1
    assert f"--faults-log {stream}: is the input {stream} (--stream)" in capsys.readouterr().err
    assert _sha(stream) == before


def test_a_session_onto_the_rig_file_it_reads_is_refused(tmp_path, capsys):
    assert main(["rig", "export", str(tmp_path / "rig")]) == 0
    rig = tmp_path / "rig" / "rig.mcap"  # a session's suffix, so that only the input check can refuse it
    shutil.copy(tmp_path / "rig" / "rig.toml", rig)
    before = _sha(rig)
    assert main(["run", "--maneuver", "peel", "--no-render", "--duration", "0.1", "--rig", str(rig), "--session",
                 str(rig), "--force", "--quiet"]) == 1
    assert f"--session {rig}: is the input {rig} (--rig)" in capsys.readouterr().err
    assert _sha(rig) == before


@pytest.mark.parametrize("bad", ["missing", "random bytes", "a folder"])
def test_a_replay_that_fails_leaves_the_existing_output_as_it_was(stream, tmp_path, bad):
    out = tmp_path / "poses.jsonl"
    assert main(["replay", str(stream), "--out", str(out), "--quiet"]) == 0
    good = _sha(out)
    source = tmp_path / "bad.mcap"
    if bad == "random bytes":
        source.write_bytes(os.urandom(4096))
    elif bad == "a folder":
        source.mkdir()
    assert main(["replay", str(source), "--out", str(out), "--force", "--quiet"]) == 1
    assert _sha(out) == good
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]
    # and a new output is not made at all
    assert main(["replay", str(source), "--out", str(tmp_path / "new.jsonl"), "--quiet"]) == 1
    assert not (tmp_path / "new.jsonl").exists()


def _limit_file_size():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) instead of killing
    resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, 16 * 1024))  # the outputs are 37 kB and more


@pytest.mark.parametrize("suffix", [".jsonl", ".mcap"])
def test_a_replay_whose_output_cannot_be_written_says_so_in_one_line_and_keeps_the_old_one(stream, tmp_path,
                                                                                         suffix):
    out = tmp_path / f"poses{suffix}"
    out.write_bytes(b"an earlier output\n")
    r = subprocess.run([sys.executable, "-m", "ocusim", "replay", str(stream), "--out", str(out), "--force",
                        "--quiet"], capture_output=True, text=True, preexec_fn=_limit_file_size, timeout=120)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert lines == [f"ocusim: error: --out {out}: cannot be written (File too large)"]
    assert out.read_bytes() == b"an earlier output\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]


def _foreign_mcap(path: Path) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        channel = w.register_channel("/imu", "json", w.register_schema("imu", "jsonschema", b"{}"))
        for i in range(5):
            w.add_message(channel, i * 1000, b"{}", i * 1000)
        w.finish()


@pytest.mark.parametrize("what", ["cut after its magic", "cut in its attachments", "another program's MCAP"])
def test_a_source_that_cannot_be_played_is_said_for_what_it_is(tmp_path, capsys, what):
    # demo --source said "0 exposure(s): a source needs at least two to know its rate" of each of these alike
    source = tmp_path / "source.mcap"
    data = STREAM.read_bytes()
    if what == "cut after its magic":
        source.write_bytes(data[:8])
        said = "the file is cut off (no footer"
    elif what == "cut in its attachments":
        source.write_bytes(data[:2000])
        said = "0 exposures before its damage (bytes "
    else:
        _foreign_mcap(source)
        said = "no camera channel (/cameras/N/spots): not an LED stream"
    assert main(["demo", "--source", str(source), "--out", str(tmp_path / "out"), "--no-render", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert said in err and "exposure(s)" not in err


def test_a_demo_into_an_earlier_ones_folder_leaves_none_of_its_outputs(tmp_path, capsys):
    # With --force into the folder of an earlier demo, a --no-render run left the earlier video and snapshots beside
    # its new stream, as if they were its own; other files in the folder are not the demo's and stay.
    out = tmp_path / "out"
    out.mkdir()
    earlier = [out / "stereo.mkv", out / "snapshot_1.00s_left.png", out / "snapshot_1.00s_right.png",
               out / "poses.jsonl"]
    for f in earlier:
        f.write_bytes(b"an earlier run's")
    (out / "notes.txt").write_text("mine")
    assert main(["demo", "--out", str(out), "--force", "--no-render", "--duration", "0.1", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "poses.jsonl", "stream.mcap"]
    assert (out / "poses.jsonl").read_bytes() != b"an earlier run's" and (out / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("verb", ["emulate", "monitor"])
def test_an_empty_link_is_a_usage_error(verb, capsys):
    # as `ocusim run --link ''` is: it was exit 1, ": cannot open the link (...)", naming nothing
    assert main(["hw", verb, "--link", "", "--duration", "0.1"]) == 2
    assert "--link '': name the port" in capsys.readouterr().err


def test_a_reader_that_goes_away_ends_a_command_quietly(tmp_path):
    # `ocusim rig check rig.toml | head -2` printed a BrokenPipeError traceback
    assert main(["rig", "export", str(tmp_path / "rig")]) == 0
    p = subprocess.Popen([sys.executable, "-m", "ocusim", "rig", "check", str(tmp_path / "rig" / "rig.toml")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before the first line
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 1 and "Traceback" not in err and "BrokenPipe" not in err, err


@pytest.mark.parametrize(("sig", "code", "said"), [(signal.SIGINT, 130, "interrupted (SIGINT from process "),
                                                   (signal.SIGTERM, 143, "stopped by SIGTERM from process ")])
def test_a_demo_stopped_by_a_signal_names_it_and_its_sender(tmp_path, sig, code, said):
    # it said "interrupted after ..." or "stopped (terminated) after ...", naming neither the signal nor its sender
    from tests.ocusim.stop_at import signal_at_tick

    out = tmp_path / "out"
    _, got, _, err = signal_at_tick("ocusim.stages.recorder", "RecorderStage", 200,
                                    ["demo", "--out", str(out), "--no-render", "--duration", "3", "--quiet"], sig)
    err = " ".join(err.split())
    assert got == code, err
    assert f"{said}{os.getpid()} " in err and " after " in err and f"frames kept in {out / 'stream.mcap'}" in err, err


def test_a_replay_through_a_link_writes_where_it_points_and_a_device_is_written_directly(stream, tmp_path):
    # Written beside the output and renamed, the output through a link would have replaced the link with a file,
    # and a device (/dev/full, a full disk's stand-in) with a file of the same name in /dev; the file a link points
    # at gets the output, and a device is written as before (here: one line naming --out, the device left as it is)
    real = tmp_path / "real.jsonl"
    real.write_text("old\n")
    link = tmp_path / "link.jsonl"
    link.symlink_to(real)
    assert main(["replay", str(stream), "--out", str(link), "--force", "--quiet"]) == 0
    assert link.is_symlink() and real.read_text().count("\n") == 100  # peel_short: 100 exposures
    full = tmp_path / "full.jsonl"
    full.symlink_to("/dev/full")
    r = subprocess.run([sys.executable, "-m", "ocusim", "replay", str(stream), "--out", str(full), "--force",
                        "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "No space left on device" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert Path("/dev/full").is_char_device() and not list(Path("/dev").glob(".full.*.part"))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]
