"""The control socket: a Unix stream socket speaking JSON lines, and the client the CLI uses.

Wire format: one JSON object per line, ``{"cmd": "<name>", ...fields, "id": <optional, echoed>}``;
one reply line per request: ``{"ok": true, ...}`` or ``{"ok": false, "error": "<kind>",
"message": "...", "hint": "..."}``. The commands and their fields are declared once in
``REQUESTS``; anything else (bad JSON, duplicate keys, nesting deeper than ``MAX_DEPTH``, a
number longer than ``MAX_NUMBER_CHARS``, a line over ``MAX_REQUEST_BYTES``, an unknown command
or field, a missing field, a wrong type or an integer out of its range) gets an error reply and
never reaches the daemon.

No client can starve the socket: one I/O thread multiplexes every connection (non-blocking,
``selectors``), so a slow or idle client holds a file descriptor, never a thread. Each request
has one deadline from its first byte (not per read); an idle connection is closed after the
same time; up to ``MAX_CONNECTIONS`` connections are served, and when they are all taken an idle
one is closed to make room or the new one waits for a slot (parked), so a new client always gets
its first `abort`, `status` or `job` answered. Those three are answered on the I/O thread itself
(the handler only reads a snapshot or sets an Event): they never queue behind other requests,
and a fresh connection's first request is answered before anyone's pipelined ones. Memory is
bounded per connection (unparsed requests, unsent replies) and in total; a client whose replies
stop moving is dropped (``ControlServer`` says how). Every other request runs on one of
``workers`` threads, which call ``handler(request)``; that enqueues to the daemon's owner thread
(daemon/dispatch.py) and waits for its reply.
"""
from __future__ import annotations

import errno
import json
import logging
import math
import os
import queue
import re
import select
import selectors
import socket
import stat
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from .errors import (  # noqa: F401 (the client's errors: importers know them from here)
    AccessDeniedError, BacklogFullError, BusyError, DaemonError, NotRunningError, ReplyError, RequestError,
    UnreachableError,
)

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES: Final = 64 * 1024        # a request is a few hundred bytes; anything near this is abuse
MAX_REPLY_BYTES: Final = 64 * 1024 * 1024   # a reply may carry a long history
MAX_DEPTH: Final = 4                        # requests are flat objects; anything nested deeper is abuse
MAX_NUMBER_CHARS: Final = 32                # a job id or seed has < 20 digits; 5000-digit integers are abuse
# Connections (file descriptors, not threads): far more than the CLI, a timer and an operator
# can need at once (the target: with 100 slow clients `acr status` still answers within 1 s,
# docs/SAFETY.md).
MAX_CONNECTIONS: Final = 256
# What no client can take away (measured in tests/test_hostile_clients.py, docs/SAFETY.md).
# The pending-connection queue: a client that floods it keeps it full (it tries faster than
# Python accepts), and a connect that gets in waits behind all of it: 512 at the ~5k accepts/s
# of a loaded 2-core machine is 0.1 s (4096: 0.8-1.1 s measured), while a burst of hundreds rides it out.
LISTEN_BACKLOG: Final = 512
ACCEPT_BATCH: Final = 64
RECV_BYTES: Final = 64 * 1024
FIRST_READ_BYTES: Final = 4096              # a fresh connection's first read (a request is a few hundred bytes)
MAX_PARKED: Final = 256                     # connections beyond MAX_CONNECTIONS waiting for a slot
IDLE_EVICT_FRACTION: Final = 0.1            # of the idle timeout: quiet this long, a connection may make room
INBUF_HIGH: Final = MAX_REQUEST_BYTES + 1   # unparsed bytes of one connection before it is read no further
INBUF_LOW: Final = 4 * 1024                 # ... or, with a complete line among them, this many
OUTBUF_HIGH: Final = 16 * 1024              # its unsent replies before its next requests wait (~25 status replies)
# The CLI sends one request per connection: the 8th reply makes a client a pipelining one, whose
# kernel send buffer shrinks to this (Linux doubles it), so that one that does not read costs
# ~60 answers before it stalls instead of ~400 (each costs the loop, and the GIL, ~50 us). Smaller
# (8 KiB / 4 KiB after 2 replies) was worse: non-readers stalled and were dropped sooner, and their
# reconnection bursts delayed `abort` (answers up to 0.49 s, n = 6, load ~32).
PIPELINER_ANSWERS: Final = 8
PIPELINER_SNDBUF: Final = 8 * 1024
UNSENT_TOTAL_MAX: Final = 32 * 1024 * 1024  # every connection's unsent replies: beyond it stalled ones are dropped
# A local client that leaves its replies unread until the kernel's buffer (~200 KiB) and
# OUTBUF_HIGH are full, and then reads nothing for this long, is not a client that reads.
SEND_STALL_S: Final = 2.0
WORKER_LANE_MAX: Final = 32                 # requests queued for or run by the workers; beyond: busy
LINES_PER_TURN: Final = 8                   # pipelined requests of one connection before the next one's
TURN_BUDGET_S: Final = 0.005                # pipelined requests answered per turn, then the socket again
IO_BUDGET_S: Final = 0.01                   # reads and writes per turn (each call may lose the GIL for a while)
# The stop an abort starts hands over between threads a dozen times (owner, axis pool,
# drivers; on the sim profile the emulators): long enough for those to be sent at once.
QUIET_AFTER_ABORT_S: Final = 0.25
QUIET_TURN_S: Final = 0.02
QUIET_ACCEPTS: Final = 8                    # per quiet turn: 400 connections/s
POLL_LISTEN_EVERY: Final = 8                # connections read or written between two accept() tries
POLL_LISTEN_EVERY_TURNS: Final = 4          # ... or given their LINES_PER_TURN
NOTE_EVERY_S: Final = 10.0                  # at most one warning this often about closed connections
CONNECT_WAIT_S: Final = 1.0                 # a client's connect waits this long for room in a full backlog
# requests answered on the I/O thread: the daemon answers them from a snapshot or an Event
FAST_COMMANDS: Final = frozenset({"status", "job", "abort"})
# after answering these the loop serves only a few new connections for a while (ControlServer._quiet_tick)
QUIET_AFTER: Final = frozenset({"abort"})
SOCKET_MODE: Final = 0o660                  # owner + the service's group (SocketGroup/RuntimeDirectory)
SITE_MAX_CHARS: Final = 64
NOTE_MAX_CHARS: Final = 2000


