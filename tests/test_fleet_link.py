"""The fleet link with the real parts: Mosquitto, moto's S3 server and the real daemon (its
state machine, control socket, store and fleet link) in its own process, on in-test procedures
(tests/fleet_rig.py) so that a job takes a second. Loopback only (tests/fleet_services.py)."""
from __future__ import annotations

import hashlib
import json
import signal
import time
from pathlib import Path

from acr.daemon import exit_codes
from acr.daemon.cli import main
from fleet_services import (  # noqa: F401  (fixtures)
    S3_ENV, SITE, Collector, MotoS3, arrival, Mosquitto, RigProcess, broker, free_port, make_ca, make_client_cert, rig_config, s3_client,
    s3_url,
    shared_broker_url,
)


def _bucket(url: str, tmp_path: Path) -> str:
    name = f"acr-{tmp_path.name.lower().replace('_', '-')[-40:]}".strip("-")
    s3_client(url).create_bucket(Bucket=name)
    return name


def _objects(url: str, bucket: str) -> dict[str, dict]:
    s3 = s3_client(url)
    out = {}
    for o in s3.list_objects_v2(Bucket=bucket).get("Contents", []):
        out[o["Key"]] = s3.head_object(Bucket=bucket, Key=o["Key"])
    return out


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_artifacts(url: str, bucket: str, artifacts: list[dict], results: list[dict]) -> None:
    """Every key a result names is in the store, announced once, with the size and digest announced."""
    stored = _objects(url, bucket)
    named = [k for r in results for k in r["artifacts"]]
    assert named and sorted(named) == sorted(stored), (named, list(stored))
    announced = {a["key"]: a for a in artifacts}
    assert sorted(announced) == sorted(named)
    for key, head in stored.items():
        assert head["ContentLength"] == announced[key]["size"]
        assert head["Metadata"]["sha256"] == announced[key]["sha256"]


def _in_order(*collectors: Collector, rig: str) -> None:
    """Every queued message arrived in the order it was queued (seq), across the collectors."""
    seqs = arrival(list(collectors), rig)
    assert seqs == sorted(seqs), seqs


def test_inspection_events_and_artifacts_arrive(tmp_path, shared_broker_url, s3_url, capsys, monkeypatch):
    for k, v in S3_ENV.items():          # `acr fleet fetch` finds them through boto3's chain
        monkeypatch.setenv(k, v)
    bucket = _bucket(s3_url, tmp_path)
    rig_name = f"rig-{free_port()}"
    collector = Collector(shared_broker_url)
    rig = RigProcess(rig_config(tmp_path, rig_name, shared_broker_url, store_url=s3_url, bucket=bucket))
    try:
        rig.start()
        ref = rig.run_job("reference_capture")
        job = rig.run_job("inspect")
        assert ref["status"] == "done" and job["result"]["outcome"] == "converged", job
        link = rig.wait_drained()
        assert link["faults"] == [] and link["connected"]
        starts = collector.wait_for(rig_name, "job", 2)
        results = collector.wait_for(rig_name, "result", 2)
        n_artifacts = sum(len(r["artifacts"]) for r in results)
        artifacts = collector.wait_for(rig_name, "artifact", n_artifacts)
        assert [s["kind"] for s in starts] == ["reference_capture", "inspect"]
        assert [r["job"] for r in results] == [s["job"] for s in starts]          # the job names the pair
        last = results[-1]
        assert last["outcome"] == "converged" and last["motions"] == 3 and last["changed_area_px"] == 12.5
        assert last["result_id"] == job["result_id"] and last["software_version"]
        # the reference bundle, the result bundle (result, final image, change map), each recording
        names = {k.rsplit("/", 1)[1] for k in last["artifacts"]}
        assert {"result.json", "final.png", "change_map.png", "manifest.json", "recording.rrd"} <= names
        assert any("/references/" in k for k in results[0]["artifacts"])
        _check_artifacts(s3_url, bucket, artifacts, results)
        _in_order(collector, rig=rig_name)
        recording = Path(job["recording"])
        assert _objects(s3_url, bucket)[f"{rig_name}/{SITE}/{last['job']}/recording.rrd"]["Metadata"]["sha256"] \
            == _sha(recording)

        # the operator's side: status over the broker, the recording from the store
        capsys.readouterr()
        assert main(["fleet", "status", "--broker", shared_broker_url, "--json"]) == 0
        rows = {r["rig"]: r for r in json.loads(capsys.readouterr().out)}
        row = rows[rig_name]
        assert row["state"] == "idle" and row["online"] is True and row["open_faults"] == []
        assert row["last_result"]["job"] == last["job"] and row["last_result"]["outcome"] == "converged"
        assert time.time() - row["last_seen"] < 60
        assert main(["fleet", "fetch", rig_name, SITE, "--endpoint", s3_url, "--bucket", bucket,
                     "--out", str(tmp_path / "fetched"), "--json"]) == 0
        fetched = json.loads(capsys.readouterr().out)
        assert fetched["job"] == last["job"] and _sha(Path(fetched["path"])) == _sha(recording)
        assert fetched["open"] == f"rerun {fetched['path']}"
        assert main(["fleet", "fetch", rig_name, SITE, "000099-20200101T000000Z", "--endpoint", s3_url,
                     "--bucket", bucket]) == exit_codes.NOT_FOUND
        # a clean stop leaves the retained status "offline"
        assert rig.stop() == 0
        capsys.readouterr()
        assert main(["fleet", "status", "--broker", shared_broker_url, "--json"]) == 0
        row = {r["rig"]: r for r in json.loads(capsys.readouterr().out)}[rig_name]
        assert row["state"] == "offline" and row["online"] is False
    finally:
        rig.kill()
        collector.close()


