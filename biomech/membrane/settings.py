"""The membrane's ``[membrane]`` table: the tissue (:class:`~biomech.membrane.tissue.MembraneParams`) and how it is
stepped and driven (:class:`MembraneSolverParams`), read and range-checked by one function, :func:`membrane_settings`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from dataclasses import dataclass

from biomech.errors import ModelError
from biomech.membrane.tissue import MembraneParams
from mechanical.settings import check, load, setting

__all__ = ["INTEGRATORS", "MembraneSolverParams", "membrane_settings"]

INTEGRATORS = ("implicit", "euler")


@dataclass(frozen=True)
class MembraneSolverParams:
    """How the membrane is stepped and how the instruments act on it: the solver keys of ``[membrane]``.

    Attributes:
        integrator: ``implicit`` (implicit Euler + CG, unconditionally stable) or ``euler`` (semi-implicit Euler).
        substeps: solver steps per tick; 0 for the default (5 for euler, stable to about 1.5x the default stiffness
            in 1 ms steps; 1 for implicit); [0, 1000].
        cg_iterations, cg_tolerance: the implicit solver's CG limits (see ``SolverImplicit``); [1, 1000] and [0, 1).
            Two iterations by default: that is what fits the CPU's budget for 1,500 nodes (0.5 ms a simulated ms),
            and against a converged solve over a 600 ms peel it gave the same tears, one more node detached,
            positions within 6 µm and a peak forceps force 1.4 % high (symplectic Euler with 5 substeps: 2.3 %
            high, 0.6 mm off). Raise it where accuracy matters more than time (the tests that check forces use 40).
        grasp_radius_mm: nodes this close to the closing jaws are held, mm; (0, 2] (forceps jaws are 0.1-1.5 mm).
        jaw_closed_below: jaw opening (0 closed .. 1 open) below which the forceps hold; [0, 1].
        suction_force_mn: the vitrector's pull at its port at full suction, mN; [0, 100].
        suction_radius_mm: how far the suction reaches, mm; (0, 5] (a port is 0.3-0.6 mm wide).
        retina_stiffness_mn_per_mm: how hard the retina pushes back on an instrument tip pressed into it, mN/mm;
            [0, 1e5].
        tearing: whether springs tear.
        use_graph: replay each tick as a captured graph (CUDA graphs; Warp's APIC graphs on the CPU), which removes
            Python's launch overhead (about 4-20 µs a kernel). The CG's stopping test runs on the device, so a graph
            stops at ``cg_tolerance`` as a direct launch does.
    """

    integrator: str = setting("implicit", choices=INTEGRATORS)
    substeps: int = setting(0, lo=0, hi=1000)
    cg_iterations: int = setting(2, lo=1, hi=1000)
    cg_tolerance: float = setting(1e-3, lo=0.0, hi=1.0, hi_open=True)
    grasp_radius_mm: float = setting(0.25, lo=0.0, lo_open=True, hi=2.0, unit="mm")
    jaw_closed_below: float = setting(0.3, lo=0.0, hi=1.0)
    suction_force_mn: float = setting(0.5, lo=0.0, hi=100.0, unit="mN")
    suction_radius_mm: float = setting(0.6, lo=0.0, lo_open=True, hi=5.0, unit="mm")
    retina_stiffness_mn_per_mm: float = setting(50.0, lo=0.0, hi=1e5, unit="mN/mm")
    tearing: bool = setting(True)
    use_graph: bool = setting(True)

    def __post_init__(self):
        check(self, "MembraneSolverParams", "membrane", error=ModelError)

    @property
    def steps(self) -> int:
        """Substeps per tick."""
        return self.substeps or (5 if self.integrator == "euler" else 1)


def membrane_settings(table: dict, source: str, ignore: Collection[str] = ()) -> tuple[MembraneParams,
                                                                                  MembraneSolverParams]:
    """The tissue and solver settings of a ``[membrane]`` table, every key checked.

    Args:
        table: the parsed ``[membrane]`` table (every key optional; defaults for the rest).
        source: the file (or ``command line``) it came from, for the messages.
        ignore: keys another reader owns (the loop's stage keys), passed over here.

    Returns:
        ``(tissue, solver)`` settings.

    Raises:
        ModelError: not a table, an unknown key, a wrong type, NaN or a value out of range, one line:
            ``source: [membrane] key = value: why``.
    """
    if not isinstance(table, dict):
        raise ModelError(f"{source}: [membrane]: expected a table, got {table!r}")
    tissue_keys = {f.name for f in dataclasses.fields(MembraneParams)}
    solver_keys = {f.name for f in dataclasses.fields(MembraneSolverParams)}
    ignore = set(ignore)
    for key in table:
        if key not in tissue_keys | solver_keys | ignore:
            known = ", ".join(sorted(tissue_keys | solver_keys | ignore))
            raise ModelError(f"{source}: [membrane] {key}: unknown key (known: {known})")
    tissue = MembraneParams.from_dict({k: v for k, v in table.items() if k in tissue_keys}, source)
    solver = load(MembraneSolverParams, {k: v for k, v in table.items() if k in solver_keys}, source, "membrane",
                  error=ModelError)
    return tissue, solver
