"""Shared fixtures."""

from __future__ import annotations

import pytest

from mechanical.rig import Rig, default_rig


@pytest.fixture(scope="session")
def rig() -> Rig:
    """The built-in rig, loaded once from the shipped files."""
    return default_rig()
