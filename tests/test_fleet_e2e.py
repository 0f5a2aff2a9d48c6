"""Slow: `acr daemon` itself (sim profile, emulated rig, the real recorder) with a [fleet]
section: a reference capture and an inspection reach the broker and the store, and the
recording fetched back with `acr fleet fetch` is the rig's own file, byte for byte, and a
valid Rerun recording (the iterations it holds)."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from acr.daemon.cli import main
from fleet_services import S3_ENV, Collector, s3_client, s3_url, shared_broker_url  # noqa: F401  (fixtures)
from test_daemon_e2e import SITE, Running, capture_reference, rrd_iterations, wait_job

pytestmark = pytest.mark.slow


def test_acr_daemon_publishes_and_uploads_a_real_inspection(tmp_path, shared_broker_url, s3_url, capsys, monkeypatch):
    for k, v in S3_ENV.items():
        monkeypatch.setenv(k, v)
    s3_client(s3_url).create_bucket(Bucket="e2e")
    r = Running(tmp_path)
    r.config.write_text(r.config.read_text() + f'\n[fleet]\nrig = "e2e"\nbroker = "{shared_broker_url}"\n'
                        f'store_endpoint = "{s3_url}"\nbucket = "e2e"\ninsecure = true\nretry_max_s = 1\n')
    r.extra_env = dict(S3_ENV)
    collector = Collector(shared_broker_url)
    try:
        client = r.start()
        capture_reference(client)
        client.request("sim_lighting", epoch="inspection")
        client.request("sim_disturb", seed=1)
        job = wait_job(client, client.request("inspect", site=SITE)["job_id"])
        assert job["status"] == "done", job
        results = collector.wait_for("e2e", "result", 2, timeout=60)
        inspection = results[-1]
        assert inspection["outcome"] == job["result"]["outcome"] and inspection["motions"] == job["result"]["iterations"]
        n = sum(len(x["artifacts"]) for x in results)
        collector.wait_for("e2e", "artifact", n, timeout=120)
        capsys.readouterr()
        assert main(["fleet", "fetch", "e2e", SITE, "--endpoint", s3_url, "--bucket", "e2e",
                     "--out", str(tmp_path / "fetched"), "--json"]) == 0
        fetched = Path(json.loads(capsys.readouterr().out)["path"])
        local = Path(job["result"]["recording"])
        assert hashlib.sha256(fetched.read_bytes()).digest() == hashlib.sha256(local.read_bytes()).digest()
        assert rrd_iterations(fetched) == rrd_iterations(local) and rrd_iterations(fetched)
        assert r.stop() == 0
    finally:
        collector.close()
        if r.proc is not None and r.proc.poll() is None:
            r.proc.kill()
