"""Request dispatch: one table from request name (daemon/control.py REQUESTS) to its handler.

A request is served in one of two places (``Served``):
- IO_THREAD: `status`, `job` and `abort` are answered on the control I/O thread from snapshots
  and Events; they never wait for the owner (daemon/control.py FAST_COMMANDS);
- OWNER: every other request is checked on the I/O thread (``admit``: refused at once when the
  state forbids it), queued to the owner thread, and answered there. While a job runs, the
  owner serves the queue between the job's steps (``busy``): read-only requests are answered,
  new jobs are refused (BusyError) or queued if ``daemon.queue_inspections`` says so.
A commissioning motion is a dead-man motion: `abort` interrupts it, and so does its client
closing the connection before the answer (``connection_lost``).
"""
from __future__ import annotations

import enum
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Final

from acr.drivers.errors import DriverError

from .config import DaemonConfig
from .control import Request
from .errors import BusyError, DaemonError, FaultStateError, NotFoundError, RequestError, StoreError
from .job_runner import JobRunner
from .jobs import JobBook, JobKind, jsonable
from .journal import DAEMON_LOGGER
from .recovery import FaultRecovery
from .resources import Resources
from .rig_control import RIG_COMMANDS, RIG_READ, refusal, reply_budget_s
from .states import DaemonState, StateMachine

log = logging.getLogger(DAEMON_LOGGER)
S = DaemonState

REPLY_TIMEOUT_S: Final = 30.0     # an I/O thread waits this long for the owner's answer
JOB_COMMANDS: Final = frozenset(k.value for k in JobKind)
SIM_COMMANDS: Final = frozenset({"sim_lighting", "sim_disturb"})


@dataclass
class Pending:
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


class Served(enum.Enum):
    IO_THREAD = "io thread"
    OWNER = "owner"


# (the request and its reply slot, a job runs) -> the reply, or None when the handler answered
# itself (a job: the reply goes out before the job runs, so that clients poll status meanwhile)
Handler = Callable[[Pending, bool], "dict | None"]
# (the request, the state) -> nothing, or the error that refuses it before it is queued
Admit = Callable[[Request, DaemonState], None]


@dataclass(frozen=True)
class Route:
    served: Served
    handler: Handler
    admit: Admit | None = None


