"""The vitrector's fluidics: how much gel its port takes in a second, from its gauge, vacuum, cut rate and duty
cycle and the gel at the port. Pure functions; the tissue (``vitreous.py``) draws the tick's volume ``Q dt`` into
the bite, the gel the next cut removes: the gel within the port's reach, or within the sphere about the port that
holds one cycle's flow (:func:`bite_radius_mm`), whichever is larger. Elements are drawn in from outside it and
counted as they enter, so the gel a cut removes is the cycle's flow wherever the gel can follow the suction, whatever
the lattice's spacing and the bite's size (it is less where the gel is held: attached, or plugging the port).

The model (volumes in mm³ = µL, flows mm³/s):

    Q = C[gauge] * (vacuum / 650 mmHg) * D(cut rate, duty cycle) / D_ref * (1 + (liquid_gain - 1) * fluidity)

* ``C[gauge]``: formed gel's flow at 650 mmHg, biased open at 5,000 cuts/min, calibrated on the mean flows that
  Lee & Choi measured through Alcon UltraVit 7,500 cpm probes in biased-open mode ("Experimental assessment of the
  performance of dual pneumatic vitreous cutters according to gauge and cut rate", Korean J Ophthalmol
  37(4):307-313, 2023; egg white standing for formed vitreous). Their abstract gives the Advanced UltraVit probe's
  gain over the UltraVit at each gauge (0.267 mL/min, 18.5 % at 27 G; 0.627 mL/min, 20.8 % at 25 G; 1.000 mL/min,
  20.7 % at 23 G), from which the UltraVit's means follow: 1.44, 3.01 and 4.83 mL/min. Which vacuum and cut rate
  those means stand for the abstract does not say; that they stand for 650 mmHg at 5,000 cpm is this model's
  assumption.
* ``D``: the port's open share of a cycle. Biased open holds it open longer (0.75 at low rates), biased closed
  shorter (0.25), 50/50 half; as the rate approaches the probe's limit the console can no longer hold the bias and
  every mode tends to 50/50 (linearly, reaching it at :data:`CONVERGE_CPM`). This reproduces the trends Abulon
  measured in porcine vitreous (Clin Ophthalmol 9:253-261, 2015; with Buboltz, TVST 5(1):7, 2016): biased open
  highest at low rates and falling with the rate, biased closed lowest and rising, 50/50 between them and nearly
  flat. Their figures are not quoted in the abstracts, so the shares are phenomenological.
* Flow is proportional to vacuum (Poiseuille flow through the lumen; Lee & Choi: flow rises with vacuum at every
  cut rate).
* Liquefied gel flows ``liquid_gain`` times faster than formed gel (Magalhaes et al., Retina 28(2):236-241, 2008:
  vitreous flows well below balanced salt solution through every cutter, flow obstruction by formed gel; the factor
  itself is phenomenological).

The port's radius is taken as 0.3 of the shaft's nominal outer diameter (23, 25, 27 gauge thin-wall: 0.6414, 0.5144,
0.4128 mm, ISO 9626), an estimate: makers do not publish port sizes in a citable form.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from biomech.errors import ModelError

__all__ = ["CONVERGE_CPM", "DUTY_CYCLES", "GAUGES", "VitrectorSettings", "bite_radius_mm", "flow_mm3_per_s",
           "open_share",
           "port_radius_mm", "suction_force_mn"]

GAUGES = (23, 25, 27)
DUTY_CYCLES = ("biased_open", "50_50", "biased_closed")
OUTER_DIAMETER_MM = {23: 0.6414, 25: 0.5144, 27: 0.4128}  # ISO 9626 nominal, thin wall
# Lee & Choi 2023 (see the module docstring): UltraVit mean flows, mL/min -> mm³/s
FORMED_FLOW_MM3_S = {27: 0.267 / 0.185 * 1000 / 60, 25: 0.627 / 0.208 * 1000 / 60, 23: 1.000 / 0.207 * 1000 / 60}
LOW_RATE_SHARE = {"biased_open": 0.75, "50_50": 0.5, "biased_closed": 0.25}
CONVERGE_CPM = 10_000.0
REFERENCE_CPM = 5_000.0
VACUUM_REF_MMHG = 650.0
LIQUID_GAIN = 3.0
MAX_VACUUM_MMHG = 650.0
MAX_CUT_RATE_CPM = 20_000.0
PA_PER_MMHG = 133.322


@dataclass(frozen=True)
class VitrectorSettings:
    """The vitrector's console settings.

    Attributes:
        gauge: 23, 25 or 27. cut_rate_cpm: cuts per minute, [0, 20000] (0: the cutter off; suction only).
        vacuum_mmhg: [0, 650] mmHg. duty_cycle: ``biased_open``, ``50_50`` or ``biased_closed``.
    """

    gauge: int = 25
    cut_rate_cpm: float = 5000.0
    vacuum_mmhg: float = 325.0
    duty_cycle: str = "50_50"

    def __post_init__(self):
        if self.gauge not in GAUGES:
            raise ModelError(f"vitrector gauge = {self.gauge!r}: must be one of {', '.join(map(str, GAUGES))}")
        if self.duty_cycle not in DUTY_CYCLES:
            raise ModelError(f"vitrector duty_cycle = {self.duty_cycle!r}: must be one of "
                             f"{', '.join(map(repr, DUTY_CYCLES))}")
        for name, hi, unit in (("cut_rate_cpm", MAX_CUT_RATE_CPM, "cuts/min"), ("vacuum_mmhg", MAX_VACUUM_MMHG,
                                                                                "mmHg")):
            v = getattr(self, name)
            if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real) or not math.isfinite(v) or \
                    not 0 <= v <= hi:
                raise ModelError(f"vitrector {name} = {v!r}: must be in [0, {hi:g}] {unit}")


def port_radius_mm(gauge: int) -> float:
    """The port's radius, mm (see the module docstring)."""
    return 0.3 * OUTER_DIAMETER_MM[gauge]


