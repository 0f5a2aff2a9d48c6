"""Commissioning requests served on the daemon's owner thread (``acr rig ...``, ``acr trigger ping``).

The daemon owns the hardware, so these go through it like jobs do. Which state allows what
(``refusal``): status and positions are read-only and answered in any state (between steps while
a job runs); the trigger ping is answered when idle or in fault (a diagnosis); home, move, jog and
capture only when idle. A driver error is classified as for inspections (daemon/faults.py): a
limit refusal leaves the daemon idle, a fault or a timeout puts it in FAULT with the rig stopped.

Units at this edge: positions, targets and steps are keyed ``<axis>_<unit>`` (``x_mm``,
``yaw_deg``), the rule of ``daemon.safe_pose`` (daemon/config_schema.py POSE_UNITS): mm or m for a
linear axis, deg or rad for a rotary one. SI inside; travel limits are enforced by the drivers
before anything moves (``Rig.move_axes``).
"""
from __future__ import annotations

import base64
import math
import time
from collections.abc import Callable, Mapping
from typing import Final

import cv2
import numpy as np

from acr.drivers.errors import CaptureError, DriverError, MotionTimeout
from acr.drivers.rig import AxisReport, Rig

from .config_schema import POSE_UNITS
from .control import Request
from .errors import BusyError, FaultStateError, RequestError, RigCommandError
from .faults import classify
from .states import DaemonState

RIG_READ: Final = frozenset({"rig_status", "rig_positions"})
RIG_DIAGNOSE: Final = frozenset({"trigger_ping"})
RIG_ACT: Final = frozenset({"rig_home", "rig_move", "rig_jog", "rig_capture", "rig_calibrate_hand_eye"})
RIG_COMMANDS: Final = RIG_READ | RIG_DIAGNOSE | RIG_ACT

# Default bounds of one manual motion: the inspection procedure's move timeout
# (daemon/inspection.py InspectionConfig.move_timeout_s) and the rig's homing timeout default.
DEFAULT_MOVE_TIMEOUT_S: Final = 120.0
DEFAULT_HOME_TIMEOUT_S: Final = 120.0
DEFAULT_CAPTURE_TIMEOUT_S: Final = 30.0     # a rendered twin frame takes seconds on a loaded 2-core machine
# Eight motions, nine captures and SIFT on each: ~35 s on the twin at 640 px on a loaded 2-core machine.
DEFAULT_CALIBRATION_TIMEOUT_S: Final = 900.0
LINEAR_UNITS: Final = ("mm", "m")
ROTARY_UNITS: Final = ("deg", "rad")
SATURATED: Final = 255          # uint8 full scale


def refusal(cmd: str, state: DaemonState, job_id: int | None = None) -> BusyError | FaultStateError | None:
    """Why ``cmd`` cannot run in ``state`` (None when it can), as the error to raise."""
    if cmd in RIG_READ:
        return None
    if state in (DaemonState.INSPECTING, DaemonState.CAPTURING_REFERENCE):
        return BusyError(f"'{cmd}' refused: a job is running ({state.value}, job {job_id})",
                         hint="wait for it (`acr status`) or stop it (`acr abort`)")
    if state is DaemonState.FAULT and cmd in RIG_ACT:
        return FaultStateError(f"'{cmd}' refused in fault")
    if state not in (DaemonState.IDLE, DaemonState.FAULT):
        return BusyError(f"'{cmd}' refused while {state.value}", hint="retry when the daemon is idle")
    return None


DEFAULT_BUDGETS_S: Final = {"rig_home": DEFAULT_HOME_TIMEOUT_S, "rig_move": DEFAULT_MOVE_TIMEOUT_S,
                             "rig_jog": DEFAULT_MOVE_TIMEOUT_S, "rig_capture": DEFAULT_CAPTURE_TIMEOUT_S,
                             "rig_calibrate_hand_eye": DEFAULT_CALIBRATION_TIMEOUT_S}


def default_budget_s(cmd: str) -> float:
    return DEFAULT_BUDGETS_S.get(cmd, 0.0)


def reply_budget_s(req: Request) -> float:
    """How long the request may keep the owner thread (the asking thread waits that long more)."""
    return float(req.fields.get("timeout_s", default_budget_s(req.cmd)))


