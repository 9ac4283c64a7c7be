"""The LED stream's messages checked as they are read (DESIGN.md, Contracts: LED stream).

A check takes the decoded JSON of one message and returns it unchanged (plain JSON, as written), or raises
:class:`Malformed` saying what is wrong. The stream reader skips and counts a
malformed message with its channel and frame; it never ends a replay. Checks for other channels (a session's
``/controls`` and ``/events``) are passed to the reader by whoever knows them (``ocusim.recording``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

__all__ = ["Check", "Malformed", "check_for", "check_image", "check_object", "check_spots", "check_truth", "frame_of"]

Check = Callable[[Any], dict]

_SPOTS = re.compile(r"^/cameras/\d+/spots$")
_IMAGE = re.compile(r"^/cameras/\d+/image$")


class Malformed(ValueError):
    """A message that does not follow its channel's contract; the text says what is wrong."""


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def check_object(msg: Any) -> dict:
    """Any channel's message: a JSON object."""
    if not isinstance(msg, dict):
        raise Malformed(f"a JSON {type(msg).__name__}, not an object")
    return msg


def _frame_and_t(msg: dict) -> None:
    frame = msg.get("frame")
    if not isinstance(frame, int) or isinstance(frame, bool):
        raise Malformed("no frame number" if frame is None else f"frame {frame!r} is not an integer")
    if frame < 0:
        raise Malformed(f"frame {frame} is negative")
    t = msg.get("t")
    if not _is_number(t) or not math.isfinite(t):
        raise Malformed("no time t" if t is None else f"t = {t!r} is not a finite number")


def check_spots(msg: Any) -> dict:
    """``/cameras/<i>/spots``: ``frame`` (integer >= 0), ``t`` (finite, s), ``spots`` a list of ``[u, v, flux,
    area]`` numbers. A NaN or out-of-image spot is kept: the tracker rejects and counts it."""
    msg = check_object(msg)
    _frame_and_t(msg)
    spots = msg.get("spots")
    if not isinstance(spots, list):
        raise Malformed("no spots list" if spots is None else f"spots is a {type(spots).__name__}, not a list")
    for i, row in enumerate(spots):
        if not isinstance(row, list) or len(row) != 4 or not all(_is_number(x) for x in row):
            raise Malformed(f"spot {i} is {str(row)[:40]}, not [u, v, flux, area] numbers")
    return msg


def check_truth(msg: Any) -> dict:
    """``/truth/leds``: ``frame``, ``t``, ``leds`` name -> ``[x, y, z]`` mm, optional ``visible`` name -> cameras."""
    msg = check_object(msg)
    _frame_and_t(msg)
    leds = msg.get("leds")
    if not isinstance(leds, dict):
        raise Malformed("no leds object")
    for name, p in leds.items():
        if not isinstance(p, list) or len(p) != 3 or not all(_is_number(x) for x in p):
            raise Malformed(f"LED {name}: {str(p)[:40]} is not [x, y, z] numbers")
    visible = msg.get("visible", {})
    if not isinstance(visible, dict) or not all(isinstance(v, list) and all(isinstance(c, int) for c in v)
                                                for v in visible.values()):
        raise Malformed("visible is not name -> [camera, ...]")
    return msg


def check_image(msg: Any) -> dict:
    """``/cameras/<i>/image``: a foxglove.CompressedImage (``data`` base64 text, ``format``)."""
    msg = check_object(msg)
    if not isinstance(msg.get("data"), str) or not isinstance(msg.get("format"), str):
        raise Malformed("not a CompressedImage (data and format)")
    return msg


def check_for(topic: str, extra: dict[str, Check] | None = None) -> Check:
    """The check of ``topic``'s messages: the LED stream's own, those in ``extra``, else :func:`check_object`."""
    if extra and topic in extra:
        return extra[topic]
    if _SPOTS.match(topic):
        return check_spots
    if _IMAGE.match(topic):
        return check_image
    if topic == "/truth/leds":
        return check_truth
    return check_object


def frame_of(msg: Any) -> int | None:
    """The frame number a (possibly malformed) message claims, if it is an integer."""
    if isinstance(msg, dict):
        f = msg.get("frame")
        if isinstance(f, int) and not isinstance(f, bool):
            return f
    return None
