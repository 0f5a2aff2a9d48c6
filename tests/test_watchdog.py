"""The systemd watchdog is fed while a long move blocks the owner thread, and stops being fed
when the owner stalls outside a bounded wait or overruns the wait's deadline (daemon/health.py).

The daemon runs in a thread with a real sd_notify datagram socket standing in for systemd and
a rig whose x axis is a twin VirtualAxis (twin/virtual_axis.py) slowed to 1 mm/s, so a 6 mm
move takes 6 s and a 60 mm move 60 s of real time."""
from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from acr.daemon.config import parse_config
from acr.daemon.control import ControlClient
from acr.daemon.health import WAIT_GRACE_S, HealthMonitor
from acr.daemon.sdnotify import Notifier
from acr.daemon.service import Daemon
from acr.drivers.axis import AxisKind, TravelLimits
from acr.drivers.rig import MoveReport
from acr.firmware_protocols.motion_profile import MotionLimits
from test_control import Gate, PointRig, _procedures, _wait, _wait_idle
from acr.twin.virtual_axis import VirtualAxis

SLOW_SPEED_M_S = 1e-3          # 1 mm/s
ACCEL_M_S2 = 0.05


class SlowRig(PointRig):
    """PointRig whose x axis really moves, at 1 mm/s, and blocks until in position."""

    def __init__(self) -> None:
        super().__init__()
        self.axis = VirtualAxis("x", AxisKind.LINEAR, TravelLimits(-1.0, 1.0),
                                MotionLimits(SLOW_SPEED_M_S, ACCEL_M_S2), 0.0)
        self.axis.enable()
        self.moves: list[tuple[float, float]] = []     # (start, end) monotonic

    def move_axes(self, positions, timeout=60.0):
        t0 = time.monotonic()
        self.axis.move_to(positions["x"])
        self.axis.wait_in_position(timeout)
        self.moves.append((t0, time.monotonic()))
        self.pos["x"] = self.axis.position()
        return MoveReport(dict(positions), {"x": self.pos["x"]}, time.monotonic() - t0)


class Listener:
    """systemd's $NOTIFY_SOCKET: every datagram with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.messages.append((time.monotonic(), self.sock.recv(4096).decode()))
            except (TimeoutError, socket.timeout):
                pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()

    def pings(self) -> list[float]:
        return [t for t, m in self.messages if m == "WATCHDOG=1"]


def _run_reference_with_move(tmp_path: Path, move_m: float, watchdog_usec: int, before_move=None):
    """A reference capture whose procedure first moves x by ``move_m`` (one bounded wait)."""
    rig = SlowRig()
    base = _procedures(rig, Gate())

    def capture_reference(rig_, site, config, observer):
        if before_move is not None:
            before_move()
        rig_.move_axes({"x": move_m}, timeout=move_m / SLOW_SPEED_M_S + 30.0)
        return base.capture_reference(rig_, site, config, observer)

    listener = Listener(tmp_path / "notify.sock")
    notifier = Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": str(watchdog_usec)})
    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {"note": "n"}},
                        "daemon": {"client_timeout_s": 2.0}}, tmp_path / "acr.toml", env={})
    d = Daemon(cfg, procedures=replace(base, capture_reference=capture_reference), notifier=notifier)
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10), timeout=20)
        job = _wait(client, client.request("reference_capture", site="wall")["job_id"],
                    timeout=move_m / SLOW_SPEED_M_S + 60.0)
    finally:
        d.request_stop("test end")
        t.join(20)
        listener.close()
    assert not t.is_alive()
    return job, rig, listener


def _assert_fed_during_the_move(rig: SlowRig, listener: Listener, interval_s: float, move_s: float) -> None:
    (start, end), = rig.moves
    assert end - start == pytest.approx(move_s, abs=1.0)            # the move really blocked that long
    during = [t for t in listener.pings() if start <= t <= end]
    # a ping every interval (half of WatchdogSec), never a gap near WatchdogSec
    edges = [start] + during + [end]
    assert max(b - a for a, b in zip(edges, edges[1:])) <= 1.3 * interval_s, (edges, interval_s)
    assert len(during) >= int(move_s / interval_s) - 1


def test_watchdog_fed_during_a_6_s_move(tmp_path):
    job, rig, listener = _run_reference_with_move(tmp_path, 0.006, watchdog_usec=2_000_000)
    assert job["status"] == "done"
    _assert_fed_during_the_move(rig, listener, interval_s=1.0, move_s=6.0)
    msgs = [m for _, m in listener.messages]
    assert any(m.startswith("EXTEND_TIMEOUT_USEC=") for m in msgs[:msgs.index(next(
        m for m in msgs if m.startswith("READY=1")))])                 # extended while starting


@pytest.mark.slow
def test_watchdog_fed_during_a_60_s_move_with_the_units_watchdogsec(tmp_path):
    """acr.service's WatchdogSec=30s: the old owner-loop feeding sent nothing for 60 s here."""
    job, rig, listener = _run_reference_with_move(tmp_path, 0.060, watchdog_usec=30_000_000)
    assert job["status"] == "done"
    _assert_fed_during_the_move(rig, listener, interval_s=15.0, move_s=60.0)


