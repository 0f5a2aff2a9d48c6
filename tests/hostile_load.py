"""Hostile local clients of the control socket, run as a separate process by
tests/test_hostile_clients.py (so their CPU is not the test's): ``python hostile_load.py MODE
SOCKET SECONDS [N]``. Standard library only; one JSON line of counts on stdout at the end.

Modes (issue 18's cases):
- ``pipeline N``: N connections, each sending ``status`` requests back to back and never reading
  a reply; a connection the daemon closes is opened again at once (case 1).
- ``flood N``: N connections writing pipelined ``sites`` and ``status`` requests as fast as the
  daemon takes them, never reading (case 2: memory that follows what clients send).
- ``churn``: connect and close as fast as one process can (case 3).

Prints ``ready`` on stderr once the load is up (every connection open, or its first second
over), then runs for SECONDS or until SIGTERM.
"""
from __future__ import annotations

import errno
import json
import selectors
import signal
import socket
import sys
import time

STATUS_LINE = b'{"cmd": "status"}\n'
FLOOD_BLOCK = (b'{"cmd": "sites"}\n' + b'{"cmd": "status"}\n' * 15) * 256      # ~72 KiB per write


def _connect(path: str) -> socket.socket | None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.setblocking(False)
    try:
        s.connect(path)
    except OSError:          # backlog full (EAGAIN) or refused: count it, try again later
        s.close()
        return None
    return s


def writers(path: str, seconds: float, n: int, block: bytes, stop: list[bool]) -> dict:
    """n connections that write ``block`` whenever the kernel lets them and never read."""
    counts = {"connections": 0, "reopened": 0, "connect_failures": 0, "bytes_sent": 0, "closed_by_daemon": 0}
    sel = selectors.DefaultSelector()
    open_n = 0
    t0 = time.monotonic()
    end = t0 + seconds
    announced = False
    while not stop[0] and time.monotonic() < end:
        while open_n < n:
            s = _connect(path)
            if s is None:
                counts["connect_failures"] += 1
                break
            sel.register(s, selectors.EVENT_WRITE)
            open_n += 1
            counts["connections"] += 1
            if announced:
                counts["reopened"] += 1
        if not announced and (open_n == n or time.monotonic() - t0 > 1.0):   # all in, or all tried
            print("ready", file=sys.stderr, flush=True)
            announced = True
        for key, _ in sel.select(0.05):
            s = key.fileobj
            try:
                counts["bytes_sent"] += s.send(block)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:              # EPIPE / ECONNRESET: the daemon dropped it
                counts["closed_by_daemon"] += 1
                sel.unregister(s)
                s.close()
                open_n -= 1
    for key in list(sel.get_map().values()):
        key.fileobj.close()
    return counts


def churn(path: str, seconds: float, stop: list[bool]) -> dict:
    counts = {"connects": 0, "backlog_full": 0, "other_failures": 0}
    t0 = time.monotonic()
    end = t0 + seconds
    announced = False
    while not stop[0]:
        now = time.monotonic()
        if now >= end:
            break
        if not announced and now - t0 >= 1.0:
            print("ready", file=sys.stderr, flush=True)
            announced = True
        for _ in range(100):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                s.connect(path)
                counts["connects"] += 1
            except BlockingIOError:
                counts["backlog_full"] += 1
            except OSError as exc:
                counts["other_failures" if exc.errno != errno.EAGAIN else "backlog_full"] += 1
            s.close()
    counts["seconds"] = time.monotonic() - t0
    counts["connects_per_s"] = counts["connects"] / max(counts["seconds"], 1e-9)
    return counts


def main(argv: list[str]) -> int:
    mode, path, seconds = argv[0], argv[1], float(argv[2])
    n = int(argv[3]) if len(argv) > 3 else 1
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    if mode == "pipeline":
        counts = writers(path, seconds, n, STATUS_LINE * 64, stop)
    elif mode == "flood":
        counts = writers(path, seconds, n, FLOOD_BLOCK, stop)
    elif mode == "churn":
        counts = churn(path, seconds, stop)
    else:
        print(f"unknown mode {mode}", file=sys.stderr)
        return 2
    print(json.dumps({"mode": mode, **counts}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
