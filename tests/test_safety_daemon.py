"""The daemon under hostile conditions (issue 13): abort and shutdown during a move on the
emulated rig, 100 slow and idle clients, strict JSON, a second instance, a failed start after a
crash, a damaged crash record, a full disk (a small tmpfs), signals, and clear-fault re-arming
the drives after an injected fault. The in-test daemon and rig come from test_control.py."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from test_control import Gate, PointRig, _procedures, _wait, _wait_idle, daemon_env  # noqa: F401 (fixture)

from acr.daemon.config import parse_config
from acr.daemon.control import ControlClient, ReplyError
from acr.daemon.errors import DiskError, InstanceLockedError
from acr.daemon.persist import STATE_FILE, Activity, InstanceLock, PersistedState, atomic_write_json
from acr.daemon.procedures import Procedures
from acr.daemon.records import InspectionResult, Outcome
from acr.daemon.service import Daemon
from acr.daemon.store import ReferenceStore
from acr.drivers.errors import DriverError, MotionAborted
from acr.firmware_protocols.motion_profile import stopping_time

REPO = Path(__file__).resolve().parent.parent
STANDSTILL_MARGIN_S = 0.1      # issue 13: standstill within the deceleration time + 100 ms
ANSWER_S = 1.0                 # issue 13: status and abort answer within 1 s with 100 bad clients
SIGTERM_EXIT_S = 5.0           # "exits cleanly on SIGTERM within a few seconds" (issue 13, full logs folder)


def _config(tmp_path: Path, extra: dict | None = None, state_dir: Path | None = None):
    daemon = {"client_timeout_s": 2.0, **(extra or {})}
    if state_dir is not None:
        daemon["state_dir"] = str(state_dir)
    # the free-space guard is off: these tests fill a 1 MiB tmpfs during a job on purpose
    return parse_config({"rig": {"type": "test"}, "sites": {"wall": {"note": "n"}}, "daemon": daemon,
                         "recording": {"min_free_mb": 0}}, tmp_path / "acr.toml", env={})


def _run(d: Daemon) -> threading.Thread:
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    return t


# ----------------------------------------------------------------------------- motion
def _moving_procedures(rig, targets: dict[str, float], moved: threading.Event) -> Procedures:
    """An 'inspection' that is one long move of every axis (no rendering): abort it mid-way."""

    def capture_reference(rig_, site, config, observer):
        raise AssertionError("not used")

    def run_inspection(rig_, ref, config, observer, hand_eye=None):
        started = time.time()
        moved.set()
        rig_.move_axes(targets, timeout=60.0)
        return InspectionResult(ref.site, "test", Outcome.CONVERGED, "moved", 0, 0.0, (), rig_.axis_positions(),
                                None, 0, 0, time.time() - started, started)

    return Procedures(open_store=ReferenceStore, build_rig=lambda cfg: rig, make_recorder=lambda c, s, k: None,
                      capture_reference=capture_reference, run_inspection=run_inspection)


@pytest.fixture(scope="module")
def emulated_rig():
    from acr.daemon.emulated_rig import EmulatedRig

    r = EmulatedRig(seed=7)
    yield r
    r.shutdown()


def _standstill_seconds(rig, t0: float, bound_s: float) -> dict[str, float]:
    stopped: dict[str, float] = {}
    deadline = t0 + bound_s + 2.0
    while len(stopped) < len(rig.axes) and time.monotonic() < deadline:
        for n in rig.axes:
            if n not in stopped and not rig.stage.plant(n).is_moving():
                stopped[n] = time.monotonic() - t0
        time.sleep(0.005)
    return stopped


def _seed_reference(state_dir: Path, rig) -> None:
    from test_control import _features
    from acr.daemon.records import ReferenceData
    import numpy as np

    img = np.full((48, 64), 100, np.uint8)
    ReferenceStore(state_dir / "store").save_reference(ReferenceData(
        "wall", img, img, np.array([0.0, 0.04, 0.0]), PointRig().intrinsics,
        {n: 0.0 for n in rig.axes}, _features(20, 1), _features(20, 2)))


def test_interrupt_during_a_move_stops_every_axis_within_the_ramp(emulated_rig):
    rig = emulated_rig
    rig.clear_interrupt()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    targets = {n: (0.08 if rig.axes[n].kind.value == "linear" else math.radians(15)) for n in rig.axes}
    errors: list[BaseException] = []

    def move() -> None:
        try:
            rig.move_axes(targets, timeout=30.0)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)

    t = threading.Thread(target=move)
    t.start()
    time.sleep(0.8)                                       # every axis at cruise speed
    assert all(rig.stage.plant(n).is_moving() for n in rig.axes)
    ramps = {n: stopping_time(rig.stage.plant(n).limits) for n in rig.axes}
    t_int = time.monotonic()
    rig.interrupt("test abort")
    stopped = _standstill_seconds(rig, t_int, max(ramps.values()))
    t.join(10.0)
    assert not t.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], MotionAborted), errors
    assert "test abort" in str(errors[0])
    assert set(stopped) == set(rig.axes), f"still moving: {set(rig.axes) - set(stopped)}"
    for n, s in stopped.items():
        assert s <= ramps[n] + STANDSTILL_MARGIN_S, (n, s, ramps[n])
    # short of the targets: the moves were really cut, not run to the end
    positions = rig.stage.positions()
    assert all(abs(positions[n] - targets[n]) > 1e-3 for n in rig.axes)
    # a later move is refused until the interrupt is cleared, then works
    with pytest.raises(MotionAborted):
        rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    rig.clear_interrupt()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    assert all(abs(v) < 1e-4 for v in rig.axis_positions().values())


@pytest.mark.parametrize("how", ["abort", "sigterm"])
def test_abort_and_shutdown_during_a_move_stop_every_axis_within_the_ramp(tmp_path, emulated_rig, how):
    """`acr abort` over the socket, or SIGTERM (its handler calls request_stop), during a move of
    all six axes: every axis is at standstill within its deceleration time + 100 ms."""
    rig = emulated_rig
    rig.clear_interrupt()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    targets = {n: (0.08 if rig.axes[n].kind.value == "linear" else 0.3) for n in rig.axes}
    moved = threading.Event()
    cfg = _config(tmp_path)
    _seed_reference(cfg.daemon.state_dir, rig)
    procedures = replace(_moving_procedures(rig, targets, moved), build_rig=lambda c: _NoShutdown(rig))
    d = Daemon(cfg, procedures=procedures)
    t = _run(d)
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
    job_id = client.request("inspect", site="wall")["job_id"]
    assert moved.wait(10)
    time.sleep(0.8)                                # every axis at cruise speed
    assert all(rig.stage.plant(n).is_moving() for n in rig.axes)
    ramps = {n: stopping_time(rig.stage.plant(n).limits) for n in rig.axes}
    t0 = time.monotonic()
    if how == "abort":
        reply = client.request("abort")
        assert reply["aborting"] is True
        assert time.monotonic() - t0 < ANSWER_S
    else:
        d.request_stop("SIGTERM")
    stopped = _standstill_seconds(rig, t0, max(ramps.values()))
    assert set(stopped) == set(rig.axes), f"still moving: {set(rig.axes) - set(stopped)}"
    late = {n: round(s - ramps[n], 3) for n, s in stopped.items() if s > ramps[n] + STANDSTILL_MARGIN_S}
    print(f"STANDSTILL {how}: beyond the ramp (s) " + ", ".join(f"{n} {s - ramps[n]:+.3f}" for n, s in stopped.items()))
    assert not late, f"seconds beyond the ramp: {late}"
    positions = rig.stage.positions()
    assert all(abs(positions[n] - targets[n]) > 1e-3 for n in rig.axes)   # really cut short
    if how == "abort":
        job = _wait(client, job_id)
        # (the real procedure turns MotionAborted into an ABORTED result; this one lets it through)
        assert job["status"] == "failed" and job["error_kind"] == "aborted", job
        assert client.request("status")["state"] == "idle"
        d.request_stop("test end")
    t.join(15)
    assert not t.is_alive()
    results = ReferenceStore(cfg.daemon.state_dir / "store").results("wall")
    assert [r.outcome for r in results] == ["aborted"]


def test_lost_connection_during_a_commissioning_move_stops_the_rig(tmp_path, emulated_rig):
    """Dead man: the client of `acr rig move` closes its connection mid-move: every axis is at
    standstill within its ramp + 100 ms, short of its target, the daemon stays idle and moves
    again. A half-closed client (SHUT_WR: still reading) gets its move and the answer; a job
    whose client leaves at once runs to its end (unattended inspections need no client)."""
    rig = emulated_rig
    rig.clear_interrupt()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    linear = {n: rig.axes[n].kind.value == "linear" for n in rig.axes}
    targets = {f"{n}_mm" if linear[n] else f"{n}_deg": (80.0 if linear[n] else 15.0) for n in rig.axes}
    moved = threading.Event()
    cfg = _config(tmp_path)
    _seed_reference(cfg.daemon.state_dir, rig)
    procedures = replace(_moving_procedures(rig, {n: 0.01 for n in rig.axes}, moved),
                         build_rig=lambda c: _NoShutdown(rig))
    d = Daemon(cfg, procedures=procedures)
    t = _run(d)
    try:
        client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=30))
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(cfg.daemon.socket_path))
        s.sendall(json.dumps({"cmd": "rig_move", "targets": targets}).encode() + b"\n")
        deadline = time.monotonic() + 10
        while not all(rig.stage.plant(n).is_moving() for n in rig.axes):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.8)                                        # every axis at cruise speed
        ramps = {n: stopping_time(rig.stage.plant(n).limits) for n in rig.axes}
        t0 = time.monotonic()
        s.close()
        stopped = _standstill_seconds(rig, t0, max(ramps.values()))
        assert set(stopped) == set(rig.axes), f"still moving: {set(rig.axes) - set(stopped)}"
        print("DEAD MAN: beyond the ramp (s) " + ", ".join(f"{n} {v - ramps[n]:+.3f}" for n, v in stopped.items()))
        assert all(v <= ramps[n] + STANDSTILL_MARGIN_S for n, v in stopped.items()), stopped
        positions = rig.stage.positions()
        assert all(abs(positions[n]) < 0.07 for n in ("x", "y", "z"))          # cut short of 80 mm
        _wait_idle(client)                                     # not in fault: the rig is fine
        # a half-closed client still waits for its answer: its move runs to the target
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(cfg.daemon.socket_path))
        s.sendall(json.dumps({"cmd": "rig_move", "targets": {k: 0.0 for k in targets}}).encode() + b"\n")
        s.shutdown(socket.SHUT_WR)
        s.settimeout(30)
        reply = json.loads(s.makefile("rb").readline())
        s.close()
        assert reply["ok"] is True, reply
        assert all(abs(v) < 1e-4 for v in rig.axis_positions().values())
        # a job's client leaving does not stop the job
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(cfg.daemon.socket_path))
        s.sendall(json.dumps({"cmd": "inspect", "site": "wall"}).encode() + b"\n")
        s.close()
        assert moved.wait(10)
        job = _wait(client, 1, timeout=30)
        assert job["status"] == "done" and job["result"]["outcome"] == "converged", job
    finally:
        d.request_stop("test end")
        t.join(15)
    assert not t.is_alive()


class _NoShutdown:
    """The module's emulated rig, handed to one daemon without letting it shut the rig down."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def shutdown(self) -> None:
        self.inner.stop()

    def __getattr__(self, name):
        return getattr(self.inner, name)


