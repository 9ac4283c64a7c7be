"""A photocoagulation session made by the code before the slit lamp's last four channels moved into the built-in
``link.toml`` (commit 810e1dc: ``ocusim run --mode photocoagulation --emulate --no-render --duration 10``, its
emulator playing the built-in card and the four it added itself): the code of now still reads it whole, and plays it
again on the built-in card (``ocusim hw emulate --mode photocoagulation --source``), every setting it recorded
reaching the host's link stage within one count of its channel."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mechanical.link import Emulator, LinkParser, MemoryPort, load_link_description
from mechanical.slitlamp import SlitLampSettings
from ocusim.cli import main
from ocusim.link_emulator import not_carried, script_source, session_script
from ocusim.live_slitlamp import SETTINGS_TOPIC, LiveSlitLamp
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import read_session

from .test_live_photocoagulation_emulate import assert_within_one_count, played_sample_by_sample

OLD_SESSION = Path(__file__).parent / "data" / "photocoagulation_emulate_810e1dc.mcap"
CARD = load_link_description()


def test_a_session_made_before_reads_whole():
    sf = read_session(OLD_SESSION)
    assert sf.finished and sf.tampered is None and sf.damage == [] and sf.stamp["mode"] == "photocoagulation"
    kinds = [e["kind"] for e in sf.topic(EVENTS_TOPIC)]
    assert kinds.count("laser_shot") == 31 and kinds.count("laser_pattern") == 2
    # its emulator played the 21 channels and the four it added, which the built-in card has now, without the two
    # latching switches that came after them
    hello = [e["data"] for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "device_hello"]
    assert {h["n_channels"] for h in hello} == {25} and len(CARD.sensors) == 27
    assert main(["session", "info", str(OLD_SESSION)]) == 0


def test_session_info_gives_a_photocoagulation_sessions_length_and_contents(tmp_path, capsys):
    """``session info`` measured a session by its camera exposures, which this mode has none of: it said ``0
    exposures over 0.000 s``. Its length is its clock's (the command's --duration 10); what it holds, this mode's
    inputs (the slit lamp's settings, counted with the mcap library itself) and its shots."""
    from mcap.reader import make_reader

    with open(OLD_SESSION, "rb") as f:
        settings = sum(1 for _ in make_reader(f).iter_messages(topics=[SETTINGS_TOPIC]))
    assert "--duration 10" in read_session(OLD_SESSION).stamp["command"]
    assert main(["session", "info", str(OLD_SESSION), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["mode"] == "photocoagulation" and info["duration_s"] == pytest.approx(10.0)
    assert info["exposures"] == 0 and info["channels"][SETTINGS_TOPIC] == settings == 47
    assert main(["session", "info", str(OLD_SESSION)]) == 0
    said = " ".join(capsys.readouterr().out.split())  # rich wraps the lines; the report is on stdout
    assert f"photocoagulation, {settings} slit-lamp settings, 31 laser shots over 10.000 s" in said, said
    # a run cut off has no run_end: its clock reached its last record
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(OLD_SESSION.read_bytes()[:OLD_SESSION.stat().st_size * 35 // 100])  # about 5 s of its records
    assert main(["session", "info", str(cut), "--json"]) == 1
    info = json.loads(capsys.readouterr().out)
    assert 0.0 < info["duration_s"] < 10.0


def test_a_session_made_before_plays_on_the_built_in_card_setting_for_setting():
    """Its recorded settings, through the built-in card's bytes, the host's parser and its link stage, sample by
    sample: the lamp holds the recorded settings at each sample's time within one count, the patterns, the laser's
    power and duration and the lens's spin included (what only the emulator's own channels carried before)."""
    script, end = session_script(OLD_SESSION)
    assert end == pytest.approx(10.0)
    assert not_carried(script, CARD) == []  # laser_ready and pattern_spacing stay as recorded: never changed here
    recorded = read_session(OLD_SESSION).topic(SETTINGS_TOPIC)
    changed = {k for a, b in zip(recorded, recorded[1:], strict=False) for k in b["settings"]
               if a["settings"][k] != b["settings"][k]}
    assert {"lens_spin_rad", "pattern_rows", "laser_power_mw", "laser_duration_ms"} <= changed
    port = MemoryPort()
    emu = Emulator(script_source(script, CARD, duration_s=end), port, CARD, realtime=False, keep_log=True)
    report = emu.run()
    hz = CARD.settings.sensor_hz
    assert report.sent["sensors"] == int(end * hz) + 1
    lamp = LiveSlitLamp(SlitLampSettings(laser_power_mw=100.0, laser_duration_ms=300.0), "link")
    parser = LinkParser(CARD, 0)
    samples = 0
    seen = set()
    for t in played_sample_by_sample(emu, port, CARD, lamp, parser):
        want = script.at(t)
        assert_within_one_count(lamp.settings, want, f"sample at {t:.3f} s")
        seen.add((want.pattern_rows, want.laser_power_mw, want.laser_duration_ms))
        samples += 1
    assert samples == report.sent["sensors"] and len(seen) >= 3
    assert parser.stats.unknown_channels == 0


def test_session_info_reports_on_stdout_and_its_problem_on_stderr(tmp_path, capsys):
    """The report goes to stdout, so that ``ocusim session info F | grep`` works as with ``stream info``; a problem
    (a file cut off) is its one line on stderr."""
    assert main(["session", "info", str(OLD_SESSION)]) == 0
    out, err = capsys.readouterr()
    assert "checksums:" in out and "events:" in out and err == ""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(OLD_SESSION.read_bytes()[:OLD_SESSION.stat().st_size // 2])
    assert main(["session", "info", str(cut)]) == 1
    out, err = capsys.readouterr()
    assert "checksums:" in out and len(err.strip().splitlines()) == 1 and f"ocusim: error: {cut}: damaged" in err, err


def test_a_photocoagulation_session_cut_off_before_its_first_checksum_is_refused_for_that(tmp_path, capsys):
    """Cut off in its first second, before any tissue checksum: the check says so, as for a vitrectomy session (it
    said that no slit-lamp settings were recorded, which the file holds, unproven)."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(OLD_SESSION.read_bytes()[:12000])
    assert read_session(cut).unproven > 0
    assert main(["session", "replay", str(cut), "--check"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{cut}: cut off before its first tissue checksum: nothing to compare" in err, err
