"""The control socket (every kind of bad request answered, bounded clients) and the daemon's
own logic (busy refusal, abort, fault and clear-fault, recovery after a crash) on a minimal
in-test rig with in-test procedures. The real rig and procedure run in test_daemon_e2e.py."""
from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from acr.daemon import exit_codes
from acr.daemon.config import parse_config
from acr.daemon.control import MAX_REQUEST_BYTES, ControlClient, ControlServer, ReplyError, parse_request
from acr.daemon.errors import RequestError
from acr.daemon.observer import IterationContext
from acr.daemon.persist import Activity, PersistedState
from acr.daemon.procedures import Procedures
from acr.daemon.records import InspectionResult, IterationRecord, Outcome, ReferenceData
from acr.daemon.service import Daemon
from acr.daemon.store import ReferenceStore
from acr.drivers.errors import DeviceFault, LimitError
from acr.drivers.rig import Frame, MoveReport, Rig
from acr.drivers.truth import Disturbance, pose_error
from acr.estimation.camera_model import Intrinsics
from acr.estimation.geometry import Pose
from acr.estimation.types import Features


# ----------------------------------------------------------------------------- socket level
@pytest.fixture
def server(tmp_path):
    calls = []

    def handler(req):
        calls.append(req)
        if req.cmd == "history":
            raise RuntimeError("handler bug")
        return {"echo": req.cmd, **req.fields}

    srv = ControlServer(tmp_path / "c.sock", handler, kind_of=lambda e: "request", workers=2, timeout=0.5,
                        max_connections=2)
    srv.start()
    yield srv, ControlClient(tmp_path / "c.sock", timeout=5.0), calls
    srv.close()


BAD = [
    (b"{not json\n", "not valid JSON"),
    (b"[1, 2]\n", "must be a JSON object"),
    (b'{"site": "demo"}\n', "needs a string field 'cmd'"),
    (b'{"cmd": "launch"}\n', "unknown command 'launch'"),
    (b'{"cmd": "inspect"}\n', "missing field 'site'"),
    (b'{"cmd": "inspect", "site": 3}\n', "must be str, got int"),
    (b'{"cmd": "sim_lighting", "epoch": 1}\n', "must be str, got int"),
    (b'{"cmd": "job", "job_id": true}\n', "must be int, got bool"),
    (b'{"cmd": "inspect", "site": "demo", "force": 1}\n', "unknown field 'force'"),
    (b'{"cmd": "inspect", "site": ""}\n', "1-64 characters"),
    (b"\xff\xfe\n", "not valid JSON"),
]


@pytest.mark.parametrize("payload, words", BAD)
def test_malformed_requests_get_error_replies(server, payload, words):
    srv, client, calls = server
    reply = client.raw(payload)
    assert reply["ok"] is False and reply["error"] == "request"
    assert words in reply["message"]
    assert calls == []                                   # never reached the daemon
    assert client.request("status")["echo"] == "status"  # and the server still answers


def test_oversized_request_and_incomplete_line(server):
    srv, client, calls = server
    reply = client.raw(b'{"cmd": "status", "pad": "' + b"x" * (MAX_REQUEST_BYTES + 10))
    assert reply["ok"] is False and "byte limit" in reply["message"]
    # a client that sends half a line and waits is timed out (0.5 s here), not served forever
    s = socket.socket(socket.AF_UNIX)
    s.connect(str(srv.path))
    s.sendall(b'{"cmd": "sta')
    s.settimeout(3.0)
    t0 = time.monotonic()
    line = s.recv(4096)
    assert time.monotonic() - t0 < 2.0 and b"incomplete" in line
    s.close()
    assert client.request("status")["ok"] is True


def test_handler_bug_answered_and_ids_echoed(server):
    srv, client, calls = server
    r = client.raw(b'{"cmd": "history", "site": "a", "id": 7}\n')
    assert r == {"ok": False, "error": "internal", "message": "handler bug", "hint": "", "id": 7}
    # several requests on one connection, in order
    s = socket.socket(socket.AF_UNIX)
    s.connect(str(srv.path))
    s.sendall(b'{"cmd": "status", "id": 1}\n{"cmd": "sites", "id": 2}\n')
    s.shutdown(socket.SHUT_WR)
    data = b""
    while chunk := s.recv(4096):
        data += chunk
    s.close()
    assert [json.loads(l)["id"] for l in data.splitlines()] == [1, 2]


