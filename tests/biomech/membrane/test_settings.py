"""The ``[membrane]`` table: every key refused in one line naming the source and the key for a wrong type, NaN or
a value outside its physical range; good tables give the tissue and solver they describe."""

from __future__ import annotations

import dataclasses
import math

import pytest

from biomech import BiomechError, MembraneParams, MembraneSolverParams, ModelError, membrane_settings

# key -> (a value of the wrong type, a value out of its physical range), chosen by hand from the documented ranges
BAD = {
    "radius_mm": ("3", 0.0),  # a membrane of no size
    "spacing_mm": ([0.1], 0.001),  # 1 µm: tens of millions of nodes
    "offset_mm": (True, 2.0),  # 2 mm above the retina is no longer on it
    "stiffness_n_per_m": ("stiff", -5.0),
    "bend_ratio": (None, 1.5),
    "tear_strain": ("x", 0.0),  # tears at rest
    "areal_density_kg_per_mm2": ("1e-4", -1e-4),
    "drag_per_mm2": ({}, -0.1),
    "adhesion_stiffness_per_mm2": ("k", -1.0),
    "adhesion_strength_kpa": ("8 kPa", -8.0),
    "vessel_factor": ("3", 0.5),  # weaker over the vessels is not what the factor means
    "stiffness_scale": ("x10", 0.0),
    "integrator": (4, "rk4"),
    "substeps": (2.5, -1),
    "cg_iterations": ("2", 0),
    "cg_tolerance": ("1e-3", 1.0),
    "grasp_radius_mm": ("0.25", 0.0),
    "jaw_closed_below": ("half", 1.5),
    "suction_force_mn": ("0.5", -0.5),
    "suction_radius_mm": ("0.6", 0.0),
    "retina_stiffness_mn_per_mm": ("50", -50.0),
    "tearing": (1, None),
    "use_graph": ("yes", None),
}


def test_the_table_covers_every_key():
    keys = {f.name for cls in (MembraneParams, MembraneSolverParams) for f in dataclasses.fields(cls)}
    assert set(BAD) == keys


CASES = [(key, value, "expected") for key, (value, _) in BAD.items()]
CASES += [(key, value, "") for key, (_, value) in BAD.items() if value is not None]
CASES += [(key, math.nan, "finite") for key, (wrong, _) in BAD.items()
          if key not in ("integrator", "substeps", "cg_iterations", "tearing", "use_graph")]


@pytest.mark.parametrize("key, value, why", CASES)
def test_bad_value_refused_in_one_line_naming_source_and_key(key, value, why):
    with pytest.raises(ModelError) as e:
        membrane_settings({key: value}, "config.toml")
    message = str(e.value)
    assert message.startswith(f"config.toml: [membrane] {key} = {value!r}: ")
    assert why in message and "\n" not in message
    assert isinstance(e.value, BiomechError) and isinstance(e.value, ValueError)


def test_unknown_key_and_non_table_refused():
    with pytest.raises(ModelError, match=r"^config.toml: \[membrane\] bogus: unknown key"):
        membrane_settings({"bogus": 1}, "config.toml")
    with pytest.raises(ModelError, match=r"^config.toml: \[membrane\]: expected a table"):
        membrane_settings([1, 2], "config.toml")


def test_keys_of_another_reader_are_passed_over():
    tissue, solver = membrane_settings({"hold_missing_s": 0.1, "tear_strain": 0.5}, "config.toml",
                                       ignore=("hold_missing_s",))
    assert tissue.tear_strain == 0.5 and solver == MembraneSolverParams()


def test_spacing_must_be_below_the_radius():
    with pytest.raises(ModelError, match=r"^config.toml: \[membrane\] spacing_mm = 0.9: must be below radius_mm"):
        membrane_settings({"radius_mm": 0.5, "spacing_mm": 0.9}, "config.toml")


def test_good_table_gives_its_values():
    tissue, solver = membrane_settings({"stiffness_n_per_m": 40, "radius_mm": 2.5, "integrator": "euler",
                                        "substeps": 8, "tearing": False}, "config.toml")
    assert tissue == MembraneParams(stiffness_n_per_m=40.0, radius_mm=2.5)
    assert isinstance(tissue.stiffness_n_per_m, float)
    assert solver == MembraneSolverParams(integrator="euler", substeps=8, tearing=False)
    assert solver.steps == 8


def test_values_built_in_code_are_checked_too():
    with pytest.raises(ModelError, match=r"\[membrane\] stiffness_n_per_m = -5"):
        MembraneParams(stiffness_n_per_m=-5)
    with pytest.raises(ModelError, match=r"\[membrane\] integrator = 'rk4'"):
        MembraneSolverParams(integrator="rk4")
