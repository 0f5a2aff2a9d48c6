"""The kill -9 matrix (slow): `acr daemon` (sim profile, emulated rig) killed with SIGKILL in
each state (idle, capturing a reference, inspecting, stopping) and at every file write of a
job: just before and just after each commit (the rename or replace of the state file, the
progress file, a reference or result bundle, the `current` pointer, the recording) and in the
middle of a bundle (a member's and the manifest's fsync). Then restarted on the same
directories: it starts, records what was interrupted, every stored bundle verifies, no temp
file is left, and it runs a job afterwards.

The write moments come from a ``sitecustomize`` put on the child's PYTHONPATH (test code, not
the product's): it wraps os.replace, os.rename and os.fsync and SIGKILLs the process at the
n-th call on a matching path once the test has created the arm file."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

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
def _recapture_and_stop(r: Running, tmp_path) -> None:
    """The daemon still works after the recovery: a (re)capture runs to the end, the daemon stops
    cleanly and every stored bundle verifies."""
    client = r.client
    client.request("sim_lighting", epoch="reference")
    job = wait_job(client, client.request("reference_capture", site=SITE, force=True)["job_id"])
    assert job["status"] == "done", job
    assert r.stop() == 0
    check_store_intact(tmp_path / "state")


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
        _recapture_and_stop(r, tmp_path)
    finally:
        if r.proc is not None and r.proc.poll() is None:
            r.proc.kill()
            r.proc.wait()


def client_results(r: Running) -> list[dict]:
    return r.client.request("history", site=SITE)["results"]


_KILL_HOOK = """
import os, signal
_spec = os.environ.get("ACR_TEST_KILL_AT", "")
_arm = os.environ.get("ACR_TEST_KILL_ARM", "")
if _spec and _arm:
    _call, _pattern, _when, _nth = _spec.split("|")
    _seen = [0]

    def _hit(call, path):
        if call != _call or _pattern not in str(path) or not os.path.exists(_arm):
            return False
        _seen[0] += 1
        return _seen[0] == int(_nth)

    def _wrap(name, path_of):
        real = getattr(os, name)

        def wrapped(*args, **kw):
            hit = _hit(name, path_of(*args))
            if hit and _when == "before":
                os.kill(os.getpid(), signal.SIGKILL)
            out = real(*args, **kw)
            if hit:
                os.kill(os.getpid(), signal.SIGKILL)
            return out
        setattr(os, name, wrapped)

    _wrap("replace", lambda src, dst, *a: dst)
    _wrap("rename", lambda src, dst, *a: src)       # the store renames .tmp-ID to ID
    _wrap("fsync", lambda fd: os.readlink(f"/proc/self/fd/{fd}") if isinstance(fd, int) else fd)
"""

# (job, os call, path substring, before/after, n-th matching call after the job was asked for)
WRITES = [
    ("capture", "replace", "daemon-state.json", "before", 1),      # the job starts: its activity
    ("capture", "replace", "daemon-state.json", "after", 1),
    ("capture", "fsync", "/references/.tmp-", "before", 1),       # a bundle's first member
    ("capture", "fsync", "manifest.json", "before", 1),           # the bundle's last member
    ("capture", "rename", "/references/.tmp-", "before", 1),      # the bundle's commit
    ("capture", "rename", "/references/.tmp-", "after", 1),
    ("capture", "replace", "/current", "before", 1),              # the site's pointer
    ("capture", "replace", "/current", "after", 1),
    ("capture", "replace", ".rrd", "before", 1),                  # the recording's relabelling
    ("capture", "replace", ".rrd", "after", 1),
    ("capture", "replace", "daemon-state.json", "before", 2),      # the job ends: idle again
    ("inspect", "replace", "daemon-state.json", "after", 1),
    ("inspect", "replace", "daemon-progress.json", "after", 1),   # iteration 0's progress
    ("inspect", "fsync", "/results/.tmp-", "before", 1),
    ("inspect", "rename", "/results/.tmp-", "before", 1),
    ("inspect", "rename", "/results/.tmp-", "after", 1),
    ("inspect", "replace", ".rrd", "before", 1),
    ("inspect", "replace", "daemon-state.json", "before", 2),
]


@pytest.mark.parametrize("job, call, pattern, when, nth", WRITES,
                         ids=[f"{j}-{c}-{p.strip('/.')}-{w}-{n}" for j, c, p, w, n in WRITES])
def test_kill_minus_9_at_every_file_write(tmp_path, job, call, pattern, when, nth):
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(_KILL_HOOK)
    arm = tmp_path / "arm"
    r = Running(tmp_path)
    r.extra_env = {"PYTHONPATH": os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                   "ACR_TEST_KILL_AT": f"{call}|{pattern}|{when}|{nth}", "ACR_TEST_KILL_ARM": str(arm)}
    try:
        client = r.start()
        if job == "inspect":
            capture_reference(client)
            client.request("sim_lighting", epoch="inspection")
            client.request("sim_disturb", seed=4)
        else:
            client.request("sim_lighting", epoch="reference")
        arm.touch()
        if job == "capture":
            client.request("reference_capture", site=SITE, force=True)
        else:
            client.request("inspect", site=SITE)
        assert r.proc.wait(timeout=300) == -signal.SIGKILL, f"not killed at {call} {pattern} {when} {nth}"
        arm.unlink()
        st = _restart_and_check(r)
        interrupted = (st.get("recovered") or {}).get("interrupted")
        print(f"KILL {job} {call} {pattern} {when} {nth}: restarted {st['state']}, interrupted {interrupted}")
        results = client_results(r)
        if job == "inspect" and interrupted == "inspecting":
            assert results and results[-1]["outcome"] in ("aborted", "converged", "not_converged"), results
        _recapture_and_stop(r, tmp_path)
        assert not [p for p in (tmp_path / "state").rglob(".tmp-*")], "temp files left"
    finally:
        if r.proc is not None and r.proc.poll() is None:
            r.proc.kill()
            r.proc.wait()