def test_connections_are_bounded_and_socket_mode(server):
    srv, client, calls = server
    assert stat.S_IMODE(os.stat(srv.path).st_mode) == 0o660
    idle = [socket.socket(socket.AF_UNIX) for _ in range(2)]
    for s in idle:
        s.connect(str(srv.path))
    time.sleep(0.1)
    # a third client while two idle ones hold both slots: the oldest idle one makes room
    assert client.request("status")["echo"] == "status"
    assert srv.evicted == 1
    assert idle[0].recv(16) == b""                       # closed by the server
    for s in idle:
        s.close()
    time.sleep(0.7)                                      # the other one times out (idle)
    assert client.request("status")["ok"] is True


def test_stale_socket_replaced_and_live_one_refused(tmp_path):
    path = tmp_path / "s.sock"
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(path))
    stale.close()                                        # file left behind, nobody listening
    a = ControlServer(path, lambda r: {}, kind_of=lambda e: "x")
    a.start()
    b = ControlServer(path, lambda r: {}, kind_of=lambda e: "x")
    with pytest.raises(Exception, match="another daemon"):
        b.start()
    a.close()
    assert not path.exists()


def test_parse_request_rejects_before_json():
    with pytest.raises(RequestError, match="exceeds"):
        parse_request(b"x" * (MAX_REQUEST_BYTES + 1))


# ----------------------------------------------------------------------------- daemon logic
def _features(n: int, seed: int) -> Features:
    rng = np.random.default_rng(seed)
    kp = rng.uniform(0, 60, (n, 2))
    return Features(kp, kp.copy(), rng.random((n, 128), dtype=np.float32), np.ones(n, np.float32),
                    np.zeros(n, np.float32), np.ones(n, np.float32), 64, 48)


class PointRig(Rig):
    """A minimal in-test rig: two axes that jump to their targets; can be told to fail."""

    def __init__(self):
        self.pos = {"x": 0.0, "y": 0.0}
        self.stops = 0
        self.fail_with: Exception | None = None
        self.epoch = "reference"

    def capture(self, timeout=10.0):
        return Frame(np.full((48, 64), 100 + len(self.epoch), np.uint8), time.time(), 0)

    def move_relative(self, T_ee_new, timeout=60.0):
        if self.fail_with is not None:
            raise self.fail_with
        target = {"x": self.pos["x"] + T_ee_new.t[0], "y": self.pos["y"] + T_ee_new.t[1]}
        self.pos = target
        return MoveReport(target, target, 0.0)

    def move_axes(self, positions, timeout=60.0):
        self.pos.update(positions)
        return MoveReport(dict(positions), dict(positions), 0.0)

    def axis_positions(self):
        return dict(self.pos)

    def stop(self):
        self.stops += 1

    @property
    def intrinsics(self):
        return Intrinsics(np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), 64, 48)

    def _shutdown(self):
        pass

    def ground_truth(self):
        return PointTruth(self)


POINT_DISTURB_M = 0.03


class PointTruth:
    """PointRig's GroundTruth (drivers/truth.py): lighting epochs and a disturbance along x."""

    def __init__(self, rig: PointRig) -> None:
        self.rig = rig

    def T_world_cam(self):
        return Pose(np.eye(3), np.array([self.rig.pos["x"], self.rig.pos["y"], 0.0]))

    def error_to(self, T_world_cam_ref):
        return pose_error(T_world_cam_ref, self.T_world_cam())

    def set_lighting_epoch(self, epoch):
        if epoch not in ("reference", "inspection"):
            raise ValueError(f"unknown epoch {epoch!r}")
        self.rig.epoch = epoch

    def disturb(self, seed):
        self.rig.pos = {"x": POINT_DISTURB_M, "y": 0.0}
        return Disturbance(seed, Pose(np.eye(3), np.array([POINT_DISTURB_M, 0.0, 0.0])))

    def go_to_start(self):
        self.disturb(0)


class Gate:
    """Lets a test hold the in-test procedure between iterations."""

    def __init__(self):
        self.proceed = threading.Event()
        self.proceed.set()
        self.at_iteration = threading.Event()


def capture_point_reference(rig: PointRig, site: str, config, observer) -> ReferenceData:
    """The in-test procedures' reference capture (a Procedures.capture_reference): one image of
    the PointRig, random features, no depth; the fleet rig and the full-logs daemon use it too."""
    observer.on_phase("reference")
    f = rig.capture()
    return ReferenceData(site, f.image, f.image, np.array([0.0, 0.04, 0.0]), rig.intrinsics,
                         rig.axis_positions(), _features(20, 1), _features(20, 2))


