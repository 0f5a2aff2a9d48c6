"""The daemon's own costs, measured on `acr daemon` with the sim profile (emulated rig).

Targets (issue 5): overhead per iteration beyond estimation, capture and motion <= 50 ms;
idle CPU < 1 % of a core; resident memory steady over 50 back-to-back inspections (growth
<= 5 % after warm-up). Usage:

    .venv/bin/python benchmarks/daemon_bench.py [--quick] [--inspections N] [--scene NAME]

Overhead per iteration = (time in every observer hook: the daemon's own and the recorder's
+ job time outside the procedure: store load/save, recorder open/close, state changes) /
iterations. Idle CPU from /proc/PID/stat (utime+stime) over an idle window. Memory = VmRSS
from /proc/PID/status after each inspection; growth compares the last to the one after warm-up.
Results go to benchmarks/results/daemon_bench.json.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from acr.daemon.profiles import profile_path  # noqa: E402
from acr.daemon.commands.service import start_daemon, stop_daemon, wait_ready  # noqa: E402
from acr.daemon.control import ControlClient  # noqa: E402

OVERHEAD_TARGET_S = 0.050
IDLE_CPU_TARGET = 0.01
RSS_GROWTH_TARGET = 0.05
WARMUP = 5


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_bytes(pid: int) -> int:
    m = re.search(r"VmRSS:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text())
    return int(m.group(1)) * 1024


RIG_ALONE = """
import os, sys, time
sys.path.insert(0, {repo!r})
from acr.daemon.emulated_rig import EmulatedRig
def cpu():
    f = open(f"/proc/{{os.getpid()}}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
rig = EmulatedRig({scene!r}, seed=1)
time.sleep(2.0)
c0, t0 = cpu(), time.monotonic()
time.sleep({idle})
print((cpu() - c0) / (time.monotonic() - t0))
rig.shutdown()
"""


def rig_alone_idle_cpu(scene: str, idle_s: float) -> float:
    """Idle CPU of the emulated devices + drivers alone (no daemon), to separate the daemon's own."""
    import subprocess

    code = RIG_ALONE.format(repo=str(REPO), scene=scene, idle=idle_s)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=idle_s + 120)
    return float(out.stdout.strip().splitlines()[-1])


def rerun_streams_rss(n: int, shared: bool) -> list[float]:
    """RSS (MiB) after each of ``n`` recordings of 5 images (640x427) + scalars, written with a
    new RecordingStream + FileSink per recording, disconnect (what daemon/recorder.py did before
    its SharedStream), or through one long-lived stream with a new FileSink each time
    (``shared``: what the daemon does now, before its background relabelling)."""
    import gc

    import numpy as np
    import rerun as rr

    img = (np.random.default_rng(0).random((427, 640, 3)) * 255).astype(np.uint8)
    out_dir = Path(tempfile.mkdtemp(prefix="acr-rrd-"))
    one = rr.RecordingStream("acr-bench", recording_id="shared") if shared else None
    rss = []
    for i in range(n):
        rec = one if shared else rr.RecordingStream("acr-bench", recording_id=f"r{i}")
        rec.set_sinks(rr.FileSink(str(out_dir / f"{i}.rrd")))
        for k in range(5):
            rec.set_time("iteration", sequence=k)
            rec.log("cam/image", rr.Image(img))
            rec.log("metrics/afd_px", rr.Scalars(float(k)))
        rec.flush(timeout_sec=5.0)
        if not shared:
            rec.disconnect()
            del rec
            gc.collect()
        rss.append(rss_bytes(os.getpid()) / 2**20)
    return rss


