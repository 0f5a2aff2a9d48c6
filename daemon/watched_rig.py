"""The rig as the daemon hands it to procedures and commissioning commands."""
from __future__ import annotations

import contextlib

from acr.drivers.errors import NotSupportedError
from acr.drivers.rig import Rig
from acr.drivers.truth import GroundTruth

from .health import HealthMonitor


class WatchedRig(Rig):
    """The rig, watched for the daemon: it earns its place by three things no driver should know.

    - Every bounded blocking call (capture, move, homing) is announced to the health thread, which
      keeps feeding systemd's watchdog for exactly that bound (daemon/health.py ``waiting``).
    - The last driver error is kept: the procedure turns driver errors into a FAILED result
      (daemon/inspection.py), and the daemon still needs the error's class to choose between
      IDLE and FAULT (daemon/faults.py).
    - The last positions read or reached are kept: what a failed result records when a device no
      longer answers (each read of it would cost its reply timeout).

    The procedures take a ``Rig``, so this is one; the methods below that only forward are the
    rest of that interface. The simulated rig's truth and controls come through ``ground_truth()``
    (drivers/truth.py).
    """

    def __init__(self, inner: Rig, health: HealthMonitor | None = None) -> None:
        self.inner = inner
        self.health = health
        self.last_error: BaseException | None = None
        self.known_positions: dict[str, float] = {}

    def _watch(self, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except Exception as exc:
            self.last_error = exc
            raise

    def _waiting(self, what: str, timeout: float):
        """The health thread keeps feeding the watchdog through this bounded wait."""
        return contextlib.nullcontext() if self.health is None else self.health.waiting(what, timeout)

    def _reached(self, report):
        reached = getattr(report, "reached_positions", None)
        if reached:
            self.known_positions = dict(reached)
        return report

    # ---------------------------------------------------------------- watched
    def capture(self, timeout: float = 10.0):
        with self._waiting("capture", timeout):
            return self._watch(self.inner.capture, timeout)

    def capture_exposure(self, scale: float, timeout: float = 10.0):
        with self._waiting("capture", timeout):
            try:
                return self.inner.capture_exposure(scale, timeout)
            except NotSupportedError:
                raise                   # a camera without the function is not a fault
            except Exception as exc:
                self.last_error = exc
                raise

    def move_relative(self, T_ee_new, timeout: float = 60.0):
        with self._waiting("move", timeout):
            return self._reached(self._watch(self.inner.move_relative, T_ee_new, timeout))

    def move_axes(self, positions, timeout: float = 60.0):
        with self._waiting("move", timeout):
            return self._reached(self._watch(self.inner.move_axes, positions, timeout))

    def home(self, timeout: float = 120.0):
        with self._waiting("homing", timeout):
            return self._watch(self.inner.home, timeout)

    def axis_positions(self):
        positions = self._watch(self.inner.axis_positions)
        self.known_positions = dict(positions)
        return positions

    def axes_report(self):
        return self._watch(self.inner.axes_report)

    def ping_trigger(self):
        return self._watch(self.inner.ping_trigger)

    def rearm(self) -> None:
        self._watch(self.inner.rearm)

    # ---------------------------------------------------------------- the rest of Rig
    def stop(self) -> None:
        self.inner.stop()

    def interrupt(self, reason: str) -> None:
        self.inner.interrupt(reason)

    def clear_interrupt(self) -> None:
        self.inner.clear_interrupt()

    @property
    def intrinsics(self):
        return self.inner.intrinsics

    def elapsed_seconds(self) -> float:
        return self.inner.elapsed_seconds()

    def ground_truth(self) -> GroundTruth | None:
        return self.inner.ground_truth()

    def _shutdown(self) -> None:
        self.inner.shutdown()
