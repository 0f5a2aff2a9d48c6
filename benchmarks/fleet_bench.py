"""The fleet link's targets (issue 21), on loopback with the real parts (Mosquitto, moto's S3
server, the daemon of tests/fleet_rig.py in its own process):

    overhead   the owner thread's time in the link's hooks per inspection (broker and store down,
               the outbox filling) against an inspection's time           target <= 1 %
    socket     the control socket's worst `status` answer during inspections, without a [fleet]
               section and with one whose broker and store are down        target: unchanged
    fleet      N rigs (each a real MQTT client: the daemon's own FleetLink, its outbox and
               publisher) publish a year of monthly inspections into one broker; then
               `acr fleet status --json` must list all of them correctly   target: within 5 s
    restarts   one rig inspecting without pause while the broker is killed -9 and restarted
               R times and the rig itself killed -9 K times during uploads of multipart
               recordings; then every event and every object must have arrived  target: 0 lost

    .venv/bin/python benchmarks/fleet_bench.py overhead|socket|fleet|restarts|all [options]

Prints one JSON line per figure with its n and the load (/proc/loadavg) and writes them to
benchmarks/results/fleet_bench.json.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from fleet_services import (  # noqa: E402
    S3_ENV, SITE, Collector, MotoS3, arrival, Mosquitto, RigProcess, free_port, rig_config, s3_client,
)

RESULTS = REPO / "benchmarks" / "results"
# the README's demo inspection (1920-px twin, emulated rig, 2 cores): about 20 s
DEMO_INSPECTION_S = 20.0


def load() -> str:
    return Path("/proc/loadavg").read_text().split(" ")[0]


def emit(figure: dict, out: list) -> None:
    figure["load"] = load()
    print(json.dumps(figure), flush=True)
    out.append(figure)


# ------------------------------------------------------------------------------ overhead
def bench_overhead(args, out: list) -> None:
    """In-process: a FleetLink whose broker and store are down (the worst case for the hooks: the
    outbox only grows), fed the hook calls of one inspection each, on realistic result files."""
    from acr.daemon.config import parse_config
    from acr.daemon.fleet.link import FleetLink

    tmp = Path(tempfile.mkdtemp(prefix="fleet-overhead-"))
    cfg = parse_config({"rig": {"type": "test"}, "fleet": {
        "rig": "bench", "broker": f"mqtt://127.0.0.1:{free_port()}", "store_endpoint": f"http://127.0.0.1:{free_port()}",
        "bucket": "b", "insecure": True, "outbox_max_items": 10_000_000, "outbox_max_mb": 100_000}},
        tmp / "acr.toml", env={})
    store = tmp / "store"
    result_dir = store / SITE / "results" / "000001-20261201T000000Z"
    result_dir.mkdir(parents=True)
    for name, size in (("result.json", 6000), ("final.png", 3_600_000), ("change_map.png", 5000), ("manifest.json", 400)):
        (result_dir / name).write_bytes(os.urandom(size))
    recording = tmp / "rec.rrd"
    recording.write_bytes(os.urandom(1000))
    link = FleetLink(cfg.fleet, tmp / "state", store, "bench")
    link.start()
    record = {
        "job_id": 1, "kind": "inspect", "site": SITE, "status": "done", "result_id": result_dir.name,
        "reference_id": "000001-20261130T000000Z", "recording": str(recording), "started": time.time(),
        "finished": time.time(), "result": {"outcome": "converged", "converged": True, "iterations": 3, "afd_px": 0.3,
                                            "wall_seconds": 20.0, "changes": {"regions": [], "n_new": 0}}}
    per: list[float] = []
    for i in range(args.n):
        t0 = time.perf_counter()
        link.job_started(i, "inspect", SITE, time.time())
        for state in ("inspecting", "inspecting/iterating", "idle"):
            link.state_changed(state, None)
        link.job_finished(i, dict(record, job_id=i))
        per.append(time.perf_counter() - t0)
        link.status()
    stats = link.outbox.stats()
    link.close()
    per_ms = sorted(1e3 * p for p in per)
    emit({"figure": "outbox overhead per inspection", "n_inspections": args.n, "median_ms": round(statistics.median(per_ms), 2),
          "p95_ms": round(per_ms[int(0.95 * len(per_ms)) - 1], 2), "max_ms": round(per_ms[-1], 2),
          "of_demo_inspection_pct": round(100 * statistics.median(per_ms) / 1e3 / DEMO_INSPECTION_S, 4),
          "max_of_demo_inspection_pct": round(100 * per_ms[-1] / 1e3 / DEMO_INSPECTION_S, 4),
          "outbox_items_at_end": stats.events + stats.uploads,
          "note": "hooks of one inspection (start, 3 state changes, result + 5 uploads queued), broker and store down, "
                  "synchronous=FULL; against the README demo inspection (20 s)"}, out)


# ------------------------------------------------------------------------------ socket
def _hammer(rig: RigProcess, jobs: int) -> list[float]:
    from acr.daemon.control import ControlClient

    lat: list[float] = []
    stop = threading.Event()

    def ask() -> None:
        c = ControlClient(rig.socket, timeout=30)
        while not stop.is_set():
            t0 = time.perf_counter()
            c.request("status")
            lat.append(time.perf_counter() - t0)
            time.sleep(0.005)

    t = threading.Thread(target=ask, daemon=True)
    t.start()
    for _ in range(jobs):
        rig.run_job("inspect")
    stop.set()
    t.join(30)
    return lat


def bench_socket(args, out: list) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="fleet-socket-"))
    figures = {}
    for label in ("no fleet section", "fleet, broker and store down"):
        d = tmp / label.split(",")[0].replace(" ", "-")
        d.mkdir()
        # the default retry_max_s (30 s), as on a rig
        config = rig_config(d, "socket", f"mqtt://127.0.0.1:{free_port()}", store_url=f"http://127.0.0.1:{free_port()}",
                            bucket="b", retry_max_s=30.0)
        if label.startswith("no"):
            config.write_text(config.read_text().split("[fleet]")[0])
        rig = RigProcess(config, env={"ACR_TEST_ITERATION_S": "0.2"})
        try:
            rig.start()
            rig.run_job("reference_capture")
            # settled: the link imports boto3 (seconds of GIL-holding module code under load) at start
            time.sleep(args.settle_s)
            lat = sorted(_hammer(rig, args.jobs))
        finally:
            rig.kill()
        figures[label] = lat
        emit({"figure": "control socket status answer", "case": label, "n_requests": len(lat), "n_inspections": args.jobs,
              "settle_s": args.settle_s,
              "median_ms": round(1e3 * statistics.median(lat), 2), "p99_ms": round(1e3 * lat[int(0.99 * len(lat)) - 1], 2),
              "max_ms": round(1e3 * lat[-1], 2)}, out)


# ------------------------------------------------------------------------------ fleet
def bench_fleet(args, out: list) -> None:
    from acr.daemon.config import parse_config
    from acr.daemon.fleet.link import FleetLink

    tmp = Path(tempfile.mkdtemp(prefix="fleet-100-"))
    broker = Mosquitto(tmp / "mosquitto").start()
    links = []
    try:
        t0 = time.monotonic()
        for r in range(args.rigs):
            name = f"rig-{r:03d}"
            cfg = parse_config({"rig": {"type": "test"}, "fleet": {"rig": name, "broker": broker.url, "insecure": True,
                                                                      "retry_max_s": 2}},
                               tmp / name / "acr.toml", env={})
            link = FleetLink(cfg.fleet, tmp / name / "state", tmp / name / "store", "bench")
            link.start()
            links.append(link)
        expected = {}
        year = 365 * 86400
        start_of_year = time.time() - year
        for r, link in enumerate(links):
            link.state_changed("idle", None)
            for month in range(12):
                started = start_of_year + month * year / 12
                outcome = "converged" if (r + month) % 7 else "not_converged"
                link.job_started(month, "inspect", f"site-{r % 3}", started)
                link.job_finished(month, {"job_id": month, "kind": "inspect", "site": f"site-{r % 3}", "status": "done",
                                          "result_id": None, "started": started, "finished": started + 20,
                                          "result": {"outcome": outcome, "converged": outcome == "converged",
                                                     "iterations": 3, "afd_px": 0.3}})
            expected[link.settings.rig] = (f"site-{r % 3}", outcome)
        deadline = time.monotonic() + 300
        while any(l.outbox.stats().events for l in links):
            if time.monotonic() > deadline:
                raise SystemExit("the rigs did not drain within 300 s")
            time.sleep(0.2)
        published_s = time.monotonic() - t0
        t1 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "fleet", "status", "--broker", broker.url, "--json"],
                              capture_output=True, text=True, timeout=60, cwd=REPO)
        status_s = time.monotonic() - t1
        t2 = time.monotonic()
        subprocess.run([sys.executable, "-m", "acr.daemon.cli", "--version"], capture_output=True, timeout=60, cwd=REPO)
        cli_start_s = time.monotonic() - t2
        from acr.daemon.fleet.collect import BrokerAccess, gather

        t3 = time.monotonic()
        views, complete = gather(BrokerAccess(broker.url), 5.0)
        gather_s = time.monotonic() - t3
        rows = {r["rig"]: r for r in json.loads(proc.stdout)}
        correct = sum(1 for name, (site, outcome) in expected.items()
                      if name in rows and rows[name]["last_result"] and rows[name]["last_result"]["outcome"] == outcome
                      and rows[name]["last_result"]["site"] == site and rows[name]["state"] == "idle"
                      and rows[name]["last_result"]["job"].startswith("000012-"))
        emit({"figure": "acr fleet status over N rigs", "n_rigs": args.rigs, "inspections_per_rig": 12,
              "events_published": sum(l.publisher.sent for l in links), "publish_all_s": round(published_s, 1),
              "fleet_status_s": round(status_s, 2), "acr_version_s": round(cli_start_s, 2),
              "gather_in_process_s": round(gather_s, 3), "gather_complete": complete, "gather_rigs": len(views),
              "rigs_listed": len(rows), "rigs_correct": correct,
              "note": "fleet_status_s: the whole `acr fleet status --json` process (Python start and the CLI's "
                      "imports included); acr_version_s: `acr --version` alone, the same start"}, out)
    finally:
        for link in links:
            link.close()
        broker.kill()


# ------------------------------------------------------------------------------ restarts
def bench_restarts(args, out: list) -> None:
    """Inspections run back to back (each with a multipart recording); the broker is killed -9 and
    restarted ``--broker-restarts`` times, the rig killed -9 ``--rig-kills`` times, during uploads.
    Around each broker start the rig is held (SIGSTOP) until the subscriber is back, so that what
    the rig sends after the restart is seen; what the dead broker had acknowledged but not yet
    passed on counts as lost (the broker's durability, not the rig's) and is reported apart."""
    tmp = Path(tempfile.mkdtemp(prefix="fleet-restarts-"))
    broker = Mosquitto(tmp / "mosquitto").start()
    store = MotoS3(tmp / "moto").start()
    s3_client(store.url).create_bucket(Bucket="fleet")
    collectors = [Collector(broker.url)]
    rig = RigProcess(rig_config(tmp, "soak", broker.url, store_url=store.url, bucket="fleet"),
                     env={"ACR_TEST_ITERATION_S": "0.1", "ACR_TEST_RECORDING_BYTES": str(args.recording_mb * 2**20)})
    jobs_done: list[dict] = []
    stop = threading.Event()
    lock = threading.Lock()

    def inspect_forever() -> None:
        while not stop.is_set():
            try:
                with lock:
                    client = rig.client
                job_id = client.request("inspect", site=SITE)["job_id"]
                while True:
                    job = client.request("job", job_id=job_id)["job"]
                    if job.get("status") in ("done", "failed"):
                        jobs_done.append(job)
                        break
                    time.sleep(0.05)
            except Exception:            # the rig is being killed: wait for it
                time.sleep(0.2)

    try:
        rig.start()
        rig.run_job("reference_capture")
        worker = threading.Thread(target=inspect_forever, daemon=True)
        worker.start()
        plan = ["broker"] * args.broker_restarts + ["rig"] * args.rig_kills
        random.Random(1).shuffle(plan)
        uploads_seen_at_kill = []
        for what in plan:
            time.sleep(random.uniform(0.5, 1.5))
            if what == "broker":
                broker.kill()
                time.sleep(random.uniform(0.1, 1.0))
                rig.proc.send_signal(signal.SIGSTOP)
                broker.start()
                collectors.append(Collector(broker.url))
                rig.proc.send_signal(signal.SIGCONT)
            else:
                # during an upload: wait until the rig has uploads queued
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline:
                    try:
                        if rig.fleet()["outbox"]["uploads"] > 0:
                            break
                    except Exception:
                        pass
                    time.sleep(0.05)
                try:
                    uploads_seen_at_kill.append(rig.fleet()["outbox"]["uploads"])
                except Exception:
                    uploads_seen_at_kill.append(None)
                with lock:
                    rig.kill()
                    rig.start()
        stop.set()
        worker.join(60)
        link = rig.wait_drained(timeout=600)
        time.sleep(1.0)
        # what should have arrived: every job that started has a start message and a result
        # (an inspection killed mid-way is recorded at restart as ABORTED, but not published)
        starts = {d["job"]: d for c in collectors for d in c.of("soak", "job")}
        results = {d["job"]: d for c in collectors for d in c.of("soak", "result")}
        artifacts = {d["key"]: d for c in collectors for d in c.of("soak", "artifact")}
        named = {k for r in results.values() for k in r["artifacts"]}
        s3 = s3_client(store.url)
        stored = {}
        for page in s3.get_paginator("list_objects_v2").paginate(Bucket="fleet"):
            for o in page.get("Contents", []):
                stored[o["Key"]] = o["Size"]
        seqs = arrival(collectors, "soak")
        done_ids = {j.get("result_id") for j in jobs_done if j.get("result_id")}
        result_ids = {r.get("result_id") for r in results.values()}
        emit({"figure": "nothing lost over restarts", "broker_restarts": args.broker_restarts,
              "rig_kills_during_uploads": args.rig_kills, "uploads_queued_at_each_kill": uploads_seen_at_kill,
              "jobs_finished_seen_by_client": len(jobs_done), "job_messages": len(starts), "result_messages": len(results),
              "jobs_started_without_result": sorted(set(starts) - set(results)),
              "results_of_finished_jobs_missing": sorted(done_ids - result_ids),
              "objects_named": len(named), "objects_stored": len(stored), "objects_missing": sorted(named - set(stored)),
              "artifact_messages": len(artifacts), "artifact_messages_missing": sorted(named - set(artifacts)),
              "order_violations": sum(1 for a, b in zip(seqs, seqs[1:]) if b < a),
              "recording_mb": args.recording_mb, "link_at_end": {"faults": link["faults"], "outbox": link["outbox"]}}, out)
    finally:
        stop.set()
        for c in collectors:
            try:
                c.close()
            except Exception:
                pass
        rig.kill()
        broker.kill()
        store.kill()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("overhead", "socket", "fleet", "restarts", "all"))
    p.add_argument("--n", type=int, default=200, help="overhead: inspections")
    p.add_argument("--jobs", type=int, default=10, help="socket: inspections per case")
    p.add_argument("--settle-s", type=float, default=10.0, help="socket: wait after the start before measuring")
    p.add_argument("--rigs", type=int, default=100)
    p.add_argument("--broker-restarts", type=int, default=50)
    p.add_argument("--rig-kills", type=int, default=20)
    p.add_argument("--recording-mb", type=int, default=20, help="restarts: each recording's size (multipart from 8)")
    p.add_argument("--keep", action="store_true", help="keep the rigs' folders (logs, stores) for a look")
    args = p.parse_args()
    os.environ.update(S3_ENV)
    out: list = []
    scratch = Path(tempfile.mkdtemp(prefix="fleet-bench-"))
    tempfile.tempdir = str(scratch)          # every case's folders (recordings: GBs) go here ...
    try:
        for name in ("overhead", "socket", "fleet", "restarts"):
            if args.what in (name, "all"):
                globals()[f"bench_{name}"](args, out)
    finally:
        if not args.keep:                    # ... and are removed at the end
            shutil.rmtree(scratch, ignore_errors=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fleet_bench.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
