"""Axis drivers for the rig's motion stages, one module per protocol.

Each driver takes its settings as given (``CiA402Settings``, ``ModbusSettings``): the daemon reads
a ``[rig.axes.NAME]`` table through the config schema (daemon/config_schema.py: types, bounds,
defaults; daemon/rig_config.py: the rules over several options) and builds the driver
(daemon/composition.py ``axis_from_table``). A driver checks only its own invariants. The
emulators that speak the same protocols are in ``firmware_protocols/cia402`` and
``firmware_protocols/modbus_stage``.

Emulated rig (each emulator drives an ``AxisPlant``; start before ``enable()``, stop after
``shutdown()``)::

    emu = CiA402Emulator("rig-can", 3, plant_x, CiA402EmulatorConfig(increments_per_unit=1e6)).start()
    x = axis_from_table("x", {"driver": "cia402", "interface": "virtual", "channel": "rig-can", "node_id": 3,
        "kind": "linear", "increments_per_mm": 1000, "travel_min_mm": -10, "travel_max_mm": 300,
        "speed_mm_s": 50, "accel_mm_s2": 200})        # increments_per_unit = increments_per_mm * 1000

    emu = ModbusStageEmulator(plant_pan, host="127.0.0.1", port=0, device_id=1).start()
    pan = axis_from_table("pan", {"driver": "modbus-tcp", "host": "127.0.0.1", "port": emu.port,
        "travel_min_deg": -170, "travel_max_deg": 170, "speed_deg_s": 30, "accel_deg_s2": 120})
    # RTU: ModbusStageRtuEmulator(plant_pan, device_id=1).start(); {"driver": "modbus-rtu",
    #      "serial_port": emu.client_port, ...}

The emulators keep every limit and guard on (CONTRIBUTING.md: no test mode that switches checks off).
"""
from __future__ import annotations

from .cia402 import CiA402Axis
from .modbus import ModbusAxis

__all__ = ["CiA402Axis", "ModbusAxis"]
