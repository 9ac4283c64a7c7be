"""The hardware emulator in a process of its own, for ``ocusim run --emulate``: the vitrectomy rig (the virtual rig
running a maneuver, seen by its cameras' DSPs) or the slit lamp (its sensor card playing the exercise's scripted
barrage), sent over a fresh pseudo-terminal pair as the hardware would, at its real rate
(``mechanical.link.start_emulator``), with faults on demand.

``python -m ocusim.link_emulator [--mode vitrectomy] --maneuver NAME [--seed N] [--duration S] [--faults SPEC]
[--rig RIG.toml] [--link-config LINK.toml]``, or ``--mode photocoagulation [--exercise FILE.toml]`` (the slit lamp,
its card ``--link-config``'s completed by ``mechanical.link.slitlamp_description``), prints ``url PATH`` (the
pty's slave, for the reader) or ``error TEXT`` on its first line, waits for ``start`` on its stdin (the run's first
tick: a device switched on before the run would have sent seconds of exposures nobody read), then sends until the
source's end (or ``--duration``) and ends when its stdin closes (the run went away), whichever comes first. Its own
process keeps the rig's physics and the cameras' synthesis (or the barrage's aiming) off the run's cores.

The slit lamp's side (:func:`slitlamp_values`, :func:`script_source`, :func:`session_script`): what the sensor card
sends for a slit lamp's settings is the inverse of what the host's link stage
(``ocusim.live_slitlamp.LinkSlitLampStage``) reads: the base's translations about the lamp's rest, the lens's tilt as
the joystick's two axes (its size the latitude, its direction the longitude), the selectors' positions (the
magnification's by its index among the lamp's five), the pedal as ``laser_fire``, the lens's spin, the pattern, the
laser's power and duration, the microscope's stereo variator and the laser's ready key (the built-in card's channels
18, 19, 23-26: ``mechanical/link/data/link.toml``).
"""

from __future__ import annotations

import argparse
import math
import select
import sys
from collections.abc import Mapping
from pathlib import Path

__all__ = ["main", "not_carried", "script_source", "session_script", "slitlamp_values"]


def slitlamp_values(settings, description) -> dict[str, float | bool]:
    """The physical value of each channel of ``description`` (a ``mechanical.link.LinkDescription``) that makes the
    host's link stage set the slit lamp's ``settings`` (``mechanical.slitlamp.SlitLampSettings``): sensor name ->
    value in its unit (see the module's text). Channels the settings do not drive (the power and duration
    interrupters) are left out: they send their rest."""
    from mechanical.slitlamp import MAGNIFICATIONS, SlitLampSettings
    from ocusim.live_slitlamp import LINK_LATCHES, LINK_SENSORS

    rest = SlitLampSettings()
    s = settings
    lat, lon = s.lens_latitude_rad, s.lens_longitude_rad
    mag = description.sensor("magnification").positions if _has(description, "magnification") else ()
    by_setting = {
        **{name: getattr(s, setting) - (getattr(rest, setting) if setting in ("x_mm", "y_mm", "z_mm") else 0.0)
           for name, setting in LINK_SENSORS.items()},
        "lens_tilt_x_rad": lat * math.cos(lon), "lens_tilt_y_rad": lat * math.sin(lon),
        "magnification": mag[min(range(len(MAGNIFICATIONS)), key=lambda i: abs(MAGNIFICATIONS[i] - s.magnification))]
        if mag else 0.0,
        "laser_fire": bool(s.fire), "lens_spin_rad": s.lens_spin_rad, "pattern": float(s.pattern_rows),
        "laser_power_mw": s.laser_power_mw, "laser_duration_ms": s.laser_duration_ms,
        **{name: bool(getattr(s, name)) for name in LINK_LATCHES},
    }
    names = {x.name for x in description.sensors}
    return {k: v for k, v in by_setting.items() if k in names}


def _has(description, name: str) -> bool:
    return any(s.name == name for s in description.sensors)


def _carriers() -> dict[str, tuple[str, ...]]:
    """Setting -> the channels that carry it to the host."""
    from ocusim.live_slitlamp import LINK_LATCHES, LINK_SENSORS

    tilt = ("lens_tilt_x_rad", "lens_tilt_y_rad")
    return {**{setting: (name,) for name, setting in LINK_SENSORS.items()}, "lens_latitude_rad": tilt,
            "lens_longitude_rad": tilt, "magnification": ("magnification",), "fire": ("laser_fire",),
            "lens_spin_rad": ("lens_spin_rad",), "pattern_rows": ("pattern",), "pattern_cols": ("pattern",),
            "laser_power_mw": ("laser_power_mw",), "laser_duration_ms": ("laser_duration_ms",),
            **{name: (name,) for name in LINK_LATCHES}}


def not_carried(script, description) -> list[str]:
    """The settings that ``script`` changes and ``description``'s card has no channel for (they stay at the host's:
    ``pattern_spacing`` is on no card; a card made before its last channels lacks the lens's spin, the pattern, the
    laser's power, duration and ready key and the microscope's stereo variator), sorted."""
    import dataclasses

    names = {s.name for s in description.sensors}
    carriers = _carriers()
    first = script.keyframes[0].settings
    changed = {f.name for k in script.keyframes for f in dataclasses.fields(first)
               if getattr(k.settings, f.name) != getattr(first, f.name)}
    return sorted(c for c in changed if not set(carriers.get(c, ("",))) <= names)


