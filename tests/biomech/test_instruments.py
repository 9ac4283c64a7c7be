"""The shared instruments: what each trocar's instrument puts in the device arrays every tissue reads."""

from __future__ import annotations

import numpy as np
import pytest

from biomech import SLOTS, Instrument, Instruments, StepError
from mechanical.rig import TROCARS


def unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def test_slots_are_the_rigs_trocars():
    assert sorted(SLOTS) == sorted(TROCARS)


def test_shafts_tips_and_ports_in_the_eye_frame():
    ins = Instruments("cpu")
    ins.jaw_clearance_mm = 0.25
    tip_f, axis_f = np.array([0.5, -0.2, -11.0]), unit([0.1, 0.2, -1.0])
    tip_v, axis_v = np.array([-0.7, 0.3, -10.5]), unit([-0.3, 0.0, -1.0])
    forceps = Instrument("forceps", tip_f, axis_f, radius_mm=0.32, length_mm=20.0, jaw_opening=0.0, jaw_length_mm=0.1)
    vitrector = Instrument("vitrector", tip_v, axis_v, radius_mm=0.3, length_mm=18.0, port_offset_mm=0.3,
                           suction=1.7)
    ins.set({"tool": forceps, "light": vitrector})
    t, v = ins.slot("tool"), ins.slot("light")
    a, b, r = ins.shaft_a.numpy(), ins.shaft_b.numpy(), ins.shaft_radius.numpy()
    # the forceps' capsule starts behind its jaws: the larger of the jaw length (0.1) and the clearance (0.25)
    np.testing.assert_allclose(a[t], tip_f - 0.25 * axis_f, rtol=1e-6)
    np.testing.assert_allclose(b[t], tip_f - 20.0 * axis_f, rtol=1e-6)
    np.testing.assert_allclose(a[v], tip_v, rtol=1e-6)
    np.testing.assert_allclose(b[v], tip_v - 18.0 * axis_v, rtol=1e-6)
    np.testing.assert_allclose(r[[t, v]], [0.32, 0.3], rtol=1e-6)
    np.testing.assert_allclose(ins.tip.numpy()[[t, v]], [tip_f, tip_v], rtol=1e-6)
    np.testing.assert_allclose(ins.port.numpy()[v], tip_v - 0.3 * axis_v, rtol=1e-6)
    np.testing.assert_array_equal(ins.suction.numpy()[[t, v]], [0.0, 1.0])  # suction clipped to 0..1
    assert ins.host == {"tool": forceps, "light": vitrector}


def test_a_trocar_without_instrument_has_no_shaft_and_no_suction():
    ins = Instruments("cpu")
    vitrector = Instrument("vitrector", np.array([0.0, 0.0, -11.0]), np.array([0.0, 0.0, -1.0]), 0.3, 20.0,
                           suction=0.5)
    ins.set({"tool": vitrector})
    ins.set({"light": None})
    assert np.all(ins.shaft_radius.numpy() == 0) and np.all(ins.suction.numpy() == 0)
    assert ins.host == {"tool": None, "light": None}


@pytest.mark.parametrize("instruments, match", [
    ({"third": None}, "trocar 'third': not one of"),
    ({"tool": Instrument("scissors", np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.3, 20.0)}, "tool: kind 'scissors'"),
    ({"light": Instrument("light_pipe", np.zeros(3), np.array([0.0, 0.0, 2.0]), 0.3, 20.0)}, "light: axis"),
    ({"light": Instrument("light_pipe", np.zeros(3), np.array([0.0, 0.0, 1.0]), np.inf, 20.0)},
     "light: pose is not finite"),
])
def test_bad_instruments_refused_naming_the_trocar(instruments, match):
    with pytest.raises(StepError, match=match) as e:
        Instruments("cpu").set(instruments)
    assert isinstance(e.value, ValueError)
