"""The control socket's I/O loop (a part of ``ControlServer``): one turn accepts first, answers
fresh connections' first requests, reads and writes within a budget, delivers the workers'
replies, answers pipelined lines in turn and expires deadlines; after an ``abort`` the quiet turn."""
from __future__ import annotations

import os
import selectors
import time
from collections import deque

from .control_connection import Connection, due
from .control_limits import (
    IO_BUDGET_S, LINES_PER_TURN, POLL_LISTEN_EVERY, POLL_LISTEN_EVERY_TURNS, QUIET_ACCEPTS, QUIET_TURN_S,
    TURN_BUDGET_S,
)


class IoLoop:
    """A part of ``ControlServer`` (daemon/control.py holds the state it uses, set up in its
    ``__init__``)."""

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
            wait = max(0.0, min((due(c) for c in self._conns.values()), default=now + 60.0) - now)
        events = sel.select(wait)
        if any(key.data == "listen" for key, _ in events):
            self._accept()
            self._serve_fresh()
        end = time.monotonic() + IO_BUDGET_S
        for i, (key, ev) in enumerate(events):
            if key.data == "wake":
                self._drain_wake()
            elif key.data != "listen":
                conn: Connection = key.data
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
        for conn in [c for c in self._conns.values() if due(c) <= now]:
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
        for conn in [c for c in self._conns.values() if due(c) <= now]:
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
