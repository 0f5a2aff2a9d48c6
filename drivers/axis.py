"""The one axis interface all stage drivers implement (CiA 402, Modbus, the twin's virtual axis).

Positions are SI at this interface: metres for linear axes, radians for rotary axes. Drive
increments, millimetres and degrees exist only inside the protocol drivers.
"""
from __future__ import annotations

import abc
import enum
from dataclasses import dataclass


class AxisKind(enum.Enum):
    LINEAR = "linear"    # metres
    ROTARY = "rotary"    # radians


@dataclass(frozen=True)
class TravelLimits:
    """Soft travel limits in SI units (m or rad); targets outside are refused before motion."""

    low: float
    high: float

    def contains(self, position: float, tolerance: float = 0.0) -> bool:
        return self.low - tolerance <= position <= self.high + tolerance


@dataclass(frozen=True)
class AxisTravel:
    """What a config position of one axis is checked against: the axis kind (its unit) and the
    travel a target must respect, SI (the chain's limits and the drive's, whichever is tighter)."""

    name: str
    kind: AxisKind
    limits: TravelLimits

    @property
    def units(self) -> tuple[str, ...]:
        return ("mm", "m") if self.kind is AxisKind.LINEAR else ("deg", "rad")

    def to_edge(self, value: float) -> float:
        """SI -> mm or deg (for messages)."""
        return value * 1e3 if self.kind is AxisKind.LINEAR else value * 180.0 / 3.141592653589793


@dataclass(frozen=True)
class AxisStatus:
    position: float
    in_position: bool
    homed: bool
    enabled: bool
    fault: bool
    fault_text: str = ""


class Axis(abc.ABC):
    """Template: ``move_to`` checks limits then calls ``_start_move``; ``wait_in_position`` blocks.

    Subclasses implement the underscored methods. ``shutdown`` is idempotent and stops motion;
    an Axis is a context manager.
    """

    def __init__(self, name: str, kind: AxisKind, limits: TravelLimits) -> None:
        self.name = name
        self.kind = kind
        self.limits = limits
        self._shut_down = False

    # -- public API -------------------------------------------------------------------------
    def move_to(self, position: float) -> None:
        """Start an absolute move (SI units); raises LimitError before anything moves."""
        from .errors import LimitError

        if not self.limits.contains(position):
            unit = "m" if self.kind is AxisKind.LINEAR else "rad"
            raise LimitError(
                f"target {position:.6g} {unit} outside travel limits [{self.limits.low:.6g}, {self.limits.high:.6g}]",
                axis=self.name,
            )
        self._start_move(position)

    @abc.abstractmethod
    def enable(self) -> None: ...

    @abc.abstractmethod
    def home(self, timeout: float) -> None: ...

    @abc.abstractmethod
    def _start_move(self, position: float) -> None: ...

    @abc.abstractmethod
    def position(self) -> float: ...

    @abc.abstractmethod
    def wait_in_position(self, timeout: float) -> None:
        """Block (no spinning) until in position; MotionTimeout or DeviceFault otherwise."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Ramp to standstill and return once the drive reports it (at most ``stopping_seconds``
        plus the drive's settle time later)."""

    def stopping_seconds(self) -> float:
        """The longest ramp to standstill at this axis' configured speed and deceleration (s)."""
        return 0.0

    @abc.abstractmethod
    def status(self) -> AxisStatus: ...

    @abc.abstractmethod
    def _shutdown(self) -> None: ...

    def shutdown(self) -> None:
        if self._shut_down:
            return
        self._shut_down = True
        self._shutdown()

    def __enter__(self) -> "Axis":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
