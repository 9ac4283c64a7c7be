"""biomech: the tissues (one sub-package each: :mod:`biomech.membrane`, :mod:`biomech.vitreous`), the
instruments they share, and the world that steps them. Eye frame, mm, s, kg, mN throughout.

A new tissue follows :class:`Tissue` (its solver :class:`Solver`) and is added to a :class:`World`; it reads the
shared :class:`Instruments` and hands out a typed view of its own.
"""

from biomech.errors import BiomechError, ModelError, StepError
from biomech.instruments import INSTRUMENT_KINDS, SLOTS, Instrument, Instruments
from biomech.membrane import (
    Membrane,
    MembraneParams,
    MembraneSolverParams,
    MembraneStatus,
    MembraneView,
    build_membrane,
    make_membrane,
    membrane_settings,
)
from biomech.vitreous import (
    VitrectorSettings,
    Vitreous,
    VitreousParams,
    VitreousStatus,
    VitreousView,
    make_vitreous,
    vitreous_settings,
)
from biomech.world import Solver, Tissue, World

__all__ = ["INSTRUMENT_KINDS", "SLOTS", "BiomechError", "Instrument", "Instruments", "Membrane", "MembraneParams",
           "MembraneSolverParams", "MembraneStatus", "MembraneView", "ModelError", "Solver", "StepError", "Tissue",
           "VitrectorSettings", "Vitreous", "VitreousParams", "VitreousStatus", "VitreousView", "World",
           "build_membrane", "make_membrane", "make_vitreous", "membrane_settings", "vitreous_settings"]
