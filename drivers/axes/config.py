"""Units of the axis config sections: linear axes are configured in mm, rotary axes in degrees.

Every option is read with drivers/config_reader.py's ConfigReader; ``unit_scale`` turns the
edge units (``speed_mm_s``, ``travel_max_deg``) into SI (metres or radians) for the Axis interface.
"""
from __future__ import annotations

import math

from acr.drivers.axis import AxisKind
from acr.drivers.config_reader import ConfigReader

#: SI per display unit: linear axes are configured in mm, rotary axes in degrees.
UNIT_NAME = {AxisKind.LINEAR: "mm", AxisKind.ROTARY: "deg"}
UNIT_SCALE = {AxisKind.LINEAR: 1e-3, AxisKind.ROTARY: math.pi / 180.0}


def read_kind(r: ConfigReader, option: str = "kind") -> AxisKind:
    """The axis kind option ('linear' or 'rotary')."""
    return r.getchoice(option, {k.value: k for k in AxisKind})
