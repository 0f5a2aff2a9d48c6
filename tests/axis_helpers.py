"""Helpers shared by the axis-driver tests (CiA 402 and Modbus)."""
from __future__ import annotations

import threading
import time

from acr.firmware_protocols.motion_profile import stopping_time


def stop_while_waiting(axis, wait_s: float = 5.0, after_s: float = 0.2) -> tuple[list[BaseException], float]:
    """Start ``axis.wait_in_position`` on another thread, call ``axis.stop()`` after ``after_s``;
    returns what the waiting thread raised and how long it took to end after the stop."""
    errors: list[BaseException] = []

    def wait() -> None:
        try:
            axis.wait_in_position(wait_s)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)
    t = threading.Thread(target=wait)
    t.start()
    time.sleep(after_s)
    t0 = time.monotonic()
    axis.stop()
    t.join(2.0)
    return errors, time.monotonic() - t0


def assert_stopped(plant) -> None:
    """``plant`` (a ProfileGenerator) at standstill within its deceleration ramp: the emulated
    drives ramp down on a stop or a fault reaction, they do not freeze."""
    time.sleep(0.02)                  # the stop may still be on its way to the drive
    deadline = time.monotonic() + stopping_time(plant.limits) + 0.05
    while plant.is_moving() and time.monotonic() < deadline:
        time.sleep(0.01)
    p = plant.position()
    time.sleep(0.05)
    assert not plant.is_moving() and plant.position() == p
