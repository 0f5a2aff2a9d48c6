"""The daemon's jobs: one typed record per job, and the book of running, queued and finished ones.

A job is an inspection or a reference capture of one site. Its ``JobRecord`` is what the socket
(`status`, `job`), the CLI and the fleet link report about it: ``JobRecord.to_json`` is the one
place that turns it into the wire form. The owner thread writes records (daemon/job_runner.py);
the control I/O threads read them through ``JobBook`` under its lock.
"""
from __future__ import annotations

import enum
import math
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Final

from .errors import BusyError, NotFoundError
from .states import DaemonState

JOBS_KEPT: Final = 32             # finished jobs answerable by `job` (bounded: the daemon runs for months)


def jsonable(obj: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN) in nested dicts/lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


class JobKind(enum.Enum):
    """What a job does; the value is the request's name (`inspect`, `reference_capture`)."""

    INSPECT = "inspect"
    REFERENCE_CAPTURE = "reference_capture"

    @property
    def state(self) -> DaemonState:
        """The daemon's state while a job of this kind runs."""
        return DaemonState.INSPECTING if self is JobKind.INSPECT else DaemonState.CAPTURING_REFERENCE

    @property
    def activity(self) -> str:
        """The persisted activity (daemon/persist.py) a crash leaves behind."""
        return "inspecting" if self is JobKind.INSPECT else "capturing_reference"

    @property
    def recording_kind(self) -> str:
        """The recording's kind (daemon/procedures.py make_recorder)."""
        return "inspection" if self is JobKind.INSPECT else "reference"