def wait_job(client: ControlClient, job_id: int, timeout: float = 600.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.request("job", job_id=job_id)["job"]
        if job.get("status") in ("done", "failed"):
            return job
        if time.monotonic() > deadline:
            raise RuntimeError(f"job {job_id} did not finish")
        time.sleep(0.2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 inspections, 10 s idle window")
    ap.add_argument("--inspections", type=int, default=None)
    ap.add_argument("--idle-seconds", type=float, default=None)
    ap.add_argument("--scene", default="ci_small", help="twin scene of the emulated rig")
    ap.add_argument("--no-recording", action="store_true", help="[recording] enabled = false (isolates the recorder)")
    ap.add_argument("--out", default="daemon_bench.json", help="file name under benchmarks/results/")
    ap.add_argument("--rig-alone", action="store_true",
                    help="also measure the emulated rig's idle CPU without the daemon (separates the daemon's own)")
    ap.add_argument("--rerun-streams", type=int, default=0, metavar="N",
                    help="only measure rerun-sdk's RSS over N recordings (per-recording vs one long-lived stream)")
    args = ap.parse_args()
    if args.rerun_streams:
        for shared in (False, True):
            r = rerun_streams_rss(args.rerun_streams, shared)
            per = (r[-1] - r[min(4, len(r) - 1)]) / max(1, len(r) - 5)
            print(f"{'one long-lived stream' if shared else 'a stream per recording'}: RSS {r[0]:.1f} -> "
                  f"{r[-1]:.1f} MiB over {len(r)} recordings ({per:+.2f} MiB per recording after 5)")
        return 0
    n = args.inspections or (10 if args.quick else 50)
    idle_s = args.idle_seconds or (10.0 if args.quick else 30.0)

    work = Path(tempfile.mkdtemp(prefix="acr-bench-"))
    text = re.sub(r"\[rig\]\n(?:(?!\[).*\n)*", f'[rig]\ntype = "emulated"\nscene = "{args.scene}"\n\n', profile_path().read_text())
    if args.no_recording:
        text = text.replace("[recording]\nenabled = true", "[recording]\nenabled = false")
    config = work / "bench.toml"
    config.write_text(text)
    proc, sock, log = start_daemon(config, work)
    client = ControlClient(sock, timeout=60)
    out: dict = {"inspections": n, "scene": args.scene, "workdir": str(work), "recording": not args.no_recording}
    try:
        wait_ready(proc, client, log, 120)
        time.sleep(2.0)                                   # let start-up settle before the idle window
        c0, t0 = cpu_seconds(proc.pid), time.monotonic()
        time.sleep(idle_s)
        out["idle_cpu_fraction"] = (cpu_seconds(proc.pid) - c0) / (time.monotonic() - t0)
        print(f"idle CPU: {out['idle_cpu_fraction'] * 100:.3f} % of a core over {idle_s:g} s "
              f"(target < {IDLE_CPU_TARGET * 100:g} %)", flush=True)
        if args.rig_alone:
            out["rig_alone_idle_cpu_fraction"] = rig_alone_idle_cpu(args.scene, idle_s)
            out["daemon_own_idle_cpu_fraction"] = out["idle_cpu_fraction"] - out["rig_alone_idle_cpu_fraction"]
            print(f"  of which the emulated rig alone (device emulators + drivers, no daemon): "
                  f"{out['rig_alone_idle_cpu_fraction'] * 100:.3f} %; the daemon's own: "
                  f"{out['daemon_own_idle_cpu_fraction'] * 100:.3f} %", flush=True)

        client.request("sim_lighting", epoch="reference")
        ref = wait_job(client, client.request("reference_capture", site="demo")["job_id"])
        if ref["status"] != "done":
            raise RuntimeError(f"reference capture failed: {ref}")
        client.request("sim_lighting", epoch="inspection")
        rss, per_iter, iters, outcomes, walls = [], [], 0, [], []
        parts = {"daemon_hooks": [], "recorder_and_other_observers": [], "outside_procedure": []}
        for i in range(n):
            client.request("sim_disturb", seed=i + 1)
            job = wait_job(client, client.request("inspect", site="demo")["job_id"])
            rss.append(rss_bytes(proc.pid))
            res = job.get("result") or {}
            k = max(1, len(res.get("trace", [])))
            outside = job["job_seconds"] - (res.get("wall_seconds") or 0.0)
            per_iter.append(((job.get("observer_seconds") or 0.0) + outside) / k)
            parts["daemon_hooks"].append(job["daemon_hook_seconds"] / k)
            parts["recorder_and_other_observers"].append(((job.get("observer_seconds") or 0.0) - job["daemon_hook_seconds"]) / k)
            parts["outside_procedure"].append(outside / k)
            iters += k
            outcomes.append(res.get("outcome", job["status"]))
            walls.append(res.get("wall_seconds"))
            print(f"inspection {i + 1}/{n}: {outcomes[-1]}, {k} estimates, wall {walls[-1]:.1f} s, "
                  f"daemon overhead {per_iter[-1] * 1e3:.1f} ms/iteration, RSS {rss[-1] / 2**20:.1f} MiB", flush=True)
        base = rss[min(WARMUP, len(rss)) - 1]
        out.update(
            overhead_per_iteration_s_mean=sum(per_iter) / len(per_iter),
            overhead_per_iteration_s_max=max(per_iter),
            rss_first_mib=rss[0] / 2**20, rss_after_warmup_mib=base / 2**20, rss_last_mib=rss[-1] / 2**20,
            rss_growth_after_warmup=(rss[-1] - base) / base, rss_mib=[r / 2**20 for r in rss],
            outcomes=outcomes, inspection_wall_s=walls, estimates=iters,
            overhead_parts_ms_mean={k: 1e3 * sum(v) / len(v) for k, v in parts.items()},
        )
    finally:
        code = stop_daemon(proc)
        out["exit_code"] = code
    print(f"overhead: {out['overhead_per_iteration_s_mean'] * 1e3:.1f} ms/iteration mean, "
          f"{out['overhead_per_iteration_s_max'] * 1e3:.1f} ms max (target <= {OVERHEAD_TARGET_S * 1e3:g} ms)")
    print("overhead parts (ms/iteration, mean): " + ", ".join(
        f"{k} {v:.1f}" for k, v in out["overhead_parts_ms_mean"].items()))
    print(f"RSS: {out['rss_first_mib']:.1f} MiB first, {out['rss_after_warmup_mib']:.1f} after {WARMUP}, "
          f"{out['rss_last_mib']:.1f} last: growth {out['rss_growth_after_warmup'] * 100:+.2f} % "
          f"(target <= {RSS_GROWTH_TARGET * 100:g} %)")
    results = REPO / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / args.out).write_text(json.dumps(out, indent=1))
    ok = (out["idle_cpu_fraction"] < IDLE_CPU_TARGET and out["overhead_per_iteration_s_mean"] <= OVERHEAD_TARGET_S
          and out["rss_growth_after_warmup"] <= RSS_GROWTH_TARGET)
    print("all targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
