"""Bad input: every ``[vitreous]`` key refused in one line naming the source and the key (wrong type, out of range,
NaN), lattice sizes <= 0 or beyond memory, NaN or negative link limits, a minimum above a maximum, a vacuum or cut
rate out of range: each before any array is made or kernel runs."""

from __future__ import annotations

import dataclasses
import math

import pytest

from biomech import BiomechError, ModelError
from biomech.vitreous import Lattice, VitrectorSettings, VitreousParams, make_vitreous, vitreous_settings


def _cases():
    for f in dataclasses.fields(VitreousParams):
        default = f.default
        wrong = "yes" if isinstance(default, bool) else (5 if isinstance(default, str) else "lots")
        yield f.name, wrong, "expected"
        rng = f.metadata["range"]
        if rng.choices is not None:
            if isinstance(default, str):
                yield f.name, "nonsense", "must be one of"
            continue
        if rng.lo is not None:
            yield f.name, (rng.lo - 1 if isinstance(default, int) else rng.lo - 1.0), "out of range"
        if rng.hi is not None:
            yield f.name, (rng.hi + 1 if isinstance(default, int) else rng.hi * 2.0 + 1.0), "out of range"
        if isinstance(default, float):
            yield f.name, math.nan, "finite"


@pytest.mark.parametrize("key, value, why", list(_cases()))
def test_every_key_refused_in_one_line_naming_source_and_key(key, value, why):
    with pytest.raises(ModelError) as e:
        vitreous_settings({key: value}, "c.toml")
    msg = str(e.value)
    assert msg.startswith(f"c.toml: [vitreous] {key} = ") and why in msg and "\n" not in msg
    assert isinstance(e.value, BiomechError)


def test_unknown_key_and_contradicting_keys():
    with pytest.raises(ModelError, match=r"c.toml: \[vitreous\] stiffness: unknown key"):
        vitreous_settings({"stiffness": 1.0}, "c.toml")
    with pytest.raises(ModelError, match=r"c.toml: \[vitreous\] base_from_deg = 80.0: must be below base_to_deg"):
        vitreous_settings({"base_from_deg": 80.0}, "c.toml")


@pytest.mark.parametrize("n, why", [(0, "must be > 0"), (-3, "must be > 0"), (257, "beyond memory"),
                                    (10**6, "beyond memory")])
def test_lattice_sizes_out_of_range(n, why):
    with pytest.raises(ModelError, match="lattice") as e:
        Lattice.box(n, 0.5)
    assert why in str(e.value)
    with pytest.raises(ModelError, match=r"c.toml: \[vitreous\] lattice = "):
        vitreous_settings({"lattice": n}, "c.toml")


@pytest.mark.parametrize("field, value, why", [
    ("min_ratio", math.nan, "is NaN"), ("max_ratio", math.nan, "is NaN"), ("shear_ratio", math.nan, "is NaN"),
    ("shear_ratio", -0.1, "is negative"), ("min_ratio", -0.2, "is negative"),
    ("min_ratio", 1.3, "is above max_ratio"),  # above its maximum (1.2)
    ("max_ratio", 0.9, "is above max_ratio"),  # a maximum below its minimum (0.95)
    ("modulus_pa", -2.0, "must be > 0"), ("fluidity", 1.5, "must be in [0, 1]")])
def test_bad_link_limits_refused_naming_the_element(field, value, why):
    lat = Lattice.box(5, 0.5, min_ratio=0.95 if field == "max_ratio" else 0.8, max_ratio=1.2)
    getattr(lat, field)[7] = value
    with pytest.raises(ModelError) as e:
        lat.finalize("cpu")
    assert f"element 7: {field if why != 'is above max_ratio' else 'min_ratio'}" in str(e.value)
    assert why in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("kwargs, name", [({"vacuum_mmhg": 700.0}, "vacuum_mmhg"), ({"vacuum_mmhg": -1.0},
                                          "vacuum_mmhg"), ({"vacuum_mmhg": math.nan}, "vacuum_mmhg"),
                                          ({"cut_rate_cpm": 25000.0}, "cut_rate_cpm"), ({"cut_rate_cpm": -5.0},
                                          "cut_rate_cpm"), ({"gauge": 24}, "gauge"),
                                          ({"duty_cycle": "open"}, "duty_cycle")])
def test_vitrector_settings_out_of_range(kwargs, name):
    with pytest.raises(ModelError, match=f"vitrector {name} = ") as e:
        VitrectorSettings(**kwargs)
    assert "\n" not in str(e.value)


def test_bad_settings_are_refused_before_anything_is_built(monkeypatch):
    """The check comes first: building a lattice is never reached with a bad value."""
    import biomech.vitreous.vitreous as V

    def no_build(*a, **k):
        raise AssertionError("built a lattice from bad settings")

    monkeypatch.setattr(V, "build_vitreous", no_build)
    with pytest.raises(ModelError, match="lattice"):
        make_vitreous(12.0, VitreousParams(lattice=0))
    with pytest.raises(ModelError, match="limit_stress_pa"):
        make_vitreous(12.0, VitreousParams(limit_stress_pa=math.nan))