def open_share(cut_rate_cpm: float, duty_cycle: str) -> float:
    """The port's open share of a cycle, 0..1 (1: the cutter off, the port open)."""
    if cut_rate_cpm <= 0:
        return 1.0
    low = LOW_RATE_SHARE[duty_cycle]
    return 0.5 + (low - 0.5) * max(0.0, 1.0 - cut_rate_cpm / CONVERGE_CPM)


def flow_mm3_per_s(v: VitrectorSettings, fluidity: float = 0.0) -> float:
    """The flow the port draws, mm³/s, for gel of ``fluidity`` (0 formed .. 1 liquid) at the port. Gel leaves only
    when a cut takes it, so with the cutter off (the port open) the drawn gel plugs the port and pulls instead: no
    gel flows out at zero cut rate (Magalhaes et al. 2008), and the traction grows.

    Raises:
        ModelError: a fluidity outside [0, 1].
    """
    if not 0.0 <= fluidity <= 1.0:
        raise ModelError(f"fluidity = {fluidity!r}: must be in [0, 1]")
    ref = open_share(REFERENCE_CPM, "biased_open")
    base = FORMED_FLOW_MM3_S[v.gauge] * (v.vacuum_mmhg / VACUUM_REF_MMHG) * open_share(v.cut_rate_cpm,
                                                                                        v.duty_cycle) / ref
    return base * (1.0 + (LIQUID_GAIN - 1.0) * fluidity)


def bite_radius_mm(v: VitrectorSettings, fluidity: float = 0.0, interval_s: float = 0.0) -> float:
    """The radius about the port of the gel one removal takes, mm: a sphere holding the flow of one cycle
    (``flow / cut rate``), or of ``interval_s`` where that is longer (a tick that holds several cuts removes once,
    so its bite holds them all); 0 with the cutter off."""
    if v.cut_rate_cpm <= 0:
        return 0.0
    bite = flow_mm3_per_s(v, fluidity) * max(60.0 / v.cut_rate_cpm, interval_s)
    return (3.0 * bite / (4.0 * math.pi)) ** (1.0 / 3.0)


def suction_force_mn(v: VitrectorSettings) -> float:
    """The pull of the vacuum on what blocks the port: vacuum times the port's area, mN (1 Pa = 1e-3 mN/mm²)."""
    return v.vacuum_mmhg * PA_PER_MMHG * 1e-3 * math.pi * port_radius_mm(v.gauge) ** 2
