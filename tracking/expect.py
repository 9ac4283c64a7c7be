"""A replay against an expected replay output: the replay test of a recorded stream (``ocusim replay --expect``).

The expected output is one that ``ocusim replay --out`` (or ``ocusim demo``'s ``poses.jsonl``) wrote: JSONL, one
record an exposure (DESIGN.md, Replay output), or the MCAP form's ``/tracking/leds``, ``/tracking/eye`` and
``/tracking/tools`` channels. Each replayed exposure is compared with the expected one of its frame number: the
exposure's time, each LED's position (within a distance), the cameras that placed it and how, the eye's rotation and
each instrument's axis (within an angle), its tip and depth (within the distance), and, where the expected record
holds them (the JSONL form), the spot counts, the missing cameras and the doubtful LEDs. ``residual_px`` is not
compared: it follows from the positions. Exposures expected but not replayed, and replayed but not expected, are
differences too.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from mechanical.settings import plural
from tracking.errors import TrackingError

__all__ = ["DEFAULT_TOLERANCE_DEG", "DEFAULT_TOLERANCE_MM", "Comparison", "ComparisonResult", "Difference",
           "ExpectError", "frame_ranges", "read_expected"]

DEFAULT_TOLERANCE_MM = 1e-3  # 1 µm: far below the tracker's noise, far above two machines' rounding
DEFAULT_TOLERANCE_DEG = 1e-3
T_TOLERANCE_S = 1e-9  # the stream's nanosecond stamps
KEPT = 50  # differences kept in full (every one is counted)
MCAP_CHANNELS = ("/tracking/leds", "/tracking/eye", "/tracking/tools")
# The fields the MCAP form holds; the JSONL form holds every field of the record.
MCAP_FIELDS = frozenset({"frame", "t", "leds", "views", "residual_px", "method", "eye_rotation", "tools"})
COUNTS = ("rejected_spots", "unmatched_spots", "missing_cameras")
# The fields every replay record holds, in either form (``residual_px`` too, but it is not compared).
REQUIRED = ("leds", "views", "method", "eye_rotation", "tools")
UNIT_TOLERANCE = 1e-6  # how far from 1 the length of a rotation (a quaternion) or an axis may be


class ExpectError(TrackingError):
    """An expected output that cannot be read or is not a replay output; the message names the file and where."""


@dataclass(frozen=True)
class Difference:
    """One difference: the exposure's ``frame``, the field (``leds.tool_tip``, ``method.eye_a``, ``eye_rotation``,
    ``tools.light.tip``, ``t`` ...) and what differs, in words. Exposures expected and not replayed, or replayed and
    not expected, are no :class:`Difference`: :class:`ComparisonResult` lists their frames."""

    frame: int
    what: str
    detail: str

    def to_json(self) -> dict:
        return {"frame": self.frame, "what": self.what, "detail": self.detail}

    def __str__(self) -> str:
        return f"frame {self.frame}: {self.what}: {self.detail}"


@dataclass
class ComparisonResult:
    """What a comparison found. ``equal``: every expected exposure replayed and no difference.

    ``differing_frames``: the compared exposures with a difference (each once, however many it has); ``by_field``
    and ``first`` count and keep their differences; ``not_replayed`` and ``not_expected``: the frames of the
    exposures that only one side holds (not among the differing ones)."""

    expected_file: str
    compared: int
    tolerance_mm: float
    tolerance_deg: float
    differing_frames: list[int] = field(default_factory=list)
    not_replayed: list[int] = field(default_factory=list)
    not_expected: list[int] = field(default_factory=list)
    by_field: dict[str, int] = field(default_factory=dict)
    first: list[Difference] = field(default_factory=list)
    worst_mm: float = 0.0
    worst_deg: float = 0.0

    @property
    def equal(self) -> bool:
        return not (self.differing_frames or self.not_replayed or self.not_expected)

    def to_json(self) -> dict:
        return {"expected": self.expected_file, "equal": self.equal, "compared": self.compared,
                "tolerance_mm": self.tolerance_mm, "tolerance_deg": self.tolerance_deg,
                "differing_frames": len(self.differing_frames),
                "first_differing_frame": self.differing_frames[0] if self.differing_frames else None,
                "not_replayed": frame_ranges(self.not_replayed), "not_expected": frame_ranges(self.not_expected),
                "by_field": dict(self.by_field), "first": [d.to_json() for d in self.first],
                "worst_mm": self.worst_mm, "worst_deg": self.worst_deg}

    def lines(self, most: int = 10) -> list[str]:
        """The comparison in words: one line of verdict, then up to ``most`` differences."""
        tol = f"positions within {self.tolerance_mm:g} mm, angles within {self.tolerance_deg:g}°"
        worst = f"worst {self.worst_mm:.3g} mm, {self.worst_deg:.3g}°"
        if self.equal:
            return [f"equal to {self.expected_file}: {plural(self.compared, 'exposure')}, {tol} ({worst})"]
        parts = []
        if self.differing_frames:
            kinds = ", ".join(f"{k} {n}" for k, n in sorted(self.by_field.items(), key=lambda kv: (-kv[1], kv[0])))
            parts.append(f"{len(self.differing_frames)} of {plural(self.compared, 'exposure')} differ (first at frame "
                         f"{self.differing_frames[0]}; {kinds})")
            if self.by_field.get("t", 0) == self.compared:
                parts.append("the time differs at every exposure compared: the expected output of another stream?")
        if self.not_replayed:
            parts.append(f"{len(self.not_replayed)} expected exposures not replayed (frames "
                         f"{frame_ranges(self.not_replayed)})")
        if self.not_expected:
            parts.append(f"{len(self.not_expected)} replayed exposures not expected (frames "
                         f"{frame_ranges(self.not_expected)})")
        if self.compared == 0:
            parts.append("no exposure in common: the expected output of another stream?")
        out = [f"differs from {self.expected_file} ({tol}; {worst}): " + "; ".join(parts)]
        shown = self.first[:most]
        out += [f"  {d}" for d in shown]
        total = sum(self.by_field.values())
        if total > len(shown):
            out.append(f"  ... {total - len(shown)} more (--json lists the first {KEPT})")
        return out


def frame_ranges(frames: list[int]) -> str:
    """``[1, 2, 3, 7]`` -> ``"1-3, 7"`` (a frame listed twice once)."""
    out: list[str] = []
    frames = sorted(set(frames))
    i = 0
    while i < len(frames):
        j = i
        while j + 1 < len(frames) and frames[j + 1] == frames[j] + 1:
            j += 1
        out.append(str(frames[i]) if i == j else f"{frames[i]}-{frames[j]}")
        i = j + 1
    return ", ".join(out)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _vector(x, n: int) -> bool:
    return isinstance(x, list) and len(x) == n and all(_finite(v) for v in x)


def _unit(x, n: int) -> bool:
    """``x`` a list of ``n`` finite numbers of length 1 (as a replay writes its rotations and axes: a zero or a
    subnormal one would compare equal to any, its angle being atan2(0, 0))."""
    return _vector(x, n) and abs(math.sqrt(math.fsum(v * v for v in x)) - 1.0) <= UNIT_TOLERANCE


def _whole(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def _check(rec, where: str) -> dict:
    """``rec`` as a replay record, or an :class:`ExpectError` naming ``where`` and the field."""
    if not isinstance(rec, dict):
        raise ExpectError(f"{where}: not a JSON object (a replay record is one a line)")
    frame = rec.get("frame")
    if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
        raise ExpectError(f"{where}: frame {frame!r}: must be a whole number >= 0")
    if not _finite(rec.get("t")):
        raise ExpectError(f"{where}: frame {frame}: t {rec.get('t')!r}: must be a finite number of seconds")
    for key in REQUIRED:
        if key not in rec:
            raise ExpectError(f"{where}: frame {frame}: no {key} (not a replay record?)")
    if not isinstance(rec["leds"], dict):
        raise ExpectError(f"{where}: frame {frame}: leds {rec['leds']!r}: must be an object")
    for name, p in rec["leds"].items():
        if p is not None and not _vector(p, 3):
            raise ExpectError(f"{where}: frame {frame}: leds.{name} {p!r}: must be null or [x, y, z] mm")
    q = rec.get("eye_rotation")
    if q is not None and not _unit(q, 4):
        raise ExpectError(f"{where}: frame {frame}: eye_rotation {q!r}: must be null or a unit quaternion "
                          "[w, x, y, z]")
    tools = rec["tools"]
    if not isinstance(tools, dict):
        raise ExpectError(f"{where}: frame {frame}: tools {tools!r}: must be an object")
    for name, pose in tools.items():
        if pose is None:
            continue
        if not (isinstance(pose, dict) and {"tip", "axis", "depth_mm"} <= set(pose)):
            raise ExpectError(f"{where}: frame {frame}: tools.{name}: must be null or "
                              "{\"tip\": [x, y, z], \"axis\": [x, y, z], \"depth_mm\": number | null}")
        for key, ok, what in (("tip", _vector(pose["tip"], 3), "[x, y, z] mm"),
                              ("axis", _unit(pose["axis"], 3), "a unit vector [x, y, z]"),
                              ("depth_mm", pose["depth_mm"] is None or _finite(pose["depth_mm"]), "null or a number")):
            if not ok:
                raise ExpectError(f"{where}: frame {frame}: tools.{name}.{key} {pose[key]!r}: must be {what}")
    for key, ok, what in (("views", lambda v: isinstance(v, list) and all(_whole(c) for c in v),
                           "a list of camera numbers"),
                          ("method", lambda v: v is None or isinstance(v, str), "a string or null")):
        if not isinstance(rec[key], dict):
            raise ExpectError(f"{where}: frame {frame}: {key} {rec[key]!r}: must be an object")
        for name, v in rec[key].items():
            if not ok(v):
                raise ExpectError(f"{where}: frame {frame}: {key}.{name} {v!r}: must be {what}")
    for key, ok, what in (("rejected_spots", _whole, "a whole number >= 0"),
                          ("unmatched_spots", _whole, "a whole number >= 0"),
                          ("missing_cameras", lambda v: isinstance(v, list) and all(_whole(c) for c in v),
                           "a list of camera numbers"),
                          ("doubtful", lambda v: isinstance(v, list) and all(isinstance(n, str) for n in v),
                           "a list of LED names")):
        if key in rec and not ok(rec[key]):
            raise ExpectError(f"{where}: frame {frame}: {key} {rec[key]!r}: must be {what}")
    return rec


def read_expected(path: str | Path) -> tuple[dict[int, bytes], frozenset[str] | None]:
    """The expected records of ``path`` by frame, each checked and kept as its JSON text (bytes: a tenth of the
    memory of the parsed record, which :class:`Comparison` parses again as it compares; 150,000 records, 10 minutes
    at 250 Hz, take about 200 MB so, 800 MB parsed), and the fields its form holds (None: every field, JSONL).

    Raises:
        ExpectError: a file that cannot be read, is not JSONL or MCAP replay output, holds a record that is not one
            (the line or message named), the same frame twice, or no record at all.
    """
    path = Path(path)
    if path.suffix not in (".jsonl", ".mcap"):
        raise ExpectError(f"--expect {path}: must be replay output, .jsonl or .mcap")
    try:
        out = _read_mcap(path) if path.suffix == ".mcap" else _read_jsonl(path)
    except OSError as e:
        raise ExpectError(f"--expect {path}: cannot be read: {e.strerror or e}") from e
    if not out:
        raise ExpectError(f"--expect {path}: holds no replay record" + (
            f" (no message on {', '.join(MCAP_CHANNELS)}: a recorded stream, not a replay's --out?)"
            if path.suffix == ".mcap" else ""))
    return out, (MCAP_FIELDS if path.suffix == ".mcap" else None)


def _read_jsonl(path: Path) -> dict[int, bytes]:
    out: dict[int, bytes] = {}
    first: dict[int, int] = {}
    with path.open("rb") as f:
        for n, raw in enumerate(f, 1):
            where = f"--expect {path}, line {n}"
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise ExpectError(f"{where}: not UTF-8 text (byte {e.start} of the line)") from e
            if not text.strip():
                continue
            try:
                rec = json.loads(text)
            except json.JSONDecodeError as e:
                cut = ("; the file ends in the middle of this line, without its newline: cut off (a demo or a "
                       "replay interrupted, or still writing?)" if not raw.endswith(b"\n") else "")
                raise ExpectError(f"{where}: not JSON ({e.msg} at column {e.colno}){cut}") from e
            rec = _check(rec, where)
            if rec["frame"] in out:
                raise ExpectError(f"{where}: frame {rec['frame']} again (first on line {first[rec['frame']]})")
            out[rec["frame"]] = raw.strip()
            first[rec["frame"]] = n
    return out


def _read_mcap(path: Path) -> dict[int, bytes]:
    """The MCAP form through the stream reader (:func:`tracking.stream.scan_stream`), which reads every intact chunk
    of a damaged file: an expected output with any damage is refused, as a comparison needs all of it."""
    from tracking.stream import ScanResult, StreamError, scan_stream

    parts: dict[int, dict] = {}  # frames with some of their three messages
    out: dict[int, bytes] = {}
    scan = ScanResult()
    keys = dict(zip(MCAP_CHANNELS, ("leds", "eye_rotation", "tools"), strict=True))
    try:
        for topic, _, body in scan_stream(path, scan):
            if topic not in MCAP_CHANNELS:
                continue
            frame = body.get("frame") if isinstance(body, dict) else None
            if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
                raise ExpectError(f"--expect {path}: {topic}: a message with frame {frame!r}: must be a whole "
                                  "number >= 0 (not a replay output?)")
            if frame in out:
                raise ExpectError(f"--expect {path}: {topic}: frame {frame} again")
            rec = parts.setdefault(frame, {})
            if any(k in rec for k in body if k not in ("frame", "t")):
                raise ExpectError(f"--expect {path}: {topic}: frame {frame} again")
            if "t" in rec and rec["t"] != body.get("t"):  # one exposure's three messages share its time
                raise ExpectError(f"--expect {path}: {topic}: frame {frame} at t = {body.get('t')!r} s, its other "
                                  f"channels' at {rec['t']!r} s")
            rec.update(body)
            if all(k in rec for k in keys.values()):
                out[frame] = json.dumps(_check(parts.pop(frame), f"--expect {path}"),
                                        separators=(",", ":")).encode()
    except StreamError as e:
        raise ExpectError(f"--expect {e}") from e
    if scan.damage or scan.bad_messages or not scan.complete:
        what = (f"damaged at byte {scan.damage[0].start}" if scan.damage else
                f"{len(scan.bad_messages)} malformed messages" if scan.bad_messages else "cut off (no footer)")
        raise ExpectError(f"--expect {path}: {what}: a comparison needs the whole expected output "
                          "(ocusim stream recover can save what is intact)")
    for frame, rec in parts.items():
        missing = [c for c, k in keys.items() if k not in rec]
        raise ExpectError(f"--expect {path}: frame {frame}: no message on {', '.join(missing)}")
    return out


def _angle_deg(a, b) -> float:
    """The angle between two directions, degrees (0 for equal ones: atan2 of the cross and dot products, exact
    where acos of a cosine near 1 is not). Plain floats: numpy's calls cost more than the arithmetic of three."""
    (a0, a1, a2), (b0, b1, b2) = a, b
    cross = math.hypot(a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)
    return math.degrees(math.atan2(cross, a0 * b0 + a1 * b1 + a2 * b2))


