"""``ocusim rig export|check``: the rig description."""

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
                            description="Load and check a rig.toml and the camera models it names.")
    check.add_argument("file", type=Path, help="the rig.toml")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim rig ACTION``."""
    from mechanical.rig import default_rig, load_rig

    if args.rig_command == "export":
        rig = default_rig()
        # The folder may hold other files (a project's own); only the files written here must be new (or --force).
        check_output(args.dir, True, "rig export", folder=True)
        files = [args.dir / "rig.toml", *(args.dir / rel for rel in rig.camera_model_texts())]
        for f in files:
            check_output(f, args.force, "rig export")
        try:
            rig.save(args.dir)
        except OSError as e:
            raise output_error(e, args.dir, "rig export") from e
        for f in files:
            print(f)
        return 0
    if args.rig_command == "check":
        rig = load_rig(args.file)
        cams = ", ".join(f"{c.name} {c.imagersize[0]}x{c.imagersize[1]} {c.model.intrinsics()[0]}"
                         for c in rig.cameras)
        print(f"{args.file}: ok: eye radius {rig.eye_radius_mm} mm, {len(rig.cameras)} cameras ({cams}), "
              f"instruments {', '.join(rig.instruments)}")
        return 0
    raise CliError("ocusim rig: give an action (export, check); see ocusim rig --help", EXIT_USAGE)
