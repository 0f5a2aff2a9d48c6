"""Rerun recorder: files that `rerun rrd verify` accepts, one entry per iteration, read back."""
from __future__ import annotations

import datetime as dt
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from acr.daemon.config_schema import validated
from acr.daemon.errors import ConfigError, StoreError
from acr.daemon.observer import IterationContext, ObserverGroup
from acr.daemon.records import InspectionResult, IterationRecord, Outcome
from acr.estimation.depth import ReferenceDepth
from acr.daemon.recorder import RerunRecorder, open_command
from acr.drivers.rig import Frame
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.estimation.types import RelativePose, View

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_store import make_features, make_reference  # noqa: E402

RERUN = Path(sys.executable).parent / "rerun"
if not RERUN.exists():
    RERUN = Path(shutil.which("rerun") or "rerun")
AFD = [12.5, 6.25, 2.0, 0.75]
NOW = dt.datetime(2026, 12, 14, 4, 30, 5, tzinfo=dt.timezone.utc)


def verify(path: Path) -> str:
    out = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout + out.stderr


def column(path: Path, entity: str, name: str) -> list:
    """Values of ``name`` (a timeline or component column) over all chunks of ``entity``."""
    values = []
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            if name in batch.schema.names:       # an entity's archetypes may sit in separate chunks
                values += batch.column(name).to_pylist()
    return values


def images(path: Path, entity: str) -> list[np.ndarray]:
    """The images logged at ``entity`` (rr.EncodedImage), decoded as the viewer would."""
    import cv2

    blobs = column(path, entity, "EncodedImage:blob")
    media = column(path, entity, "EncodedImage:media_type")
    assert blobs and len(media) == len(blobs), (entity, len(blobs), len(media))
    out = []
    for blob, kind in zip(blobs, media):
        assert kind[0] in ("image/jpeg", "image/png"), kind
        img = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None, entity
        out.append(img)
    return out


def run_inspection(observer, n_iter: int = len(AFD), scale_known: bool = True,
                   outcome: Outcome = Outcome.CONVERGED, afd: list[float] = AFD,
                   hand_eye: list[dict] | None = None) -> tuple[InspectionResult, object]:
    ref = make_reference(with_depth=True)
    rng = np.random.default_rng(5)
    records = []
    observer.on_phase("approach", "to stored axis positions")
    observer.on_frame("initial", Frame(ref.image, 0.0, 1, 0.004))
    for i in range(n_iter):
        R = rotvec_to_R(np.array([0.0, 0.02, 0.0]) / (i + 1))
        t = np.array([1.0, 0.0, 0.1]) / np.linalg.norm([1.0, 0.0, 0.1])
        rec = IterationRecord(i, R, t, 0.05 / (i + 1) if scale_known else float("nan"), 40 - i, 2,
                              Pose(R, t * 0.05) if i < n_iter - 1 else None, {"x": 0.1 * i}, afd[i % len(afd)],
                              0.3, 1.0, true_error_mm=10.0 / (i + 1), true_error_deg=0.5 / (i + 1),
                              hand_eye=None if hand_eye is None else hand_eye[i])
        records.append(rec)
        cur = make_features(rng, 30, 128, 96)
        est = RelativePose(R, t, "i2acr", 30, 2, 0.3, np.arange(25, dtype=np.int64), np.arange(25, dtype=np.int64))
        view = View(ref.image, cur, planes=ref.planes)
        observer.on_frame("iteration", Frame(ref.image, float(i), i + 2))
        observer.on_iteration(IterationContext(rec, ref, view, est, ref.depth))
    result = InspectionResult("north-wall", "i2acr", outcome, "AFD below 1 px", n_iter, afd[n_iter - 1],
                              tuple(records), {"x": 0.3}, ref.image, 12.0, 1.2, 13.0, time.time(), 0.4, 0.01)
    observer.on_result(result)
    return result, ref


