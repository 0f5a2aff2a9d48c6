"""Stop means abort (issue 19): an abort asked during the change map ends the job as aborted;
`acr inspect --wait` aborts its own job on SIGINT/SIGTERM and exits 8; the inspection unit never
starts a stopped daemon."""
from __future__ import annotations

import numpy as np

from acr.daemon.inspection import capture_reference, run_inspection
from acr.daemon.records import Outcome
from acr.estimation.policies import make_policy
from acr.estimation.geometry import Pose
from test_inspection_loop import CONFIG, HAND_EYE, Recorder, TinyPlaneRig


class AbortAtChanges(Recorder):
    """Asks to abort once the change-map phase has begun (an operator's `acr abort` then)."""

    def __init__(self):
        super().__init__()
        self.phases: list[str] = []
        self.changes_seen = 0

    def on_phase(self, phase, detail=""):
        self.phases.append(phase)

    def on_changes(self, reference, final_image, changes):
        self.changes_seen += 1

    def should_abort(self):
        return "changes" in self.phases


def test_abort_during_the_change_map_ends_the_job_aborted():
    rig = TinyPlaneRig(HAND_EYE, seed=2)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(np.eye(3), [0.004, 0.0, 0.0]))
    assert CONFIG.change_detection
    obs = AbortAtChanges()
    result = run_inspection(rig, ref, make_policy("i2acr"), CONFIG, obs)
    assert "changes" in obs.phases                       # the loop ended and the change map began
    assert result.outcome is Outcome.ABORTED and result.reason == "aborted during the change map"
    assert result.changes is None and obs.changes_seen == 0


# ------------------------------------------------------------------ acr inspect --wait, stopped
import os  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from test_control import _wait, daemon_env  # noqa: E402,F401 (fixture)

from acr.daemon import exit_codes  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _inspect_wait(socket_path) -> subprocess.Popen:
    env = {**os.environ, "ACR_SOCKET": str(socket_path), "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "acr.daemon.cli", "inspect", "wall", "--wait", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)


def _running_job(client, timeout=30.0) -> int:
    deadline = time.monotonic() + timeout
    while True:
        job = client.request("status")["job"]
        if job is not None and job["kind"] == "inspect":
            return job["job_id"]
        assert time.monotonic() < deadline, "the inspection never started"
        time.sleep(0.05)


@pytest.mark.parametrize("signum, exit_code", [(signal.SIGINT, exit_codes.FAILED), (signal.SIGTERM, -signal.SIGTERM)])
def test_a_stopped_inspect_wait_aborts_its_job(daemon_env, signum, exit_code):
    d, client, rig, gate = daemon_env()
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    gate.proceed.clear()                                  # the inspection waits between iterations
    p = _inspect_wait(d.config.daemon.socket_path)
    try:
        job_id = _running_job(client)
        assert gate.at_iteration.wait(30)
        time.sleep(0.5)                                   # the client is polling its job
        p.send_signal(signum)
        out, err = p.communicate(timeout=60)
    finally:
        p.kill()
    job = client.request("job", job_id=job_id)["job"]
    assert job["status"] == "done" and job["result"]["outcome"] == "aborted", job   # old code: it went on
    assert p.returncode == exit_code, err                 # SIGINT: 8 (aborted); SIGTERM: dies of it (clean stop)
    assert f"aborting job {job_id}" in err
    import json

    assert json.loads(out)["outcome"] == "aborted"        # the aborted job's own result, printed
    assert client.request("status")["state"] == "idle"


def test_abort_of_one_job_leaves_a_queued_other_alone(daemon_env):
    d, client, rig, gate = daemon_env({"queue_inspections": True})
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    gate.proceed.clear()
    first = client.request("inspect", site="wall")["job_id"]
    assert gate.at_iteration.wait(10)
    second = client.request("inspect", site="wall")["job_id"]
    r = client.request("abort", job_id=second)
    assert (r["aborting"], r["dropped_queued"]) == (False, 1)
    assert client.request("status")["job"]["job_id"] == first           # the running one goes on
    gate.proceed.set()
    assert _wait(client, first)["result"]["outcome"] == "converged"


def test_the_inspection_unit_never_starts_a_stopped_daemon_and_aborts_on_stop():
    from test_systemd_units import UNITS, unit_settings

    s = unit_settings(UNITS / "acr-inspect@.service")
    assert "Requires" not in s and "BindsTo" not in s and "Wants" not in s      # old: Requires= started it
    assert s["Requisite"] == ["acr.service"] and s["After"] == ["acr.service"] and s["PartOf"] == ["acr.service"]
    assert s["KillSignal"] == ["SIGTERM"]                 # what daemon/commands/follow.py aborts on
    stop_s = float(s["TimeoutStopSec"][0].rstrip("s"))
    from acr.daemon.commands.follow import ABORT_WAIT_S

    assert stop_s > ABORT_WAIT_S                          # systemd waits for the aborted result