def script_source(script, description, duration_s: float | None = None, name: str | None = None):
    """The slit lamp's sensor card playing ``script`` (an ``ocusim.stages.slitlamp.SlitLampScript``: the scripted
    barrage, or a recording's :func:`session_script`), sampled at the card's rate (``mechanical.link.slitlamp_source``).

    Args:
        script: the settings over time. description: the card (a ``mechanical.link.LinkDescription``).
        duration_s: device time to play, s (default: the script's last keyframe and one second).
        name: the device's name in its hello (default from the script's).
    """
    from mechanical.link import slitlamp_card_source

    memo: dict = {}

    def values_at(t: float) -> Mapping[str, float | bool]:
        s = script.at(t)
        if memo.get("settings") is not s:  # a keyframe holds one settings object until the next
            memo["settings"], memo["values"] = s, slitlamp_values(s, description)
        return memo["values"]

    end = script.end_s + 1.0 if duration_s is None else duration_s
    return slitlamp_card_source(values_at, description, end, name or f"ocusim emulator: slit lamp, {script.name}"[:60])


def session_script(path: Path, option: str = "--source"):
    """The slit lamp's settings recorded in a photocoagulation session (``/slitlamp/settings``) as a script, and the
    run's simulated length (s; the last settings' time where the run did not end).

    Raises:
        ocusim.errors.ConfigError: not a photocoagulation session, or no settings recorded (named with ``option``).
        ocusim.sessionfile.SessionError, tracking.StreamError: not a session, not MCAP.
    """
    from ocusim.errors import ConfigError
    from ocusim.live_slitlamp import SETTINGS_TOPIC, recorded_script
    from ocusim.recording import EVENTS_TOPIC
    from ocusim.sessionfile import read_session

    sf = read_session(path)
    mode = sf.stamp.get("mode", "vitrectomy")
    if mode != "photocoagulation":
        raise ConfigError(f"{option} {path}: a {mode} session: the slit lamp plays a photocoagulation session's "
                          f"settings ({SETTINGS_TOPIC})")
    script = recorded_script(sf.topic(SETTINGS_TOPIC), f"{option} {path}")
    ends = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "run_end"]
    end = float(ends[-1]["data"]["simulated_s"]) if ends else script.end_s
    return script, end


def _slitlamp_source(args, description):
    from mechanical.rig import default_rig, load_rig
    from ocusim.live_photocoagulation import barrage_script

    rig = load_rig(args.rig) if args.rig else default_rig()
    script = barrage_script(rig, Path(args.exercise) if args.exercise else None)
    # without --duration the card goes on sampling the script's last settings until the run ends, as a card does
    return script_source(script, description, math.inf if args.duration is None else args.duration)


def main(argv: list[str] | None = None) -> int:
    """Run the emulator (see the module docstring); 0 at its end, 1 when it could not start."""
    p = argparse.ArgumentParser(prog="python -m ocusim.link_emulator")
    p.add_argument("--mode", default="vitrectomy", choices=["vitrectomy", "photocoagulation"])
    p.add_argument("--maneuver", default="peel")
    p.add_argument("--exercise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float)
    p.add_argument("--faults", default="")
    p.add_argument("--rig")
    p.add_argument("--link-config")
    args = p.parse_args(argv)
    import signal

    # Ctrl-C in the terminal reaches the whole process group: the run decides, and ends the emulator by closing
    # its stdin once its own last tick is done
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    description = None
    try:
        from mechanical.link import (
            PtyPort,
            load_link_description,
            parse_faults,
            slitlamp_description,
            start_emulator,
            twin_source,
        )

        faults = parse_faults(args.faults) if args.faults else None
        description = load_link_description(args.link_config)
        if args.mode == "photocoagulation":
            description = slitlamp_description(description)
            source = _slitlamp_source(args, description)
        else:
            from mechanical.maneuvers import load_maneuver
            from mechanical.rig import default_rig, load_rig

            rig = load_rig(args.rig) if args.rig else default_rig()
            maneuver = load_maneuver(args.maneuver, rig.eye_radius_mm, seed=args.seed)
            source = twin_source(rig, maneuver, description, seed=args.seed, duration_s=args.duration)
        port = PtyPort()
    except Exception as e:  # noqa: BLE001 - said to the parent in one line, which raises it
        print(f"error {type(e).__name__}: {e}".replace("\n", " "), flush=True)
        return 1
    print(f"url {port.url}", flush=True)
    line = sys.stdin.readline()
    if line.strip() != "start":
        port.close()
        return 0
    handle = start_emulator(source, faults, seed=args.seed, description=description, duration_s=args.duration,
                            port=port)
    try:
        while handle.running:
            if select.select([sys.stdin], [], [], 0.1)[0] and not sys.stdin.buffer.read1(4096):
                break
    finally:
        report = handle.stop()
    if args.mode == "photocoagulation":  # what it sent, for the run's notes (the vitrectomy run reads no more)
        import json

        print("report " + json.dumps(report.to_json()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