def test_inspection_recording_verifies_with_one_entry_per_iteration(tmp_path):
    rec = RerunRecorder(tmp_path / "logs", "north-wall", image_max_side=64, now=NOW)
    assert rec.path == tmp_path / "logs" / "north-wall-inspection-20261214T043005Z.rrd"
    run_inspection(ObserverGroup(rec))
    assert "verified" in verify(rec.path)        # rerun verifies only a closed file (it needs the footer)
    reader = RrdReader(str(rec.path))
    assert [r.recording_id for r in reader.recordings()] == [rec.path.stem]
    assert len(reader.blueprints()) == 1          # the operator layout travels with the file
    assert column(rec.path, "/metrics/afd_px", "iteration") == [0, 1, 2, 3]
    assert np.allclose(np.concatenate(column(rec.path, "/metrics/afd_px", "Scalars:scalars")), AFD)
    assert np.allclose(np.concatenate(column(rec.path, "/metrics/scale_m", "Scalars:scalars")),
                       [0.05, 0.025, 0.05 / 3, 0.0125])
    assert sorted(column(rec.path, "/world/cur_cam/matches", "iteration")) == [0, 1, 2, 3]
    # the current camera is drawn at T_ref_cur = inverse(T_cur_ref), translation scaled by S_i
    tr = column(rec.path, "/world/cur_cam", "Transform3D:translation")
    R0 = rotvec_to_R(np.array([0.0, 0.02, 0.0]))
    t0 = np.array([1.0, 0.0, 0.1]) / np.linalg.norm([1.0, 0.0, 0.1]) * 0.05
    np.testing.assert_allclose(np.asarray(tr[0]).reshape(3), -R0.T @ t0, atol=1e-6)
    texts = column(rec.path, "/log", "TextLog:text")
    flat = [t for batch in texts for t in (batch if isinstance(batch, list) else [batch])]
    assert any("result: converged after 4 iterations" in t for t in flat)
    assert any(t.startswith("phase: approach") for t in flat)


def test_images_are_downscaled_to_max_side(tmp_path):
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW)
    run_inspection(rec, n_iter=1)
    assert images(rec.path, "/world/cur_cam/image")[0].shape[:2] == (48, 64)
    pin = column(rec.path, "/world/cur_cam", "Pinhole:resolution")
    np.testing.assert_allclose(np.asarray(pin[0]).reshape(2), [64, 48])
    # matches sit on the shown image: (full-res + 0.5) * 0.5 - 0.5, coloured by their plane
    ref = make_reference(with_depth=True)
    xy = np.asarray(column(rec.path, "/world/ref_cam/matches", "Points2D:positions")[0], dtype=np.float64)
    np.testing.assert_allclose(xy, (ref.features.keypoints[:25] + 0.5) * 0.5 - 0.5, atol=1e-4)
    cls = np.asarray(column(rec.path, "/world/ref_cam/matches", "Points2D:class_ids")[0])
    expected = ref.planes.label_of(ref.features.keypoints[:25])          # plane ids 1, 2 (0 off the label grid)
    assert set(expected) == {0, 1, 2}
    np.testing.assert_array_equal(cls, expected)
    # Rerun stores Mat3x3 column-major: the flat nine values are K's columns
    flat = np.asarray(column(rec.path, "/world/cur_cam", "Pinhole:image_from_camera")[0], dtype=np.float64)
    K = flat.reshape(3, 3).T
    np.testing.assert_allclose(K, ref.intrinsics.scaled(0.5).K, atol=1e-4)
    assert K[0, 2] > 0 and K[2, 0] == 0                 # the principal point in the last column


