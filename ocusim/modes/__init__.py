"""The modes: which stages run, at which rates, from which source (``vitrectomy``; photocoagulation will sit
beside it)."""

from ocusim.modes.vitrectomy import Run, TwinSource, build

__all__ = ["Run", "TwinSource", "build"]