# ----------------------------------------------------------------------------- socket
def test_100_slow_and_idle_clients_do_not_starve_status_or_abort(daemon_env):
    d, client, rig, gate = daemon_env({"client_timeout_s": 5.0})
    idle = []
    for _ in range(50):
        s = socket.socket(socket.AF_UNIX)
        s.connect(str(d.config.daemon.socket_path))
        idle.append(s)
    slow = []
    for _ in range(50):
        s = socket.socket(socket.AF_UNIX)
        s.connect(str(d.config.daemon.socket_path))
        s.sendall(b'{"cmd": "st')               # and then one byte now and then
        slow.append(s)
    stop = threading.Event()

    def trickle():
        while not stop.wait(0.3):
            for s in slow:
                try:
                    s.sendall(b" ")
                except OSError:
                    pass

    tr = threading.Thread(target=trickle, daemon=True)
    tr.start()
    try:
        worst = 0.0
        for _ in range(5):
            for cmd in ("status", "abort"):
                t0 = time.monotonic()
                assert client.request(cmd)["ok"] is True
                worst = max(worst, time.monotonic() - t0)
        print(f"SLOW CLIENTS: worst status/abort answer {worst * 1e3:.0f} ms with 100 slow/idle clients")
        assert worst < ANSWER_S, worst
        # the CLI too (a new process: its start-up is not the daemon's answer time)
        out = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "status", "--json", "--socket",
                              str(d.config.daemon.socket_path)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and json.loads(out.stdout)["state"] == "idle", out.stderr
        # the slow ones are cut at their request deadline (5 s from the first byte), not served forever
        time.sleep(5.5)
        answers = []
        for s in slow[:5]:
            s.settimeout(2.0)
            try:
                answers.append(s.recv(4096))
            except OSError:
                answers.append(b"")
        assert all(b"incomplete" in a or a == b"" for a in answers), answers
    finally:
        stop.set()
        for s in idle + slow:
            s.close()


