"""Typed errors of the driver layer (CONTRIBUTING.md: config / communication / device fault).

Every error names the device and, where there is one, the axis; device faults carry the
device's own code and its readable text. The daemon maps these classes to its states in one
place (daemon/faults.py).
"""
from __future__ import annotations


class DriverError(Exception):
    """Base class. ``device`` names the device (e.g. 'can0 node 3'), ``axis`` the rig axis."""

    def __init__(self, message: str, *, device: str = "", axis: str = "") -> None:
        self.device = device
        self.axis = axis
        prefix = ", ".join(p for p in (f"axis {axis}" if axis else "", device) if p)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class DriverConfigError(DriverError):
    """A configuration value is missing, out of bounds or unknown. Names the key."""


class CommunicationError(DriverError):
    """No (or a malformed) answer from a device: timeouts, lost heartbeat, garbage replies."""


class DeviceFault(DriverError):
    """The device reports a fault. ``code`` is the device's own code, ``text`` its meaning."""

    def __init__(self, message: str, *, code: int = 0, text: str = "", device: str = "", axis: str = "") -> None:
        self.code = code
        self.text = text
        detail = f" (code 0x{code:04X}: {text})" if code or text else ""
        super().__init__(message + detail, device=device, axis=axis)


class LimitError(DriverError):
    """A target lies outside the travel limits: refused before anything moved."""


class MotionTimeout(DriverError):
    """A move did not reach 'in position' before its deadline."""


class MotionAborted(DriverError):
    """A move was interrupted on request (operator abort, shutdown); every axis was stopped."""


class CaptureError(DriverError):
    """A frame did not arrive in time, or arrived unusable (never a stale image)."""


class NotSupportedError(DriverError):
    """The rig (or its camera) has no such function, e.g. no trigger board or no homing."""


class FirmwareVersionError(DriverError):
    """The device speaks a protocol version this driver does not support."""