def test_reference_capture_recording_closes_on_reference(tmp_path):
    rec = RerunRecorder(tmp_path, "apse", kind="reference", now=NOW)
    ref = make_reference(site="apse")
    ref = replace(ref, depth=ReferenceDepth.at_keypoints(ref.features, np.array([0, 1]), np.array([2.0, 4.0]), "ref-aux"))
    rec.on_phase("reference", "capturing")
    rec.on_frame("reference", Frame(ref.image, 0.0, 1))
    rec.on_reference(ref)
    assert rec.path.name == "apse-reference-20261214T043005Z.rrd"
    verify(rec.path)                             # rerun verifies only a closed file (it needs the footer)
    pts = column(rec.path, "/world/depth", "Points3D:positions")
    P = np.asarray(pts[0], dtype=np.float64).reshape(-1, 3)
    assert P.shape == (2, 3)
    np.testing.assert_allclose(P[:, 2], [2.0, 4.0], rtol=1e-6)   # depth is along the optical axis
    rec.on_phase("late", "after close")                        # ignored, never raises


def test_same_second_never_overwrites(tmp_path):
    a = RerunRecorder(tmp_path, "north-wall", now=NOW)
    b = RerunRecorder(tmp_path, "north-wall", now=NOW)
    assert a.path != b.path and b.path.name.endswith("-1.rrd")
    a.close()
    b.close()
    a.close()        # idempotent


def test_unknown_scale_and_failed_outcome(tmp_path):
    rec = RerunRecorder(tmp_path, "north-wall", now=NOW)
    run_inspection(rec, n_iter=2, scale_known=False, outcome=Outcome.FAILED)
    verify(rec.path)
    assert column(rec.path, "/metrics/scale_m", "iteration") == []      # no S_i to plot
    assert column(rec.path, "/metrics/afd_px", "iteration") == [0, 1]
    # the nominal length is drawn along the unit direction: |t_ref_cur| = 0.1 m
    tr = column(rec.path, "/world/cur_cam", "Transform3D:translation")
    assert np.linalg.norm(np.asarray(tr[0]).reshape(3)) == pytest.approx(0.1, rel=1e-6)
    texts = [t for b in column(rec.path, "/log", "TextLog:text") for t in b]
    levels = [lv for b in column(rec.path, "/log", "TextLog:level") for lv in b]
    assert levels[next(i for i, t in enumerate(texts) if t.startswith("result: failed"))] == "ERROR"
    assert any("S unknown (drawn 100 mm)" in t for t in texts)


def test_afd_only_when_computed_and_final_frame_once(tmp_path):
    """The procedure computes AFD only at the stop (afd_every_iteration off): NaN entries keep
    one AFD entry per iteration."""
    rec = RerunRecorder(tmp_path, "north-wall", now=NOW)
    run_inspection(rec, n_iter=3, afd=[float("nan"), float("nan"), 0.5])
    verify(rec.path)
    assert column(rec.path, "/metrics/afd_px", "iteration") == [0, 1, 2]
    afd = np.concatenate(column(rec.path, "/metrics/afd_px", "Scalars:scalars"))
    assert np.isnan(afd[:2]).all() and afd[2] == 0.5
    assert column(rec.path, "/metrics/n_matches", "iteration") == [0, 1, 2]
    assert len(column(rec.path, "/frames/final", "iteration")) == 1
    texts = [t for b in column(rec.path, "/log", "TextLog:text") for t in b]
    assert sum("AFD not computed" in t for t in texts) == 2


def test_live_url_forms(tmp_path):
    from acr.daemon.recorder import normalize_live_url

    assert normalize_live_url("") == ""
    assert normalize_live_url("http://10.0.0.5:9876/proxy") == "rerun+http://10.0.0.5:9876/proxy"
    assert normalize_live_url("rerun+https://viewer/proxy") == "rerun+https://viewer/proxy"
    with pytest.raises(ConfigError, match=r"^\[recording\] option 'live_url' = 'ftp://viewer': not a rerun://"):
        validated("recording", {"live_url": "ftp://viewer"})


def test_bad_configuration_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"\[recording\] option 'live_url' = 'grpc://viewer:9876': not a"):
        validated("recording", {"live_url": "grpc://viewer:9876"})
    with pytest.raises(ConfigError, match=r"\[recording\] option 'image_max_side' = 4: must be >= 16"):
        validated("recording", {"image_max_side": 4})
    with pytest.raises(StoreError, match="invalid site name"):
        RerunRecorder(tmp_path, "../x")
    assert list(tmp_path.iterdir()) == []


