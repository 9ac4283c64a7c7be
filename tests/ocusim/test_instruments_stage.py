"""ocusim.stages.instruments.TissueDrive: the instruments as the tissues take them, from the rig's own files, and a
world that refuses one named with the tissue and the tick."""

from __future__ import annotations

import numpy as np
import pytest

from ocusim.errors import StageError
from ocusim.loop import Tick
from ocusim.stages.instruments import TissueDrive
from ocusim.state import VACUUM_MAX_MMHG, InstrumentPose, SimState


def _pose(trocar, instrument, kind, tip=(0.0, 1.0, -8.0)):
    return InstrumentPose(trocar, instrument, kind, np.array(tip), np.array([0.0, 0.0, -1.0]), 4.0, 0.0)


def test_each_kind_takes_the_rig_s_dimensions_and_its_own_controls(rig):
    """The forceps' jaw is the control's, every other instrument's open (1); only the vitrector has suction, the
    vacuum over 650 mmHg; the shaft, jaw and port come from rig.toml."""
    sim = SimState()
    sim.controls.set(0.0, "test", jaw=0.25, vacuum_mmhg=325.0)
    drive = TissueDrive(rig, "membrane")
    assert drive.instrument(None, sim) is None
    forceps = drive.instrument(_pose("tool", "forceps", "forceps"), sim)
    vitrector = drive.instrument(_pose("tool", "vitrector", "vitrector"), sim)
    light = drive.instrument(_pose("light", "light_pipe", "light_pipe"), sim)
    assert (forceps.jaw_opening, forceps.suction, forceps.jaw_length_mm) == (0.25, 0.0, 1.2)
    assert (vitrector.jaw_opening, vitrector.suction, vitrector.port_offset_mm) == (1.0, 325.0 / VACUUM_MAX_MMHG, 0.3)
    assert (light.jaw_opening, light.suction) == (1.0, 0.0)
    for inst, name in ((forceps, "forceps"), (vitrector, "vitrector"), (light, "light_pipe")):
        spec = rig.instruments[name]
        assert (inst.kind, inst.radius_mm, inst.length_mm) == (spec.kind, spec.radius_mm, spec.length_mm)
    np.testing.assert_array_equal(forceps.tip_mm, [0.0, 1.0, -8.0])


def test_a_pose_the_world_refuses_stops_the_run_naming_the_tissue_and_the_tick(rig):
    from biomech import World

    sim = SimState()
    sim.instruments.poses["tool"] = _pose("tool", "forceps", "forceps", tip=(np.nan, 0.0, -8.0))
    with pytest.raises(StageError, match=r"^vitreous at tick 7 \(t = 0\.007 s\): tool: pose is not finite"):
        TissueDrive(rig, "vitreous").step(World("cpu"), Tick(7, 0.007, 7, 1e-3), sim)
