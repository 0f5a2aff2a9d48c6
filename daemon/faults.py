"""Error class -> daemon state + hint, in one place (CONTRIBUTING.md: typed errors mapped once).

A job (reference capture or inspection) that raises ends in the state its kind gives
(daemon/error_kinds.py, the one vocabulary of kinds, states, priorities and exit codes):
IDLE when the rig is known to be safe and usable (the scene or the request was the problem),
FAULT when hardware or the daemon itself needs a person (cleared with `acr clear-fault`).
The first entry whose class the error is an instance of wins, so specific classes come first.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Final

from acr.drivers.errors import (
    CaptureError, CommunicationError, DeviceFault, DriverConfigError, DriverError, FirmwareVersionError,
    LimitError, MotionAborted, MotionTimeout, NotSupportedError,
)
from acr.estimation.errors import DegenerateGeometryError, EstimationError, InputError, TooFewFeaturesError

from .error_kinds import ErrorKind
from .errors import (
    BusyError, ConfigError, CorruptBundleError, DaemonError, DiskError, ExistsError, FaultStateError, NotFoundError, RequestError,
    InspectionAborted, StoreError,
)
from .states import DaemonState


@dataclass(frozen=True)
class FaultDecision:
    error_kind: ErrorKind
    hint: str

    @property
    def state(self) -> DaemonState:
        return self.error_kind.state

    @property
    def kind(self) -> str:
        """The wire name for the control socket ("limit", "device_fault")."""
        return self.error_kind.value


FAULT_TABLE: Final[tuple[tuple[type[BaseException], FaultDecision], ...]] = (
    # refused before anything moved: the rig is where it was
    (LimitError, FaultDecision(ErrorKind.LIMIT, "a target lies outside the travel limits; nothing moved. "
                                                   "Check the stage position and the reference of this site")),
    (NotSupportedError, FaultDecision(ErrorKind.UNSUPPORTED, "this rig has no such function; nothing moved")),
    # stopped on request (abort, shutdown): every axis ramped to standstill, nothing is wrong
    (MotionAborted, FaultDecision(ErrorKind.ABORTED, InspectionAborted.default_hint)),
    (MotionTimeout, FaultDecision(ErrorKind.MOTION_TIMEOUT, "an axis did not reach its target; check for an "
                                  "obstruction or a stalled drive, then `acr clear-fault`")),
    (DeviceFault, FaultDecision(ErrorKind.DEVICE_FAULT, "a drive reports a fault (code above); fix it at the "
                                "device, then `acr clear-fault`")),
    (CommunicationError, FaultDecision(ErrorKind.COMMUNICATION, "a device stopped answering; check power, "
                                       "cabling and the bus, then `acr clear-fault`")),
    (CaptureError, FaultDecision(ErrorKind.CAPTURE, "no usable frame from the camera; check the camera and "
                                 "the trigger board, then `acr clear-fault`")),
    (FirmwareVersionError, FaultDecision(ErrorKind.FIRMWARE, "a device speaks an unsupported protocol "
                                         "version; update the device or the driver")),
    (DriverConfigError, FaultDecision(ErrorKind.DRIVER_CONFIG, "fix the [rig] section of the config and "
                                      "restart the daemon")),
    (DriverError, FaultDecision(ErrorKind.DRIVER, "a driver failed; see the journal, then `acr clear-fault`")),
    # the scene, not the machine: the rig is fine, the inspection failed
    (TooFewFeaturesError, FaultDecision(ErrorKind.TOO_FEW_FEATURES, "too few matches: check the light, "
                                        "occlusions and the view, or capture a new reference")),
    (DegenerateGeometryError, FaultDecision(ErrorKind.DEGENERATE, "the views do not determine the pose "
                                            "(e.g. no baseline); capture a new reference")),
    (InputError, FaultDecision(ErrorKind.ESTIMATION_INPUT, "the images or intrinsics were unusable; see the "
                               "journal")),
    (EstimationError, FaultDecision(ErrorKind.ESTIMATION, "the pose could not be estimated; see the journal")),
    (InspectionAborted, FaultDecision(ErrorKind.ABORTED, InspectionAborted.default_hint)),
    (CorruptBundleError, FaultDecision(ErrorKind.CORRUPT_BUNDLE, "the stored reference failed verification; "
                                       "capture the reference again")),
    (NotFoundError, FaultDecision(ErrorKind.NOT_FOUND, NotFoundError.default_hint)),
    (FaultStateError, FaultDecision(ErrorKind.FAULT, FaultStateError.default_hint)),
    (ExistsError, FaultDecision(ErrorKind.EXISTS, ExistsError.default_hint)),
    # a full or read-only disk: the daemon keeps answering; jobs fail at their first write
    (DiskError, FaultDecision(ErrorKind.DISK, DiskError.default_hint)),
    (StoreError, FaultDecision(ErrorKind.STORE, "check the store directory and `acr sites`")),
    (BusyError, FaultDecision(ErrorKind.BUSY, BusyError.default_hint)),
    (RequestError, FaultDecision(ErrorKind.REQUEST, RequestError.default_hint)),
    (ConfigError, FaultDecision(ErrorKind.CONFIG, ConfigError.default_hint)),
    (DaemonError, FaultDecision(ErrorKind.DAEMON, "see the journal")),
)

INTERNAL: Final = FaultDecision(ErrorKind.INTERNAL, "an internal error (a bug): see the journal "
                                "(journalctl -u acr), then `acr clear-fault`")


def classify(exc: BaseException) -> FaultDecision:
    """The state a job's error leads to, and what the operator should do."""
    for cls, decision in FAULT_TABLE:
        if isinstance(exc, cls):
            hint = getattr(exc, "hint", "") if isinstance(exc, DaemonError) else ""
            return dataclasses.replace(decision, hint=hint or decision.hint)
    return INTERNAL


def exit_code_for(exc: BaseException) -> tuple[int, str]:
    """(exit code, error kind's wire name) of an exception that reached the CLI."""
    from .control import ReplyError, UnreachableError

    if isinstance(exc, ReplyError):
        return ErrorKind.named(exc.kind).exit_code, exc.kind
    if isinstance(exc, UnreachableError):
        kind = ErrorKind.NOT_RUNNING
    elif isinstance(exc, (ConfigError, DriverConfigError)):
        kind = ErrorKind.CONFIG
    elif isinstance(exc, (DaemonError, DriverError, EstimationError)):
        kind = ErrorKind.named(getattr(exc, "kind", "") or classify(exc).kind)
    else:
        kind = ErrorKind.INTERNAL
    return kind.exit_code, kind.value
