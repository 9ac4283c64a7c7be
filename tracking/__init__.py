"""tracking: spot detection, LED correspondence, triangulation, eye and instrument poses, filtering; LED streams,
replay and live cameras.

The public API, by name (``from tracking import Tracker, detect_spots``); each name is imported from its module on
first use (PEP 562), so that ``import tracking`` stays light (no torch, no mrcal, no OpenCV until a name needs them).
"""

from __future__ import annotations

from mechanical.lazy import lazy_exports

# name -> the module that defines it
_EXPORTS = {
    "TrackingError": "tracking.errors", "MissingExtraError": "tracking.errors",
    "SPOT_COLUMNS": "tracking.spots", "estimate_background": "tracking.spots",
    "detection_threshold": "tracking.spots", "detect_spots": "tracking.spots", "fit_gaussian": "tracking.spots",
    "detect_spots_batch": "tracking.spots_torch",
    "Candidate": "tracking.correspond", "associate": "tracking.correspond", "acquire": "tracking.correspond",
    "label": "tracking.correspond",
    "METHOD_NONE": "tracking.triangulate", "METHOD_PAIR": "tracking.triangulate",
    "METHOD_REFINED": "tracking.triangulate", "METHOD_SPHERE": "tracking.triangulate",
    "Triangulation": "tracking.triangulate", "Triangulator": "tracking.triangulate",
    "triangulate_ml": "tracking.triangulate",
    "ToolPose": "tracking.poses", "eye_rotation": "tracking.poses", "eye_rotation_batch": "tracking.poses",
    "tool_pose": "tracking.poses", "quaternion": "tracking.poses",
    "OneEuro": "tracking.filter",
    "TrackedFrame": "tracking.tracker", "Tracker": "tracking.tracker",
    "RIG_ATTACHMENT": "tracking.stream", "StreamError": "tracking.stream", "StreamWriter": "tracking.stream",
    "ScanResult": "tracking.stream", "scan_stream": "tracking.stream", "stream_info": "tracking.stream",
    "BadMessage": "tracking.stream", "Recovered": "tracking.stream", "recover_stream": "tracking.stream",
    "damage_report": "tracking.stream", "damage_summary": "tracking.stream",
    "Damage": "tracking.mcapscan", "RawMessage": "tracking.mcapscan", "Walk": "tracking.mcapscan",
    "walk": "tracking.mcapscan",
    "Check": "tracking.messages", "Malformed": "tracking.messages", "check_for": "tracking.messages",
    "check_image": "tracking.messages", "check_object": "tracking.messages", "check_spots": "tracking.messages",
    "check_truth": "tracking.messages", "frame_of": "tracking.messages",
    "StreamFrame": "tracking.replay", "ReplayResult": "tracking.replay", "TruthError": "tracking.replay",
    "rig_from_stream": "tracking.replay", "read_frames": "tracking.replay", "replay": "tracking.replay",
    "CaptureError": "tracking.live", "LiveFrame": "tracking.live", "CameraSources": "tracking.live",
    "SPOTS_SCHEMA": "tracking.schemas", "TRUTH_SCHEMA": "tracking.schemas",
    "COMPRESSED_IMAGE_SCHEMA": "tracking.schemas", "schema_bytes": "tracking.schemas",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
