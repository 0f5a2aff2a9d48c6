"""End to end: `acr daemon` as a subprocess with the sim profile (emulated rig, small CI scene).

Through the socket: capture a reference, run an inspection (with `acr inspect --wait --json`),
check the result, the stored bundle and the recording (`rerun rrd verify`, one entry per
iteration); kill -9 during an inspection, restart, check the aborted result is recorded and
that every file on disk is intact; malformed requests are answered and the daemon stays healthy.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from acr.daemon.profiles import profile_path
from acr.daemon.commands.service import start_daemon, stop_daemon, wait_ready
from acr.daemon.control import MAX_REQUEST_BYTES, ControlClient
from acr.daemon.persist import STATE_FILE, PersistedState
from acr.daemon.store import ReferenceStore

RERUN = Path(sys.executable).parent / "rerun"
if not RERUN.exists():
    RERUN = Path(shutil.which("rerun") or "rerun")
SITE = "demo"
# The twin's small CI scene keeps a whole inspection to seconds (twin/scenes/ci_small.toml).
E2E_RIG = 'type = "emulated"\nscene = "ci_small"\n'
AFD_CONVERGED_PX = 1.0      # the paper's real-site AFD is 1-2 px; the noise-light CI twin reaches ~0.2 px
# The start is 40 mm off (the CI scene's perturbation): at least 5x closer. The stop rule judges the
# image displacement (estimation/acr_policy.py), and a remaining error mostly along the optical axis
# moves the image little: a fresh-clone run converged with 5.45 mm left at AFD < 1 px.
FINAL_ERROR_MM = 8.0


def write_config(tmp_path: Path) -> Path:
    """The shipped sim profile with the [rig] table pointed at the CI scene."""
    text = profile_path().read_text()
    text = re.sub(r"\[rig\]\n(?:(?!\[).*\n)*", "[rig]\n" + E2E_RIG + "\n", text)
    path = tmp_path / "sim-e2e.toml"
    path.write_text(text)
    return path


class Running:
    def __init__(self, tmp_path: Path):
        self.tmp_path = tmp_path
        self.config = write_config(tmp_path)
        self.proc = None
        self.extra_env: dict | None = None

    def start(self) -> ControlClient:
        self.proc, self.socket, self.log = start_daemon(self.config, self.tmp_path, extra_env=self.extra_env)
        self.client = ControlClient(self.socket, timeout=30)
        wait_ready(self.proc, self.client, self.log, 120)
        return self.client

    def stop(self) -> int:
        return stop_daemon(self.proc, timeout=30)


@pytest.fixture
def daemon(tmp_path):
    r = Running(tmp_path)
    yield r
    if r.proc is not None and r.proc.poll() is None:
        r.proc.kill()
        r.proc.wait()


def wait_job(client, job_id, timeout=180.0, until=None):
    deadline = time.monotonic() + timeout
    while True:
        job = client.request("job", job_id=job_id)["job"]
        if job.get("status") in ("done", "failed") or (until is not None and until(job)):
            return job
        assert time.monotonic() < deadline, f"job {job_id} still {job}"
        time.sleep(0.1)


def capture_reference(client) -> dict:
    client.request("sim_lighting", epoch="reference")
    job = wait_job(client, client.request("reference_capture", site=SITE, note="e2e")["job_id"])
    assert job["status"] == "done", job
    return job


def rrd_iterations(path: Path) -> list[int]:
    from rerun.chunk import RrdReader

    its = []
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path == "/metrics/afd_px":
            batch = chunk.to_record_batch()
            if "iteration" in batch.schema.names:
                its += batch.column("iteration").to_pylist()
    return sorted(its)


def check_store_intact(state_dir: Path) -> tuple[int, int]:
    """Every reference and result bundle loads with its checksums; no leftovers of writes."""
    store = ReferenceStore(state_dir / "store")
    n_ref = n_res = 0
    for site in store.list_sites():
        for info in store.history(site):
            assert info.problem == "", info
            store.load_reference(site, info.id)          # verifies manifest + every checksum
            n_ref += 1
        for res in store.results(site):
            assert res.problem == "", res
            store.load_result(site, res.id)
            n_res += 1
    assert not [p for p in (state_dir / "store").rglob(".tmp-*")]
    json.loads((state_dir / STATE_FILE).read_text())    # the persisted state parses
    return n_ref, n_res


def test_reference_inspection_recording_and_bad_requests(daemon, tmp_path):
    client = daemon.start()
    ref_job = capture_reference(client)
    store = ReferenceStore(tmp_path / "state" / "store")
    ref = store.load_reference(SITE)
    assert ref.meta["reference_id"] == ref_job["reference_id"] and len(ref.features) >= 100
    assert ref.depth is not None and ref.depth.depth.size > 0

    client.request("sim_lighting", epoch="inspection")
    client.request("sim_disturb", seed=1)
    out = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "inspect", SITE, "--wait", "--json",
                          "--socket", str(daemon.socket)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["converged"] is True and res["outcome"] == "converged"
    assert 1 <= res["iterations"] <= 8
    assert res["afd_px"] < AFD_CONVERGED_PX
    assert res["final_error_mm"] < FINAL_ERROR_MM
    assert set(res["final_axis_positions"]) and all(isinstance(v, float) for v in res["final_axis_positions"].values())
    rec = Path(res["recording"])
    assert rec.parent == tmp_path / "logs" and rec.exists()
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(rec)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    assert rrd_iterations(rec) == [r["iteration"] for r in res["trace"]]   # one entry per iteration
    hist = client.request("history", site=SITE)
    assert [r["outcome"] for r in hist["results"]] == ["converged"]
    # The change map of the final image is stored with the result and listed by the history;
    # the first inspection has no history (all regions new), the second is compared with it.
    # (Whether the twin's changes are found under its side light is measured by
    # benchmarks/change_bench.py, not asserted here; known/new itself: tests/test_changes.py.)
    ch = res["changes"]
    assert hist["results"][0]["changes"]["n_regions"] == ch["n_regions"] == len(ch["regions"])
    assert ch["n_new"] == ch["n_regions"] and ch["compared_with_results"] == 0
    assert 0.5 < ch["comparable_fraction"] <= 1.0 and ch["changed_fraction"] < 0.05
    assert all(r["area_mm2"] is not None and r["area_mm2"] > 0 for r in ch["regions"])
    client.request("sim_disturb", seed=2)
    job = wait_job(client, client.request("inspect", site=SITE)["job_id"], timeout=300)
    assert job["status"] == "done", job
    second = client.request("history", site=SITE)["results"][-1]["changes"]
    assert second["compared_with_results"] == 1 and second["n_new"] + second["n_known"] == second["n_regions"]
    text = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "history", SITE, "--socket", str(daemon.socket)],
                          capture_output=True, text=True, timeout=60).stdout
    assert len(re.findall(r"changes: \d+ regions \(\d+ new, \d+ known\)", text)) == 2, text

    bad = [
        b"{oops\n", b"42\n", b'{"cmd": "fly"}\n', b'{"cmd": "inspect"}\n', b'{"cmd": "inspect", "site": 1}\n',
        b'{"cmd": "history", "site": "demo", "limit": "all"}\n', b'{"cmd": "status", "extra": 1}\n',
        b'{"cmd": "status", "pad": "' + b"y" * (MAX_REQUEST_BYTES + 1) + b'"}\n',
    ]
    for payload in bad:
        reply = client.raw(payload)
        assert reply["ok"] is False and reply["error"] == "request" and reply["message"], (payload[:40], reply)
    with pytest.raises(Exception, match="unknown site"):
        client.request("inspect", site="nowhere")
    st = client.request("status")
    assert st["state"] == "idle" and st["fault"] is None
    assert daemon.stop() == 0
    assert not daemon.socket.exists()                     # clean shutdown removes the socket
    assert check_store_intact(tmp_path / "state") == (1, 2)


def test_kill_during_inspection_then_restart_records_aborted(daemon, tmp_path):
    client = daemon.start()
    capture_reference(client)
    client.request("sim_lighting", epoch="inspection")
    client.request("sim_disturb", seed=2)
    job_id = client.request("inspect", site=SITE)["job_id"]
    wait_job(client, job_id, until=lambda j: (j.get("progress") or {}).get("iteration", 0) >= 1)
    os.kill(daemon.proc.pid, signal.SIGKILL)
    daemon.proc.wait()
    persisted = PersistedState(tmp_path / "state").load()       # what the restart will read
    assert persisted.activity == "inspecting" and persisted.site == SITE and persisted.iteration >= 1
    killed_rec = Path(persisted.recording)

    client = daemon.start()                              # same directories: recovery at start
    st = client.request("status")
    assert st["state"] == "idle"
    assert st["recovered"]["interrupted"] == "inspecting" and st["recovered"]["job_id"] == job_id
    # the killed recording (flushed per iteration, no footer) was finished at start: it verifies
    # and holds every iteration completed before the kill
    assert st["recovered"]["finished_recordings"] == [str(killed_rec)]
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(killed_rec)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    assert set(range(persisted.iteration + 1)) <= set(rrd_iterations(killed_rec))
    # and it says what happened to it
    assert st["recovered"]["recording_marked"] is True
    from rerun.chunk import RrdReader

    texts = [t for ch in RrdReader(str(killed_rec)).stream().to_chunks() if ch.entity_path == "/log"
             for b in ch.to_record_batch().column("TextLog:text").to_pylist() for t in b]
    assert texts[-1].startswith(f"aborted at restart: the inspecting of job {job_id} was interrupted after "
                                f"iteration {persisted.iteration}")
    results = client.request("history", site=SITE)["results"]
    assert [r["outcome"] for r in results] == ["aborted"]
    assert results[0]["path"] and st["recovered"]["result_id"] == results[0]["id"]
    assert results[0]["iterations"] == persisted.iteration
    # the daemon still works after recovery: a new inspection runs to the end
    job = wait_job(client, client.request("inspect", site=SITE)["job_id"])
    assert job["status"] == "done" and job["result"]["outcome"] in ("converged", "not_converged")
    assert daemon.stop() == 0
    n_ref, n_res = check_store_intact(tmp_path / "state")
    assert (n_ref, n_res) == (1, 2)


def test_sigterm_during_inspection_aborts_and_stops_cleanly(daemon, tmp_path):
    client = daemon.start()
    capture_reference(client)
    client.request("sim_lighting", epoch="inspection")
    client.request("sim_disturb", seed=3)
    job_id = client.request("inspect", site=SITE)["job_id"]
    wait_job(client, job_id, until=lambda j: (j.get("progress") or {}).get("phase") == "iterating")
    t0 = time.monotonic()
    daemon.proc.send_signal(signal.SIGTERM)
    assert daemon.proc.wait(timeout=60) == 0
    stop_s = time.monotonic() - t0
    assert stop_s < 30.0                                  # at most one estimation step to finish
    assert not daemon.socket.exists()
    persisted = json.loads((tmp_path / "state" / STATE_FILE).read_text())
    assert persisted["activity"] == "idle"               # nothing left to recover
    store = ReferenceStore(tmp_path / "state" / "store")
    results = store.results(SITE)
    assert [r.outcome for r in results] == ["aborted"]
    log = daemon.log.read_text()
    assert "stopping: SIGTERM" in log or "-> stopping" in log
    check_store_intact(tmp_path / "state")
