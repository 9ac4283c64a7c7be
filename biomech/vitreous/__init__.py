"""The vitreous: the gel that fills the eye, as an Enhanced ChainMail lattice on Warp (cpu and cuda), with the
vitrector's suction and cutting, traction on the retina and retinal breaks, and the epiretinal membrane carried by
its cortex.

Build it (:func:`make_vitreous`; or :func:`build_vitreous` / a :class:`Lattice` and :class:`Vitreous`), add it to a
:class:`biomech.World` (after the membrane, then :meth:`Vitreous.couple` it), set the console
(:meth:`Vitreous.set_vitrector` with :class:`VitrectorSettings`) and read :meth:`Vitreous.status` and
:meth:`Vitreous.view`. :func:`vitreous_settings` reads and checks a ``[vitreous]`` table;
:func:`propagate_reference` is the sequential Enhanced ChainMail the kernels are tested against.
"""

from biomech.vitreous.chainmail import RETRIES, ChainMail, Propagation
from biomech.vitreous.model import BLOCK, REGIONS, UNIT_MM, Lattice, Model, State, attached_regions, link_limits
from biomech.vitreous.reference import ReferenceResult, link_violations, propagate_reference
from biomech.vitreous.settings import MAX_ELEMENTS, PVD_STATES, VitreousParams, vitreous_settings
from biomech.vitreous.tissue import build_lattice, build_vitreous
from biomech.vitreous.view import RetinalBreak, VitreousStatus, VitreousView
from biomech.vitreous.vitrector import (
    DUTY_CYCLES,
    GAUGES,
    VitrectorSettings,
    bite_radius_mm,
    flow_mm3_per_s,
    open_share,
    port_radius_mm,
    suction_force_mn,
)
from biomech.vitreous.vitreous import Vitreous, make_vitreous

__all__ = ["BLOCK", "DUTY_CYCLES", "GAUGES", "MAX_ELEMENTS", "PVD_STATES", "REGIONS", "RETRIES", "UNIT_MM",
           "ChainMail", "Lattice", "Model", "Propagation", "ReferenceResult", "RetinalBreak", "State",
           "VitrectorSettings", "Vitreous", "VitreousParams", "VitreousStatus", "VitreousView", "attached_regions",
           "bite_radius_mm", "build_lattice", "build_vitreous", "flow_mm3_per_s", "link_limits", "link_violations",
           "make_vitreous", "open_share", "port_radius_mm", "propagate_reference", "suction_force_mn",
           "vitreous_settings"]
