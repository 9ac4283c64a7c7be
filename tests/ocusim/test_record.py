"""``ocusim record`` from the virtual rig: what it says it wrote is what the file holds."""

from __future__ import annotations

from ocusim.cli import main
from tracking.stream import stream_info


def test_record_names_the_exposures_and_cameras_the_stream_holds(tmp_path, capsys):
    """It said ``25 exposures of 0 cameras``: the count came from the truth's visibility table, which only a tracked
    run keeps."""
    out = tmp_path / "rec.mcap"
    assert main(["record", "--out", str(out), "--duration", "0.1", "--images-every", "0", "--quiet"]) == 0
    # rich wraps the line to the terminal's width, within a word too ("rec.mca p" on a CI machine): compared without
    # white space
    said = "".join(capsys.readouterr().err.split())
    info = stream_info(out)
    assert info["complete"] and info["frames_per_camera"] == [25, 25, 25]
    want = f"{info['frames']} exposures of {len(info['cameras'])} cameras, 0.100 s -> {out}"
    assert said == "".join(want.split()), said


def test_one_exposure_is_said_in_the_singular_by_record_and_replay(tmp_path, capsys):
    """The shortest run (one exposure at 250 Hz, 4 ms): ``1 exposure of 3 cameras``, and its replay ``replayed 1
    frame``, not ``1 exposures`` / ``1 frames``; the count read from the file with the official mcap reader."""
    from mcap.reader import make_reader

    out = tmp_path / "one.mcap"
    assert main(["record", "--out", str(out), "--duration", "0.004", "--images-every", "0", "--quiet"]) == 0
    # compared without white space, as rich wraps the line to the terminal's width (within a word too)
    said = "".join(capsys.readouterr().err.split())
    with open(out, "rb") as f:
        spots = [ch.topic for _, ch, _ in make_reader(f).iter_messages() if ch.topic.endswith("/spots")]
    assert len(set(spots)) == 3 and len(spots) == 3  # one exposure of each of three cameras
    assert said == "".join(f"1 exposure of 3 cameras, 0.004 s -> {out}".split()), said
    assert main(["replay", str(out), "--quiet"]) == 0
    said = "".join(capsys.readouterr().err.split())
    assert said.startswith("".join(f"replayed 1 frame of {out}".split())), said
