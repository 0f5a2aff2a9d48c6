"""Faults and recovery: the open fault, `clear-fault`, and what a start does after a crash.

Entering FAULT stops the rig first (nothing moves from there on) and records the fault for
`status` and the fleet. `clear-fault` re-arms every drive and only then leaves FAULT; when the
rig never started it first tries to start it again. At start, a crash record (daemon/persist.py)
left by a killed daemon is acted on: the interrupted inspection is stored as an ABORTED result,
its recording marked, and the stages stopped or sent to ``daemon.safe_pose``. When the rig could
not start, that waits until `clear-fault` starts it (the safe pose needs the stages).
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from acr.drivers.errors import DriverError

from .config import DaemonConfig
from .errors import DaemonError, RequestError
from .faults import classify
from .journal import DAEMON_LOGGER
from .persist import Activity, PersistedState
from .procedures import Procedures
from .records import InspectionResult, Outcome
from .resources import Resources
from .states import DaemonState, StateMachine

log = logging.getLogger(DAEMON_LOGGER)
S = DaemonState


@dataclass(frozen=True)
class Fault:
    """The open fault (`status`'s ``fault``, the fleet's status message); ``since``: Unix time."""

    error: str
    kind: str                          # daemon/error_kinds.py
    hint: str
    job_id: int | None                 # the job it ended, if a job did
    since: float
    rearm_error: str | None = None     # the last `clear-fault` that could not re-arm

    def to_json(self) -> dict:
        d: dict = {"error": self.error, "kind": self.kind, "hint": self.hint, "job_id": self.job_id,
                   "since": self.since}
        if self.rearm_error is not None:
            d["rearm_error"] = self.rearm_error
        return d


@dataclass(frozen=True)
class PendingRecovery:
    """A start-up's crash record and clean-up, kept until the rig starts."""

    previous: Activity | None
    removed: list                      # half-written bundles store.recover() removed
    finished: list                     # recordings procedures.finish_recordings() closed


