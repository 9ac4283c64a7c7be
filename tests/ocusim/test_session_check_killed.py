"""``ocusim session replay --check`` of a session that a real SIGKILL cut (an ``ocusim run`` killed mid-run) compares
only what the file's checksums prove, up to the last tissue checksum among those records, and says so: up to which
time it is proven and compared, and the records after it that were not comparable (those after the last checkpoint,
which no checksum proves, and the proven ones after the last proven tissue checksum).

What is proven is worked out here on its own: each ``/session/checksum`` (the SHA-256 of the file's first ``bytes``
bytes) recomputed with hashlib over the file, and each record placed by the byte at which its chunk starts."""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ocusim.cli import main
from ocusim.sessionfile import SessionError, read_session
from tests.ocusim.procs import signal_when
from tracking.stream import ScanResult, scan_stream

ROOT = Path(__file__).resolve().parents[2]
CHECKSUM, TISSUE = "/session/checksum", "/session/tissue"


def _records(path: Path) -> list[tuple[str, float, dict, int]]:
    """Every intact record: (topic, t, message, the byte its chunk starts at)."""
    from ocusim.recording import SESSION_CHECKS
    from ocusim.sessionfile import SESSION_FILE_CHECKS

    out = []
    for topic, t, (msg, m) in scan_stream(path, ScanResult(), dict(SESSION_CHECKS) | SESSION_FILE_CHECKS, raw=True):
        out.append((topic, t, msg, m.chunk_offset))
    return out


def _proven_bytes(path: Path, records) -> tuple[int, float]:
    """The file's first bytes its checkpoints prove, and the time of the last that holds (recomputed here)."""
    data = path.read_bytes()
    best = (0, None)
    for topic, t, msg, _ in records:
        if topic == CHECKSUM and msg["bytes"] <= len(data) \
                and hashlib.sha256(data[:msg["bytes"]]).hexdigest() == msg["sha256"] and msg["bytes"] > best[0]:
            best = (msg["bytes"], t)
    return best


