"""How the commands that read streams report damage: each damaged byte range with what it held, the malformed
messages skipped (the one error line a damaged input ends with is :func:`tracking.stream.damage_summary`)."""

from __future__ import annotations

__all__ = ["damage_lines"]

# malformed messages listed one by one in the text report (all of them are in --json)
SHOW_BAD = 10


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
