"""JSON schemas of the LED stream's channels (DESIGN.md, Contracts): what the writer registers and tests validate."""

from __future__ import annotations

import json

LED_PROPERTY = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}

SPOTS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ocusim.Spots",
    "description": "One exposure of one camera: sub-pixel spots [u, v, flux, area]; u, v in px (mrcal: the centre "
                   "of the top-left pixel is (0, 0)), flux in background-subtracted counts, area in px; t in s at "
                   "mid-exposure.",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "minimum": 0},
        "t": {"type": "number"},
        "spots": {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 4,
                                             "maxItems": 4}},
    },
    "required": ["frame", "t", "spots"],
}

TRUTH_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ocusim.TruthLeds",
    "description": "Ground truth of a synthetic stream: LED positions in mm, rig frame; an LED that does not exist in "
                   "the frame is absent. 'visible' lists, per LED, the cameras that see it.",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "minimum": 0},
        "t": {"type": "number"},
        "leds": {"type": "object", "additionalProperties": LED_PROPERTY},
        "visible": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "integer"}}},
    },
    "required": ["frame", "t", "leds"],
}

# foxglove.CompressedImage in its JSON form (bytes as base64), so Foxglove shows the frames.
COMPRESSED_IMAGE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}


def schema_bytes(schema: dict) -> bytes:
    """The schema as the compact UTF-8 JSON an MCAP Schema record holds."""
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()
