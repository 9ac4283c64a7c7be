"""The ``ocusim`` command line: parses the arguments and dispatches to ``ocusim.commands``; catches the project's
errors once and prints each as one line. Arguments are parsed before anything heavy is imported, so ``--help`` is
instant."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from ocusim.commands import COMMANDS
from ocusim.commands.common import EXIT_INTERRUPTED, EXIT_USAGE, VERSION, CliError
from ocusim.interrupts import StopSignal, stop_line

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
        from ocusim.interrupts import catch_signals, raise_stop, relay_sigint, restore_signals

        # SIGTERM and SIGHUP stop the command from its first line as Ctrl-C does (raised as StopSignal, every
        # clean-up run: a session file being started is deleted, the children stopped), until a run's own handlers
        # make them a stop request at a tick's end (ocusim.session); one the command was started ignoring (nohup)
        # stays ignored. Installed before the relay, put back after it: a signal still pending as the relay ends
        # is delivered to them.
        old = catch_signals(dict.fromkeys((signal.SIGTERM, signal.SIGHUP), raise_stop()))
        try:
            # mrcal's calls set SIGINT to its default while each runs: a Ctrl-C landing in one would kill the
            # process with its files unfinished; taken by a thread of its own, it always reaches the command, with
            # its sender (ocusim.interrupts)
            relay = relay_sigint()
            with relay:
                return command.run(args, argv)
        finally:
            restore_signals(old)
    except CliError as e:
        print(f"ocusim: error: {e}", file=sys.stderr)
        return e.code
    except OcusimError as e:
        print(f"ocusim: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        # a SIGINT sent by a process (not a terminal's Ctrl-C) is named: an interrupt nobody asked for is traced
        sender = relay.senders.get(signal.SIGINT) if relay is not None else None
        print(stop_line(signal.SIGINT, sender), file=sys.stderr)
        return EXIT_INTERRUPTED
    except StopSignal as e:
        print(stop_line(e.signum, e.sender), file=sys.stderr)  # "ocusim: terminated (SIGTERM from process ...)"
        return 128 + e.signum
    except BrokenPipeError:
        # the reader of stdout went away (`ocusim rig check ... | head -2`) in a command that does not end its
        # output quietly itself (ocusim.commands.common.print_lines): as print_lines does, exit 1, stdout pointed at
        # /dev/null so that the interpreter's last flush does not fail too, and no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