STRICT = [
    (b'{"cmd": "status", "cmd": "abort"}\n', "twice"),
    (b'{"cmd": "status", "id": ' + b"[" * 50 + b"]" * 50 + b"}\n", "nested deeper"),
    (b'{"cmd": "job", "job_id": ' + b"9" * 5000 + b"}\n", "character limit"),
    (b'{"cmd": "sim_disturb", "seed": -1}\n', "outside"),
    (b'{"cmd": "job", "job_id": 0}\n', "outside"),
    (b'{"cmd": "history", "site": "wall", "limit": NaN}\n', "not JSON"),
    (b'{"cmd": "history", "site": "wall", "limit": 1e400}\n', "out of range"),
    (b'{"cmd": "status", "id": {"a": 1}}\n', "'id'"),
]


@pytest.mark.parametrize("payload, words", STRICT)
def test_strict_json_refuses_what_json_loads_accepts(daemon_env, payload, words):
    d, client, rig, gate = daemon_env()
    reply = client.raw(payload)
    assert reply["ok"] is False and reply["error"] == "request", reply
    assert words in reply["message"]
    assert client.request("status")["state"] == "idle"


# ----------------------------------------------------------------------------- one instance
def test_second_instance_stops_at_the_lock_before_touching_anything(tmp_path, daemon_env):
    d, client, rig, gate = daemon_env()
    state = d.config.daemon.state_dir / STATE_FILE
    before = state.read_bytes()
    built = []
    procs = _procedures(PointRig(), Gate())
    second = Daemon(d.config, procedures=replace(procs, build_rig=lambda cfg: built.append(1) or PointRig()))
    t0 = time.monotonic()
    with pytest.raises(InstanceLockedError, match=f"pid {os.getpid()}"):
        second.run()
    assert time.monotonic() - t0 < 1.0
    assert built == []                                    # no rig (no bus) was opened
    assert state.read_bytes() == before                   # nothing written
    assert client.request("status")["state"] == "idle"   # the first one still serves its socket


