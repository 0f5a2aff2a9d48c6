"""The kill -9 matrix (slow): `acr daemon` (sim profile, emulated rig) killed with SIGKILL in
each state (idle, capturing a reference, inspecting, stopping) and at moments spread over the
job's file writes (state file, progress file, bundle, pointer, recording), then restarted on the
same directories: it starts, records what was interrupted, every stored bundle verifies, no
temp file is left, and it runs a job afterwards."""
from __future__ import annotations

import os
import signal
import time

import pytest

from test_daemon_e2e import SITE, Running, capture_reference, check_store_intact, wait_job

pytestmark = pytest.mark.slow


def _kill(r: Running) -> None:
    os.kill(r.proc.pid, signal.SIGKILL)
    r.proc.wait()


def _restart_and_check(r: Running) -> dict:
    client = r.start()
    st = client.request("status")
    assert st["state"] in ("idle", "fault"), st
    check_store_intact(r.tmp_path / "state")
    assert not list((r.tmp_path / "state").glob(".*.tmp"))
    return st


@pytest.mark.parametrize("moment", ["idle", "capturing_early", "capturing_late", "inspecting_0", "inspecting_1",
                                    "stopping"])
def test_kill_minus_9_then_restart(tmp_path, moment):
    r = Running(tmp_path)
    try:
        client = r.start()
        if moment != "capturing_early" and moment != "capturing_late":
            capture_reference(client)
        if moment == "idle":
            _kill(r)
        elif moment.startswith("capturing"):
            client.request("sim_lighting", epoch="reference")
            job_id = client.request("reference_capture", site=SITE)["job_id"]
            if moment == "capturing_late":
                wait_job(client, job_id, until=lambda j: (j.get("progress") or {}).get("phase") is not None)
            time.sleep(0.5 if moment == "capturing_early" else 2.0)
            _kill(r)
        elif moment.startswith("inspecting"):
            client.request("sim_lighting", epoch="inspection")
            client.request("sim_disturb", seed=4)
            job_id = client.request("inspect", site=SITE)["job_id"]
            it = int(moment[-1])
            wait_job(client, job_id, until=lambda j: (j.get("progress") or {}).get("phase") == "iterating"
                     and (j.get("progress") or {}).get("iteration", 0) >= it)
            _kill(r)
        else:
            r.proc.send_signal(signal.SIGTERM)
            time.sleep(0.05)                                # inside the shutdown path
            if r.proc.poll() is None:
                _kill(r)
            else:
                r.proc.wait()
        st = _restart_and_check(r)
        if moment.startswith("inspecting"):
            assert st["recovered"]["interrupted"] == "inspecting"
            results = client_results(r)
            assert results and results[-1]["outcome"] == "aborted"
        # the daemon still works: a (re)capture runs to the end
        client = r.client
        client.request("sim_lighting", epoch="reference")
        job = wait_job(client, client.request("reference_capture", site=SITE, force=True)["job_id"])
        assert job["status"] == "done", job
        assert r.stop() == 0
        check_store_intact(tmp_path / "state")
    finally:
        if r.proc is not None and r.proc.poll() is None:
            r.proc.kill()
            r.proc.wait()


def client_results(r: Running) -> list[dict]:
    return r.client.request("history", site=SITE)["results"]
