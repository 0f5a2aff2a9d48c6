"""The daemon's log as the systemd journal shows it: its own lines, at their priority.

- Library loggers (canopen, python-can, pymodbus, ...) stay at WARNING unless ``-vv``: their
  INFO is per-frame chatter (a demo inspection logged ~600 lines of it for ~10 of the daemon's).
- Under systemd (stderr connected to the journal: $JOURNAL_STREAM names stderr's device:inode,
  or the service manager started us: $INVOCATION_ID) each line starts with the sd-daemon(3)
  ``<N>`` syslog priority, so ``journalctl -p warning`` works; journald adds time and unit, so
  the line carries neither. Elsewhere: ``LEVEL logger: message``.
"""
from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import Final, TextIO

# The logger of the daemon's own job, fault and start-up lines (daemon/service.py and the parts it
# is composed of): the name the journal shows and operators grep for.
DAEMON_LOGGER: Final = "acr.daemon.service"

# Third-party loggers that log at INFO per frame, per SDO or per connection.
LIBRARY_LOGGERS: Final = ("canopen", "can", "pymodbus", "asyncio", "serial", "rerun", "urllib3", "PIL")
LIBRARY_LEVEL: Final = logging.WARNING

# sd-daemon(3) / syslog(3) priorities.
SYSLOG_PRIORITY: Final[Mapping[int, int]] = {
    logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a logging level (levels between the named ones round down)."""
    for level in sorted(SYSLOG_PRIORITY, reverse=True):
        if levelno >= level:
            return SYSLOG_PRIORITY[level]
    return SYSLOG_PRIORITY[logging.DEBUG]


def stderr_is_journal(env: Mapping[str, str] | None = None, stream: TextIO | None = None) -> bool:
    """True when ``stream`` (default stderr) is the journal's stream socket ($JOURNAL_STREAM =
    "device:inode" of it, systemd.exec(5)) or the service manager started us ($INVOCATION_ID)."""
    env = os.environ if env is None else env
    if env.get("INVOCATION_ID"):
        return True
    value = env.get("JOURNAL_STREAM", "")
    if not value:
        return False
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat((stream or sys.stderr).fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class JournalFormatter(logging.Formatter):
    """``<N>logger: message``; a traceback continues on the following lines at the same priority."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in text.splitlines())


def stderr_line(text: str, levelno: int = logging.ERROR, *, env: Mapping[str, str] | None = None,
                stream: TextIO | None = None) -> str:
    """``text`` as a line for stderr: with its ``<N>`` priority prefix when stderr is the journal
    (a config error of `acr daemon`, an `acr: error:` line of a unit's client), as is elsewhere."""
    if not stderr_is_journal(env, stream):
        return text
    prefix = f"<{syslog_priority(levelno)}>"
    return "\n".join(prefix + line for line in text.splitlines())


def configure_logging(verbose: int = 0, *, daemon: bool = False, env: Mapping[str, str] | None = None,
                      stream: TextIO | None = None) -> logging.Handler:
    """The root logger for one ``acr`` process; returns its handler.

    Commands: WARNING (``-v`` INFO, ``-vv`` DEBUG). The daemon: INFO (``-v`` DEBUG). Library
    loggers: WARNING unless ``-vv`` (then they follow the root)."""
    stream = stream or sys.stderr
    base = logging.INFO if daemon else logging.WARNING
    level = max(logging.DEBUG, base - 10 * verbose)
    handler = logging.StreamHandler(stream)
    if stderr_is_journal(env, stream):
        handler.setFormatter(JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    for name in LIBRARY_LOGGERS:
        logging.getLogger(name).setLevel(logging.NOTSET if verbose >= 2 else LIBRARY_LEVEL)
    return handler
