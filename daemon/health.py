"""The systemd watchdog and start-up extensions, fed by a health thread that watches the owner.

The owner thread (daemon/service.py) runs every job; a single motion or capture can block it
for minutes (``move_timeout_s`` allows an hour), far beyond ``WatchdogSec=30s``. So the
owner does not ping systemd itself. It reports progress (``beat()``, every loop tick and
between procedure steps) and announces each bounded device wait (``waiting(what, timeout)``
around a move or capture, whose driver raises when its own deadline passes). A health thread
pings WATCHDOG=1 every half watchdog period while the owner is healthy:

- it beat within the last watchdog period, or
- it is inside an announced wait whose deadline (plus ``WAIT_GRACE_S``) has not passed.

An owner that stops beating outside a wait, or overruns a wait's deadline (a hung driver),
gets no more pings and systemd restarts the service, as the watchdog is meant to do. So does
a dead control-server thread (``server_alive``).

During start-up (before READY=1: opening devices, homing with ``home_on_start``) the thread
sends ``EXTEND_TIMEOUT_USEC`` so that a long homing run does not trip ``TimeoutStartSec``;
homing is bounded by ``rig.home_timeout_s`` in the drivers, and the extensions stop after
``start_budget_s`` so that a start-up hung elsewhere still times out.
"""
from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Final

from .sdnotify import Notifier

log = logging.getLogger(__name__)

# A driver raises at its deadline; this margin covers the raise reaching the owner thread.
WAIT_GRACE_S: Final = 5.0
# Start-up extension per message: EXTEND_TIMEOUT_USEC asks for this much more time from *now*;
# sent every EXTEND_EVERY_S, so one missed message never lets the start time out.
EXTEND_S: Final = 30.0
EXTEND_EVERY_S: Final = 10.0
# Opening devices and buses before homing; the daemon adds rig.home_timeout_s to it.
START_BUDGET_S: Final = 300.0


class HealthMonitor:
    """Feeds the watchdog for the owner thread (see the module docstring). Thread-safe."""

    def __init__(self, notifier: Notifier, *, server_alive: Callable[[], bool] = lambda: True,
                 start_budget_s: float = START_BUDGET_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.notifier = notifier
        self.interval_s = notifier.watchdog_interval()     # half of WatchdogSec; None: no watchdog
        self.server_alive = server_alive
        self._clock = clock
        self._lock = threading.Lock()
        self._last_beat = clock()
        self._wait: tuple[str, float] | None = None        # (what, deadline) of the owner's wait
        self._starting = True
        self._start_deadline = clock() + start_budget_s
        self._stop = threading.Event()
        self._wake = threading.Event()                      # ready() and close() end a sleep early
        self._thread: threading.Thread | None = None
        self._refusing = ""                                 # why pings stopped (logged once)
        self.pings = 0
        self.extensions = 0

    # ---------------------------------------------------------------- owner side
    def beat(self) -> None:
        with self._lock:
            self._last_beat = self._clock()

    @contextlib.contextmanager
    def waiting(self, what: str, timeout: float) -> Iterator[None]:
        """Around one bounded blocking call of the owner (a move, a capture)."""
        with self._lock:
            self._wait = (what, self._clock() + timeout + WAIT_GRACE_S)
        try:
            yield
        finally:
            with self._lock:
                self._wait = None
                self._last_beat = self._clock()

    def ready(self) -> None:
        """Start-up is over: stop extending, start the watchdog."""
        with self._lock:
            self._starting = False
            self._last_beat = self._clock()
        self._wake.set()

    # ---------------------------------------------------------------- health thread
    def start(self) -> None:
        if not self.notifier.enabled or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="acr-health", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def healthy(self) -> tuple[bool, str]:
        """(feed the watchdog?, why not)."""
        with self._lock:
            last, wait = self._last_beat, self._wait
            now = self._clock()        # read after the state: never older than the beat it judges
        if not self.server_alive():
            return False, "the control server thread died"
        if wait is not None:
            what, deadline = wait
            if now <= deadline:
                return True, ""
            return False, f"the owner thread overran its {what} deadline by {now - deadline:.0f} s"
        period = 2.0 * (self.interval_s or 0.0)
        if now - last <= period:
            return True, ""
        return False, f"the owner thread made no progress for {now - last:.0f} s"

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                starting = self._starting
            try:
                if starting and self._clock() < self._start_deadline:
                    self.notifier.notify(EXTEND_TIMEOUT_USEC=int(EXTEND_S * 1e6))
                    self.extensions += 1
                elif self.interval_s is not None:
                    self._ping()
            except Exception as exc:          # a lost notification is retried next period
                log.warning("sd_notify failed: %s", exc)
            if not starting and self.interval_s is None:
                return                        # READY sent, no watchdog asked for: nothing left to do
            self._wake.wait(EXTEND_EVERY_S if starting else self.interval_s)
            self._wake.clear()

    def _ping(self) -> None:
        ok, why = self.healthy()
        if ok:
            if self._refusing:
                log.warning("watchdog pings resumed (%s no longer holds)", self._refusing)
                self._refusing = ""
            self.notifier.watchdog()
            self.pings += 1
        elif why != self._refusing:
            log.error("no watchdog ping: %s (systemd restarts the service at WatchdogSec)", why)
            self._refusing = why