def _unproven_tissue(path: Path) -> bool:
    """Whether the file as it is now has a proven tissue checksum and one after its last checkpoint."""
    try:
        sf = read_session(path)
    except (SessionError, Exception):  # noqa: BLE001 -- a file still being written may not read yet
        return False
    if len(sf.topic(TISSUE)) < 3 or not sf.unproven:
        return False
    tail = [topic for topic, _, _ in sf.messages[-sf.unproven:]]
    return TISSUE in tail


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("killed")
    path = folder / "killed.mcap"
    cfg = folder / "c.toml"
    cfg.write_text("[render]\nenabled = false\n")
    p = subprocess.Popen([sys.executable, "-m", "ocusim", "run", "--maneuver", "peel", "--duration", "60",
                          "--no-render", "--session", str(path), "--config", str(cfg), "--quiet"],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # killed while its last tissue checksum is not yet proven (its checkpoint not yet written out)
    signal_when(p, lambda: path.exists() and _unproven_tissue(path),
                "no session with an unproven tissue checksum in 180 s", signum=signal.SIGKILL, wait_s=180, end_s=10)
    assert p.returncode == -signal.SIGKILL
    return path


def test_the_check_of_a_killed_session_compares_what_is_proven_and_says_what_is_not(killed, capsys):
    records = _records(killed)
    proven_bytes, proven_t = _proven_bytes(killed, records)
    proven = [r for r in records if r[3] < proven_bytes and r[0] != CHECKSUM]
    unproven = [r for r in records if r[3] >= proven_bytes and r[0] != CHECKSUM]
    # the kill left both (the last tissue checksum is most often among the unproven records, as the run was killed
    # while it was: a checkpoint may still have come between that look and the kill)
    assert proven and unproven
    first_unproven = min(r[1] for r in unproven)
    tissue = [r for r in proven if r[0] == TISSUE and r[1] < first_unproven]
    assert tissue
    upto = tissue[-1][1]
    after = [r for r in records if r[0] != CHECKSUM and r[1] > upto + 1e-9]

    capsys.readouterr()
    code = main(["session", "replay", "--check", str(killed), "--json"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    got = json.loads(cap.out)
    assert got["equal"] is True and got["tissue_compared"] == len(tissue)
    cut = got["cut_off"]
    assert cut["proven_to_s"] == pytest.approx(proven_t, abs=1e-9)
    assert cut["compared_to_s"] == pytest.approx(upto, abs=1e-9)
    assert cut["records"] == len(after) and cut["unproven"] == len(unproven)
    assert cut["from_s"] == pytest.approx(min(r[1] for r in after), abs=1e-9)
    assert cut["to_s"] == pytest.approx(max(r[1] for r in records if r[0] != CHECKSUM), abs=1e-9)
    line = next(x for x in cap.err.splitlines() if "the replay equals the recording" in x)
    assert f"up to t = {upto:.3f} s" in line and f"prove the file to t = {proven_t:.3f} s" in line, line
    assert f"the {len(after)} records from t = {min(r[1] for r in after):.3f} to" in line, line
    assert f"{len(unproven)} after its last checkpoint, which no checksum proves" in line, line


def test_a_check_shows_its_progress_on_a_terminal_and_none_with_quiet(killed):
    """A long session's check took minutes without a word: on a terminal (a real pty pair) its progress bar comes on
    stderr, in simulated seconds; ``--quiet`` drops it (the result line stays)."""
    import os
    import pty
    import select

    def on_a_terminal(*extra: str) -> str:
        master, slave = pty.openpty()
        p = subprocess.Popen([sys.executable, "-m", "ocusim", "session", "replay", "--check", str(killed), *extra],
                             cwd=ROOT, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave,
                             env=dict(os.environ, COLUMNS="200", TERM="xterm"))
        os.close(slave)
        got = b""
        try:
            while True:
                if select.select([master], [], [], 1.0)[0]:
                    try:
                        chunk = os.read(master, 65536)
                    except OSError:  # the child closed its end
                        break
                    if not chunk:
                        break
                    got += chunk
                elif p.poll() is not None:
                    break
            assert p.wait(120) == 0, got.decode(errors="replace")
        finally:
            os.close(master)
            if p.poll() is None:
                p.kill()
        return got.decode(errors="replace")

    shown = on_a_terminal()
    assert "s simulated" in shown and f"check {killed.name}" in shown, shown
    assert "the replay equals the recording" in shown, shown
    quiet = on_a_terminal("--quiet")
    assert "s simulated" not in quiet and "the replay equals the recording" in quiet, quiet


def test_a_proven_tissue_checksum_after_an_unproven_earlier_record_is_not_a_difference(killed, monkeypatch, capsys):
    """The review's case: a record of a time before the last proven tissue checksum written after the last checkpoint
    (pipelined tracking's events come a block late). The comparison then ends at the checksum before that record, and
    the proven checksum after it, never replayed, was reported as "recorded, not replayed" (exit 1). The layout is
    made from the killed session: its proven records up to a tissue checksum, then one of its own records of a time
    before that checksum as the one unproven record."""
    import dataclasses

    import ocusim.session_replay as sr

    real = sr._readable(killed)
    proven = real.messages[:len(real.messages) - real.unproven] if real.unproven else list(real.messages)
    at = [i for i, (topic, _, _) in enumerate(proven) if topic == TISSUE]
    assert len(at) >= 2
    last, before = proven[at[-1]], proven[at[-2]]
    late = next(m for m in proven[at[-2] + 1:at[-1]] if m[0] not in (TISSUE, CHECKSUM) and before[1] < m[1] < last[1])
    layout = dataclasses.replace(real, messages=proven[:at[-1] + 1] + [late], unproven=1)
    monkeypatch.setattr(sr, "_readable", lambda path: layout)
    capsys.readouterr()
    code = main(["session", "replay", "--check", str(killed), "--json"])
    cap = capsys.readouterr()
    got = json.loads(cap.out)
    assert code == 0 and got["equal"] is True, cap.err
    assert got["cut_off"]["compared_to_s"] == pytest.approx(before[1], abs=1e-9)
    assert got["tissue_compared"] == len(at) - 1
