"""The round trip: calibrate the virtual rig, register it from a sweep, then track with the new models."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.registration import RegistrationError, models_in_rig_frame, read_sweep, register
from calibration.synthetic import record_sweep
from mechanical.rig import CameraSpec
from tracking.replay import replay

DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, rig):
    path, rest = record_sweep(rig, tmp_path_factory.mktemp("sweep") / "sweep.mcap", seed=3)
    return read_sweep(path, len(rig.cameras)), rest


def test_calibrate_register_track_reaches_tracking_targets(tmp_path, rig, cal_03, sweep):
    import mrcal

    frames, rest = sweep
    reg = register(cal_03.models, frames, rig, rest_frames=rest)
    assert abs(reg.radius_mm - rig.eye_radius_mm) < 0.02 and reg.rms_mm < 0.005
    models = models_in_rig_frame(cal_03.models, reg.rt_rig_ref)
    for c, m in enumerate(models):
        e = mrcal.invert_rt(m.rt_cam_ref())[3:] - mrcal.invert_rt(rig.cameras[c].model.rt_cam_ref())[3:]
        assert np.linalg.norm(e) < 0.1, e
    new = rig.with_cameras([CameraSpec(c.name, c.model_path, m) for c, m in zip(rig.cameras, models, strict=True)])
    result = replay(DATA / "peel_short.mcap", None, rig_path=new.save(tmp_path))
    assert result.truth["all_tracked_share"] == 1.0
    for led, s in result.truth["leds"].items():
        assert s["rms_inplane_mm"] < 0.02 and s["rms_depth_mm"] < 0.06, (led, s)


def test_registration_refuses_a_sweep_without_the_eye(rig, cal_03):
    with pytest.raises(RegistrationError, match="triangulated LED positions"):
        register(cal_03.models, [[np.zeros((0, 4))] * 3] * 100, rig)
