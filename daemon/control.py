"""The control socket: a Unix stream socket speaking JSON lines, and the client the CLI uses.

Wire format: one JSON object per line, ``{"cmd": "<name>", ...fields, "id": <optional, echoed>}``;
one reply line per request: ``{"ok": true, ...}`` or ``{"ok": false, "error": "<kind>",
"message": "...", "hint": "..."}``. The commands and their fields are declared once in
``REQUESTS``; anything else (bad JSON, a line over ``MAX_REQUEST_BYTES``, an unknown command or
field, a missing field, a wrong type) gets an error reply and never reaches the daemon.

Robustness: at most ``max_clients`` connection threads (one more is answered "busy" and
closed), each with a read/write timeout, so no client can wedge or exhaust the daemon. The
server threads never touch the state machine or the rig: they call ``handler(request)``, which
enqueues to the daemon's owner thread (daemon/service.py) and waits for its reply.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import selectors
import socket
import stat
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from .errors import BusyError, DaemonError, RequestError

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES: Final = 64 * 1024        # a request is a few hundred bytes; anything near this is abuse
MAX_REPLY_BYTES: Final = 64 * 1024 * 1024   # a reply may carry a long history
SOCKET_MODE: Final = 0o660                  # owner + the service's group (SocketGroup/RuntimeDirectory)
SITE_MAX_CHARS: Final = 64
NOTE_MAX_CHARS: Final = 2000


@dataclass(frozen=True)
class FieldSpec:
    type: type
    required: bool = True


# command -> its fields. "id" is allowed on every request and echoed in the reply.
REQUESTS: Final[dict[str, dict[str, FieldSpec]]] = {
    "status": {},
    "inspect": {"site": FieldSpec(str)},
    "reference_capture": {"site": FieldSpec(str), "note": FieldSpec(str, False), "force": FieldSpec(bool, False)},
    "abort": {},
    "sites": {},
    "history": {"site": FieldSpec(str), "limit": FieldSpec(int, False)},
    "clear_fault": {},
    "job": {"job_id": FieldSpec(int)},
    "sim_lighting": {"epoch": FieldSpec(str)},
    "sim_disturb": {"seed": FieldSpec(int)},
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


class UnreachableError(DaemonError):
    """No daemon can be talked to at the socket path (absent, refused, full, no permission, no reply)."""

    default_hint = "`systemctl status acr` (or start it: `acr daemon --config FILE`), or pass --socket PATH"


class NotRunningError(UnreachableError):
    """No daemon answers at the socket path."""

    default_hint = "start it: `acr daemon --config FILE` (or `systemctl start acr`), or pass --socket PATH"


class AccessDeniedError(UnreachableError):
    """The socket exists but this user may not connect to it (not in the daemon's group)."""

    default_hint = "join group acr (`sudo usermod -aG acr $USER`, then log in again)"


class ReplyError(DaemonError):
    """The daemon answered a request with an error; ``kind`` is its machine-readable class."""

    def __init__(self, kind: str, message: str, hint: str = "") -> None:
        self.kind = kind
        super().__init__(message, hint=hint)


def parse_request(line: bytes) -> Request:
    """Validate one request line against REQUESTS; RequestError names what is wrong."""
    if len(line) > MAX_REQUEST_BYTES:
        raise RequestError(f"request of {len(line)} bytes exceeds the {MAX_REQUEST_BYTES} byte limit")
    try:
        data = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RequestError(f"request is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise RequestError(f"request must be a JSON object, got {type(data).__name__}")
    cmd = data.pop("cmd", None)
    req_id = data.pop("id", None)
    if not isinstance(cmd, str):
        raise RequestError("request needs a string field 'cmd'")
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


class ControlServer:
    """Accepts connections on ``path`` and answers each request line with ``handler(request)``.

    ``handler`` returns the reply dict (without "ok") or raises; a DaemonError becomes an error
    reply of kind ``kind_of(exc)``; anything else is logged and answered as "internal".
    """

    def __init__(self, path: Path, handler: Callable[[Request], dict], *, kind_of: Callable[[BaseException], str],
                 max_clients: int = 8, timeout: float = 5.0) -> None:
        self.path = Path(path)
        self._handler = handler
        self._kind_of = kind_of
        self._timeout = timeout
        self._slots = threading.BoundedSemaphore(max_clients)
        self._sock: socket.socket | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._closed = threading.Event()
        self._clients: set[threading.Thread] = set()
        self._clients_lock = threading.Lock()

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
        sock.listen(16)
        sock.setblocking(False)
        self._sock = sock
        self._wake_r, self._wake_w = os.pipe2(os.O_CLOEXEC | os.O_NONBLOCK)
        self._thread = threading.Thread(target=self._accept_loop, name="control-accept", daemon=True)
        self._thread.start()
        log.info("control socket listening at %s", self.path)

    def alive(self) -> bool:
        """True while the accept thread runs (the watchdog is fed only then)."""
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
        """Idempotent: stop accepting, remove the socket file, let running clients finish briefly."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=2.0)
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
        with self._clients_lock:
            clients = list(self._clients)
        for t in clients:
            t.join(timeout=self._timeout)

    # -- accept and serve ---------------------------------------------------------------------
    def _accept_loop(self) -> None:
        assert self._sock is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._sock, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while not self._closed.is_set():
                for key, _ in sel.select():
                    if key.fileobj == self._wake_r:
                        return
                    try:
                        conn, _ = self._sock.accept()
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError as exc:
                        if exc.errno in (errno.EMFILE, errno.ENFILE):   # out of fds: do not spin
                            log.error("control accept: %s", exc)
                            self._closed.wait(0.5)
                            continue
                        raise
                    self._dispatch(conn)

    def _dispatch(self, conn: socket.socket) -> None:
        conn.setblocking(True)
        conn.settimeout(self._timeout)
        if not self._slots.acquire(blocking=False):
            self._send(conn, error_reply(BusyError("too many control connections", hint="retry shortly"), "busy"))
            conn.close()
            return
        t = threading.Thread(target=self._serve, args=(conn,), name="control-client", daemon=True)
        with self._clients_lock:
            self._clients.add(t)
        t.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            with conn:
                buf = b""
                while not self._closed.is_set():
                    nl = buf.find(b"\n")
                    if nl < 0:
                        if len(buf) > MAX_REQUEST_BYTES:
                            self._send(conn, error_reply(RequestError(
                                f"request exceeds the {MAX_REQUEST_BYTES} byte limit"), "request"))
                            return            # the rest of an oversized line is not worth reading
                        try:
                            chunk = conn.recv(65536)
                        except (TimeoutError, socket.timeout):
                            if buf.strip():
                                self._send(conn, error_reply(RequestError(
                                    "request incomplete (no newline) before the timeout"), "request"))
                            return
                        if not chunk:
                            if buf.strip():   # a last line without newline still gets an answer
                                self._send(conn, self._answer(buf))
                            return
                        buf += chunk
                        continue
                    line, buf = buf[:nl], buf[nl + 1:]
                    if line.strip():
                        if not self._send(conn, self._answer(line)):
                            return
        except OSError as exc:   # client went away mid-reply: its problem, not ours
            log.debug("control client: %s", exc)
        finally:
            self._slots.release()
            with self._clients_lock:
                self._clients.discard(threading.current_thread())

    def _answer(self, line: bytes) -> dict:
        req_id = None
        try:
            req = parse_request(line)
            req_id = req.id
            reply = {"ok": True, **self._handler(req)}
        except DaemonError as exc:
            reply = error_reply(exc, self._kind_of(exc))
        except Exception as exc:   # a handler bug must not kill the connection thread silently
            log.exception("control handler failed")
            reply = error_reply(exc, "internal")
        if req_id is not None:
            reply["id"] = req_id
        return reply

    @staticmethod
    def _send(conn: socket.socket, reply: dict) -> bool:
        try:
            conn.sendall(json.dumps(reply, allow_nan=False, default=str).encode() + b"\n")
            return True
        except ValueError:      # NaN somewhere: say so rather than emit invalid JSON
            conn.sendall(json.dumps({"ok": False, "error": "internal", "message": "reply not JSON-serialisable"}).encode() + b"\n")
            return True
        except OSError:
            return False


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
