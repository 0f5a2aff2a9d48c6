"""What a job leaves behind while it runs: its recording, its observers, its journal lines.

``JobRecording`` holds the running job's recording (one per job; daemon/recorder.py's
RerunRecorder, or an in-test recorder that has only some of its hooks). ``JobObserver`` is the
daemon's own listener on a job (phases, iterations, abort, queue service); ``TimedGroup`` runs
the recorder and it and measures the time they take inside the procedure.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Final

from acr.drivers.errors import DriverError
from acr.drivers.rig import Rig
from acr.estimation.geometry import rotation_angle

from .config import DaemonConfig
from .journal import DAEMON_LOGGER
from .observer import InspectionObserver, IterationContext, ObserverGroup
from .procedures import Procedures
from .records import IterationRecord

log = logging.getLogger(DAEMON_LOGGER)

# How long a finished job waits for its recording's final rewrite (~0.1-0.2 s measured); well
# under WatchdogSec=30 s of acr.service (daemon/health.py feeds it while the owner progresses).
RELABEL_WAIT_S: Final = 10.0


def iteration_line(job_id: int, r: IterationRecord) -> str:
    """The journal line of one ACR iteration."""
    s = f"S {r.scale_m * 1e3:.1f} mm" if math.isfinite(r.scale_m) else "S unknown"
    afd = f"AFD {r.afd_px:.2f} px" if math.isfinite(r.afd_px) else "AFD not computed"
    rot_deg = math.degrees(rotation_angle(r.R_cur_ref))
    return (f"job {job_id} iteration {r.index}: {s}, rotation {rot_deg:.3f} deg, {afd}, "
            f"{r.planes} planes, {r.n_matches} matches" + (f" ({r.note})" if r.note else ""))


def result_line(job_id: int, site: str, record: dict) -> str:
    """The journal line of one inspection result (``record``: the job's wire form, JobRecord.to_json)."""
    res = record["result"]
    afd = "-" if res.get("afd_px") is None else f"{res['afd_px']:.2f} px"
    return (f"job {job_id} result {record.get('result_id')} of {site}: {res['outcome']} after "
            f"{res['iterations']} iterations, AFD {afd}, {res.get('wall_seconds') or 0.0:.1f} s"
            + (f" ({res['reason']})" if res.get("reason") else ""))


class TimedGroup(ObserverGroup):
    """ObserverGroup that also measures the time spent in every observer (the daemon's overhead
    inside the procedure: its own hooks and the recorder)."""

    def __init__(self, *observers: InspectionObserver | None) -> None:
        super().__init__(*observers)
        self.seconds = 0.0

    def _each(self, name: str, *args) -> None:
        t0 = time.perf_counter()
        try:
            super()._each(name, *args)
        finally:
            self.seconds += time.perf_counter() - t0

    def should_abort(self) -> bool:
        t0 = time.perf_counter()
        try:
            return super().should_abort()
        finally:
            self.seconds += time.perf_counter() - t0


class JobObserver(InspectionObserver):
    """The daemon's own listener on a job: phases, progress, abort, and queue service.

    ``on_phase(phase, detail)`` and ``on_iteration(record)`` update the job; ``between_steps()``
    serves the requests waiting meanwhile; ``abort`` is the daemon's abort Event."""

    def __init__(self, on_phase: Callable[[str, str], None], on_iteration: Callable[[IterationRecord], None],
                 between_steps: Callable[[], None], abort: threading.Event) -> None:
        self._on_phase = on_phase
        self._on_iteration = on_iteration
        self._between_steps = between_steps
        self._abort = abort
        self.hook_seconds = 0.0        # daemon time spent in these hooks (overhead figure)

    def on_phase(self, phase: str, detail: str = "") -> None:
        t0 = time.perf_counter()
        self._on_phase(phase, detail)
        self.hook_seconds += time.perf_counter() - t0

    def on_iteration(self, ctx: IterationContext) -> None:
        t0 = time.perf_counter()
        self._on_iteration(ctx.record)
        self.hook_seconds += time.perf_counter() - t0

    def should_abort(self) -> bool:
        t0 = time.perf_counter()
        self._between_steps()
        self.hook_seconds += time.perf_counter() - t0
        return self._abort.is_set()


class JobRecording:
    """The running job's recording, if any (owner thread). Hooks that only RerunRecorder has
    (in-test recorders may lack them) are skipped; none of them raises."""

    def __init__(self, config: DaemonConfig, procedures: Procedures) -> None:
        self._config = config
        self._procedures = procedures
        self.recorder: InspectionObserver | None = None
        self._axis_linear: dict[str, bool] | None = None   # axis -> linear, for the recordings' units

    def open(self, job_id: int, site: str, kind: str) -> str | None:
        """Open the job's recording; returns why none was opened (a full logs folder stops
        recording, never the job), or None."""
        try:
            self.recorder = self._procedures.make_recorder(self._config, site, kind)
        except Exception as exc:
            log.error("job %d: no recording (%s: %s); the job runs without one", job_id, type(exc).__name__, exc)
            self.recorder = None
            return f"recording: none opened in {self._config.daemon.logs_dir}: {exc}"[:300]
        return None

    @property
    def path(self) -> str:
        return str(getattr(self.recorder, "path", "") or "")

    # RerunRecorder's hooks beyond InspectionObserver (daemon/recorder.py); each is a no-op when
    # no recording is open or the recorder (an in-test one) lacks it.
    def _hook(self, name: str) -> Callable[..., None] | None:
        return getattr(self.recorder, name, None)

    def event(self, text: str, level: str) -> None:
        """A line of the recording's event log (its log_event never raises)."""
        if (fn := self._hook("log_event")) is not None:
            fn(text, level)

    def log_state(self, state: str) -> None:
        """The daemon's state on the recording's state timeline."""
        if (fn := self._hook("log_state")) is not None:
            fn("daemon", state)

    def set_properties(self, **values: str | float | int | None) -> None:
        if (fn := self._hook("set_properties")) is not None:
            fn(**values)

    def label_reference(self, reference_id: str) -> None:
        if (fn := self._hook("label_reference")) is not None:
            fn(reference_id)

    def set_axis_kinds(self, rig: Rig | None) -> None:
        """mm / deg in the recording: axis name -> linear, asked once (the chain does not change)."""
        if self._axis_linear is None and rig is not None:
            try:
                self._axis_linear = {a.name: a.linear for a in rig.axes_report()}
            except DriverError:             # a rig that cannot say (NotSupportedError): SI curves
                self._axis_linear = {}
        if (fn := self._hook("set_axis_kinds")) is not None:
            fn(self._axis_linear or {})

    def close(self) -> str | None:
        """Close the job's recording; returns its fault (it stopped short), or None."""
        recorder, self.recorder = self.recorder, None
        if recorder is None:
            return None
        recorder.close()
        # The file is rewritten once more (its own recording id, the blueprint) and replaced:
        # wait for that before the job reads as done, so that a client opening the recording
        # never races the replacement (seen: `rerun rrd verify` read a manifest of the old
        # file and chunks of the new one).
        wait = getattr(recorder, "wait_finished", None)      # RerunRecorder's, as the hooks above
        if wait is not None and not wait(RELABEL_WAIT_S):
            log.warning("recording %s: relabelling still running; it keeps the shared id until the next start",
                        getattr(recorder, "path", "?"))
        return getattr(recorder, "fault", None) or None
