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
