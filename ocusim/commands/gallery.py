"""``ocusim gallery --out DIR``: the microscope's fixed set of views (:func:`render.gallery.gallery`) as PNGs and
one HTML page, so that a change to the renderer can be compared side by side."""

from __future__ import annotations

import argparse
import html
import json
from pathlib import Path

from ocusim.commands.common import EXIT_USAGE, CliError, check_output, stamp

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim gallery``."""
    p = sub.add_parser("gallery", help="render a fixed set of microscope views into one HTML page",
                       description="Render the microscope's fixed set of views (each viewing system, the light "
                                   "pipes and the chandelier, a peel before and after, the ILM unstained and "
                                   "stained, contact damage, the stained vitreous, the depth of field) as stereo "
                                   "pairs into DIR/index.html and one PNG a view.")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (new or empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a folder that is not empty")
    p.add_argument("--size", default="640x480", metavar="WxH",
                   help="per-eye size WxH, px (16..4096 each; default 640x480)")
    p.add_argument("--texture-px", type=int, default=2048, choices=(512, 1024, 2048),
                   help="the retina texture's side, px (default 2048)")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError as e:
        raise CliError(f"--size {text!r}: expected WxH, e.g. 640x480", EXIT_USAGE) from e
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise CliError(f"--size {text}: each side must be in [16, 4096] px", EXIT_USAGE)
    return w, h


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim gallery``: the views, their PNGs and the page; prints the page's path."""
    w, h = _size(args.size)
    out = check_output(args.out, args.force, "--out", folder=True)
    from mechanical.rig import default_rig
    from render import ensure_offscreen_platform

    ensure_offscreen_platform()
    from ocusim.stages.slitlamp_view import gallery_views
    from render.gallery import gallery
    from render.sinks import side_by_side, write_png

    rig = default_rig()
    views = gallery(rig, w, h, args.texture_px) + gallery_views(rig, w, h, args.texture_px)
    made = stamp(argv)
    rows = []
    for i, v in enumerate(views):
        name = f"{i:02d}_{v.name}.png"
        write_png(out / name, side_by_side({"left": v.left, "right": v.right}))
        rows.append(f'<figure><img src="{name}" width="{2 * w}" height="{h}" alt="{html.escape(v.name)}">'
                    f"<figcaption>{i:02d} {html.escape(v.caption)} (left, right)</figcaption></figure>")
    page = ("<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>ocusim gallery</title>\n"
            f"<meta name=\"ocusim\" content=\"{html.escape(json.dumps(made))}\">\n"
            "<style>body{background:#111;color:#ddd;font-family:sans-serif}figure{margin:1em 0}"
            "img{display:block;max-width:100%;height:auto}</style></head><body>\n"
            f"<h1>ocusim gallery</h1><p>{html.escape(made['command'])} (ocusim {made['version']}), {w}x{h} per eye"
            "</p>\n" + "\n".join(rows) + "\n</body></html>\n")
    (out / "index.html").write_text(page)
    print(out / "index.html")
    return 0
