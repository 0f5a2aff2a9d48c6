"""Speed and peak memory of one relative pose, reference features precomputed (as on the rig).

Each case runs in its own subprocess so that its peak RSS (resource.getrusage ru_maxrss) is its
own. Timed: SIFT of the current image + estimate_pose (what one ACR iteration costs); not
timed: reading images and the reference features (stored with the reference). Images: the
planar building of tests/planar_scene.py rendered at 1920x1280 and resized (bicubic) to the
case size, so that every size sees the same scene.

Usage: .venv/bin/python benchmarks/pose_speed.py [--repeat N] [--methods i2pe,5pt]
Targets: 5760x3840 <= 3 s and <= 1.5 GB peak; 1920x1280 <= 1 s.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SIZES = ((5760, 3840), (1920, 1280))
TARGET_S = {(5760, 3840): 3.0, (1920, 1280): 1.0}
TARGET_RSS_GB = 1.5


def _images(width: int, height: int, cache: Path):
    import cv2

    sys.path.insert(0, str(REPO / "tests"))
    from estimation.geometry import rotvec_to_R
    from planar_scene import building, default_intrinsics, light_from, render

    base = default_intrinsics(1920, 1280)
    a_path, b_path = cache / "ref_1920.png", cache / "cur_1920.png"
    if not a_path.exists():
        scene = building(0)
        a, _ = render(scene, base, np.eye(3), np.zeros(3), light_from(0, 60), seed=1)
        b, _ = render(scene, base, rotvec_to_R(np.radians([0.5, -1.0, 0.2])), np.array([0.06, 0.01, 0.02]),
                      light_from(150, 35), gain=0.85, gamma=1.1, seed=2)
        cv2.imwrite(str(a_path), a)
        cv2.imwrite(str(b_path), b)
    a, b = cv2.imread(str(a_path), cv2.IMREAD_GRAYSCALE), cv2.imread(str(b_path), cv2.IMREAD_GRAYSCALE)
    if (width, height) != (1920, 1280):
        a = cv2.resize(a, (width, height), interpolation=cv2.INTER_CUBIC)
        b = cv2.resize(b, (width, height), interpolation=cv2.INTER_CUBIC)
    return a, b, default_intrinsics(width, height)


def run_case(width: int, height: int, method: str, repeat: int) -> dict:
    from estimation.features import extract_features
    from estimation.i2pe import estimate_pose
    from estimation.types import View

    cache = REPO / "benchmarks" / "results" / "pose_speed"
    cache.mkdir(parents=True, exist_ok=True)
    a, b, intr = _images(width, height, cache)
    ref = View(a, extract_features(a, intr))           # precomputed with the reference
    times, pose_times = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        cur = View(b, extract_features(b, intr))
        t1 = time.perf_counter()
        pose = estimate_pose(ref, cur, intr, method=method)
        t2 = time.perf_counter()
        times.append(t2 - t0)
        pose_times.append(t2 - t1)
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2      # KiB on Linux
    return {"size": f"{width}x{height}", "method": method, "wall_s": float(np.median(times)),
            "pose_only_s": float(np.median(pose_times)), "features_s": float(np.median(times) - np.median(pose_times)),
            "peak_rss_gb": rss_gb, "n_matches": pose.n_matches, "planes": pose.planes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--methods", default="i2pe,5pt")
    ap.add_argument("--case", nargs=3, metavar=("W", "H", "METHOD"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.case:
        w, h, m = int(args.case[0]), int(args.case[1]), args.case[2]
        print(json.dumps(run_case(w, h, m, args.repeat)))
        return 0
    rows = []
    for w, h in SIZES:
        for m in args.methods.split(","):
            print(f"running {w}x{h} {m} ...", file=sys.stderr, flush=True)
            p = subprocess.run([sys.executable, __file__, "--case", str(w), str(h), m, "--repeat", str(args.repeat)],
                               capture_output=True, text=True, cwd=REPO)
            if p.returncode != 0:
                print(p.stderr, file=sys.stderr)
                return 1
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r["target_s"] = TARGET_S[(w, h)]
            rows.append(r)
    lines = ["| size | method | wall s (SIFT cur + pose) | pose only s | cur SIFT s | peak RSS GB | target s | matches | planes |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']} | {r['method']} | {r['wall_s']:.2f} | {r['pose_only_s']:.2f} | {r['features_s']:.2f} | "
                     f"{r['peak_rss_gb']:.2f} | {r['target_s']:.1f} | {r['n_matches']} | {r['planes']} |")
    md = "\n".join(lines)
    out = REPO / "benchmarks" / "results" / "pose_speed"
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
