"""The ``ocusim`` package's errors: one base (:class:`RunError`) under the project's :class:`OcusimError`."""

from __future__ import annotations

from mechanical.errors import OcusimError

__all__ = ["ConfigError", "RunError", "StageError"]


class RunError(OcusimError):
    """An error of a run: its configuration, a stage, a source, a session file; the message names where."""


class ConfigError(RunError, ValueError):
    """A configuration file or value that cannot be used; the message names the file and key."""


class StageError(RunError, ValueError):
    """A stage cannot go on at a tick (named in the message): a non-finite pose, a source that ended badly."""
