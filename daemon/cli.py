"""The single entry point ``acr``; subcommand groups live in daemon/commands/.

Each command module exposes ``register(subparsers)`` and sets ``func(args) -> int`` on its
parsers. Errors that users can cause are turned into one line on stderr and exit code 2 here,
in one place; anything else is a bug and is logged with its traceback at debug level only.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from daemon.journal import configure_logging

# Order is the order of ``acr --help``.
COMMAND_MODULES = (
    "daemon.commands.estimate",   # acr estimate pose
    "daemon.commands.sim",        # acr sim run
    "daemon.commands.service",    # acr daemon / status / inspect / reference / sites / history / abort / demo
    "daemon.commands.camera",     # acr camera calibrate|board
    "daemon.commands.rig",        # acr rig status|positions|home|jog|move|capture, acr trigger ping
)

EXIT_USER_ERROR = 2
EXIT_INTERNAL_ERROR = 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="acr", description="i2ACR camera relocalization controller")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _user_error_types() -> tuple[type[BaseException], ...]:
    from daemon.errors import DaemonError
    from drivers.errors import DriverError
    from estimation.errors import EstimationError

    return (EstimationError, DriverError, DaemonError)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # the daemon logs at INFO to the journal (daemon/journal.py); commands at WARNING
    configure_logging(args.verbose, daemon=args.command == "daemon")
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_USER_ERROR
    try:
        return int(args.func(args) or 0)
    except _user_error_types() as exc:
        print(f"acr: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("acr: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line for the user, the traceback for the maintainer
        logging.getLogger("acr").debug("internal error", exc_info=True)
        print(f"acr: internal error: {type(exc).__name__}: {exc} (run with -vv for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":
    sys.exit(main())
