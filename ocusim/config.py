"""Configuration: TOML with defaults. A user file overrides any subset; an unknown key, a wrong type or a value out of
its range is an error that names the file and the key (``mechanical.settings``).

Sections: ``[loop]``, ``[demo]``, ``[sensor]`` (``mechanical.virtual_cameras.SensorSpec``), ``[render]``,
``[controls]`` (the controls' initial values, ``ocusim.state.ControlValues``), ``[membrane]`` (the tissue and its
solver, checked by ``biomech``), and the top-level keys ``rig`` and ``device``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from mechanical import settings
from mechanical.virtual_cameras import SensorSpec
from ocusim.errors import ConfigError
from ocusim.state import ControlValues
from render.sinks import WINDOW_MODES as SINK_WINDOW_MODES

__all__ = ["Config", "ConfigError", "DEVICES", "DemoConfig", "LoopConfig", "RenderConfig", "WINDOW_MODES", "apply",
           "load_config", "to_toml"]

WINDOW_MODES = ("", *SINK_WINDOW_MODES)  # [render] window: "" for none
DEVICES = ("cpu", "cuda")
MAX_DURATION_S = 24 * 3600.0  # a day of simulated time: beyond it a run's files would outgrow any disk


@dataclass(frozen=True)
class LoopConfig:
    """Rates of the loop. ``physics_hz`` is the base tick; ``camera_hz`` the tracking cameras' exposure rate."""

    physics_hz: int = settings.setting(1000, lo=1, hi=100_000, unit="Hz")
    camera_hz: float = settings.setting(250.0, lo=0.0, lo_open=True, hi=100_000.0, unit="Hz")


@dataclass(frozen=True)
class DemoConfig:
    """What ``ocusim demo`` runs: a maneuver (built-in name or TOML file) for ``duration_s`` seconds.

    ``images_every_s``: raw frames are written at frame 0 and then every this many seconds (0: none).
    ``realtime``: hold simulated time to the wall clock (it never runs ahead); otherwise as fast as the machine goes.
    """

    maneuver: str = "peel"
    duration_s: float = settings.setting(5.0, lo=0.0, lo_open=True, hi=MAX_DURATION_S, unit="s")
    seed: int = settings.setting(0, lo=0, hi=2**32 - 1)
    images_every_s: float = settings.setting(1.0, lo=0.0, hi=MAX_DURATION_S, unit="s")
    realtime: bool = False


@dataclass(frozen=True)
class RenderConfig:
    """The microscope view in the demo: pixels per eye, the display rate, shadows, and what is written.

    ``snapshots_at_s``: simulated times (s) of the PNG snapshots; ``video``: a side-by-side stereo video;
    ``window``: a live window, ``side_by_side`` or ``two`` (one a display, for a stereo viewer), or empty for none.
    """

    enabled: bool = True
    width: int = settings.setting(640, lo=16, hi=8192, unit="px")
    height: int = settings.setting(480, lo=16, hi=8192, unit="px")
    display_hz: float = settings.setting(30.0, lo=0.0, lo_open=True, hi=1000.0, unit="Hz")
    shadows: bool = True
    video: bool = True
    snapshots_at_s: list = settings.setting(lo=0.0, hi=MAX_DURATION_S, unit="s", items=True,
                                            default_factory=lambda: [1.0, 2.5, 4.0])
    window: str = settings.setting("", choices=WINDOW_MODES)


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``rig`` is a ``rig.toml`` path, or empty for the built-in rig.

    ``membrane`` holds the ``[membrane]`` table as it stands (checked by ``biomech`` when the membrane is built, with
    ``sources["membrane"]`` naming the file it came from); ``device`` is the Warp device of the physics.
    ``sources``: section -> the file (or ``command line``) that last set it, for messages.
    """

    loop: LoopConfig = field(default_factory=LoopConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    render: RenderConfig = field(default_factory=RenderConfig)
    controls: ControlValues = field(default_factory=ControlValues)
    membrane: dict = field(default_factory=dict)
    rig: str = ""
    device: str = settings.setting("cpu", choices=DEVICES)
    sources: dict = field(default_factory=dict)


_SECTIONS = {"loop": LoopConfig, "demo": DemoConfig, "sensor": SensorSpec, "render": RenderConfig,
             "controls": ControlValues}
_TOP = {"rig", "device"}


def apply(config: Config, doc: dict, source: str = "config") -> Config:
    """Overlay a parsed TOML document (or a dict of overrides) on ``config``.

    Raises:
        ConfigError: an unknown section or key, a wrong type, a value out of range; the message names ``source``
            and the key.
    """
    updates: dict[str, Any] = {}
    sources = dict(config.sources)
    for section, values in doc.items():
        if section in _TOP:
            f = next(f for f in dataclasses.fields(Config) if f.name == section)
            updates[section] = settings.check_value(f"{source}:", section, values, getattr(config, section),
                                                    f.metadata.get("range"), ConfigError)
            continue
        if section == "membrane":
            if not isinstance(values, dict):
                raise ConfigError(f"{source}: [membrane]: expected a table, got {values!r}")
            from biomech import membrane_settings

            membrane_settings(values, source)  # every key checked where it enters (biomech.ModelError, named)
            updates["membrane"] = config.membrane | values
            sources["membrane"] = source
            continue
        cls = _SECTIONS.get(section)
        if cls is None:
            raise ConfigError(f"{source}: [{section}]: unknown section (known: {', '.join(_SECTIONS)}, membrane, "
                              f"{', '.join(sorted(_TOP))})")
        updates[section] = settings.load(cls, values, source, section, getattr(config, section), ConfigError)
        sources[section] = source
    return replace(config, **updates, sources=sources)


def load_config(path: str | Path | None) -> Config:
    """The defaults, overlaid with the TOML file at ``path`` if given.

    Raises:
        ConfigError: the file is missing, unreadable, not TOML, or holds a wrong key or value (named).
    """
    config = Config()
    if path is None:
        return config
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: no such configuration file") from e
    except IsADirectoryError as e:
        raise ConfigError(f"{path}: is a folder, not a configuration file") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text file ({e.reason} at byte {e.start})") from e
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror})") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    return apply(config, doc, str(path))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def to_toml(config: Config) -> str:
    """The whole configuration as TOML (every key, defaults included): what a session file attaches, and what
    :func:`load_config` reads back to the same :class:`Config`."""
    lines = [f"rig = {_toml_value(config.rig)}", f"device = {_toml_value(config.device)}"]
    for section in (*_SECTIONS, "membrane"):
        value = getattr(config, section)
        table = value if isinstance(value, dict) else dataclasses.asdict(value)
        lines += ["", f"[{section}]", *(f"{k} = {_toml_value(v)}" for k, v in table.items())]
    return "\n".join(lines) + "\n"
