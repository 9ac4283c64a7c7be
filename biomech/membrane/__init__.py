"""The epiretinal membrane: a mass-spring sheet over the posterior pole, peeled, torn and pushed by the instruments.

Build it (:func:`make_membrane`; or :func:`build_membrane` from :class:`MembraneParams`, or a :class:`ModelBuilder`,
then :class:`Membrane` with :class:`MembraneSolverParams`), add it to a :class:`biomech.World`, and read its
:meth:`Membrane.view` (a :class:`MembraneView`) and :meth:`Membrane.status` (a :class:`MembraneStatus`).
:func:`membrane_settings` reads and checks a ``[membrane]`` table.
"""

from biomech.membrane.contact import tip_retina_force_mn
from biomech.membrane.membrane import Membrane, energy, make_membrane
from biomech.membrane.model import SPRING_BENDING, SPRING_STRUCTURAL, Control, Model, ModelBuilder, State
from biomech.membrane.settings import INTEGRATORS, MembraneSolverParams, membrane_settings
from biomech.membrane.solver import SOLVERS, SolverEuler, SolverImplicit, make_solver
from biomech.membrane.tearing import Tearing
from biomech.membrane.tissue import MembraneParams, build_membrane, node_areas, spacing_for_nodes
from biomech.membrane.view import MembraneStatus, MembraneView

__all__ = ["INTEGRATORS", "SOLVERS", "SPRING_BENDING", "SPRING_STRUCTURAL", "Control", "Membrane", "MembraneParams",
           "MembraneSolverParams", "MembraneStatus", "MembraneView", "Model", "ModelBuilder", "SolverEuler",
           "SolverImplicit", "State", "Tearing", "build_membrane", "energy", "make_membrane", "make_solver",
           "membrane_settings", "node_areas", "spacing_for_nodes", "tip_retina_force_mn"]