def _procedures(rig: PointRig, gate: Gate) -> Procedures:
    from acr.estimation.geometry import Pose

    capture_reference = capture_point_reference

    def run_inspection(rig_, ref, config, observer, hand_eye=None):
        started = time.time()
        observer.on_phase("initialization", "ref-aux")      # the phases daemon/inspection.py emits
        rig_.move_axes(ref.axis_positions)
        observer.on_phase("iterating", "test")
        records = []
        for i in range(1, 4):
            gate.at_iteration.set()
            while not gate.proceed.wait(0.05):
                if observer.should_abort():
                    break
            if observer.should_abort():
                return InspectionResult(ref.site, "test", Outcome.ABORTED, "operator abort", i - 1, 1.0,
                                        tuple(records), rig_.axis_positions(), None, 0, 0, time.time() - started, started)
            rig_.move_relative(Pose(np.eye(3), np.array([0.001, 0, 0])))
            rec = IterationRecord(i, np.eye(3), np.zeros(3), 0.001, 50, 2, None, rig_.axis_positions(),
                                  4.0 / i, 0.0, 0.0)
            records.append(rec)
            observer.on_iteration(IterationContext(rec, ref, None, None, None))
        return InspectionResult(ref.site, "test", Outcome.CONVERGED, "stop rule", 3, 4.0 / 3, tuple(records),
                                rig_.axis_positions(), None, 0, 0, time.time() - started, started)

    return Procedures(open_store=ReferenceStore, build_rig=lambda cfg: rig, make_recorder=lambda c, s, k: None,
                      capture_reference=capture_reference, run_inspection=run_inspection)


@pytest.fixture
def daemon_env(tmp_path):
    def start(extra: dict | None = None, rig: PointRig | None = None, notifier=None):
        rig = rig or PointRig()
        gate = Gate()
        data = {"rig": {"type": "test"}, "sites": {"wall": {"note": "n"}},
                "daemon": {"client_timeout_s": 2.0, **(extra or {})}}
        cfg = parse_config(data, tmp_path / "acr.toml", env={})
        d = Daemon(cfg, procedures=_procedures(rig, gate), notifier=notifier)
        t = threading.Thread(target=d.run, daemon=True)
        t.start()
        client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
        started.append((d, t))
        return d, client, rig, gate

    started: list = []
    yield start
    for d, t in started:
        d.request_stop("test end")
        t.join(10)
        assert not t.is_alive()


def serve_daemon(data: dict, tmp_path: Path):
    """Generator for a fixture: a Daemon with the real procedures on ``data`` (a config dict)
    in a thread; yields (daemon, idle client, socket path) and stops it at the end."""
    from acr.daemon.procedures import default_procedures

    cfg = parse_config(data, tmp_path / "acr.toml", env={})
    d = Daemon(cfg, procedures=default_procedures())
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=90), timeout=120)
    yield d, client, str(cfg.daemon.socket_path)
    d.request_stop("test end")
    t.join(30)
    assert not t.is_alive()


def _wait_idle(client, timeout=5.0):
    """Poll status until the daemon (still starting, socket maybe not yet bound) is idle."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if client.request("status")["state"] == "idle":
                return client
        except Exception:
            pass
        assert time.monotonic() < deadline
        time.sleep(0.02)


def hold_inspection(client, gate: Gate, site: str = "wall") -> str:
    """A daemon on ``_procedures``: capture a reference of ``site``, start an inspection and hold
    it at its first iteration (``gate.proceed`` cleared; set it to let the job go on). Returns
    the inspection's job id."""
    _wait(client, client.request("reference_capture", site=site)["job_id"])
    gate.proceed.clear()
    job_id = client.request("inspect", site=site)["job_id"]
    assert gate.at_iteration.wait(5)
    return job_id


def _wait(client, job_id, timeout=10.0):
    deadline = time.monotonic() + timeout
    while True:
        job = client.request("job", job_id=job_id)["job"]
        if job.get("status") in ("done", "failed"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.02)


