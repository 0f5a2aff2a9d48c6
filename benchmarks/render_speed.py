"""Render speed of the twin: seconds per frame for a shipped scene (default heritage_default).

    .venv/bin/python benchmarks/render_speed.py [scene] [--frames N] [--threads T]

Prints the first-frame time (textures built and cached), then the median of N further frames at
slightly different poses under both epochs, wall and CPU time. Target (issue 3): 1920x1280 in
<= 2 s on the project machine (2 cores). The load average is printed too: other jobs slow the
wall time, the CPU time much less.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from acr.twin.render import Renderer
from acr.twin.scene import load_scene, shipped_scene
from acr.estimation.geometry import Pose, rotvec_to_R


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default="heritage_default")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    sc = load_scene(shipped_scene(a.scene))
    r = Renderer(sc, threads=a.threads)
    T0 = sc.T_world_cam_at(sc.poses.reference)
    t = time.perf_counter()
    r.render(T0, "reference", seed=0)
    first = time.perf_counter() - t
    rng = np.random.default_rng(0)
    times, cpus = [], []
    for k in range(a.frames):
        T = T0 @ Pose(rotvec_to_R(rng.normal(size=3) * 0.01), rng.normal(size=3) * 0.01)
        t, c = time.perf_counter(), time.process_time()
        r.render(T, "inspection" if k % 2 else "reference", seed=k)
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    w, h = sc.camera.intrinsics.width, sc.camera.intrinsics.height
    print(f"scene {a.scene} {w}x{h}, {len(r.prims)} primitives, threads {a.threads}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"first frame (builds textures): {first:.2f} s")
    print(f"per frame: median {statistics.median(times):.2f} s, min {min(times):.2f} s, max {max(times):.2f} s "
          f"over {a.frames} frames")
    # CPU seconds of this process (all threads): what the frame costs on an otherwise idle machine
    # (wall time there is about cpu / threads when the threads overlap well).
    print(f"cpu per frame: median {statistics.median(cpus):.2f} s "
          f"(idle-machine estimate with {a.threads} threads: {statistics.median(cpus) / a.threads:.2f} s)")


if __name__ == "__main__":
    main()