@dataclass(frozen=True)
class FieldSpec:
    type: type
    required: bool = True
    lo: int = 0                   # integer fields: inclusive range
    hi: int = 2**53 - 1           # (beyond JSON's exact integers nothing is meaningful)


# command -> its fields. "id" is allowed on every request and echoed in the reply.
REQUESTS: Final[dict[str, dict[str, FieldSpec]]] = {
    "status": {},
    "inspect": {"site": FieldSpec(str), "queue": FieldSpec(bool, False)},     # queue: wait behind a running job
    "reference_capture": {"site": FieldSpec(str), "note": FieldSpec(str, False), "force": FieldSpec(bool, False)},
    "abort": {"job_id": FieldSpec(int, False, 1)},          # job_id: only that job (running or queued)
    "sites": {},
    "history": {"site": FieldSpec(str), "limit": FieldSpec(int, False, 1, 100_000), "trend": FieldSpec(bool, False)},
    "clear_fault": {},
    "job": {"job_id": FieldSpec(int, True, 1)},
    "sim_lighting": {"epoch": FieldSpec(str)},
    "sim_disturb": {"seed": FieldSpec(int, True, 0, 2**32 - 1)},
    # commissioning (daemon/rig_control.py): values keyed <axis>_<unit>, e.g. {"x_mm": 5.0}
    "rig_status": {},
    "rig_positions": {},
    "rig_home": {"timeout_s": FieldSpec(float, False)},
    "rig_move": {"targets": FieldSpec(dict), "timeout_s": FieldSpec(float, False)},
    "rig_jog": {"steps": FieldSpec(dict), "timeout_s": FieldSpec(float, False)},
    "rig_capture": {"timeout_s": FieldSpec(float, False)},
    "rig_calibrate_hand_eye": {"rotation_deg": FieldSpec(float, False), "translation_mm": FieldSpec(list, False),
                               "timeout_s": FieldSpec(float, False)},
    "trigger_ping": {},
}
TIMEOUT_S_MAX: Final = 3600.0               # longest manual motion or capture a request may ask for


@dataclass(frozen=True)
class Request:
    cmd: str
    fields: dict[str, Any]
    id: Any = None


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise RequestError(f"request has the key '{k[:64]}' twice")
        out[k] = v
    return out


def _number(text: str) -> int | float:
    if len(text) > MAX_NUMBER_CHARS:
        raise RequestError(f"number of {len(text)} characters exceeds the {MAX_NUMBER_CHARS} character limit")
    if not any(c in text for c in ".eE"):
        return int(text)
    value = float(text)
    if not math.isfinite(value):
        raise RequestError(f"number {text} is out of range")
    return value


def _constant(name: str) -> None:
    raise RequestError(f"'{name}' is not JSON")


def _depth(line: bytes) -> int:
    """Nesting depth of arrays/objects outside strings (checked before json.loads recurses)."""
    depth = best = 0
    for b in _STRING.sub(b'""', line):
        if b in (0x5B, 0x7B):            # [ {
            depth += 1
            best = max(best, depth)
        elif b in (0x5D, 0x7D):          # ] }
            depth -= 1
    return best


