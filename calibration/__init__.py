"""calibration: mrcal calibration of the three-camera rig, board detection, rig registration from an LED sweep,
uncertainty reports, synthetic calibration sets.

The public API, by name (``from calibration import calibrate, load_board``); each name is imported from its module on
first use (PEP 562), so that ``import calibration`` stays light (no mrcal, no OpenCV until a name needs them).
"""

from __future__ import annotations

from mechanical.lazy import lazy_exports

# name -> the module that defines it
_EXPORTS = {
    "CalibrationError": "calibration.errors",
    "BoardError": "calibration.boards", "Board": "calibration.boards", "load_board": "calibration.boards",
    "Detection": "calibration.boards", "DetectionSet": "calibration.boards", "detect_corners": "calibration.boards",
    "detect_views": "calibration.boards", "read_image": "calibration.boards", "images_of": "calibration.boards",
    "frame_number": "calibration.boards", "write_corners_vnl": "calibration.boards",
    "read_corners_vnl": "calibration.boards", "ImageError": "calibration.boards", "jpeg_defect": "calibration.boards",
    "SPACING_RANGE_MM": "calibration.boards",
    "ConvergenceError": "calibration.solve", "ResidualLimitError": "calibration.solve",
    "Rejected": "calibration.solve", "Calibration": "calibration.solve",
    "calibrate": "calibration.solve", "check_inputs": "calibration.solve", "check_lensmodel": "calibration.solve",
    "board_residuals_px": "calibration.solve", "check_spline_covers_images": "calibration.solve",
    "RegistrationError": "calibration.registration", "Registration": "calibration.registration",
    "register": "calibration.registration", "read_sweep": "calibration.registration",
    "models_in_rig_frame": "calibration.registration", "fit_sphere": "calibration.registration",
    "CameraReport": "calibration.report", "Report": "calibration.report", "make_report": "calibration.report",
    "write_report": "calibration.report", "write_failure": "calibration.report",
    "triangulation_uncertainty": "calibration.report",
    "check_finite": "calibration.report",
    "UncertaintyMap": "calibration.uncertainty", "image_uncertainty": "calibration.uncertainty",
    "point_uncertainty": "calibration.uncertainty",
    "plot_residuals": "calibration.plots", "plot_uncertainty": "calibration.plots",
    "OutputFolder": "calibration.output", "survey": "calibration.output",
    "SyntheticSet": "calibration.synthetic", "make_synthetic_set": "calibration.synthetic",
    "sweep_maneuver": "calibration.synthetic", "record_sweep": "calibration.synthetic",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
