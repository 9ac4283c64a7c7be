"""The One-Euro filter against its analytic lag, and its use in replay."""

from __future__ import annotations

import json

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


def _alpha(cutoff_hz: float, dt: float) -> float:
    """The One-Euro paper's smoothing factor (Casiez, Roussel and Vogel 2012): ``1 / (1 + tau / Te)``, ``tau = 1 / (2
    pi fc)``."""
    return 1.0 / (1.0 + 1.0 / (2 * np.pi * cutoff_hz) / dt)


def _replayed(path, out, **kw) -> dict[str, np.ndarray]:
    """Replay ``path`` into ``out`` (.jsonl); LED -> (frames, 3) positions, with the frame times under "t"."""
    from tracking.replay import replay

    r = replay(path, out, **kw)
    recs = [json.loads(ln) for ln in out.read_text().splitlines()]
    got = {n: np.array([rec["leds"][n] for rec in recs]) for n in recs[0]["leds"]}
    got["t"] = np.array([rec["t"] for rec in recs])
    got["summary"] = r.truth
    return got


def test_replay_with_smoothing_stays_close(tmp_path):
    """Smoothing in replay, against the recording's truth and the plain replay.

    The recording's motion is the hand's tremor on a slow drift, no steady ramp, so the ramp's lag (speed x time
    constant, checked above) is only its low-frequency limit; the analytic response is the first-order low-pass's:

    * with beta = 0 the One-Euro is a fixed low-pass, ``y_k = y_(k-1) + a (x_k - y_(k-1))``: the smoothed replay is
      the plain one through scipy's ``lfilter`` with the paper's ``a``, and its error against the truth is the lag
      error of that low-pass applied to the truth (scipy), to within the plain replay's own error (the low-pass
      averages with positive weights summing to one, so it cannot enlarge that error);
    * with beta > 0 the cutoff only rises with speed, so ``|y_k - x_k| = (1 - a_k) |y_(k-1) - x_(k-1) + x_(k-1) -
      x_k|`` is bounded by the same recursion run with the still cutoff's ``a`` on ``|x_k - x_(k-1)|``: a per-frame
      bound on the lag (at most max speed x the still time constant), and so on the RMS error against the truth;
    * near rest (the eye LEDs: under 0.6 mm/s, where the lag's second difference is nil) the frame-to-frame jitter
      falls: the low-pass's gain is a / (2 - a) = 0.06 at the frame rate's Nyquist frequency, where the second
      difference of white noise lies (0.07 of it is left); the tracking noise is not white, so at least half is
      asked for.
    """
    from pathlib import Path

    from mcap.reader import make_reader
    from scipy.signal import lfilter

    data = Path(__file__).parent.parent / "data" / "peel_short.mcap"
    truth = {}
    with open(data, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/truth/leds"]):
            msg = json.loads(m.data)
            truth[msg["frame"]] = msg["leds"]
    plain = _replayed(data, tmp_path / "plain.jsonl")
    still = _replayed(data, tmp_path / "still.jsonl", smoothing={"min_cutoff_hz": 5.0, "beta": 0.0})
    smooth = _replayed(data, tmp_path / "smooth.jsonl", smoothing={"min_cutoff_hz": 5.0, "beta": 0.5})
    assert len(plain["t"]) == len(still["t"]) == len(smooth["t"]) == len(truth) == 100
    assert smooth["summary"]["frames"] == 100
    dts = np.diff(plain["t"])
    assert np.ptp(dts) < 1e-9
    a = _alpha(5.0, float(dts[0]))
    names = [n for n in truth[0] if n in plain]
    assert len(names) == 4
    jitter = {}
    for name in names:
        T = np.array([truth[k][name] for k in sorted(truth)])
        p, s, y0 = plain[name], smooth[name], still[name]
        plain_err = np.linalg.norm(p - T, axis=1)

        # beta = 0: the fixed low-pass, exactly; its error is the low-pass's lag on the true path
        lp = lfilter([a], [1.0, a - 1.0], p, axis=0, zi=(1 - a) * p[:1])[0]
        np.testing.assert_allclose(y0, lp, rtol=0, atol=1e-9, err_msg=name)
        lag_T = lfilter([a], [1.0, a - 1.0], T, axis=0, zi=(1 - a) * T[:1])[0] - T
        assert np.all(np.linalg.norm((y0 - T) - lag_T, axis=1) <= plain_err.max() + 1e-12), name

        # beta > 0: smoothing acts (far beyond the plain replay's error) and stays within the still cutoff's bound
        off = np.linalg.norm(s - p, axis=1)
        assert np.sqrt(np.mean(off ** 2)) > 3 * np.sqrt(np.mean(plain_err ** 2)), name
        step = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
        bound = np.zeros(len(p))
        for k in range(1, len(p)):
            bound[k] = (1 - a) * (bound[k - 1] + step[k])
        assert np.all(off <= bound + 1e-12), (name, int(np.argmax(off - bound)))
        rms_bound = np.sqrt(np.mean((bound + plain_err) ** 2))
        assert smooth["summary"]["leds"][name]["rms_inplane_mm"] <= rms_bound, name
        jitter[name] = [np.sqrt(np.mean(np.diff(x - T, n=2, axis=0)[10:] ** 2)) for x in (p, s)]
    for name in ("eye_a", "eye_b"):
        T = np.array([truth[k][name] for k in sorted(truth)])
        assert np.linalg.norm(np.diff(T, axis=0), axis=1).max() / dts[0] < 0.6  # near rest
        assert jitter[name][1] < 0.5 * jitter[name][0], (name, jitter[name])
