"""Configuration: TOML with defaults. A user file overrides any subset; an unknown key, a wrong type or a value out of
its range is an error that names the file and the key (``mechanical.settings``).

Sections: ``[loop]``, ``[demo]``, ``[sensor]`` (``mechanical.virtual_cameras.SensorSpec``), ``[render]``,
``[controls]`` (the controls' initial values, ``ocusim.state.ControlValues``), ``[membrane]`` (the tissue and its
solver, checked by ``biomech``), ``[vitreous]`` (the gel, checked by ``biomech.vitreous``; off unless ``enabled``),
``[endolaser]`` (the endolaser stage of the vitrectomy mode, ``mechanical.endolaser.EndolaserSettings``; off unless
``enabled``), and the top-level keys ``rig`` and ``device``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from mechanical import settings
from mechanical.endolaser import EndolaserSettings
from mechanical.textfile import read_text_file
from mechanical.virtual_cameras import SensorSpec
from ocusim.errors import ConfigError
from ocusim.state import ControlValues
from render.sinks import WINDOW_MODES as SINK_WINDOW_MODES

__all__ = ["Config", "ConfigError", "DEVICES", "DemoConfig", "LoopConfig", "MAX_DURATION_S", "RenderConfig",
           "WINDOW_MODES", "apply", "check_config", "load_config", "path_kind", "source_of", "to_toml"]

WINDOW_MODES = ("", *SINK_WINDOW_MODES)  # [render] window: "" for none
DEVICES = ("cpu", "cuda")
# The longest run, s: a day of simulated time. No training session lasts that long, and a run's recording grows with
# it (measured: 3.3 MB a simulated second with the default raw frames every second, 0.15 MB without, plus 0.29 MB of
# poses.jsonl: about 300 GB a day), so anything longer is a typing error, not a session.
MAX_DURATION_S = 24 * 3600.0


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
    The look (``render.MicroscopeSettings``, ``render.LIGHT_PIPES``, ``render.ILM_STAINS``): ``viewing`` the viewing
    system, ``light_pipe`` the pipe's beam, ``chandelier`` a fixed wide light besides, ``depth_of_field`` blur about
    the focus, ``stain_vitreous`` the triamcinolone specks of the gel drawn, ``ilm_stain`` the ILM's dye (empty:
    unstained, invisible), ``msaa_samples`` multisampling (0 on a software GL), ``shadow_taps`` the soft
    shadow's depth comparisons over its penumbra (4: grainy, 8, 16: smooth, dearer on a CPU; 0: by renderer, 4 on
    a software GL and 8 on a GPU: ``render.RenderSettings.shadow_taps``).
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
    # the choices are render's (render.VIEWING_SYSTEMS, LIGHT_PIPES, ILM_STAINS; a test holds them equal), written
    # out so that reading a configuration does not import the renderer
    viewing: str = settings.setting("pupil", choices=("pupil", "wide", "macular"))
    light_pipe: str = settings.setting("standard", choices=("standard", "wide"))
    chandelier: bool = False
    depth_of_field: bool = False
    stain_vitreous: bool = True
    ilm_stain: str = settings.setting("", choices=("", "bbg", "icg"))
    msaa_samples: int = settings.setting(0, lo=0, hi=16)
    shadow_taps: int = settings.setting(0, choices=(0, 4, 8, 16))


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``rig`` is a ``rig.toml`` path, or empty for the built-in rig.

    ``membrane`` holds the ``[membrane]`` table as it stands (checked by ``biomech`` when the membrane is built, with
    ``sources["membrane"]`` naming the file it came from); ``vitreous`` the ``[vitreous]`` table, likewise;
    ``device`` is the Warp device of the physics.
    ``sources``: section -> the file (or ``command line``) that last set any of its keys, and ``section.key`` (or a
    top-level key) -> the one that set that key, for messages (:func:`source_of`).
    """

    loop: LoopConfig = field(default_factory=LoopConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    render: RenderConfig = field(default_factory=RenderConfig)
    controls: ControlValues = field(default_factory=ControlValues)
    membrane: dict = field(default_factory=dict)
    vitreous: dict = field(default_factory=dict)
    endolaser: EndolaserSettings = field(default_factory=EndolaserSettings)
    rig: str = ""
    device: str = settings.setting("cpu", choices=DEVICES)
    sources: dict = field(default_factory=dict)


_SECTIONS = {"loop": LoopConfig, "demo": DemoConfig, "sensor": SensorSpec, "render": RenderConfig,
             "controls": ControlValues, "endolaser": EndolaserSettings}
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
            kind = path_kind(values) if section == "rig" and values else "file"
            if kind != "file":
                what = {"folder": "a folder, not a rig file", "missing": "no such rig file"}.get(kind, kind)
                raise ConfigError(f"{source}: rig = {settings.show(values)}: {what}")
            sources[section] = source
            continue
        if section in ("membrane", "vitreous"):
            if not isinstance(values, dict):
                raise ConfigError(f"{source}: [{section}]: expected a table, got {settings.show(values)}")
            from biomech import membrane_settings, vitreous_settings

            check = membrane_settings if section == "membrane" else vitreous_settings
            check(values, source)  # every key checked where it enters (biomech.ModelError, named)
            updates[section] = getattr(config, section) | values
            sources[section] = source
            sources.update({f"{section}.{key}": source for key in values})
            continue
        cls = _SECTIONS.get(section)
        if cls is None:
            raise ConfigError(f"{source}: [{settings.show_key(section)}]: unknown section (known: "
                              f"{', '.join(_SECTIONS)}, membrane, vitreous, {', '.join(sorted(_TOP))})")
        updates[section] = settings.load(cls, values, source, section, getattr(config, section), ConfigError)
        if section == "demo" and "maneuver" in values:
            _check_maneuver(updates[section].maneuver, source)
        if section == "endolaser" and updates[section].exercise:
            kind = path_kind(updates[section].exercise)
            if kind != "file":
                what = {"folder": "a folder, not a laser exercise file", "missing": "no such file"}.get(kind, kind)
                raise ConfigError(f"{source}: [endolaser] exercise = {settings.show(updates[section].exercise)}: "
                                  f"{what}")
        sources[section] = source
        sources.update({f"{section}.{key}": source for key in values})
    return replace(config, **updates, sources=sources)


def path_kind(path: str | Path) -> str:
    """What ``path`` names: ``file``, ``folder``, ``missing`` (an empty path too), ``other`` (a device, a socket), or
    the system's reason it cannot be looked at (a name too long, a loop of links)."""
    if not str(path):
        return "missing"
    try:
        p = Path(path)
        if p.is_file():
            return "file"
        if p.is_dir():
            return "folder"
        return "other" if p.exists() else "missing"
    except OSError as e:
        return e.strerror or str(e)


def _check_maneuver(value: str, source: str) -> None:
    from mechanical.maneuvers import BUILTIN

    if value in BUILTIN:
        return
    kind = path_kind(value)
    if kind == "file":
        return
    what = {"missing": f"neither a built-in maneuver ({', '.join(BUILTIN)}) nor a file",
            "folder": "a folder, not a maneuver file", "other": "not a maneuver file"}.get(kind, kind)
    raise ConfigError(f"{source}: [demo] maneuver = {settings.show(value)}: {what}")


def source_of(config: Config, section: str | None, key: str) -> str:
    """The file (or ``command line``) that set ``[section] key`` (``section`` None: a top-level key), or
    ``defaults``."""
    name = key if section is None else f"{section}.{key}"
    return config.sources.get(name, "defaults")


def check_config(config: Config, duration: bool = True) -> None:
    """The checks between keys, on the configuration a run will use (after every file and the command line):
    the cameras and the view at most once a physics tick, a run of at least one exposure, raw frames at most once an
    exposure, the laser's ``[controls]`` within the endolaser's ranges when ``[endolaser] enabled``. ``duration``:
    check ``[demo] duration_s`` (not for a run whose length comes from elsewhere).

    Raises:
        ConfigError: naming the key at fault with the file that set it, and the key it conflicts with.
    """
    loop, demo, render = config.loop, config.demo, config.render

    def named(section: str, name: str, value, unit: str) -> str:
        src = source_of(config, section, name)
        return f"[{section}] {name} = {value:g} {unit}" + (" (the default)" if src == "defaults" else f" ({src})")

    def fail(section: str, name: str, value, why: str) -> ConfigError:
        return ConfigError(f"{source_of(config, section, name)}: [{section}] {name} = {settings.show(value)}: {why}")

    def at_most(section: str, name: str, value: float, why: str) -> None:
        """``[section] name`` at most the physics rate; the one of the two a file set is named first."""
        if value <= loop.physics_hz:
            return
        if source_of(config, section, name) == "defaults" != source_of(config, "loop", "physics_hz"):
            raise fail("loop", "physics_hz", loop.physics_hz, f"below {named(section, name, value, 'Hz')}: {why}")
        raise fail(section, name, value, f"above {named('loop', 'physics_hz', loop.physics_hz, 'Hz')}: {why}")

    at_most("loop", "camera_hz", loop.camera_hz, "a camera exposes at most once a physics tick")
    if render.enabled:
        at_most("render", "display_hz", render.display_hz, "the view is drawn at most once a physics tick")
    exposure = 1.0 / loop.camera_hz
    camera = named("loop", "camera_hz", loop.camera_hz, "Hz")
    if duration and demo.duration_s < exposure:
        raise fail("demo", "duration_s", demo.duration_s, f"shorter than one exposure: must be at least {exposure:g} "
                                                          f"s (one exposure at {camera})")
    if 0 < demo.images_every_s < exposure:
        raise fail("demo", "images_every_s", demo.images_every_s, f"shorter than one exposure: 0 (no raw frames) or "
                                                                  f"at least {exposure:g} s (one exposure at {camera})")
    if config.endolaser.enabled:
        from mechanical.endolaser import DURATION_RANGE_MS, POWER_RANGE_MW

        for name, (lo, hi), unit in (("laser_power_mw", POWER_RANGE_MW, "mW"),
                                     ("laser_duration_ms", DURATION_RANGE_MS, "ms")):
            value = getattr(config.controls, name)
            if not lo <= value <= hi:
                raise fail("controls", name, value, f"the endolaser fires {lo:g}-{hi:g} {unit} (with [endolaser] "
                                                    f"enabled)")


def load_config(path: str | Path | None) -> Config:
    """The defaults, overlaid with the TOML file at ``path`` if given.

    Raises:
        ConfigError: the file is missing, unreadable, not TOML, or holds a wrong key or value (named).
    """
    config = Config()
    if path is None:
        return config
    path = Path(path)
    text = read_text_file(path, ConfigError, "configuration file")
    try:
        doc = tomllib.loads(text)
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
    for section in (*_SECTIONS, "membrane", "vitreous"):
        value = getattr(config, section)
        table = value if isinstance(value, dict) else dataclasses.asdict(value)
        lines += ["", f"[{section}]", *(f"{k} = {_toml_value(v)}" for k, v in table.items())]
    return "\n".join(lines) + "\n"
