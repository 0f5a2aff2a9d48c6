"""One control connection: its state (``Connection``) and what the I/O thread does with it
(``ConnectionIO``, a part of ``ControlServer``): read and buffer its requests, answer them in
order, send and bound its replies, expire its deadlines."""
from __future__ import annotations

import logging
import select
import selectors
import socket
import time
from dataclasses import dataclass, field

from .control_limits import (
    FIRST_READ_BYTES, INBUF_HIGH, INBUF_LOW, MAX_REQUEST_BYTES, OUTBUF_HIGH, PIPELINER_ANSWERS, PIPELINER_SNDBUF,
    QUIET_AFTER_ABORT_S, RECV_BYTES, SEND_STALL_S, UNSENT_TOTAL_MAX, WORKER_LANE_MAX,
)
from .control_wire import Request, encode_reply, error_reply, parse_request
from .errors import BusyError, DaemonError, RequestError

log = logging.getLogger("acr.daemon.control")   # one logger for the whole control socket


@dataclass(eq=False)
class Connection:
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



class ConnectionIO:
    """A part of ``ControlServer`` (daemon/control.py holds the state it uses, set up in its
    ``__init__``): per connection, on the I/O thread."""

    def _read(self, conn: Connection) -> None:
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
        if not conn.in_flight and blank(conn.inbuf):
            conn.deadline = now + self._timeout     # a new request starts its deadline
        conn.inbuf += chunk
        conn.last_active = now
        self._settle(conn)

    def _eof(self, conn: Connection) -> None:
        conn.closing = True
        if conn.in_flight and conn.request is not None and self._on_lost is not None and peer_gone(conn.sock):
            try:
                self._on_lost(conn.request)
            except Exception:   # the handler's problem must not kill the I/O thread
                log.exception("control on_lost handler failed")
        tail = conn.inbuf.rfind(b"\n")
        if not blank(conn.inbuf[tail + 1:]):       # a last line without newline
            conn.inbuf += b"\n"
        self._settle(conn)

    def _settle(self, conn: Connection) -> None:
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

    def _process(self, conn: Connection, limit: int) -> None:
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

    def _queue_reply(self, conn: Connection, reply: dict, *, flush: bool = True) -> None:
        """``flush=False``: the caller sends this turn's replies in one call (``_process``)."""
        data = encode_reply(reply)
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

    def _shed(self, keep: Connection) -> None:
        """All unsent replies over UNSENT_TOTAL_MAX: drop the longest-stalled non-readers."""
        stalled = sorted((c for c in self._conns.values() if c.stalled_since is not None and c is not keep),
                         key=lambda c: c.stalled_since)
        for c in stalled:
            if self._unsent <= UNSENT_TOTAL_MAX:
                break
            self.dropped_unread += 1
            self._drop(c)
        self._note()

    def _flush(self, conn: Connection) -> None:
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

    def _expire(self, conn: Connection, now: float) -> None:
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
            if not conn.closing and self._on_lost is not None and conn.request is not None and peer_gone(conn.sock):
                conn.closing = True
                self._on_lost(conn.request)
            return
        if conn.parked:                          # waited a whole timeout for a slot
            self._drop(conn)
            return
        if b"\n" in conn.inbuf:                  # lines waiting for their lane: not idle
            conn.deadline = now + self._timeout
            return
        if not blank(conn.inbuf) and not conn.outbuf:
            conn.inbuf.clear()
            conn.closing = True
            self._queue_reply(conn, error_reply(RequestError(
                "request incomplete (no newline) before the timeout"), "request"))
            if conn.sock.fileno() >= 0 and conn.outbuf:
                conn.deadline = time.monotonic() + 0.5
                return
        self._drop(conn)



def due(conn: Connection) -> float:
    """When the loop must look at ``conn`` again: its deadline, or the end of its send stall."""
    if conn.stalled_since is not None:
        return min(conn.deadline, conn.stalled_since + SEND_STALL_S)
    return conn.deadline


def blank(buf: bytes | bytearray) -> bool:
    """Nothing but whitespace (a long buffer is never blank: not worth scanning)."""
    return len(buf) < 256 and not buf.strip()


def peer_gone(sock: socket.socket) -> bool:
    """After EOF: True when the peer closed its end completely (POLLHUP), False when it only
    shut down its sending side (SHUT_WR: it still waits for the reply)."""
    p = select.poll()
    p.register(sock.fileno(), select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _, ev in p.poll(0))
