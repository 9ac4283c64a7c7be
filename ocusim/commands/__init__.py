"""The commands of the ``ocusim`` command line, one module each; each has ``add_parser(sub)`` and
``run(args, argv) -> exit code``. Nothing heavy is imported before the arguments are parsed."""

COMMANDS = ("demo", "record", "replay", "bench", "calibrate", "stream", "rig")

__all__ = ["COMMANDS"]
