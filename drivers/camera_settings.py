"""Camera settings (exposure, gain, white balance, focus) applied and verified by reading back.

A camera may refuse a setting, silently keep another value, or not have the control at all;
each backend applies what the config asks, reads every value back and reports which were
refused and why (``SettingsReport``), logged at WARNING by the source that opened the camera.

V4L2 through OpenCV: config keys -> CAP_PROP_* (values in the driver's own units, as
``v4l2-ctl --list-ctrls`` shows them, except where the key names a unit). Automatic modes are
switched off before the manual value is set, so that the value sticks.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import cv2

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SettingsReport:
    """What a camera accepted (name -> value read back) and refused (name -> why)."""

    applied: dict[str, Any] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)

    def log_refused(self, device: str) -> None:
        for name, why in self.refused.items():
            log.warning("%s: setting '%s' refused: %s", device, name, why)


class _Capture(Protocol):
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...


# OpenCV's V4L2 backend (modules/videoio/src/cap_v4l.cpp): CAP_PROP_AUTO_EXPOSURE takes the
# V4L2 menu value, 1 = manual, 3 = aperture priority (auto).
V4L2_MANUAL_EXPOSURE: Final = 1.0
# config key -> (the property, the automatic mode to switch off first as (property, value))
V4L2_CONTROLS: Final[dict[str, tuple[int, tuple[int, float] | None]]] = {
    "exposure": (cv2.CAP_PROP_EXPOSURE, (cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_MANUAL_EXPOSURE)),
    "gain": (cv2.CAP_PROP_GAIN, None),
    "white_balance_k": (cv2.CAP_PROP_WB_TEMPERATURE, (cv2.CAP_PROP_AUTO_WB, 0.0)),
    "focus": (cv2.CAP_PROP_FOCUS, (cv2.CAP_PROP_AUTOFOCUS, 0.0)),
}
READBACK_TOL: Final = 0.5        # drivers round to their step (integers for most V4L2 controls)


def apply_capture_properties(cap: _Capture, wanted: Mapping[str, float]) -> SettingsReport:
    """Set each wanted V4L2 control on an open cv2.VideoCapture, read it back, report."""
    applied: dict[str, Any] = {}
    refused: dict[str, str] = {}
    for name, value in wanted.items():
        prop, auto = V4L2_CONTROLS[name]
        if auto is not None and not cap.set(auto[0], auto[1]):
            refused[name] = "the device has no manual mode for it (switching the automatic mode off was refused)"
            continue
        if not cap.set(prop, float(value)):
            refused[name] = f"the device refused the value {value:g}"
            continue
        got = float(cap.get(prop))
        if abs(got - float(value)) > READBACK_TOL:
            refused[name] = f"asked {value:g}, the device reads back {got:g}"
            continue
        applied[name] = got
    return SettingsReport(applied, refused)


def check_choice(name: str, value: str, choices: list[str]) -> str:
    """'' when ``value`` is one of ``choices`` (or there are none), else why not."""
    if not choices or value in choices:
        return ""
    shown = ", ".join(choices[:12]) + (", ..." if len(choices) > 12 else "")
    return f"'{value}' is not offered (choices: {shown})"
