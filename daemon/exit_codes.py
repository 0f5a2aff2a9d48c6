"""The exit codes of ``acr`` (documented in docs/CLI.md), decided in one place.

Which code an error gets is decided by its kind (daemon/error_kinds.py, the one vocabulary) and
an exception's kind by daemon/faults.py (``exit_code_for``).
"""
from __future__ import annotations

from typing import Final

OK: Final = 0
NOT_CONVERGED: Final = 1      # the inspection ran to its end and did not converge
USAGE: Final = 2              # bad command line or request (argparse uses 2 too), bad input file, target outside limits
INTERNAL: Final = 3           # a bug: the message asks for -vv and the journal
NOT_RUNNING: Final = 4        # no daemon answers at the socket (absent, refused, no permission, full, no reply)
NOT_FOUND: Final = 5          # unknown site, no reference, unknown job
BUSY: Final = 6               # a job is running, the queue is full, the daemon is starting or stopping
FAULT: Final = 7              # the daemon is in fault, or a device failed (drive, camera, trigger board)
FAILED: Final = 8             # the work ran and failed (no pose, too few features, aborted)
EXISTS: Final = 9             # would replace stored data (a current reference): --force to replace
CONFIG: Final = 78            # EX_CONFIG (sysexits.h): a config or scene file is wrong; systemd's acr.service
                              # does not restart on it (RestartPreventExitStatus=78)
INTERRUPTED: Final = 130      # Ctrl-C
PIPE_CLOSED: Final = 141      # 128 + SIGPIPE: stdout's reader left (`acr history | head -1`); nothing printed

MEANING: Final[dict[int, str]] = {
    OK: "success", NOT_CONVERGED: "not converged", USAGE: "usage or bad input", INTERNAL: "internal error (a bug)",
    NOT_RUNNING: "daemon not running or unreachable", NOT_FOUND: "not found", BUSY: "busy", FAULT: "fault",
    FAILED: "failed", EXISTS: "exists (use --force)", CONFIG: "config error", INTERRUPTED: "interrupted",
    PIPE_CLOSED: "stdout closed",
}
