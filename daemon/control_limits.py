"""The control socket's limits: what one request, one connection and all of them may take, and
the loop's turn budgets (docs/SAFETY.md "The control socket" gives the figures behind them)."""
from __future__ import annotations

from typing import Final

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
# after answering these the loop serves only a few new connections for a while (control_loop.py _quiet_tick)
QUIET_AFTER: Final = frozenset({"abort"})
SOCKET_MODE: Final = 0o660                  # owner + the service's group (SocketGroup/RuntimeDirectory)
SITE_MAX_CHARS: Final = 64
NOTE_MAX_CHARS: Final = 2000