def strict_loads(line: bytes) -> Any:
    """json.loads that refuses duplicate keys, NaN/Infinity, over-long numbers and deep nesting
    (RequestError naming which)."""
    if _depth(line) > MAX_DEPTH:
        raise RequestError(f"request nested deeper than {MAX_DEPTH} levels")
    try:
        return json.loads(line, object_pairs_hook=_no_duplicates, parse_int=_number, parse_float=_number,
                          parse_constant=_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RequestError(f"request is not valid JSON: {exc}") from None
    except RecursionError:
        raise RequestError(f"request nested deeper than {MAX_DEPTH} levels") from None


def parse_request(line: bytes) -> Request:
    """Validate one request line against REQUESTS; RequestError names what is wrong."""
    if len(line) > MAX_REQUEST_BYTES:
        raise RequestError(f"request of {len(line)} bytes exceeds the {MAX_REQUEST_BYTES} byte limit")
    data = strict_loads(line)
    if not isinstance(data, dict):
        raise RequestError(f"request must be a JSON object, got {type(data).__name__}")
    cmd = data.pop("cmd", None)
    req_id = data.pop("id", None)
    if not isinstance(cmd, str):
        raise RequestError("request needs a string field 'cmd'")
    if req_id is not None and (isinstance(req_id, (dict, list)) or (isinstance(req_id, str) and len(req_id) > 64)):
        raise RequestError("field 'id' must be a number or a short string")
    if cmd not in REQUESTS:
        raise RequestError(f"unknown command '{cmd[:64]}' (known: {', '.join(REQUESTS)})")
    spec = REQUESTS[cmd]
    for name in data:
        if name not in spec:
            raise RequestError(f"{cmd}: unknown field '{str(name)[:64]}'")
    for name, fs in spec.items():
        if name not in data:
            if fs.required:
                raise RequestError(f"{cmd}: missing field '{name}'")
            continue
        value = data[name]
        if fs.type is float and isinstance(value, int) and not isinstance(value, bool):
            data[name] = value = float(value)        # JSON writes 60.0 as 60 in some clients
        if (isinstance(value, bool) and fs.type is not bool) or not isinstance(value, fs.type):
            raise RequestError(f"{cmd}: field '{name}' must be {fs.type.__name__}, got {type(value).__name__}")
        if fs.type is int and not fs.lo <= value <= fs.hi:
            raise RequestError(f"{cmd}: field '{name}' = {value} outside [{fs.lo}, {fs.hi}]")
    if "timeout_s" in data and not 0.0 < data["timeout_s"] <= TIMEOUT_S_MAX:
        raise RequestError(f"{cmd}: field 'timeout_s' must be in (0, {TIMEOUT_S_MAX:g}] seconds")
    if "site" in data and not 0 < len(data["site"]) <= SITE_MAX_CHARS:
        raise RequestError(f"{cmd}: field 'site' must be 1-{SITE_MAX_CHARS} characters")
    if len(data.get("note", "")) > NOTE_MAX_CHARS:
        raise RequestError(f"{cmd}: field 'note' longer than {NOTE_MAX_CHARS} characters")
    return Request(cmd, data, req_id)


def error_reply(exc: BaseException, kind: str) -> dict:
    message = getattr(exc, "message", None) or str(exc)
    return {"ok": False, "error": kind, "message": message, "hint": getattr(exc, "hint", "") or ""}


@dataclass(eq=False)
class _Conn:
    """One client connection as the I/O thread sees it."""

    sock: socket.socket
    deadline: float                       # the current request's (or idle period's) end
    since: float                          # when it connected
    last_active: float = 0.0              # its last request or reply (who is evicted first)
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    in_flight: bool = False               # a worker runs its request; later lines wait (in order)
    request: "Request | None" = None      # the request in flight (for on_lost)
    closing: bool = False                 # close once outbuf is sent
    answered: int = 0                     # replies queued so far (0: a fresh connection, served first)
    queued: bool = False                  # in a lane of lines waiting to be answered
    stalled_since: float | None = None    # unsent replies and the kernel buffer full since then
    parked: bool = False                  # over MAX_CONNECTIONS: only its first request is answered
    events: int = 0                       # what the selector watches (0: not registered)


class ControlServer:
    """Accepts connections on ``path`` and answers each request line with ``handler(request)``.

    ``handler`` returns the reply dict (without "ok") or raises; a DaemonError becomes an error
    reply of kind ``kind_of(exc)``; anything else is logged and answered as "internal".
    ``timeout``: the deadline of one request from its first byte to its last reply byte, and the
    idle time after which a connection is closed. ``workers``: requests handled concurrently
    apart from FAST_COMMANDS (each may wait up to the daemon's reply timeout). ``on_lost(request)``:
    called on the I/O thread when the client of a request still under way closed its connection
    (not a half-close): the daemon's dead-man stop of a commissioning motion.

    What no client can take away: each turn of the loop accepts first, and a fresh
    connection's first request is answered as soon as it is read (the CLI's one-request
    connections: ``acr abort``), before the next connection is accepted and before anyone's
    pipelined requests; those are answered LINES_PER_TURN per connection in turn, within
    TURN_BUDGET_S. Beyond MAX_CONNECTIONS the least recently active idle connection is closed to
    make room; when none is idle the new one is parked: its first request is still answered if
    it is in FAST_COMMANDS (else "busy"), then it waits (up to MAX_PARKED of them, each for one
    timeout) for a slot: closing busy clients would only bring them back at once, each
    round trip costing the loop a few system calls. A connection's unread replies beyond
    OUTBUF_HIGH stop its reading (the kernel's buffers push back on the writer), one whose
    replies do not move for SEND_STALL_S is dropped, all unsent replies together are bounded by
    UNSENT_TOTAL_MAX, and the owner thread's lane holds at most WORKER_LANE_MAX requests (the
    rest are answered busy). After an answered ``abort`` (``quiet_after``) the loop serves only
    a few new connections for QUIET_AFTER_ABORT_S.
    """

    def __init__(self, path: Path, handler: Callable[[Request], dict], *, kind_of: Callable[[BaseException], str],
                 workers: int = 8, timeout: float = 5.0, max_connections: int = MAX_CONNECTIONS,
                 fast_commands: frozenset[str] = FAST_COMMANDS, quiet_after: frozenset[str] = QUIET_AFTER,
                 on_lost: Callable[[Request], None] | None = None) -> None:
        self.path = Path(path)
        self._handler = handler
        self._on_lost = on_lost
        self._kind_of = kind_of
        self._timeout = timeout
        self._max_connections = max_connections
        self._fast = fast_commands
        self._quiet_after = quiet_after
        self._quiet_until = -math.inf
        self._quiet_from = -math.inf
        self._quiet_watch: list[_Conn] = []           # fresh connections the quiet loop reads too
        # A fixed set of workers started with the server, not a ThreadPoolExecutor: that one
        # adds a thread whenever a request arrives before the last worker reports idle, so the
        # daemon's thread count crept up over a soak (40 -> 41 after ~50 inspections).
        self._n_workers = workers
        self._work_q: queue.SimpleQueue[tuple[_Conn, Request] | None] = queue.SimpleQueue()
        self._workers: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._closed = threading.Event()
        self._conns: dict[int, _Conn] = {}            # I/O thread only, as the rest below
        self._fresh: deque[_Conn] = deque()           # connections whose first request waits
        self._ready: deque[_Conn] = deque()           # connections with more pipelined lines
        self._lane = 0                                 # requests queued for or run by the workers
        self._served = 0                               # connections holding a slot (not parked)
        self._parked: deque[_Conn] = deque()           # connections waiting for a slot, oldest first
        self._promoting = False
        self._unsent = 0                               # bytes of replies not yet sent, all connections
        self._done: deque[tuple[_Conn, dict]] = deque()   # worker -> I/O thread replies
        self.evicted = 0                               # connections closed to make room
        self.dropped_unread = 0                        # connections closed for not reading their replies
        self._last_note = -math.inf

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old_umask = os.umask(0o117)      # never a window where the socket is world-accessible
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old_umask)
        os.chmod(self.path, SOCKET_MODE)
        sock.listen(LISTEN_BACKLOG)
        sock.setblocking(False)
        self._sock = sock
        self._wake_r, self._wake_w = os.pipe2(os.O_CLOEXEC | os.O_NONBLOCK)
        self._workers = [threading.Thread(target=self._worker_loop, name=f"control-worker-{i}", daemon=True)
                         for i in range(self._n_workers)]
        for w in self._workers:
            w.start()
        self._thread = threading.Thread(target=self._io_loop, name="control-io", daemon=True)
        self._thread.start()
        log.debug("control socket listening at %s", self.path)   # the start-up banner names it

    def alive(self) -> bool:
        """True while the I/O thread runs (the watchdog is fed only then)."""
        return self._thread is not None and self._thread.is_alive() and not self._closed.is_set()

    def _remove_stale(self) -> None:
        """A socket file left by a killed daemon is removed; a live one means another daemon runs."""
        try:
            st = self.path.lstat()
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise DaemonError(f"{self.path} exists and is not a socket", hint="remove it or set daemon.runtime_dir")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(str(self.path))
        except OSError:
            self.path.unlink(missing_ok=True)     # nobody listening: stale
            return
        finally:
            probe.close()
        raise BusyError(f"another daemon is listening at {self.path}", hint="stop it first (`acr status`)")

    def close(self) -> None:
        """Idempotent: stop accepting, close every connection, remove the socket file."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        while True:                          # requests not started yet are dropped with their connections
            try:
                self._work_q.get_nowait()
            except queue.Empty:
                break
        for _ in self._workers:
            self._work_q.put(None)
        if self._sock is not None:
            self._sock.close()
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def _wake(self) -> None:
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:          # pipe full: the loop is awake anyway
                pass

    # -- the I/O thread -----------------------------------------------------------------------
    def _io_loop(self) -> None:
        assert self._sock is not None
        with selectors.DefaultSelector() as sel:
            self._sel = sel
            sel.register(self._sock, selectors.EVENT_READ, "listen")
            sel.register(self._wake_r, selectors.EVENT_READ, "wake")
            try:
                while not self._closed.is_set():
                    if self._quiet_until > time.monotonic():
                        self._quiet_tick()
                    else:
                        self._tick(sel)
            finally:
                for conn in list(self._conns.values()):
                    self._drop(conn)

    def _tick(self, sel: selectors.BaseSelector) -> None:
        """One turn: new connections and their first requests before anything else (every
        system call lets other threads take the GIL, and on a loaded machine one of them may
        keep it for a while: `abort` must not wait behind hundreds of them), then reads
        (buffered only) and writes, the workers' replies, pipelined lines, deadlines."""
        self._quiet_watch = []
        now = time.monotonic()
        if self._fresh or self._ready or self._done:
            wait = 0.0
        else:
            wait = max(0.0, min((_due(c) for c in self._conns.values()), default=now + 60.0) - now)
        events = sel.select(wait)
        if any(key.data == "listen" for key, _ in events):
            self._accept()
            self._serve_fresh()
        end = time.monotonic() + IO_BUDGET_S
        for i, (key, ev) in enumerate(events):
            if key.data == "wake":
                self._drain_wake()
            elif key.data != "listen":
                conn: _Conn = key.data
                if conn.sock.fileno() < 0:
                    continue
                if ev & selectors.EVENT_WRITE:
                    self._flush(conn)
                if ev & selectors.EVENT_READ and conn.sock.fileno() >= 0:
                    self._read(conn)
            if i % POLL_LISTEN_EVERY == POLL_LISTEN_EVERY - 1:
                self._accept()      # a new connection (`abort`) waits for at most this many others
                if time.monotonic() > end or self._quiet_until > time.monotonic():
                    break           # the rest are still ready at the next select (level-triggered)
        self._deliver_done()
        self._serve_fresh()
        self._serve_ready()
        now = time.monotonic()
        for conn in [c for c in self._conns.values() if _due(c) <= now]:
            self._expire(conn, now)

    def _quiet_tick(self) -> None:
        """After an ``abort`` (QUIET_AFTER_ABORT_S), in turns of QUIET_TURN_S: up to
        QUIET_ACCEPTS new connections and their first requests (a second abort, a status),
        the workers' replies; the loop sleeps in between and every other client waits, so that
        the stop the abort started gets the GIL: a busy I/O thread holds it up to the switch
        interval (5 ms) at each of the stop's hand-overs between threads (owner, axis pool,
        drivers, and on the sim profile the emulators), and a burst of reconnecting clients
        would otherwise be served at once."""
        self._accept(QUIET_ACCEPTS)
        for conn in self._quiet_watch:               # first requests that came after their connect
            if conn.sock.fileno() >= 0 and not conn.answered and not conn.queued:
                self._read(conn)
        self._deliver_done()
        self._serve_fresh()
        now = time.monotonic()
        self._quiet_watch = [c for c in self._conns.values()
                             if c.since >= self._quiet_from and not c.answered and not c.queued]
        for conn in [c for c in self._conns.values() if _due(c) <= now]:
            self._expire(conn, now)
        self._closed.wait(max(0.0, min(QUIET_TURN_S, self._quiet_until - time.monotonic())))

    def _drain_wake(self) -> None:
        try:
            os.read(self._wake_r, 4096)
        except BlockingIOError:
            pass

    def _deliver_done(self) -> None:
        while self._done:
            conn, reply = self._done.popleft()
            conn.in_flight = False
            conn.request = None
            self._lane -= 1
            if conn.sock.fileno() >= 0:
                self._queue_reply(conn, reply)
                self._settle(conn)

    def _serve_fresh(self) -> None:
        """The first request of every fresh connection (the CLI's one-request connections)."""
        fresh, self._fresh = self._fresh, deque()
        for conn in fresh:
            conn.queued = False
            if conn.sock.fileno() >= 0:
                self._process(conn, 1)

    def _serve_ready(self) -> None:
        """Pipelined lines, LINES_PER_TURN per connection in turn, within TURN_BUDGET_S."""
        end = time.monotonic() + TURN_BUDGET_S
        turns = 0
        while self._ready and time.monotonic() < end and self._quiet_until <= time.monotonic():
            conn = self._ready.popleft()
            conn.queued = False
            if conn.sock.fileno() >= 0:
                self._process(conn, LINES_PER_TURN)
            turns += 1
            if turns % POLL_LISTEN_EVERY_TURNS == 0:
                self._accept()

    def _accept(self, batch: int = ACCEPT_BATCH) -> None:
        assert self._sock is not None
        for _ in range(batch):                   # a bounded batch per turn: the lanes get their turn too
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    log.error("control accept: %s", exc)
                    if not self._evict_idle() and not self._drop_oldest_parked():
                        self._closed.wait(0.05)   # out of fds and nothing to close: back off
                    return
                raise
            sock.setblocking(False)
            now = time.monotonic()
            conn = _Conn(sock, now + self._timeout, now, now)
            self._conns[sock.fileno()] = conn
            if self._served >= self._max_connections and not self._evict_idle() and not self._reap_gone():
                # every slot taken by clients that are busy: this one's first request is still
                # answered if it is `abort`, `status` or `job`; then it waits for a slot
                conn.parked = True
                self._parked.append(conn)
                if len(self._parked) > MAX_PARKED:
                    self._drop_oldest_parked()
            else:
                self._served += 1
            # the CLI writes its request right after connecting: often it is there already, and is
            # answered here, before the next connection in the backlog; a client that connected
            # and left is closed here without ever being watched
            self._read(conn)
            if conn.queued and not conn.answered:
                self._serve_fresh()

    def _evict_idle(self) -> bool:
        """Close the least recently active connection that only holds a slot (nothing under
        way, nothing to read or send, quiet for IDLE_EVICT_FRACTION of the timeout: a client that
        has just connected is about to write): True if there was one."""
        quiet = time.monotonic() - IDLE_EVICT_FRACTION * self._timeout
        idle = [c for c in self._conns.values() if c.last_active <= quiet and not c.parked and not c.in_flight
                and not c.outbuf and not c.queued and _blank(c.inbuf)]
        if not idle:
            return False
        self.evicted += 1
        self._drop(min(idle, key=lambda c: c.last_active))
        self._note()
        return True

    def _reap_gone(self) -> bool:
        """Close the connections whose client has gone but that the loop is not reading (their
        replies or requests are held back, or they are parked): one poll() for all of them.
        True if a slot came free."""
        unwatched = [c for c in self._conns.values() if not c.events & selectors.EVENT_READ and c.sock.fileno() >= 0]
        if not unwatched:
            return False
        p = select.poll()
        for c in unwatched:
            p.register(c.sock.fileno(), select.POLLOUT)
        gone = {fd for fd, ev in p.poll(0) if ev & (select.POLLHUP | select.POLLERR)}
        served = self._served
        for c in sorted(unwatched, key=lambda c: not c.parked):   # parked first: no slot goes to a dead one
            if c.sock.fileno() in gone:
                if c.in_flight and c.request is not None and self._on_lost is not None:
                    self._on_lost(c.request)         # the dead man's stop, as on EOF
                self._drop(c, parked=c.parked)
        return self._served < served

    def _drop_oldest_parked(self) -> bool:
        while self._parked:
            conn = self._parked.popleft()
            if conn.sock.fileno() >= 0:
                conn.parked = False          # (it is not waiting any more: no promotion)
                self.evicted += 1
                self._drop(conn, parked=True)
                self._note()
                return True
        return False

    def _promote(self) -> None:
        """A slot came free: the longest-waiting parked connection takes it (its lines are
        read and answered from now on, its deadline starts again)."""
        if self._promoting:              # a promoted one closed at once: the outer loop goes on
            return
        self._promoting = True
        try:
            while self._parked and self._served < self._max_connections and not self._closed.is_set():
                conn = self._parked.popleft()
                if conn.sock.fileno() < 0:
                    continue
                conn.parked = False
                self._served += 1
                conn.deadline = time.monotonic() + self._timeout
                self._settle(conn)
        finally:
            self._promoting = False

    def _note(self) -> None:
        """One warning per NOTE_EVERY_S with the counts: an attack must not flood the journal."""
        now = time.monotonic()
        if now - self._last_note >= NOTE_EVERY_S:
            self._last_note = now
            log.warning("control: %d connections (%d waiting for a slot); %d closed to make room, %d for not "
                        "reading their replies (since start)", len(self._conns), len(self._parked), self.evicted,
                        self.dropped_unread)

    def _read(self, conn: _Conn) -> None:
        """Buffer what the client sent (up to INBUF_HIGH unparsed bytes) and queue it for a lane."""
        room = INBUF_HIGH - len(conn.inbuf)
        if room <= 0:
            self._settle(conn)
            return
        try:
            chunk = conn.sock.recv(min(RECV_BYTES if conn.answered else FIRST_READ_BYTES, room))
        except (BlockingIOError, InterruptedError):
            self._settle(conn)
            return
        except OSError:
            self._drop(conn)
            return
        now = time.monotonic()
        if not chunk:                               # EOF: answer what was sent, then close
            self._eof(conn)
            return
        if not conn.in_flight and _blank(conn.inbuf):
            conn.deadline = now + self._timeout     # a new request starts its deadline
        conn.inbuf += chunk
        conn.last_active = now
        self._settle(conn)

    def _eof(self, conn: _Conn) -> None:
        conn.closing = True
        if conn.in_flight and conn.request is not None and self._on_lost is not None and _peer_gone(conn.sock):
            try:
                self._on_lost(conn.request)
            except Exception:   # the handler's problem must not kill the I/O thread
                log.exception("control on_lost handler failed")
        tail = conn.inbuf.rfind(b"\n")
        if not _blank(conn.inbuf[tail + 1:]):       # a last line without newline
            conn.inbuf += b"\n"
        self._settle(conn)

    def _settle(self, conn: _Conn) -> None:
        """After any change: close a finished closing connection, queue waiting lines for their
        lane, watch what the connection's state calls for."""
        if conn.sock.fileno() < 0:
            return
        has_line = b"\n" in conn.inbuf or len(conn.inbuf) > MAX_REQUEST_BYTES
        if conn.closing and not conn.in_flight and not conn.outbuf and not has_line:
            self._drop(conn)
            return
        served = not conn.parked or not conn.answered      # a parked one: its first request only
        if has_line and served and not conn.queued and not conn.in_flight and len(conn.outbuf) < OUTBUF_HIGH:
            conn.queued = True
            (self._ready if conn.answered else self._fresh).append(conn)
        want = 0
        # more to read only while a line is incomplete, or little is waiting: pipelined lines
        # are taken a buffer at a time, not a system call per answered line
        room = len(conn.inbuf) < (INBUF_LOW if has_line else INBUF_HIGH) and not (conn.parked and has_line)
        if not conn.closing and len(conn.outbuf) < OUTBUF_HIGH and room and served:
            want |= selectors.EVENT_READ
        if conn.outbuf:                             # flushed eagerly: what is left waits for room
            want |= selectors.EVENT_WRITE
        if want != conn.events:
            if want and conn.events:
                self._sel.modify(conn.sock, want, conn)
            elif want:
                self._sel.register(conn.sock, want, conn)
            else:
                self._sel.unregister(conn.sock)     # stays in _conns: its deadline still counts
            conn.events = want

    def _process(self, conn: _Conn, limit: int) -> None:
        """Answer up to ``limit`` complete lines in order; at most one request of a connection
        in a worker; none while its unsent replies are over OUTBUF_HIGH."""
        n = 0
        while n < limit and not conn.in_flight and conn.sock.fileno() >= 0 and len(conn.outbuf) < OUTBUF_HIGH:
            nl = conn.inbuf.find(b"\n")
            if nl < 0 or nl > MAX_REQUEST_BYTES:
                if len(conn.inbuf) > MAX_REQUEST_BYTES:
                    conn.inbuf.clear()
                    conn.closing = True      # the rest of an oversized line is not worth reading
                    self._queue_reply(conn, error_reply(RequestError(
                        f"request exceeds the {MAX_REQUEST_BYTES} byte limit"), "request"))
                break
            line = bytes(conn.inbuf[:nl])
            del conn.inbuf[:nl + 1]
            if not line.strip():
                continue
            n += 1
            try:
                req = parse_request(line)
            except DaemonError as exc:
                self._queue_reply(conn, error_reply(exc, self._kind_of(exc)), flush=False)
                continue
            if req.cmd in self._fast:
                self._queue_reply(conn, self._answer(req), flush=False)
                if req.cmd in self._quiet_after:
                    if self._quiet_until <= time.monotonic():
                        self._quiet_from = time.monotonic()
                    self._quiet_until = time.monotonic() + QUIET_AFTER_ABORT_S
                continue
            if self._closed.is_set():
                self._drop(conn)
                return
            if conn.parked:
                conn.closing = True
                self._queue_reply(conn, error_reply(BusyError(
                    f"all {self._max_connections} control connections are busy; '{req.cmd}' refused",
                    hint="retry shortly"), "busy"))
                break
            if self._lane >= WORKER_LANE_MAX:
                self._queue_reply(conn, error_reply(BusyError(
                    f"{self._lane} requests are already waiting for the daemon; '{req.cmd}' refused",
                    hint="retry shortly"), "busy"), flush=False)
                continue
            conn.in_flight = True
            conn.request = req
            self._lane += 1
            self._work_q.put((conn, req))
        if conn.outbuf and conn.sock.fileno() >= 0:
            self._flush(conn)                # this turn's replies in one send (settles too)
        else:
            self._settle(conn)

    def _worker_loop(self) -> None:
        while True:
            item = self._work_q.get()
            if item is None or self._closed.is_set():
                return
            conn, req = item
            reply = self._answer(req)
            self._done.append((conn, reply))
            self._wake()

    def _answer(self, req: Request) -> dict:
        try:
            reply = {"ok": True, **self._handler(req)}
        except DaemonError as exc:
            reply = error_reply(exc, self._kind_of(exc))
        except Exception as exc:   # a handler bug must not kill the connection or the I/O thread
            log.exception("control handler failed")
            reply = error_reply(exc, "internal")
        if req.id is not None:
            reply["id"] = req.id
        return reply

    def _queue_reply(self, conn: _Conn, reply: dict, *, flush: bool = True) -> None:
        """``flush=False``: the caller sends this turn's replies in one call (``_process``)."""
        data = _encode(reply)
        conn.outbuf += data
        self._unsent += len(data)
        conn.answered += 1
        if conn.answered == PIPELINER_ANSWERS:
            try:
                conn.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PIPELINER_SNDBUF)
            except OSError:
                pass
        conn.last_active = time.monotonic()
        conn.deadline = conn.last_active + self._timeout     # the reply has its own time to drain
        if flush:
            self._flush(conn)
        if self._unsent > UNSENT_TOTAL_MAX:
            self._shed(conn)

    def _shed(self, keep: _Conn) -> None:
        """All unsent replies over UNSENT_TOTAL_MAX: drop the longest-stalled non-readers."""
        stalled = sorted((c for c in self._conns.values() if c.stalled_since is not None and c is not keep),
                         key=lambda c: c.stalled_since)
        for c in stalled:
            if self._unsent <= UNSENT_TOTAL_MAX:
                break
            self.dropped_unread += 1
            self._drop(c)
        self._note()

    def _flush(self, conn: _Conn) -> None:
        while conn.outbuf:
            try:
                n = conn.sock.send(conn.outbuf)
            except (BlockingIOError, InterruptedError):
                if conn.stalled_since is None:
                    conn.stalled_since = time.monotonic()
                break
            except OSError:                   # client went away mid-reply: its problem, not ours
                self._drop(conn)
                return
            del conn.outbuf[:n]
            self._unsent -= n
            conn.stalled_since = None
        self._settle(conn)

    def _expire(self, conn: _Conn, now: float) -> None:
        if conn.stalled_since is not None and now - conn.stalled_since >= SEND_STALL_S:
            self.dropped_unread += 1            # its replies fill the kernel's buffer and ours: it does not read
            self._drop(conn)
            self._note()
            return
        if conn.deadline > now:
            return
        if conn.in_flight:
            conn.deadline = now + self._timeout     # the daemon bounds its own wait
            # the dead man also when its reads are held back (more than INBUF_HIGH pipelined)
            if not conn.closing and self._on_lost is not None and conn.request is not None and _peer_gone(conn.sock):
                conn.closing = True
                self._on_lost(conn.request)
            return
        if conn.parked:                          # waited a whole timeout for a slot
            self._drop(conn)
            return
        if b"\n" in conn.inbuf:                  # lines waiting for their lane: not idle
            conn.deadline = now + self._timeout
            return
        if not _blank(conn.inbuf) and not conn.outbuf:
            conn.inbuf.clear()
            conn.closing = True
            self._queue_reply(conn, error_reply(RequestError(
                "request incomplete (no newline) before the timeout"), "request"))
            if conn.sock.fileno() >= 0 and conn.outbuf:
                conn.deadline = time.monotonic() + 0.5
                return
        self._drop(conn)

    def _drop(self, conn: _Conn, *, parked: bool = False) -> None:
        """Close ``conn``; a served one's slot goes to the longest-waiting parked connection."""
        fd = conn.sock.fileno()
        if fd >= 0:
            self._conns.pop(fd, None)
            if conn.events:
                try:
                    self._sel.unregister(conn.sock)
                except (KeyError, ValueError):
                    pass
            conn.events = 0
            self._unsent -= len(conn.outbuf)
            conn.outbuf.clear()
            conn.inbuf.clear()
            conn.sock.close()
            if not (conn.parked or parked):
                self._served -= 1
                self._promote()