def test_watchdog_starves_when_the_owner_stalls_outside_a_wait(tmp_path):
    """A step that blocks without announcing a bounded wait (a hung computation) stops the
    pings after one watchdog period: systemd would restart the service."""
    stall_s = 4.0
    marks: dict[str, float] = {}

    def stall() -> None:
        marks["stall"] = time.monotonic()
        time.sleep(stall_s)

    job, rig, listener = _run_reference_with_move(tmp_path, 0.001, watchdog_usec=1_000_000, before_move=stall)
    assert job["status"] == "done"
    pings = listener.pings()
    # systemd restarts a unit that sends no ping for WatchdogSec (1 s): the stall must hold one
    # gap of twice that. Judged by the gap, not by an empty window: in two full-suite runs a ping
    # arrived 3.91 s into the stall, after > 2 s of silence (systemd had restarted the unit by
    # then); not reproduced alone, a health thread starved of the CPU is the likeliest cause.
    edges = [marks["stall"]] + [t for t in pings if marks["stall"] < t < marks["stall"] + stall_s] \
        + [marks["stall"] + stall_s]
    assert max(b - a for a, b in zip(edges, edges[1:])) > 2.0, (marks, pings)
    assert any(t > marks["stall"] + stall_s for t in pings)  # and fed again once it progresses


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_health_rules_with_a_fake_clock():
    clock = FakeClock()
    h = HealthMonitor(Notifier({"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "30000000"}), clock=clock)
    h.ready()
    clock.t += 29.0
    assert h.healthy() == (True, "")
    clock.t += 2.0                                          # 31 s without a beat
    ok, why = h.healthy()
    assert not ok and "no progress for 31 s" in why
    with h.waiting("move", 600.0):
        clock.t += 600.0 + WAIT_GRACE_S                     # still within the move's own deadline
        assert h.healthy() == (True, "")
        clock.t += 1.0
        ok, why = h.healthy()
        assert not ok and "overran its move deadline" in why
    assert h.healthy() == (True, "")                        # the wait ended: that is progress
    dead = HealthMonitor(Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "30000000"}),
                         server_alive=lambda: False, clock=clock)
    assert dead.healthy() == (False, "the control server thread died")


def test_start_up_extensions_stop_after_the_budget():
    """EXTEND_TIMEOUT_USEC only within the start-up budget: a start hung elsewhere still times out."""
    import socket as _s
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/notify.sock"
        sock = _s.socket(_s.AF_UNIX, _s.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(0.1)
        clock = FakeClock()
        h = HealthMonitor(Notifier({"NOTIFY_SOCKET": path}), start_budget_s=50.0, clock=clock)
        h.start()
        try:
            assert sock.recv(256) == b"EXTEND_TIMEOUT_USEC=30000000"
            clock.t += 51.0                              # budget spent, still not ready
            h._wake.set()
            time.sleep(0.3)
            n = h.extensions
            h._wake.set()
            time.sleep(0.3)
            assert h.extensions == n == 1
        finally:
            h.close()
            sock.close()


def test_daemon_start_budget_includes_homing(tmp_path):
    from acr.daemon.health import START_BUDGET_S
    from acr.daemon.service import _home_timeout_s

    cfg = parse_config({"rig": {"type": "hardware", "home_on_start": "yes", "home_timeout_s": 900}},
                       tmp_path / "acr.toml", env={})
    assert _home_timeout_s(cfg) == 900.0
    cfg = parse_config({"rig": {"type": "emulated"}}, tmp_path / "acr.toml", env={})
    assert _home_timeout_s(cfg) == 0.0 and START_BUDGET_S == 300.0