def test_lock_is_released_by_the_kernel_when_the_holder_dies(tmp_path):
    code = ("import sys, time; sys.path.insert(0, %r); from daemon.persist import InstanceLock; "
            "InstanceLock.acquire(%r); print('locked', flush=True); time.sleep(60)") % (str(REPO), str(tmp_path))
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(InstanceLockedError, match=f"pid {p.pid}"):
            InstanceLock.acquire(tmp_path)
    finally:
        p.kill()
        p.wait()
    InstanceLock.acquire(tmp_path).release()              # kill -9 left the file; the lock is gone


# ----------------------------------------------------------------------------- crash record
def _interrupted(state_dir: Path, **fields) -> None:
    state_dir.mkdir(parents=True, exist_ok=True)
    act = Activity(activity="inspecting", site="wall", job_id=7, started=time.time() - 5, pid=4242, iteration=2)
    doc = {**act.to_json(), **fields}
    atomic_write_json(state_dir / STATE_FILE, doc)


def test_failed_start_keeps_the_crash_record(tmp_path):
    cfg = _config(tmp_path)
    rig = PointRig()
    gate = Gate()
    _interrupted(cfg.daemon.state_dir)

    def broken(cfg_):
        raise DriverError("bus down", device="can0")

    procs = _procedures(rig, gate)
    bad = Daemon(cfg, procedures=replace(procs, build_rig=broken))
    t = _run(bad)                        # it stays up in fault (issue 19) and keeps the record
    client = ControlClient(cfg.daemon.socket_path, timeout=10)
    deadline = time.monotonic() + 10
    while True:
        try:
            if client.request("status")["state"] == "fault":
                break
        except Exception:
            pass
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert "bus down" in client.request("status")["fault"]["error"]
    bad.request_stop("test end")
    t.join(10)
    assert PersistedState(cfg.daemon.state_dir).load().activity == "inspecting"   # kept
    good = Daemon(cfg, procedures=procs)
    t = _run(good)
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
    st = client.request("status")
    assert st["recovered"]["interrupted"] == "inspecting" and st["recovered"]["job_id"] == 7
    results = client.request("history", site="wall")["results"]
    assert [r["outcome"] for r in results] == ["aborted"] and results[0]["iterations"] == 2
    good.request_stop("test end")
    t.join(10)


@pytest.mark.parametrize("damage, kept", [
    ({"job_id": 1e400}, {"iteration": 2, "site": "wall"}),
    ({"iteration": "two"}, {"job_id": 7, "site": "wall"}),
    ({"axis_positions": {"x": "nan?"}}, {"job_id": 7, "iteration": 2}),
    ({"started": None, "pid": -3}, {"job_id": 7, "iteration": 2}),
])
def test_one_bad_field_does_not_discard_the_crash_record(tmp_path, damage, kept):
    state_dir = tmp_path / "state"
    _interrupted(state_dir)
    path = state_dir / STATE_FILE
    doc = json.loads(path.read_text())
    doc.update(damage)
    path.write_text(json.dumps(doc).replace("Infinity", "1e400"))
    act = PersistedState(state_dir).load()
    assert act is not None and act.activity == "inspecting"
    for k, v in kept.items():
        assert getattr(act, k) == v


def test_a_killed_state_write_leaves_no_temp_file_after_the_next_start(tmp_path):
    """kill -9 between a state file's temp write and its rename (found by the kill -9 matrix):
    the next start removes the dead daemon's temp files and keeps its own."""
    ps = PersistedState(tmp_path)
    dead = [tmp_path / f".{STATE_FILE}.999999.tmp", tmp_path / ".daemon-progress.json.999999.tmp"]
    for p in dead:
        p.write_text("{")
    own = tmp_path / f".{STATE_FILE}.{os.getpid()}.tmp"
    own.write_text("{")
    assert sorted(ps.remove_stale_temps()) == sorted(dead)
    assert not any(p.exists() for p in dead) and own.exists()