def _due(conn: _Conn) -> float:
    """When the loop must look at ``conn`` again: its deadline, or the end of its send stall."""
    if conn.stalled_since is not None:
        return min(conn.deadline, conn.stalled_since + SEND_STALL_S)
    return conn.deadline


def _blank(buf: bytes | bytearray) -> bool:
    """Nothing but whitespace (a long buffer is never blank: not worth scanning)."""
    return len(buf) < 256 and not buf.strip()


def _peer_gone(sock: socket.socket) -> bool:
    """After EOF: True when the peer closed its end completely (POLLHUP), False when it only
    shut down its sending side (SHUT_WR: it still waits for the reply)."""
    p = select.poll()
    p.register(sock.fileno(), select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _, ev in p.poll(0))


def _set_send_timeout(sock: socket.socket, seconds: float) -> None:
    """SO_SNDTIMEO (0: none): what a blocking AF_UNIX connect waits for a full backlog."""
    whole = int(seconds)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("ll", whole, int((seconds - whole) * 1e6)))


def _encode(reply: dict) -> bytes:
    try:
        return json.dumps(reply, allow_nan=False, default=str).encode() + b"\n"
    except ValueError:      # NaN somewhere: say so rather than emit invalid JSON
        return json.dumps({"ok": False, "error": "internal", "message": "reply not JSON-serialisable"}).encode() + b"\n"


