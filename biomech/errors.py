"""The biomech package's errors: one base, :class:`BiomechError`, under the project's :class:`OcusimError`.

Each also derives from ``ValueError``, which is what they were before the project had one base, so callers that
catch ``ValueError`` keep working.
"""

from __future__ import annotations

from mechanical.errors import OcusimError

__all__ = ["BiomechError", "ModelError", "StepError"]


class BiomechError(OcusimError):
    """An error of a tissue, its settings, the instruments or the world that steps them."""


class ModelError(BiomechError, ValueError):
    """A tissue that cannot be built, or a setting of it (a ``[membrane]`` key, an integrator) out of range; the
    message names the item or key."""


class StepError(BiomechError, ValueError):
    """A step that cannot be taken: a non-finite or impossible instrument pose, an unknown trocar, a bad ``dt``."""
