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

The parts: the wire format and the request table (daemon/control_wire.py), the limits
(daemon/control_limits.py), one connection's state and I/O (daemon/control_connection.py),
admission and slots (daemon/control_admission.py), the I/O loop (daemon/control_loop.py); this
module holds the server's state, its lifecycle and workers, and the client.
"""
from __future__ import annotations

import json
import logging
import math
import os
import queue
import socket
import stat
import struct
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .control_admission import Admission
from .control_connection import Connection, ConnectionIO
from .control_limits import (  # noqa: F401 (MAX_REQUEST_BYTES: importers know it from here)
    CONNECT_WAIT_S, FAST_COMMANDS, LISTEN_BACKLOG, MAX_CONNECTIONS, MAX_REPLY_BYTES, MAX_REQUEST_BYTES, QUIET_AFTER,
    SOCKET_MODE,
)
from .control_loop import IoLoop
from .control_wire import (  # noqa: F401 (the wire format: importers know it from here)
    REQUESTS, TIMEOUT_S_MAX, FieldSpec, Request, error_reply, parse_request, strict_loads,
)
from .errors import (  # noqa: F401 (the client's errors: importers know them from here)
    AccessDeniedError, BacklogFullError, BusyError, DaemonError, NotRunningError, ReplyError, RequestError,
    UnreachableError,
)

log = logging.getLogger(__name__)


class ControlServer(IoLoop, Admission, ConnectionIO):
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
        self._quiet_watch: list[Connection] = []           # fresh connections the quiet loop reads too
        # A fixed set of workers started with the server, not a ThreadPoolExecutor: that one
        # adds a thread whenever a request arrives before the last worker reports idle, so the
        # daemon's thread count crept up over a soak (40 -> 41 after ~50 inspections).
        self._n_workers = workers
        self._work_q: queue.SimpleQueue[tuple[Connection, Request] | None] = queue.SimpleQueue()
        self._workers: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._closed = threading.Event()
        self._conns: dict[int, Connection] = {}            # I/O thread only, as the rest below
        self._fresh: deque[Connection] = deque()           # connections whose first request waits
        self._ready: deque[Connection] = deque()           # connections with more pipelined lines
        self._lane = 0                                 # requests queued for or run by the workers
        self._served = 0                               # connections holding a slot (not parked)
        self._parked: deque[Connection] = deque()           # connections waiting for a slot, oldest first
        self._promoting = False
        self._unsent = 0                               # bytes of replies not yet sent, all connections
        self._done: deque[tuple[Connection, dict]] = deque()   # worker -> I/O thread replies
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


def _set_send_timeout(sock: socket.socket, seconds: float) -> None:
    """SO_SNDTIMEO (0: none): what a blocking AF_UNIX connect waits for a full backlog."""
    whole = int(seconds)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("ll", whole, int((seconds - whole) * 1e6)))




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
