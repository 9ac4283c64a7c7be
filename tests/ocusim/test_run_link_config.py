"""``ocusim run --link-config``: a rig whose sensor card is not the built-in one (other channels, a reversed
potentiometer, other rates) runs live over the link, in both modes, the emulator playing the same card; the session
attaches the description; a device whose hello disagrees with the host's description, or that sends channels it does
not read, is named in the run's notes; bad descriptions are one line before anything is written."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mechanical.link import Hello, load_link_description
from mechanical.link.reader import description_notes
from mechanical.link.sensors import default_link_path
from mechanical.rig import default_rig
from ocusim.cli import main
from ocusim.live_photocoagulation import barrage_script
from ocusim.recording import EVENTS_TOPIC
from ocusim.sessionfile import read_session
from tests.ocusim.test_live_photocoagulation_emulate import DURATION_S, SchedulerProbe, assert_fires_the_barrage

ROOT = Path(__file__).resolve().parents[2]
BUILTIN = default_link_path().read_text()
OCUSIM = [sys.executable, "-m", "ocusim"]


def card_of_its_own(link: dict | None = None, swap: tuple[str, str] | None = None, reverse: str | None = None) -> str:
    """The built-in description with ``[link]`` keys set (``link``), two sensors' channels swapped (``swap``) and one
    sensor's raw ends reversed (``reverse``: its potentiometer mounted the other way round)."""
    head, *blocks = BUILTIN.split("\n[[sensors]]\n")
    for key, value in (link or {}).items():
        head, n = re.subn(rf"^{key} = .*$", f"{key} = {value!r}", head, flags=re.M)
        assert n == 1, key
    names = [re.search(r'^name = "(.*)"$', b, flags=re.M).group(1) for b in blocks]
    if swap is not None:
        a, b = names.index(swap[0]), names.index(swap[1])
        ca, cb = (re.search(r"^channel = (\d+)$", blocks[i], flags=re.M).group(1) for i in (a, b))
        blocks[a] = re.sub(r"^channel = \d+$", f"channel = {cb}", blocks[a], flags=re.M)
        blocks[b] = re.sub(r"^channel = \d+$", f"channel = {ca}", blocks[b], flags=re.M)
    if reverse is not None:
        i = names.index(reverse)
        lo, hi = re.search(r"^raw = \[(\d+), (\d+)\]$", blocks[i], flags=re.M).groups()
        blocks[i] = re.sub(r"^raw = .*$", f"raw = [{hi}, {lo}]", blocks[i], flags=re.M)
    return "\n[[sensors]]\n".join([head, *blocks])


def _mismatch(notes: list[str]) -> list[str]:
    return [n for n in notes if "is it the device's?" in n]


def test_a_hello_or_channels_the_description_does_not_have_are_named():
    """The rates and cameras of the device's hello against the description's, and the channels it sent that nothing
    reads: nothing where they agree, one line naming both sides where they do not."""
    d = load_link_description()
    cfg = d.settings
    same = Hello("rig", 3, cfg.camera_hz, cfg.sensor_hz, cfg.heartbeat_hz, len(d.sensors))
    assert description_notes(same, d, 3) == [] and description_notes(None, d, 3) == []
    slow = Hello("rig", 3, 125.0, cfg.sensor_hz, cfg.heartbeat_hz, len(d.sensors))
    (line,) = description_notes(slow, d, 3)
    assert "'rig' says cameras at 125 Hz" in line and f"camera_hz = {cfg.camera_hz:g}" in line
    assert str(default_link_path()) in line and "--link-config" in line
    # the slit lamp's mode reads no cameras: a card's own cameras (or none) are not its business
    assert description_notes(slow, d, None) == []
    two = Hello("rig", 2, cfg.camera_hz, 250.0, cfg.heartbeat_hz, 3)
    (line,) = description_notes(two, d, 3)
    assert "2 cameras" in line and "3 cameras (the rig's)" in line and "a sensor card at 250 Hz" in line
    assert f"sensor_hz = {cfg.sensor_hz:g}" in line
    card = Hello("slit lamp", 0, 0.0, cfg.sensor_hz, cfg.heartbeat_hz, 27)
    assert description_notes(card, d, None) == []
    (line,) = description_notes(card, d, None, unknown_channels=2)
    assert "2 sensor channel(s)" in line and "no sensor" in line