def test_broker_killed_mid_inspection_then_restarted_everything_arrives(tmp_path, broker, s3_url):
    bucket = _bucket(s3_url, tmp_path)
    collector = Collector(broker.url)
    rig = RigProcess(rig_config(tmp_path, "mid", broker.url, store_url=s3_url, bucket=bucket),
                     env={"ACR_TEST_ITERATION_S": "0.4"})
    try:
        rig.start()
        assert rig.run_job("reference_capture")["status"] == "done"
        rig.wait_drained()
        job_id = rig.client.request("inspect", site=SITE)["job_id"]
        while rig.client.request("job", job_id=job_id)["job"].get("progress", {}).get("phase") != "iterating":
            time.sleep(0.02)
        broker.kill()                                              # mid-inspection
        t0 = time.monotonic()
        while rig.client.request("job", job_id=job_id)["job"].get("status") not in ("done", "failed"):
            time.sleep(0.05)
        job = rig.client.request("job", job_id=job_id)["job"]
        assert job["result"]["outcome"] == "converged", job         # the inspection did not notice
        assert time.monotonic() - t0 < 5.0
        deadline = time.monotonic() + 10
        while "broker_unreachable" not in [f["fault"] for f in rig.fleet()["faults"]]:
            assert time.monotonic() < deadline, rig.fleet()
            time.sleep(0.1)
        queued = rig.fleet()["outbox"]
        assert queued["events"] >= 1 and queued["level"] == "ok"
        # restarted later: the rig is held while the new broker and its subscriber come up, so
        # that the subscriber sees everything the rig sends from then on
        rig.proc.send_signal(signal.SIGSTOP)
        broker.start()
        late = Collector(broker.url)
        rig.proc.send_signal(signal.SIGCONT)
        link = rig.wait_drained()
        assert link["faults"] == [] and link["connected"]
        results = late.wait_for("mid", "result", 1)
        assert results[0]["outcome"] == "converged" and results[0]["result_id"] == job["result_id"]
        assert [s["kind"] for s in collector.of("mid", "job") + late.of("mid", "job")] == ["reference_capture", "inspect"]
        all_results = collector.of("mid", "result") + results
        n = sum(len(r["artifacts"]) for r in all_results)
        artifacts = collector.of("mid", "artifact") + late.wait_for("mid", "artifact", n - len(collector.of("mid", "artifact")))
        _check_artifacts(s3_url, bucket, artifacts, all_results)
        _in_order(collector, late, rig="mid")
        late.close()
    finally:
        rig.kill()
        collector.close()


