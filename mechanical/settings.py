"""Typed, range-checked settings: one way to declare what a key of a TOML table may hold, and one check.

A settings dataclass declares each field with :func:`setting` (its default, range or choices, unit); :func:`load`
overlays a parsed TOML table on the defaults and refuses, in one line naming the source and key, an unknown key, a
wrong type, a value that is not finite, out of its range or not among its choices. The config (``ocusim``), the
sensor (``mechanical.virtual_cameras``) and the tissues (``biomech``) use it, so every key is checked where it enters.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from mechanical.errors import MechanicalError, OcusimError

__all__ = ["Range", "SettingsError", "check", "load", "plural", "range_of", "setting", "show", "show_key"]

# A value is quoted in a message up to this many characters: a one-line error stays one readable line even when a
# file holds a megabyte string where a number goes.
SHOW_CHARS = 60
# A name (a maneuver's, a camera's, an instrument's) is a label in summaries and recordings: at most this long.
NAME_CHARS = 100


class SettingsError(MechanicalError):
    """A settings table or value that cannot be used; the message names the source and the key."""


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def show_key(key: Any) -> str:
    """A key for a message: as it is when TOML would write it bare, else quoted and cut (a quoted key may hold a
    newline, which would break the one line)."""
    text = str(key)
    return text if _BARE_KEY.fullmatch(text) else show(text)


def show(value: Any, limit: int = SHOW_CHARS) -> str:
    """``repr(value)`` for a message, cut to ``limit`` characters (with the full length said when longer: a string's
    own length, not its quoted form's)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(value) if isinstance(value, str) else len(text)} characters)"


def plural(n: int, noun: str, nouns: str | None = None) -> str:
    """``n`` and the noun for a message: ``1 frame``, ``0 frames``, ``2 frames`` (``nouns``: the plural where it is
    not the noun and an s, ``1 match``, ``3 matches``)."""
    return f"{n} {noun if n == 1 else nouns or noun + 's'}"


@dataclass(frozen=True)
class Range:
    """What a setting may hold: ``lo``/``hi`` bounds (None: unbounded; ``lo_open``/``hi_open``: excluded), or
    ``choices``; ``unit`` for the messages; ``items``: the range of each element of a list setting."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None
    unit: str = ""
    items: bool = False

    def describe(self) -> str:
        """The allowed values in words, e.g. ``(0, 1e6] Hz`` or ``one of 'cpu', 'cuda'``."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        lo = "-inf" if self.lo is None else _bound(self.lo)
        hi = "inf" if self.hi is None else _bound(self.hi)
        opening = "(" if self.lo_open or self.lo is None else "["
        closing = ")" if self.hi_open or self.hi is None else "]"
        text = f"{opening}{lo}, {hi}{closing}"
        return f"{text} {self.unit}".rstrip() + (" each" if self.items else "")

    def why_not(self, value: Any) -> str | None:
        """None if ``value`` is allowed, else what is wrong with it."""
        if self.choices is not None:
            return None if value in self.choices else f"must be {self.describe()}"
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        if not math.isfinite(value):
            return f"must be finite, in {self.describe()}"
        if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
            return f"out of range: must be in {self.describe()}"
        if self.hi is not None and (value > self.hi or (self.hi_open and value == self.hi)):
            return f"out of range: must be in {self.describe()}"
        return None


def _bound(v: float) -> str:
    """A range's bound in a message: short (``1e+09``) unless that would change an integer (``4294967295``)."""
    short = f"{v:g}"
    return str(int(v)) if float(v).is_integer() and float(short) != v else short


def setting(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, hi_open: bool = False, choices: Sequence | None = None, unit: str = "",
            items: bool = False, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with its allowed values (see :class:`Range`)."""
    rng = Range(lo, hi, lo_open, hi_open, None if choices is None else tuple(choices), unit, items)
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={"range": rng})
    return dataclasses.field(default=default, metadata={"range": rng})


def range_of(cls: type, key: str) -> Range | None:
    """The declared range of field ``key`` of settings class ``cls``, or None."""
    for f in dataclasses.fields(cls):
        if f.name == key:
            return f.metadata.get("range")
    return None


def _type_ok(value: Any, default: Any) -> tuple[bool, Any]:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(default, bool), value
    if isinstance(default, int):
        return isinstance(value, int), value
    if isinstance(default, float):
        return isinstance(value, int | float), float(value) if isinstance(value, int | float) else value
    if isinstance(default, list | tuple):
        return isinstance(value, list | tuple), list(value) if isinstance(value, list | tuple) else value
    return isinstance(value, type(default)), value


def _type_name(default: Any) -> str:
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, list | tuple):
        return "a list"
    if isinstance(default, str):
        return "a string"
    return type(default).__name__


def check_value(where: str, key: str, value: Any, default: Any, rng: Range | None,
                error: type[OcusimError] = SettingsError) -> Any:
    """``value`` of ``key`` coerced to the type of ``default`` and checked against ``rng``; else ``error`` naming
    ``where`` and ``key``."""
    ok, value = _type_ok(value, default)
    if not ok:
        raise error(f"{where} {key} = {show(value)}: expected {_type_name(default)}")
    if rng is None:
        return value
    if isinstance(value, list):
        if rng.items:
            for i, item in enumerate(value):
                if isinstance(item, bool) or not isinstance(item, int | float):
                    raise error(f"{where} {key}[{i}] = {show(item)}: expected a number")
                why = rng.why_not(item)
                if why:
                    raise error(f"{where} {key}[{i}] = {show(item)}: {why}")
        return value
    why = rng.why_not(value)
    if why:
        raise error(f"{where} {key} = {show(value)}: {why}")
    return value


def load(cls: type, values: Any, source: str, section: str, base: Any = None,
         error: type[OcusimError] = SettingsError) -> Any:
    """``base`` (default: ``cls()``) with the keys of the table ``values`` replaced, each checked.

    Args:
        cls: a settings dataclass whose fields carry :func:`setting` ranges (fields without one are type-checked).
        values: the parsed TOML table.
        source: the file (or ``command line``) the table came from, for the messages.
        section: the table's name, e.g. ``loop`` (messages read ``source: [loop] key = value: ...``); an entry of an
            array of tables is named as it is written, ``[[targets]] #0`` (its double brackets given).
        error: the error class to raise (a subclass of :class:`mechanical.errors.OcusimError`).

    Raises:
        error: the table is not a table, a key is unknown, or a value has the wrong type or is out of range.
    """
    base = cls() if base is None else base
    where = f"{source}: {section}" if section.startswith("[[") else f"{source}: [{section}]"
    if not isinstance(values, dict):
        raise error(f"{where}: expected a table, got {show(values)}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    changed = {}
    for key, value in values.items():
        f = known.get(key)
        if f is None:
            raise error(f"{where} {show_key(key)}: unknown key (known: {', '.join(sorted(known))})")
        changed[key] = check_value(where, key, value, getattr(base, key), f.metadata.get("range"), error)
    return dataclasses.replace(base, **changed)


def check(obj: Any, source: str, section: str, error: type[OcusimError] = SettingsError) -> None:
    """Check every field of the settings dataclass ``obj`` against its declared range (for values built in code)."""
    where = f"{source}: [{section}]"
    for f in dataclasses.fields(obj):
        rng = f.metadata.get("range")
        if rng is not None:
            check_value(where, f.name, getattr(obj, f.name), getattr(obj, f.name), rng, error)
