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
same time; up to ``MAX_CONNECTIONS`` connections, and when they are all taken the oldest idle one
is closed to make room, so a new client always gets in. ``status``, ``job`` and ``abort`` are
answered on the I/O thread itself (the handler only reads a snapshot or sets an Event): they
never queue behind other requests. Every other request runs on one of ``workers`` threads, which
call ``handler(request)``; that enqueues to the daemon's owner thread (daemon/service.py) and
waits for its reply.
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
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from .errors import (  # noqa: F401 (the client's errors: importers know them from here)
    AccessDeniedError, BusyError, DaemonError, NotRunningError, ReplyError, RequestError, UnreachableError,
)

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES: Final = 64 * 1024        # a request is a few hundred bytes; anything near this is abuse
MAX_REPLY_BYTES: Final = 64 * 1024 * 1024   # a reply may carry a long history
MAX_DEPTH: Final = 4                        # requests are flat objects; anything nested deeper is abuse
MAX_NUMBER_CHARS: Final = 32                # a job id or seed has < 20 digits; 5000-digit integers are abuse
# Connections (file descriptors, not threads): far more than the CLI, a timer and an operator
# can need at once (issue 13's target: 100 slow clients and `acr status` still answers in 1 s).
MAX_CONNECTIONS: Final = 256
LISTEN_BACKLOG: Final = 128
# requests answered on the I/O thread: the daemon answers them from a snapshot or an Event
FAST_COMMANDS: Final = frozenset({"status", "job", "abort"})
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
    since: float                          # when it connected (the oldest idle one is evicted)
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    in_flight: bool = False               # a worker runs its request; later lines wait (in order)
    request: "Request | None" = None      # the request in flight (for on_lost)
    closing: bool = False                 # close once outbuf is sent
    events: int = selectors.EVENT_READ