def _rotation_deg(q, r) -> float:
    """The angle of the rotation between two unit quaternions (q and -q are one rotation), degrees (0 for equal
    ones): twice their angle apart in 4D, which is four times atan2(|q - r|, |q + r|) (|q - r| = 2 sin(a/2) and
    |q + r| = 2 cos(a/2) for an angle a apart)."""
    nq, nr = math.hypot(*q), math.hypot(*r)
    q = [v / nq for v in q]
    r = [v / nr for v in r]
    if sum(x * y for x, y in zip(q, r, strict=True)) < 0:
        r = [-v for v in r]
    return math.degrees(4.0 * math.atan2(math.dist(q, r), math.hypot(*(x + y for x, y in zip(q, r, strict=True)))))


def _depth(d) -> str:
    return "none" if d is None else f"{d:.4f} mm"


def _mm(p) -> str:
    return "[" + ", ".join(f"{v:.4f}" for v in p) + "]"


class Comparison:
    """Replayed records compared, as they come, with the expected ones (:func:`read_expected`).

    Args:
        expected: frame -> expected record (a checked one, or its JSON text as :func:`read_expected` keeps it).
        fields: the fields the expected form holds (None: all).
        expected_file: its name, for the result.
        tolerance_mm: the largest distance between positions (LEDs, tips) and depths taken as equal (>= 0).
        tolerance_deg: the largest angle between rotations (the eye) and directions (instrument axes), degrees.
    """

    def __init__(self, expected: dict[int, dict | bytes], fields: frozenset[str] | None, expected_file: str,
                 tolerance_mm: float = DEFAULT_TOLERANCE_MM, tolerance_deg: float = DEFAULT_TOLERANCE_DEG):
        if not (tolerance_mm >= 0 and math.isfinite(tolerance_mm)):
            raise ValueError(f"tolerance_mm {tolerance_mm}: must be >= 0 and finite")
        if not (tolerance_deg >= 0 and math.isfinite(tolerance_deg)):
            raise ValueError(f"tolerance_deg {tolerance_deg}: must be >= 0 and finite")
        self.expected = expected
        self.fields = fields
        self.seen: set[int] = set()
        self.result = ComparisonResult(str(expected_file), 0, tolerance_mm, tolerance_deg)

    def _has(self, key: str, exp: dict) -> bool:
        return key in exp if self.fields is None else key in self.fields

    def _differ(self, frame: int, what: str, detail: str) -> None:
        r = self.result
        key = what.split(".", 1)[0] if what.startswith(("leds.", "method.", "views.")) else what
        r.by_field[key] = r.by_field.get(key, 0) + 1
        if not r.differing_frames or r.differing_frames[-1] != frame:
            r.differing_frames.append(frame)
        if len(r.first) < KEPT:
            r.first.append(Difference(frame, what, detail))

    def _distance(self, frame: int, what: str, got, exp) -> None:
        if got is None and exp is None:
            return
        if got is None or exp is None:
            self._differ(frame, what, f"expected at {_mm(exp)} mm, not placed" if got is None else
                         f"placed at {_mm(got)} mm, expected not placed")
            return
        d = math.dist(got, exp)
        if not d <= self.result.tolerance_mm:  # NaN differs
            self._differ(frame, what, f"{d:.4g} mm from the expected {_mm(exp)}")
        self.result.worst_mm = _worst(self.result.worst_mm, d)

    def _angle(self, frame: int, what: str, deg: float) -> None:
        self.result.worst_deg = _worst(self.result.worst_deg, deg)
        if not deg <= self.result.tolerance_deg:  # NaN differs
            self._differ(frame, what, f"{deg:.4g}° from the expected")

    def _names(self, frame: int, what: str, got: dict, exp: dict) -> list[str]:
        """The names both records hold; one that only one names (another rig, a record edited) is a difference."""
        for name in sorted(set(exp) - set(got)):
            self._differ(frame, f"{what}.{name}", "in the expected output, not in the replay's (another rig?)")
        for name in sorted(set(got) - set(exp)):
            self._differ(frame, f"{what}.{name}", "in the replay's output, not in the expected (another rig?)")
        return sorted(set(exp) & set(got))

    def add(self, got: dict) -> None:
        """Compare one replayed record (``TrackedFrame.to_json()``)."""
        frame = got["frame"]
        exp = self.expected.get(frame)
        if exp is None:
            self.result.not_expected.append(frame)
            return
        if isinstance(exp, bytes | str):
            exp = json.loads(exp)
        self.seen.add(frame)
        self.result.compared += 1
        if not abs(got["t"] - exp["t"]) <= T_TOLERANCE_S:
            self._differ(frame, "t", f"{got['t']!r} s, expected {exp['t']!r} s (another stream?)")
        for name in self._names(frame, "leds", got["leds"], exp["leds"]):
            self._distance(frame, f"leds.{name}", got["leds"][name], exp["leds"][name])
        for key in ("method", "views"):
            if self._has(key, exp):
                e, g = exp.get(key, {}), got.get(key, {})
                # an LED only one side names is a difference of leds already (_names): not counted again here
                for name in sorted((set(e) | set(g)) & set(exp["leds"]) & set(got["leds"])):
                    if e.get(name) != g.get(name):
                        self._differ(frame, f"{key}.{name}", f"{g.get(name)!r}, expected {e.get(name)!r}")
        if self._has("eye_rotation", exp):
            q, e = got.get("eye_rotation"), exp.get("eye_rotation")
            if (q is None) != (e is None):
                self._differ(frame, "eye_rotation", "not tracked, expected tracked" if q is None else
                             "tracked, expected not tracked")
            elif q is not None:
                self._angle(frame, "eye_rotation", _rotation_deg(q, e))
        if self._has("tools", exp):
            e_tools, g_tools = exp.get("tools", {}), got.get("tools", {})
            for name in self._names(frame, "tools", g_tools, e_tools):
                g, e = g_tools[name], e_tools[name]
                if (g is None) != (e is None):
                    self._differ(frame, f"tools.{name}", "not placed, expected placed" if g is None else
                                 "placed, expected not placed")
                    continue
                if g is None:
                    continue
                self._distance(frame, f"tools.{name}.tip", g["tip"], e["tip"])
                self._angle(frame, f"tools.{name}.axis", _angle_deg(g["axis"], e["axis"]))
                gd, ed = g.get("depth_mm"), e.get("depth_mm")
                apart = None if gd is None or ed is None else abs(gd - ed)
                if apart is not None:
                    self.result.worst_mm = _worst(self.result.worst_mm, apart)
                if (gd is None) != (ed is None) or (apart is not None and not apart <= self.result.tolerance_mm):
                    self._differ(frame, f"tools.{name}.depth_mm",
                                 f"{_depth(gd)}, expected {_depth(ed)}"
                                 + (f" ({apart:.4g} mm apart)" if apart is not None else ""))
        for key in COUNTS:
            if self._has(key, exp) and got.get(key) != exp.get(key):
                self._differ(frame, key, f"{got.get(key)!r}, expected {exp.get(key)!r}")
        if self.fields is None and sorted(got.get("doubtful", [])) != sorted(exp.get("doubtful", [])):
            self._differ(frame, "doubtful", f"{got.get('doubtful', [])!r}, expected {exp.get('doubtful', [])!r}")

    def finish(self) -> ComparisonResult:
        """The result, with the expected exposures that were not replayed."""
        self.result.not_replayed = sorted(set(self.expected) - self.seen)
        return self.result


def _worst(worst: float, x: float) -> float:
    """The larger (a NaN, a replayed figure that is no number, is a difference but no figure: JSON has none)."""
    return worst if math.isnan(x) else max(worst, float(x))
