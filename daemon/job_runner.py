"""The job runner: accepts a job, runs it on the owner thread, and says how it ended.

A job goes QUEUED (or straight to) RUNNING, then DONE or FAILED (daemon/jobs.py JobStatus);
the daemon goes INSPECTING / CAPTURING_REFERENCE while it runs and IDLE or FAULT after
(daemon/STATES.md). Whatever happens inside, a job ends with its recording closed, its crash
record cleared, the fleet told, and its record kept for `job`.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from .config import DaemonConfig
from .control import Request
from .errors import BusyError, DaemonError, ExistsError, FaultStateError, NotFoundError
from .faults import classify
from .inspection import InspectionAborted
from .job_recording import JobObserver, JobRecording, TimedGroup, iteration_line, result_line
from .jobs import CapturedReference, JobBook, JobKind, JobRecord, JobStatus, jsonable
from .journal import DAEMON_LOGGER
from .observer import InspectionObserver
from .persist import Activity, PersistedState
from .procedures import Procedures
from .records import InspectionResult, IterationRecord, Outcome
from .recovery import FaultRecovery
from .resources import Resources
from .retention import apply_retention, check_free_space
from .states import OBSERVER_PHASES, DaemonState, StateMachine

log = logging.getLogger(DAEMON_LOGGER)
S = DaemonState


def result_summary(result: InspectionResult) -> dict:
    """The result without per-iteration detail, plus the per-iteration AFD/S trace (short)."""
    d = result.to_json()
    per = d.pop("per_iteration")
    d["trace"] = [{"iteration": r["iteration"], "afd_px": r["afd_px"], "S_m": r["S_m"],
                   "predicted_displacement_px": r["predicted_displacement_px"],
                   "predicted_displacement_sigma_px": r["predicted_displacement_sigma_px"],
                   "failed": r["failed"], "true_error_mm": r.get("true_error_mm")} for r in per]
    return jsonable(d)


class JobRunner:
    """Runs jobs on the owner thread. ``between_steps()`` serves waiting requests during a job;
    ``abort`` / ``stop`` are the daemon's Events (set from any thread)."""

    def __init__(self, config: DaemonConfig, procedures: Procedures, resources: Resources, book: JobBook,
                 recording: JobRecording, machine: StateMachine, persist: PersistedState, faults: FaultRecovery,
                 *, abort: threading.Event, stop: threading.Event, between_steps: Callable[[], None]) -> None:
        self.config = config
        self.procedures = procedures
        self.res = resources
        self.book = book
        self.recording = recording
        self.machine = machine
        self.persist = persist
        self.faults = faults
        self._abort = abort
        self._stop = stop
        self._between_steps = between_steps
        self._ref_cache: tuple[str, str | None, Any] | None = None   # one reference: (site, id, data)

    # ---------------------------------------------------------------- acceptance
    def accept(self, req: Request, *, busy: bool) -> JobRecord:
        """A new job for `inspect` / `reference_capture`, or the error that refuses it. ``busy``:
        a job runs, so the new one is queued (an inspection that may queue) or refused."""
        kind = JobKind(req.cmd)
        site = req.fields["site"]
        if site not in self.config.sites:
            raise NotFoundError(f"unknown site '{site}' (configured: {', '.join(sorted(self.config.sites)) or 'none'})",
                                hint="add a [sites.NAME] table to the config")
        if self.machine.state is S.FAULT:
            raise FaultStateError(f"in fault: {self.faults.error_text('')}", hint="fix the cause, then `acr clear-fault`")
        store = self.res.store
        assert store is not None
        current = store.current_id(site)
        if kind is JobKind.INSPECT and current is None:
            raise NotFoundError(f"site '{site}' has no reference", hint=f"capture one: `acr reference capture {site}`")
        if kind is JobKind.REFERENCE_CAPTURE and current is not None and not req.fields.get("force", False):
            raise ExistsError(f"site '{site}' has a current reference ({current}); a new capture would replace it",
                              hint=f"`acr reference capture {site} --force` replaces it (the old one stays in "
                                   f"`acr history {site}`)")
        if busy and not (kind is JobKind.INSPECT and self.may_queue(req)):
            raise BusyError(f"busy with job {self.book.running_id()}; '{req.cmd}' refused")
        # a job it could not record or store is refused, not run half-recorded (daemon/retention.py)
        check_free_space({"logs": self.config.daemon.logs_dir, "state": self.config.daemon.state_dir},
                         self.config.recording.min_free_mb)
        return self.book.new(kind, site, req.fields.get("note", ""),
                             queue_limit=self.config.daemon.max_queue if busy else None)

    def may_queue(self, req: Request) -> bool:
        """A scheduled inspection (`acr inspect --queue`) waits its turn whatever queue_inspections says."""
        return self.config.daemon.queue_inspections or bool(req.fields.get("queue"))

    def next_queued(self) -> JobRecord | None:
        return self.book.next_queued() if self.machine.state is S.IDLE else None

    # ---------------------------------------------------------------- one job
    def run(self, job: JobRecord) -> None:
        target = job.kind.state
        started = time.time()
        self._abort.clear()
        rig = self.res.rig
        if rig is not None and not self._stop.is_set():
            rig.clear_interrupt()
        self.machine.transition(target, f"{job.kind.value} {job.site} (job {job.job_id})")
        self.book.start(job, started)
        if self.res.fleet is not None:
            self.res.fleet.job_started(job.job_id, job.kind.value, job.site, started)
        own = JobObserver(self._on_phase, lambda r: self._on_iteration(job, r), self._between_steps, self._abort)
        observer: TimedGroup | None = None
        t_job = time.perf_counter()
        if rig is not None:
            rig.last_error = None
        outcome = JobStatus.FAILED
        next_state = S.IDLE
        try:
            job.recording_error = self.recording.open(job.job_id, job.site, job.kind.recording_kind)
            # the recorder first: its per-iteration flush is on disk before the daemon's hook
            # persists that iteration (a kill -9 in between left a state naming an iteration
            # the recording did not hold)
            self.recording.set_axis_kinds(rig)
            observer = TimedGroup(self.recording.recorder, own)
            job.recording = self.recording.path
            # the transition that started the job came before its recording existed
            self.recording.event(f"state -> {target.value}: {job.kind.value} {job.site} (job {job.job_id})", "INFO")
            self.recording.log_state(target.value)
            self._save_activity(job, started, iteration=0)
            if job.kind is JobKind.REFERENCE_CAPTURE:
                job.reference = self._capture(job, observer)
                log.info("job %d: reference %s of %s stored (%s features, %s planes)", job.job_id,
                         job.reference.reference_id, job.site, job.reference.features, job.reference.planes)
            else:
                self._inspect(job, observer)
                next_state = self._state_after_failed_result(job)
                assert job.result is not None
                log.log(logging.INFO if job.result["outcome"] == Outcome.CONVERGED.value else logging.WARNING,
                        "%s", result_line(job.job_id, job.site, {"result": job.result, "result_id": job.result_id}))
            outcome = JobStatus.DONE
        except Exception as exc:
            decision = classify(exc)
            log.log(decision.error_kind.log_level, "job %d (%s %s) failed [%s]: %s",
                    job.job_id, job.kind.value, job.site, decision.kind, exc)
            job.error, job.error_kind, job.hint = getattr(exc, "message", None) or str(exc), decision.kind, decision.hint
            if job.kind is JobKind.INSPECT:
                job.result_id = self._store_failed(job, started, exc, decision.kind)
            next_state = decision.state
            self.recording.event(f"fault [{decision.kind}]: {job.error}"[:300], "ERROR")
            if decision.kind == "internal":
                log.debug("traceback of job %d", job.job_id, exc_info=True)
        finally:
            self._end(job, outcome, next_state, own, observer, t_job)

    def _end(self, job: JobRecord, outcome: JobStatus, next_state: DaemonState, own: JobObserver,
             observer: TimedGroup | None, t_job: float) -> None:
        """Close the recording, clear the crash record, tell the fleet, change state, keep the record."""
        # the closing transition comes after the recording is closed: announce it in the file
        after = S.STOPPING if self._stop.is_set() else next_state
        self.recording.event(f"job {job.job_id} {outcome.value}; next state {after.value}"
                             + (f" ({job.error_kind}: {job.error})"[:300] if next_state is S.FAULT else ""),
                             "ERROR" if next_state is S.FAULT else "INFO")
        self.recording.log_state(after.value)
        fault = self.recording.close()
        if fault:                          # the job's outcome stands; the recording is short
            job.recording_error = fault
        if job.kind is JobKind.INSPECT:
            self.apply_retention()
        job.finished = time.time()
        job.daemon_hook_seconds = own.hook_seconds
        job.observer_seconds = None if observer is None else observer.seconds
        job.job_seconds = time.perf_counter() - t_job
        # not durable (saves ~18 ms a job): if a power cut loses it, recovery finds this job's
        # result already stored (started after the job) and records nothing twice
        try:
            self.persist.clear(sync=False)
        except (DaemonError, OSError) as exc:   # a full disk must not leave the job 'running'
            log.error("job %d: the persisted state could not be cleared: %s", job.job_id, exc)
        if self.res.fleet is not None:         # queued before the job reads as finished
            self.res.fleet.job_finished(job.job_id, dataclasses.replace(job, status=outcome).to_json())
        # the state changes before the job reads as finished: a client that sees "done"
        # and sends the next request finds the daemon idle
        in_fault = False
        try:
            if self._stop.is_set():
                pass                       # the daemon's shutdown goes to STOPPING from here
            elif next_state is S.FAULT:
                # FAULT first (nothing moves the rig from here on), the job reads as failed,
                # then the fault's own stop: the failing move has stopped every axis already,
                # and a second stop of a device that no longer answers costs its reply timeout
                self.faults.enter(job.error or "", job.error_kind or "fault", job.hint or "", job.job_id, stop=False)
                in_fault = True
            else:
                self.machine.transition(S.IDLE, f"job {job.job_id} {outcome.value}")
        finally:
            self.book.finish(job, outcome)
            if in_fault:
                self.faults.stop_rig()

    # ---------------------------------------------------------------- observer hooks (during a job)
    def _on_phase(self, phase: str, detail: str) -> None:
        mapped = OBSERVER_PHASES.get(phase)
        self.book.set_phase(phase, detail)
        if mapped is not None and self.machine.state is S.INSPECTING:
            self.machine.set_phase(mapped, detail or phase)
        self._between_steps()

    def _on_iteration(self, job: JobRecord, r: IterationRecord) -> None:
        started = self.book.set_iteration(r.index, float(r.scale_m), float(r.afd_px), int(r.n_matches),
                                          r.true_error_mm)
        self._save_activity(job, time.time() if started is None else started, iteration=r.index,
                            positions=r.axis_positions, durable=False)
        log.info("%s", iteration_line(job.job_id, r))
        self._between_steps()

    # ---------------------------------------------------------------- the procedures
    def _capture(self, job: JobRecord, observer: InspectionObserver) -> CapturedReference:
        assert self.res.rig is not None and self.res.store is not None
        ref = self.procedures.capture_reference(self.res.rig, job.site, self.config, observer)
        if self._abort.is_set():       # a late abort: nothing is stored, and the job says so
            raise InspectionAborted("aborted after the captures; no reference stored")
        ref_id = self.res.store.save_reference(ref, note=job.note)
        self.recording.label_reference(ref_id)
        return CapturedReference(ref_id, len(ref.features), len(ref.aux_features),
                                 None if ref.planes is None else ref.planes.n_planes, dict(ref.axis_positions))

    def _inspect(self, job: JobRecord, observer: InspectionObserver) -> None:
        assert self.res.rig is not None and self.res.store is not None
        from .change_history import classify_result_changes
        from .hand_eye import keep_learned_hand_eye, load_stored_hand_eye

        store = self.res.store
        reference = self._reference(job.site)
        stored, problem = load_stored_hand_eye(store)
        if problem:
            self.recording.event(problem, "WARNING")
        result = self.procedures.run_inspection(self.res.rig, reference, self.config, observer, stored)
        if self.recording.recorder is not None and not result.recording:
            result = dataclasses.replace(result, recording=self.recording.path)
        reference_id = reference.meta.get("reference_id")
        result = classify_result_changes(result, store.results(job.site), reference_id or "")
        result_id = store.save_result(job.site, result, reference_id)
        self.recording.set_properties(result_id=result_id, reference_id=reference_id)
        for note in keep_learned_hand_eye(store, result, result_id):
            self.recording.event(note, "WARNING" if "remount" in note else "INFO")
        job.reference_id, job.result_id, job.result = reference_id, result_id, result_summary(result)

    def calibrate_hand_eye(self, fields: dict) -> dict:
        """`acr rig calibrate-hand-eye` (daemon/rig_control.py): measure and store the hand-eye pose."""
        from .hand_eye import calibrate_and_store
        from .procedures import inspection_config

        assert self.res.rig is not None and self.res.store is not None
        reply = calibrate_and_store(self.res.rig, self.res.store, inspection_config(self.config).features, fields)
        self.recording.event(f"hand-eye calibrated: {reply['hand_eye_id']} ({reply['report']['reason']})", "INFO")
        return reply

    def _reference(self, site: str):
        """The site's current reference, verified at its first load and kept while it stays
        current (decoding and checking a bundle costs ~70 ms at 640 px, seconds at full size)."""
        store = self.res.store
        assert store is not None
        current = store.current_id(site)
        cached = self._ref_cache
        if cached is not None and cached[0] == site and cached[1] == current:
            return cached[2]
        self._ref_cache = None
        reference = store.load_reference(site)
        self._ref_cache = (site, reference.meta.get("reference_id"), reference)
        return reference

    # ---------------------------------------------------------------- how it ended
    def _state_after_failed_result(self, job: JobRecord) -> DaemonState:
        """A FAILED result caused by a driver error may still need FAULT (motion timeout, ...)."""
        rig = self.res.rig
        assert rig is not None and job.result is not None
        if job.result["outcome"] != Outcome.FAILED.value or rig.last_error is None:
            return S.IDLE
        decision = classify(rig.last_error)
        job.error, job.error_kind, job.hint = str(rig.last_error), decision.kind, decision.hint
        return decision.state

    def _store_failed(self, job: JobRecord, started: float, exc: BaseException, kind: str) -> str | None:
        """An inspection that raised is still a result (FAILED), so history shows it; ``kind``:
        ``exc``'s error kind (daemon/faults.py classify, as run() found it)."""
        store = self.res.store
        assert store is not None
        # a device that stopped answering would cost its reply timeout per read
        positions = dict(self.res.rig.known_positions) if kind == "communication" and self.res.rig is not None \
            else self.res.positions_or({})
        result = InspectionResult(
            site=job.site, method=self.config.policy.method,
            outcome=Outcome.ABORTED if kind == "aborted" else Outcome.FAILED,
            reason=f"{kind}: {getattr(exc, 'message', None) or exc}", iterations=0,
            afd_px=float("nan"), per_iteration=(), final_axis_positions=positions,
            final_image=None, sim_seconds=0.0, compute_seconds=0.0, wall_seconds=time.time() - started,
            started=started, recording=self.recording.path)
        try:
            return store.save_result(job.site, result)
        except Exception as store_exc:
            log.error("could not store the failed result of job %d: %s", job.job_id, store_exc)
            return None

    def _save_activity(self, job: JobRecord, started: float, iteration: int, *, positions: dict | None = None,
                       durable: bool = True) -> None:
        positions = self.res.positions_or({}) if positions is None else dict(positions)
        activity = Activity(activity=job.kind.activity, site=job.site, job_id=job.job_id, started=started,
                            iteration=iteration, recording=self.recording.path, axis_positions=positions)
        if durable:
            self.persist.save(activity)
        else:
            self.persist.save_progress(activity)

    def apply_retention(self) -> None:
        """[retention]: never lets a deletion problem touch the job or the start-up."""
        try:
            apply_retention(self.res.store, self.config.daemon.logs_dir, self.config.retention,
                            sites=self.config.sites)
        except Exception:
            log.exception("retention failed; nothing more is deleted until the next inspection")