def test_state_file_that_is_a_directory_is_set_aside(tmp_path):
    state_dir = tmp_path / "state"
    (state_dir / STATE_FILE).mkdir(parents=True)
    ps = PersistedState(state_dir)
    assert ps.load() is None
    assert (state_dir / (STATE_FILE + ".corrupt")).is_dir()
    ps.clear()
    assert ps.load().activity == "idle"


# ----------------------------------------------------------------------------- disks that fill
@pytest.fixture
def small_tmpfs(tmp_path):
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(mnt: Path) -> Path:
    filler = mnt / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError:
        pass
    finally:
        os.close(fd)
    return filler


def test_atomic_write_on_a_full_disk_names_the_file_and_leaves_nothing(small_tmpfs):
    filler = _fill(small_tmpfs)
    with pytest.raises(DiskError, match="ENOSPC") as exc:
        atomic_write_json(small_tmpfs / STATE_FILE, {"pad": "x" * 100_000})
    assert exc.value.path == str(small_tmpfs / STATE_FILE)
    assert sorted(p.name for p in small_tmpfs.iterdir()) == ["filler"]       # no .tmp left
    filler.unlink()
    atomic_write_json(small_tmpfs / STATE_FILE, {"ok": 1})
    assert json.loads((small_tmpfs / STATE_FILE).read_text()) == {"ok": 1}


def test_full_state_disk_fails_the_job_by_name_and_the_daemon_keeps_answering(tmp_path, small_tmpfs):
    cfg = _config(tmp_path, state_dir=small_tmpfs / "state")
    rig, gate = PointRig(), Gate()
    d = Daemon(cfg, procedures=_procedures(rig, gate))
    t = _run(d)
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
    ref = _wait(client, client.request("reference_capture", site="wall")["job_id"])
    assert ref["status"] == "done"
    filler = _fill(small_tmpfs)
    job = client.request("reference_capture", site="wall", force=True)
    job = _wait(client, job["job_id"])
    assert job["status"] == "failed" and job["error_kind"] == "disk", job
    assert "ENOSPC" in job["error"] and str(small_tmpfs) in job["error"]
    st = client.request("status")
    assert st["state"] == "idle"                                  # refused work, kept answering
    assert client.request("history", site="wall")["references"][0]["id"] == ref["reference_id"]
    filler.unlink()                                               # space is back
    again = _wait(client, client.request("reference_capture", site="wall", force=True)["job_id"])
    assert again["status"] == "done"
    d.request_stop("test end")
    t.join(10)
    assert not t.is_alive()
    assert not list((small_tmpfs / "state").rglob("*.tmp")) and not list((small_tmpfs / "state").rglob(".tmp-*"))
    # the next start succeeds
    d2 = Daemon(cfg, procedures=_procedures(rig, gate))
    t2 = _run(d2)
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
    assert len(client.request("history", site="wall")["references"]) == 2
    d2.request_stop("test end")
    t2.join(10)


# ----------------------------------------------------------------------------- signals
_SIGNAL_DAEMON = """
import sys, threading
sys.path.insert(0, {tests!r}); sys.path.insert(0, {repo!r})
from pathlib import Path
from test_control import Gate, PointRig, _procedures
from acr.daemon.config import parse_config
from acr.daemon.service import Daemon
cfg = parse_config({{"rig": {{"type": "test"}}, "sites": {{"wall": {{}}}}, "daemon": {{}}}}, Path({cfg!r}), env={{}})
sys.exit(Daemon(cfg, procedures=_procedures(PointRig(), Gate())).run())
"""


def test_sighup_and_sigusr1_are_ignored_sigquit_stops_cleanly(tmp_path):
    code = _SIGNAL_DAEMON.format(tests=str(REPO / "tests"), repo=str(REPO), cfg=str(tmp_path / "acr.toml"))
    p = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    try:
        client = _wait_idle(ControlClient(tmp_path / "run" / "control.sock", timeout=10), timeout=60)
        for sig in (signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2):
            p.send_signal(sig)
            time.sleep(0.2)
            assert p.poll() is None, f"{sig.name} ended the daemon"
            assert client.request("status")["state"] == "idle"
        p.send_signal(signal.SIGQUIT)
        assert p.wait(timeout=20) == 0
        err = p.stderr.read()
        assert "SIGHUP ignored" in err
        assert not (tmp_path / "run" / "control.sock").exists()
        assert json.loads((tmp_path / "state" / STATE_FILE).read_text())["activity"] == "idle"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# ----------------------------------------------------------------------------- re-arm
