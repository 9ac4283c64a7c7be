"""The epiretinal membrane's material and layout over the posterior pole, and the builder that makes its Model.

Units: mm, s, kg, mN. Material constants are given per area so that a finer mesh is the same tissue: each node
takes a third of the area of its triangles for its mass, drag and adhesion, and a triangular lattice of springs of
constant ``k`` has an in-plane stiffness ``E t = 2 k / sqrt(3)`` (Poisson's ratio 1/3), so ``k = sqrt(3)/2 E t``.

The defaults are phenomenological, as the seed's were: ``E t`` = 20 N/m (a 20 µm membrane of about 1 MPa) and an
adhesion strength of 8 kPa give peel forces of a few mN, which is what is measured in membrane peeling; the areal
mass (1.6e-4 kg/mm²) stands for the membrane and the vitreous dragged with it, heavy enough that a step of 1/5 ms is
stable for the explicit integrator at the default stiffness, while the drag keeps the membrane's motion overdamped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from biomech.errors import ModelError
from biomech.membrane.mesh import lattice_disc, vessel_adhesion, wrap_on_sphere
from biomech.membrane.model import Model, ModelBuilder
from mechanical.settings import check, load, setting

__all__ = ["MembraneParams", "build_membrane", "node_areas", "spacing_for_nodes"]


@dataclass(frozen=True)
class MembraneParams:
    """An epiretinal membrane (see the module docstring for the defaults' origin): the tissue keys of ``[membrane]``.

    Each field's range (:func:`mechanical.settings.setting`) is what is physical for a membrane peeled at the
    posterior pole, with room for the benchmarks' stiffer and finer meshes; a value outside it is refused naming the
    key.

    Attributes:
        radius_mm: the disc's radius along the retina, centred on the posterior pole, mm; (0, 10]: membranes cover
            the macula and the arcades (2-6 mm); past 10 mm the disc would reach the equator of a 12 mm eye.
        spacing_mm: edge length of the lattice, mm (0.148 gives about 1,500 nodes at 3 mm); [0.005, 1]: from about
            1.4 million nodes at 3 mm down to a handful.
        offset_mm: the membrane's mid-surface height above the retina, mm; [0, 0.5] (membranes are 5-50 µm thick).
        stiffness_n_per_m: in-plane stiffness ``E t``, N/m (= mN/mm); [0, 1000]: E up to 20 MPa at 50 µm (measured
            membranes: 0.1-10 MPa).
        bend_ratio: bending spring constant over the structural one; [0, 1].
        tear_strain: strain at which a structural spring tears; (0, 10] (membranes tear at 10-100 %).
        areal_density_kg_per_mm2: mass per area, kg/mm²; (0, 0.01] (it stands for the membrane and the vitreous it
            drags, see the module docstring).
        drag_per_mm2: ``D_i`` per area, mN·s/mm per mm²; [0, 10].
        adhesion_stiffness_per_mm2: adhesion spring per area, mN/mm per mm²; [0, 1e5].
        adhesion_strength_kpa: force per area at which adhesion lets go, kPa (= mN/mm²), times the adhesion map;
            [0, 1000] (peeling measures a few kPa; 0: no adhesion limit).
        vessel_factor: how much more strongly the membrane holds over the vessels (1: uniform); [1, 100].
        stiffness_scale: multiplies every spring constant (benchmarks of stiffer tissue); (0, 1e4].
    """

    radius_mm: float = setting(3.0, lo=0.0, lo_open=True, hi=10.0, unit="mm")
    spacing_mm: float = setting(0.148, lo=0.005, hi=1.0, unit="mm")
    offset_mm: float = setting(0.02, lo=0.0, hi=0.5, unit="mm")
    stiffness_n_per_m: float = setting(20.0, lo=0.0, hi=1000.0, unit="N/m")
    bend_ratio: float = setting(0.05, lo=0.0, hi=1.0)
    tear_strain: float = setting(0.35, lo=0.0, lo_open=True, hi=10.0)
    areal_density_kg_per_mm2: float = setting(1.6e-4, lo=0.0, lo_open=True, hi=0.01, unit="kg/mm²")
    drag_per_mm2: float = setting(0.05, lo=0.0, hi=10.0, unit="mN·s/mm per mm²")
    adhesion_stiffness_per_mm2: float = setting(250.0, lo=0.0, hi=1e5, unit="mN/mm per mm²")
    adhesion_strength_kpa: float = setting(8.0, lo=0.0, hi=1000.0, unit="kPa")
    vessel_factor: float = setting(3.0, lo=1.0, hi=100.0)
    stiffness_scale: float = setting(1.0, lo=0.0, lo_open=True, hi=1e4)

    def __post_init__(self):
        check(self, "MembraneParams", "membrane", error=ModelError)

    @classmethod
    def from_dict(cls, values: dict, source: str = "config") -> MembraneParams:
        """From the tissue keys of a ``[membrane]`` table (see :func:`biomech.membrane.membrane_settings` for the whole
        table).

        Raises:
            ModelError: an unknown key, a wrong type or a value out of range: ``source: [membrane] key = value: why``.
        """
        params = load(cls, values, source, "membrane", error=ModelError)
        params.check(source)
        return params

    def check(self, source: str = "MembraneParams") -> None:
        """Raise :class:`ModelError` naming the first parameter out of range, or a spacing not below the radius."""
        check(self, source, "membrane", error=ModelError)
        if self.spacing_mm >= self.radius_mm:
            raise ModelError(f"{source}: [membrane] spacing_mm = {self.spacing_mm}: must be below radius_mm = "
                             f"{self.radius_mm}")

    @property
    def spring_constant(self) -> float:
        """Structural spring constant ``k = sqrt(3)/2 E t`` times the scale, mN/mm."""
        return math.sqrt(3) / 2 * self.stiffness_n_per_m * self.stiffness_scale


def spacing_for_nodes(nodes: int, radius_mm: float = 3.0) -> float:
    """The lattice spacing (mm) that gives about ``nodes`` nodes on a disc of ``radius_mm``."""
    return math.sqrt(math.pi * radius_mm**2 * 2 / (math.sqrt(3) * nodes))


def node_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N,) mm²: a third of the area of each node's triangles."""
    a = 0.5 * np.linalg.norm(np.cross(points[triangles[:, 1]] - points[triangles[:, 0]],
                                      points[triangles[:, 2]] - points[triangles[:, 0]]), axis=1)
    out = np.zeros(len(points))
    for c in range(3):
        np.add.at(out, triangles[:, c], a / 3)
    return out


def build_membrane(eye_radius_mm: float, params: MembraneParams = MembraneParams(),
                   device: str = "cpu") -> tuple[Model, np.ndarray]:
    """The membrane on the retina of an eye of ``eye_radius_mm``, finalized on ``device``.

    Returns:
        The model (eye frame, mm; the retina is its wall at ``eye_radius_mm - offset_mm``) and the nodes' polar-map
        coordinates ``uv`` (N, 2), mm.

    Raises:
        ModelError: a parameter out of range, or a mesh that does not check.
    """
    params.check()
    if not eye_radius_mm > params.radius_mm:
        raise ModelError(f"eye radius {eye_radius_mm} mm: must exceed the membrane radius {params.radius_mm} mm")
    uv, tris = lattice_disc(params.radius_mm, params.spacing_mm)
    surface = eye_radius_mm - params.offset_mm
    points = wrap_on_sphere(uv, surface)
    area = node_areas(points, tris)
    strength = params.adhesion_strength_kpa * area * vessel_adhesion(uv, params.vessel_factor)
    b = ModelBuilder(wall_radius_mm=surface)
    k = params.spring_constant
    b.add_membrane(points, tris, mass_kg=params.areal_density_kg_per_mm2 * area, damping=params.drag_per_mm2 * area,
                   stiffness=k, bend_stiffness=params.bend_ratio * k, tear_strain=params.tear_strain,
                   adhesion_stiffness=params.adhesion_stiffness_per_mm2 * area,
                   adhesion_break_mn=np.where(strength > 0, strength, np.inf))
    return b.finalize(device), uv