def test_reference_inspect_and_busy_refusal(daemon_env):
    d, client, rig, gate = daemon_env()
    with pytest.raises(ReplyError, match="has no reference"):
        client.request("inspect", site="wall")
    with pytest.raises(ReplyError, match="unknown site 'nowhere'"):
        client.request("reference_capture", site="nowhere")
    ref = _wait(client, client.request("reference_capture", site="wall", note="first")["job_id"])
    assert ref["status"] == "done" and ref["features"] == 20
    gate.proceed.clear()
    job_id = client.request("inspect", site="wall")["job_id"]
    assert gate.at_iteration.wait(5)
    st = client.request("status")
    assert st["state"] == "inspecting" and st["phase"] == "iterating" and st["job"]["job_id"] == job_id
    with pytest.raises(ReplyError) as e:                    # one inspection at a time
        client.request("inspect", site="wall")
    assert e.value.kind == "busy"
    with pytest.raises(ReplyError, match="refused"):
        client.request("sim_lighting", epoch="inspection")
    assert client.request("sites")["sites"][0]["references"] == 1   # read-only served while busy
    gate.proceed.set()
    job = _wait(client, job_id)
    assert job["status"] == "done"
    assert job["result"]["converged"] is True and job["result"]["iterations"] == 3
    assert job["result"]["final_axis_positions"]["x"] == pytest.approx(0.003)
    hist = client.request("history", site="wall")
    assert [r["outcome"] for r in hist["results"]] == ["converged"]
    targets = [t["to"] for t in client.request("status")["transitions"]]
    assert targets[-4:] == ["inspecting", "inspecting/initialization", "inspecting/iterating", "idle"]


def test_abort_queue_and_fault_clear(daemon_env):
    d, client, rig, gate = daemon_env({"queue_inspections": True, "max_queue": 1})
    _wait(client, client.request("reference_capture", site="wall")["job_id"])
    gate.proceed.clear()
    first = client.request("inspect", site="wall")["job_id"]
    assert gate.at_iteration.wait(5)
    queued = client.request("inspect", site="wall")
    assert queued["status"] == "queued"
    with pytest.raises(ReplyError, match="queue full"):
        client.request("inspect", site="wall")
    r = client.request("abort")
    assert r == {"ok": True, "aborting": True, "dropped_queued": 1}
    job = _wait(client, first)
    assert job["result"]["outcome"] == "aborted"
    # a device fault -> FAULT, rig stopped, jobs refused until clear_fault
    gate.proceed.set()
    rig.fail_with = DeviceFault("following error", code=0x8611, text="following error", axis="x")
    stops = rig.stops
    job = _wait(client, client.request("inspect", site="wall")["job_id"])
    assert job["status"] == "failed" and job["error_kind"] == "device_fault" and "0x8611" in job["error"]
    st = client.request("status")
    assert st["state"] == "fault" and st["fault"]["kind"] == "device_fault" and rig.stops > stops
    with pytest.raises(ReplyError, match="in fault"):
        client.request("inspect", site="wall")
    assert client.request("clear_fault")["cleared"]["kind"] == "device_fault"
    # a limit error leaves the rig usable: failed result, back to idle
    rig.fail_with = LimitError("target outside travel limits", axis="x")
    job = _wait(client, client.request("inspect", site="wall")["job_id"])
    assert job["error_kind"] == "limit" and client.request("status")["state"] == "idle"
    outcomes = [r["outcome"] for r in client.request("history", site="wall")["results"]]
    assert outcomes == ["aborted", "failed", "failed"]


def test_recovery_after_crash_records_aborted(tmp_path, daemon_env):
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    # a previous daemon died during iteration 2 of an inspection of 'wall', with a reference stored
    store = ReferenceStore(state_dir / "store")
    rig = PointRig()
    ref = _procedures(rig, Gate()).capture_reference(rig, "wall", None, type("O", (), {"on_phase": lambda *a: None})())
    store.save_reference(ref)
    (state_dir / "store" / "wall" / "references" / ".tmp-half").mkdir()    # a half-written bundle
    PersistedState(state_dir).save(Activity("inspecting", "wall", 5, time.time() - 30, iteration=2))
    d, client, rig, gate = daemon_env({"safe_pose": {"x_mm": 5.0}}, rig=rig)
    st = client.request("status")
    assert st["recovered"]["interrupted"] == "inspecting" and st["recovered"]["iteration"] == 2
    assert st["recovered"]["safe_pose"] == "reached" and rig.pos["x"] == pytest.approx(0.005)
    assert any(".tmp-half" in p for p in st["recovered"]["removed_partial_writes"])
    res = client.request("history", site="wall")["results"]
    assert len(res) == 1 and res[0]["outcome"] == "aborted" and res[0]["iterations"] == 2
    assert PersistedState(state_dir).load().activity == "idle"


