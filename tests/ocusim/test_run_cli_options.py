"""``ocusim run --tracking-block N`` and ``--eager-view``: their bad values refused in one line before anything is
written; given, they reach the run (the block stamped in the session, whose replay tracks the same blocks)."""

from __future__ import annotations

import pytest

from ocusim.cli import main
from ocusim.sessionfile import read_session


def _run(capsys, *argv) -> tuple[int, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv,says", [
    (["--tracking-block", "0"], "--tracking-block 0: from 1 to 64"),
    (["--tracking-block", "65"], "--tracking-block 65: from 1 to 64"),
    (["--tracking-block", "2", "--inline-tracking"], "--tracking-block with --inline-tracking"),
    (["--eager-view", "--no-render"], "--eager-view with --no-render"),
])
def test_bad_tracking_block_or_eager_view_is_refused_in_one_line(capsys, tmp_path, argv, says):
    session = tmp_path / "s.mcap"
    code, err = _run(capsys, "run", "--duration", "1", "--session", session, *argv)
    assert code == 2 and err.count("\n") == 1 and says in err, err
    assert not session.exists()


def test_a_tracking_block_and_eager_view_reach_the_run_and_it_replays_equal(capsys, tmp_path):
    session = tmp_path / "s.mcap"
    code, err = _run(capsys, "run", "--no-window", "--duration", "1", "--tracking-block", "2", "--eager-view",
                     "--session", session, "--quiet")
    assert code == 0, err
    assert read_session(session).stamp["tracking_block"] == "2"
    assert main(["session", "replay", str(session), "--check"]) == 0