class ControlServer:
    """Accepts connections on ``path`` and answers each request line with ``handler(request)``.

    ``handler`` returns the reply dict (without "ok") or raises; a DaemonError becomes an error
    reply of kind ``kind_of(exc)``; anything else is logged and answered as "internal".
    ``timeout``: the deadline of one request from its first byte to its last reply byte, and the
    idle time after which a connection is closed. ``workers``: requests handled concurrently
    apart from FAST_COMMANDS (each may wait up to the daemon's reply timeout). ``on_lost(request)``:
    called on the I/O thread when the client of a request still under way closed its connection
    (not a half-close): the daemon's dead-man stop of a commissioning motion.
    """

    def __init__(self, path: Path, handler: Callable[[Request], dict], *, kind_of: Callable[[BaseException], str],
                 workers: int = 8, timeout: float = 5.0, max_connections: int = MAX_CONNECTIONS,
                 fast_commands: frozenset[str] = FAST_COMMANDS,
                 on_lost: Callable[[Request], None] | None = None) -> None:
        self.path = Path(path)
        self._handler = handler
        self._on_lost = on_lost
        self._kind_of = kind_of
        self._timeout = timeout
        self._max_connections = max_connections
        self._fast = fast_commands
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
        self._conns: dict[int, _Conn] = {}            # I/O thread only
        self._done: deque[tuple[_Conn, dict]] = deque()   # worker -> I/O thread replies
        self.evicted = 0                               # idle connections closed to make room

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
                    self._tick(sel)
            finally:
                for conn in list(self._conns.values()):
                    self._drop(conn)

    def _tick(self, sel: selectors.BaseSelector) -> None:
        now = time.monotonic()
        next_deadline = min((c.deadline for c in self._conns.values()), default=now + 60.0)
        for key, ev in sel.select(max(0.0, next_deadline - now)):
            if key.data == "wake":
                try:
                    os.read(self._wake_r, 4096)
                except BlockingIOError:
                    pass
            elif key.data == "listen":
                self._accept()
            else:
                conn: _Conn = key.data
                if conn.sock.fileno() < 0:
                    continue
                if ev & selectors.EVENT_WRITE:
                    self._flush(conn)
                if ev & selectors.EVENT_READ and conn.sock.fileno() >= 0:
                    self._read(conn)
        while self._done:
            conn, reply = self._done.popleft()
            conn.in_flight = False
            conn.request = None
            if conn.sock.fileno() >= 0:
                self._queue_reply(conn, reply)
                self._process(conn)
        now = time.monotonic()
        for conn in [c for c in self._conns.values() if c.deadline <= now]:
            self._expire(conn)

    def _accept(self) -> None:
        assert self._sock is not None
        for _ in range(64):                       # drain the backlog, a bounded batch per tick
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    log.error("control accept: %s", exc)
                    if not self._evict_idle():     # out of fds: make room or back off
                        self._closed.wait(0.05)
                    return
                raise
            if len(self._conns) >= self._max_connections and not self._evict_idle():
                self._reply_and_close(sock, error_reply(BusyError(
                    f"all {self._max_connections} control connections are busy", hint="retry shortly"), "busy"))
                continue
            sock.setblocking(False)
            now = time.monotonic()
            conn = _Conn(sock, now + self._timeout, now)
            self._conns[sock.fileno()] = conn
            self._sel.register(sock, selectors.EVENT_READ, conn)

    def _evict_idle(self) -> bool:
        """Close the oldest connection with no request under way (it only holds a slot)."""
        idle = [c for c in self._conns.values() if not c.in_flight and not c.outbuf]
        if not idle:
            return False
        victim = min(idle, key=lambda c: c.since)
        self.evicted += 1
        log.warning("control: %d connections; closing the oldest idle one", len(self._conns))
        self._drop(victim)
        return True

    @staticmethod
    def _reply_and_close(sock: socket.socket, reply: dict) -> None:
        try:
            sock.setblocking(False)
            sock.send(_encode(reply))
        except OSError:
            pass
        sock.close()

    def _read(self, conn: _Conn) -> None:
        try:
            chunk = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not chunk:                               # EOF: answer what was sent, then close
            conn.closing = True
            if conn.in_flight and conn.request is not None and self._on_lost is not None and _peer_gone(conn.sock):
                try:
                    self._on_lost(conn.request)
                except Exception:   # the handler's problem must not kill the I/O thread
                    log.exception("control on_lost handler failed")
            if conn.inbuf.strip() and not conn.in_flight:     # a last line without newline
                conn.inbuf += b"\n"
                self._process(conn)
            if conn.sock.fileno() < 0:
                return
            if not conn.in_flight and not conn.outbuf:
                self._drop(conn)
            else:
                self._set_events(conn, selectors.EVENT_WRITE if conn.outbuf else 0)
            return
        if not conn.inbuf.strip() and not conn.in_flight:
            conn.deadline = time.monotonic() + self._timeout     # a new request starts its deadline
        conn.inbuf += chunk
        self._process(conn)

    def _process(self, conn: _Conn) -> None:
        """Answer complete lines in order; at most one request of a connection in a worker."""
        while not conn.in_flight and conn.sock.fileno() >= 0:
            nl = conn.inbuf.find(b"\n")
            if nl < 0:
                if len(conn.inbuf) > MAX_REQUEST_BYTES:
                    self._queue_reply(conn, error_reply(RequestError(
                        f"request exceeds the {MAX_REQUEST_BYTES} byte limit"), "request"))
                    conn.inbuf.clear()
                    conn.closing = True      # the rest of an oversized line is not worth reading
                    self._set_events(conn, selectors.EVENT_WRITE)
                elif conn.closing and not conn.outbuf:
                    self._drop(conn)
                return
            line = bytes(conn.inbuf[:nl])
            del conn.inbuf[:nl + 1]
            if not line.strip():
                continue
            try:
                req = parse_request(line)
            except DaemonError as exc:
                self._queue_reply(conn, error_reply(exc, self._kind_of(exc)))
                continue
            if req.cmd in self._fast:
                self._queue_reply(conn, self._answer(req))
                continue
            if self._closed.is_set():
                self._drop(conn)
                return
            conn.in_flight = True
            conn.request = req
            self._work_q.put((conn, req))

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

    def _queue_reply(self, conn: _Conn, reply: dict) -> None:
        conn.outbuf += _encode(reply)
        conn.deadline = time.monotonic() + self._timeout     # the reply has its own time to drain
        self._flush(conn)

    def _flush(self, conn: _Conn) -> None:
        while conn.outbuf:
            try:
                n = conn.sock.send(conn.outbuf)
            except (BlockingIOError, InterruptedError):
                self._set_events(conn, selectors.EVENT_READ | selectors.EVENT_WRITE)
                return
            except OSError:                   # client went away mid-reply: its problem, not ours
                self._drop(conn)
                return
            del conn.outbuf[:n]
        if conn.closing and not conn.in_flight:
            self._drop(conn)
            return
        self._set_events(conn, selectors.EVENT_READ)

    def _set_events(self, conn: _Conn, events: int) -> None:
        if conn.closing:
            events &= ~selectors.EVENT_READ
        if events != conn.events and conn.sock.fileno() >= 0:
            if events and conn.events:
                self._sel.modify(conn.sock, events, conn)
            elif events:
                self._sel.register(conn.sock, events, conn)
            else:
                self._sel.unregister(conn.sock)     # stays in _conns: its deadline still counts
            conn.events = events

    def _expire(self, conn: _Conn) -> None:
        if conn.in_flight:
            conn.deadline = time.monotonic() + self._timeout     # the daemon bounds its own wait
            return
        if conn.inbuf.strip() and not conn.outbuf:
            self._queue_reply(conn, error_reply(RequestError(
                "request incomplete (no newline) before the timeout"), "request"))
            conn.inbuf.clear()
            conn.closing = True
            if conn.outbuf:
                conn.deadline = time.monotonic() + 0.5
                return
        self._drop(conn)

    def _drop(self, conn: _Conn) -> None:
        fd = conn.sock.fileno()
        if fd >= 0:
            self._conns.pop(fd, None)
            if conn.events:
                try:
                    self._sel.unregister(conn.sock)
                except (KeyError, ValueError):
                    pass
            conn.events = 0
            conn.sock.close()


