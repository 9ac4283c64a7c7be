"""The solve against the known truth of the synthetic set, and its refusals of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.boards import Detection, DetectionSet
from calibration.report import camera_position_covariance, parameter_covariance
from calibration.solve import CalibrationError, ConvergenceError, calibrate, check_inputs


def _truth_in_cam0(rig):
    import mrcal

    rt0 = rig.cameras[0].model.rt_cam_ref()
    return [mrcal.invert_rt(mrcal.compose_rt(c.model.rt_cam_ref(), mrcal.invert_rt(rt0)))[3:] for c in rig.cameras]


def _errors(cal, rig):
    import mrcal

    pos_t = _truth_in_cam0(rig)
    V = parameter_covariance(cal.optimization_inputs, cal.observed_pixel_uncertainty_px)
    out = []
    for c, m in enumerate(cal.models):
        a, b = m.intrinsics()[1], rig.cameras[c].model.intrinsics()[1]
        i0 = mrcal.state_index_intrinsics(c, **cal.optimization_inputs)
        sd = np.sqrt(np.diag(V)[i0:i0 + 4])
        P = camera_position_covariance(cal.optimization_inputs, V, c)
        e_pos = mrcal.invert_rt(m.rt_cam_ref())[3:] - pos_t[c]
        out.append((a[:4] - b[:4], sd, b[:2], e_pos, P))
    return out


def test_synthetic_03px_truth_within_mrcal_uncertainty(cal_03, rig):
    """0.3 px noise, 40 views: focal within 0.1 %, and every error inside 3 sigma of the solve's own uncertainty."""
    assert abs(cal_03.observed_pixel_uncertainty_px - 0.3) < 0.02
    errors = _errors(cal_03, rig)
    assert len(errors) == len(rig.cameras) == 3
    for c, (e_core, sd, f, e_pos, P) in enumerate(errors):
        assert np.all(np.abs(e_core[:2] / f) < 1e-3), e_core
        assert np.all(np.abs(e_core) < 3 * sd), (e_core, sd)
        if c == 0:
            # the reference: its position is the frame's origin, fixed, so neither error nor uncertainty
            assert not P.any() and np.linalg.norm(e_pos) < 1e-9, (e_pos, P)
            continue
        assert np.all(np.linalg.eigvalsh(P) > 0), (c, P)  # every other camera's position is uncertain
        z2 = e_pos @ np.linalg.solve(P, e_pos)
        assert z2 < 14.2, (c, e_pos, np.sqrt(np.diag(P)))  # chi-square, 3 dof, p = 0.997


def test_synthetic_fine_noise_meets_every_target(cal_fine, rig):
    """At our detector's noise on rendered boards (0.025 px): focal within 0.1 %, principal point within 0.5 px,
    positions within 0.05 mm. (At 0.3 px the principal point's own sigma is about 3 px: see the test above.)"""
    for e_core, _sd, f, e_pos, _P in _errors(cal_fine, rig):
        assert np.all(np.abs(e_core[:2] / f) < 1e-3)
        assert np.all(np.abs(e_core[2:]) < 0.5), e_core
        assert np.linalg.norm(e_pos) < 0.05, e_pos


def test_view_partly_out_of_image_is_skipped_not_fatal(rig):
    from calibration.synthetic import make_synthetic_set

    s = make_synthetic_set(rig, 20, seed=5, all_cameras=False, max_offset_mm=(9.0, 9.0, 15.0))
    d = s.detections(0.1)
    skipped = d.skipped()
    assert skipped and all(x.reason == "board not found" for x in skipped)
    cal = calibrate(d)
    assert {r.path for r in cal.rejected if r.stage == "detection"} == {x.path for x in skipped}


def test_too_few_views_mixed_sizes_unknown_lensmodel_refused_before_solve(synthetic):
    d = synthetic.detections(0.3)
    with pytest.raises(CalibrationError, match="lens model LENSMODEL_FISHEYE9"):
        check_inputs(d, "LENSMODEL_FISHEYE9")
    few = DetectionSet(d.board, [x for x in d.detections if x.frame < 3])
    with pytest.raises(CalibrationError, match=r"camera 0: 3 usable views of 3 images; .* at least 6"):
        calibrate(few)
    mixed = DetectionSet(d.board, list(d.detections))
    first = mixed.detections[0]
    mixed.detections[0] = Detection(first.path, first.camera, first.frame, (640, 480), first.observations)
    with pytest.raises(CalibrationError, match=r"camera 0: images of different sizes: cam0/frame000.png is 640x480"):
        calibrate(mixed)


def test_rms_above_the_limit_says_so_with_residuals_and_the_calibration(synthetic):
    """A solve that converged to an RMS above the limit is not said to have failed to converge; the error holds the
    calibration (for its report) and the residuals."""
    from calibration.solve import ResidualLimitError

    with pytest.raises(ResidualLimitError, match=r"camera \d RMS 0\.4\d px exceeds the limit of 0.1 px") as e:
        calibrate(synthetic.detections(0.3, seed=2), max_rms_px=0.1)
    assert isinstance(e.value, ConvergenceError) and "converge" not in str(e.value)
    assert set(e.value.residuals) == {"camera 0", "camera 1", "camera 2"}
    cal = e.value.calibration
    assert e.value.rms_px == max(cal.rms_px) > 0.1 and e.value.camera == cal.rms_px.index(e.value.rms_px)


def test_bad_view_is_rejected_with_its_reason(synthetic):
    d = synthetic.detections(0.2, seed=4)
    bad = next(x for x in d.detections if x.camera == 1 and x.frame == 7)
    bad.observations[..., :2] = bad.observations[::-1, ::-1, :2]  # a board found the wrong way round
    cal = calibrate(d)
    why = [r for r in cal.rejected if r.path == bad.path]
    assert why and why[0].stage == "solve" and ("inliers" in why[0].reason or "RMS" in why[0].reason)
    assert max(cal.rms_px) < 0.35
