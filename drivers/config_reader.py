"""The one config reader: typed, bounded getters over one TOML table (Klipper's ConfigWrapper).

Every layer that reads a TOML file (the daemon config, the rig and its axes, the kinematic
chain, the twin's scene files) reads it through ``ConfigReader``: each option is read once with
its type and bounds, every read is tracked, and ``check_unknown()`` turns any key never read
into an error. Every problem is one line in one format, naming the table and the option::

    config/sim.toml: [rig.axes.x] option 'speed_mm_s' = -3: must be > 0

The exception class is the caller's (``error=``): DriverConfigError by default, the daemon's
ConfigError, the twin's SceneError. It is built as ``error(message, key_path)``.

This module imports nothing of the project but drivers/errors.py, so the daemon and the twin
may use it without breaking the layering.
"""
from __future__ import annotations

import difflib

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

from .errors import DriverConfigError

REQUIRED: Final = object()        # default of a getter: the option must be present
_SHOW_MAX: Final = 60             # longest value shown in a message

ErrorFactory = Callable[[str, str], Exception]   # (message, key path) -> exception


def _driver_error(message: str, key: str) -> Exception:
    return DriverConfigError(message)


def show_value(value: Any) -> str:
    """A config value as TOML would spell it (shortened), for messages."""
    if isinstance(value, bool):
        s = "true" if value else "false"
    elif isinstance(value, str):
        s = repr(value)
    elif isinstance(value, Mapping):
        s = "a table"
    elif isinstance(value, (list, tuple)):
        s = "[" + ", ".join(show_value(v) for v in value) + "]"
    elif isinstance(value, float):
        s = f"{value:g}"
    else:
        s = repr(value)
    return s if len(s) <= _SHOW_MAX else s[:_SHOW_MAX - 3] + "..."


_NO_VALUE: Final = object()


def config_message(key_path: str, problem: str, *, value: Any = _NO_VALUE, source: str = "") -> str:
    """The one message format: ``source: [table] option 'name' = value: problem``.

    ``key_path`` is dotted (``rig.axes.x.speed_mm_s``); its last part is the option. A key path
    without a dot is an option of the top level (``option 'deamon'``)."""
    table, _, option = key_path.rpartition(".")
    where = (f"[{table}] " if table else "") + (f"option '{option}'" if option else "")
    shown = "" if value is _NO_VALUE else f" = {show_value(value)}"
    return (f"{source}: " if source else "") + f"{where}{shown}: {problem}"


def _bound(v: float) -> str:
    """A bound in a message: an integer as written, a float as %g."""
    return str(v) if isinstance(v, int) else f"{v:g}"


def table_message(path: str, problem: str, *, source: str = "") -> str:
    """A problem of a whole table: ``source: [table]: problem``."""
    return (f"{source}: " if source else "") + f"[{path or '(top level)'}]: {problem}"


