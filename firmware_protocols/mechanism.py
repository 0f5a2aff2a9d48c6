"""What a device emulator drives: the physical axis behind the wire protocol.

The emulators in this package speak the wire contracts; where the axis physically is belongs to
whoever supplies the mechanism (the digital twin's ``twin.plant.AxisPlant``, or a plain
``ProfileGenerator`` in protocol tests). Positions are SI (m or rad).
"""
from __future__ import annotations

from typing import Protocol

from .motion_profile import MotionLimits


class Mechanism(Protocol):
    """One axis mechanism as an emulator sees it."""

    name: str
    limits: MotionLimits

    def command_move(self, target: float, speed: float | None = None, accel: float | None = None) -> float:
        """Start moving to ``target``; returns the time until in position (s)."""

    def stop(self) -> None:
        """Decelerate to standstill (the controller's stop ramp)."""

    def freeze(self) -> None:
        """Stop dead where it is (the mechanism blocks)."""

    def set_position(self, position: float) -> None:
        """Set the position without motion."""

    def position(self) -> float:
        """The current position."""

    def is_moving(self) -> bool:
        """True while the profile runs."""

    def in_position(self) -> bool:
        """True once the profile ended and the axis settled."""

    def remaining_seconds(self) -> float:
        """Time until in position (0 when there)."""
