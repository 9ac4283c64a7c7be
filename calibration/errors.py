"""The calibration package's error base.

Every error of calibration a user can act on (a board file, an image set, a solve, a registration sweep) is a
:class:`CalibrationError`, a :class:`mechanical.errors.OcusimError`: the command line prints its message as one line.
It is also a ``ValueError``, as the input errors of :mod:`calibration.solve` always were.
"""

from __future__ import annotations

from mechanical.errors import OcusimError

__all__ = ["CalibrationError"]


class CalibrationError(OcusimError, ValueError):
    """Input that cannot be calibrated or registered, or a solve that failed; the message names what and where."""