def own_deadline(cmd: str, timeout_s: float | None, exc: DriverError) -> bool:
    """True when ``exc`` is the client's own shorter deadline running out, not a device failing:
    a timeout (motion or capture) under a ``timeout_s`` the client chose below the default
    budget. Below that budget a slow device and a short budget look the same, so the daemon does
    not go to FAULT on the client's word (a 1 ms --timeout-s faulted the daemon); a
    device that fails otherwise (drive fault, lost communication) still does."""
    return (timeout_s is not None and isinstance(exc, (MotionTimeout, CaptureError))
            and timeout_s < default_budget_s(cmd))


def axis_unit(linear: bool) -> str:
    return "mm" if linear else "deg"


def to_edge(value_si: float, linear: bool) -> float:
    return value_si * 1e3 if linear else math.degrees(value_si)


def edge_positions(q: Mapping[str, float], linear: Mapping[str, bool]) -> dict[str, float]:
    """SI axis positions keyed ``<axis>_mm`` / ``<axis>_deg`` (the keys ``rig_move`` accepts)."""
    return {f"{n}_{axis_unit(linear[n])}": to_edge(v, linear[n]) for n, v in q.items()}


def si_values(raw: Mapping[str, object], linear: Mapping[str, bool], what: str) -> dict[str, float]:
    """``{"x_mm": 5, "yaw_deg": 1}`` -> SI per axis; RequestError names the bad key."""
    if not raw:
        raise RequestError(f"{what}: give at least one <axis>_<unit> value", hint=_axes_hint(linear))
    out: dict[str, float] = {}
    for key, value in raw.items():
        axis, _, unit = str(key).rpartition("_")
        if axis not in linear:
            raise RequestError(f"{what}: '{key}' names no axis of this rig", hint=_axes_hint(linear))
        allowed = LINEAR_UNITS if linear[axis] else ROTARY_UNITS
        if unit not in allowed:
            raise RequestError(f"{what}: '{key}': axis {axis} is {'linear' if linear[axis] else 'rotary'}, "
                               f"its unit is {' or '.join(allowed)}", hint=_axes_hint(linear))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise RequestError(f"{what}: '{key}' must be a finite number, got {value!r}")
        if axis in out:
            raise RequestError(f"{what}: axis {axis} given twice")
        out[axis] = float(value) * POSE_UNITS[unit]
    return out


def _axes_hint(linear: Mapping[str, bool]) -> str:
    return "axes: " + ", ".join(f"{n}_{axis_unit(lin)}" for n, lin in linear.items())


def _axis_json(a: AxisReport) -> dict:
    u = axis_unit(a.linear)
    return {"name": a.name, "kind": "linear" if a.linear else "rotary", "unit": u,
            f"position_{u}": to_edge(a.position, a.linear),
            f"limits_{u}": [to_edge(a.limits[0], a.linear), to_edge(a.limits[1], a.linear)],
            "homed": a.homed, "enabled": a.enabled, "fault": a.fault, "device": a.device}


