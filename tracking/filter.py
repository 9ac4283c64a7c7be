"""Optional smoothing of tracked positions: the One-Euro filter (Casiez, Roussel and Vogel, CHI 2012).

A first-order low-pass whose cutoff rises with speed: ``fc = min_cutoff_hz + beta * |dx/dt|`` (speed in mm/s), so a
still hand is smoothed hard and a moving one followed closely. It adds latency: a low-pass of cutoff fc lags a
steady motion by its time constant ``1 / (2 pi fc)``. :meth:`OneEuro.lag_s` gives that lag for a speed; ``ocusim bench
tracking`` measures it on a ramp. Filtering is off unless asked for.
"""

from __future__ import annotations

import math

import numpy as np


class OneEuro:
    """One-Euro filter of a vector signal (positions in mm, time in s).

    Args:
        min_cutoff_hz: cutoff when still, Hz.
        beta: how fast the cutoff rises with speed, Hz per mm/s.
        d_cutoff_hz: cutoff of the speed estimate, Hz.
    """

    def __init__(self, min_cutoff_hz: float = 5.0, beta: float = 0.5, d_cutoff_hz: float = 5.0):
        finite = all(math.isfinite(v) for v in (min_cutoff_hz, beta, d_cutoff_hz))  # a NaN passes every comparison
        if not finite or min_cutoff_hz <= 0 or beta < 0 or d_cutoff_hz <= 0:
            raise ValueError(f"OneEuro: min_cutoff_hz {min_cutoff_hz} and d_cutoff_hz {d_cutoff_hz} must be > 0, "
                             f"beta {beta} >= 0, all finite")
        self.min_cutoff_hz, self.beta, self.d_cutoff_hz = min_cutoff_hz, beta, d_cutoff_hz
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t: float | None = None

    @staticmethod
    def _alpha(cutoff_hz: float, dt: float) -> float:
        tau = 1.0 / (2 * math.pi * cutoff_hz)
        return 1.0 / (1.0 + tau / dt)

    def lag_s(self, speed_mm_s: float) -> float:
        """The steady-state lag (s) behind a motion at ``speed_mm_s``: the low-pass time constant at that speed."""
        return 1.0 / (2 * math.pi * (self.min_cutoff_hz + self.beta * abs(speed_mm_s)))

    def reset(self) -> None:
        """Forget the history (after the signal was lost)."""
        self._x = self._dx = self._t = None

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        """Filter sample ``x`` (any shape) taken at ``t`` seconds; times must increase."""
        x = np.asarray(x, dtype=float)
        if self._x is None:
            self._x, self._dx, self._t = x.copy(), np.zeros_like(x), t
            return x.copy()
        dt = t - self._t
        if dt <= 0:
            raise ValueError(f"OneEuro: time went from {self._t} to {t} s; it must increase")
        dx = (x - self._x) / dt
        a_d = self._alpha(self.d_cutoff_hz, dt)
        self._dx = self._dx + a_d * (dx - self._dx)
        cutoff = self.min_cutoff_hz + self.beta * float(np.linalg.norm(self._dx))
        a = self._alpha(cutoff, dt)
        self._x = self._x + a * (x - self._x)
        self._t = t
        return self._x.copy()
