"""``[controls]`` in the photocoagulation mode: a laser (or slit) value the slit lamp cannot take is refused in one
line naming the file and key, before anything is written (as the endolaser refuses its own), never clamped without a
word; a run by hand starts from the configured laser; a scripted run, whose competent barrage fires its own laser,
says so in a note naming the configured keys it does not use."""

from __future__ import annotations

import json

import pytest

from ocusim.cli import main


def _run(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(("controls", "key", "range_"), [
    ("laser_power_mw = 0\nlaser_duration_ms = 5000\n", "laser_power_mw = 0.0", "50-2000 mW"),
    ("laser_duration_ms = 5000\n", "laser_duration_ms = 5000.0", "10-3000 ms"),
    ("laser_power_mw = 2500\n", "laser_power_mw = 2500.0", "50-2000 mW"),
    ("slit_height_mm = 0.1\n", "slit_height_mm = 0.1", "0.3-14 mm high"),
])
@pytest.mark.parametrize("source", [["--script"], ["--input", "keyboard"]])
def test_controls_the_slit_lamp_cannot_take_are_refused_naming_file_and_key(capsys, tmp_path, controls, key, range_,
                                                                             source):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[controls]\n" + controls)
    session = tmp_path / "s.mcap"
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", *source, "--no-window", "--duration", "1",
                        "--session", session, "--config", cfg)
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"{cfg}: [controls] {key}: " in err and range_ in err, err
    assert not session.exists() and not list(tmp_path.glob(".s.mcap*")), list(tmp_path.iterdir())


def test_a_run_by_hand_starts_from_the_configured_laser(capsys, tmp_path):
    from ocusim.live_slitlamp import SETTINGS_TOPIC
    from ocusim.sessionfile import read_session

    cfg = tmp_path / "c.toml"
    cfg.write_text("[controls]\nlaser_power_mw = 1000\nlaser_duration_ms = 500\nlaser_spot_um = 500\n")
    session = tmp_path / "h.mcap"
    code, out, err = _run(capsys, "run", "--mode", "photocoagulation", "--input", "keyboard", "--no-window",
                          "--duration", "0.2", "--session", session, "--config", cfg, "--json", "--quiet")
    assert code == 0, err
    first = read_session(session).topic(SETTINGS_TOPIC)[0]["settings"]
    assert (first["laser_power_mw"], first["laser_duration_ms"], first["laser_spot_um"]) == (1000.0, 500.0, 500.0)
    assert not any("scripted barrage" in n for n in json.loads(out.strip().splitlines()[-1])["notes"])


def test_a_scripted_run_says_it_fires_its_own_laser(capsys, tmp_path):
    from ocusim.laser_script import SCRIPT_LASER
    from ocusim.recording import EVENTS_TOPIC
    from ocusim.sessionfile import read_session

    cfg = tmp_path / "c.toml"
    cfg.write_text("[controls]\nlaser_power_mw = 1000\nlaser_duration_ms = 500\nlaser_spot_um = 500\n")
    session = tmp_path / "s.mcap"
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-window", "--duration", "1.5",
                        "--session", session, "--config", cfg)
    assert code == 0, err
    said = " ".join(err.split())
    assert "note: the scripted barrage fires its own laser: single burns 300 mW, 150 ms, 200 um spots" in said, said
    packed = "".join(err.split())  # the console wraps long lines anywhere, a path included
    for key in ("[controls] laser_power_mw = 1000", "[controls] laser_duration_ms = 500",
                "[controls] laser_spot_um = 500"):
        assert "".join(f"{key} ({cfg})".split()) in packed, said
    shots = [e["data"] for e in read_session(session).topic(EVENTS_TOPIC) if e["kind"] == "laser_shot"]
    assert shots and all((s["power_mw"], s["duration_ms"], s["spot_um"]) ==
                         (SCRIPT_LASER["laser_power_mw"], SCRIPT_LASER["laser_duration_ms"],
                          SCRIPT_LASER["laser_spot_um"]) for s in shots), shots
    # the defaults (no file sets a laser key): no note
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-window", "--duration", "0.2",
                        "--session", tmp_path / "d.mcap")
    assert code == 0 and "fires its own laser" not in err, err


def test_the_demo_refuses_them_too_and_says_its_script_fires_its_own_laser(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[controls]\nlaser_power_mw = 0\n")
    code, _, err = _run(capsys, "demo", "--mode", "photocoagulation", "--duration", "1", "--config", bad,
                        "--out", tmp_path / "bad")
    assert code == 1 and f"{bad}: [controls] laser_power_mw = 0.0: " in err and "50-2000 mW" in err, err
    assert not (tmp_path / "bad").exists()
    cfg = tmp_path / "c.toml"
    cfg.write_text("[controls]\nlaser_power_mw = 1000\n")
    code, out, err = _run(capsys, "demo", "--mode", "photocoagulation", "--duration", "1", "--config", cfg,
                          "--out", tmp_path / "d", "--json")
    assert code == 0, err
    notes = json.loads(out.strip().splitlines()[-1])["notes"]
    assert len(notes) == 1 and "[controls] laser_power_mw = 1000" in notes[0], notes