class ControlClient:
    """One connection per request (simple and robust against a daemon restart in between).

    ``connect_wait_s``: how long a connect waits for room in a full listen backlog (the kernel
    lets a blocking AF_UNIX connect wait up to SO_SNDTIMEO; a non-blocking one fails at once);
    at most ``timeout``."""

    def __init__(self, path: str | Path, timeout: float = 10.0, connect_wait_s: float = CONNECT_WAIT_S) -> None:
        self.path = Path(path)
        self.timeout = timeout
        self.connect_wait_s = connect_wait_s

    def request(self, cmd: str, **fields: Any) -> dict:
        """Send one request; returns the reply (ok true) or raises ReplyError / NotRunningError."""
        reply = self.raw(json.dumps({"cmd": cmd, **fields}).encode() + b"\n")
        if not reply.get("ok"):
            raise ReplyError(str(reply.get("error", "unknown")), str(reply.get("message", "")), str(reply.get("hint", "")))
        return reply

    def raw(self, payload: bytes) -> dict:
        """Send bytes as they are and parse the one reply line (tests send malformed requests)."""
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            try:
                _set_send_timeout(s, min(self.timeout, self.connect_wait_s))
                s.connect(str(self.path))          # blocking: waits for backlog room up to SO_SNDTIMEO
                _set_send_timeout(s, 0.0)
                s.settimeout(self.timeout)
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                raise NotRunningError(f"the daemon is not running: no daemon at {os.path.normpath(self.path)} "
                                      f"({exc.strerror})") from None
            except PermissionError:
                raise AccessDeniedError(f"no permission to use the daemon's socket {self.path}") from None
            except BlockingIOError:       # AF_UNIX: the listen backlog stayed full (EAGAIN)
                raise BacklogFullError(f"the daemon at {self.path} accepts no more connections (backlog full "
                                       f"for {min(self.timeout, self.connect_wait_s):g} s)",
                                       hint="it is overloaded or hung: retry, then `systemctl status acr`") from None
            except (TimeoutError, socket.timeout):
                raise UnreachableError(f"connecting to the daemon at {self.path} timed out after {self.timeout:g} s",
                                       hint="it is overloaded or hung: `systemctl status acr`") from None
            except (OSError, ValueError) as exc:     # not a socket, path too long, ...
                why = getattr(exc, "strerror", None) or str(exc)
                raise UnreachableError(f"cannot connect to {self.path}: {why}") from None
            try:
                s.sendall(payload)
            except (BrokenPipeError, ConnectionResetError):
                pass   # the daemon answered (e.g. "too large") and closed before reading it all
            buf = b""
            while b"\n" not in buf:
                try:
                    chunk = s.recv(1 << 20)
                except ConnectionResetError:
                    chunk = b""
                if not chunk:
                    break
                buf += chunk
                if len(buf) > MAX_REPLY_BYTES:
                    raise DaemonError(f"reply from {self.path} exceeds {MAX_REPLY_BYTES} bytes")
        except (TimeoutError, socket.timeout):
            raise UnreachableError(f"no reply from the daemon at {self.path} within {self.timeout:g} s",
                                   hint="check `journalctl -u acr`") from None
        finally:
            s.close()
        line = buf.split(b"\n", 1)[0]
        if not line:
            raise DaemonError(f"the daemon at {self.path} closed the connection without a reply")
        try:
            return json.loads(line)
        except json.JSONDecodeError as exc:
            raise DaemonError(f"malformed reply from the daemon: {exc}") from None
