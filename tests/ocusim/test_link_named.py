"""``--link`` with an empty (or blank) URL is one usage error (exit 2), said the same way by ``ocusim run``, ``ocusim hw
monitor`` and ``ocusim hw emulate``: one check, ``ocusim.commands.common.check_link_named``, which names the value
given as the shell would quote it."""

from __future__ import annotations

from pathlib import Path

import pytest

from ocusim.cli import main
from ocusim.commands.common import EXIT_USAGE, CliError, check_link_named

COMMANDS = Path(__file__).resolve().parents[2] / "ocusim" / "commands"


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize(("url", "quoted"), [("", "''"), ("  ", "'  '"), ("\t", "'\t'")])
def test_the_check_refuses_an_empty_or_blank_url_naming_it(url, quoted):
    with pytest.raises(CliError) as e:
        check_link_named(url)
    assert e.value.code == EXIT_USAGE
    assert str(e.value) == f"--link {quoted}: name the port or pyserial URL to read"
    check_link_named(None)  # no --link at all passes
    check_link_named("/dev/ttyUSB0")


@pytest.mark.parametrize("url", ["", "  "])
@pytest.mark.parametrize(("argv", "expected"), [
    (["run", "--no-render", "--duration", "1", "--quiet"], "the port or pyserial URL to read"),
    (["hw", "monitor", "--duration", "0.1"], "the port or pyserial URL to read"),
    (["hw", "emulate", "--duration", "0.1"], "the port, pty, pty:PATH, socket://HOST:PORT or pyserial URL"),
], ids=["run", "hw monitor", "hw emulate"])
def test_each_command_says_what_the_check_says(argv, expected, url, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # run's default session folder, if it got that far
    with pytest.raises(CliError) as e:
        check_link_named(url, expected)
    code = main([*argv, "--link", url])
    line = _one_line(capsys)
    assert code == 2, line
    assert line == f"ocusim: error: {e.value}", line
    assert not (tmp_path / "sessions").exists()


def test_the_check_is_written_once():
    """The message's words live in common.py alone: run.py and hw.py call the one check."""
    holders = sorted(p.name for p in COMMANDS.glob("*.py") if "pyserial URL to read" in p.read_text())
    assert holders == ["common.py"], holders


@pytest.mark.parametrize("url", ["", "  "])
@pytest.mark.parametrize("more", [["--seed", "3"], ["--images-every", "1"], ["--input", "keyboard"]],
                         ids=["--seed", "--images-every", "--input"])
def test_an_empty_link_is_named_before_what_it_conflicts_with(url, more, tmp_path, capsys, monkeypatch):
    """``ocusim run --link '' --seed 3``: the link that names nothing is the more basic mistake, said first (it said
    ``--seed with --link`` before)."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CliError) as e:
        check_link_named(url)
    code = main(["run", "--no-render", "--duration", "1", "--quiet", "--link", url, *more])
    line = _one_line(capsys)
    assert code == 2 and line == f"ocusim: error: {e.value}", line
    assert not (tmp_path / "sessions").exists()