class Dispatcher:
    """The request table and the queue to the owner thread.

    ``status()`` is the daemon's status reply; ``open_rig()`` and ``banner()`` are its rig
    start-up (for `clear-fault` of a rig that never started); ``interrupt_rig(reason)`` stops a
    move in progress from any thread."""

    def __init__(self, config: DaemonConfig, machine: StateMachine, resources: Resources, book: JobBook,
                 runner: JobRunner, faults: FaultRecovery, *, abort: threading.Event, stop: threading.Event,
                 status: Callable[[], dict], interrupt_rig: Callable[[str], None],
                 open_rig: Callable[[], DriverError | None], banner: Callable[[], str]) -> None:
        self.config = config
        self.machine = machine
        self.res = resources
        self.book = book
        self.runner = runner
        self.faults = faults
        self._abort = abort
        self._stop = stop
        self._status = status
        self._interrupt_rig = interrupt_rig
        self._open_rig = open_rig
        self._banner = banner
        self._requests: queue.Queue[Pending] = queue.Queue()
        self._lock = threading.Lock()                # guards the three fields below
        self._in_flight: dict[int, Pending] = {}    # id(Request) -> its pending answer (I/O threads)
        self._manual: str | None = None             # the commissioning command moving the rig, if any
        self._manual_pending: Pending | None = None  # ... and its request (the dead-man stop)
        owner = Served.OWNER
        self.routes: dict[str, Route] = {
            "status": Route(Served.IO_THREAD, lambda p, busy: self._status()),
            "job": Route(Served.IO_THREAD, lambda p, busy: self.book.reply(p.request.fields["job_id"])),
            "abort": Route(Served.IO_THREAD, self._abort_request),
            "sites": Route(owner, lambda p, busy: self._sites()),
            "history": Route(owner, lambda p, busy: self._history(p.request)),
            "inspect": Route(owner, self._job, self._admit_job),
            "reference_capture": Route(owner, self._job, self._admit_job),
            "clear_fault": Route(owner, lambda p, busy: self.faults.clear(self._open_rig, self._banner)),
            "sim_lighting": Route(owner, self._sim, self._admit_job),
            "sim_disturb": Route(owner, self._sim, self._admit_job),
            **{cmd: Route(owner, self._rig, self._admit_rig) for cmd in sorted(RIG_COMMANDS)},
        }

    # ---------------------------------------------------------------- control I/O threads
    def handle(self, req: Request) -> dict:
        """Called on a control I/O thread for every valid request."""
        route = self.routes.get(req.cmd)
        if route is None:
            raise RequestError(f"'{req.cmd}' has no handler")
        if route.served is Served.IO_THREAD:
            reply = route.handler(Pending(req), False)
            assert reply is not None
            return reply
        state = self.machine.snapshot().state
        if state is S.STOPPING:
            raise BusyError("the daemon is stopping", hint="wait for it to restart")
        if route.admit is not None:
            route.admit(req, state)
        pending = Pending(req)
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

    def connection_lost(self, req: Request) -> None:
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

    def _admit_job(self, req: Request, state: DaemonState) -> None:
        """Jobs and sim controls during a job: refused at once, unless an inspection may queue."""
        if state in (S.INSPECTING, S.CAPTURING_REFERENCE) and not (req.cmd == "inspect" and self.runner.may_queue(req)):
            raise BusyError(f"busy: {state.value} (job {self.book.running_id()}); '{req.cmd}' refused")

    def _admit_rig(self, req: Request, state: DaemonState) -> None:
        refused = refusal(req.cmd, state, self.book.running_id())
        if refused is not None:
            raise refused

    def _abort_request(self, pending: Pending, busy: bool) -> dict:
        fields = pending.request.fields
        return self._abort_job(fields["job_id"]) if "job_id" in fields else self._abort_all()

    def _abort_job(self, job_id: int) -> dict:
        """Abort one job (`acr inspect --wait` interrupted): the running one, or drop it from the
        queue; any other job, and a commissioning motion, go on."""
        running, dropped = self.book.drop(job_id)
        if running:
            self._abort.set()
            self._interrupt_rig(f"abort of job {job_id} requested by its waiting client")
            log.warning("abort of job %d requested by its waiting client", job_id)
        return {"aborting": running, "dropped_queued": dropped}

    def _abort_all(self) -> dict:
        running, dropped = self.book.drop_all()
        with self._lock:
            manual = self._manual
        if running:
            self._abort.set()
        if running or manual:
            self._interrupt_rig("abort requested by a control client")
            log.warning("abort requested by a control client")
        return {"aborting": running or manual is not None, "dropped_queued": dropped}

    # ---------------------------------------------------------------- owner thread
    def serve_next(self, timeout: float) -> None:
        """Wait up to ``timeout`` for one request and serve it (no job runs)."""
        try:
            pending = self._requests.get(timeout=timeout)
        except queue.Empty:
            return
        self._serve(pending, busy=False)

    def drain(self) -> None:
        """Serve every waiting request while a job runs on this thread."""
        for pending in self._waiting():
            self._serve(pending, busy=True)

    def refuse_waiting(self) -> None:
        """Shutdown: every waiting request gets BusyError."""
        for pending in self._waiting():
            pending.fail(BusyError("the daemon is stopping"))

    def _waiting(self) -> Iterator[Pending]:
        """The requests waiting now, taken one by one (a request queued meanwhile comes too)."""
        while True:
            try:
                yield self._requests.get_nowait()
            except queue.Empty:
                return

    def _serve(self, pending: Pending, *, busy: bool) -> None:
        """Answer one queued request on the owner thread. ``busy``: a job is running."""
        req = pending.request
        if pending.cancelled:
            log.warning("dropping '%s': its client stopped waiting", req.cmd)
            return
        try:
            reply = self.routes[req.cmd].handler(pending, busy)
            if reply is not None:
                pending.answer(reply)
        except DaemonError as exc:
            pending.fail(exc)
        except Exception as exc:   # a bug in a handler must not kill the owner loop
            log.exception("request %s failed", req.cmd)
            pending.fail(exc)

    def _job(self, pending: Pending, busy: bool) -> None:
        job = self.runner.accept(pending.request, busy=busy)
        if not busy:
            self.book.start(job, time.time())      # visible to `job` before the reply arrives
        pending.answer({"job_id": job.job_id, "status": "queued" if busy else "accepted"})
        if not busy:
            self.runner.run(job)     # the reply is sent first: clients poll status meanwhile

    def _rig(self, pending: Pending, busy: bool) -> dict:
        req = pending.request
        if self.res.rig_commands is None:
            raise FaultStateError(f"'{req.cmd}': the rig did not start ({self.faults.error_text()})")
        # the state may have changed since handle() checked it (a job started meanwhile)
        self._admit_rig(req, self.machine.state)
        if busy and req.cmd not in RIG_READ:
            raise BusyError(f"'{req.cmd}' refused while a job runs")
        if req.cmd in RIG_READ:
            return self.res.rig_commands.serve(req)
        return self._manual_motion(pending)

    def _manual_motion(self, pending: Pending) -> dict:
        """A commissioning command that may move: `acr abort` interrupts it, and so does its
        client closing the connection before the answer (a dead-man stop)."""
        assert self.res.rig_commands is not None and self.res.rig is not None
        req = pending.request
        if not self._stop.is_set():
            self.res.rig.clear_interrupt()
        with self._lock:
            if pending.cancelled:          # the client left before its motion started
                raise RequestError(f"'{req.cmd}' not started: its control connection was closed")
            self._manual = req.cmd
            self._manual_pending = pending
        try:
            return self.res.rig_commands.serve(req)
        finally:
            with self._lock:
                self._manual = None
                self._manual_pending = None

    def _sim(self, pending: Pending, busy: bool) -> dict:
        req = pending.request
        if busy:
            raise BusyError(f"'{req.cmd}' refused while a job runs")
        twin = None if self.res.rig is None else self.res.rig.ground_truth()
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

    def _sites(self) -> dict:
        store = self.res.store
        assert store is not None
        sites = []
        for name in sorted(set(self.config.sites) | set(store.list_sites())):
            site = self.config.sites.get(name)
            entry: dict = {"site": name, "configured": site is not None, "note": site.note if site else "",
                           "schedule": site.schedule if site else ""}
            try:
                info = store.site_info(name)
                entry.update(current=info.current, references=info.references, results=info.results,
                             last_result=None if info.last_result is None else vars(info.last_result))
            except StoreError:
                entry.update(current=None, references=0, results=0, last_result=None)
            sites.append(entry)
        return {"sites": jsonable(sites)}

    def _history(self, req: Request) -> dict:
        from .change_history import result_files, trend

        store = self.res.store
        assert store is not None
        site = req.fields["site"]
        limit = req.fields.get("limit", 20)
        if limit < 1:
            raise RequestError("history: 'limit' must be >= 1")
        refs = [vars(r) for r in store.history(site)]
        infos = store.results(site)
        results = [dict(vars(r), **result_files(r)) for r in infos]     # recording + change map per job
        if not refs and not results and site not in self.config.sites:
            raise NotFoundError(f"unknown site '{site}' (configured: {', '.join(sorted(self.config.sites)) or 'none'})",
                                hint="`acr sites` lists the known sites")
        reply = {"site": site, "configured": site in self.config.sites,
                 "references": jsonable(refs[-limit:]), "results": jsonable(results[-limit:])}
        if req.fields.get("trend"):
            reply["trend"] = [p.to_json() for p in trend(infos)]
        return reply
