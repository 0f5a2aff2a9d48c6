"""The one vocabulary of error kinds: each kind's wire name, the daemon state a job that fails
with it leaves, its journal priority and the CLI's exit code.

``daemon/faults.py`` maps error classes to these kinds; ``daemon/exit_codes.py`` reads the exit
code from here; docs/CLI.md's "Error kinds" table is generated from this enum
(``python -m acr.daemon.error_kinds``) and checked against it by tests/test_cli_contract.py.
"""
from __future__ import annotations

import enum
import logging

from . import exit_codes as ec
from .states import DaemonState

_IDLE, _FAULT = DaemonState.IDLE, DaemonState.FAULT


class ErrorKind(enum.Enum):
    """``value``: the machine-readable name on the socket and in ``--json`` errors."""

    # refused before anything moved: the rig is where it was
    REQUEST = ("request", _IDLE, logging.WARNING, ec.USAGE)
    LIMIT = ("limit", _IDLE, logging.WARNING, ec.USAGE)
    UNSUPPORTED = ("unsupported", _IDLE, logging.WARNING, ec.USAGE)
    ESTIMATION_INPUT = ("estimation_input", _IDLE, logging.WARNING, ec.USAGE)
    NOT_FOUND = ("not_found", _IDLE, logging.WARNING, ec.NOT_FOUND)
    EXISTS = ("exists", _IDLE, logging.WARNING, ec.EXISTS)
    BUSY = ("busy", _IDLE, logging.WARNING, ec.BUSY)
    NOT_RUNNING = ("not_running", _IDLE, logging.WARNING, ec.NOT_RUNNING)   # client side only
    # the machine needs a person: the daemon enters FAULT until `acr clear-fault`
    FAULT = ("fault", _FAULT, logging.ERROR, ec.FAULT)
    MOTION_TIMEOUT = ("motion_timeout", _FAULT, logging.ERROR, ec.FAULT)
    DEVICE_FAULT = ("device_fault", _FAULT, logging.ERROR, ec.FAULT)
    COMMUNICATION = ("communication", _FAULT, logging.ERROR, ec.FAULT)
    CAPTURE = ("capture", _FAULT, logging.ERROR, ec.FAULT)
    FIRMWARE = ("firmware", _FAULT, logging.ERROR, ec.FAULT)
    DRIVER = ("driver", _FAULT, logging.ERROR, ec.FAULT)
    CONFIG = ("config", _FAULT, logging.ERROR, ec.CONFIG)
    DRIVER_CONFIG = ("driver_config", _FAULT, logging.ERROR, ec.CONFIG)
    INTERNAL = ("internal", _FAULT, logging.CRITICAL, ec.INTERNAL)
    # the work ran and failed; the rig is fine
    TOO_FEW_FEATURES = ("too_few_features", _IDLE, logging.ERROR, ec.FAILED)
    DEGENERATE = ("degenerate", _IDLE, logging.ERROR, ec.FAILED)
    ESTIMATION = ("estimation", _IDLE, logging.ERROR, ec.FAILED)
    ABORTED = ("aborted", _IDLE, logging.WARNING, ec.FAILED)
    # a commissioning request's own short --timeout-s ran out (daemon/rig_control.py own_deadline)
    DEADLINE = ("deadline", _IDLE, logging.WARNING, ec.FAILED)
    CORRUPT_BUNDLE = ("corrupt_bundle", _IDLE, logging.ERROR, ec.FAILED)
    STORE = ("store", _IDLE, logging.ERROR, ec.FAILED)
    DISK = ("disk", _IDLE, logging.ERROR, ec.FAILED)
    DAEMON = ("daemon", _IDLE, logging.ERROR, ec.FAILED)

    def __new__(cls, name: str, state: DaemonState, log_level: int, exit_code: int) -> "ErrorKind":
        member = object.__new__(cls)
        member._value_ = name
        member.state = state              # the state a job failing with this kind leaves
        member.log_level = log_level      # stdlib level; the journal priority follows (daemon/journal.py)
        member.exit_code = exit_code
        return member

    @classmethod
    def named(cls, name: str) -> "ErrorKind":
        """The kind of a wire name; an unknown name (a newer daemon's) counts as DAEMON."""
        try:
            return cls(name)
        except ValueError:
            return cls.DAEMON


def markdown_table() -> str:
    """docs/CLI.md's "Error kinds" table."""
    from .journal import syslog_priority

    rows = ["| kind | exit code | meaning | a failing job leaves the daemon | journal priority |",
            "| --- | --- | --- | --- | --- |"]
    rows += [f"| `{k.value}` | {k.exit_code} | {ec.MEANING[k.exit_code]} | {k.state.value} | "
             f"{syslog_priority(k.log_level)} ({logging.getLevelName(k.log_level).lower()}) |" for k in ErrorKind]
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(markdown_table(), end="")