def test_unreachable_live_viewer_does_not_stall_or_lose_the_file(tmp_path):
    import socket

    with socket.socket() as s:        # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    rec = RerunRecorder(tmp_path, "north-wall", live_url=f"rerun+http://127.0.0.1:{port}/proxy", now=NOW)
    run_inspection(rec, n_iter=2)
    elapsed = time.monotonic() - t0
    # rerun 0.41 waits ~5 s to connect to an absent viewer; none of it on the inspection's thread
    assert elapsed < 2.5
    verify(rec.path)
    assert column(rec.path, "/metrics/afd_px", "iteration") == [0, 1]


def test_open_command(monkeypatch):
    import sys

    monkeypatch.setenv("PATH", f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    assert open_command("/var/log/acr/north-wall-inspection-20261214T043005Z.rrd") == \
        "rerun /var/log/acr/north-wall-inspection-20261214T043005Z.rrd"
    assert open_command("/tmp/a b.rrd") == "rerun '/tmp/a b.rrd'"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_stream_reaches_a_viewer_on_loopback(tmp_path):
    """A real Rerun server (`rerun --save`, loopback only) receives the live stream."""
    import signal

    port = _free_port()
    received = tmp_path / "received.rrd"
    server = subprocess.Popen([str(RERUN), "--bind", "127.0.0.1", "--port", str(port), "--save", str(received)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import socket

        deadline = time.monotonic() + 20
        while True:     # wait until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert server.poll() is None and time.monotonic() < deadline, "rerun server did not start"
            time.sleep(0.1)
        rec = RerunRecorder(tmp_path / "logs", "north-wall", live_url=f"rerun+http://127.0.0.1:{port}/proxy", now=NOW)
        run_inspection(rec, n_iter=3)
        deadline = time.monotonic() + 20
        while b"/metrics/afd_px" not in (received.read_bytes() if received.exists() else b""):
            assert time.monotonic() < deadline, "no live data reached the server"
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(5)
    out = subprocess.run([str(RERUN), "rrd", "print", str(received)], capture_output=True, text=True, timeout=60)
    rows = [int(line.split(" with ")[1].split(" rows")[0]) for line in out.stdout.splitlines()
            if line.endswith("/metrics/afd_px - data columns: [Scalars:scalars]")]
    assert sum(rows) == 3
    verify(rec.path)    # the file is complete as well


KILLED_WRITER = """
import sys, time
sys.path.insert(0, {tests!r})
from acr.daemon.recorder import RerunRecorder
from test_recorder import run_inspection
rec = RerunRecorder({logs!r}, "north-wall", image_max_side=64)
def hang(result):                      # killed before the recording is closed
    open({marker!r}, "w").close()
    time.sleep(60)
rec.on_result = hang
run_inspection(rec, n_iter=3)
"""


def test_recording_of_a_killed_daemon_is_finished_at_startup(tmp_path):
    import os
    import signal

    from acr.daemon.recorder import finish_interrupted_recordings

    logs, marker = tmp_path / "logs", tmp_path / "marker"
    good = RerunRecorder(logs, "apse", now=NOW)
    run_inspection(good, n_iter=1)
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER.format(
        tests=str(Path(__file__).resolve().parent), logs=str(logs), marker=str(marker))])
    try:
        deadline = time.monotonic() + 30
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "writer did not reach on_result"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    killed = next(p for p in logs.glob("north-wall-*.rrd"))
    refused = subprocess.run([str(RERUN), "rrd", "verify", str(killed)], capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "footer" in refused.stderr
    good_bytes = good.path.read_bytes()
    assert finish_interrupted_recordings(logs, rerun_cli=RERUN) == [killed]
    verify(killed)
    assert column(killed, "/metrics/afd_px", "iteration") == [0, 1, 2]     # every flushed iteration kept
    assert len(RrdReader(str(killed)).blueprints()) == 1
    assert good.path.read_bytes() == good_bytes                           # finished files are untouched
    assert finish_interrupted_recordings(logs, rerun_cli=RERUN) == []
    assert not list(logs.glob(".tmp-*"))


def texts_of(path: Path) -> list[str]:
    texts = column(path, "/log", "TextLog:text")
    return [t for batch in texts for t in (batch if isinstance(batch, list) else [batch])]


def test_shared_stream_writes_separate_recordings_with_their_own_ids(tmp_path):
    from acr.daemon.recorder import SHARED_STREAM_ID, SharedStream

    shared = SharedStream()
    paths = []
    for n_iter in (4, 2):
        rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW, stream=shared)
        run_inspection(ObserverGroup(rec), n_iter=n_iter)
        assert rec.wait_finished(60)
        paths.append(rec.path)
    assert [p.name for p in paths] == ["north-wall-inspection-20261214T043005Z.rrd",
                                       "north-wall-inspection-20261214T043005Z-1.rrd"]
    for path, n_iter in zip(paths, (4, 2)):
        verify(path)
        reader = RrdReader(str(path))
        # relabelled: the viewer opens the two files as two recordings, not one merged
        assert [r.recording_id for r in reader.recordings()] == [path.stem] != [SHARED_STREAM_ID]
        assert len(reader.blueprints()) == 1
        assert column(path, "/metrics/afd_px", "iteration") == list(range(n_iter))   # nothing of the other file
        assert sum("result: converged" in t for t in texts_of(path)) == 1
    assert not list(tmp_path.glob(".tmp-*"))
    with pytest.raises(StoreError, match="still writing"):      # one recording at a time per stream
        a = RerunRecorder(tmp_path, "apse", now=NOW, stream=shared)
        RerunRecorder(tmp_path, "apse", now=NOW, stream=shared)
    a.close()


def test_unrelabelled_file_gets_its_own_id_at_start_up(tmp_path):
    from acr.daemon.recorder import SHARED_STREAM_ID, SharedStream, finish_interrupted_recordings

    # a daemon stopped between close and relabelling: the file still carries the shared id
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW, stream=SharedStream(rerun_cli="/nonexistent"))
    run_inspection(rec, n_iter=2)
    rec.wait_finished(60)
    assert [r.recording_id for r in RrdReader(str(rec.path)).recordings()] == [SHARED_STREAM_ID]
    assert finish_interrupted_recordings(tmp_path) == [rec.path]
    reader = RrdReader(str(rec.path))
    assert [r.recording_id for r in reader.recordings()] == [rec.path.stem]
    assert len(reader.blueprints()) == 1
    assert column(rec.path, "/metrics/afd_px", "iteration") == [0, 1]
    verify(rec.path)