def image_summary(image: np.ndarray) -> dict:
    """Numbers an operator checks on a test capture: size, levels, clipping, focus."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return {"width": int(image.shape[1]), "height": int(image.shape[0]),
            "channels": 1 if image.ndim == 2 else int(image.shape[2]),
            "mean": float(grey.mean()), "min": int(grey.min()), "max": int(grey.max()),
            "saturated_fraction": float(np.mean(grey >= SATURATED)),
            # variance of the Laplacian: a relative focus measure (higher = sharper)
            "sharpness": float(cv2.Laplacian(grey, cv2.CV_64F).var())}


class RigCommands:
    """Serves RIG_COMMANDS on the owner thread. ``on_fault(exc, where)`` puts the daemon in FAULT."""

    def __init__(self, rig: Rig, rig_type: str, on_fault: Callable[[BaseException, str], None],
                 calibrate_hand_eye: Callable[[dict], dict] | None = None) -> None:
        self.rig = rig
        self.rig_type = rig_type
        self.on_fault = on_fault
        self.calibrate_hand_eye = calibrate_hand_eye     # daemon/hand_eye.py, bound by the service
        # the handlers by command, one entry per name of RIG_COMMANDS (a test checks they agree)
        self.handlers: dict[str, Callable[[dict], dict]] = {
            "rig_status": self._rig_status, "rig_positions": self._rig_positions, "rig_home": self._rig_home,
            "rig_move": self._rig_move, "rig_jog": self._rig_jog, "rig_capture": self._rig_capture,
            "rig_calibrate_hand_eye": self._rig_calibrate_hand_eye, "trigger_ping": self._trigger_ping,
        }

    def serve(self, req: Request) -> dict:
        handler = self.handlers[req.cmd]
        try:
            return handler(req.fields)
        except DriverError as exc:
            given = req.fields.get("timeout_s")
            if own_deadline(req.cmd, given, exc):
                self.rig.stop()
                raise RigCommandError(
                    f"{req.cmd}: its own --timeout-s {given:g} s ran out ({exc}); the rig was stopped, no fault",
                    kind="deadline", hint=f"give a longer --timeout-s, or none (default {default_budget_s(req.cmd):g} s)"
                ) from None
            decision = classify(exc)
            if decision.state is DaemonState.FAULT:
                self.on_fault(exc, req.cmd)
            raise RigCommandError(str(exc), kind=decision.kind, hint=decision.hint) from None

    def _linear(self) -> dict[str, bool]:
        return {a.name: a.linear for a in self.rig.axes_report()}

    def _rig_status(self, fields: dict) -> dict:
        axes = self.rig.axes_report()
        intr = self.rig.intrinsics
        K = intr.K
        return {"rig": self.rig_type, "axes": [_axis_json(a) for a in axes],
                "camera": {"width": intr.width, "height": intr.height, "fx_px": float(K[0, 0]),
                           "fy_px": float(K[1, 1]), "cx_px": float(K[0, 2]), "cy_px": float(K[1, 2]),
                           "hfov_deg": intr.horizontal_fov_deg(), "distortion": intr.has_distortion}}

    def _rig_positions(self, fields: dict) -> dict:
        linear = self._linear()
        return {"positions": edge_positions(self.rig.axis_positions(), linear)}

    def _rig_home(self, fields: dict) -> dict:
        t0 = time.monotonic()
        self.rig.home(float(fields.get("timeout_s", DEFAULT_HOME_TIMEOUT_S)))
        return {"seconds": time.monotonic() - t0, **self._rig_positions(fields)}

    def _rig_move(self, fields: dict) -> dict:
        linear = self._linear()
        return self._move(si_values(fields["targets"], linear, "rig_move"), linear, fields)

    def _rig_jog(self, fields: dict) -> dict:
        linear = self._linear()
        steps = si_values(fields["steps"], linear, "rig_jog")
        q = self.rig.axis_positions()
        return self._move({n: q[n] + d for n, d in steps.items()}, linear, fields)

    def _move(self, targets: dict[str, float], linear: dict[str, bool], fields: dict) -> dict:
        report = self.rig.move_axes(targets, float(fields.get("timeout_s", DEFAULT_MOVE_TIMEOUT_S)))
        return {"targets": edge_positions(report.target_positions, linear),
                "reached": edge_positions(report.reached_positions, linear), "seconds": report.seconds,
                "positions": edge_positions(self.rig.axis_positions(), linear)}

    def _rig_capture(self, fields: dict) -> dict:
        frame = self.rig.capture(float(fields.get("timeout_s", DEFAULT_CAPTURE_TIMEOUT_S)))
        ok, data = cv2.imencode(".png", frame.image)
        if not ok:
            raise RequestError("rig_capture: the frame could not be encoded as PNG")
        return {**image_summary(frame.image), "sequence": frame.sequence, "timestamp_s": frame.timestamp,
                "exposure_s": frame.exposure_s, "format": "png", "data_b64": base64.b64encode(data).decode("ascii")}

    def _rig_calibrate_hand_eye(self, fields: dict) -> dict:
        if self.calibrate_hand_eye is None:
            raise RequestError("rig_calibrate_hand_eye: this daemon has no reference store to keep the result in")
        return self.calibrate_hand_eye(fields)

    def _trigger_ping(self, fields: dict) -> dict:
        p = self.rig.ping_trigger()
        return {"device": p.device, "protocol": p.protocol, "firmware_build": p.firmware_build,
                "round_trip_ms": p.round_trip_s * 1e3, "trigger_count": p.trigger_count,
                "uptime_s": p.uptime_s, "output_fault": p.output_fault}