@pytest.fixture(scope="module")
def own_card(tmp_path_factory):
    """A slit-lamp card of its own (the base's x and y on each other's channels, x's potentiometer reversed, sampled
    at 250 Hz instead of 500) and ``ocusim run --mode photocoagulation --emulate --link-config`` on it: the card,
    its path, the session, the summary, the scheduler's worst hold meanwhile."""
    tmp = tmp_path_factory.mktemp("own_card")
    path = tmp / "card.toml"
    path.write_text(card_of_its_own({"sensor_hz": 250.0}, ("slit_lamp_x_mm", "slit_lamp_y_mm"), "slit_lamp_x_mm"))
    card = load_link_description(path)
    session = tmp / "S.mcap"
    with SchedulerProbe() as probe:
        p = subprocess.run([*OCUSIM, "run", "--mode", "photocoagulation", "--emulate", "--link-config", str(path),
                            "--duration", str(DURATION_S), "--no-render", "--session", str(session), "--json",
                            "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return card, path, session, json.loads(p.stdout), probe.worst_s


def test_the_slit_lamp_runs_on_a_card_of_its_own(own_card):
    """The emulator plays the card of its own and the host reads it so: the scripted barrage's shots land where the
    script's own do (within 0.05 mm: read with the built-in card, the base's x and y, which the barrage moves by
    several mm, would be swapped and x mirrored), the session attaches the card and replays equal, and no note
    says the card is not the device's."""
    card, path, session, summary, held_s = own_card
    builtin = load_link_description()
    x, y = card.sensor("slit_lamp_x_mm"), card.sensor("slit_lamp_y_mm")
    assert (x.channel, y.channel) == (builtin.sensor("slit_lamp_y_mm").channel,
                                      builtin.sensor("slit_lamp_x_mm").channel)
    assert x.raw == builtin.sensor("slit_lamp_x_mm").raw[::-1] and card.settings.sensor_hz == 250.0
    barrage = barrage_script(default_rig())
    assert_fires_the_barrage(session, summary, held_s, barrage, card)
    sf = read_session(session)
    assert sf.attachments["link.toml"] == path.read_bytes()
    assert _mismatch(summary["notes"]) == [], summary["notes"]
    # the emulator played the card of its own (the built-in card says 500 Hz)
    hello = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "device_hello"]
    assert hello and {e["data"]["sensor_hz"] for e in hello} == {250.0}


def test_a_vitrectomy_rig_whose_cameras_run_at_125_hz(tmp_path):
    """``ocusim run --emulate --link-config`` of a rig whose cameras run at 125 Hz: the emulator sends them at
    125 Hz, the run applies them at that rate (stamped, and the session's configuration's ``[loop] camera_hz``, so
    that a replay with settings overlaid takes it), the session replays equal; a configuration that sets another
    rate is refused; the same device read with the built-in description (250 Hz) is named in the run's notes, and
    in ``ocusim hw monitor``'s report."""
    path = tmp_path / "rig125.toml"
    path.write_text(card_of_its_own({"camera_hz": 125.0}))
    session = tmp_path / "S.mcap"
    p = subprocess.run([*OCUSIM, "run", "--emulate", "--link-config", str(path), "--duration", "1.6", "--no-render",
                        "--session", str(session), "--json", "--quiet"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert _mismatch(summary["notes"]) == [], summary["notes"]
    sf = read_session(session)
    assert float(sf.stamp["camera_hz"]) == 125.0 and sf.attachments["link.toml"] == path.read_bytes()
    hello = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "device_hello"]
    assert hello and hello[0]["data"]["camera_hz"] == 125.0
    applied = np.array([t for topic, t, _ in sf.messages if topic == "/cameras/0/spots"])
    assert np.median(np.diff(applied)) == pytest.approx(1 / 125.0) and 0.9 * 1.6 * 125 <= len(applied) <= 1.6 * 125
    assert tomllib.loads(sf.attachments["config.toml"].decode())["loop"]["camera_hz"] == 125.0
    assert main(["session", "replay", str(session), "--check"]) == 0
    overlay = tmp_path / "overlay.toml"
    overlay.write_text("[render]\ndisplay_hz = 30.0\n")
    assert main(["session", "replay", str(session), "--check", "--config", str(overlay)]) == 0
    other = tmp_path / "other.toml"
    other.write_text("[loop]\ncamera_hz = 250.0\n")
    assert main(["run", "--emulate", "--link-config", str(path), "--config", str(other), "--no-render",
                 "--duration", "1", "--session", str(tmp_path / "R.mcap")]) == 1
    assert not (tmp_path / "R.mcap").exists()

    # the same device, and a host that reads the built-in description
    link = tmp_path / "tty"
    emu = subprocess.Popen([*OCUSIM, "hw", "emulate", "--link", f"pty:{link}", "--link-config", str(path),
                            "--maneuver", "peel", "--duration", "30", "--quiet"], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not link.exists():
            assert emu.poll() is None and time.monotonic() < deadline, emu.stderr.read() if emu.stderr else ""
            time.sleep(0.05)
        p = subprocess.run([*OCUSIM, "run", "--link", str(link), "--duration", "1.0", "--no-render", "--session",
                            str(tmp_path / "B.mcap"), "--json", "--quiet"], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
        # ocusim hw monitor says the same of the built-in description, and nothing of the device's own
        monitored = {}
        for given in ([], ["--link-config", str(path)]):
            m = subprocess.run([*OCUSIM, "hw", "monitor", "--link", str(link), "--duration", "0.6", "--json",
                                "--quiet", *given], cwd=ROOT, capture_output=True, text=True, timeout=120)
            assert m.returncode == 0, m.stderr
            monitored[bool(given)] = (json.loads(m.stdout)["description"], m.stderr)
    finally:
        emu.terminate()
        emu.wait(30)
    assert p.returncode == 0, p.stderr
    (line,) = _mismatch(json.loads(p.stdout)["notes"])
    assert "cameras at 125 Hz" in line and "camera_hz = 250" in line and str(default_link_path()) in line
    (description, err) = monitored[False]
    assert description["source"] == str(default_link_path()) and description["mismatch"] == [line]
    assert line in err
    (description, err) = monitored[True]
    assert description == {"source": str(path), "mismatch": []} and "is it the device's?" not in err


@pytest.mark.parametrize(("argv", "code", "says"), [
    (["--link-config", "{card}"], 2, "--link-config: only with --link or --emulate"),
    (["--maneuver", "peel", "--link-config", "{card}"], 2, "--link-config: only with --link or --emulate"),
    (["--emulate", "--link-config", "{none}"], 1, "--link-config {none}: no such file"),
    (["--emulate", "--link-config", "{tmp}"], 1, "a folder, not a file"),
    (["--emulate", "--link-config", "{bad}"], 1, "{bad}: [link] camera_hz"),
    (["--emulate", "--link-config", "{fast}"], 1,
     "{fast}: [link] camera_hz = 2000: above [loop] physics_hz = 1000 Hz"),
    (["--emulate", "--link-config", "{slow}", "--duration", "0.005"], 1,
     "--duration 0.005: shorter than one exposure: must be at least 0.008 s (one exposure at [link] camera_hz of "
     "{slow} = 125 Hz)"),
    (["--mode", "photocoagulation", "--emulate", "--link-config", "{taken}"], 1,
     "'laser_ready' (the built-in card's) needs that channel"),
])
def test_a_description_that_cannot_be_used_is_one_line_before_anything_is_written(tmp_path, capsys, argv, code,
                                                                                 says):
    card = tmp_path / "card.toml"
    card.write_text(BUILTIN)
    bad = tmp_path / "bad.toml"
    bad.write_text(card_of_its_own({"camera_hz": "fast"}))
    taken = tmp_path / "taken.toml"  # a card made before channel 26, with a sensor of its own there
    taken.write_text(BUILTIN.split('\n[[sensors]]\nname = "laser_ready"')[0]
                     + '\n[[sensors]]\nname = "chin_rest"\nchannel = 26\nkind = "switch"\nraw = [0, 4095]\n')
    fast, slow = tmp_path / "fast.toml", tmp_path / "slow.toml"
    fast.write_text(card_of_its_own({"camera_hz": 2000.0}))
    slow.write_text(card_of_its_own({"camera_hz": 125.0}))
    names = {"card": card, "none": tmp_path / "none.toml", "tmp": tmp_path, "bad": bad, "taken": taken, "fast": fast,
             "slow": slow}
    argv = [a.format(**names) for a in argv]
    session = tmp_path / "S.mcap"
    duration = [] if "--duration" in argv else ["--duration", "1"]
    assert main(["run", *argv, "--no-render", *duration, "--session", str(session)]) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says.format(**names) in err, err
    assert not session.exists() and not list(tmp_path.glob(".S.mcap*"))