def test_clear_fault_rearms_the_drives(tmp_path, emulated_rig):
    """A fault injected during a move: FAULT; with the cause removed, clear-fault resets and
    re-enables the drive and the next move runs (no restart); with the cause still there it
    refuses, naming the axis."""
    rig = emulated_rig
    rig.clear_interrupt()
    rig.enable_all()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    moved = threading.Event()
    cfg = _config(tmp_path)
    _seed_reference(cfg.daemon.state_dir, rig)
    targets = {"x": 0.02}
    procs = _moving_procedures(rig, targets, moved)
    d = Daemon(cfg, procedures=replace(procs, build_rig=lambda c: _NoShutdown(rig)))
    t = _run(d)
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
    try:
        job_id = client.request("inspect", site="wall")["job_id"]
        assert moved.wait(10)
        time.sleep(0.3)
        t0 = time.monotonic()
        rig.emulators["x"].inject_off_bus()
        job = _wait(client, job_id)
        assert time.monotonic() - t0 < 1.5
        assert client.request("status")["state"] == "fault"
        with pytest.raises(ReplyError, match="axis x"):
            client.request("clear_fault")                  # still off the bus: refused, named
        assert client.request("status")["state"] == "fault"
        rig.emulators["x"].clear_injections()
        reply = client.request("clear_fault")
        assert reply["rearmed"] is True
        assert client.request("status")["state"] == "idle"
        moved.clear()
        job = _wait(client, client.request("inspect", site="wall")["job_id"], timeout=30)
        assert job["status"] == "done" and job["result"]["outcome"] == "converged", job
        assert abs(rig.axis_positions()["x"] - 0.02) < 1e-5
    finally:
        d.request_stop("test end")
        t.join(15)


# ----------------------------------------------------------------------------- child processes
def test_bounded_subprocess_kills_its_whole_group_on_timeout():
    from acr.daemon.recorder import run_bounded

    t0 = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired):
        run_bounded(["sh", "-c", "sleep 31.7 & sleep 31.7 & wait"], 0.5)
    assert time.monotonic() - t0 < 5.0
    out = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert "sleep 31.7" not in out                               # no orphaned grandchild


def test_a_directory_named_rrd_does_not_hang_start_up(tmp_path):
    from acr.daemon.recorder import finish_interrupted_recordings

    (tmp_path / "x.rrd").mkdir()
    (tmp_path / ".tmp-y.partial").mkdir()
    t0 = time.monotonic()
    assert finish_interrupted_recordings(tmp_path) == []
    assert time.monotonic() - t0 < 2.0
    assert (tmp_path / "x.rrd").is_dir()                       # left alone, not deleted


# ----------------------------------------------------------------------------- the fault matrix
CIA402_SWITCHES = {
    "off_bus": lambda e: e.inject_off_bus(), "fault": lambda e: e.inject_fault(),
    "stall": lambda e: e.inject_stall(), "nmt_preop": lambda e: e.inject_nmt(0x80),
    "nmt_reset": lambda e: e.inject_nmt(0x82), "pdo_silence": lambda e: e.inject_pdo_silence(),
    "late": lambda e: e.inject_late(), "garbage": lambda e: e.inject_garbage(),
}
MODBUS_SWITCHES = {
    "silent": lambda e: e.inject_silent(), "fault": lambda e: e.inject_fault(), "stall": lambda e: e.inject_stall(),
    "late": lambda e: e.inject_late(), "garbage": lambda e: e.inject_garbage(),
}
FAULT_STOP_S = 1.0            # issue 13: every emulator fault stopped (and named) within 1 s
MATRIX = [("x", "cia402", s, w) for s in CIA402_SWITCHES for w in ("motion", "rest")] + \
         [("yaw", "modbus", s, w) for s in MODBUS_SWITCHES for w in ("motion", "rest")]


@pytest.fixture(scope="module")
def matrix_daemon(tmp_path_factory, emulated_rig):
    rig = emulated_rig
    rig.clear_interrupt()
    rig.enable_all()
    tmp = tmp_path_factory.mktemp("matrix")
    cfg = _config(tmp)
    _seed_reference(cfg.daemon.state_dir, rig)
    targets: dict[str, float] = {}
    moved = threading.Event()
    procs = replace(_moving_procedures(rig, targets, moved), build_rig=lambda c: _NoShutdown(rig))
    d = Daemon(cfg, procedures=procs)
    t = _run(d)
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
    yield d, client, rig, targets, moved
    d.request_stop("test end")
    t.join(15)