def test_daemon_logs_state_transitions_and_faults_into_the_recording(tmp_path):
    import dataclasses
    import threading

    from acr.daemon.config import parse_config
    from acr.daemon.control import ControlClient
    from acr.daemon.procedures import _SharedRecorderFactory
    from acr.daemon.service import Daemon
    from acr.drivers.errors import MotionTimeout
    from test_control import Gate, PointRig, _procedures, _wait, _wait_idle

    class FailingRig(PointRig):
        fail = False

        def move_relative(self, T_ee_new, timeout=60.0):
            if self.fail:
                raise MotionTimeout("x did not reach its target in 1 s", axis="x")
            return super().move_relative(T_ee_new, timeout)

    rig = FailingRig()
    factory = _SharedRecorderFactory()
    base = _procedures(rig, Gate())

    def run_inspection(rig_, ref, config, observer, hand_eye=None):   # as daemon/inspection.py: the result goes to observers
        result = base.run_inspection(rig_, ref, config, observer, hand_eye)
        observer.on_result(result)
        return result

    procs = dataclasses.replace(base, make_recorder=factory, run_inspection=run_inspection)
    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {"note": "n"}},
                        "daemon": {"client_timeout_s": 2.0, "logs_dir": str(tmp_path / "logs")},
                        "recording": {"enabled": True}}, tmp_path / "acr.toml", env={})
    d = Daemon(cfg, procedures=procs)
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
        assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
        job = _wait(client, client.request("inspect", site="wall")["job_id"])
        assert job["status"] == "done"
        factory._stream.wait(60)
        texts = texts_of(Path(job["recording"]))
        jid = job["job_id"]
        assert f"state -> inspecting: inspect wall (job {jid})" in texts
        assert "state inspecting -> inspecting/initialization: ref-aux" in texts
        assert "state inspecting/initialization -> inspecting/iterating: test" in texts
        assert f"job {jid} done; next state idle" in texts
        assert texts.index(f"job {jid} done; next state idle") > max(i for i, t in enumerate(texts) if t.startswith("result:"))
        rig.fail = True
        job = _wait(client, client.request("inspect", site="wall")["job_id"])
        assert client.request("status")["state"] == "fault"
        factory._stream.wait(60)
        texts = texts_of(Path(job["recording"]))
        assert any(s.startswith(f"job {job['job_id']} ") and "next state fault (motion" in s for s in texts), texts
        assert any(s.startswith("fault [motion_timeout]: axis x: x did not reach its target in 1 s") for s in texts), texts
    finally:
        d.request_stop("test end")
        t.join(10)


