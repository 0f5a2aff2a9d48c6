"""The rig interface that the inspection procedure drives (daemon/inspection.py).

Implemented by the pure twin (twin/twin_rig.py), and by ``AxesRig`` (drivers/axes_rig.py)
over real or emulated axis drivers and a camera. Frames:
- ``base``: the fixed rig base; ``ee``: the end effector (the hand); ``cam``: the camera.
- A motion request is ``T_ee_new``, the desired new end-effector pose expressed in the current
  end-effector frame (X_ee_cur = R X_ee_new + t). With the hand-eye taken as identity the
  i2ACR step is T_ee_new = T_cur_ref (the estimated relative camera pose).
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from acr.estimation.geometry import Pose

from .errors import NotSupportedError
from .truth import GroundTruth


@dataclass(frozen=True)
class Frame:
    """One captured image. ``image``: HxW (grey) or HxWx3 (BGR) uint8 at full resolution.
    ``exposure_s``: the exposure it was taken with (0: the source does not say); a bracketed
    capture (``Rig.capture_exposure``) has ``meta["exposure_scale"]``, the scale the camera took."""

    image: np.ndarray
    timestamp: float                  # trigger time, seconds (board clock or sim clock)
    sequence: int                     # trigger sequence number
    exposure_s: float = 0.0
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class AxisReport:
    """One axis as the commissioning commands show it. SI units (m or rad); ``limits`` are the
    travel limits a target must respect (the chain's and the drive's, whichever is tighter)."""

    name: str
    linear: bool                           # False: rotary
    position: float                        # measured, m or rad
    limits: tuple[float, float]            # m or rad
    homed: bool | None = None              # None: the device does not say
    enabled: bool | None = None
    fault: str = ""                        # the device's fault text ("" = no fault)
    device: str = ""


@dataclass(frozen=True)
class TriggerPing:
    """The trigger board's answer to a ping, and its status."""

    device: str
    protocol: str                          # "major.minor"
    firmware_build: int
    round_trip_s: float                    # ping request to reply, host clock
    trigger_count: int
    uptime_s: float
    output_fault: bool


@dataclass(frozen=True)
class MoveReport:
    """What a commanded end-effector motion did."""

    target_positions: dict[str, float]     # per axis, SI (m / rad)
    reached_positions: dict[str, float]    # per axis, SI, measured after settling
    seconds: float                         # motion time (simulated on the twin, wall otherwise)
    unexecuted: Pose | None = None         # part of T_ee_new the axes cannot produce (None = all done)


# A bracketed exposure, as a multiple of the configured one: shorter by up to 2^10, longer by up to 16.
EXPOSURE_SCALE_RANGE = (2.0 ** -10, 16.0)


def check_exposure_scale(scale: float) -> float:
    """``scale`` as a float, or ValueError naming the accepted range."""
    lo, hi = EXPOSURE_SCALE_RANGE
    if not lo <= float(scale) <= hi:
        raise ValueError(f"exposure scale {scale!r} outside [{lo:g}, {hi:g}]")
    return float(scale)


class Rig(abc.ABC):
    """A camera on a motion stage. One owner (the daemon's main loop) calls these methods."""

    @abc.abstractmethod
    def capture(self, timeout: float = 10.0) -> Frame:
        """Trigger and return a fresh frame; CaptureError if none arrives in time."""

    def capture_exposure(self, scale: float, timeout: float = 10.0) -> Frame:
        """Trigger one frame at ``scale`` times the configured exposure (a bracket; the next
        ``capture`` is at the configured exposure again). NotSupportedError when the camera
        cannot set its exposure; ValueError for a scale outside EXPOSURE_SCALE_RANGE."""
        raise NotSupportedError(f"{type(self).__name__} cannot set its exposure")

    @abc.abstractmethod
    def move_relative(self, T_ee_new: Pose, timeout: float = 60.0) -> MoveReport:
        """Move the end effector to T_ee_new (new ee pose in the current ee frame).

        Every axis target is checked against its travel limits before anything moves
        (LimitError). Blocks until all axes are in position or raises MotionTimeout.
        """

    @abc.abstractmethod
    def move_axes(self, positions: dict[str, float], timeout: float = 60.0) -> MoveReport:
        """Move the named axes to absolute positions (SI), limits checked first."""

    @abc.abstractmethod
    def axis_positions(self) -> dict[str, float]:
        """Measured positions per axis, SI units."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop all motion now (safe to call from the shutdown path, never raises)."""

    def interrupt(self, reason: str) -> None:
        """Thread-safe (any thread, a signal handler): make the move in progress, and any move
        started before ``clear_interrupt``, stop all axes and raise MotionAborted. Rigs whose
        moves are instantaneous (the pure twin) have nothing to interrupt."""

    def clear_interrupt(self) -> None:
        """Owner thread, before a new job: moves are allowed again."""

    def rearm(self) -> None:
        """After a fault whose cause was removed: reset and re-enable every device, verify it,
        or raise the DriverError of the first axis that refuses (named). Rigs without devices
        (the pure twin) have nothing to re-arm."""

    @property
    @abc.abstractmethod
    def intrinsics(self):
        """estimation.camera_model.Intrinsics of the camera at full resolution."""

    def elapsed_seconds(self) -> float:
        """Rig time consumed so far (simulated on the twin: motion + capture). Wall rigs: 0."""
        return 0.0

    def ground_truth(self) -> GroundTruth | None:
        """The simulated rig's truth and controls (drivers/truth.py); None on hardware."""
        return None

    # -- commissioning (acr rig ..., acr trigger ping); optional per rig ---------------------
    def axes_report(self) -> list[AxisReport]:
        """Every axis: position, travel limits and what its device says (SI units)."""
        raise NotSupportedError(f"{type(self).__name__} cannot report its axes")

    def home(self, timeout: float = 120.0) -> None:
        """Run every axis' homing (the drive's configured method); MotionTimeout after ``timeout``."""
        raise NotSupportedError(f"{type(self).__name__} cannot home")

    def ping_trigger(self) -> TriggerPing:
        """Ping the trigger board (version, round trip); NotSupportedError without one."""
        raise NotSupportedError(f"{type(self).__name__} has no trigger board")

    @abc.abstractmethod
    def _shutdown(self) -> None: ...

    def shutdown(self) -> None:
        """Idempotent: stops motion and releases devices."""
        if getattr(self, "_rig_shut_down", False):
            return
        self._rig_shut_down = True
        try:
            self.stop()
        finally:
            self._shutdown()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
