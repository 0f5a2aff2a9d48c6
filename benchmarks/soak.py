"""Soak: quick inspections back to back on `acr daemon` (sim profile, emulated rig), watching
for leaks (issue 13). Targets: RSS growth <= 5 % after warm-up; no growth of open file
descriptors, threads or child processes; every recording verifies (`rerun rrd verify`).

    .venv/bin/python benchmarks/soak.py [--inspections 200] [--scene ci_small]

Per inspection: VmRSS and Threads from /proc/PID/status, open fds from /proc/PID/fd, child
processes from /proc/PID/task/*/children. Results: benchmarks/results/soak.json and soak.md.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from daemon_bench import RSS_GROWTH_TARGET, WARMUP, rss_bytes, wait_job  # noqa: E402
from acr.daemon.commands.service import start_daemon, stop_daemon, wait_ready  # noqa: E402
from acr.daemon.control import ControlClient  # noqa: E402
from acr.daemon.profiles import profile_path  # noqa: E402


def threads(pid: int) -> int:
    return int(re.search(r"Threads:\s+(\d+)", Path(f"/proc/{pid}/status").read_text()).group(1))


def fds(pid: int) -> int:
    return len(list(Path(f"/proc/{pid}/fd").iterdir()))


def children(pid: int) -> int:
    return sum(len(p.read_text().split()) for p in Path(f"/proc/{pid}/task").glob("*/children"))


def rerun_cli() -> str:
    local = Path(sys.executable).parent / "rerun"
    return str(local if local.exists() else (shutil.which("rerun") or "rerun"))


def verify(path: str) -> bool:
    r = subprocess.run([rerun_cli(), "rrd", "verify", path], capture_output=True, text=True, timeout=120)
    return r.returncode == 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inspections", type=int, default=200)
    ap.add_argument("--scene", default="ci_small")
    ap.add_argument("--out", default="soak")
    args = ap.parse_args()
    n = args.inspections
    work = Path(tempfile.mkdtemp(prefix="acr-soak-"))
    text = re.sub(r"\[rig\]\n(?:(?!\[).*\n)*", f'[rig]\ntype = "emulated"\nscene = "{args.scene}"\n\n',
                  profile_path().read_text())
    config = work / "soak.toml"
    config.write_text(text)
    proc, sock, log = start_daemon(config, work)
    client = ControlClient(sock, timeout=60)
    rows: list[dict] = []
    out: dict = {"inspections_requested": n, "scene": args.scene, "workdir": str(work)}
    t_start = time.monotonic()
    try:
        wait_ready(proc, client, log, 300)
        client.request("sim_lighting", epoch="reference")
        ref = wait_job(client, client.request("reference_capture", site="demo")["job_id"])
        if ref["status"] != "done":
            raise RuntimeError(f"reference capture failed: {ref}")
        client.request("sim_lighting", epoch="inspection")
        for i in range(n):
            client.request("sim_disturb", seed=i + 1)
            job = wait_job(client, client.request("inspect", site="demo")["job_id"], timeout=900)
            res = job.get("result") or {}
            rec = res.get("recording") or job.get("recording") or ""
            row = {"i": i + 1, "status": job["status"], "outcome": res.get("outcome"), "rss_mib": rss_bytes(proc.pid) / 2**20,
                   "threads": threads(proc.pid), "fds": fds(proc.pid), "children": children(proc.pid),
                   "recording": rec, "verified": bool(rec) and verify(rec)}
            rows.append(row)
            print(f"{i + 1}/{n}: {row['outcome']}, RSS {row['rss_mib']:.1f} MiB, threads {row['threads']}, "
                  f"fds {row['fds']}, children {row['children']}, recording verified {row['verified']}", flush=True)
    except KeyboardInterrupt:
        print("interrupted: results so far are written", flush=True)
    finally:
        out["exit_code"] = stop_daemon(proc)
        out["seconds"] = time.monotonic() - t_start
    out["inspections_done"] = len(rows)
    if rows:
        base = rows[min(WARMUP, len(rows)) - 1]
        last = rows[-1]
        out.update(
            rss_after_warmup_mib=base["rss_mib"], rss_last_mib=last["rss_mib"],
            rss_growth_after_warmup=(last["rss_mib"] - base["rss_mib"]) / base["rss_mib"],
            threads_after_warmup=base["threads"], threads_max_after_warmup=max(r["threads"] for r in rows[WARMUP - 1:]),
            fds_after_warmup=base["fds"], fds_max_after_warmup=max(r["fds"] for r in rows[WARMUP - 1:]),
            children_max=max(r["children"] for r in rows), verified=sum(r["verified"] for r in rows),
            outcomes={o: sum(1 for r in rows if r["outcome"] == o) for o in {r["outcome"] for r in rows}},
            rows=rows)
        ok = (out["rss_growth_after_warmup"] <= RSS_GROWTH_TARGET and out["threads_max_after_warmup"] <= base["threads"]
              and out["fds_max_after_warmup"] <= base["fds"] and out["children_max"] == 0
              and out["verified"] == len(rows))
        out["targets_met"] = ok
        summary = (f"{len(rows)} inspections ({out['outcomes']}): RSS {base['rss_mib']:.1f} -> {last['rss_mib']:.1f} MiB "
                   f"after warm-up ({out['rss_growth_after_warmup'] * 100:+.2f} %, target <= {RSS_GROWTH_TARGET * 100:g} %); "
                   f"threads {base['threads']} -> max {out['threads_max_after_warmup']}; fds {base['fds']} -> max "
                   f"{out['fds_max_after_warmup']}; child processes max {out['children_max']}; recordings verified "
                   f"{out['verified']}/{len(rows)}; {out['seconds']:.0f} s")
        print(summary)
        out["summary"] = summary
    results = REPO / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / f"{args.out}.json").write_text(json.dumps(out, indent=1))
    (results / f"{args.out}.md").write_text(f"# soak\n\n{out.get('summary', 'no inspection finished')}\n")
    return 0 if out.get("targets_met") else 1


if __name__ == "__main__":
    sys.exit(main())