def test_change_map_is_logged_in_the_shown_reference_image_once(tmp_path):
    from acr.estimation.changes import detect_changes

    rec = RerunRecorder(tmp_path / "logs", "north-wall", image_max_side=64, now=NOW)
    from test_changes import _shade, _texture

    ref = make_reference(np.random.default_rng(3))
    ref = replace(ref, image=_shade(_texture(5, ref.image.shape[:2]), 0.8, 0.0))
    h, w = ref.image.shape[:2]
    assert (h, w) == (96, 128)                              # shown at 64 x 48: f = 0.5
    final = np.roll(ref.image, 2, axis=1).copy()            # the final image, 2 px to the right
    final[10:30, 22:42] = final[10:30, 22:42, ::-1]         # and a change of colour
    H = np.array([[1.0, 0, 2.0], [0, 1.0, 0], [0, 0, 1.0]])
    changes = detect_changes(ref.image, final, H_cur_ref=H)
    rec.on_changes(ref, final, changes)
    rec.close()
    assert "verified" in verify(rec.path)
    for entity in ("current_aligned", "difference", "probability", "map"):
        shown = images(rec.path, f"/world/ref_cam/changes/{entity}")
        assert len(shown) == 1 and shown[0].shape[:2] == (48, 64), entity
    # the reference is the camera's own image, once: no copy for the changes tab
    assert len(images(rec.path, "/world/ref_cam/image")) == 1
    assert not column(rec.path, "/changes/reference", "EncodedImage:blob")
    # the map: changed pixels opaque-ish red (BGRA), the rest transparent; the change at full-res
    # columns 20..39, rows 10..29 of the reference frame covers shown columns 10..19, rows 5..14
    overlay = images(rec.path, "/world/ref_cam/changes/map")[0]
    assert overlay.shape == (48, 64, 4)
    changed = overlay[..., 3] > 0
    assert changed[6:14, 11:19].all() and not changed[30:, 40:].any()
    strips = column(rec.path, "/world/ref_cam/changes/regions", "LineStrips2D:strips")
    assert len(strips[0]) == len(changes.regions) >= 1
    i = int(np.argmax([r.area_px for r in changes.regions]))   # (the roll also changed the first 2 columns)
    xy = np.asarray(strips[0][i])
    # outlines in the shown reference image: (full-res + 0.5) * 0.5 - 0.5
    assert abs(xy[:, 0].min() - 9.75) <= 1 and abs(xy[:, 0].max() - 19.25) <= 1
    # how the pair was registered, with its confidence, in the log line of the map
    texts = [t for b in column(rec.path, "/log", "TextLog:text") for t in b]
    assert any("registered by given (confidence 1.00)" in t for t in texts), texts
