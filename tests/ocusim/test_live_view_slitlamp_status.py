"""The slit-lamp window shows the laser console's line along the bottom of both views: READY/STANDBY, the power,
the exposure, the spot, the pattern, the view of the three-mirror lens the aiming beam goes through and the
magnification, as a trainee reads them off a real photocoagulator's panel before pressing the pedal. Before it, the
window showed none of these (the band over the view was empty while the laser was ready).

The drawing is the real one (``SlitLampDraw`` on llvmpipe, a small view), the window a stand-in that keeps what it
was handed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mechanical.slitlamp import SlitLampSettings, laser_beam
from mechanical.three_mirror import MIRRORS, EyeFront, LensGeometry
from ocusim.events import EventLog
from ocusim.laser_exercise import sphere_point
from ocusim.laser_script import SCRIPT_LASER, aim
from ocusim.stages.slitlamp_view import SlitLampDraw, SlitLampSnapshot, laser_status, view_label, with_status
from ocusim.state import Controls, InstrumentPoses

W, H = 320, 240


class _Window:
    """Keeps the views it is shown."""

    failure = None

    def __init__(self):
        self.shown: list[dict] = []

    def show(self, views):
        self.shown.append(views)
        return True

    def close(self):
        pass


def _base() -> SlitLampSettings:
    return SlitLampSettings(**SCRIPT_LASER, slit_width_mm=6.0, slit_height_mm=12.0, lamp=0.9, magnification=8.0)


def test_the_status_line_says_what_the_console_would():
    s = _base()
    line = laser_status(s, "central")
    assert line == "READY  300 mW  150 ms  200 um  aim: central lens  x8"
    standby = dataclasses.replace(s, laser_ready=False, fire=True)
    assert laser_status(standby, "mirror_1").startswith("STANDBY aim only  300 mW")
    assert "aim: 73 deg mirror" in laser_status(standby, "mirror_1")
    pattern = dataclasses.replace(s, pattern_rows=3, pattern_cols=3, laser_duration_ms=20.0, fire=True)
    assert laser_status(pattern, None) == "READY FIRE  300 mW  20 ms  200 um  3x3  aim: off the lens  x8"
    assert [view_label(m.name) for m in MIRRORS] == ["73 deg mirror", "67 deg mirror", "59 deg mirror"]
    variator = dataclasses.replace(s, stereo_reduced=True)  # the stereo variator on: said at the end
    assert laser_status(variator, "mirror_1") == "READY  300 mW  150 ms  200 um  aim: 73 deg mirror  x8  stereo 4.5 deg"
    assert line.isascii()  # the window's Hershey font draws no micro or degree sign


def test_a_long_status_line_is_shrunk_to_fit_not_cut():
    views = {"left": np.zeros((120, 320, 3), np.uint8)}
    line = "STANDBY aim only  2000 mW  3000 ms  1000 um  5x5  aim: off the lens  x32"
    shown = with_status(views, line, False)["left"]
    lit = np.nonzero(shown.max(axis=(0, 2)) > 60)[0]
    assert len(lit) > 100 and lit.max() < 320 - 2  # the text ends inside the view
    assert np.array_equal(shown[:90], views["left"][:90])  # only the bottom band is written


@pytest.fixture(scope="module")
def draw(rig):
    d = SlitLampDraw(W, H, None, 512, rig.eye_radius_mm, rig.eye_center_mm)
    d.open(None)
    d.window = _Window()
    yield d
    d.close()


def _frame(draw, settings):
    sim = SlitLampSnapshot(controls=Controls(), instruments=InstrumentPoses(t=0.0, T_rig_eye=np.eye(4),
                                                                            eye_tracked=True, poses={}),
                           events=EventLog(), settings=settings)
    draw.run(type("Tick", (), {"t": 0.0})(), sim)
    return sim.views, draw.window.shown[-1]


def _text_px(img: np.ndarray, green: bool) -> int:
    """Pixels of the status colour in the bottom band."""
    band = img[-24:].astype(int)
    r, g, b = band[..., 0], band[..., 1], band[..., 2]
    if green:
        return int(np.count_nonzero((g > 150) & (g > r + 60) & (g > b + 60)))
    return int(np.count_nonzero((r > 150) & (g > 100) & (r > b + 60)))


def test_the_window_shows_the_laser_and_the_mirror_the_aiming_beam_goes_through(draw, rig):
    r, c = rig.eye_radius_mm, np.asarray(rig.eye_center_mm, float)
    geometry = LensGeometry(EyeFront.for_radius(r), c)
    s = aim(geometry, _base(), sphere_point(60.0, 180.0, r, c))
    assert s is not None
    tr = geometry.trace(*(lambda b: (b.origin_mm, b.direction))(laser_beam(s)))  # the eye at rest: rig = eye
    assert tr.view.startswith("mirror_") and tr.retina_mm is not None
    inclination = next(m.inclination_deg for m in MIRRORS if m.name == tr.view)
    raw, shown = _frame(draw, s)
    assert s.stereo_reduced  # aimed through a mirror: the variator on, and said
    assert draw.status == f"READY  300 mW  150 ms  200 um  aim: {inclination:g} deg mirror  x8  stereo 4.5 deg"
    for eye in ("left", "right"):
        assert _text_px(shown[eye], green=True) > 40, eye  # the line is drawn, in the ready green
        assert _text_px(raw[eye], green=True) == 0  # the recorded view itself is untouched
        assert np.array_equal(shown[eye][:H - 30], raw[eye][:H - 30])  # the field above the band is as drawn
    # in standby the line turns amber and says so (the band over the view says it too)
    raw, shown = _frame(draw, dataclasses.replace(s, laser_ready=False))
    assert draw.status.startswith("STANDBY  300 mW")
    for eye in ("left", "right"):
        assert _text_px(shown[eye], green=False) > 40 and _text_px(shown[eye], green=True) == 0
    # through the central lens at the posterior pole
    _frame(draw, _base())
    assert "aim: central lens" in draw.status
