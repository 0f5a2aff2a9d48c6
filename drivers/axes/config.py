"""Reading one axis config section: every option once, with bounds; unknown keys are errors.

Units at this edge carry their name (``speed_mm_s``, ``travel_max_deg``); ``unit_scale`` turns
them into SI (metres or radians) for the Axis interface.
"""
from __future__ import annotations

import math
from typing import Any

from drivers.axis import AxisKind
from drivers.errors import DriverConfigError

_REQUIRED = object()

#: SI per display unit: linear axes are configured in mm, rotary axes in degrees.
UNIT_NAME = {AxisKind.LINEAR: "mm", AxisKind.ROTARY: "deg"}
UNIT_SCALE = {AxisKind.LINEAR: 1e-3, AxisKind.ROTARY: math.pi / 180.0}


class SectionReader:
    """Typed, bounded access to one config section; ``finish()`` rejects keys never read."""

    def __init__(self, section_name: str, section: dict[str, Any]) -> None:
        if not isinstance(section, dict):
            raise DriverConfigError(f"config section [{section_name}] must be a table, got {type(section).__name__}")
        self.name = section_name
        self._section = section
        self._read: set[str] = set()

    def _raw(self, key: str, default: Any) -> Any:
        self._read.add(key)
        if key in self._section:
            return self._section[key]
        if default is _REQUIRED:
            raise DriverConfigError(f"[{self.name}] missing required option '{key}'")
        return default

    def has(self, key: str) -> bool:
        return key in self._section

    def string(self, key: str, default: Any = _REQUIRED, choices: tuple[str, ...] | None = None) -> str:
        value = self._raw(key, default)
        if not isinstance(value, str):
            raise DriverConfigError(f"[{self.name}] option '{key}' must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise DriverConfigError(f"[{self.name}] option '{key}' = {value!r} not one of {', '.join(choices)}")
        return value

    def integer(self, key: str, default: Any = _REQUIRED, *, lo: int, hi: int) -> int:
        value = self._raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise DriverConfigError(f"[{self.name}] option '{key}' must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise DriverConfigError(f"[{self.name}] option '{key}' = {value} outside [{lo}, {hi}]")
        return value

    def number(self, key: str, default: Any = _REQUIRED, *, lo: float, hi: float) -> float:
        value = self._raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DriverConfigError(f"[{self.name}] option '{key}' must be a number, got {value!r}")
        value = float(value)
        if not (lo <= value <= hi) or math.isnan(value):
            raise DriverConfigError(f"[{self.name}] option '{key}' = {value:g} outside [{lo:g}, {hi:g}]")
        return value

    def kind(self, key: str = "kind") -> AxisKind:
        value = self.string(key, choices=tuple(k.value for k in AxisKind))
        return AxisKind(value)

    def finish(self) -> None:
        unknown = sorted(set(self._section) - self._read)
        if unknown:
            raise DriverConfigError(f"[{self.name}] unknown option '{unknown[0]}'"
                                    + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
