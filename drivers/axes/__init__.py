"""Axis drivers for the rig's motion stages, one module per protocol.

``AXIS_TYPES`` maps a config section's ``type`` to the driver class (Klipper style, STYLE.md);
each class has ``from_config(name, section)`` that reads every option once and rejects unknown
keys. The emulators that speak the same protocols are in ``firmware_protocols/``.
"""
from __future__ import annotations

from .cia402 import CiA402Axis

AXIS_TYPES = {
    "cia402": CiA402Axis,
}

__all__ = ["AXIS_TYPES", "CiA402Axis"]
