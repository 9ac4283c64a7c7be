"""Heat from one laser exposure in the fundus and the Arrhenius damage it does: the kernels of the burn model.

Geometry (axisymmetric about the beam, micrometres, seconds): ``z`` is the height above the apical face of the
retinal pigment epithelium (RPE), positive towards the vitreous; the RPE fills ``[-rpe, 0]``, the choroid the
``choroid`` below it, the neural retina (transparent at 532 nm) ``[0, retina]`` above. Light arriving through the
ocular media (transmission ``media_transmission``) is absorbed by the melanin of the RPE and the choroid
(Beer-Lambert, coefficients scaled by the local pigmentation). The tissue conducts heat as water does (Birngruber,
Hillenkamp & Gabel 1985, *Health Physics* 48:781; Sramek et al. 2009, *J Biomed Opt* 14:034007, both use water's
properties), in an unbounded medium (the exposure is short against the eye's size) at body temperature; choroidal
perfusion is left out (negligible under a second: Birngruber 1985).

Method: the temperature rise is the superposition of the heat kernel over the source, which separates into a
lateral and an axial factor. For a source that is on from 0 to ``tau``::

    dT(r, z, t) = P_abs / (rho c) * integral over s in [max(0, t - tau), t] of L(r, s) Z(z, s) ds

with ``L`` the beam's radial profile (normalised to 1 over the plane) spread by the 2-D heat kernel after a time
``s``, computed by its Hankel transform (``F(k) exp(-kappa k^2 s)``: exact for the top-hat spot, its geometric
defocus blur disc and a Gaussian edge), and ``Z`` the absorbed depth profile (normalised per unit length) spread by
the 1-D kernel, exact cell by cell (erf). The cumulative integral over ``s`` is taken once on a fixed logarithmic
grid, so each exposure costs a few small array operations (no time stepping): ``dT`` at any time is a difference of
two interpolations. The damage is the Arrhenius integral ``Omega = integral A exp(-Ea / (R T)) dt`` with the RPE's
parameters of Sramek et al. 2009 (Ea = 340 kJ/mol; A = 1.6e55 1/s) unless the model is given other kinetics
(:class:`Arrhenius`), evaluated on a time grid that is dense near the end of the exposure, where nearly all of it
accrues; coagulation is ``Omega >= 1``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from biomech.errors import ModelError

__all__ = ["ARRHENIUS_A_PER_S", "ARRHENIUS_EA_J_PER_MOL", "BODY_C", "GAS_R", "HEIGHTS_UM", "Arrhenius", "Beam",
           "Exposure", "ThermalModel", "ThermalResult", "TissueOptics"]

GAS_R = 8.314462618  # J/(mol K)
ARRHENIUS_EA_J_PER_MOL = 340e3  # RPE damage, Sramek et al. 2009 (fitted to 1-200 ms thresholds at 532 nm)
ARRHENIUS_A_PER_S = 1.6e55  # the same fit's frequency factor
BODY_C = 37.0
KAPPA_UM2_PER_S = 0.6 / 4.18e6 * 1e12  # water: k 0.6 W/(m K), rho c 4.18e6 J/(m^3 K) -> 1.435e5 um^2/s
RHO_C_J_PER_UM3_K = 4.18e6 * 1e-18
# Heights (um above the RPE's apical face) where the damage is evaluated: the RPE's middle, the photoreceptors'
# outer and inner segments, the outer nuclear layer, the outer plexiform and inner nuclear layers, the inner
# plexiform, ganglion cell and nerve fibre layers of a 250 um retina.
HEIGHTS_UM = np.array([-5.0, 0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 65.0, 80.0, 100.0, 115.0, 130.0, 150.0, 170.0, 185.0,
                       215.0, 250.0])


@dataclass(frozen=True)
class TissueOptics:
    """How 532 nm light reaches and heats the fundus.

    Attributes:
        media_transmission: the share of the laser's power that reaches the retina (cornea, lens, vitreous and the
            contact lens's surfaces). The one constant fitted to clinical practice (see ``biomech.laser.burns``).
        rpe_um, rpe_mu_per_um: the RPE's thickness and absorption coefficient at average pigmentation (about
            1200/cm: Gabel, Birngruber & Hillenkamp 1978, as used by Birngruber et al. 1985).
        choroid_um, choroid_mu_per_um: the choroid's thickness and absorption coefficient (melanin and blood).
    """

    media_transmission: float = 0.1775
    rpe_um: float = 10.0
    rpe_mu_per_um: float = 0.12
    choroid_um: float = 250.0
    choroid_mu_per_um: float = 0.02


@dataclass(frozen=True)
class Arrhenius:
    """The damage kinetics: ``Omega = integral A exp(-Ea / (R T)) dt``, coagulated where ``Omega >= 1``.

    Attributes:
        ea_j_per_mol: the activation energy, J/mol (default: the RPE's, Sramek et al. 2009).
        a_per_s: the frequency factor, 1/s (the same fit's).
    """

    ea_j_per_mol: float = ARRHENIUS_EA_J_PER_MOL
    a_per_s: float = ARRHENIUS_A_PER_S

    def threshold_c(self, duration_s: float) -> float:
        """The temperature (C) held for ``duration_s`` seconds that makes ``Omega = 1``:
        ``Ea / (R ln(A duration)) - 273.15``.

        Raises:
            ModelError: a duration that is not finite and positive, or so short that no temperature does it
                (``A duration <= 1``).
        """
        if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0
                and self.a_per_s * duration_s > 1.0):
            raise ModelError(f"laser damage kinetics: duration_s = {duration_s!r}: must be finite and > 1 / A "
                             f"({1.0 / self.a_per_s:.3g} s)")
        return self.ea_j_per_mol / (GAS_R * math.log(self.a_per_s * duration_s)) - 273.15


@dataclass(frozen=True)
class Beam:
    """The beam's spot on the fundus: a top-hat of ``diameter_um`` (the focused spot) spread by a geometric blur disc
    of ``blur_um`` (a defocused cone: twice the defocus times the cone's half-angle's tangent), with a Gaussian edge
    ``edge_um`` (the delivery optics' own blur)."""

    diameter_um: float
    blur_um: float = 0.0
    edge_um: float = 5.0

    @property
    def effective_diameter_um(self) -> float:
        """The spot's diameter on the fundus, um: twice the root of twice its second radial moment (the top-hat's
        diameter for a focused spot), so it grows with the blur."""
        a, b = self.diameter_um / 2, self.blur_um / 2
        return 2.0 * math.sqrt(a * a + b * b + self.edge_um**2 / 2)


@dataclass(frozen=True)
class Exposure:
    """One exposure: ``power_mw`` at the cornea, ``duration_ms``, the :class:`Beam`, and ``pigment`` (the local
    melanin relative to the average fundus, which scales both absorption coefficients)."""

    power_mw: float
    duration_ms: float
    beam: Beam
    pigment: float = 1.0


@dataclass
class ThermalResult:
    """What an exposure did, on the grid ``radii_um`` (R,) x ``HEIGHTS_UM`` (Z,).

    Attributes:
        omega: (R, Z) the Arrhenius damage integral (coagulated where >= 1).
        peak_rise_k: the largest temperature rise in the RPE (at the beam's centre), K.
        rise_k: (R, Z) the largest temperature rise at each point, K.
        absorbed_mw: the power absorbed in the RPE and the choroid, mW.
    """

    radii_um: np.ndarray
    heights_um: np.ndarray
    omega: np.ndarray
    peak_rise_k: float
    rise_k: np.ndarray
    absorbed_mw: float


@dataclass
class ThermalModel:
    """The burn model's thermal part, bound to the tissue (:class:`TissueOptics`) and its damage kinetics
    (:class:`Arrhenius`, the RPE's by default); :meth:`solve` one exposure.

    Built once (the axial kernels on the fixed time grid are precomputed, and each duration's time weights when it
    is first fired); each :meth:`solve` takes about 0.8 ms of one CPU core (this project's shared 2-core machine).
    """

    optics: TissueOptics = field(default_factory=TissueOptics)
    radial_points: int = 32
    time_points: int = 60
    kinetics: Arrhenius = field(default_factory=Arrhenius)

    def __post_init__(self):
        from scipy.special import erf

        for name, v in (("ea_j_per_mol", self.kinetics.ea_j_per_mol), ("a_per_s", self.kinetics.a_per_s)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ModelError(f"laser damage kinetics: {name} = {v!r}: must be a finite number > 0")
        self._ea_over_r = self.kinetics.ea_j_per_mol / GAS_R
        self._log_a = math.log(self.kinetics.a_per_s)
        o = self.optics
        # Absorbing cells: the RPE in 1 um cells, the choroid in 5 um cells (edges, um).
        rpe = np.linspace(-o.rpe_um, 0.0, int(round(o.rpe_um)) + 1)
        cho = np.linspace(-o.rpe_um - o.choroid_um, -o.rpe_um, int(round(o.choroid_um / 5.0)) + 1)
        self._edges = np.concatenate([cho[:-1], rpe])
        self._rpe_cells = self._edges[:-1] > -o.rpe_um - 1e-9
        # The fixed grid of s (time since emission): 0, then logarithmic from 1 us to 10 s (the trapezoid in sqrt(s)
        # is exact for the kernel's 1/sqrt(s) at the source, so the first step may be long).
        self._s = np.concatenate([[0.0], np.logspace(-6, 1.0, 112)])
        # The lateral table: the share of a unit disc's heat within reach of a point at rho (radii) when the heat is
        # spread by a Gaussian of sigma (radii) per axis: P(|N(rho, sigma^2 I)| <= 1), a non-central chi-square.
        self._rho, self._sigma, self._disc = _disc_table()
        sig = np.sqrt(2.0 * KAPPA_UM2_PER_S * self._s[1:])  # the 1-D kernel's standard deviation, um
        lo, hi = self._edges[:-1], self._edges[1:]
        zz = HEIGHTS_UM[:, None, None]
        phi = 0.5 * (erf((zz - lo[None, :, None]) / (math.sqrt(2) * sig)) -
                     erf((zz - hi[None, :, None]) / (math.sqrt(2) * sig)))
        # _kz[z, cell, s]: a cell's heat (1 in all, uniform over it) per um at height z after s (s = 0: in the cell).
        inside = ((HEIGHTS_UM[:, None] >= lo[None]) & (HEIGHTS_UM[:, None] < hi[None])).astype(float)
        kz = np.concatenate([inside[:, :, None], phi], axis=2) / (hi - lo)[None, :, None]
        self._kz = np.ascontiguousarray(kz.transpose(1, 0, 2))  # (cell, z, s)
        self._log_sigma = np.log(self._sigma)
        self._disc_flat = np.ascontiguousarray(self._disc).ravel()
        self._time_kernels: dict[float, _TimeKernel] = {}

    def _lateral(self, rho: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """The disc table at (rho (R,), sigma (S,)): (R, S), bilinear; past the table's widest spread, the point
        source's limit ``exp(-rho^2 / (2 sigma^2)) / (2 sigma^2)``."""
        # (np.minimum/np.maximum for np.clip: the same values, without its wrappers' cost at this size.)
        P, Q = len(self._rho), len(self._sigma)
        i = np.minimum(np.maximum(np.searchsorted(self._rho, rho, side="right") - 1, 0), P - 2)
        r0 = self._rho[i]
        fi = np.minimum(np.maximum((rho - r0) / (self._rho[i + 1] - r0), 0.0), 1.0)[:, None]
        ls = np.log(np.minimum(np.maximum(sigma, self._sigma[0]), self._sigma[-1]))
        lg = self._log_sigma
        j = np.minimum(np.maximum(np.searchsorted(lg, ls, side="right") - 1, 0), Q - 2)
        fj = ((ls - lg[j]) / (lg[j + 1] - lg[j]))[None, :]
        # The four corners of each (rho, sigma) cell, taken from the flat table, and the same bilinear weights
        # (first along rho, then sigma).
        flat = i[:, None] * Q + j[None, :]
        D = self._disc_flat
        top_j = D.take(flat) * (1 - fi) + D.take(flat + Q) * fi
        top_j1 = D.take(flat + 1) * (1 - fi) + D.take(flat + Q + 1) * fi
        out = top_j * (1 - fj) + top_j1 * fj
        far = sigma > self._sigma[-1]
        if far.any():
            sg = sigma[far][None, :]
            out[:, far] = np.exp(-rho[:, None] ** 2 / (2 * sg**2)) / (2 * sg**2)
        return out

    def absorption(self, pigment: float) -> tuple[np.ndarray, float]:
        """The share of the power reaching the retina absorbed in each cell (C,) at ``pigment``, and its sum."""
        o = self.optics
        lo, hi = self._edges[:-1], self._edges[1:]
        mu = np.where(self._rpe_cells, o.rpe_mu_per_um, o.choroid_mu_per_um) * pigment
        # Optical depth from the RPE's apical face (z = 0) down to each cell's top and bottom.
        depth_hi = np.where(self._rpe_cells, -hi * o.rpe_mu_per_um * pigment,
                            o.rpe_um * o.rpe_mu_per_um * pigment + (-o.rpe_um - hi) * o.choroid_mu_per_um * pigment)
        w = np.exp(-depth_hi) * (1.0 - np.exp(-mu * (hi - lo)))
        return w, float(w.sum())

    def solve(self, exposure: Exposure) -> ThermalResult:
        """The temperature rise and damage of ``exposure`` (see the module docstring).

        Raises:
            ModelError: a value that is not finite and positive (power, duration, diameter, pigment) or a negative
                blur or edge.
        """
        e, b = exposure, exposure.beam
        for name, v in (("power_mw", e.power_mw), ("duration_ms", e.duration_ms), ("diameter_um", b.diameter_um),
                        ("pigment", e.pigment)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ModelError(f"laser exposure: {name} = {v!r}: must be a finite number > 0")
        for name, v in (("blur_um", b.blur_um), ("edge_um", b.edge_um)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ModelError(f"laser exposure: {name} = {v!r}: must be a finite number >= 0")
        tau = e.duration_ms * 1e-3
        if tau > self._s[-1] / 3.0:
            raise ModelError(f"laser exposure: duration_ms = {e.duration_ms:g}: at most {self._s[-1] / 3e-3:g} ms")
        a0, rb = b.diameter_um / 2, b.blur_um / 2
        edge = max(b.edge_um / math.sqrt(2.0), 1e-2)  # per axis
        k = self._time_kernel(tau)
        # Radii: out past the beam by the distance heat spreads over the whole exposure and cooling.
        r_max = a0 + rb + 3.0 * edge + 2.5 * math.sqrt(KAPPA_UM2_PER_S * k.t_end)
        n_s = k.n_s
        r = np.linspace(0.0, r_max, self.radial_points)
        # L[r, s]: the beam's heat per um^2 after s: the disc a0 spread by its edge, its blur disc (as a Gaussian
        # of the same second moment) and the heat kernel (2 kappa s per axis).
        sigma = np.sqrt(edge**2 + rb**2 / 4.0 + 2.0 * KAPPA_UM2_PER_S * self._s[:n_s])
        L = self._lateral(r / a0, sigma / a0) / (math.pi * a0 * a0)  # (R, S)
        w, absorbed = self.absorption(e.pigment)
        nz = len(HEIGHTS_UM)
        Z = ((w / max(absorbed, 1e-300)) @ self._kz.reshape(len(w), -1)).reshape(nz, -1)[:, :n_s].T  # (S, Z) per um
        p_abs_w = e.power_mw * 1e-3 * self.optics.media_transmission * absorbed
        # dT[t] = sum_j Vu[t, j] L[:, j] Z[j, :] (see _TimeKernel), one (T, S) @ (S, R) product a height: each
        # small enough that OpenBLAS keeps it on this thread (its threads, on a loaded 2-core machine, cost several
        # times the work). Laid out (Z, T, R) until the end.
        rise = k.Vu @ (Z.T[:, :, None] * L.T[None, :, :])
        rise *= p_abs_w / RHO_C_J_PER_UM3_K
        # The Arrhenius rate A exp(-Ea / (R T)), in place, and its trapezoid over t as one weighted sum.
        rate = rise + (BODY_C + 273.15)
        np.divide(-self._ea_over_r, rate, out=rate)
        rate += self._log_a
        np.exp(rate, out=rate)
        omega = np.ascontiguousarray((k.trapezoid @ rate).T)  # (R, Z)
        peak = np.ascontiguousarray(rise.max(axis=1).T)
        return ThermalResult(r, HEIGHTS_UM.copy(), omega, float(peak[0, 0]), peak,
                             e.power_mw * self.optics.media_transmission * absorbed)

    def _time_kernel(self, tau: float) -> _TimeKernel:
        """The time weights of an exposure of ``tau`` (s): built once a duration (a laser has a few), at most
        :data:`_TIME_KERNELS_KEPT` kept."""
        k = self._time_kernels.get(tau)
        if k is None:
            if len(self._time_kernels) >= _TIME_KERNELS_KEPT:
                self._time_kernels.clear()
            k = self._time_kernels[tau] = _TimeKernel.build(self._s, tau, self.time_points)
        return k


_TIME_KERNELS_KEPT = 64


@dataclass(frozen=True)
class _TimeKernel:
    """What an exposure's rise and damage need of its duration ``tau`` alone.

    ``dT(t) = P / (rho c) [C(t) - C(t - tau)]``, ``C`` the cumulative integral of ``L Z`` over ``s`` by the trapezoid
    rule in ``u = sqrt(s)`` (``ds = 2 u du``: exact for the kernel's 1/sqrt(s) at the source), linearly interpolated
    at ``t``. As weights on the grid's nodes that is one contraction: ``dT[t] = sum_j Vu[t, j] L[:, j] Z[j, :]``.

    Attributes:
        t_end: the end of the cooling looked at, s. n_s: the s grid's nodes used (up to just past ``t_end``).
        t: (T,) the time nodes, s. Vu: (T, n_s) the weights. trapezoid: (T,) the trapezoid's weights over ``t``.
    """

    t_end: float
    n_s: int
    t: np.ndarray
    Vu: np.ndarray
    trapezoid: np.ndarray

    @staticmethod
    def build(s: np.ndarray, tau: float, time_points: int) -> _TimeKernel:
        t_end = tau + max(2.0 * tau, 0.02)
        n_s = min(int(np.searchsorted(s, t_end, side="right")) + 1, len(s))  # up to just past t_end
        s_grid = s[:n_s]
        u = np.sqrt(s_grid)
        du = np.diff(u)
        t = _time_nodes(tau, t_end, time_points)
        W = _cumulative_weights(s_grid, t) - _cumulative_weights(s_grid, np.maximum(t - tau, 0.0))  # (T, S - 1)
        V = np.zeros((len(t), n_s))
        V[:, :-1] += W * du
        V[:, 1:] += W * du
        dt = np.diff(t)
        trap = np.zeros(len(t))
        trap[:-1] += dt / 2
        trap[1:] += dt / 2
        return _TimeKernel(t_end, n_s, t, V * u, trap)


@functools.lru_cache(maxsize=1)
def _disc_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lateral table (built once a process, about half a second): rho (P,), sigma (Q,), share (P, Q)."""
    from scipy.special import chndtr

    rho = np.concatenate([np.linspace(0.0, 3.0, 121), np.geomspace(3.05, 400.0, 160)])
    sigma = np.geomspace(1e-3, 60.0, 181)
    rr, ss = np.meshgrid(rho, sigma, indexing="ij")
    return rho, sigma, chndtr((1.0 / ss) ** 2, 2.0, (rr / ss) ** 2)


def _time_nodes(tau: float, t_end: float, n: int) -> np.ndarray:
    """Times (n,) from 0 to ``t_end``: two thirds in the exposure, crowded towards its end (where the tissue is
    hottest), the rest in the cooling after it, crowded towards its start."""
    n_on = max(int(n * 2 / 3), 8)
    u = np.linspace(0.0, 1.0, n_on)
    on = tau * (1.0 - (1.0 - u) ** 3)
    v = np.linspace(0.0, 1.0, n - n_on + 1)[1:]
    off = tau + (t_end - tau) * v**3
    return np.concatenate([on, off])


def _cumulative_weights(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Weights (N, S - 1) on the trapezoid's increments between the nodes ``s`` that give the cumulative integral
    at times ``t`` (N,), linearly interpolated: 1 for the whole intervals before ``t``, the fraction of its own."""
    i = np.clip(np.searchsorted(s, t, side="right") - 1, 0, len(s) - 2)
    f = (t - s[i]) / (s[i + 1] - s[i])
    k = np.arange(len(s) - 1)[None, :]
    return (k < i[:, None]).astype(float) + (k == i[:, None]) * f[:, None]
