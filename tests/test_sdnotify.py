"""sd_notify over real AF_UNIX datagram sockets (a path in tmp_path and an abstract name)."""
from __future__ import annotations

import os
import socket

import pytest

from acr.daemon.sdnotify import Notifier, NotifyError, watchdog_interval


def _listener(address):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(2.0)
    return s


def test_path_socket_receives_ready_and_status(tmp_path):
    path = str(tmp_path / "notify")
    with _listener(path) as s:
        n = Notifier({"NOTIFY_SOCKET": path})
        assert n.ready("idle, 2 sites") is True
        assert s.recv(4096) == b"READY=1\nSTATUS=idle, 2 sites"
        assert n.status("inspecting north-wall\nline2") is True
        assert s.recv(4096) == b"STATUS=inspecting north-wall line2"
        n.watchdog()
        assert s.recv(4096) == b"WATCHDOG=1"
        n.stopping()
        assert s.recv(4096) == b"STOPPING=1"


def test_abstract_socket(tmp_path):
    name = f"acr-test-{os.getpid()}-{tmp_path.name}"
    with _listener(b"\0" + name.encode()) as s:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        n.notify(READY=1, STATUS="ok")
        assert s.recv(4096) == b"READY=1\nSTATUS=ok"


def test_unset_socket_is_a_noop():
    n = Notifier({})
    assert n.enabled is False
    assert n.ready() is False
    assert n.watchdog() is False


def test_missing_listener_raises_typed_error(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody")})
    with pytest.raises(NotifyError, match="nobody"):
        n.ready()


def test_bad_assignment_name_refused(tmp_path):
    path = str(tmp_path / "n")
    with _listener(path):
        with pytest.raises(NotifyError, match="invalid assignment name"):
            Notifier({"NOTIFY_SOCKET": path}).notify(ready=1)


def test_watchdog_interval_is_half_of_usec(monkeypatch):
    assert Notifier({"WATCHDOG_USEC": "30000000"}).watchdog_interval() == pytest.approx(15.0)
    assert Notifier({}).watchdog_interval() is None
    assert Notifier({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": str(os.getpid())}).watchdog_interval() == 15.0
    # meant for another process: not ours to ping
    assert Notifier({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": "1"}).watchdog_interval() is None
    with pytest.raises(NotifyError, match="WATCHDOG_USEC"):
        Notifier({"WATCHDOG_USEC": "soon"}).watchdog_interval()
    monkeypatch.setenv("WATCHDOG_USEC", "4000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval() == pytest.approx(2.0)
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_interval() is None
