"""ocusim: the run of a mode over the stages, its session, its configuration and its state.

The command line is ``ocusim.cli`` (with ``ocusim.commands``); the benchmarks are ``ocusim.bench``. Names are
imported from their modules on first use (PEP 562), so that ``ocusim --help`` imports nothing heavy.
"""

from __future__ import annotations

from mechanical.lazy import lazy_exports

_EXPORTS = {
    "Config": "ocusim.config", "apply": "ocusim.config", "load_config": "ocusim.config",
    "ConfigError": "ocusim.errors", "RunError": "ocusim.errors", "StageError": "ocusim.errors",
    "Event": "ocusim.events", "EventLog": "ocusim.events", "EVENT_SCHEMAS": "ocusim.events",
    "Loop": "ocusim.loop", "Stage": "ocusim.loop", "Tick": "ocusim.loop",
    "Session": "ocusim.session", "SessionResult": "ocusim.session",
    "Controls": "ocusim.state", "ControlValues": "ocusim.state", "Exposure": "ocusim.state",
    "InstrumentPose": "ocusim.state", "InstrumentPoses": "ocusim.state", "SimState": "ocusim.state",
    "Truth": "ocusim.state",
    "DemoResult": "ocusim.demo", "run_demo": "ocusim.demo",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
