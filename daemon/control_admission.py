"""Admission to the control socket (a part of ``ControlServer``, on the I/O thread): accept new
connections, hand out the MAX_CONNECTIONS slots, park what does not fit, close idle or gone
connections to make room, and close connections."""
from __future__ import annotations

import errno
import logging
import select
import selectors
import time

from .control_connection import Connection, blank
from .control_limits import ACCEPT_BATCH, IDLE_EVICT_FRACTION, MAX_PARKED, NOTE_EVERY_S

log = logging.getLogger("acr.daemon.control")


class Admission:
    """A part of ``ControlServer`` (daemon/control.py holds the state it uses, set up in its
    ``__init__``)."""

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
            conn = Connection(sock, now + self._timeout, now, now)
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
                and not c.outbuf and not c.queued and blank(c.inbuf)]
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

    def _drop(self, conn: Connection, *, parked: bool = False) -> None:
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
