"""The epiretinal membrane's material and layout, and the builder that turns them into a :class:`~biomech.model.Model`.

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
from dataclasses import dataclass, fields

import numpy as np

from biomech.mesh import lattice_disc, vessel_adhesion, wrap_on_sphere
from biomech.model import Model, ModelBuilder, ModelError


@dataclass(frozen=True)
class MembraneParams:
    """An epiretinal membrane (see the module docstring for the defaults' origin).

    Attributes:
        radius_mm: the disc's radius along the retina, centred on the posterior pole, mm.
        spacing_mm: edge length of the lattice, mm (0.148 gives about 1,500 nodes at 3 mm).
        offset_mm: the membrane's mid-surface height above the retina, mm.
        stiffness_n_per_m: in-plane stiffness ``E t``, N/m (= mN/mm).
        bend_ratio: bending spring constant over the structural one.
        tear_strain: strain at which a structural spring tears.
        areal_density_kg_per_mm2: mass per area, kg/mm².
        drag_per_mm2: ``D_i`` per area, mN·s/mm per mm².
        adhesion_stiffness_per_mm2: adhesion spring per area, mN/mm per mm².
        adhesion_strength_kpa: force per area at which adhesion lets go, kPa (= mN/mm²), times the adhesion map.
        vessel_factor: how much more strongly the membrane holds over the vessels (1: uniform).
        stiffness_scale: multiplies every spring constant (benchmarks of stiffer tissue).
    """

    radius_mm: float = 3.0
    spacing_mm: float = 0.148
    offset_mm: float = 0.02
    stiffness_n_per_m: float = 20.0
    bend_ratio: float = 0.05
    tear_strain: float = 0.35
    areal_density_kg_per_mm2: float = 1.6e-4
    drag_per_mm2: float = 0.05
    adhesion_stiffness_per_mm2: float = 250.0
    adhesion_strength_kpa: float = 8.0
    vessel_factor: float = 3.0
    stiffness_scale: float = 1.0

    @classmethod
    def from_dict(cls, values: dict) -> MembraneParams:
        """From a configuration table; an unknown key or a non-number is refused, naming it."""
        known = {f.name for f in fields(cls)}
        for key, v in values.items():
            if key not in known:
                raise ModelError(f"[membrane] {key}: unknown key (known: {', '.join(sorted(known))})")
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ModelError(f"[membrane] {key} = {v!r}: expected a finite number")
        return cls(**{k: float(v) for k, v in values.items()})

    def check(self) -> None:
        """Raise :class:`ModelError` naming the first parameter out of range."""
        positive = ("radius_mm", "spacing_mm", "tear_strain", "areal_density_kg_per_mm2", "stiffness_scale")
        nonneg = ("offset_mm", "stiffness_n_per_m", "bend_ratio", "drag_per_mm2", "adhesion_stiffness_per_mm2",
                  "adhesion_strength_kpa")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ModelError(f"membrane {name} = {getattr(self, name)}: must be > 0")
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ModelError(f"membrane {name} = {getattr(self, name)}: must be >= 0")
        if not self.vessel_factor >= 1:
            raise ModelError(f"membrane vessel_factor = {self.vessel_factor}: must be >= 1")
        if self.spacing_mm >= self.radius_mm:
            raise ModelError(f"membrane spacing_mm = {self.spacing_mm}: must be below radius_mm = {self.radius_mm}")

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
