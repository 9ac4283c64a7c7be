"""The ``ocusim`` command line: parses the arguments and dispatches to ``ocusim.commands``; catches the project's
errors once and prints each as one line. Arguments are parsed before anything heavy is imported, so ``--help`` is
instant."""

from __future__ import annotations

import argparse
import importlib
import sys

from ocusim.commands import COMMANDS
from ocusim.commands.common import EXIT_INTERRUPTED, EXIT_USAGE, VERSION, CliError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ocusim",
        description="ocusim: an open-source eye-surgery training simulator (vitrectomy with optical tracking, "
                    "retinal laser photocoagulation). Lengths in mm, times in s, rig frame unless said.",
    )
    p.add_argument("--version", action="version", version=f"ocusim {VERSION}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"ocusim.commands.{name}").add_parser(sub)
    return p


# Commands whose Ctrl-C mrcal's own SIGINT reset should keep ending at once: a long calibration solve is cut short
# by it (the process ends, as mrcal intends), where every other command stops at its own pace with finished files.
NATIVE_SIGINT = frozenset({"calibrate"})


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 ok, 1 error, 2 usage, 129/130/143 stopped by a signal)."""
    from mechanical.errors import OcusimError

    argv = sys.argv[1:] if argv is None else argv
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    relay = None
    try:
        command = importlib.import_module(f"ocusim.commands.{args.command}")
        if args.command in NATIVE_SIGINT:
            return command.run(args, argv)
        from ocusim.interrupts import relay_sigint

        # mrcal's calls set SIGINT to its default while each runs: a Ctrl-C landing in one would kill the process
        # with its files unfinished; taken by a thread of its own, it always reaches the command (ocusim.interrupts)
        relay = relay_sigint()
        with relay:
            return command.run(args, argv)
    except CliError as e:
        print(f"ocusim: error: {e}", file=sys.stderr)
        return e.code
    except OcusimError as e:
        print(f"ocusim: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        # a SIGINT sent by a process (not a terminal's Ctrl-C) is named: an interrupt nobody asked for is traced
        sender = relay.sender if relay is not None else None
        print("ocusim: interrupted" + (f" (SIGINT from {sender})" if sender else ""), file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
