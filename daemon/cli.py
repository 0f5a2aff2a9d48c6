"""The single entry point ``acr``; subcommand groups live in daemon/commands/.

Each command module exposes ``register(subparsers)`` and sets ``func(args) -> int`` on its
parsers. Errors that users can cause are turned into one line on stderr here, in one place, with
the exit code daemon/exit_codes.py gives their class (docs/CLI.md); with ``--json`` the error is
also one JSON object on stdout. Anything else is a bug and is logged with its traceback at debug
level only.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Final

from acr.daemon import exit_codes
from acr.daemon.journal import configure_logging, stderr_line

_SERVICE: Final = "acr.daemon.commands.service"
# Each command and the module that registers it, in the order of ``acr --help``. A command named
# on the command line imports only its own module: the others bring OpenCV and SciPy, seconds of
# start-up that `acr status`, `acr abort` or `acr fleet status` have no use for. Help, or a word
# that is no command, imports them all (argparse then lists every command).
COMMANDS: Final = {
    "estimate": "acr.daemon.commands.estimate",     # acr estimate pose|changes
    "sim": "acr.daemon.commands.sim",               # acr sim run
    **dict.fromkeys(("daemon", "status", "inspect", "reference", "sites", "history", "abort", "clear-fault",
                     "twin", "demo"), _SERVICE),
    "config": "acr.daemon.commands.config",         # acr config check|timers|profile
    "camera": "acr.daemon.commands.camera",         # acr camera calibrate|board|twin-views
    "rig": "acr.daemon.commands.rig",               # acr rig status|positions|home|jog|move|capture
    "trigger": "acr.daemon.commands.rig",           # acr trigger ping
    "fleet": "acr.daemon.fleet.commands",           # acr fleet status|fetch
}
COMMAND_MODULES: Final = tuple(dict.fromkeys(COMMANDS.values()))

EXIT_USER_ERROR = exit_codes.USAGE
EXIT_INTERNAL_ERROR = exit_codes.INTERNAL


def version() -> str:
    """The installed distribution's version (pyproject.toml), or 'unknown' when run from a bare tree."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("acr")
    except PackageNotFoundError:
        return "unknown"


class _VersionAction(argparse.Action):
    """``--version``: the version is looked up only when asked for (importlib.metadata scans the
    installed distributions: ~0.04 s of every command's start otherwise)."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, default: str = argparse.SUPPRESS,
                 help: str = "show program's version number and exit") -> None:
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        print(f"acr {version()}")
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``command`` alone when it is one of COMMANDS, else of every command."""
    parser = argparse.ArgumentParser(prog="acr", description="i2ACR camera relocalization controller")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in (COMMANDS[command],) if command in COMMANDS else COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _user_error_types() -> tuple[type[BaseException], ...]:
    from acr.daemon.errors import DaemonError
    from acr.drivers.errors import DriverError
    from acr.estimation.errors import EstimationError

    return (EstimationError, DriverError, DaemonError)


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    parser = build_parser(next((w for w in words if not w.startswith("-")), None))
    args = parser.parse_args(argv)
    # the daemon logs at INFO to the journal (daemon/journal.py); commands at WARNING
    configure_logging(args.verbose, daemon=args.command == "daemon")
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_USER_ERROR
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()            # inside the try: a reader that left is seen here, not at exit
        return code
    except BrokenPipeError:
        if not _stdout_closed():
            raise
        return _quiet_after_closed_stdout()
    except _user_error_types() as exc:
        from .faults import exit_code_for

        code, kind = exit_code_for(exc)
        _json_error(args, kind, exc, code)
        print(stderr_line(f"acr: error: {exc}"), file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print(stderr_line("acr: interrupted", logging.WARNING), file=sys.stderr)
        return exit_codes.INTERRUPTED
    except Exception as exc:  # a bug: one line for the user, the traceback for the maintainer
        logging.getLogger("acr").debug("internal error", exc_info=True)
        _json_error(args, "internal", exc, EXIT_INTERNAL_ERROR)
        print(stderr_line(f"acr: internal error: {type(exc).__name__}: {exc} (run with -vv for the traceback)"),
              file=sys.stderr)
        return EXIT_INTERNAL_ERROR


def _stdout_closed() -> bool:
    """True when stdout is a pipe (or socket) whose reader has gone (`acr history | head -1`)."""
    import select

    try:
        fd = sys.stdout.fileno()
        p = select.poll()
        p.register(fd, select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))
    except (OSError, ValueError, AttributeError):      # no real stdout (in-process callers)
        return False


def _quiet_after_closed_stdout() -> int:
    """End as Unix tools do when their reader leaves: nothing on stderr, the SIGPIPE status.
    stdout is pointed at /dev/null so the interpreter's own flush at exit stays quiet too."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)
    return exit_codes.PIPE_CLOSED


def _json_error(args: argparse.Namespace, kind: str, exc: BaseException, code: int) -> None:
    """With --json, the error as one JSON object on stdout (scripts read stdout only)."""
    if not getattr(args, "json", False):
        return
    import json

    message = getattr(exc, "message", None) or str(exc)
    print(json.dumps({"ok": False, "error": kind, "message": message, "hint": getattr(exc, "hint", "") or "",
                      "exit_code": code}))


if __name__ == "__main__":
    sys.exit(main())