@pytest.mark.slow
@pytest.mark.parametrize("axis, protocol, switch, when", MATRIX)
def test_fault_matrix(matrix_daemon, axis, protocol, switch, when):
    """Every emulator fault switch on a CiA 402 (x) and a Modbus (yaw) axis, during a move and
    at rest: the faulty move ends within FAULT_STOP_S with the axis named and every axis at
    standstill; then the cause is removed, `clear-fault` re-arms (when in fault) and the next
    motion job succeeds without a restart. 'late' answers are slow, not faults: the move may
    finish; the daemon must just stay usable."""
    d, client, rig, targets, moved = matrix_daemon
    for e in rig.emulators.values():             # whatever an earlier case left behind
        e.clear_injections()
    if client.request("status")["state"] == "fault":
        client.request("clear_fault")
    emu = rig.emulators[axis]
    inject = (CIA402_SWITCHES if protocol == "cia402" else MODBUS_SWITCHES)[switch]
    targets.clear()
    targets.update({axis: 0.0})
    job = _wait(client, client.request("inspect", site="wall")["job_id"], timeout=30)   # at the start
    far = 0.08 if protocol == "cia402" else math.radians(15)
    targets.clear()
    targets.update({axis: far if abs(rig.axis_positions()[axis]) < far / 2 else 0.0})
    moved.clear()
    if when == "rest":
        inject(emu)
        time.sleep(0.3)
        t0 = time.monotonic()
        job_id = client.request("inspect", site="wall")["job_id"]
    else:
        job_id = client.request("inspect", site="wall")["job_id"]
        assert moved.wait(10)
        time.sleep(0.4)
        t0 = time.monotonic()
        inject(emu)
    job = _wait(client, job_id, timeout=30)
    ended_s = time.monotonic() - t0
    plants_still = all(not rig.stage.plant(n).is_moving() for n in rig.axes) or \
        not _standstill_seconds(rig, time.monotonic(), 1.0) == {}
    state = client.request("status")["state"]
    print(f"MATRIX {protocol} {axis} {switch} {when}: {job['status']} {job.get('error_kind', '')} "
          f"ended {ended_s:.2f} s state {state}")
    if switch != "late":
        assert job["status"] == "failed", job
        assert f"axis {axis}" in job.get("error", ""), job
        if when == "motion":
            # the faulty axis' own ramp (a fault reaction decelerates) fits inside the 1 s
            assert ended_s < FAULT_STOP_S, ended_s
    assert plants_still
    emu.clear_injections()
    time.sleep(0.3)
    if client.request("status")["state"] == "fault":
        deadline = time.monotonic() + 10
        while True:                              # a rebooting drive may need a moment
            try:
                assert client.request("clear_fault")["rearmed"] is True
                break
            except ReplyError:
                assert time.monotonic() < deadline
                time.sleep(0.5)
    assert client.request("status")["state"] == "idle"
    targets.clear()
    targets.update({axis: 0.0})
    job = _wait(client, client.request("inspect", site="wall")["job_id"], timeout=30)
    assert job["status"] == "done" and job["result"]["outcome"] == "converged", job
    assert abs(rig.axis_positions()[axis]) < 1e-4


_FULL_LOGS_CHILD = """
import datetime, os, sys, time
from pathlib import Path
sys.path.insert(0, "tests")
from acr.daemon.recorder import FLUSH_TIMEOUT_S, RerunRecorder, SharedStream
from test_safety_daemon import _fill

mnt = Path(sys.argv[1])
shared = SharedStream()
rec = RerunRecorder(mnt, "wall", "inspection", stream=shared)
filler = _fill(mnt)
t0 = time.monotonic()
for i in range(5):
    rec.on_phase("iterating", f"step {i}")
    rec.log_event("x" * 20000, "INFO")
    rec._guard("flush", rec._flush)
rec.close()
took = time.monotonic() - t0
filler.unlink()
rec2 = RerunRecorder(mnt, "wall", "inspection", stream=shared, now=datetime.datetime(2030, 1, 1))
rec2.log_event("space is back", "INFO")
rec2.close()
ok = rec2.wait_finished(60) and rec2.path.is_file() and rec2.path.stat().st_size > 0
print(f"took={took:.3f} limit={2 * FLUSH_TIMEOUT_S + 2.0:.3f} second_file_ok={ok}", flush=True)
os._exit(0)   # rerun's own exit hook waits for ever on the stream that hit the full disk
"""


@pytest.mark.slow
def test_full_logs_folder_stops_the_recording_not_the_job(small_tmpfs):
    """rerun 0.41 on a full disk: every flush times out and disconnect waits for ever. The
    recorder turns itself off after the first timed-out flush, closes in bounded time, and the
    shared stream works again (a new file) once space is back. Run in a child process: rerun's
    exit hook in the process that hit the full disk never returns (the daemon bounds it with
    shutdown_rerun: the next test)."""
    r = subprocess.run([sys.executable, "-c", _FULL_LOGS_CHILD, str(small_tmpfs)], capture_output=True,
                       text=True, timeout=180, cwd=Path(__file__).resolve().parent.parent)
    assert r.returncode == 0, r.stderr[-2000:]
    fields = dict(kv.split("=") for kv in r.stdout.split())
    assert float(fields["took"]) < float(fields["limit"])          # one timed-out flush, not five
    assert fields["second_file_ok"] == "True"


