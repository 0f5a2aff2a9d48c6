"""The daemon: one owner thread runs the state machine, the rig and every job.

The Daemon is the composition of its parts, each readable alone:
- daemon/jobs.py: the typed job record (what `status`, `job` and the fleet report) and the book
  of running, queued and finished jobs;
- daemon/job_runner.py: accepts a job and runs it on the owner thread;
- daemon/dispatch.py: the table from request name to handler, and the queue to the owner;
- daemon/recovery.py: the open fault, `clear-fault`, and the crash record acted on at start;
- daemon/job_recording.py: the running job's recording, observers and journal lines;
- daemon/watched_rig.py: the rig as procedures see it (watchdog-bounded waits, its last error).

Threads: the owner (the main thread, in ``Daemon.run``) and the control server's I/O threads.
The I/O threads never touch the rig or the state machine: ``status`` and ``job`` read
lock-protected records, ``abort`` sets an Event that the procedure's observer reads, and every
other request goes through a queue to the owner, which answers it. While a job runs on the
owner thread, the observer hooks (called by the procedure between steps) drain the queue.

Shutdown has one idempotent path (``_shutdown``): SIGTERM/SIGINT only set Events; the owner
aborts the job, stops the rig, closes the recorder and the socket, notifies STOPPING; each step
is isolated so one failing step never skips the others. Crash recovery happens at start
(daemon/recovery.py): an inspection that was running is stored as an ABORTED result, the stages
are stopped (or sent to ``daemon.safe_pose``), and ``store.recover()`` removes half-written bundles.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING, Final

from acr.daemon.composition import HOME_TIMEOUT_DEFAULT_S
from acr.drivers.axis import AxisKind, AxisTravel, TravelLimits
from acr.drivers.errors import DriverConfigError, DriverError, NotSupportedError

from .config import DaemonConfig, check_safe_pose
from .control import ControlServer
from .dirs import DirectoryLocks, claim_directories
from .dispatch import Dispatcher
from .faults import classify
from .fleet.link import start_link
from .health import START_BUDGET_S, HealthMonitor
from .job_recording import JobRecording
from .job_runner import JobRunner
from .jobs import JobBook, jsonable
from .journal import DAEMON_LOGGER
from .persist import PersistedState
from .procedures import Procedures, default_procedures
from .recovery import FaultRecovery, PendingRecovery
from .resources import Resources
from .retention import disk_figures
from .rig_control import RigCommands
from .sdnotify import Notifier
from .states import DaemonState, StateMachine, Transition
from .watched_rig import WatchedRig

if TYPE_CHECKING:
    from .store import ReferenceStore

log = logging.getLogger(DAEMON_LOGGER)

# SIGQUIT would dump core without stopping the rig: it stops the daemon like SIGTERM. SIGHUP
# (reload) and SIGUSR1/2 default to an exit that leaves a motion running: logged and ignored.
STOP_SIGNALS: Final = (signal.SIGTERM, signal.SIGINT, signal.SIGQUIT)
IGNORED_SIGNALS: Final = (signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2)
TICK_S: Final = 0.5               # owner loop wake-up when idle: watchdog + stop checks (idle CPU ~0)
STATUS_TRANSITIONS: Final = 10    # transitions shown by `acr status`

S = DaemonState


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


class Daemon:
    """The service: its state machine and the wiring of its parts. ``run()`` blocks on the
    calling (main) thread until stopped."""

    def __init__(self, config: DaemonConfig, *, procedures: Procedures | None = None,
                 notifier: Notifier | None = None) -> None:
        self.config = config
        self.procedures = procedures or default_procedures()
        self.notifier = notifier or Notifier()
        self._abort = threading.Event()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._started = time.time()
        self._shut_down = False
        self._instance_lock: DirectoryLocks | None = None     # every directory it writes (daemon/dirs.py)
        self.machine = StateMachine(listeners=(self._on_transition,))
        self.persist = PersistedState(config.daemon.state_dir)
        self.res = Resources()
        self.server: ControlServer | None = None
        self.health = HealthMonitor(self.notifier, server_alive=lambda: self.server is None or self.server.alive(),
                                    start_budget_s=START_BUDGET_S + _home_timeout_s(config))
        self.book = JobBook()
        self.recording = JobRecording(config, self.procedures)
        self.faults = FaultRecovery(config, self.procedures, self.res, self.machine, self.persist)
        self.runner = JobRunner(config, self.procedures, self.res, self.book, self.recording, self.machine,
                                self.persist, self.faults, abort=self._abort, stop=self._stop,
                                between_steps=self._between_steps)
        self.dispatch = Dispatcher(config, self.machine, self.res, self.book, self.runner, self.faults,
                                   abort=self._abort, stop=self._stop, status=self.status,
                                   interrupt_rig=self._interrupt_rig, open_rig=self._open_rig, banner=self._banner)

    @property
    def rig(self) -> WatchedRig | None:
        return self.res.rig

    @property
    def store(self) -> ReferenceStore | None:
        return self.res.store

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
        rig = self.res.rig
        if rig is not None:
            rig.interrupt(reason)        # thread-safe: completes a Future the move waits on

    def status(self) -> dict:
        """The `status` reply (any thread)."""
        snap = self.machine.snapshot()
        out = {"state": snap.state.value, "phase": None if snap.phase is None else snap.phase.value,
               "since": snap.since, "reason": snap.reason, **self.book.status_view(),
               "fault": self.faults.fault_json(), "recovered": self.faults.recovered()}
        d = self.config.daemon
        out.update(
            transitions=[t.to_json() for t in snap.transitions[-STATUS_TRANSITIONS:]],
            pid=os.getpid(), uptime_s=time.time() - self._started,
            config=str(self.config.source), socket=str(d.socket_path),
            logs_dir=str(d.logs_dir), state_dir=str(d.state_dir),
            rig={"type": str(self.config.rig.get("type", "")), "twin": self.res.is_twin},
            sites=sorted(self.config.sites),
            disk=disk_figures(d.logs_dir, d.state_dir, self.config.retention, self.config.recording.min_free_mb),
            fleet=None if self.res.fleet is None else self.res.fleet.status(),
        )
        return jsonable(out)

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
        self.res.store = self.procedures.open_store(d.state_dir / "store")
        self.res.fleet = start_link(self.config, d.state_dir / "store", package_version())
        removed = self.res.store.recover()
        finished = self.procedures.finish_recordings(self.config)    # before any recorder exists
        for tmp in self.persist.remove_stale_temps():
            log.warning("removed %s (a state write a killed daemon left half-done)", tmp)
        pending = PendingRecovery(self.persist.load(), removed, finished)
        self.procedures.validate(self.config)          # procedure/policy options fail at start, not at the first job
        start_fault = self._open_rig()
        if start_fault is None:
            self.faults.recover(pending)
        else:                  # the crash record waits for the rig: its safe pose needs the stages
            self.faults.pending = pending
        self.runner.apply_retention()
        self.server = ControlServer(d.socket_path, self.dispatch.handle,
                                    kind_of=lambda e: getattr(e, "kind", "") or classify(e).kind,
                                    workers=d.max_clients, timeout=d.client_timeout_s,
                                    on_lost=self.dispatch.connection_lost)
        self.server.start()
        if start_fault is None:
            self.machine.transition(S.IDLE, "started")
        elif self.machine.state is not S.FAULT:      # (recovery may have entered it already)
            self.faults.enter_exception(start_fault, "start-up")
        self.notifier.ready(status=f"{self.machine.state.value}; socket {d.socket_path}")
        self.health.ready()
        if self.res.rig is not None:
            log.info("%s", self._banner())

    def _open_rig(self) -> DriverError | None:
        """Build the rig and check the safe pose against its axes. A device that is missing or
        faults (a DriverError other than a config error) does not end the daemon: it is logged
        once, returned, and the daemon starts in FAULT naming it; `acr clear-fault` calls this
        again (Klipper and Moonraker stay up the same way). Config errors still raise (exit 78)."""
        try:
            inner = self.procedures.build_rig(self.config)
        except DriverConfigError:
            raise
        except DriverError as exc:
            log.error("start-up: the rig did not start: %s; the daemon stays up in fault (fix it, then "
                      "`acr clear-fault` retries)", exc)
            return exc
        rig = self.res.rig = WatchedRig(inner, self.health)
        self.res.rig_commands = RigCommands(rig, str(self.config.rig.get("type", "")), self.faults.enter_exception,
                                            self.runner.calibrate_hand_eye)
        self.res.is_twin = rig.ground_truth() is not None       # read by status() on I/O threads
        try:
            self._check_safe_pose()
        except DriverError as exc:
            log.error("start-up: the rig does not answer: %s; the daemon stays up in fault (fix it, then "
                      "`acr clear-fault` retries)", exc)
            return exc
        return None

    def _banner(self) -> str:
        """One start-up line: what runs, on which config, with which rig and axes."""
        assert self.res.rig is not None
        rig = self.config.rig
        kind = str(rig.get("type", "?")) + (f", scene {rig['scene']}" if rig.get("scene") else "")
        try:
            axes = ", ".join(self.res.rig.axis_positions()) or "none"
        except Exception as exc:      # the rig answered at start (safe pose check); say so if not now
            axes = f"unreadable ({exc})"
        return (f"acr {package_version()} ready: config {self.config.source}; rig {kind}; axes {axes}; "
                f"sites {', '.join(sorted(self.config.sites)) or 'none'}; method {self.config.policy.method}; "
                f"socket {self.config.daemon.socket_path}")

    def _check_safe_pose(self) -> None:
        """daemon.safe_pose against the rig's own axes (kind, travel) before anything moves."""
        rig = self.res.rig
        assert rig is not None
        axes: dict[str, AxisTravel | None]
        try:
            axes = {a.name: AxisTravel(a.name, AxisKind.LINEAR if a.linear else AxisKind.ROTARY, TravelLimits(*a.limits))
                    for a in rig.axes_report()}
        except NotSupportedError:        # a rig that cannot report its axes (in-test rigs): the names only
            axes = dict.fromkeys(rig.axis_positions())
        check_safe_pose(self.config, axes)

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.health.beat()
            job = self.runner.next_queued()
            if job is not None:
                self.runner.run(job)
                continue
            self.dispatch.serve_next(TICK_S)

    def _between_steps(self) -> None:
        """Keep the daemon responsive while a job runs on this thread: the health thread keeps
        pinging systemd (daemon/health.py), and waiting requests are served."""
        self.health.beat()
        self.dispatch.drain()

    def _on_transition(self, tr: Transition, machine: StateMachine) -> None:
        self.notifier.status(f"{tr.target}: {tr.reason}")
        self.recording.event(f"state {tr.source} -> {tr.target}: {tr.reason}",
                             "ERROR" if tr.target == S.FAULT.value else "INFO")
        self.recording.log_state(str(tr.target))
        if self.res.fleet is not None:
            self.res.fleet.state_changed(tr.target, self.faults.fault_json())

    def _shutdown(self, reason: str) -> None:
        """The one shutdown path: idempotent, each step isolated from the others."""
        if self._shut_down:
            return
        self._shut_down = True
        self._abort.set()
        res = self.res
        steps = (
            ("state", lambda: self.machine.transition(S.STOPPING, reason) if self.machine.can(S.STOPPING) else None),
            ("notify", lambda: self.notifier.stopping(status=f"stopping: {reason}")),
            ("refuse waiting requests", self.dispatch.refuse_waiting),
            ("stop rig", lambda: res.rig.stop() if res.rig is not None else None),
            ("shut down rig", lambda: res.rig.shutdown() if res.rig is not None else None),
            ("close recorder", self.recording.close),
            ("close socket", lambda: self.server.close() if self.server is not None else None),
            ("fleet link", lambda: res.fleet.close() if res.fleet is not None else None),
            # a start that failed before recovery keeps the crash record for the next start
            ("persist", lambda: self.persist.clear() if self.faults.done else None),
            ("health thread", self.health.close),
            ("release the instance lock", lambda: self._instance_lock.release() if self._instance_lock else None),
        )
        for name, step in steps:
            try:
                step()
            except Exception:
                log.exception("shutdown step '%s' failed", name)
        log.info("stopped: %s", reason)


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