def test_cli_commands_against_the_daemon(daemon_env, capsys):
    from acr.daemon.cli import main

    d, client, rig, gate = daemon_env()
    sock = str(d.config.daemon.socket_path)
    assert main(["reference", "capture", "wall", "--note", "from the CLI", "--socket", sock]) == 0
    assert "reference 000001-" in capsys.readouterr().out
    assert main(["inspect", "wall", "--wait", "--json", "--socket", sock]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res["converged"] is True and res["iterations"] == 3
    assert res["afd_px"] == pytest.approx(4.0 / 3) and res["final_axis_positions"]["x"] == pytest.approx(0.003)
    assert "recording" in res and cap.err.strip()                 # progress went to stderr
    assert main(["status", "--socket", sock]) == 0
    out = capsys.readouterr().out
    assert out.startswith("state: idle") and "last job 2: inspect wall done" in out
    assert main(["history", "wall", "--socket", sock]) == 0
    assert "converged" in capsys.readouterr().out
    assert main(["twin", "lighting", "inspection", "--socket", sock]) == 0 and rig.epoch == "inspection"
    assert main(["twin", "disturb", "4", "--json", "--socket", sock]) == 0
    assert json.loads(capsys.readouterr().out.split("\n", 1)[1])["disturbed"]["translation_mm"] == \
        pytest.approx(POINT_DISTURB_M * 1e3)
    assert main(["twin", "lighting", "dusk", "--socket", sock]) == 2
    assert "unknown epoch 'dusk'" in capsys.readouterr().err
    assert main(["clear-fault", "--socket", sock]) == 2              # not in fault: one line, exit 2
    err = capsys.readouterr().err
    assert err.startswith("acr: error: not in fault") and err.count("\n") == 1


def test_cli_without_daemon(tmp_path, capsys):
    from acr.daemon.cli import main

    assert main(["status", "--socket", str(tmp_path / "none.sock")]) == exit_codes.NOT_RUNNING
    err = capsys.readouterr().err
    assert "no daemon at" in err and "acr daemon --config" in err


class _Listener:
    """A datagram socket standing in for systemd's $NOTIFY_SOCKET."""

    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def drain(self) -> list[str]:
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except (TimeoutError, socket.timeout):
                return self.messages


def test_sd_notify_ready_status_watchdog_stopping(daemon_env, tmp_path):
    from acr.daemon.sdnotify import Notifier

    listener = _Listener(tmp_path / "notify.sock")
    notifier = Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "400000"})
    d, client, rig, gate = daemon_env(notifier=notifier)
    time.sleep(0.8)                                   # watchdog every 0.2 s from the idle loop
    _wait(client, client.request("reference_capture", site="wall")["job_id"])
    d.request_stop("test")
    time.sleep(0.6)
    msgs = listener.drain()
    assert any(m.startswith("READY=1") for m in msgs)
    assert sum(m == "WATCHDOG=1" for m in msgs) >= 3
    statuses = [m for m in msgs if m.startswith("STATUS=")]
    assert any(m.startswith("STATUS=capturing_reference") for m in statuses)
    assert any(m.startswith("STOPPING=1") for m in msgs)
    assert msgs.index(next(m for m in msgs if m.startswith("READY=1"))) < len(msgs) - 1


def test_persisted_state_progress_and_damage(tmp_path):
    ps = PersistedState(tmp_path)
    assert ps.load() is None
    ps.save(Activity("inspecting", "wall", 7, 100.0, recording="/x.rrd"))
    ps.save_progress(Activity("inspecting", "wall", 7, 100.0, iteration=3, recording="/x.rrd"))
    got = ps.load()
    assert (got.activity, got.job_id, got.iteration, got.recording) == ("inspecting", 7, 3, "/x.rrd")
    ps.save_progress(Activity("inspecting", "wall", 6, 90.0, iteration=9))    # another job's progress
    assert ps.load().iteration == 0
    ps.progress_path.write_bytes(b'{"schema": 1, "activ')                      # torn by a power cut
    assert ps.load().job_id == 7                                               # the job survives
    ps.path.write_bytes(b"\x00\x00garbage")
    assert ps.load() is None and (tmp_path / "daemon-state.json.corrupt").exists()
    ps.clear()
    assert ps.load().activity == "idle" and not ps.progress_path.exists()


