"""A virtual axis: the Axis interface over an AxisPlant on time.monotonic, no device behind it.

For ``[rig.axes.<name>] driver = "twin"``: an axis the rig does not physically have yet (bench
set-ups, a stage with a missing rotary unit), moving with the configured trapezoid. Positions
are SI (m or rad). ``inject_fault`` / ``inject_stall`` play the faults of a real drive.
"""
from __future__ import annotations

import threading
import time

from acr.drivers.axis import Axis, AxisKind, AxisStatus, TravelLimits
from acr.drivers.errors import DeviceFault, MotionTimeout
from acr.firmware_protocols.motion_profile import MotionLimits, stopping_time

from .plant import AxisPlant


class VirtualAxis(Axis):
    def __init__(self, name: str, kind: AxisKind, limits: TravelLimits, plant_limits: MotionLimits,
                 position: float = 0.0) -> None:
        super().__init__(name, kind, limits)
        self.device = f"virtual axis {name}"
        self.plant = AxisPlant(name, plant_limits, position)
        self._cond = threading.Condition()
        self._enabled = False
        self._homed = False
        self._fault = ""
        self._stalled = False

    def _raise_fault(self) -> None:
        if self._fault:
            raise DeviceFault("axis in fault", text=self._fault, device=self.device, axis=self.name)

    def enable(self) -> None:
        with self._cond:
            self._fault = ""
            self._stalled = False
            self._enabled = True

    def home(self, timeout: float) -> None:
        """The current position becomes the reference (like homing on the current position)."""
        with self._cond:
            self._raise_fault()
            self._homed = True

    def _start_move(self, position: float) -> None:
        with self._cond:
            self._raise_fault()
            if not self._enabled:
                raise DeviceFault("axis not enabled: call enable()", device=self.device, axis=self.name)
            if not self._stalled:
                self.plant.command_move(position)
            self._cond.notify_all()

    def wait_in_position(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                self._raise_fault()
                remaining = self.plant.remaining_seconds()
                if remaining == 0.0 and not self._stalled:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise MotionTimeout(f"not in position within {timeout:g} s", device=self.device, axis=self.name)
                # Sleep until the profile should end (or a fault / stop notifies): no spinning.
                self._cond.wait(min(remaining, left) if remaining > 0 else left)

    def stop(self) -> None:
        """Ramp down (the plant's deceleration) and return at standstill."""
        with self._cond:
            self.plant.stop()
            self._cond.notify_all()
            deadline = time.monotonic() + stopping_time(self.plant.limits)
            while self.plant.is_moving() and (left := deadline - time.monotonic()) > 0:
                self._cond.wait(min(left, self.plant.remaining_seconds()))

    def stopping_seconds(self) -> float:
        return stopping_time(self.plant.limits)

    def position(self) -> float:
        return self.plant.position()

    def status(self) -> AxisStatus:
        with self._cond:
            return AxisStatus(self.plant.position(), self.plant.in_position() and not self._stalled, self._homed,
                              self._enabled, bool(self._fault), self._fault)

    # -- fault injection --------------------------------------------------------------------
    def inject_fault(self, text: str = "injected fault") -> None:
        with self._cond:
            self._fault = text
            self._enabled = False
            self.plant.stop()
            self._cond.notify_all()

    def inject_stall(self) -> None:
        """The mechanism blocks where it is: the axis never comes into position."""
        with self._cond:
            self._stalled = True
            self.plant.freeze()
            self._cond.notify_all()

    def _shutdown(self) -> None:
        self.stop()
        with self._cond:
            self._enabled = False
