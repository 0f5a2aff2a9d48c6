"""Waiting for a job as its owner: `acr inspect --wait` (and `--follow`) abort the job they wait
for when they are told to stop.

SIGINT (Ctrl-C) or SIGTERM (`systemctl stop acr-inspect@SITE`) while waiting sends
``abort job_id=N`` to the daemon, which stops the rig and ends that job as aborted (a queued one
is dropped; any other job goes on), then waits for the job's result and prints it. A client
that merely loses its connection leaves the job running, unattended (docs/SAFETY.md): only a
stop the client itself receives aborts. During the abort request further signals are ignored
(the abort must reach the daemon); while waiting for the aborted job to end, a second Ctrl-C
ends the client at once (exit 130) and the job still ends aborted.
"""
from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from acr.daemon.control import ControlClient

STOP_SIGNALS: Final = (signal.SIGINT, signal.SIGTERM)
# an aborted job ends within the rig's stopping time and one capture or estimate step
ABORT_WAIT_S: Final = 120.0


class _Stop(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@dataclass(frozen=True)
class Waited:
    job: dict
    signum: int | None = None           # the stop signal that aborted it, None when it ended by itself


def _raise_stop(signum: int, frame) -> None:
    raise _Stop(signum)


def wait_owning(client: ControlClient, job_id: int, wait: Callable[..., dict],
                reconnect: Callable[[], ControlClient]) -> Waited:
    """``wait(client, job_id, ...)`` (daemon/commands/service.py wait_job), aborting the job on
    SIGINT/SIGTERM. ``reconnect`` gives a fresh client (the interrupted one may be mid-request)."""
    if threading.current_thread() is not threading.main_thread():
        return Waited(wait(client, job_id))          # signals reach the main thread only
    previous = {s: signal.signal(s, _raise_stop) for s in STOP_SIGNALS}
    try:
        try:
            return Waited(wait(client, job_id))
        except _Stop as stop:
            signum = stop.signum
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        print(f"acr: {signal.Signals(signum).name}: aborting job {job_id} (the rig stops) ...",
              file=sys.stderr, flush=True)
        fresh = reconnect()
        fresh.request("abort", job_id=job_id)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        return Waited(wait(fresh, job_id, timeout=ABORT_WAIT_S), signum)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def end_as_signalled(signum: int | None) -> None:
    """After a SIGTERM abort: die of SIGTERM, as the service manager expects of a stopped unit
    (systemd counts it a clean stop, so the OnFailure= hook does not report a deliberate stop)."""
    if signum == signal.SIGTERM:
        sys.stdout.flush()
        sys.stderr.flush()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.raise_signal(signal.SIGTERM)