_FULL_LOGS_DAEMON = """
import sys, time
sys.path.insert(0, {tests!r}); sys.path.insert(0, {repo!r})
from pathlib import Path
import numpy as np
from test_control import PointRig, _features, capture_point_reference as capture_reference
from acr.daemon.config import parse_config
from acr.daemon.observer import IterationContext
from acr.daemon.procedures import default_procedures
from acr.daemon.records import InspectionResult, IterationRecord, Outcome
from acr.daemon.service import run_daemon
from dataclasses import replace
from acr.estimation.types import View

import logging; logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
go = Path({go!r})
rng = np.random.default_rng(1)

def run_inspection(rig, ref, config, observer, hand_eye=None):
    started = time.time()
    observer.on_phase("iterating", "full logs test")
    records = []
    for i in range(1, 7):
        while i == 2 and not go.exists():      # the test fills the logs folder here
            observer.should_abort()
            time.sleep(0.05)
        # noise does not compress: each iteration writes ~0.9 MB to the recording
        view = View(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), _features(20, 3))
        rec = IterationRecord(i, np.eye(3), np.zeros(3), 0.001, 50, 2, None, rig.axis_positions(), 4.0 / i, 0.0, 0.0)
        records.append(rec)
        observer.on_iteration(IterationContext(rec, ref, view, None, None))
    return InspectionResult(ref.site, "test", Outcome.CONVERGED, "stop rule", 6, 4.0 / 6, tuple(records),
                            rig.axis_positions(), None, 0, 0, time.time() - started, started)

rig = PointRig()
procs = replace(default_procedures(), build_rig=lambda cfg: rig, validate=lambda cfg: None,
                capture_reference=capture_reference, run_inspection=run_inspection)
cfg = parse_config({{"rig": {{"type": "test"}}, "sites": {{"wall": {{}}}}, "recording": {{"min_free_mb": 0}},
                    "daemon": {{"logs_dir": {logs!r}, "client_timeout_s": 2.0}}}}, Path({cfg!r}), env={{}})
sys.exit(run_daemon(cfg, procedures=procs))
"""


@pytest.mark.slow
def test_full_logs_folder_mid_inspection_stops_the_recording_not_the_daemon(tmp_path, small_tmpfs):
    """A whole daemon (child process, real recorder) whose logs folder (a 1 MiB tmpfs) fills
    during an inspection: `status` keeps answering within ANSWER_S, the job ends converged with
    its result stored and the recording fault named, and SIGTERM ends the process cleanly in
    a few seconds (rerun 0.41's exit hook waited for ever on the stream that hit the full disk)."""
    go = tmp_path / "go"
    code = _FULL_LOGS_DAEMON.format(tests=str(REPO / "tests"), repo=str(REPO), cfg=str(tmp_path / "acr.toml"),
                                    logs=str(small_tmpfs), go=str(go))
    p = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        client = _wait_idle(ControlClient(tmp_path / "run" / "control.sock", timeout=10), timeout=60)
        assert _wait(client, client.request("reference_capture", site="wall")["job_id"], timeout=30)["status"] == "done"
        job_id = client.request("inspect", site="wall")["job_id"]
        deadline = time.monotonic() + 30
        while client.request("job", job_id=job_id)["job"]["progress"]["iteration"] < 1:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        filler = _fill(small_tmpfs)
        go.touch()
        worst, job = 0.0, None
        deadline = time.monotonic() + 60
        while job is None:
            t0 = time.monotonic()
            st = client.request("status")
            worst = max(worst, time.monotonic() - t0)
            last = st.get("last_job") or {}
            if last.get("job_id") == job_id and last.get("status") in ("done", "failed"):
                job = last
            assert time.monotonic() < deadline, st
            time.sleep(0.1)
        print(f"FULL LOGS: status worst {worst:.3f} s; job {job['status']}; recording_error {job.get('recording_error')}")
        assert worst < ANSWER_S
        assert job["status"] == "done" and job["result"]["outcome"] == "converged", job
        assert job["recording_error"].startswith("disk:") and str(small_tmpfs) in job["recording_error"], job
        assert client.request("history", site="wall")["results"][-1]["id"] == job["result_id"]
        filler.unlink()
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        code = p.wait(timeout=20)
        exit_s = time.monotonic() - t0
        err = p.stderr.read()
        print(f"FULL LOGS: SIGTERM -> exit {exit_s:.2f} s")
        assert code == 0 and exit_s < SIGTERM_EXIT_S, err[-3000:]
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
