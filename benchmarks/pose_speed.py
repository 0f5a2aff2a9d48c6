"""Speed and peak memory of one relative pose, reference features precomputed (as on the rig).

Each case runs in its own subprocess so that its peak RSS (resource.getrusage ru_maxrss) is its
own. Timed: SIFT of the current image + estimate_pose (what one ACR iteration costs); not
timed: reading images and the reference features (stored with the reference). Images: the
twin's detail-rich ``heritage_default`` (mural, carved frieze, brick and stone wings, columns,
stele; textures at 0.8 mm per texel so that 5760 px still sees texture detail) RENDERED at each
size (not an upscale), reference light vs a 4 o'clock side light after a 60 mm / 1.2 deg motion;
rendered once per size in a separate subprocess and cached in benchmarks/results/pose_speed/.

``--variants 1920,1280,1920/4000`` times the same pose with SIFT at other working sizes
[/keypoint caps] (reference and current alike; ``default`` = FeatureConfig()); the repeats of
all variants are interleaved (one subprocess per repeat and variant) so that they share the load.

Usage: .venv/bin/python benchmarks/pose_speed.py [--repeat N] [--methods i2pe,5pt] [--sizes 1920]
       [--variants default,1280]
Targets: 5760x3840 <= 3 s and <= 1.5 GB peak; 1920x1280 <= 1 s.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# The checkout this script lives in, not whichever one the venv has installed (editable installs).
sys.path.insert(0, str(REPO))
SIZES = ((5760, 3840), (1920, 1280))
TARGET_S = {(5760, 3840): 3.0, (1920, 1280): 1.0}
TARGET_RSS_GB = 1.5
SCENE = "heritage_default"
TEXEL_MM = 0.8
CACHE = REPO / "benchmarks" / "results" / "pose_speed"


def render_pair(width: int, height: int) -> None:
    """Render and cache the reference / current images of SCENE at width x height."""
    import tomllib

    import cv2

    from acr.estimation.geometry import Pose, rotvec_to_R
    from acr.twin.render import Renderer
    from acr.twin.scene import parse_scene, shipped_scene

    path = shipped_scene(SCENE)
    d = tomllib.loads(path.read_text())
    d["camera"]["width"], d["camera"]["height"] = width, height
    for surf in d["planes"] + d["objects"]:
        if isinstance(surf.get("texture"), dict) and "procedural" in surf["texture"]:
            surf["texture"]["texel_mm"] = TEXEL_MM
    scene = parse_scene(d, source=path.name, base_dir=path.parent)
    r = Renderer(scene)
    T_ref = scene.T_world_cam_at(scene.poses.reference)
    T_cur = T_ref @ Pose(rotvec_to_R(np.radians([0.5, -1.0, 0.2])), np.array([0.05, 0.01, 0.03])).inverse()
    a = r.render(T_ref, "reference", seed=1).image
    b = r.render(T_cur, scene.lighting("reference").with_(direction=4, distance_m=5.0), seed=2).image
    CACHE.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(CACHE / f"ref_{width}.png"), a)
    cv2.imwrite(str(CACHE / f"cur_{width}.png"), b)
    (CACHE / f"intrinsics_{width}.json").write_text(json.dumps(scene.camera.intrinsics.to_dict()))


def _images(width: int, height: int):
    import cv2

    from acr.estimation.camera_model import Intrinsics

    a = cv2.imread(str(CACHE / f"ref_{width}.png"), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(CACHE / f"cur_{width}.png"), cv2.IMREAD_GRAYSCALE)
    return a, b, Intrinsics.from_dict(json.loads((CACHE / f"intrinsics_{width}.json").read_text()))


def feature_config(variant: str):
    """FeatureConfig of a variant: ``default`` or ``SIDE[/CAP]`` (working size, keypoint cap)."""
    from dataclasses import replace

    from acr.estimation.features import FeatureConfig

    if variant == "default":
        return FeatureConfig()
    side, _, cap = variant.partition("/")
    return replace(FeatureConfig(), working_max_side=int(side), **({"max_features": int(cap)} if cap else {}))


def run_case(width: int, height: int, method: str, repeat: int, variant: str = "default") -> dict:
    from acr.estimation.features import extract_features
    from acr.estimation.i2pe import estimate_pose
    from acr.estimation.types import View

    a, b, intr = _images(width, height)
    fcfg = feature_config(variant)
    ref = View(a, extract_features(a, intr, fcfg))           # precomputed with the reference
    times, pose_times, cpu_times = [], [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        cur = View(b, extract_features(b, intr, fcfg))
        t1 = time.perf_counter()
        pose = estimate_pose(ref, cur, intr, method=method)
        t2 = time.perf_counter()
        times.append(t2 - t0)
        pose_times.append(t2 - t1)
        cpu_times.append(time.process_time() - c0)       # all threads: what it costs on a busy machine
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2      # KiB on Linux
    return {"size": f"{width}x{height}", "method": method, "variant": variant, "wall_s": float(np.median(times)),
            "pose_only_s": float(np.median(pose_times)), "features_s": float(np.median(times) - np.median(pose_times)),
            "peak_rss_gb": rss_gb, "cpu_s": float(np.median(cpu_times)),
            "load_average": os.getloadavg()[0], "n_matches": pose.n_matches, "planes": pose.planes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--methods", default="i2pe,5pt")
    ap.add_argument("--sizes", default=",".join(str(w) for w, _ in SIZES), help="comma list of widths (5760, 1920)")
    ap.add_argument("--variants", default="default", help="comma list of default or SIDE[/CAP] SIFT configurations")
    ap.add_argument("--case", nargs=4, metavar=("W", "H", "METHOD", "VARIANT"), help=argparse.SUPPRESS)
    ap.add_argument("--render", nargs=2, metavar=("W", "H"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.render:
        render_pair(int(args.render[0]), int(args.render[1]))
        return 0
    if args.case:
        w, h, m, v = int(args.case[0]), int(args.case[1]), args.case[2], args.case[3]
        print(json.dumps(run_case(w, h, m, args.repeat, v)))
        return 0
    sizes = [(w, h) for w, h in SIZES if str(w) in args.sizes.split(",")]
    variants = args.variants.split(",")
    rows = []
    for w, h in sizes:
        if not (CACHE / f"intrinsics_{w}.json").exists():
            print(f"rendering {SCENE} at {w}x{h} (once) ...", file=sys.stderr, flush=True)
            p = subprocess.run([sys.executable, __file__, "--render", str(w), str(h)], capture_output=True, text=True, cwd=REPO)
            if p.returncode != 0:
                print(p.stderr, file=sys.stderr)
                return 1
        for m in args.methods.split(","):
            runs: dict[str, list[dict]] = {v: [] for v in variants}
            for k in range(args.repeat):          # interleaved: every variant sees the same load
                for v in variants:
                    print(f"running {w}x{h} {m} {v} ({k + 1}/{args.repeat}) ...", file=sys.stderr, flush=True)
                    p = subprocess.run([sys.executable, __file__, "--case", str(w), str(h), m, v, "--repeat", "1"],
                                       capture_output=True, text=True, cwd=REPO)
                    if p.returncode != 0:
                        print(p.stderr, file=sys.stderr)
                        return 1
                    runs[v].append(json.loads(p.stdout.strip().splitlines()[-1]))
            for v, rs in runs.items():
                r = dict(rs[-1])
                for key in ("wall_s", "pose_only_s", "features_s", "cpu_s", "load_average"):
                    r[key] = float(np.median([x[key] for x in rs]))
                r["peak_rss_gb"] = max(x["peak_rss_gb"] for x in rs)
                r["target_s"] = TARGET_S[(w, h)]
                rows.append(r)
    lines = [f"One pose ({SCENE} rendered at each size, n = {args.repeat} repeats, median), peak RSS per case", "",
             "| size | method | SIFT config | wall s (SIFT cur + pose) | pose only s | cur SIFT s | CPU s (all threads) | "
             "load average | peak RSS GB | target s | matches | planes |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']} | {r['method']} | {r['variant']} | {r['wall_s']:.2f} | {r['pose_only_s']:.2f} | "
                     f"{r['features_s']:.2f} | {r['cpu_s']:.2f} | {r['load_average']:.1f} | {r['peak_rss_gb']:.2f} | "
                     f"{r['target_s']:.1f} | {r['n_matches']} | {r['planes']} |")
    md = "\n".join(lines)
    out = CACHE
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
