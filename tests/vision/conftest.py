"""Shared fixtures for the vision tests: the paper's rig and rendered scenes."""

from __future__ import annotations

import pytest

from sarmesh.vision.calibration import StereoCalibration, stereo_from_parameters


@pytest.fixture(scope="session")
def rig() -> StereoCalibration:
    """Two parallel 640x480 cameras 230 mm apart (the paper's C170 pair; f = 554 px, ~60 deg HFOV)."""
    return stereo_from_parameters(554.0, 0.230, 640, 480)
