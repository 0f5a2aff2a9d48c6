"""The daemon: one owner thread runs the state machine, the rig and every job.

Threads: the owner (the main thread, in ``Daemon.run``) and the control server's I/O threads.
The I/O threads never touch the rig or the state machine: ``status`` and ``job`` read a
lock-protected snapshot, ``abort`` sets an Event that the procedure's observer reads, and every
other request goes through ``queue.Queue`` to the owner, which answers it. While a job runs on
the owner thread, the observer hooks (called by the procedure between steps) drain the queue:
read-only requests are answered, new jobs are refused (BusyError) or queued if
``daemon.queue_inspections`` says so.

Shutdown has one idempotent path (``_shutdown``): SIGTERM/SIGINT only set Events; the owner
aborts the job, stops the rig, closes the recorder and the socket, notifies STOPPING; each step
is isolated so one failing step never skips the others. Crash recovery happens at start
(``_recover``): an inspection that was running is stored as an ABORTED result, the stages are
stopped (or sent to ``daemon.safe_pose``), and ``store.recover()`` removes half-written bundles.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from acr.daemon.composition import HOME_TIMEOUT_DEFAULT_S
from acr.drivers.axis import AxisKind, AxisTravel, TravelLimits
from acr.drivers.errors import DriverConfigError, DriverError, NotSupportedError
from acr.drivers.rig import Rig
from acr.drivers.truth import GroundTruth
from acr.estimation.geometry import rotation_angle

from .config import DaemonConfig, check_safe_pose
from .control import ControlServer, Request
from .errors import (
    BusyError, DaemonError, ExistsError, FaultStateError, NotFoundError, RequestError, StoreError,
)
from .faults import classify
from .fleet.link import FleetLink, start_link
from .inspection import InspectionAborted
from .health import START_BUDGET_S, HealthMonitor
from .observer import InspectionObserver, IterationContext, ObserverGroup
from .dirs import DirectoryLocks, claim_directories
from .persist import Activity, PersistedState
from .procedures import Procedures, default_procedures
from .records import InspectionResult, Outcome
from .retention import apply_retention, check_free_space, disk_figures
from .rig_control import RIG_COMMANDS, RIG_READ, RigCommands, refusal, reply_budget_s
from .sdnotify import Notifier
from .states import OBSERVER_PHASES, DaemonState, StateMachine, Transition

log = logging.getLogger(__name__)

# SIGQUIT would dump core without stopping the rig: it stops the daemon like SIGTERM. SIGHUP
# (reload) and SIGUSR1/2 default to an exit that leaves a motion running: logged and ignored.
STOP_SIGNALS: Final = (signal.SIGTERM, signal.SIGINT, signal.SIGQUIT)
IGNORED_SIGNALS: Final = (signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2)
TICK_S: Final = 0.5               # owner loop wake-up when idle: watchdog + stop checks (idle CPU ~0)
REPLY_TIMEOUT_S: Final = 30.0     # an I/O thread waits this long for the owner's answer
JOBS_KEPT: Final = 32             # finished jobs answerable by `job` (bounded: the daemon runs for months)
STATUS_TRANSITIONS: Final = 10    # transitions shown by `acr status`

S = DaemonState
READ_ONLY: Final = frozenset({"sites", "history"})
JOB_COMMANDS: Final = frozenset({"inspect", "reference_capture"})


@dataclass
class _Pending:
    """A request handed to the owner thread and the slot its reply comes back in."""

    request: Request
    done: threading.Event = field(default_factory=threading.Event)
    reply: dict | None = None
    error: BaseException | None = None
    cancelled: bool = False        # the asking thread gave up waiting: do not start anything for it

    def answer(self, reply: dict) -> None:
        self.reply = reply
        self.done.set()

    def fail(self, exc: BaseException) -> None:
        self.error = exc
        self.done.set()


# How long a finished job waits for its recording's final rewrite (~0.1-0.2 s measured); well
# under WatchdogSec=30 s of acr.service (daemon/health.py feeds it while the owner progresses).
RELABEL_WAIT_S = 10.0


@dataclass(frozen=True)
class _Job:
    job_id: int
    kind: str          # "inspect" or "reference_capture"
    site: str
    note: str = ""


def jsonable(obj: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN) in nested dicts/lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def result_summary(result: InspectionResult) -> dict:
    """The result without per-iteration detail, plus the per-iteration AFD/S trace (short)."""
    d = result.to_json()
    per = d.pop("per_iteration")
    d["trace"] = [{"iteration": r["iteration"], "afd_px": r["afd_px"], "S_m": r["S_m"],
                   "predicted_displacement_px": r["predicted_displacement_px"],
                   "predicted_displacement_sigma_px": r["predicted_displacement_sigma_px"],
                   "failed": r["failed"], "true_error_mm": r.get("true_error_mm")} for r in per]
    return jsonable(d)


def _home_timeout_s(config: DaemonConfig) -> float:
    """The rig's homing bound when it homes at start (daemon/composition.py's keys and default)."""
    rig = config.rig
    if rig.get("home_on_start") != "yes":
        return 0.0
    value = rig.get("home_timeout_s", HOME_TIMEOUT_DEFAULT_S)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else HOME_TIMEOUT_DEFAULT_S


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("acr")
    except PackageNotFoundError:     # running from a checkout that was never installed
        return "(not installed)"


def iteration_line(job_id: int, r) -> str:
    """The journal line of one ACR iteration (IterationRecord ``r``)."""
    s = f"S {r.scale_m * 1e3:.1f} mm" if math.isfinite(r.scale_m) else "S unknown"
    afd = f"AFD {r.afd_px:.2f} px" if math.isfinite(r.afd_px) else "AFD not computed"
    rot_deg = math.degrees(rotation_angle(r.R_cur_ref))
    return (f"job {job_id} iteration {r.index}: {s}, rotation {rot_deg:.3f} deg, {afd}, "
            f"{r.planes} planes, {r.n_matches} matches" + (f" ({r.note})" if r.note else ""))


def result_line(job_id: int, site: str, record: dict) -> str:
    """The journal line of one inspection result (``record["result"]`` from result_summary)."""
    res = record["result"]
    afd = "-" if res.get("afd_px") is None else f"{res['afd_px']:.2f} px"
    return (f"job {job_id} result {record.get('result_id')} of {site}: {res['outcome']} after "
            f"{res['iterations']} iterations, AFD {afd}, {res.get('wall_seconds') or 0.0:.1f} s"
            + (f" ({res['reason']})" if res.get("reason") else ""))


class WatchedRig(Rig):
    """The rig as the daemon hands it to the procedure: remembers the last driver error.

    The procedure turns driver errors into a FAILED result (daemon/inspection.py); the daemon
    still needs the error's class to choose between IDLE and FAULT (daemon/faults.py).
    The simulated rig's truth and controls come through ``ground_truth()`` (drivers/truth.py).
    """

    def __init__(self, inner: Rig, health: HealthMonitor | None = None) -> None:
        self.inner = inner
        self.health = health
        self.last_error: BaseException | None = None
        # the last positions read or reached: what a failed result records when a device no
        # longer answers (each read of it would cost its reply timeout)
        self.known_positions: dict[str, float] = {}

    def _watch(self, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except Exception as exc:
            self.last_error = exc
            raise

    def _waiting(self, what: str, timeout: float):
        """The health thread keeps feeding the watchdog through this bounded wait."""
        return contextlib.nullcontext() if self.health is None else self.health.waiting(what, timeout)

    def capture(self, timeout: float = 10.0):
        with self._waiting("capture", timeout):
            return self._watch(self.inner.capture, timeout)

    def move_relative(self, T_ee_new, timeout: float = 60.0):
        with self._waiting("move", timeout):
            return self._reached(self._watch(self.inner.move_relative, T_ee_new, timeout))

    def move_axes(self, positions, timeout: float = 60.0):
        with self._waiting("move", timeout):
            return self._reached(self._watch(self.inner.move_axes, positions, timeout))

    def _reached(self, report):
        reached = getattr(report, "reached_positions", None)
        if reached:
            self.known_positions = dict(reached)
        return report

    def axis_positions(self):
        positions = self._watch(self.inner.axis_positions)
        self.known_positions = dict(positions)
        return positions

    def axes_report(self):
        return self._watch(self.inner.axes_report)

    def home(self, timeout: float = 120.0):
        with self._waiting("homing", timeout):
            return self._watch(self.inner.home, timeout)

    def ping_trigger(self):
        return self._watch(self.inner.ping_trigger)

    def stop(self) -> None:
        self.inner.stop()

    def interrupt(self, reason: str) -> None:
        self.inner.interrupt(reason)

    def clear_interrupt(self) -> None:
        self.inner.clear_interrupt()

    def rearm(self) -> None:
        self._watch(self.inner.rearm)

    @property
    def intrinsics(self):
        return self.inner.intrinsics

    def elapsed_seconds(self) -> float:
        return self.inner.elapsed_seconds()

    def ground_truth(self) -> GroundTruth | None:
        return self.inner.ground_truth()

    def _shutdown(self) -> None:
        self.inner.shutdown()


class _TimedGroup(ObserverGroup):
    """ObserverGroup that also measures the time spent in every observer (the daemon's overhead
    inside the procedure: its own hooks and the recorder)."""

    def __init__(self, *observers: InspectionObserver) -> None:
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


class _JobObserver(InspectionObserver):
    """The daemon's own listener on a job: phases, progress, abort, and queue service."""

    def __init__(self, daemon: "Daemon", job: _Job) -> None:
        self.daemon = daemon
        self.job = job
        self.hook_seconds = 0.0        # daemon time spent in these hooks (overhead figure)

    def on_phase(self, phase: str, detail: str = "") -> None:
        t0 = time.perf_counter()
        self.daemon._on_phase(phase, detail)
        self.hook_seconds += time.perf_counter() - t0

    def on_iteration(self, ctx: IterationContext) -> None:
        t0 = time.perf_counter()
        self.daemon._on_iteration(self.job, ctx)
        self.hook_seconds += time.perf_counter() - t0

    def should_abort(self) -> bool:
        t0 = time.perf_counter()
        self.daemon._between_steps()
        self.hook_seconds += time.perf_counter() - t0
        return self.daemon._abort.is_set()


