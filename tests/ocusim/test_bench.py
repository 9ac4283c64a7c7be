"""ocusim.bench: the JSON of every benchmark (DESIGN.md, Benchmark output), the ratio to a reference, the verdict, and
the references themselves (OpenCV's spots against ours, Newton's membrane against the model it was built from)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ocusim import bench
from ocusim.bench import report

ROOT = Path(__file__).resolve().parents[2]
KEYS = {"case", "metric", "value", "unit", "target", "better"}


@pytest.fixture(scope="module", params=bench.BENCHMARKS)
def quick_report(request) -> dict:
    """The last line of stdout of ``ocusim bench NAME --quick``, parsed."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-m", "ocusim", "bench", request.param, "--quick"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return {"name": request.param, **json.loads(out.stdout.strip().splitlines()[-1])}


def test_quick_json_shape(quick_report):
    assert quick_report["benchmark"] == quick_report["name"]
    assert quick_report["device"] == "cpu"
    assert f"{os.cpu_count()} cores" in quick_report["machine"]
    # what ran, with what, and when: a figure can be traced to its version and its command
    from datetime import UTC, datetime

    from ocusim.commands.common import VERSION

    assert quick_report["ocusim"] == VERSION and quick_report["quick"] is True
    assert quick_report["command"] == f"ocusim bench {quick_report['name']} --quick"
    started = datetime.strptime(quick_report["started_utc"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=UTC)
    assert 0 <= (datetime.now(UTC) - started).total_seconds() < 600
    results = quick_report["results"]
    assert results
    for r in results:
        assert KEYS <= set(r), r
        assert isinstance(r["case"], str) and isinstance(r["metric"], str) and isinstance(r["unit"], str)
        assert math.isfinite(r["value"]), r
        assert r["target"] is None or math.isfinite(r["target"]), r
        assert r["better"] in ("lower", "higher"), r
        assert isinstance(bench.meets(r), bool)


def test_quick_references(quick_report):
    """Each benchmark judges its main CPU case against a reference run beside it, and the ratio is that of the two
    figures, in the direction that makes higher better."""
    judged = [r for r in quick_report["results"] if "reference" in r]
    assert judged, "no result carries a reference"
    assert any(r.get("ratio_target") is not None for r in judged)
    for r in judged:
        assert set(r["reference"]) >= {"name", "value"} and "ratio" in r and "ratio_target" in r, r
        ref = r["reference"]["value"]
        if ref is None:  # only a reference that cannot run here, and it says how to get it
            assert "install" in r["reference"]["unavailable"] and r["ratio"] is None and not bench.meets(r)
            continue
        expected = ref / r["value"] if r["better"] == "lower" else r["value"] / ref
        assert r["ratio"] == pytest.approx(expected, rel=1e-12), r
        assert bench.meets(r) == (r["ratio"] >= r["ratio_target"]) if r["ratio_target"] is not None else True


def test_meets_both_ways():
    low = report.result("c", "ms", 2.0, "ms", 3.0, "lower")
    assert bench.meets(low) and not bench.meets({**low, "value": 3.5})
    high = report.result("c", "rate", 300.0, "1/s", 250, "higher")
    assert bench.meets(high) and not bench.meets({**high, "value": 200.0})
    assert bench.meets(report.result("c", "x", 1e9, "", None, "lower"))
    # a referenced result is judged on the ratio, whatever its absolute figure says
    slow = report.with_reference(report.result("c", "ms", 10.0, "ms", 3.0, "lower"), "ref", 500.0, 40.0)
    assert slow["ratio"] == pytest.approx(50.0) and bench.meets(slow)
    fast = report.with_reference(report.result("c", "ms", 2.0, "ms", 3.0, "lower"), "ref", 50.0, 40.0)
    assert fast["ratio"] == pytest.approx(25.0) and not bench.meets(fast)
    rate = report.with_reference(report.result("c", "fps", 30.0, "1/s", 15.0, "higher"), "ref", 1.0, 40.0)
    assert rate["ratio"] == pytest.approx(30.0) and not bench.meets(rate)
    missing = report.reference_unavailable(report.result("c", "ms", 0.1, "ms", 0.5, "lower"), "ref",
                                           "reference unavailable: install x==1", 30.0)
    assert missing["ratio"] is None and not bench.meets(missing)


def test_bad_input():
    with pytest.raises(ValueError, match="better"):
        report.result("c", "ms", 1.0, "ms", None, "faster")
    with pytest.raises(ValueError, match="ratio"):
        report.with_reference(report.result("c", "ms", 0.0, "ms", None, "lower"), "ref", 1.0, None)
    with pytest.raises(ValueError, match="unknown benchmark 'nope'"):
        bench.run("nope")


def test_opencv_reference_finds_our_spots():
    """The OpenCV reference detector sees the spots ours sees at the same threshold, at the same sub-pixel centres
    (within the difference of a component's centroid and a window's), on a synthesised exposure."""
    from mechanical.rig import default_rig
    from ocusim.bench import tracking
    from tracking.spots import detect_spots, detection_threshold, estimate_background

    (_, frames), = tracking._simulate(default_rig(), 1, seed=8, images_every=1)
    for f in frames:
        level, sigma = estimate_background(f.image)
        ours = detect_spots(f.image, background=(level, sigma))
        ref = tracking.opencv_spots(f.image, level, detection_threshold(level, sigma, 6.0, True))
        assert len(ours) == len(ref) == len(f.truth_labels)
        d = np.linalg.norm(ours[:, None, :2] - ref[None, :, :2], axis=2)
        assert np.all(d.min(axis=1) < 0.1), d.min(axis=1)
        assert sorted(ours[:, 3]) == sorted(ref[:, 3])  # the same components, pixel for pixel


def test_newton_membrane_is_our_mesh():
    """Newton's copy of the membrane holds our nodes, masses and springs; its stable-step search brackets the limit
    (the step found stays bounded, four times it does not)."""
    from ocusim.bench import membrane, newton_membrane

    if newton_membrane.available() is not None:
        pytest.skip(newton_membrane.available())
    model = membrane._sim(1500, "implicit", "cpu").model
    ref = newton_membrane.NewtonMembrane(model)
    n = model.particle_count
    assert np.allclose(ref.model.particle_q.numpy()[:n], model.particle_q0_np)
    assert np.allclose(ref.model.particle_mass.numpy()[:n], model.particle_mass_np)
    assert np.all(ref.model.particle_inv_mass.numpy()[n:] == 0)  # the anchors are kinematic
    springs = ref.model.spring_indices.numpy().reshape(-1, 2)[: model.spring_count]
    assert np.array_equal(springs, model.spring_indices_np)
    assert np.allclose(ref.model.spring_stiffness.numpy()[: model.spring_count], model.spring_stiffness_np)
    assert np.allclose(ref.model.spring_rest_length.numpy()[: model.spring_count], model.spring_rest_np)
    dt = newton_membrane.largest_stable_dt(ref, steps=200, iterations=3)
    assert 1e-5 < dt < 1e-3
    assert ref.bounded(dt, 200) and not ref.bounded(4 * dt, 200)
    assert np.array_equal(ref.model.particle_q.numpy()[:n], model.particle_q0_np)  # the search left the model be


def test_missing_newton_is_reported(monkeypatch):
    from ocusim.bench import membrane, newton_membrane

    why = f"reference unavailable: install {newton_membrane.NEWTON_PIN}"
    monkeypatch.setattr(newton_membrane, "available", lambda: why)
    name, value, why = membrane.newton_reference("cpu")
    assert value is None and "install newton==" in why
    res = membrane._judged(report.result("1500 nodes, implicit", "wall_ms_per_sim_ms", 0.4, "ms", 0.5, "lower"),
                           (name, value, why), 30.0)
    assert res["reference"]["unavailable"] == why and res["ratio"] is None and not bench.meets(res)


def test_the_help_says_what_each_benchmark_measures(capsys):
    from ocusim.cli import main
    from ocusim.commands.bench import BENCHMARKS, WHAT

    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    page = capsys.readouterr().out
    assert tuple(WHAT) == BENCHMARKS == bench.BENCHMARKS
    for name in BENCHMARKS:
        assert f"\n  {name} " in page, name
    assert max(len(line) for line in page.splitlines()) <= 120
