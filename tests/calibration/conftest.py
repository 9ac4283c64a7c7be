"""Fixtures of the calibration tests: the synthetic set of the built-in rig, and its calibrations."""

from __future__ import annotations

import pytest

from calibration.solve import calibrate
from calibration.synthetic import make_synthetic_set


@pytest.fixture(scope="session")
def synthetic(rig):
    """40 board views of the built-in rig (every camera sees every board)."""
    return make_synthetic_set(rig, 40, seed=1)


@pytest.fixture(scope="session")
def cal_03(synthetic):
    """The calibration from the exact corners plus 0.3 px noise (the issue's target case)."""
    return calibrate(synthetic.detections(0.3, seed=2))


@pytest.fixture(scope="session")
def cal_fine(synthetic):
    """The calibration from corners with 0.025 px noise (what our detector achieves on rendered images)."""
    return calibrate(synthetic.detections(0.025, seed=2))