class JobStatus(enum.Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


@dataclass
class JobProgress:
    """A running job's progress, as the observer hooks report it (SI units; NaN reads as null)."""

    phase: str | None = None
    iteration: int = 0
    S_m: float | None = None
    afd_px: float | None = None
    n_matches: int | None = None
    detail: str | None = None             # None: no phase reported yet (the key is absent)
    true_error_mm: float | None = None    # twin only
    iterated: bool = False                # an iteration was reported (true_error_mm is shown)

    def to_json(self) -> dict:
        d: dict = {"phase": self.phase, "iteration": self.iteration, "S_m": self.S_m, "afd_px": self.afd_px,
                   "n_matches": self.n_matches}
        if self.detail is not None:
            d["detail"] = self.detail
        if self.iterated:
            d["true_error_mm"] = self.true_error_mm
        return jsonable(d)


@dataclass(frozen=True)
class CapturedReference:
    """What a reference capture stored (the reply of a finished `reference_capture` job)."""

    reference_id: str
    features: int
    aux_features: int
    planes: int | None
    axis_positions: dict[str, float]


@dataclass
class JobRecord:
    """One job from its acceptance to its end. Seconds are Unix time (``started``, ``finished``)
    or durations; ``result`` is the stored result's summary (daemon/job_runner.py result_summary)."""

    job_id: int
    kind: JobKind
    site: str
    note: str = ""
    status: JobStatus = JobStatus.QUEUED
    started: float | None = None
    progress: JobProgress = field(default_factory=JobProgress)
    recording: str | None = None          # the recording's path ("" when none was opened)
    recording_error: str | None = None    # none opened, or it stopped short
    reference: CapturedReference | None = None     # reference_capture, done
    reference_id: str | None = None       # inspect, done: the reference it was measured against
    result_id: str | None = None          # inspect, finished (None: the result could not be stored)
    result: dict | None = None            # inspect, done
    error: str | None = None
    error_kind: str | None = None         # daemon/error_kinds.py
    hint: str | None = None
    finished: float | None = None
    daemon_hook_seconds: float = 0.0      # the daemon's own observer hooks
    observer_seconds: float | None = None  # every observer (hooks + recorder); None: none ran
    job_seconds: float = 0.0

    def to_json(self) -> dict:
        """The wire form (`job`, `status`, the fleet's job message); keys absent when they do not apply."""
        if self.status is JobStatus.QUEUED:
            return {"job_id": self.job_id, "status": self.status.value}
        d: dict = {"job_id": self.job_id, "kind": self.kind.value, "site": self.site, "started": self.started,
                   "status": self.status.value}
        if self.status is JobStatus.RUNNING:
            d["progress"] = self.progress.to_json()
            return jsonable(d)
        for key in ("recording", "recording_error"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key)
        if self.kind is JobKind.INSPECT:
            if self.status is JobStatus.DONE:
                d.update(reference_id=self.reference_id, result_id=self.result_id, result=self.result)
            else:
                d["result_id"] = self.result_id
        elif self.reference is not None:
            r = self.reference
            d.update(reference_id=r.reference_id, features=r.features, aux_features=r.aux_features,
                     planes=r.planes, axis_positions=dict(r.axis_positions))
        for key in ("error", "error_kind", "hint"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key)
        d.update(finished=self.finished, daemon_hook_seconds=self.daemon_hook_seconds,
                 observer_seconds=self.observer_seconds, job_seconds=self.job_seconds)
        return jsonable(d)


class JobBook:
    """Every job the daemon knows: the running one, the queue, the last JOBS_KEPT finished.

    Thread-safe: the owner thread adds, starts, updates and finishes jobs; the control I/O
    threads read replies (``reply``, ``status_view``) and drop queued jobs (``drop``)."""

    def __init__(self, kept: int = JOBS_KEPT) -> None:
        self._lock = threading.Lock()
        self._kept = kept
        self._running: JobRecord | None = None
        self._queued: deque[JobRecord] = deque()
        self._finished: OrderedDict[int, JobRecord] = OrderedDict()
        self._next_id = 1

    # ---------------------------------------------------------------- owner thread
    def new(self, kind: JobKind, site: str, note: str, *, queue_limit: int | None = None) -> JobRecord:
        """A new job with the next id; queued when ``queue_limit`` is given (BusyError when full)."""
        with self._lock:
            if queue_limit is not None and len(self._queued) >= queue_limit:
                raise BusyError(f"inspection queue full ({queue_limit})")
            job = JobRecord(self._next_id, kind, site, note)
            self._next_id += 1
            if queue_limit is not None:
                self._queued.append(job)
        return job

    def next_queued(self) -> JobRecord | None:
        with self._lock:
            return self._queued.popleft() if self._queued else None

    def start(self, job: JobRecord, started: float) -> None:
        """The job runs (visible to `job` and `status` from here on)."""
        with self._lock:
            job.status, job.started, job.progress = JobStatus.RUNNING, started, JobProgress()
            self._running = job

    def set_phase(self, phase: str, detail: str) -> None:
        with self._lock:
            if self._running is not None:
                self._running.progress.phase = phase
                self._running.progress.detail = detail

    def set_iteration(self, index: int, S_m: float, afd_px: float, n_matches: int,
                      true_error_mm: float | None) -> float | None:
        """The running job's latest iteration; returns the job's start (None when none runs)."""
        with self._lock:
            if self._running is None:
                return None
            p = self._running.progress
            p.iteration, p.S_m, p.afd_px, p.n_matches = index, S_m, afd_px, n_matches
            p.true_error_mm, p.iterated = true_error_mm, True
            return self._running.started

    def finish(self, job: JobRecord, status: JobStatus) -> None:
        """The job ended with ``status`` (DONE or FAILED): kept for `job`, the oldest forgotten.
        Until here it reads as running, whatever the owner already wrote into it."""
        with self._lock:
            job.status = status
            if self._running is job:
                self._running = None
            self._finished[job.job_id] = job
            while len(self._finished) > self._kept:
                self._finished.popitem(last=False)

    # ---------------------------------------------------------------- any thread
    def running_id(self) -> int | None:
        with self._lock:
            return None if self._running is None else self._running.job_id

    def drop(self, job_id: int) -> tuple[bool, int]:
        """Drop job ``job_id`` from the queue: (it is the running one, how many were dropped)."""
        with self._lock:
            running = self._running is not None and self._running.job_id == job_id
            queued = [j for j in self._queued if j.job_id == job_id]
            for j in queued:
                self._queued.remove(j)
        return running, len(queued)

    def drop_all(self) -> tuple[bool, int]:
        """Empty the queue: (a job runs, how many were dropped)."""
        with self._lock:
            dropped = len(self._queued)
            self._queued.clear()
            return self._running is not None, dropped

    def reply(self, job_id: int) -> dict:
        """The `job` request's answer; NotFoundError for a job not (or no longer) known."""
        with self._lock:
            if self._running is not None and self._running.job_id == job_id:
                return {"job": self._running.to_json()}
            if job_id in self._finished:
                return {"job": self._finished[job_id].to_json()}
            for j in self._queued:
                if j.job_id == job_id:
                    return {"job": j.to_json()}
        raise NotFoundError(f"no job {job_id} (only the last {self._kept} are kept)", hint="`acr history SITE`")

    def status_view(self) -> dict:
        """The `status` reply's job fields: the running job, the last finished one, the queue."""
        with self._lock:
            last = next(reversed(self._finished.values()), None)
            return {"job": None if self._running is None else self._running.to_json(),
                    "last_job": None if last is None else last.to_json(),
                    "queued": [{"job_id": j.job_id, "kind": j.kind.value, "site": j.site} for j in self._queued]}