def test_rig_killed_9_with_a_full_outbox_everything_arrives_after_restart(tmp_path):
    """Broker and store down from the start: three inspections fill the outbox, a fourth is
    killed -9 mid-way; the services come up; the restarted rig sends everything, in order,
    each item once at least, and the interrupted job's result says it was interrupted."""
    broker = Mosquitto(tmp_path / "mosquitto")
    store = MotoS3(tmp_path / "moto")
    rig = RigProcess(rig_config(tmp_path, "killed", broker.url, store_url=store.url, bucket="fleet"),
                     env={"ACR_TEST_ITERATION_S": "0.3"})
    try:
        rig.start()
        jobs = [rig.run_job("reference_capture")] + [rig.run_job("inspect") for _ in range(3)]
        assert [j["status"] for j in jobs] == ["done"] * 4
        assert all(j["result"]["outcome"] == "converged" for j in jobs[1:])
        job_id = rig.client.request("inspect", site=SITE)["job_id"]
        while rig.client.request("job", job_id=job_id)["job"].get("progress", {}).get("phase") != "iterating":
            time.sleep(0.02)
        queued = rig.fleet()["outbox"]
        # 5 starts, 4 results, the opening fault state; 4 recordings, the reference's 6 files, 3 x 4 result files
        assert queued["events"] == 10 and queued["uploads"] == 4 + 6 + 3 * 4, queued
        assert {f["fault"] for f in rig.fleet()["faults"]} >= {"broker_unreachable", "store_unreachable"}
        rig.kill()
        broker.start()
        store.start()
        s3_client(store.url).create_bucket(Bucket="fleet")
        collector = Collector(broker.url)
        rig.start()
        link = rig.wait_drained()
        assert link["faults"] == [] and link["outbox"]["dropped"] == 0
        starts = collector.wait_for("killed", "job", 5)
        results = collector.wait_for("killed", "result", 5)
        artifacts = collector.wait_for("killed", "artifact", 22)
        assert [r["result_id"] for r in results[1:4]] == [j["result_id"] for j in jobs[1:]]
        assert [r["job"] for r in results] == [s["job"] for s in starts]
        assert results[4]["outcome"] == "aborted" and "interrupted" in results[4]["fault"]["error"]
        _check_artifacts(store.url, "fleet", artifacts, results)
        _in_order(collector, rig="killed")
        collector.close()
    finally:
        rig.kill()
        broker.kill()
        store.kill()


def test_wrong_credentials_are_named_faults_and_the_inspection_runs(tmp_path, s3_url):
    """A wrong broker password (from $CREDENTIALS_DIRECTORY, as LoadCredential= gives it) and a
    bucket that does not exist: each a named link fault, said once in the journal; the rig's
    own state and its inspections are untouched, and everything stays queued."""
    broker = Mosquitto(tmp_path / "mosquitto", passwords={"north": "right"}).start()
    (tmp_path / "creds").mkdir()
    (tmp_path / "creds" / "mqtt-password").write_text("wrong\n")
    config = rig_config(tmp_path, "north", broker.url, store_url=s3_url, bucket="no-such-bucket",
                        extra='username = "north"\npassword_file = "mqtt-password"\n')
    rig = RigProcess(config, env={"CREDENTIALS_DIRECTORY": str(tmp_path / "creds")})
    try:
        rig.start()
        assert rig.run_job("reference_capture")["status"] == "done"
        job = rig.run_job("inspect")
        assert job["result"]["outcome"] == "converged"
        deadline = time.monotonic() + 20
        while not {"broker_auth", "store_bucket"} <= {f["fault"] for f in rig.fleet()["faults"]}:
            assert time.monotonic() < deadline, rig.fleet()
            time.sleep(0.1)
        faults = {f["fault"]: f["message"] for f in rig.fleet()["faults"]}
        assert "refused" in faults["broker_auth"] and "bucket does not exist" in faults["store_bucket"], faults
        assert rig.client.request("status")["state"] == "idle"      # the rig's own state is untouched
        queued = rig.fleet()["outbox"]
        assert queued["events"] == 5 and queued["uploads"] == 7 + 5, queued   # kept for when they are fixed
        log = (tmp_path / "rig.log").read_text()
        assert log.count("fleet link fault broker_auth") == 1        # the journal says it once
        assert log.count("fleet link fault store_bucket") == 1
    finally:
        rig.kill()
        broker.kill()


