"""The project's one error base, and the mechanical package's own.

Every error a user can cause (a wrong file, key, value, pose or device) is an :class:`OcusimError`; each package has
one subclass (``MechanicalError`` here, ``TrackingError``, ``CalibrationError``, ``BiomechError``, ``RenderError``,
``ocusim.RunError``). The command line catches the base once and prints its message as one line. The base lives in
``mechanical`` because every package already depends on it (DESIGN.md, Packages): it is the bottom of the graph.
"""

from __future__ import annotations

__all__ = ["MechanicalError", "OcusimError"]


class OcusimError(Exception):
    """An error a user can act on; its message names the file, key, time or device that is wrong."""


class MechanicalError(OcusimError):
    """An error of the rig, its twin, maneuvers or the hardware link."""
