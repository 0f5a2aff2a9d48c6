"""Error class -> daemon state + hint, in one place (CONTRIBUTING.md: typed errors mapped once).

A job (reference capture or inspection) that raises ends in the state this table gives:
IDLE when the rig is known to be safe and usable (the scene or the request was the problem),
FAULT when hardware or the daemon itself needs a person (cleared with `acr clear-fault`).
The first entry whose class the error is an instance of wins, so specific classes come first.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from drivers.errors import (
    CaptureError, CommunicationError, DeviceFault, DriverConfigError, DriverError, FirmwareVersionError,
    LimitError, MotionAborted, MotionTimeout, NotSupportedError,
)
from estimation.errors import DegenerateGeometryError, EstimationError, InputError, TooFewFeaturesError

from .errors import (
    BusyError, ConfigError, CorruptBundleError, DaemonError, DiskError, ExistsError, FaultStateError, NotFoundError, RequestError,
    StoreError,
)
from .inspection import InspectionAborted
from .states import DaemonState


@dataclass(frozen=True)
class FaultDecision:
    state: DaemonState
    kind: str          # short machine-readable name for the control socket ("limit", "device_fault")
    hint: str


IDLE, FAULT = DaemonState.IDLE, DaemonState.FAULT

FAULT_TABLE: Final[tuple[tuple[type[BaseException], FaultDecision], ...]] = (
    # refused before anything moved: the rig is where it was
    (LimitError, FaultDecision(IDLE, "limit", "a target lies outside the travel limits; nothing moved. "
                                              "Check the stage position and the reference of this site")),
    (NotSupportedError, FaultDecision(IDLE, "unsupported", "this rig has no such function; nothing moved")),
    # stopped on request (abort, shutdown): every axis ramped to standstill, nothing is wrong
    (MotionAborted, FaultDecision(IDLE, "aborted", InspectionAborted.default_hint)),
    (MotionTimeout, FaultDecision(FAULT, "motion_timeout", "an axis did not reach its target; check for an "
                                  "obstruction or a stalled drive, then `acr clear-fault`")),
    (DeviceFault, FaultDecision(FAULT, "device_fault", "a drive reports a fault (code above); fix it at the "
                                "device, then `acr clear-fault`")),
    (CommunicationError, FaultDecision(FAULT, "communication", "a device stopped answering; check power, "
                                       "cabling and the bus, then `acr clear-fault`")),
    (CaptureError, FaultDecision(FAULT, "capture", "no usable frame from the camera; check the camera and "
                                 "the trigger board, then `acr clear-fault`")),
    (FirmwareVersionError, FaultDecision(FAULT, "firmware", "a device speaks an unsupported protocol "
                                         "version; update the device or the driver")),
    (DriverConfigError, FaultDecision(FAULT, "driver_config", "fix the [rig] section of the config and "
                                      "restart the daemon")),
    (DriverError, FaultDecision(FAULT, "driver", "a driver failed; see the journal, then `acr clear-fault`")),
    # the scene, not the machine: the rig is fine, the inspection failed
    (TooFewFeaturesError, FaultDecision(IDLE, "too_few_features", "too few matches: check the light, "
                                        "occlusions and the view, or capture a new reference")),
    (DegenerateGeometryError, FaultDecision(IDLE, "degenerate", "the views do not determine the pose "
                                            "(e.g. no baseline); capture a new reference")),
    (InputError, FaultDecision(IDLE, "estimation_input", "the images or intrinsics were unusable; see the "
                               "journal")),
    (EstimationError, FaultDecision(IDLE, "estimation", "the pose could not be estimated; see the journal")),
    (InspectionAborted, FaultDecision(IDLE, "aborted", InspectionAborted.default_hint)),
    (CorruptBundleError, FaultDecision(IDLE, "corrupt_bundle", "the stored reference failed verification; "
                                       "capture the reference again")),
    (NotFoundError, FaultDecision(IDLE, "not_found", NotFoundError.default_hint)),
    (FaultStateError, FaultDecision(FAULT, "fault", FaultStateError.default_hint)),
    (ExistsError, FaultDecision(IDLE, "exists", ExistsError.default_hint)),
    # a full or read-only disk: the daemon keeps answering; jobs fail at their first write
    (DiskError, FaultDecision(IDLE, "disk", DiskError.default_hint)),
    (StoreError, FaultDecision(IDLE, "store", "check the store directory and `acr sites`")),
    (BusyError, FaultDecision(IDLE, "busy", BusyError.default_hint)),
    (RequestError, FaultDecision(IDLE, "request", RequestError.default_hint)),
    (ConfigError, FaultDecision(FAULT, "config", ConfigError.default_hint)),
    (DaemonError, FaultDecision(IDLE, "daemon", "see the journal")),
)

INTERNAL: Final = FaultDecision(FAULT, "internal", "an internal error (a bug): see the journal "
                                "(journalctl -u acr), then `acr clear-fault`")


def classify(exc: BaseException) -> FaultDecision:
    """The state a job's error leads to, and what the operator should do."""
    for cls, decision in FAULT_TABLE:
        if isinstance(exc, cls):
            hint = getattr(exc, "hint", "") if isinstance(exc, DaemonError) else ""
            return FaultDecision(decision.state, decision.kind, hint or decision.hint)
    return INTERNAL