def test_tls_broker_checked_against_the_ca_file_and_a_wrong_ca_is_a_named_fault(tmp_path):
    """mqtts:// with ca_file: the link connects and delivers; with a CA that did not sign the
    broker's certificate it does not, and says why (broker_tls)."""
    from acr.daemon.config import parse_config
    from acr.daemon.fleet.link import FleetLink

    ca, cert, key = make_ca(tmp_path / "pki")
    other_ca, _, _ = make_ca(tmp_path / "other", "other")
    tls = Mosquitto(tmp_path / "mosquitto", tls=(cert, key)).start()
    links = []
    try:
        for name, ca_file in (("good", ca), ("bad", other_ca)):
            cfg = parse_config({"rig": {"type": "test"}, "fleet": {"rig": name, "broker": tls.url, "ca_file": str(ca_file),
                                                                      "retry_max_s": 1}}, tmp_path / name / "acr.toml", env={})
            link = FleetLink(cfg.fleet, tmp_path / name / "state", tmp_path / name / "store", "test")
            link.start()
            link.state_changed("idle", None)
            links.append(link)
        good, bad = links
        deadline = time.monotonic() + 20
        while not (good.status()["connected"] and good.outbox.stats().events == 0
                   and "broker_tls" in [f["fault"] for f in bad.status()["faults"]]):
            assert time.monotonic() < deadline, (good.status(), bad.status())
            time.sleep(0.1)
        assert good.status()["faults"] == [] and good.publisher.sent >= 1
        assert not bad.status()["connected"] and bad.outbox.stats().events == 1
        assert "certificate verify failed" in bad.status()["faults"][0]["message"]
    finally:
        for link in links:
            link.close()
        tls.kill()


def test_tls_client_certificate(tmp_path):
    """A broker that requires client certificates: the rig's client_cert/client_key (the key
    from $CREDENTIALS_DIRECTORY) let it in; without them the handshake fails, a named fault."""
    from acr.daemon.config import parse_config
    from acr.daemon.fleet.link import FleetLink

    ca, cert, key = make_ca(tmp_path / "pki")
    client_cert, client_key = make_client_cert(tmp_path / "pki")
    broker = Mosquitto(tmp_path / "mosquitto", tls=(cert, key), client_ca=ca).start()
    links = []
    try:
        for name, extra in (("with", {"client_cert": str(client_cert), "client_key": client_key.name}), ("without", {})):
            cfg = parse_config({"rig": {"type": "test"}, "fleet": {"rig": name, "broker": broker.url, "ca_file": str(ca),
                                                                      "retry_max_s": 1, **extra}},
                               tmp_path / name / "acr.toml", env={"CREDENTIALS_DIRECTORY": str(client_key.parent)})
            link = FleetLink(cfg.fleet, tmp_path / name / "state", tmp_path / name / "store", "test")
            link.start()
            link.state_changed("idle", None)
            links.append(link)
        good, bad = links
        deadline = time.monotonic() + 20
        while not (good.outbox.stats().events == 0 and bad.status()["faults"]):
            assert time.monotonic() < deadline, (good.status(), bad.status())
            time.sleep(0.1)
        assert good.status()["faults"] == [] and good.publisher.sent >= 1
        assert bad.outbox.stats().events == 1
        assert [f["fault"] for f in bad.status()["faults"]] == ["broker_tls"], bad.status()
        assert "client certificate" in bad.status()["faults"][0]["message"]
    finally:
        for link in links:
            link.close()
        broker.kill()