class Daemon:
    """The service. ``run()`` blocks on the calling (main) thread until stopped."""

    def __init__(self, config: DaemonConfig, *, procedures: Procedures | None = None,
                 notifier: Notifier | None = None) -> None:
        self.config = config
        self.procedures = procedures or default_procedures()
        self.notifier = notifier or Notifier()
        self._requests: queue.Queue[_Pending] = queue.Queue()
        self._abort = threading.Event()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._lock = threading.Lock()               # guards the status fields below
        self._job: dict | None = None               # the running job and its progress
        self._jobs: OrderedDict[int, dict] = OrderedDict()
        self._queued: deque[_Job] = deque()
        self._fault: dict | None = None
        self._recovered: dict | None = None
        self._next_job_id = 1
        self._started = time.time()
        self.machine = StateMachine(listeners=(self._on_transition,))
        self.persist = PersistedState(config.daemon.state_dir)
        self.rig: Rig | None = None
        self.store = None
        self.recorder = None                        # the running job's recording (one per job)
        self.server: ControlServer | None = None
        self.rig_commands: RigCommands | None = None
        self.fleet: FleetLink | None = None         # [fleet]: events/artifacts out (never blocks a job)
        self.health = HealthMonitor(self.notifier, server_alive=lambda: self.server is None or self.server.alive(),
                                    start_budget_s=START_BUDGET_S + _home_timeout_s(config))
        self._shut_down = False
        self._is_twin = False
        self._ref_cache: tuple[str, str | None, Any] | None = None   # one reference: (site, id, data)
        self._instance_lock: DirectoryLocks | None = None     # every directory it writes (daemon/dirs.py)
        self._manual: str | None = None             # the commissioning command moving the rig, if any
        self._axis_linear: dict[str, bool] | None = None   # axis -> linear, for the recordings' units
        self._pending_recovery: tuple | None = None   # _recover's arguments while the rig has not started
        self._manual_pending: _Pending | None = None  # ... and its request (the dead-man stop)
        self._in_flight: dict[int, _Pending] = {}   # id(Request) -> its pending answer (I/O threads)
        self._recovery_done = False                 # the crash record was acted on (safe to clear)

    # ================================================================= thread-safe entry points
    def request_stop(self, reason: str) -> None:
        """From a signal handler or any thread: only sets Events (the owner does the work) and
        interrupts a move in progress (the owner, blocked in it, then stops every axis)."""
        if not self._stop.is_set():
            self._stop_reason = reason
        self._abort.set()
        self._stop.set()
        self._interrupt_rig(f"stopping: {reason}")

    def _interrupt_rig(self, reason: str) -> None:
        rig = self.rig
        if rig is not None:
            rig.interrupt(reason)        # thread-safe: completes a Future the move waits on

    def handle(self, req: Request) -> dict:
        """Called on a control I/O thread for every valid request."""
        if req.cmd == "status":
            return self.status()
        if req.cmd == "job":
            return self._job_reply(req.fields["job_id"])
        if req.cmd == "abort":
            if "job_id" in req.fields:
                return self._abort_job(req.fields["job_id"])
            return self._request_abort()
        state = self.machine.snapshot().state
        if state is S.STOPPING:
            raise BusyError("the daemon is stopping", hint="wait for it to restart")
        if req.cmd in JOB_COMMANDS | {"sim_lighting", "sim_disturb"} and state in (S.INSPECTING, S.CAPTURING_REFERENCE):
            if not (req.cmd == "inspect" and (self.config.daemon.queue_inspections or req.fields.get("queue"))):
                raise BusyError(f"busy: {state.value} (job {self._current_job_id()}); '{req.cmd}' refused")
        refused = refusal(req.cmd, state, self._current_job_id()) if req.cmd in RIG_COMMANDS else None
        if refused is not None:
            raise refused
        pending = _Pending(req)
        with self._lock:
            self._in_flight[id(req)] = pending
        try:
            self._requests.put(pending)
            answered = pending.done.wait(REPLY_TIMEOUT_S + reply_budget_s(req))
        finally:
            with self._lock:
                self._in_flight.pop(id(req), None)
        if not answered:
            pending.cancelled = True
            raise DaemonError(f"the daemon did not answer '{req.cmd}' within {REPLY_TIMEOUT_S:g} s",
                              hint="it may be in a long motion; retry, see `acr status`")
        if pending.error is not None:
            raise pending.error
        assert pending.reply is not None
        return pending.reply

    def status(self) -> dict:
        snap = self.machine.snapshot()
        with self._lock:
            out = {
                "state": snap.state.value,
                "phase": None if snap.phase is None else snap.phase.value,
                "since": snap.since,
                "reason": snap.reason,
                "job": None if self._job is None else dict(self._job, progress=dict(self._job["progress"])),
                "last_job": next(reversed(self._jobs.values()), None),
                "queued": [{"job_id": j.job_id, "kind": j.kind, "site": j.site} for j in self._queued],
                "fault": self._fault,
                "recovered": self._recovered,
            }
        out.update(
            transitions=[t.to_json() for t in snap.transitions[-STATUS_TRANSITIONS:]],
            pid=os.getpid(), uptime_s=time.time() - self._started,
            config=str(self.config.source), socket=str(self.config.daemon.socket_path),
            logs_dir=str(self.config.daemon.logs_dir), state_dir=str(self.config.daemon.state_dir),
            rig={"type": str(self.config.rig.get("type", "")), "twin": self._is_twin},
            sites=sorted(self.config.sites),
            disk=disk_figures(self.config.daemon.logs_dir, self.config.daemon.state_dir, self.config.retention,
                              self.config.recording.min_free_mb),
            fleet=None if self.fleet is None else self.fleet.status(),
        )
        return jsonable(out)

    def _job_reply(self, job_id: int) -> dict:
        with self._lock:
            if self._job is not None and self._job["job_id"] == job_id:
                return {"job": dict(self._job, progress=dict(self._job["progress"]))}
            if job_id in self._jobs:
                return {"job": self._jobs[job_id]}
            if any(j.job_id == job_id for j in self._queued):
                return {"job": {"job_id": job_id, "status": "queued"}}
        raise NotFoundError(f"no job {job_id} (only the last {JOBS_KEPT} are kept)", hint="`acr history SITE`")

    def _abort_job(self, job_id: int) -> dict:
        """Abort one job (`acr inspect --wait` interrupted): the running one, or drop it from the
        queue; any other job, and a commissioning motion, go on."""
        with self._lock:
            running = self._job is not None and self._job["job_id"] == job_id
            queued = [j for j in self._queued if j.job_id == job_id]
            for j in queued:
                self._queued.remove(j)
        if running:
            self._abort.set()
            self._interrupt_rig(f"abort of job {job_id} requested by its waiting client")
            log.warning("abort of job %d requested by its waiting client", job_id)
        return {"aborting": running, "dropped_queued": len(queued)}

    def _request_abort(self) -> dict:
        with self._lock:
            running = self._job is not None
            manual = self._manual
            dropped = len(self._queued)
            self._queued.clear()
        if running:
            self._abort.set()
        if running or manual:
            self._interrupt_rig("abort requested by a control client")
            log.warning("abort requested by a control client")
        return {"aborting": running or manual is not None, "dropped_queued": dropped}

    def _manual_motion(self, pending: _Pending) -> dict:
        """A commissioning command that may move (owner thread): `acr abort` interrupts it, and
        so does its client closing the connection before the answer (a dead-man stop)."""
        assert self.rig_commands is not None and self.rig is not None
        req = pending.request
        if not self._stop.is_set():
            self.rig.clear_interrupt()
        with self._lock:
            if pending.cancelled:          # the client left before its motion started
                raise RequestError(f"'{req.cmd}' not started: its control connection was closed")
            self._manual = req.cmd
            self._manual_pending = pending
        try:
            return self.rig_commands.serve(req)
        finally:
            with self._lock:
                self._manual = None
                self._manual_pending = None

    def _connection_lost(self, req: Request) -> None:
        """From the control I/O thread: the client of ``req`` closed its connection before the
        answer. A commissioning motion it asked for stops at once (quick stop: nobody watches it
        any more); a job goes on (an unattended inspection must not depend on a client)."""
        if req.cmd in JOB_COMMANDS:      # received whole: it runs, whether or not it has started
            return
        with self._lock:
            pending = self._in_flight.get(id(req))
            if pending is None:
                return
            pending.cancelled = True
            moving = self._manual_pending is pending
        if moving:
            log.warning("the control connection of '%s' was lost during the motion: stopping the rig", req.cmd)
            self._interrupt_rig(f"the control connection of '{req.cmd}' was lost during the motion")

    def _current_job_id(self) -> int | None:
        with self._lock:
            return None if self._job is None else self._job["job_id"]

    # ================================================================= owner thread
    def run(self) -> int:
        """Start, serve until SIGTERM/SIGINT (or a fatal start-up error), shut down. Exit code.

        The instance lock comes first: a second daemon on the same state directory stops there,
        before it opens a bus, a file or the socket of the running one (InstanceLockedError)."""
        self._install_signals()
        self._instance_lock = claim_directories(self.config.daemon)
        self.health.start()        # EXTEND_TIMEOUT_USEC while starting (homing), then the watchdog
        try:
            self._start()
        except BaseException as exc:
            log.error("start-up failed: %s", exc)
            self._shutdown(f"start-up failed: {exc}")
            raise
        try:
            self._loop()
        finally:
            self._shutdown(self._stop_reason or "loop ended")
        return 0

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return          # tests run the daemon on a thread and stop it with request_stop()
        for sig in STOP_SIGNALS:
            signal.signal(sig, lambda signum, frame: self.request_stop(signal.Signals(signum).name))
        for sig in IGNORED_SIGNALS:
            signal.signal(sig, lambda signum, frame: log.warning(
                "%s ignored (no reload: restart the service to apply a new config)", signal.Signals(signum).name))

    def _start(self) -> None:
        d = self.config.daemon
        for p in (d.state_dir, d.logs_dir, d.runtime_dir):
            p.mkdir(parents=True, exist_ok=True)
        self.store = self.procedures.open_store(d.state_dir / "store")
        self.fleet = start_link(self.config, d.state_dir / "store", package_version())
        removed = self.store.recover()
        finished = self.procedures.finish_recordings(self.config)    # before any recorder exists
        for tmp in self.persist.remove_stale_temps():
            log.warning("removed %s (a state write a killed daemon left half-done)", tmp)
        previous = self.persist.load()
        self.procedures.validate(self.config)          # procedure/policy options fail at start, not at the first job
        start_fault = self._open_rig()
        if start_fault is None:
            self._recover(previous, removed, finished)
        else:                  # the crash record waits for the rig: its safe pose needs the stages
            self._pending_recovery = (previous, removed, finished)
        self._apply_retention()
        self.server = ControlServer(d.socket_path, self.handle, kind_of=lambda e: getattr(e, "kind", "") or classify(e).kind,
                                    workers=d.max_clients, timeout=d.client_timeout_s, on_lost=self._connection_lost)
        self.server.start()
        if start_fault is None:
            self.machine.transition(S.IDLE, "started")
        elif self.machine.state is not S.FAULT:      # (recovery may have entered it already)
            self._enter_fault(start_fault, "start-up")
        self.notifier.ready(status=f"{self.machine.state.value}; socket {d.socket_path}")
        self.health.ready()
        if self.rig is not None:
            log.info("%s", self._banner())

    def _open_rig(self) -> DriverError | None:
        """Build the rig and check the safe pose against its axes. A device that is missing or
        faults (a DriverError other than a config error) does not end the daemon: it is logged
        once, returned, and the daemon starts in FAULT naming it; `acr clear-fault` calls this
        again (Klipper and Moonraker stay up the same way). Config errors still raise (exit 78)."""
        try:
            rig = self.procedures.build_rig(self.config)
        except DriverConfigError:
            raise
        except DriverError as exc:
            log.error("start-up: the rig did not start: %s; the daemon stays up in fault (fix it, then "
                      "`acr clear-fault` retries)", exc)
            return exc
        self.rig = WatchedRig(rig, self.health)
        self.rig_commands = RigCommands(self.rig, str(self.config.rig.get("type", "")), self._enter_fault,
                                        self._calibrate_hand_eye)
        self._is_twin = self._twin() is not None       # read by status() on I/O threads
        try:
            self._check_safe_pose()
        except DriverError as exc:
            log.error("start-up: the rig does not answer: %s; the daemon stays up in fault (fix it, then "
                      "`acr clear-fault` retries)", exc)
            return exc
        return None

    def _banner(self) -> str:
        """One start-up line: what runs, on which config, with which rig and axes."""
        assert self.rig is not None
        rig = self.config.rig
        kind = str(rig.get("type", "?")) + (f", scene {rig['scene']}" if rig.get("scene") else "")
        try:
            axes = ", ".join(self.rig.axis_positions()) or "none"
        except Exception as exc:      # the rig answered at start (safe pose check); say so if not now
            axes = f"unreadable ({exc})"
        return (f"acr {package_version()} ready: config {self.config.source}; rig {kind}; axes {axes}; "
                f"sites {', '.join(sorted(self.config.sites)) or 'none'}; method {self.config.policy.method}; "
                f"socket {self.config.daemon.socket_path}")

    def _check_safe_pose(self) -> None:
        """daemon.safe_pose against the rig's own axes (kind, travel) before anything moves."""
        assert self.rig is not None
        axes: dict[str, AxisTravel | None]
        try:
            axes = {a.name: AxisTravel(a.name, AxisKind.LINEAR if a.linear else AxisKind.ROTARY, TravelLimits(*a.limits))
                    for a in self.rig.axes_report()}
        except NotSupportedError:        # a rig that cannot report its axes (in-test rigs): the names only
            axes = dict.fromkeys(self.rig.axis_positions())
        check_safe_pose(self.config, axes)

    def _recover(self, previous: Activity | None, removed: list, finished: list) -> None:
        """After a crash or power loss: record what was interrupted; make the stages safe."""
        if previous is None or previous.activity == "idle":
            self.persist.clear()
            self._recovery_done = True
            return
        what = f"{previous.activity} of site '{previous.site}' (job {previous.job_id}, pid {previous.pid})"
        log.warning("recovering: the previous daemon was interrupted during %s", what)
        info: dict = {"interrupted": previous.activity, "site": previous.site, "job_id": previous.job_id,
                      "iteration": previous.iteration, "removed_partial_writes": [str(p) for p in removed],
                      "finished_recordings": [str(p) for p in finished]}
        assert self.rig is not None and self.store is not None
        try:
            self.rig.stop()
            if self.config.daemon.safe_pose:
                self.rig.move_axes(self.config.daemon.safe_pose)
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
                final_axis_positions=self._safe_positions(previous.axis_positions), final_image=None,
                sim_seconds=0.0, compute_seconds=0.0, wall_seconds=max(0.0, time.time() - previous.started),
                started=previous.started, recording=previous.recording,
            )
            try:
                info["result_id"] = self.store.save_result(previous.site, result)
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
        self._recovery_done = True
        if "safe_pose_error" in info and self.machine.state is not S.FAULT:
            self._enter_fault(RuntimeError(info["safe_pose_error"]), "recovery")

    def _result_stored(self, previous: Activity) -> bool:
        assert self.store is not None
        try:
            # one job at a time: a result of this site started after the job did is the job's
            return any(r.started >= previous.started for r in self.store.results(previous.site))
        except DaemonError:
            return False

    def _safe_positions(self, fallback: dict[str, float]) -> dict[str, float]:
        try:
            assert self.rig is not None
            return dict(self.rig.axis_positions())
        except Exception:
            return dict(fallback)

    def _loop(self) -> None:
        while not self._stop.is_set():
            self._feed_watchdog()
            job = self._next_queued()
            if job is not None:
                self._run_job(job)
                continue
            try:
                pending = self._requests.get(timeout=TICK_S)
            except queue.Empty:
                continue
            self._serve(pending, busy=False)

    def _next_queued(self) -> _Job | None:
        if self.machine.state is not S.IDLE:
            return None
        with self._lock:
            return self._queued.popleft() if self._queued else None

    def _serve(self, pending: _Pending, *, busy: bool) -> None:
        """Answer one queued request on the owner thread. ``busy``: a job is running."""
        req = pending.request
        if pending.cancelled:
            log.warning("dropping '%s': its client stopped waiting", req.cmd)
            return
        try:
            if req.cmd in READ_ONLY:
                pending.answer(self._read_only(req))
            elif req.cmd in JOB_COMMANDS:
                job = self._accept_job(req, busy=busy)
                if not busy:
                    self._publish_job(job, time.time())   # visible to `job` before the reply arrives
                pending.answer({"job_id": job.job_id, "status": "queued" if busy else "accepted"})
                if not busy:
                    self._run_job(job)     # the reply is sent first: clients poll status meanwhile
            elif req.cmd == "clear_fault":
                pending.answer(self._clear_fault())
            elif req.cmd in RIG_COMMANDS:
                if self.rig_commands is None:
                    raise FaultStateError(f"'{req.cmd}': the rig did not start ({self._fault_text()})")
                # the state may have changed since handle() checked it (a job started meanwhile)
                refused = refusal(req.cmd, self.machine.state, self._current_job_id())
                if refused is not None:
                    raise refused
                if busy and req.cmd not in RIG_READ:
                    raise BusyError(f"'{req.cmd}' refused while a job runs")
                if req.cmd in RIG_READ:
                    pending.answer(self.rig_commands.serve(req))
                else:
                    pending.answer(self._manual_motion(pending))
            elif req.cmd in ("sim_lighting", "sim_disturb"):
                if busy:
                    raise BusyError(f"'{req.cmd}' refused while a job runs")
                pending.answer(self._sim_control(req))
            else:
                raise RequestError(f"'{req.cmd}' is not served by the owner thread")
        except DaemonError as exc:
            pending.fail(exc)
        except Exception as exc:   # a bug in a handler must not kill the owner loop
            log.exception("request %s failed", req.cmd)
            pending.fail(exc)

    def _read_only(self, req: Request) -> dict:
        assert self.store is not None
        if req.cmd == "sites":
            sites = []
            for name in sorted(set(self.config.sites) | set(self.store.list_sites())):
                entry: dict = {"site": name, "configured": name in self.config.sites,
                               "note": self.config.sites[name].note if name in self.config.sites else "",
                               "schedule": self.config.sites[name].schedule if name in self.config.sites else ""}
                try:
                    info = self.store.site_info(name)
                    entry.update(current=info.current, references=info.references, results=info.results,
                                 last_result=None if info.last_result is None else vars(info.last_result))
                except StoreError:
                    entry.update(current=None, references=0, results=0, last_result=None)
                sites.append(entry)
            return {"sites": jsonable(sites)}
        site = req.fields["site"]
        limit = req.fields.get("limit", 20)
        if limit < 1:
            raise RequestError("history: 'limit' must be >= 1")
        from .change_history import result_files, trend

        refs = [vars(r) for r in self.store.history(site)]
        infos = self.store.results(site)
        results = [dict(vars(r), **result_files(r)) for r in infos]     # recording + change map per job
        if not refs and not results and site not in self.config.sites:
            raise NotFoundError(f"unknown site '{site}' (configured: {', '.join(sorted(self.config.sites)) or 'none'})",
                                hint="`acr sites` lists the known sites")
        reply = {"site": site, "configured": site in self.config.sites,
                 "references": jsonable(refs[-limit:]), "results": jsonable(results[-limit:])}
        if req.fields.get("trend"):
            reply["trend"] = [p.to_json() for p in trend(infos)]
        return reply

    def _accept_job(self, req: Request, *, busy: bool) -> _Job:
        site = req.fields["site"]
        if site not in self.config.sites:
            raise NotFoundError(f"unknown site '{site}' (configured: {', '.join(sorted(self.config.sites)) or 'none'})",
                                hint="add a [sites.NAME] table to the config")
        state = self.machine.state
        if state is S.FAULT:
            raise FaultStateError(f"in fault: {self._fault['error'] if self._fault else ''}",
                                  hint="fix the cause, then `acr clear-fault`")
        assert self.store is not None
        current = self.store.current_id(site)
        if req.cmd == "inspect" and current is None:
            raise NotFoundError(f"site '{site}' has no reference", hint=f"capture one: `acr reference capture {site}`")
        if req.cmd == "reference_capture" and current is not None and not req.fields.get("force", False):
            raise ExistsError(f"site '{site}' has a current reference ({current}); a new capture would replace it",
                              hint=f"`acr reference capture {site} --force` replaces it (the old one stays in "
                                   f"`acr history {site}`)")
        # a scheduled inspection (`acr inspect --queue`) waits its turn whatever queue_inspections says
        queue = self.config.daemon.queue_inspections or bool(req.fields.get("queue"))
        if busy and not (req.cmd == "inspect" and queue):
            raise BusyError(f"busy with job {self._current_job_id()}; '{req.cmd}' refused")
        # a job it could not record or store is refused, not run half-recorded (daemon/retention.py)
        check_free_space({"logs": self.config.daemon.logs_dir, "state": self.config.daemon.state_dir},
                         self.config.recording.min_free_mb)
        with self._lock:
            if busy and len(self._queued) >= self.config.daemon.max_queue:
                raise BusyError(f"inspection queue full ({self.config.daemon.max_queue})")
            job = _Job(self._next_job_id, req.cmd, site, req.fields.get("note", ""))
            self._next_job_id += 1
            if busy:
                self._queued.append(job)
        return job

    def _clear_fault(self) -> dict:
        """Re-arm the rig (reset + enable + verify every drive) and only then leave FAULT; an
        axis that refuses keeps the daemon in FAULT and is named in the error."""
        if self.machine.state is not S.FAULT:
            raise RequestError(f"not in fault (state {self.machine.state.value})", hint="nothing to clear")
        if self.rig is None:                 # the rig did not start: try its devices again
            failed = self._open_rig()
            if failed is not None:
                with self._lock:
                    if self._fault is not None:
                        self._fault = dict(self._fault, error=str(failed), kind=classify(failed).kind,
                                           rearm_error=str(failed))
                raise DaemonError(f"clear-fault: the rig still does not start: {failed}",
                                  hint=f"the daemon stays in fault; {classify(failed).hint}") from None
            log.info("clear-fault: the rig started: %s", self._banner())
            if self._pending_recovery is not None:
                pending, self._pending_recovery = self._pending_recovery, None
                self._recover(*pending)
                error = (self._recovered or {}).get("safe_pose_error")
                if error:
                    raise DaemonError(f"clear-fault: the rig started, but recovery could not make the stages "
                                      f"safe: {error}", hint="the daemon stays in fault; see `acr status`")
        assert self.rig is not None
        try:
            self.rig.rearm()
        except DriverError as exc:
            decision = classify(exc)
            with self._lock:
                if self._fault is not None:
                    self._fault = dict(self._fault, rearm_error=str(exc))
            raise DaemonError(f"clear-fault: the rig did not re-arm: {exc}",
                              hint=f"the daemon stays in fault; {decision.hint}") from None
        with self._lock:
            cleared = self._fault
            self._fault = None
        self.machine.transition(S.IDLE, "fault cleared by the operator; every drive reset, enabled and verified")
        return {"cleared": cleared, "rearmed": True}

    def _sim_control(self, req: Request) -> dict:
        twin = self._twin()
        if twin is None:
            raise RequestError(f"'{req.cmd}' works only on the twin/emulated rig (this rig: "
                               f"{self.config.rig.get('type', '?')})", hint="sim controls are refused on hardware")
        if self.machine.state is not S.IDLE:
            raise BusyError(f"'{req.cmd}' only when idle (state {self.machine.state.value})")
        if req.cmd == "sim_lighting":
            try:
                twin.set_lighting_epoch(req.fields["epoch"])
            except Exception as exc:     # the twin's own error names the known epochs
                raise RequestError(f"sim_lighting: {exc}") from None
            return {"lighting_epoch": req.fields["epoch"]}
        d = twin.disturb(req.fields["seed"])
        return {"disturbed": {"seed": d.seed, "translation_mm": d.translation_m * 1e3,
                              "rotation_deg": math.degrees(d.rotation_rad)}}

    def _twin(self) -> GroundTruth | None:
        return None if self.rig is None else self.rig.ground_truth()

    # ----------------------------------------------------------------- jobs
    def _run_job(self, job: _Job) -> None:
        target = S.INSPECTING if job.kind == "inspect" else S.CAPTURING_REFERENCE
        started = time.time()
        self._abort.clear()
        if self.rig is not None and not self._stop.is_set():
            self.rig.clear_interrupt()
        self.machine.transition(target, f"{job.kind} {job.site} (job {job.job_id})")
        self._publish_job(job, started)
        if self.fleet is not None:
            self.fleet.job_started(job.job_id, job.kind, job.site, started)
        own = _JobObserver(self, job)
        observer: _TimedGroup | None = None
        t_job = time.perf_counter()
        if self.rig is not None:
            self.rig.last_error = None
        record: dict = {"job_id": job.job_id, "kind": job.kind, "site": job.site, "started": started}
        next_state = S.IDLE
        try:
            try:
                self.recorder = self.procedures.make_recorder(
                    self.config, job.site, "inspection" if job.kind == "inspect" else "reference")
            except Exception as exc:       # a full logs folder stops recording, never the job
                log.error("job %d: no recording (%s: %s); the job runs without one",
                          job.job_id, type(exc).__name__, exc)
                self.recorder = None
                record["recording_error"] = f"recording: none opened in {self.config.daemon.logs_dir}: {exc}"[:300]
            # the recorder first: its per-iteration flush is on disk before the daemon's hook
            # persists that iteration (a kill -9 in between left a state naming an iteration
            # the recording did not hold)
            self._recorder_call("set_axis_kinds", self._axis_kinds())     # mm / deg in the recording
            observer = _TimedGroup(self.recorder, own)
            record["recording"] = self._recording_path()
            # the transition that started the job came before its recording existed
            self._record_event(f"state -> {target.value}: {job.kind} {job.site} (job {job.job_id})", "INFO")
            self._recorder_call("log_state", "daemon", target.value)
            self._save_activity(job, started, iteration=0)
            if job.kind == "reference_capture":
                record.update(self._capture(job, observer))
                log.info("job %d: reference %s of %s stored (%s features, %s planes)", job.job_id,
                         record.get("reference_id"), job.site, record.get("features"), record.get("planes"))
            else:
                record.update(self._inspect(job, observer))
                next_state = self._state_after_failed_result(record)
                log.log(logging.INFO if record["result"]["outcome"] == Outcome.CONVERGED.value else logging.WARNING,
                        "%s", result_line(job.job_id, job.site, record))
            record["status"] = "done"
        except Exception as exc:
            decision = classify(exc)
            log.log(decision.error_kind.log_level, "job %d (%s %s) failed [%s]: %s",
                    job.job_id, job.kind, job.site, decision.kind, exc)
            record.update(status="failed", error=getattr(exc, "message", None) or str(exc),
                          error_kind=decision.kind, hint=decision.hint)
            if job.kind == "inspect":
                record["result_id"] = self._store_failed(job, started, exc)
            next_state = decision.state
            self._record_event(f"fault [{decision.kind}]: {record['error']}"[:300], "ERROR")
            if decision.kind == "internal":
                log.debug("traceback of job %d", job.job_id, exc_info=True)
        finally:
            # the closing transition comes after the recording is closed: announce it in the file
            after = S.STOPPING if self._stop.is_set() else next_state
            self._record_event(f"job {job.job_id} {record.get('status', 'failed')}; next state {after.value}"
                               + (f" ({record.get('error_kind')}: {record.get('error')})"[:300]
                                  if next_state is S.FAULT else ""),
                               "ERROR" if next_state is S.FAULT else "INFO")
            self._recorder_call("log_state", "daemon", after.value)
            fault = getattr(self._close_recorder(), "fault", None)
            if fault:                          # the job's outcome stands; the recording is short
                record["recording_error"] = fault
            if job.kind == "inspect":
                self._apply_retention()
            record.update(finished=time.time(), daemon_hook_seconds=own.hook_seconds,
                          observer_seconds=None if observer is None else observer.seconds,
                          job_seconds=time.perf_counter() - t_job)
            # not durable (saves ~18 ms a job): if a power cut loses it, recovery finds this job's
            # result already stored (started after the job) and records nothing twice
            try:
                self.persist.clear(sync=False)
            except (DaemonError, OSError) as exc:   # a full disk must not leave the job 'running'
                log.error("job %d: the persisted state could not be cleared: %s", job.job_id, exc)
            if self.fleet is not None:         # queued before the job reads as finished
                self.fleet.job_finished(job.job_id, jsonable(record))
            # the state changes before the job reads as finished: a client that sees "done"
            # and sends the next request finds the daemon idle
            fault = False
            try:
                if self._stop.is_set():
                    pass                       # _shutdown goes to STOPPING from here
                elif next_state is S.FAULT:
                    # FAULT first (nothing moves the rig from here on), the job reads as failed,
                    # then the fault's own stop: the failing move has stopped every axis already,
                    # and a second stop of a device that no longer answers costs its reply timeout
                    self._enter_fault_record(record, stop=False)
                    fault = True
                else:
                    self.machine.transition(S.IDLE, f"job {job.job_id} {record['status']}")
            finally:
                with self._lock:
                    self._job = None
                    self._jobs[job.job_id] = jsonable(record)
                    while len(self._jobs) > JOBS_KEPT:
                        self._jobs.popitem(last=False)
                if fault:
                    self._stop_rig_on_fault()

    def _publish_job(self, job: _Job, started: float) -> None:
        with self._lock:
            self._job = {"job_id": job.job_id, "kind": job.kind, "site": job.site, "started": started,
                         "status": "running", "progress": {"phase": None, "iteration": 0, "S_m": None,
                                                           "afd_px": None, "n_matches": None}}

    def _capture(self, job: _Job, observer: InspectionObserver) -> dict:
        assert self.rig is not None and self.store is not None
        ref = self.procedures.capture_reference(self.rig, job.site, self.config, observer)
        if self._abort.is_set():       # a late abort: nothing is stored, and the job says so
            raise InspectionAborted("aborted after the captures; no reference stored")
        ref_id = self.store.save_reference(ref, note=job.note)
        self._recorder_call("label_reference", ref_id)
        return {"reference_id": ref_id, "features": len(ref.features), "aux_features": len(ref.aux_features),
                "planes": None if ref.planes is None else ref.planes.n_planes,
                "axis_positions": dict(ref.axis_positions)}

    def _inspect(self, job: _Job, observer: InspectionObserver) -> dict:
        assert self.rig is not None and self.store is not None
        from .change_history import classify_result_changes
        from .hand_eye import keep_learned_hand_eye, load_stored_hand_eye

        reference = self._reference(job.site)
        stored, problem = load_stored_hand_eye(self.store)
        if problem:
            self._record_event(problem, "WARNING")
        result = self.procedures.run_inspection(self.rig, reference, self.config, observer, stored)
        if self.recorder is not None and not result.recording:
            result = dataclasses.replace(result, recording=self._recording_path())
        result = classify_result_changes(result, self.store.results(job.site), reference.meta.get("reference_id") or "")
        result_id = self.store.save_result(job.site, result, reference.meta.get("reference_id"))
        self._recorder_call("set_properties", result_id=result_id, reference_id=reference.meta.get("reference_id"))
        for note in keep_learned_hand_eye(self.store, result, result_id):
            self._record_event(note, "WARNING" if "remount" in note else "INFO")
        return {"reference_id": reference.meta.get("reference_id"), "result_id": result_id,
                "result": result_summary(result)}

    def _calibrate_hand_eye(self, fields: dict) -> dict:
        from .hand_eye import calibrate_and_store
        from .procedures import inspection_config

        assert self.rig is not None and self.store is not None
        reply = calibrate_and_store(self.rig, self.store, inspection_config(self.config).features, fields)
        self._record_event(f"hand-eye calibrated: {reply['hand_eye_id']} ({reply['report']['reason']})", "INFO")
        return reply

    def _reference(self, site: str):
        """The site's current reference, verified at its first load and kept while it stays
        current (decoding and checking a bundle costs ~70 ms at 640 px, seconds at full size)."""
        assert self.store is not None
        current = self.store.current_id(site)
        cached = self._ref_cache
        if cached is not None and cached[0] == site and cached[1] == current:
            return cached[2]
        self._ref_cache = None
        reference = self.store.load_reference(site)
        self._ref_cache = (site, reference.meta.get("reference_id"), reference)
        return reference

    def _state_after_failed_result(self, record: dict) -> DaemonState:
        """A FAILED result caused by a driver error may still need FAULT (motion timeout, ...)."""
        assert self.rig is not None
        if record["result"]["outcome"] != Outcome.FAILED.value or self.rig.last_error is None:
            return S.IDLE
        decision = classify(self.rig.last_error)
        record.update(error=str(self.rig.last_error), error_kind=decision.kind, hint=decision.hint)
        return decision.state

    def _store_failed(self, job: _Job, started: float, exc: BaseException) -> str | None:
        """An inspection that raised is still a result (FAILED), so history shows it."""
        assert self.store is not None
        kind = classify(exc).kind
        # a device that stopped answering would cost its reply timeout per read
        positions = dict(self.rig.known_positions) if kind == "communication" and self.rig is not None \
            else self._safe_positions({})
        result = InspectionResult(
            site=job.site, method=self.config.policy.method,
            outcome=Outcome.ABORTED if kind == "aborted" else Outcome.FAILED,
            reason=f"{kind}: {getattr(exc, 'message', None) or exc}", iterations=0,
            afd_px=float("nan"), per_iteration=(), final_axis_positions=positions,
            final_image=None, sim_seconds=0.0, compute_seconds=0.0, wall_seconds=time.time() - started,
            started=started, recording=self._recording_path())
        try:
            return self.store.save_result(job.site, result)
        except Exception as store_exc:
            log.error("could not store the failed result of job %d: %s", job.job_id, store_exc)
            return None

    def _save_activity(self, job: _Job, started: float, iteration: int, *, positions: dict | None = None,
                       durable: bool = True) -> None:
        positions = self._safe_positions({}) if positions is None else dict(positions)
        activity = Activity(activity="inspecting" if job.kind == "inspect" else "capturing_reference",
                            site=job.site, job_id=job.job_id, started=started, iteration=iteration,
                            recording=self._recording_path(), axis_positions=positions)
        if durable:
            self.persist.save(activity)
        else:
            self.persist.save_progress(activity)

    def _apply_retention(self) -> None:
        """[retention]: never lets a deletion problem touch the job or the start-up."""
        try:
            apply_retention(self.store, self.config.daemon.logs_dir, self.config.retention, sites=self.config.sites)
        except Exception:
            log.exception("retention failed; nothing more is deleted until the next inspection")

    def _recording_path(self) -> str:
        return str(getattr(self.recorder, "path", "") or "")

    def _close_recorder(self) -> InspectionObserver | None:
        """Close the job's recording; returns it (closed) or None."""
        recorder, self.recorder = self.recorder, None
        if recorder is not None:
            recorder.close()
            # The file is rewritten once more (its own recording id, the blueprint) and replaced:
            # wait for that before the job reads as done, so that a client opening the recording
            # never races the replacement (seen: `rerun rrd verify` read a manifest of the old
            # file and chunks of the new one).
            wait = getattr(recorder, "wait_finished", None)
            if wait is not None and not wait(RELABEL_WAIT_S):
                log.warning("recording %s: relabelling still running; it keeps the shared id until the next start",
                            getattr(recorder, "path", "?"))
        return recorder

    def _enter_fault(self, exc: BaseException, where: str) -> None:
        decision = classify(exc)
        self._enter_fault_record({"error": str(exc), "error_kind": decision.kind, "hint": decision.hint,
                                  "job_id": None, "where": where})

    def _stop_rig_on_fault(self) -> None:
        if self.rig is None:           # it never started: nothing can move
            return
        try:
            self.rig.stop()            # a fault leaves nothing moving
        except Exception:
            log.exception("rig.stop() on fault failed")

    def _enter_fault_record(self, record: dict, *, stop: bool = True) -> None:
        if stop:
            self._stop_rig_on_fault()
        with self._lock:
            self._fault = {"error": record.get("error", ""), "kind": record.get("error_kind", ""),
                           "hint": record.get("hint", ""), "job_id": record.get("job_id"), "since": time.time()}
        self.machine.transition(S.FAULT, f"{record.get('error_kind', 'fault')}: {record.get('error', '')}"[:300])

    # ----------------------------------------------------------------- hooks (owner thread, during a job)
    def _on_phase(self, phase: str, detail: str) -> None:
        mapped = OBSERVER_PHASES.get(phase)
        with self._lock:
            if self._job is not None:
                self._job["progress"]["phase"] = phase
                self._job["progress"]["detail"] = detail
        if mapped is not None and self.machine.state is S.INSPECTING:
            self.machine.set_phase(mapped, detail or phase)
        self._between_steps()

    def _on_iteration(self, job: _Job, ctx: IterationContext) -> None:
        r = ctx.record
        with self._lock:
            if self._job is not None:
                self._job["progress"].update(iteration=r.index, S_m=jsonable(float(r.scale_m)),
                                             afd_px=jsonable(float(r.afd_px)), n_matches=int(r.n_matches),
                                             true_error_mm=jsonable(r.true_error_mm))
                started = self._job["started"]
            else:
                started = time.time()
        self._save_activity(job, started, iteration=r.index, positions=r.axis_positions, durable=False)
        log.info("%s", iteration_line(job.job_id, r))
        self._between_steps()

    def _between_steps(self) -> None:
        """Keep the daemon responsive while a job runs on this thread."""
        self._feed_watchdog()
        while True:
            try:
                pending = self._requests.get_nowait()
            except queue.Empty:
                return
            self._serve(pending, busy=True)

    # ----------------------------------------------------------------- notify, watchdog, shutdown
    def _on_transition(self, tr: Transition, machine: StateMachine) -> None:
        self.notifier.status(f"{tr.target}: {tr.reason}")
        self._record_event(f"state {tr.source} -> {tr.target}: {tr.reason}",
                           "ERROR" if tr.target == S.FAULT.value else "INFO")
        self._recorder_call("log_state", "daemon", str(tr.target))
        if self.fleet is not None:
            self.fleet.state_changed(tr.target, self._fault)

    def _fault_text(self) -> str:
        with self._lock:
            return self._fault["error"] if self._fault else "no fault recorded"

    def _axis_kinds(self) -> dict[str, bool]:
        """Axis name -> linear, from the rig's report (asked once: the chain does not change)."""
        if self._axis_linear is None and self.rig is not None:
            try:
                self._axis_linear = {a.name: a.linear for a in self.rig.axes_report()}
            except DriverError:             # a rig that cannot say (NotSupportedError): SI curves
                self._axis_linear = {}
        return self._axis_linear or {}

    def _recorder_call(self, method: str, *args, **kw) -> None:
        """A recorder hook that only RerunRecorder has (in-test recorders may lack it); never raises."""
        fn = getattr(self.recorder, method, None)
        if fn is not None:
            fn(*args, **kw)

    def _record_event(self, text: str, level: str) -> None:
        """Into the open recording, if any (its log_event never raises)."""
        log_event = getattr(self.recorder, "log_event", None)
        if log_event is not None:
            log_event(text, level)

    def _feed_watchdog(self) -> None:
        """The owner made progress: the health thread keeps pinging systemd (daemon/health.py)."""
        self.health.beat()

    def _shutdown(self, reason: str) -> None:
        """The one shutdown path: idempotent, each step isolated from the others."""
        if self._shut_down:
            return
        self._shut_down = True
        self._abort.set()
        steps = (
            ("state", lambda: self.machine.transition(S.STOPPING, reason) if self.machine.can(S.STOPPING) else None),
            ("notify", lambda: self.notifier.stopping(status=f"stopping: {reason}")),
            ("refuse waiting requests", self._refuse_pending),
            ("stop rig", lambda: self.rig.stop() if self.rig is not None else None),
            ("shut down rig", lambda: self.rig.shutdown() if self.rig is not None else None),
            ("close recorder", self._close_recorder),
            ("close socket", lambda: self.server.close() if self.server is not None else None),
            ("fleet link", lambda: self.fleet.close() if self.fleet is not None else None),
            # a start that failed before recovery keeps the crash record for the next start
            ("persist", lambda: self.persist.clear() if self._recovery_done else None),
            ("health thread", self.health.close),
            ("release the instance lock", lambda: self._instance_lock.release() if self._instance_lock else None),
        )
        for name, step in steps:
            try:
                step()
            except Exception:
                log.exception("shutdown step '%s' failed", name)
        log.info("stopped: %s", reason)

    def _refuse_pending(self) -> None:
        while True:
            try:
                pending = self._requests.get_nowait()
            except queue.Empty:
                return
            pending.fail(BusyError("the daemon is stopping"))


