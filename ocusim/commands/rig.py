"""``ocusim rig export|check``: the rig description, and what each of its cameras sees at rest."""

from __future__ import annotations

import argparse
from pathlib import Path

from ocusim.commands.common import EXIT_USAGE, CliError, check_output, output_error

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim rig``."""
    rig = sub.add_parser("rig", help="the rig description", description="Work with rig descriptions.")
    rsub = rig.add_subparsers(dest="rig_command", metavar="export|check")
    export = rsub.add_parser("export", help="write the built-in rig.toml and camera models",
                             description="Write the built-in rig.toml and its three mrcal camera models into DIR.")
    export.add_argument("dir", type=Path, help="output folder")
    export.add_argument("--force", action="store_true", help="overwrite an existing rig.toml and camera models")
    check = rsub.add_parser("check", help="load a rig.toml and its camera models, and report",
                            description="Load and check a rig.toml and the camera models it names, and say per camera "
                                        "where the eye centre and the equator LEDs land at rest; exit 1 where fewer "
                                        "than two cameras see the eye centre.")
    check.add_argument("file", type=Path, help="the rig.toml")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim rig ACTION``."""
    from mechanical.rig import default_rig

    if args.rig_command == "export":
        rig = default_rig()
        # The folder may hold other files (a project's own); only the files written here must be new (or --force).
        check_output(args.dir, True, "rig export", folder=True)
        files = [args.dir / "rig.toml", *(args.dir / rel for rel in rig.camera_model_texts())]
        for f in files:
            check_output(f, args.force, "rig export", parents=True)  # cameras/ is the export's own
        try:
            rig.save(args.dir)
        except OSError as e:
            raise output_error(e, args.dir, "rig export") from e
        for f in files:
            print(f)
        return 0
    if args.rig_command == "check":
        return _check(args.file)
    raise CliError("ocusim rig: give an action (export, check); see ocusim rig --help", EXIT_USAGE)


def _check(path: Path) -> int:
    """Load the rig (every key and model checked), then say per camera where the eye centre and the equator LEDs land
    at rest; fail, one line a blind camera on stderr, where fewer than two cameras see the eye centre."""
    import sys

    from mechanical.rig import camera_views, load_rig, view_problems

    rig = load_rig(path, require_views=False)
    views = camera_views(rig)
    problems = view_problems(rig, views)
    cams = ", ".join(f"{c.name} {c.imagersize[0]}x{c.imagersize[1]} {c.model.intrinsics()[0]}" for c in rig.cameras)
    seeing = sum(v.sees_eye for v in views)
    head = "ok" if not problems else "cannot track"
    print(f"{path}: {head}: eye radius {rig.eye_radius_mm} mm, {len(rig.cameras)} cameras ({cams}), "
          f"instruments {', '.join(rig.instruments)}; {seeing} of {len(views)} cameras see the eye centre at rest")
    for v in views:
        where = "; ".join(f"{'eye centre' if name == 'eye_center' else name} {p.describe(v.imagersize)}"
                          for name, p in v.points.items())
        print(f"  {v.name}: {where}")
    for line in problems:
        print(f"ocusim: error: {line}", file=sys.stderr)
    return 1 if problems else 0