def _peer_gone(sock: socket.socket) -> bool:
    """After EOF: True when the peer closed its end completely (POLLHUP), False when it only
    shut down its sending side (SHUT_WR: it still waits for the reply)."""
    p = select.poll()
    p.register(sock.fileno(), select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _, ev in p.poll(0))


def _encode(reply: dict) -> bytes:
    try:
        return json.dumps(reply, allow_nan=False, default=str).encode() + b"\n"
    except ValueError:      # NaN somewhere: say so rather than emit invalid JSON
        return json.dumps({"ok": False, "error": "internal", "message": "reply not JSON-serialisable"}).encode() + b"\n"


class ControlClient:
    """One connection per request (simple and robust against a daemon restart in between)."""

    def __init__(self, path: str | Path, timeout: float = 10.0) -> None:
        self.path = Path(path)
        self.timeout = timeout

    def request(self, cmd: str, **fields: Any) -> dict:
        """Send one request; returns the reply (ok true) or raises ReplyError / NotRunningError."""
        reply = self.raw(json.dumps({"cmd": cmd, **fields}).encode() + b"\n")
        if not reply.get("ok"):
            raise ReplyError(str(reply.get("error", "unknown")), str(reply.get("message", "")), str(reply.get("hint", "")))
        return reply

    def raw(self, payload: bytes) -> dict:
        """Send bytes as they are and parse the one reply line (tests send malformed requests)."""
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        s.settimeout(self.timeout)
        try:
            try:
                s.connect(str(self.path))
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                raise NotRunningError(f"the daemon is not running: no daemon at {os.path.normpath(self.path)} "
                                      f"({exc.strerror})") from None
            except PermissionError:
                raise AccessDeniedError(f"no permission to use the daemon's socket {self.path}") from None
            except BlockingIOError:       # AF_UNIX: the listen backlog is full (EAGAIN)
                raise UnreachableError(f"the daemon at {self.path} accepts no more connections (backlog full)",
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
