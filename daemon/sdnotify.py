"""The systemd notify protocol (sd_notify(3)) without dependencies.

One datagram of newline-separated ``KEY=value`` assignments to the AF_UNIX socket named by
$NOTIFY_SOCKET; a leading '@' names the Linux abstract namespace (replaced by a NUL byte).
Everything is a no-op when $NOTIFY_SOCKET is unset, so the daemon runs the same outside systemd.
"""
from __future__ import annotations

import os
import socket
from collections.abc import Mapping

from .errors import NotifyError

__all__ = ["Notifier", "NotifyError", "notify", "watchdog_interval"]

# systemd reads assignments up to its datagram buffer; a status line beyond this is cut to keep
# the datagram small (sd_notify has no length limit, but journal lines should stay short).
MAX_STATUS_CHARS = 1000


class Notifier:
    """Sends notifications to the socket found in ``env`` (default: os.environ) at construction."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.socket_path = env.get("NOTIFY_SOCKET", "") or ""
        self._watchdog_usec = env.get("WATCHDOG_USEC", "")
        self._watchdog_pid = env.get("WATCHDOG_PID", "")

    @property
    def enabled(self) -> bool:
        return bool(self.socket_path)

    def _address(self) -> str | bytes:
        if self.socket_path.startswith("@"):
            return b"\0" + self.socket_path[1:].encode()
        return self.socket_path

    def notify(self, **assignments: str | int) -> bool:
        """Send one datagram, e.g. ``notify(READY=1, STATUS="idle")``. False when disabled."""
        if not self.enabled:
            return False
        for key in assignments:
            if not key.isupper() or not key.replace("_", "").isalnum():
                raise NotifyError(f"sd_notify: invalid assignment name '{key}'")
        lines = []
        for key, value in assignments.items():
            text = str(value).replace("\n", " ")
            lines.append(f"{key}={text}")
        payload = "\n".join(lines).encode()
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(self._address())
                s.sendall(payload)
        except OSError as exc:
            raise NotifyError(f"sd_notify to {self.socket_path}: {exc.strerror or exc}") from None
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify(READY=1, **({"STATUS": status[:MAX_STATUS_CHARS]} if status else {}))

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text[:MAX_STATUS_CHARS])

    def stopping(self, status: str = "") -> bool:
        return self.notify(STOPPING=1, **({"STATUS": status[:MAX_STATUS_CHARS]} if status else {}))

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def watchdog_interval(self) -> float | None:
        """Seconds between WATCHDOG=1 pings: half of $WATCHDOG_USEC, None when unset or meant
        for another process ($WATCHDOG_PID names a different pid)."""
        if not self._watchdog_usec:
            return None
        if self._watchdog_pid and self._watchdog_pid != str(os.getpid()):
            return None
        try:
            usec = int(self._watchdog_usec)
        except ValueError:
            raise NotifyError(f"WATCHDOG_USEC is not an integer: {self._watchdog_usec!r}") from None
        if usec <= 0:
            return None
        return usec / 2e6


def notify(**assignments: str | int) -> bool:
    """One-shot notification using the current environment."""
    return Notifier().notify(**assignments)


def watchdog_interval() -> float | None:
    """Half of $WATCHDOG_USEC in seconds (None when unset)."""
    return Notifier().watchdog_interval()
