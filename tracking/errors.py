"""The tracking package's error base.

Every error of tracking a user can act on (a stream that cannot be read, a camera that cannot be opened, an optional
dependency that is not installed) is a :class:`TrackingError`, a :class:`mechanical.errors.OcusimError`: the command
line prints its message as one line. Wrong arguments from code (shapes, dtypes) stay ``ValueError``.
"""

from __future__ import annotations

from mechanical.errors import OcusimError

__all__ = ["MissingExtraError", "TrackingError"]


class TrackingError(OcusimError):
    """An error of spot detection, tracking, LED streams or live capture; the message names what is wrong."""


class MissingExtraError(TrackingError, ImportError):
    """An optional dependency of a tracking path is not installed; the message names the extra that brings it."""
