"""The line over the slit-lamp window's views says when the laser is in standby (H), where the pedal fires the
aiming beam only, before the pacing's own line; a ready laser adds nothing."""

from __future__ import annotations

import dataclasses

import numpy as np

from mechanical.slitlamp import SlitLampSettings
from ocusim.stages.render import _with_overlay
from ocusim.stages.slitlamp_view import SlitLampDraw


def test_standby_is_said_over_the_view_and_ready_is_not():
    draw = SlitLampDraw(64, 48, None, 256, 12.0, np.zeros(3))
    ready = SlitLampSettings()
    assert ready.laser_ready and draw.band(ready) == ""
    standby = dataclasses.replace(ready, laser_ready=False)
    assert draw.band(standby).startswith("laser STANDBY (H: ready)")
    draw.overlay = "behind real time: view at 15 Hz"
    assert draw.band(ready) == "behind real time: view at 15 Hz"
    assert draw.band(standby) == ("laser STANDBY (H: ready): the pedal fires the aiming beam only   "
                                  "behind real time: view at 15 Hz")
    # and the band is drawn: the top rows of each view change, the rest stays
    views = {eye: np.full((48, 64, 3), 120, np.uint8) for eye in ("left", "right")}
    shown = _with_overlay(views, draw.band(standby))
    for eye in views:
        assert np.any(shown[eye][:12] != views[eye][:12]) and np.array_equal(shown[eye][30:], views[eye][30:])
