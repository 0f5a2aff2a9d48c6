"""One [rig.axes.NAME] table read through the config schema into the settings its driver takes.

The types, bounds and defaults are the schema's (daemon/config_schema.py, table
``rig.axes.NAME``); the drivers take the settings as given. What depends on several options is
one rule here (config_schema.RULES says it): travel_min below travel_max, the travel within
the wire format of the driver's protocol, a virtual axis' start within its travel. Every
problem is the one-line DriverConfigError naming the key path (``[rig.axes.x] option ...``).

This module imports no twin (daemon/composition.py builds the twin driver's VirtualAxis).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

from acr.drivers.axes.cia402 import CiA402Settings
from acr.drivers.axes.modbus import MDEG_PER_RAD, ModbusSettings
from acr.drivers.axis import AxisKind, TravelLimits
from acr.drivers.config_reader import ConfigReader
from acr.firmware_protocols.motion_profile import MotionLimits

from . import config_schema as schema

# The wire formats' position range: CiA 402 position objects and the stage controller's
# millidegree registers are int32.
INT32_LIMIT: Final = 2**31
_DRIVER, _KIND = (next(o for o in schema.RIG_SCHEMA if o.key == f"{schema.AXIS}.{n}") for n in ("driver", "kind"))


@dataclass(frozen=True)
class VirtualAxisSettings:
    """driver = "twin": a simulated axis (twin/virtual_axis.py), SI."""

    kind: AxisKind
    limits: TravelLimits
    motion: MotionLimits
    position: float


@dataclass(frozen=True)
class AxisConfig:
    """One axis table as read: its driver and the settings that driver takes."""

    driver: str
    kind: AxisKind
    settings: CiA402Settings | ModbusSettings | VirtualAxisSettings


def read_axis(r: ConfigReader) -> AxisConfig:
    """The axis table ``r`` (its path names it in errors) read through the schema."""
    driver = schema.read(r, _DRIVER)
    if driver.startswith("modbus-") and r.has("transport"):
        raise r.error("transport", f"is implied by driver = '{driver}'", r.get("transport"))
    kind = "rotary" if driver.startswith("modbus-") else schema.read(r, _KIND)
    v = schema.read_table(r, schema.AXIS, skip=("driver", "kind"), variant=driver, axis_kind=kind)
    r.check_unknown()
    u = "mm" if kind == "linear" else "deg"
    edge = schema.SI_UNITS[u][1]
    limits = TravelLimits(v.pop("travel_min"), v.pop("travel_max"))
    if not limits.low < limits.high:
        raise r.error(f"travel_min_{u}", f"must be below travel_max_{u}", limits.low / edge)
    axis_kind = AxisKind(kind)
    settings: CiA402Settings | ModbusSettings | VirtualAxisSettings
    if driver == "cia402":
        settings = CiA402Settings(kind=axis_kind, limits=limits, **v)
        _fits(r, u, edge, limits, settings.increments_per_unit, "the drive's int32 increments")
    elif driver == "twin":
        settings = VirtualAxisSettings(axis_kind, limits, MotionLimits(v["speed"], v["accel"], v["settle_s"]),
                                       v["position"])
        if not limits.low <= settings.position <= limits.high:
            raise r.error(f"position_{u}", "outside the travel limits", settings.position / edge)
    else:
        transport = driver.removeprefix("modbus-")
        wire = {"host": "", "port": 0} if transport == "rtu" else {"serial_port": "", "baudrate": 0, "parity": "N"}
        settings = ModbusSettings(transport=transport, limits=limits, **wire, **v)
        _fits(r, u, edge, limits, MDEG_PER_RAD, "the controller's int32 millidegrees")
    return AxisConfig(driver, axis_kind, settings)


def _fits(r: ConfigReader, u: str, edge: float, limits: TravelLimits, per_si: float, what: str) -> None:
    for key, value in (("travel_min", limits.low), ("travel_max", limits.high)):
        if abs(value * per_si) >= INT32_LIMIT:
            raise r.error(f"{key}_{u}", f"does not fit {what}", value / edge)


def axis_config(name: str, table: dict[str, Any], path: str | None = None) -> AxisConfig:
    """``table`` (as a [rig.axes.NAME] table spells it) read; errors name ``path`` (default: ``name``)."""
    return read_axis(ConfigReader(table, path or name))
