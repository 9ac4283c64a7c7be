"""The laser's burns (issue 14): the thermal model of one exposure (absorption by the fundus's pigment, heat
diffusion, the Arrhenius damage integral: :mod:`biomech.laser.thermal`) and the burn it leaves (grade, diameter,
whiteness over time, the texels it paints, the beam of a slit-lamp laser or an endolaser, patterns:
:mod:`biomech.laser.burns`). Eye-frame geometry (where a beam lands) is the caller's: this package works on the
fundus around one spot, in micrometres and seconds.
"""

from biomech.laser.burns import (
    CONE_HALF_ANGLE_RAD,
    ENDO_FIBRE_UM,
    ENDO_NA,
    GRADE_HEIGHTS_UM,
    GRADES,
    LENS_SPOT_MAGNIFICATION,
    PIGMENT_REFERENCE_GREEN,
    WHITE_RGB,
    WHITENING_S,
    Burn,
    BurnPatch,
    advance_whiteness,
    advance_whitening,
    burn,
    endolaser_beam,
    paint,
    pattern_offsets_mm,
    pigment_from_rgb,
    slit_lamp_beam,
    whiteness,
    whitening,
)
from biomech.laser.thermal import (
    ARRHENIUS_A_PER_S,
    ARRHENIUS_EA_J_PER_MOL,
    HEIGHTS_UM,
    Arrhenius,
    Beam,
    Exposure,
    ThermalModel,
    ThermalResult,
    TissueOptics,
)

__all__ = ["ARRHENIUS_A_PER_S", "ARRHENIUS_EA_J_PER_MOL", "CONE_HALF_ANGLE_RAD", "ENDO_FIBRE_UM", "ENDO_NA",
           "GRADES", "GRADE_HEIGHTS_UM", "HEIGHTS_UM", "LENS_SPOT_MAGNIFICATION", "PIGMENT_REFERENCE_GREEN",
           "WHITENING_S", "WHITE_RGB", "Arrhenius", "Beam", "Burn", "BurnPatch", "Exposure", "ThermalModel",
           "ThermalResult", "TissueOptics", "advance_whiteness", "advance_whitening", "burn", "endolaser_beam", "paint",
           "pattern_offsets_mm", "pigment_from_rgb", "slit_lamp_beam", "whiteness", "whitening"]
