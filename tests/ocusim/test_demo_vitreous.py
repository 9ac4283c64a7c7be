"""``ocusim demo`` reports the gel when the vitreous is in the run: a line after the membrane's and ``tissue.vitreous``
in ``--json`` (elements and stained elements left, volume removed, retinal breaks, membrane nodes carried), its
numbers those of the session's own events and of a gel built afresh from the configuration the run attached."""

from __future__ import annotations

import json
import re
import tomllib

import pytest

from ocusim.cli import main
from tracking.stream import ScanResult, scan_stream


@pytest.fixture(autouse=True)
def wide(monkeypatch):
    """Lines as wide as they are: rich wraps at 80 columns off a terminal."""
    monkeypatch.setenv("COLUMNS", "1000")


def _demo(capsys, out, *args) -> str:
    capsys.readouterr()
    code = main(["demo", "--duration", "1.0", "--no-render", "--quiet", "--out", str(out), *args])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return captured.out if "--json" in args else captured.err


def _events_and_config(stream) -> tuple[list[dict], dict]:
    scan = ScanResult()
    events = [msg for topic, _, msg in scan_stream(stream, scan) if topic == "/events"]
    assert scan.broken_at is None
    return events, tomllib.loads(scan.attachments["config.toml"].decode())


def test_the_json_holds_the_gel_as_its_events_and_the_fresh_gel_say(capsys, tmp_path):
    summary = json.loads(_demo(capsys, tmp_path / "d", "--maneuver", "core_vitrectomy", "--json"))
    gel = summary["tissue"]["vitreous"]
    assert set(gel) == {"elements", "stained_elements", "removed_volume_mm3", "retinal_breaks", "coupled_nodes"}
    assert summary["tissue"]["nodes"] > 1000  # the membrane's summary stays where it was
    events, config = _events_and_config(tmp_path / "d" / "stream.mcap")
    cuts = [e["data"] for e in events if e["kind"] == "cut"]
    assert len(cuts) > 10  # the vitrector took gel within the second
    assert gel["removed_volume_mm3"] > 0
    assert gel["removed_volume_mm3"] == pytest.approx(sum(c["volume_mm3"] for c in cuts), rel=1e-6)
    assert gel["removed_volume_mm3"] == pytest.approx(cuts[-1]["total_volume_mm3"], rel=1e-9)
    assert gel["retinal_breaks"] == sum(e["kind"] == "retinal_break" for e in events)
    # The gel as the run built it, before any cut: the elements left are its elements less those cut, the stained
    # ones left at most its stained ones and at least those less every element cut.
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from biomech import make_vitreous, vitreous_settings
    from mechanical.rig import default_rig

    table = config["vitreous"]
    assert table["enabled"] is True and table["stain"] == 0.3  # the maneuver's gel, stained
    fresh = make_vitreous(default_rig().eye_radius_mm, vitreous_settings(table, "attached"))
    cut_elements = sum(c["elements"] for c in cuts)
    assert gel["elements"] == fresh.status().elements - cut_elements
    stained = int(fresh.view().stained.sum())
    assert stained - cut_elements <= gel["stained_elements"] <= stained
    assert gel["stained_elements"] < stained  # some stained gel went with the cuts
    assert gel["coupled_nodes"] > 0  # the membrane's nodes under the cortical gel, carried by it


def test_the_text_says_the_gel_after_the_membrane(capsys, tmp_path):
    err = _demo(capsys, tmp_path / "d", "--maneuver", "core_vitrectomy")
    lines = err.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("membrane: "))
    # each count with its noun in its number (1 retinal break, 2 retinal breaks)
    m = re.fullmatch(r"vitreous: (\d+) elements? left, (\d+) of them stained, ([\d.]+) mm³ removed, (\d+) retinal "
                     r"breaks?, (\d+) membrane nodes? carried", lines[at + 1].strip())
    assert m, lines[at + 1]
    events, _ = _events_and_config(tmp_path / "d" / "stream.mcap")
    cuts = [e["data"] for e in events if e["kind"] == "cut"]
    assert float(m[3]) == pytest.approx(sum(c["volume_mm3"] for c in cuts), abs=0.005)
    assert int(m[4]) == sum(e["kind"] == "retinal_break" for e in events)


def test_no_gel_no_gel_report(capsys, tmp_path):
    """The peel runs no vitreous: its summary and its text say nothing of a gel."""
    summary = json.loads(_demo(capsys, tmp_path / "j", "--maneuver", "peel", "--duration", "0.2", "--json"))
    assert summary["tissue"]["nodes"] > 1000 and "vitreous" not in summary["tissue"]
    err = _demo(capsys, tmp_path / "t", "--maneuver", "peel", "--duration", "0.2")
    assert "membrane: " in err and "vitreous" not in err


def test_a_core_vitrectomy_at_full_vacuum_tears_no_retina(capsys, tmp_path, monkeypatch):
    """The maneuver at the console's full 650 mmHg and 5,000 cuts/min: the gel it enters through refuses the pull at
    times (3-5 mm from the vitreous base: at least half the port's 6.5 mN, several ticks), and the attachments share
    that pull as a point load spreads; no retinal break (the few chains that went taut first used to bear all of
    it: a break at the base at 0.31 s, 6 mm from the port)."""
    import biomech.vitreous.vitreous as vitreous

    refused: list[float] = []
    step = vitreous.Vitreous.step

    def recorded(self, dt):
        status = step(self, dt)
        refused.append(status.refused_pull_mn)
        return status

    monkeypatch.setattr(vitreous.Vitreous, "step", recorded)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[controls]\nvacuum_mmhg = 650.0\ncut_rate_cpm = 5000.0\n")
    summary = json.loads(_demo(capsys, tmp_path / "d", "--maneuver", "core_vitrectomy", "--config", str(cfg),
                               "--json"))
    events, config = _events_and_config(tmp_path / "d" / "stream.mcap")
    assert config["controls"]["vacuum_mmhg"] == 650.0
    assert summary["tissue"]["vitreous"]["removed_volume_mm3"] > 0
    assert summary["tissue"]["vitreous"]["retinal_breaks"] == 0
    assert not [e for e in events if e["kind"] == "retinal_break"]
    assert sum(r > 0 for r in refused) >= 5 and max(refused) > 3.0, sorted(refused)[-5:]