def test_recovery_does_not_duplicate_a_stored_result(tmp_path, daemon_env):
    """The job finished and stored its result, but the (non-durable) idle state was lost."""
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    store = ReferenceStore(state_dir / "store")
    rig = PointRig()
    ref = _procedures(rig, Gate()).capture_reference(rig, "wall", None, type("O", (), {"on_phase": lambda *a: None})())
    store.save_reference(ref)
    job_start = time.time() - 10
    store.save_result("wall", InspectionResult("wall", "i2acr", Outcome.CONVERGED, "stop rule", 2, 0.5, (), {},
                                               None, 0, 0, 5.0, job_start + 0.05))
    PersistedState(state_dir).save(Activity("inspecting", "wall", 3, job_start, iteration=2))
    d, client, rig, gate = daemon_env(rig=rig)
    st = client.request("status")
    assert st["recovered"]["result_already_stored"] is True and "result_id" not in st["recovered"]
    assert [r["outcome"] for r in client.request("history", site="wall")["results"]] == ["converged"]


def test_safe_pose_must_name_rig_axes(tmp_path):
    from acr.daemon.errors import ConfigError

    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {}}, "daemon": {"safe_pose": {"pan_deg": 0}}},
                       tmp_path / "acr.toml", env={})
    rig = PointRig()
    with pytest.raises(ConfigError, match=r"\[daemon.safe_pose\] option 'pan_deg' = 0: not an axis of the rig \(axes: x, y\)"):
        Daemon(cfg, procedures=_procedures(rig, Gate())).run()
    assert not cfg.daemon.socket_path.exists()


def test_driver_error_inside_a_failed_result_still_faults(daemon_env):
    """daemon/inspection.py turns driver errors into a FAILED result; the daemon still sees the
    error class through WatchedRig (daemon/watched_rig.py) and goes to FAULT for a motion timeout."""
    import dataclasses

    from acr.drivers.errors import MotionTimeout

    d, client, rig, gate = daemon_env()
    _wait(client, client.request("reference_capture", site="wall")["job_id"])

    def real_procedure(rig_, ref, config, observer, hand_eye=None):
        # the procedure itself (daemon/inspection.py) maps the driver error to a FAILED result;
        # the paper's init route moves before it looks at an image, so PointRig's motion fails
        from acr.daemon.inspection import InspectionConfig, run_inspection
        from acr.estimation.policies import make_policy

        return run_inspection(rig_, ref, make_policy("i2acr"), InspectionConfig(depth_route="init"), observer)

    d.runner.procedures = dataclasses.replace(d.runner.procedures, run_inspection=real_procedure)
    rig.fail_with = MotionTimeout("x did not reach its target within 60 s", axis="x")
    job = _wait(client, client.request("inspect", site="wall")["job_id"])
    assert job["status"] == "done" and job["result"]["outcome"] == "failed"
    assert job["result"]["reason"].startswith("MotionTimeout: ") and rig.stops >= 1
    assert job["error_kind"] == "motion_timeout"
    st = client.request("status")
    assert st["state"] == "fault" and "did not reach" in st["fault"]["error"]


class HardwareLikeRig(PointRig):
    """No ground truth: what a hardware rig looks like to the daemon."""

    def ground_truth(self):
        return None


def test_sim_controls_refused_on_a_rig_without_them(daemon_env):
    d, client, rig, gate = daemon_env(rig=HardwareLikeRig())
    assert client.request("status")["rig"]["twin"] is False
    for cmd, fields in (("sim_lighting", {"epoch": "inspection"}), ("sim_disturb", {"seed": 1})):
        with pytest.raises(ReplyError, match="works only on the twin/emulated rig") as e:
            client.request(cmd, **fields)
        assert e.value.kind == "request"
    assert client.request("status")["state"] == "idle"


def test_a_lost_connection_cancels_a_motion_request_but_not_a_job(tmp_path):
    """A job request received whole runs even if its client closes before the owner thread picks
    it up (unattended inspections need no client); a commissioning motion not yet started is
    cancelled. Deterministic twin of the race a fresh-clone CI run hit in test_safety_daemon."""
    from acr.daemon.dispatch import Pending

    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {}}}, tmp_path / "acr.toml", env={})
    d = Daemon(cfg, procedures=_procedures(PointRig(), Gate()))
    for line, cancelled in ((b'{"cmd": "inspect", "site": "wall"}', False),
                            (b'{"cmd": "reference_capture", "site": "wall"}', False),
                            (b'{"cmd": "rig_move", "targets": {"x_mm": 1.0}}', True)):
        req = parse_request(line)
        pending = Pending(req)
        d.dispatch._in_flight[id(req)] = pending
        d.dispatch.connection_lost(req)
        assert pending.cancelled is cancelled, line
