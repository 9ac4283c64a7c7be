"""Configuration: TOML with defaults. A user file overrides any subset; an unknown key or a wrong type is an error
that names the file and the key."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from mechanical.virtual_cameras import SensorSpec
from render.sinks import WINDOW_MODES as SINK_WINDOW_MODES

WINDOW_MODES = ("", *SINK_WINDOW_MODES)  # [render] window: "" for none


class ConfigError(ValueError):
    """A configuration file or value that cannot be used; the message names the file and key."""


@dataclass(frozen=True)
class LoopConfig:
    """Rates of the loop. ``physics_hz`` is the base tick; ``camera_hz`` the tracking cameras' exposure rate."""

    physics_hz: int = 1000
    camera_hz: float = 250.0


@dataclass(frozen=True)
class DemoConfig:
    """What ``ocusim demo`` runs: a maneuver (built-in name or TOML file) for ``duration_s`` seconds.

    ``images_every_s``: raw frames are written at frame 0 and then every this many seconds (0: none).
    ``realtime``: hold simulated time to the wall clock (it never runs ahead; a slow machine falls behind);
    otherwise as fast as the machine goes.
    """

    maneuver: str = "peel"
    duration_s: float = 5.0
    seed: int = 0
    images_every_s: float = 1.0
    realtime: bool = False


@dataclass(frozen=True)
class RenderConfig:
    """The microscope view in the demo: pixels per eye, the display rate, shadows, and what is written.

    ``snapshots_at_s``: simulated times (s) of the PNG snapshots; ``video``: a side-by-side stereo video;
    ``window``: a live window, ``side_by_side`` or ``two`` (one a display, for a stereo viewer), or empty for none.
    """

    enabled: bool = True
    width: int = 640
    height: int = 480
    display_hz: float = 30.0
    shadows: bool = True
    video: bool = True
    snapshots_at_s: list = field(default_factory=lambda: [1.0, 2.5, 4.0])
    window: str = ""


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``rig`` is a ``rig.toml`` path, or empty for the built-in rig.

    ``membrane`` holds the ``[membrane]`` table as it stands (tissue and solver settings, checked by the membrane
    stage, which refuses unknown keys); ``device`` is the Warp device of the physics (``cpu`` or ``cuda``).
    """

    loop: LoopConfig = field(default_factory=LoopConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    render: RenderConfig = field(default_factory=RenderConfig)
    membrane: dict = field(default_factory=dict)
    rig: str = ""
    device: str = "cpu"


_SECTIONS = {"loop": LoopConfig, "demo": DemoConfig, "sensor": SensorSpec, "render": RenderConfig}


def _coerce(source: str, section: str, key: str, value: Any, default: Any) -> Any:
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(default, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int)
    elif isinstance(default, float):
        ok = isinstance(value, int | float)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise ConfigError(f"{source}: [{section}] {key} = {value!r}: expected {type(default).__name__}")
    return value


def apply(config: Config, doc: dict, source: str = "config") -> Config:
    """Overlay a parsed TOML document (or a dict of overrides) on ``config``."""
    updates: dict[str, Any] = {}
    for section, values in doc.items():
        if section in ("rig", "device"):
            if not isinstance(values, str):
                raise ConfigError(f"{source}: {section} = {values!r}: expected a string")
            updates[section] = values
            continue
        if section == "membrane":
            if not isinstance(values, dict):
                raise ConfigError(f"{source}: [membrane]: expected a table")
            updates["membrane"] = config.membrane | values
            continue
        cls = _SECTIONS.get(section)
        if cls is None:
            raise ConfigError(f"{source}: [{section}]: unknown section (known: {', '.join(_SECTIONS)}, membrane, rig, "
                              "device)")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}]: expected a table")
        current = getattr(config, section)
        known = {f.name for f in fields(cls)}
        changed = {}
        for key, value in values.items():
            if key not in known:
                raise ConfigError(f"{source}: [{section}] {key}: unknown key (known: {', '.join(sorted(known))})")
            changed[key] = _coerce(source, section, key, value, getattr(current, key))
        if section == "render" and changed.get("window", "") not in WINDOW_MODES:
            raise ConfigError(f"{source}: [render] window = {changed['window']!r}: one of "
                              f"{', '.join(repr(m) for m in WINDOW_MODES)}")
        updates[section] = replace(current, **changed)
    return replace(config, **updates)


def load_config(path: str | Path | None) -> Config:
    """The defaults, overlaid with the TOML file at ``path`` if given."""
    config = Config()
    if path is None:
        return config
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: no such configuration file") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    return apply(config, doc, str(path))
