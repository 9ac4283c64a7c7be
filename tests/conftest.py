"""Shared fixtures."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess

import pytest

from mechanical.rig import Rig, default_rig


@pytest.fixture(scope="session")
def rig() -> Rig:
    """The built-in rig, loaded once from the shipped files."""
    return default_rig()


@pytest.fixture(scope="session")
def xdisplay():
    """A private X server (Xvfb, 1280x800, 24 bits); its display name ``:N``. Skips where Xvfb is missing
    (``.ci/run`` installs it)."""
    if shutil.which("Xvfb") is None:
        pytest.skip("needs Xvfb (.ci/run installs it)")
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    assert number, "Xvfb did not start"
    yield f":{number}"
    proc.send_signal(signal.SIGTERM)
    proc.wait(10)
