"""``ocusim demo --source STREAM --duration D`` with D shorter than one of the stream's exposures is a usage error
named up front (exit 1, as where a file sets the rate; before any output), as ``--duration`` is against the
configured rate without ``--source``:
the line names ``--duration``, the stream and its rate, and the shortest duration that works. The stream is a real
recording at a rate other than the default (200 Hz: one exposure is 5 ms), and the run takes the stream's rate
whatever the configuration's ``[loop] camera_hz`` says."""

from __future__ import annotations

from pathlib import Path

import pytest

from ocusim.cli import main

HZ = 200.0  # the recording's rate: 1 / HZ = 5 ms is the shortest run of it


@pytest.fixture(scope="module")
def stream(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("src")
    cfg = folder / "c.toml"
    cfg.write_text(f"[loop]\ncamera_hz = {HZ:g}\n")
    path = folder / "s.mcap"
    assert main(["record", "--out", str(path), "--duration", "0.05", "--images-every", "0", "--config", str(cfg),
                 "--quiet"]) == 0
    return path


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("config", [None, "[loop]\ncamera_hz = 50\n"], ids=["default rate", "another rate"])
def test_a_duration_shorter_than_one_exposure_of_the_source_is_refused_up_front(stream, config, tmp_path, capsys):
    out = tmp_path / "out"
    extra = []
    if config is not None:  # the configured rate is not the stream's: the stream's is the one that counts
        (tmp_path / "c.toml").write_text(config)
        extra = ["--config", str(tmp_path / "c.toml")]
    capsys.readouterr()
    code = main(["demo", "--source", str(stream), "--duration", "0.004", "--out", str(out), "--no-render", "--quiet",
                 *extra])
    line = _one_line(capsys)
    assert code == 1, line
    assert line.startswith("ocusim: error: --duration 0.004: shorter than one exposure"), line
    assert f"at least {1 / HZ:g} s" in line and f"{HZ:g} Hz" in line and str(stream) in line, line
    assert not out.exists()  # refused before anything is written


def test_one_exposure_of_the_source_runs(stream, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["demo", "--source", str(stream), "--duration", f"{1 / HZ:g}", "--out", str(out), "--no-render",
                 "--quiet", "--json"]) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 1 and (out / "stream.mcap").exists()


@pytest.mark.parametrize("duration", [None, "0.05"], ids=["no --duration", "with --duration"])
def test_raw_frames_more_often_than_one_exposure_of_the_source_are_refused_up_front(stream, duration, tmp_path,
                                                                                      capsys):
    """``--images-every`` 4 ms is one exposure at the default 250 Hz, so the configured rate lets it pass; the
    stream's exposure is 5 ms: refused up front (exit 1, before any output), whether or not --duration is given.
    Before, without --duration it was not checked at all, and the run went ahead."""
    out = tmp_path / "out"
    extra = [] if duration is None else ["--duration", duration]
    capsys.readouterr()
    code = main(["demo", "--source", str(stream), "--images-every", "0.004", "--out", str(out), "--no-render",
                 "--quiet", *extra])
    line = _one_line(capsys)
    assert code == 1, line
    assert line.startswith("ocusim: error: --images-every 0.004: shorter than one exposure"), line
    assert f"at least {1 / HZ:g} s" in line and f"{HZ:g} Hz" in line and str(stream) in line, line
    assert not out.exists()


def test_raw_frames_every_exposure_of_the_source_run(stream, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["demo", "--source", str(stream), "--images-every", f"{1 / HZ:g}", "--out", str(out), "--no-render",
                 "--quiet"]) == 0
    capsys.readouterr()
    assert (out / "stream.mcap").exists()
