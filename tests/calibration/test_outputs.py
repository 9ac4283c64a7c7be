"""``ocusim calibrate``'s output folder holds the result of one run, never a mix: ``--force`` replaces an earlier
calibration whole, a failed run leaves an earlier calibration as it was and keeps its report (marked failed) where
the error line says, and a folder holding only a failed attempt is replaced without ``--force``.

On OpenCV's real images (tests/data); one small --demo run for the demo's own folder.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from calibration.boards import Board, detect_views, write_corners_vnl

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-stereo-chessboard"
BOARD = Board(9, 6, 25.0)
CMD = [sys.executable, "-m", "ocusim", "calibrate"]
BOARD_ARGS = ["--board", "9x6", "--square", "25"]


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args, "--quiet"], capture_output=True, text=True, timeout=300, cwd=cwd)


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> contents)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _last(p: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in p.stderr, p.stderr
    return p.stderr.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """Both cameras' corners (13 captures), found once."""
    d = detect_views([str(DATA / "left*.jpg"), str(DATA / "right*.jpg")], BOARD)
    return write_corners_vnl(tmp_path_factory.mktemp("cache") / "corners.vnl", d)


@pytest.fixture(scope="module")
def stereo(tmp_path_factory, cache) -> Path:
    """A two-camera calibration from the cache (no corners.vnl of its own: a cache run writes none)."""
    out = tmp_path_factory.mktemp("stereo") / "cal"
    p = _run(str(DATA / "left*.jpg"), str(DATA / "right*.jpg"), "--corners-cache", str(cache), *BOARD_ARGS,
             "--out", str(out))
    assert p.returncode == 0, p.stderr
    return out


