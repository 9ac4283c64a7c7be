"""How the commands that read streams report damage: each damaged byte range with what it held, the malformed
messages skipped (the one error line a damaged input ends with is :func:`tracking.stream.damage_summary`)."""

from __future__ import annotations

from tracking.mcapscan import Damage

__all__ = ["damage_lines", "damage_to_json"]

# malformed messages listed one by one in the text report (all of them are in --json)
SHOW_BAD = 10


def damage_to_json(damage: list[Damage], bad_messages: list) -> dict:
    """The damage and skipped messages as plain JSON."""
    return {"damage": [{"start_byte": d.start, "end_byte": d.end, "what": d.what, "name": d.name, "reason": d.reason,
                        "contents_known": d.known, "lost": {k: len(v) for k, v in sorted(d.lost.items())}}
                       for d in damage],
            "bad_messages": [b.to_json() for b in bad_messages]}


def damage_lines(damage: list[dict], bad_messages: list[dict]) -> list[str]:
    """Readable lines: one a damaged range (from :func:`tracking.stream.stream_info`'s ``damage`` entries), then the
    skipped messages (the first :data:`SHOW_BAD`)."""
    out = []
    for d in damage:
        frames = d.get("frames")
        lost = f"; it held frames {frames[0]}-{frames[1]}" if frames else ""
        out.append(f"damaged: {d['describe']}{lost}")
    for b in bad_messages[:SHOW_BAD]:
        frame = "" if b["frame"] is None else f" frame {b['frame']}"
        out.append(f"skipped: {b['topic']}{frame} at t = {b['t']:.4f} s (chunk at byte {b['at_byte']}): {b['reason']}")
    if len(bad_messages) > SHOW_BAD:
        out.append(f"skipped: {len(bad_messages) - SHOW_BAD} more malformed messages (--json lists them all)")
    return out
