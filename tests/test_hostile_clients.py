"""Hostile local clients against a real daemon (issue 18, cases 1-3): the daemon of the sim
profile (emulated rig, the CI scene of tests/test_daemon_e2e.py, default procedures) on a thread
of this process so that the test can watch the twin's plants, the load from
tests/hostile_load.py in another process, all on a local Unix socket.

1. 300 connections that pipeline `status` and never read: `abort` during a commissioning move is
   answered and every axis comes to standstill; `status` answers; the daemon's RSS stays within
   idle + 100 MiB; the clients that do not read are dropped.
2. A few connections writing pipelined requests as fast as the daemon takes them, never reading:
   RSS within idle + 100 MiB, `status`, `job` and `abort` answered within 1 s, the writers dropped.
3. Connection churn (connect + close as fast as one process can): `acr abort` (its code, retry
   included) gets through within 2 s.

The default run does one trial of each (~1 min in all with the daemon's start); `-m slow` runs
issue 18's targets 10 times each and prints them (docs/SAFETY.md has the figures):

    .venv/bin/python -m pytest -q -s -m slow tests/test_hostile_clients.py
"""
from __future__ import annotations

import argparse
import io
import json
import math
import os
import subprocess
import sys
import threading
import time
from contextlib import contextmanager, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import pytest

from test_control import _wait_idle
from test_daemon_e2e import write_config

from acr.daemon.commands.service import cmd_abort
from acr.daemon.config import load_config
from acr.daemon.control import ControlClient, ReplyError
from acr.daemon.service import Daemon
from acr.twin.scene import load_scene, shipped_scene

LOAD = Path(__file__).with_name("hostile_load.py")
STANDSTILL_MARGIN_S = 0.1      # issue 18 (as issue 13): standstill within the axis' ramp + 100 ms
# The default run's bound: the same, with room for a shared 2-core machine at load 20-30, where
# the trial without any client load already reaches +0.11 s (the target runs: -m slow).
LOADED_STANDSTILL_MARGIN_S = 0.5
TRIALS = 10
RSS_MARGIN_MIB = 100.0         # issue 18: RSS within idle + 100 MiB whatever clients do
ANSWER_S = 1.0                 # issue 13: status and abort answer within 1 s under bad clients
CHURN_ABORT_S = 2.0            # issue 18: under ~10k connects/s `acr abort` succeeds within 2 s
PIPELINERS = 300               # issue 18 case 1: 270 were enough to take every slot
FLOODERS = 8                   # issue 18 case 2: "a few connections"
SCENE = "ci_small"             # tests/test_daemon_e2e.py's CI scene (its [rig] table)
# A move long enough to be aborted at cruise speed on every axis, inside the scene's travel.
MOVE = {"x_mm": 180.0, "y_mm": 140.0, "z_mm": 180.0, "yaw_deg": 25.0, "pitch_deg": 18.0, "roll_deg": 18.0}
HOME = {k: 0.0 for k in MOVE}
FLOOD_S = 8.0                  # on the code before issue 18 the daemon's RSS grew ~10-25 MiB/s meanwhile
ABORT_AFTER_S = 2.0            # into the move: past the acceleration (0.42 s), well before the end (~7 s)


@dataclass
class Sim:
    daemon: Daemon
    socket: Path
    client: ControlClient
    idle_rss_mib: float

    @property
    def plants(self) -> dict:
        stage = self.daemon.rig.inner.stage          # WatchedRig -> EmulatedRig -> the twin's stage
        return {n: stage.plant(n) for n in ramps_s()}


