"""A scripted surgery on a small membrane, as plain numbers (numpy only, so that the previous commit's code can run
the very same script: see ``test_regression.py``).

300 ticks of 1 ms: forceps close on the membrane at the pole, lift and drag it while turning, jerk 1.5 mm (it
tears), open and leave; a vitrector aspirates beside it while the light pipe presses through the membrane into the
retina (shaft contact, tip contact) and the tool leaves the eye.
"""

from __future__ import annotations

import numpy as np

R = 12.0
TISSUE = {"radius_mm": 1.2, "spacing_mm": 0.15}  # about 230 nodes
SOLVER = {"suction_force_mn": 0.6, "suction_radius_mm": 0.8}  # a pull that is not a float32, to check its rounding
TICKS = 300
DT = 1e-3
CHECKPOINTS = (49, 99, 149, 159, 199, 249, 299)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _pole(height: float) -> np.ndarray:
    return np.array([0.0, 0.0, -(R - height)])


def instruments(k: int) -> dict:
    """Tick ``k``'s instruments: trocar -> keyword arguments of an ``Instrument`` (None: not in the eye)."""
    out: dict = {"tool": None, "light": None}
    if k < 160:
        jaw = 1.0 if k < 5 else 0.0
        s = max(k - 5, 0)
        tip = _pole(0.15) + np.array([-0.003 * s, 0.001 * s, 0.002 * s])
        if k >= 150:
            tip = tip + np.array([0.0, 0.0, 1.5])
        axis = _unit([0.25 * np.sin(0.02 * k), 0.1, -1.0])
        out["tool"] = dict(kind="forceps", tip_mm=tip, axis=axis, radius_mm=0.32, length_mm=20.0, jaw_opening=jaw,
                           jaw_length_mm=1.2)
    elif k < 165:
        out["tool"] = dict(kind="forceps", tip_mm=_pole(2.0), axis=np.array([0.0, 0.0, -1.0]), radius_mm=0.32,
                           length_mm=20.0, jaw_opening=1.0, jaw_length_mm=1.2)
    elif k < 260:
        out["tool"] = dict(kind="vitrector", tip_mm=_pole(0.3) + np.array([0.45, 0.2, 0.0]),
                           axis=_unit([-0.2, 0.0, -1.0]), radius_mm=0.3, length_mm=20.0, port_offset_mm=0.3,
                           suction=0.7)
    depth = min(0.02 * max(k - 170, 0), 0.9)  # from 0.5 mm above the membrane to 0.4 mm into the retina
    light_tip = _pole(0.5 - depth) + np.array([-0.5, -0.3, 0.0])
    light_tip = light_tip * ((R - 0.5 + depth) / np.linalg.norm(light_tip))
    out["light"] = dict(kind="light_pipe", tip_mm=light_tip, axis=_unit(light_tip), radius_mm=0.3, length_mm=20.0)
    return out