def _older(stereo: Path, tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    out = tmp_path / "cal"
    shutil.copytree(stereo, out)
    return out, _files(out)


def test_force_replaces_an_older_calibration_whole_and_says_only_what_it_wrote(tmp_path, stereo, cache):
    """One camera with --force over a two-camera calibration: camera 1's model and plots were left beside the new
    report; and the last line claimed a corners.vnl a --corners-cache run never writes."""
    out, _ = _older(stereo, tmp_path)
    p = _run(str(DATA / "left*.jpg"), "--corners-cache", str(cache), *BOARD_ARGS, "--out", str(out), "--force")
    assert p.returncode == 0, p.stderr
    names = sorted(_files(out))
    assert names == ["cameras/0.cameramodel", "report.json", "report.txt", "residuals-0.png", "uncertainty-0.png"]
    said = re.fullmatch(rf"wrote {re.escape(str(out))}/: (.*)", _last(p))
    assert said and sorted(said.group(1).split(", ")) == names, _last(p)
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "ok" and len(rep["cameras"]) == 1
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cal"]  # no staging folder left beside it


def test_failed_force_run_leaves_the_earlier_calibration_and_keeps_its_report_beside(tmp_path, stereo):
    """--force with a limit the solve cannot meet: the earlier calibration is byte for byte as it was (corners.vnl
    was replaced and the old models left), and the failed run's report is where the error line says."""
    out, before = _older(stereo, tmp_path)
    p = _run(str(DATA / "left*.jpg"), *BOARD_ARGS, "--max-rms", "0.05", "--out", str(out), "--force")
    assert p.returncode == 1
    failed = tmp_path / "cal.failed"
    assert _last(p).endswith(f"; this failed run's report is in {failed / 'report.txt'}"), _last(p)
    assert _files(out) == before
    rep = json.loads((failed / "report.json").read_text())
    assert rep["status"] == "failed" and "exceeds --max-rms 0.05 px" in rep["error"]
    assert (failed / "corners.vnl").is_file() and not (failed / "cameras").exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cal", "cal.failed"]


def test_max_rms_failure_says_so_writes_its_report_and_a_retry_needs_no_force(tmp_path):
    """"--max-rms 0.1" said "the solve did not converge" of a solve that converged, wrote only corners.vnl (no
    report, nothing on --json), and the corrected retry was refused without --force."""
    out = tmp_path / "o"
    p = _run(str(DATA / "left*.jpg"), *BOARD_ARGS, "--max-rms", "0.1", "--out", str(out), "--json")
    assert p.returncode == 1
    rep = json.loads(p.stdout)
    rms = rep["cameras"][0]["rms_px"]
    assert 0.1 < rms < 0.3
    error = f"camera 0 RMS {rms:.2f} px exceeds --max-rms 0.1 px"
    assert rep["status"] == "failed" and rep["error"].startswith(error)
    assert _last(p) == f"ocusim calibrate: error: {rep['error']}; this failed run's report is in {out}/report.txt"
    assert "converge" not in p.stderr
    assert json.loads((out / "report.json").read_text()) == rep
    text = (out / "report.txt").read_text()
    assert f"calibration FAILED: {error}" in text and "camera 0: 13 views" in text
    assert sorted(_files(out)) == ["corners.vnl", "report.json", "report.txt", "residuals-0.png",
                                   "uncertainty-0.png"]
    p = _run(str(DATA / "left*.jpg"), *BOARD_ARGS, "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert json.loads((out / "report.json").read_text())["status"] == "ok" and (out / "cameras/0.cameramodel").is_file()


def test_run_failed_before_the_solve_keeps_its_corners_and_says_where(tmp_path):
    """Five views, fewer than a calibration needs: the corners found and a report of the failure are kept."""
    (tmp_path / "few").mkdir()
    for f in ("01", "02", "03", "04", "05"):
        shutil.copy(DATA / f"left{f}.jpg", tmp_path / "few")
    out = tmp_path / "o"
    p = _run(str(tmp_path / "few"), *BOARD_ARGS, "--out", str(out))
    assert p.returncode == 1
    assert _last(p) == (f"ocusim calibrate: error: camera 0: 5 usable views of 5 images; a calibration needs at "
                        f"least 6 (the board was not found or only partly seen in the others); this failed run's "
                        f"report is in {out}/report.txt")
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "failed" and rep["error"].startswith("camera 0: 5 usable views")
    assert (out / "corners.vnl").read_text().count("left01.jpg") == 54


@pytest.mark.parametrize("folder", ["notes", "cameras-file"])
def test_force_never_replaces_a_folder_it_did_not_write(tmp_path, stereo, folder):
    """--force replaces a whole folder: one holding a file ocusim calibrate does not write is refused before any
    work, and left as it was."""
    out, _ = _older(stereo, tmp_path)
    if folder == "notes":
        (out / "notes.txt").write_text("mine\n")
        what = "notes.txt"
    else:
        shutil.rmtree(out / "cameras")
        (out / "cameras").write_text("not a folder\n")
        what = "cameras"
    before = _files(out)
    p = _run(str(DATA / "left*.jpg"), *BOARD_ARGS, "--out", str(out), "--force")
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert f"--out {out}: holds {what}, which ocusim calibrate does not write there" in p.stderr
    assert _files(out) == before


def test_input_inside_the_folder_it_replaces_is_refused(tmp_path, stereo, cache):
    out, before = _older(stereo, tmp_path)
    shutil.copy(cache, out / "corners.vnl")
    before = _files(out)
    p = _run(str(DATA / "left*.jpg"), "--corners-cache", str(out / "corners.vnl"), *BOARD_ARGS, "--out", str(out),
             "--force")
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert f"--corners-cache {out / 'corners.vnl'}: inside --out {out}, which this run replaces" in p.stderr
    assert _files(out) == before


def test_write_failure_after_the_solve_leaves_the_earlier_calibration(tmp_path, stereo, cache, monkeypatch, capsys):
    """The disk full as the report is written (after the solve): one line naming the file, exit 1, the earlier
    calibration untouched and no staging folder left."""
    import calibration.report
    from ocusim.cli import main

    out, before = _older(stereo, tmp_path)

    def full(report, out_dir, **kw):
        raise OSError(28, "No space left on device", str(Path(out_dir) / "report.json"))

    monkeypatch.setattr(calibration.report, "write_report", full)
    code = main(["calibrate", str(DATA / "left*.jpg"), "--corners-cache", str(cache), *BOARD_ARGS, "--out", str(out),
                 "--force", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1
    assert err.strip().splitlines()[-1] == (f"ocusim calibrate: error: --out {out}: cannot write "
                                            f"{out / 'report.json'}: No space left on device"), err
    assert _files(out) == before and sorted(x.name for x in tmp_path.iterdir()) == ["cal"]


def test_demo_of_the_fewest_views_succeeds_and_force_renders_afresh(tmp_path):
    """--demo --views 6 (the fewest accepted) always failed: one of its six rendered views was too oblique for the
    detector. And --force into an older demo folder calibrated on the stale images left in images/."""
    out = tmp_path / "demo"
    (out / "images" / "cam0").mkdir(parents=True)
    shutil.copy(DATA / "left01.jpg", out / "images" / "cam0" / "frame077.png")  # a stale view of another camera
    (out / "report.json").write_text(json.dumps({"command": "ocusim calibrate --demo", "status": "ok"}))
    p = _run("--demo", "--views", "6", "--out", str(out), "--force", "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert [c["views"] for c in rep["cameras"]] == [6, 6, 6]
    assert all(r["stage"] == "solve" and "outliers" in r["reason"] for r in rep["rejected"]), rep["rejected"]
    for c in range(3):
        assert sorted(x.name for x in (out / "images" / f"cam{c}").iterdir()) == [f"frame{f:03d}.png" for f in range(6)]
    assert "frame077" not in (out / "corners.vnl").read_text()
    assert {"rig.toml", "sweep.mcap", "corners.vnl", "cameras/2.cameramodel"} <= set(_files(out))


def test_demo_renders_the_board_it_is_given_and_checks_it_first(tmp_path):
    """--demo took no notice of --board and --square, even of a board that cannot be (1x1): it rendered its own. A
    board given is checked as without --demo, before anything is rendered, and is the board rendered, found and
    solved with (the corners' count per view is its own)."""
    bad = _run("--demo", "--board", "1x1", "--square", "2", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--board 1x1: at least 2x2 inner corners" in \
        bad.stderr, bad.stderr
    assert not (tmp_path / "bad").exists()
    for argv, code, says in ((["--board", "9x6", "--square", "3", "--charuco", "--marker", "2"], 2,
                              "--board with --demo: the demo renders chessboards only"),
                             (["--board", "11x8", "--square", "20"], 1,
                              "--demo with chessboard 11x8 inner corners, 20.0 mm squares: could only place 0 of 6")):
        p = _run("--demo", "--views", "6", *argv, "--out", str(tmp_path / "bad"))
        assert p.returncode == code and p.stderr.count("\n") == 1 and says in p.stderr, p.stderr
        assert not (tmp_path / "bad").exists()
    out = tmp_path / "demo"
    p = _run("--demo", "--views", "6", "--board", "9x6", "--square", "3", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert rep["board"] == "chessboard 9x6 inner corners, 3.0 mm squares"
    corners = [line for line in (out / "corners.vnl").read_text().splitlines() if line and not line.startswith("#")]
    views = {line.split()[0] for line in corners}
    assert len(corners) == 9 * 6 * len(views) and len(views) >= 3 * 6
    # camera 0's position has no uncertainty of its own (the solve's reference), which the report says
    report = (out / "report.txt").read_text().splitlines()
    positions = [line for line in report if line.startswith("  position ")]
    assert len(positions) == 3 and "± 0.000" in positions[0]
    assert "(the solve's reference: every camera's ± is relative to it, without the registration's error)" in \
        positions[0]  # --demo registers: the rig frame
    assert not any("reference" in line for line in positions[1:])
