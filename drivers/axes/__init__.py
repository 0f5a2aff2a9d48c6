"""Axis drivers for the rig's motion stages, one module per protocol.

``AXIS_TYPES`` maps a config section's ``type`` to the driver class (Klipper style, STYLE.md);
each class has ``from_config(name, section)`` that reads every option once, with bounds, and
rejects unknown keys (DriverConfigError naming the key). The section given to ``from_config``
holds the driver's own options only (the caller removes ``type``). The emulators that speak the
same protocols are in ``firmware_protocols/cia402`` and ``firmware_protocols/modbus_stage``.
"""
from __future__ import annotations

from .cia402 import CiA402Axis
from .modbus import ModbusAxis

AXIS_TYPES = {
    "cia402": CiA402Axis,
    "modbus": ModbusAxis,
}

__all__ = ["AXIS_TYPES", "CiA402Axis", "ModbusAxis"]
