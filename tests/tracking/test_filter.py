"""The One-Euro filter against its analytic lag, and its use in replay."""

from __future__ import annotations

import numpy as np
import pytest

from tracking.filter import OneEuro


def test_ramp_lag_matches_the_time_constant():
    f = OneEuro(min_cutoff_hz=2.0, beta=0.0)
    dt, v = 1 / 1000.0, 10.0
    ts = np.arange(0, 3.0, dt)
    out = np.array([f(t, np.array([v * t]))[0] for t in ts])
    lag = np.mean(v * ts[-100:] - out[-100:]) / v
    # A discrete first-order low-pass with alpha = 1 / (1 + tau / dt) lags a ramp by tau (to within one step).
    assert lag == pytest.approx(f.lag_s(v), abs=dt)


def test_speed_raises_the_cutoff_and_noise_is_reduced():
    rng = np.random.default_rng(0)
    f = OneEuro(min_cutoff_hz=1.0, beta=1.0)
    assert f.lag_s(10.0) < f.lag_s(0.0)
    ts = np.arange(0, 2.0, 1 / 250.0)
    noisy = rng.normal(0, 0.01, size=len(ts))
    out = np.array([f(t, np.array([x]))[0] for t, x in zip(ts, noisy, strict=True)])
    assert np.std(out[100:]) < 0.3 * np.std(noisy)


def test_bad_parameters_and_time():
    with pytest.raises(ValueError, match="must be > 0"):
        OneEuro(min_cutoff_hz=0.0)
    for bad in ({"beta": float("nan")}, {"min_cutoff_hz": float("nan")}, {"beta": float("inf")}):
        with pytest.raises(ValueError, match="all finite"):
            OneEuro(**bad)
    f = OneEuro()
    f(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="it must increase"):
        f(1.0, np.zeros(3))


def test_replay_with_smoothing_stays_close(tmp_path):
    from pathlib import Path

    from tracking.replay import replay

    data = Path(__file__).parent.parent / "data" / "peel_short.mcap"
    plain = replay(data, None)
    smooth = replay(data, None, smoothing={"min_cutoff_hz": 5.0, "beta": 0.5})
    assert smooth.frames == plain.frames == 100
    # Smoothing trades noise for lag: the error against the truth stays within a tenth of a millimetre.
    for name, e in smooth.truth["leds"].items():
        assert e["rms_inplane_mm"] < 0.1, name