def rss_mib(pid: int = 0) -> float:
    for line in Path(f"/proc/{pid or os.getpid()}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


class RssPeak:
    """This process's (the daemon's) peak RSS, sampled every 20 ms on a thread."""

    def __init__(self) -> None:
        self.peak = rss_mib()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, rss_mib())

    def __enter__(self) -> RssPeak:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """The daemon of the sim profile (CI scene), default procedures, on a thread of this process
    (so the test can watch the twin's plants come to standstill); clients come from outside."""
    wd = tmp_path_factory.mktemp("hostile")
    env = {"STATE_DIRECTORY": str(wd / "state"), "LOGS_DIRECTORY": str(wd / "logs"),
           "RUNTIME_DIRECTORY": str(wd / "run")}
    config = load_config(write_config(wd), env=env)
    d = Daemon(config)
    t = threading.Thread(target=d.run, name="daemon-owner", daemon=True)
    t.start()
    try:
        client = _wait_idle(ControlClient(config.daemon.socket_path, timeout=30), timeout=120)
        client.request("rig_move", targets=HOME)       # warm every path once before the idle figure
        time.sleep(0.5)
        yield Sim(d, config.daemon.socket_path, client, rss_mib())
    finally:
        d.request_stop("test end")
        t.join(30)


@contextmanager
def hostile(mode: str, sock: Path, seconds: float, n: int = 1):
    """Run tests/hostile_load.py MODE in its own process until the block ends; yields a dict
    that holds its counts afterwards."""
    proc = subprocess.Popen([sys.executable, str(LOAD), mode, str(sock), str(seconds), str(n)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    counts: dict = {}
    try:
        line = proc.stderr.readline()                  # "ready" once the load is up
        assert line.strip() == "ready", f"hostile load did not start: {line!r} {proc.stderr.read()}"
        yield counts
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
        if out.strip():
            counts.update(json.loads(out.strip().splitlines()[-1]))


def ramps_s() -> dict[str, float]:
    """Each axis' ramp from cruise speed to standstill (the scene's speed / acceleration)."""
    motion = load_scene(shipped_scene(SCENE)).rig.motion
    return {name: m.speed / m.accel for name, m in motion.items()}


def abort_with_cli_retry(sock: Path) -> tuple[float, dict]:
    """`acr abort --json` as the CLI runs it (its retry included), in this process: (seconds, reply)."""
    args = argparse.Namespace(socket=str(sock), config=None, json=True, timeout=10.0)
    t0 = time.monotonic()
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = cmd_abort(args)
    assert code == 0, buf.getvalue()
    return time.monotonic() - t0, json.loads(buf.getvalue())


class MoveClient:
    """A commissioning move on its own connection; ``reply`` once the daemon answers it."""

    def __init__(self, sock: Path, targets: dict[str, float]) -> None:
        self.client = ControlClient(sock, timeout=60)
        self.reply: dict | None = None
        self.error: BaseException | None = None
        self.answered_at = math.inf
        self._thread = threading.Thread(target=self._run, args=(targets,), daemon=True)
        self._thread.start()

    def _run(self, targets: dict[str, float]) -> None:
        try:
            self.reply = self.client.request("rig_move", targets=targets)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            self.error = exc
        self.answered_at = time.monotonic()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


class Standstill:
    """From ``start()``: when each of the twin's plants stops moving (polled every 5 ms)."""

    def __init__(self, plants: dict) -> None:
        self.plants = plants
        self.stopped: dict[str, float] = {}
        self.t0 = math.inf
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self._thread.start()

    def _run(self) -> None:
        deadline = self.t0 + 10.0
        while len(self.stopped) < len(self.plants) and time.monotonic() < deadline:
            for n, plant in self.plants.items():
                if n not in self.stopped and not plant.is_moving():
                    self.stopped[n] = time.monotonic() - self.t0
            time.sleep(0.005)

    def join(self) -> None:
        self._thread.join(15.0)


def abort_a_move(sim: Sim, load_mode: str | None, n: int = 0) -> dict:
    """One trial: a move of every axis, the load (if any) started during it, `abort` (the CLI's
    code, retry included) at cruise speed; returns the figures: each axis' standstill beyond its
    ramp from the moment the abort was started, the answer time, the peak RSS."""
    sim.client.request("rig_move", targets=HOME)
    ramps = ramps_s()
    move = MoveClient(sim.socket, MOVE)
    t_move = time.monotonic()
    counts: dict = {}
    status_s = None
    dropped = _dropped(sim)
    with RssPeak() as rss, (hostile(load_mode, sim.socket, 60, n) if load_mode else _nothing()) as counts:
        time.sleep(max(0.0, ABORT_AFTER_S - (time.monotonic() - t_move)))
        moving = [name for name, plant in sim.plants.items() if plant.is_moving()]
        assert move.error is None and len(moving) == len(ramps), (move.error, moving)
        watch = Standstill(sim.plants)
        watch.start()
        answer_s, reply = abort_with_cli_retry(sim.socket)
        watch.join()
        move.join(10)
        if load_mode:
            status_s = _timed_status(sim.client)
            _wait_for_drops(sim, dropped)
    assert reply["aborting"] is True, reply
    assert isinstance(move.error, ReplyError) and "abort" in str(move.error).lower(), (move.error, move.reply)
    assert set(watch.stopped) == set(ramps), f"still moving: {set(ramps) - set(watch.stopped)}"
    beyond = {name: watch.stopped[name] - ramps[name] for name in ramps}
    positions = sim.client.request("rig_positions")["positions"]
    assert all(abs(positions[k] - MOVE[k]) > 1.0 for k in MOVE), positions      # really cut short
    out = {"answer_s": round(answer_s, 4), "worst_beyond_ramp_s": round(max(beyond.values()), 4),
           "beyond_ramp_s": {k: round(v, 4) for k, v in beyond.items()}, "status_s": status_s,
           "peak_rss_mib": round(rss.peak, 1), "idle_rss_mib": round(sim.idle_rss_mib, 1), "load": counts,
           "loadavg": Path("/proc/loadavg").read_text().split()[:3]}
    print(f"TRIAL {load_mode or 'no load'}: " + json.dumps(out))
    return out


@contextmanager
def _nothing():
    yield {}


def _wait_for_drops(sim: Sim, before: int, timeout: float = 8.0) -> None:
    """Until the daemon has dropped a client for not reading its replies (SEND_STALL_S after its
    buffers filled), while the load still runs."""
    deadline = time.monotonic() + timeout
    while _dropped(sim) == before and time.monotonic() < deadline:
        time.sleep(0.1)


def _dropped(sim: Sim) -> int:
    """Clients the daemon dropped for not reading (0 on code without the count: issue 18's before)."""
    return getattr(sim.daemon.server, "dropped_unread", 0)


def _timed_status(client: ControlClient) -> float:
    t0 = time.monotonic()
    assert client.request("status")["ok"] is True
    return time.monotonic() - t0


def _check_abort(r: dict, beyond_ramp_s: float) -> None:
    assert r["answer_s"] < ANSWER_S, r
    assert r["worst_beyond_ramp_s"] <= beyond_ramp_s, r
    assert r["peak_rss_mib"] <= r["idle_rss_mib"] + RSS_MARGIN_MIB, r


def test_300_pipelining_clients_do_not_lock_out_abort(sim):
    """Case 1: 300 connections pipelining `status`, never reading (reopened when dropped):
    `abort` is answered and stops the move, `status` answers, memory stays bounded and the
    clients that do not read are dropped. (Before issue 18: "all 256 control connections are
    busy" or "backlog full", and the move ran to its target.)"""
    r = abort_a_move(sim, "pipeline", PIPELINERS)
    _check_abort(r, LOADED_STANDSTILL_MARGIN_S)
    assert r["status_s"] < ANSWER_S, r
    assert r["load"]["closed_by_daemon"] > 0, r


def test_pipelined_floods_keep_memory_bounded(sim):
    """Case 2: a few connections writing pipelined requests as fast as the daemon reads them and
    never reading: RSS within idle + 100 MiB, status and abort answered, the writers dropped.
    (Before issue 18 the daemon buffered all of it: RSS grew by the megabytes they wrote.)"""
    worst = 0.0
    dropped = _dropped(sim)
    with RssPeak() as rss, hostile("flood", sim.socket, 60, FLOODERS) as counts:
        t_end = time.monotonic() + FLOOD_S
        while time.monotonic() < t_end:
            for cmd in ("status", "job", "status", "abort"):
                t0 = time.monotonic()
                try:
                    sim.client.request(cmd, **({"job_id": 1} if cmd == "job" else {}))
                except ReplyError as exc:
                    assert exc.kind == "not_found", exc      # no job 1: answered all the same
                worst = max(worst, time.monotonic() - t0)
                time.sleep(0.25)
        _wait_for_drops(sim, dropped)
    print(f"FLOOD: peak RSS {rss.peak:.0f} MiB (idle {sim.idle_rss_mib:.0f}), worst answer {worst:.3f} s, "
          f"load {json.dumps(counts)}, loadavg {_loadavg()}")
    assert rss.peak <= sim.idle_rss_mib + RSS_MARGIN_MIB, (rss.peak, sim.idle_rss_mib)
    assert worst < ANSWER_S, worst
    assert counts["closed_by_daemon"] > 0, counts


def churn_aborts(sim: Sim, n: int) -> list[dict]:
    """``n`` `acr abort` (the CLI's code) under connection churn; each answered, with its time."""
    out = []
    with hostile("churn", sim.socket, 600) as counts:
        for _ in range(n):
            answer_s, reply = abort_with_cli_retry(sim.socket)
            out.append({"answer_s": round(answer_s, 4), "attempts": reply.get("attempts", 1)})
            time.sleep(0.2)
    print(f"CHURN: {json.dumps(out)}, load {json.dumps(counts)}, loadavg {_loadavg()}")
    return out


def test_connection_churn_does_not_lock_out_abort(sim):
    """Case 3: connect + close as fast as one process can; `acr abort` gets through within 2 s
    each time (it waits for backlog room and retries). (Before issue 18: exit 4, "backlog full",
    at once whenever the churn had filled the 128-entry backlog.)"""
    for r in churn_aborts(sim, 3):
        assert r["answer_s"] < CHURN_ABORT_S, r
    assert sim.client.request("status")["ok"] is True


def _loadavg() -> list[str]:
    return Path("/proc/loadavg").read_text().split()[:3]


# ------------------------------------------------------------------ the targets, 10 trials (slow)
@pytest.mark.slow
def test_targets_abort_under_300_pipelining_clients_10_of_10(sim):
    """Issue 18's target: 300 connections pipelining without reading; `abort` during a move
    stops every axis within its ramp + 100 ms, 10/10, RSS within idle + 100 MiB. The same
    trial without load beside it (what the machine's load alone costs)."""
    base = [abort_a_move(sim, None) for _ in range(TRIALS)]
    hostile_trials = [abort_a_move(sim, "pipeline", PIPELINERS) for _ in range(TRIALS)]
    for name, trials in (("no load", base), ("300 pipelining", hostile_trials)):
        worst = sorted(t["worst_beyond_ramp_s"] for t in trials)
        print(f"TARGET {name}: n = {len(trials)}, beyond the ramp median {worst[len(worst) // 2]:+.3f} s, "
              f"worst {worst[-1]:+.3f} s, within +0.100 s {sum(w <= STANDSTILL_MARGIN_S for w in worst)}/{len(worst)}; "
              f"answer worst {max(t['answer_s'] for t in trials):.3f} s; RSS peak over idle "
              f"{max(t['peak_rss_mib'] - t['idle_rss_mib'] for t in trials):.1f} MiB")
    for r in hostile_trials:
        _check_abort(r, STANDSTILL_MARGIN_S)


@pytest.mark.slow
def test_targets_abort_under_connection_churn_10_of_10(sim):
    """Issue 18's target: under ~10k connects/s `acr abort` succeeds within 2 s, 10/10."""
    trials = churn_aborts(sim, TRIALS)
    print(f"TARGET churn: n = {len(trials)}, worst {max(t['answer_s'] for t in trials):.3f} s, "
          f"within 2 s {sum(t['answer_s'] < CHURN_ABORT_S for t in trials)}/{len(trials)}, "
          f"attempts max {max(t['attempts'] for t in trials)}")
    assert all(t["answer_s"] < CHURN_ABORT_S for t in trials), trials