class ConfigReader:
    """Typed access to one table; ``path`` is its dotted key path (``rig.axes.x``)."""

    def __init__(self, data: Any, path: str, *, source: str = "", error: ErrorFactory = _driver_error) -> None:
        self.path, self.source, self._error = path, source, error
        if not isinstance(data, Mapping):
            raise error(table_message(path, f"must be a table, got {type(data).__name__}", source=source), path)
        self.data: Mapping = data
        self.accessed: set[str] = set()

    # -- messages ---------------------------------------------------------------------------
    def key_path(self, option: str) -> str:
        return f"{self.path}.{option}" if self.path else option

    def error(self, option: str, problem: str, value: Any = _NO_VALUE) -> Exception:
        """The caller's exception for a problem with ``option`` (its value shown when given)."""
        key = self.key_path(option)
        return self._error(config_message(key, problem, value=value, source=self.source), key)

    def _bad(self, option: str, problem: str) -> Exception:
        return self.error(option, problem, self.data[option])

    # -- raw access -------------------------------------------------------------------------
    def has(self, option: str) -> bool:
        return option in self.data

    def get(self, option: str, default: Any = REQUIRED) -> Any:
        """The raw value (marked as read); ``default`` when absent, an error if REQUIRED."""
        self.accessed.add(option)
        if option in self.data:
            return self.data[option]
        if default is REQUIRED:
            raise self.error(option, "missing")
        return default

    def options(self) -> list[str]:
        return list(self.data)

    # -- typed getters ----------------------------------------------------------------------
    def getstr(self, option: str, default: Any = REQUIRED, *, allow_empty: bool = True) -> Any:
        if not self.has(option):
            return self.get(option, default)
        v = self.get(option)
        if not isinstance(v, str):
            raise self._bad(option, "expected a string")
        if not v and not allow_empty:
            raise self._bad(option, "must not be empty")
        return v

    def getchoice(self, option: str, choices: Sequence[str] | Mapping[str, Any], default: Any = REQUIRED) -> Any:
        """One of ``choices``; with a mapping, the mapped value (Klipper's getchoice)."""
        if not self.has(option):
            v = self.get(option, default)
            return choices[v] if isinstance(choices, Mapping) and v in choices else v
        v = self.getstr(option)
        if v not in choices:
            raise self._bad(option, f"not one of {', '.join(choices)}")
        return choices[v] if isinstance(choices, Mapping) else v

    def getboolean(self, option: str, default: Any = REQUIRED) -> Any:
        if not self.has(option):
            return self.get(option, default)
        v = self.get(option)
        if not isinstance(v, bool):
            raise self._bad(option, "expected true or false")
        return v

    def getint(self, option: str, default: Any = REQUIRED, *, minval: int | None = None,
               maxval: int | None = None) -> Any:
        if not self.has(option):
            return self.get(option, default)
        v = self.get(option)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self._bad(option, "expected an integer")
        self._bounds(option, v, minval, maxval, None, None)
        return v

    def getfloat(self, option: str, default: Any = REQUIRED, *, minval: float | None = None,
                 maxval: float | None = None, above: float | None = None, below: float | None = None) -> Any:
        if not self.has(option):
            return self.get(option, default)
        v = self.get(option)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self._bad(option, "expected a number")
        if not math.isfinite(v):
            raise self._bad(option, "expected a finite number")
        self._bounds(option, v, minval, maxval, above, below)
        return float(v)

    def getfloatlist(self, option: str, default: Any = REQUIRED, *, count: int | None = None,
                     minval: float | None = None, maxval: float | None = None) -> Any:
        """An array of finite numbers (``count`` of them if given), as a tuple of floats."""
        if not self.has(option):
            return self.get(option, default)
        v = self.get(option)
        n = f"{count} numbers" if count is not None else "an array of numbers"
        if not isinstance(v, (list, tuple)) or (count is not None and len(v) != count) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise self._bad(option, f"expected {n}")
        for x in v:
            self._bounds(option, x, minval, maxval, None, None)
        return tuple(float(x) for x in v)

    def _bounds(self, option: str, v: float, minval, maxval, above, below) -> None:
        if minval is not None and v < minval:
            raise self._bad(option, f"must be >= {_bound(minval)}")
        if maxval is not None and v > maxval:
            raise self._bad(option, f"must be <= {_bound(maxval)}")
        if above is not None and v <= above:
            raise self._bad(option, f"must be > {_bound(above)}")
        if below is not None and v >= below:
            raise self._bad(option, f"must be < {_bound(below)}")

    # -- nested tables ----------------------------------------------------------------------
    def getsection(self, option: str, default: Any = REQUIRED) -> "ConfigReader":
        """The sub-table ``option`` as a reader (``default``, e.g. ``{}``, when absent)."""
        v = self.get(option, default)
        if not isinstance(v, Mapping):
            raise self.error(option, f"expected a table, got {show_value(v)}")
        return self.child(v, option)

    def getsections(self, option: str) -> list["ConfigReader"]:
        """An array of tables (``[[option]]``) as readers named ``option[i]``; absent: none."""
        v = self.get(option, [])
        if not isinstance(v, list):
            raise self._bad(option, "expected an array of tables")
        return [self.child(x, f"{option}[{i}]") for i, x in enumerate(v)]

    def child(self, data: Any, name: str) -> "ConfigReader":
        return ConfigReader(data, self.key_path(name), source=self.source, error=self._error)

    def without(self, *options: str) -> "ConfigReader":
        """A reader over this table minus ``options`` (read elsewhere); marks them read here."""
        self.accessed.update(options)
        return ConfigReader({k: v for k, v in self.data.items() if k not in options}, self.path,
                            source=self.source, error=self._error)

    def check_unknown(self) -> None:
        """Every option never read is an error (a typo must not be silently ignored)."""
        unknown = [k for k in self.data if k not in self.accessed]
        if unknown:
            known = ", ".join(sorted(self.accessed)) or "none"
            near = difflib.get_close_matches(str(unknown[0]), sorted(self.accessed), n=1, cutoff=0.6)
            guess = f"did you mean '{near[0]}'? " if near else ""
            raise self._bad(unknown[0], f"unknown key '{unknown[0]}' ({guess}known here: {known})")