class FaultRecovery:
    """Owner thread: enters and clears FAULT, acts on a crash record. ``fault_json`` and
    ``recovered`` are read from any thread (`status`)."""

    def __init__(self, config: DaemonConfig, procedures: Procedures, resources: Resources,
                 machine: StateMachine, persist: PersistedState) -> None:
        self.config = config
        self.procedures = procedures
        self.res = resources
        self.machine = machine
        self.persist = persist
        self._lock = threading.Lock()
        self._fault: Fault | None = None
        self._recovered: dict | None = None
        self.pending: PendingRecovery | None = None    # recovery waits for the rig
        self.done = False                              # the crash record was acted on (safe to clear)

    # ---------------------------------------------------------------- the fault
    def fault_json(self) -> dict | None:
        with self._lock:
            return None if self._fault is None else self._fault.to_json()

    def recovered(self) -> dict | None:
        with self._lock:
            return self._recovered

    def error_text(self, default: str = "no fault recorded") -> str:
        with self._lock:
            return self._fault.error if self._fault else default

    def enter_exception(self, exc: BaseException, where: str) -> None:
        """FAULT for ``exc`` (its kind and hint from daemon/faults.py); ``where``: what raised it."""
        decision = classify(exc)
        self.enter(str(exc), decision.kind, decision.hint, None)

    def enter(self, error: str, kind: str, hint: str, job_id: int | None, *, stop: bool = True) -> None:
        """Record the fault and go to FAULT; ``stop``: stop the rig first."""
        if stop:
            self.stop_rig()
        with self._lock:
            self._fault = Fault(error, kind, hint, job_id, time.time())
        self.machine.transition(S.FAULT, f"{kind}: {error}"[:300])

    def stop_rig(self) -> None:
        if self.res.rig is None:       # it never started: nothing can move
            return
        try:
            self.res.rig.stop()        # a fault leaves nothing moving
        except Exception:
            log.exception("rig.stop() on fault failed")

    def _amend(self, **changes) -> None:
        with self._lock:
            if self._fault is not None:
                self._fault = replace(self._fault, **changes)

    # ---------------------------------------------------------------- clear-fault
    def clear(self, open_rig: Callable[[], DriverError | None], banner: Callable[[], str]) -> dict:
        """Re-arm the rig (reset + enable + verify every drive) and only then leave FAULT; an
        axis that refuses keeps the daemon in FAULT and is named in the error. ``open_rig``
        starts a rig that never started (its error, or None); ``banner`` is the start-up line."""
        if self.machine.state is not S.FAULT:
            raise RequestError(f"not in fault (state {self.machine.state.value})", hint="nothing to clear")
        if self.res.rig is None:             # the rig did not start: try its devices again
            failed = open_rig()
            if failed is not None:
                self._amend(error=str(failed), kind=classify(failed).kind, rearm_error=str(failed))
                raise DaemonError(f"clear-fault: the rig still does not start: {failed}",
                                  hint=f"the daemon stays in fault; {classify(failed).hint}") from None
            log.info("clear-fault: the rig started: %s", banner())
            if self.pending is not None:
                pending, self.pending = self.pending, None
                self.recover(pending)
                error = (self.recovered() or {}).get("safe_pose_error")
                if error:
                    raise DaemonError(f"clear-fault: the rig started, but recovery could not make the stages "
                                      f"safe: {error}", hint="the daemon stays in fault; see `acr status`")
        assert self.res.rig is not None
        try:
            self.res.rig.rearm()
        except DriverError as exc:
            self._amend(rearm_error=str(exc))
            raise DaemonError(f"clear-fault: the rig did not re-arm: {exc}",
                              hint=f"the daemon stays in fault; {classify(exc).hint}") from None
        with self._lock:
            cleared, self._fault = self._fault, None
        self.machine.transition(S.IDLE, "fault cleared by the operator; every drive reset, enabled and verified")
        return {"cleared": None if cleared is None else cleared.to_json(), "rearmed": True}

    # ---------------------------------------------------------------- after a crash
    def recover(self, pending: PendingRecovery) -> None:
        """After a crash or power loss: record what was interrupted; make the stages safe."""
        previous = pending.previous
        if previous is None or previous.activity == "idle":
            self.persist.clear()
            self.done = True
            return
        what = f"{previous.activity} of site '{previous.site}' (job {previous.job_id}, pid {previous.pid})"
        log.warning("recovering: the previous daemon was interrupted during %s", what)
        info: dict = {"interrupted": previous.activity, "site": previous.site, "job_id": previous.job_id,
                      "iteration": previous.iteration, "removed_partial_writes": [str(p) for p in pending.removed],
                      "finished_recordings": [str(p) for p in pending.finished]}
        rig, store = self.res.rig, self.res.store
        assert rig is not None and store is not None
        try:
            rig.stop()
            if self.config.daemon.safe_pose:
                rig.move_axes(self.config.daemon.safe_pose)
                info["safe_pose"] = "reached"
        except Exception as exc:       # recorded, and the daemon starts in FAULT below
            info["safe_pose_error"] = str(exc)
            log.error("recovery: could not make the stages safe: %s", exc)
        if previous.activity == "inspecting" and self._result_stored(previous):
            info["result_already_stored"] = True     # finished, but the idle state was lost
        elif previous.activity == "inspecting":
            result = InspectionResult(
                site=previous.site, method=self.config.policy.method, outcome=Outcome.ABORTED,
                reason=(f"interrupted after iteration {previous.iteration} by a daemon crash or power loss "
                        f"(pid {previous.pid}); recorded at restart"),
                iterations=previous.iteration, afd_px=float("nan"), per_iteration=(),
                final_axis_positions=self.res.positions_or(previous.axis_positions), final_image=None,
                sim_seconds=0.0, compute_seconds=0.0, wall_seconds=max(0.0, time.time() - previous.started),
                started=previous.started, recording=previous.recording,
            )
            try:
                info["result_id"] = store.save_result(previous.site, result)
            except DaemonError as exc:
                info["result_error"] = str(exc)
                log.error("recovery: could not store the aborted result: %s", exc)
        if previous.recording:
            text = (f"aborted at restart: the {previous.activity.replace('_', ' ')} of job {previous.job_id} was "
                    f"interrupted after iteration {previous.iteration} by a daemon crash or power loss"
                    + (f"; recorded as result {info['result_id']}" if info.get("result_id") else ""))
            info["recording_marked"] = self.procedures.mark_interrupted(previous.recording, text,
                                                                        previous.iteration + 1)
        with self._lock:
            self._recovered = info
        self.persist.clear()
        self.done = True
        if "safe_pose_error" in info and self.machine.state is not S.FAULT:
            self.enter_exception(RuntimeError(info["safe_pose_error"]), "recovery")

    def _result_stored(self, previous: Activity) -> bool:
        assert self.res.store is not None
        try:
            # one job at a time: a result of this site started after the job did is the job's
            return any(r.started >= previous.started for r in self.res.store.results(previous.site))
        except DaemonError:
            return False
