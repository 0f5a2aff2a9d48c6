"""One simulated axis mechanism (the 'plant'): the controllers' motion profile over a clock.

Shared by the pure twin (driven by a simulated clock) and by the device emulators (driven by
``time.monotonic``): the emulators speak the wire protocol, the plant decides where the axis
physically is. Implements ``firmware_protocols.mechanism.Mechanism``. Thread-safe: emulator
threads command it while renderer threads read it.
"""
from __future__ import annotations

import threading

from acr.firmware_protocols.motion_profile import ProfileGenerator


class AxisPlant(ProfileGenerator):
    """Where one axis physically is: a ``ProfileGenerator`` the twin's stage model perturbs."""


class SimClock:
    """A simulated clock for the pure twin: time advances only when told to."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = start
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self._t

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError("simulated time cannot go backwards")
        with self._lock:
            self._t += seconds