# glibc's <malloc.h>: mallopt(M_ARENA_MAX, n) caps the per-thread malloc arenas. Images are
# rendered/decoded on device threads and processed on the owner thread; with the default cap
# (8 x cores) each thread's arena keeps its high-water mark and RSS climbed +6 % over 20
# inspections; with 2 arenas it held within +0.5 % and started 320 MiB lower (daemon_bench.py).
M_ARENA_MAX: Final = -8
MALLOC_ARENAS: Final = 2


def limit_malloc_arenas() -> bool:
    """Call before any thread starts. Keeps an explicit $MALLOC_ARENA_MAX; no-op off glibc."""
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(M_ARENA_MAX, MALLOC_ARENAS))
    except (OSError, AttributeError):      # not glibc (musl, macOS): nothing to tune
        log.debug("mallopt unavailable; malloc arenas left at their default")
        return False


def run_daemon(config: DaemonConfig, procedures: Procedures | None = None) -> int:
    """`acr daemon`: run until SIGTERM/SIGINT; the process exit never waits on a recording
    stream that could not write (daemon/recorder.py's shutdown_rerun)."""
    limit_malloc_arenas()
    code: int | None = None
    try:
        code = Daemon(config, procedures=procedures).run()
        return code
    finally:
        if "rerun" in sys.modules:          # never imported when recording is off
            from .recorder import shutdown_rerun

            if not shutdown_rerun() and code is not None:
                # The rig is stopped and every file, the socket and the lock are closed: the
                # interpreter's own teardown would still wait seconds on the stuck stream's
                # native threads (measured 1.5-2.7 s, no Python frame), so leave now.
                logging.shutdown()
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
