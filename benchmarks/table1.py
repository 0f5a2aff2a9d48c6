"""The paper's Table 1 on the twin: 5pt-ACR vs i2ACR, constant and varied light.

Eight scenes (four constant-light, four varied-light) derived from the twin's CI scene
(twin/scenes/ci_small.toml): each "site" changes texture seeds, the unknown hand-eye
(2-4 deg, 50-100 mm) and, for varied light, the inspection light (side light from another
o'clock direction and distance). Stage repeatability is the scene's (5 um / 0.002 deg).
Per scene and run: one reference capture, then for each method the same disturbed start
(perturbation seed = run) and one inspection through daemon/inspection.py.

    .venv/bin/python benchmarks/table1.py --quick            # < 1 min: 2 scenes x 1 run, 640x427
    .venv/bin/python benchmarks/table1.py                    # 8 scenes x 5 runs at 1920x1280
    .venv/bin/python benchmarks/table1.py --scenes 8 --runs 1 --width 1280
    .venv/bin/python benchmarks/table1.py --methods i2acr --stop-px 0.25   # one method, another stop
    .venv/bin/python benchmarks/table1.py --afd-floor     # AFD at the exact pose, light changed

Writes benchmarks/results/table1/{table.md,results.json,convergence_*.png}.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from daemon.inspection import InspectionConfig, capture_reference, run_inspection  # noqa: E402
from daemon.observer import InspectionObserver  # noqa: E402
from twin.scene import parse_scene  # noqa: E402
from twin.twin_rig import TwinRig  # noqa: E402
from estimation.acr_policy import I2ACRConfig, I2ACRPolicy, make_policy  # noqa: E402

BASE_SCENE = REPO / "twin" / "scenes" / "ci_small.toml"
OUT = REPO / "benchmarks" / "results" / "table1"
METHODS = ("5pt-acr", "i2acr")
# Site variations: texture seed offset, hand-eye (rotvec deg, t mm), varied inspection light.
SITES = (
    (0, (1.5, -2.0, 0.8), (12.0, -25.0, 40.0), (3, 6.0)),
    (100, (-2.5, 1.0, 1.5), (60.0, 30.0, -20.0), (9, 5.0)),
    (200, (2.0, 2.0, -1.0), (-40.0, 50.0, 50.0), (1, 8.0)),
    (300, (-1.0, -3.0, -1.5), (30.0, -70.0, 45.0), (11, 6.5)),
)
PERTURB_MM, PERTURB_DEG = 40.0, 3.0


def scene_dicts(width: int, height: int, n_scenes: int) -> list[tuple[str, str, dict]]:
    base = tomllib.loads(BASE_SCENE.read_text())
    out = []
    for light in ("constant", "varied"):
        for k, (seed_off, rv, t_mm, (direction, dist)) in enumerate(SITES):
            d = copy.deepcopy(base)
            d["scene"]["name"] = f"site{k}-{light}"
            d["camera"]["width"], d["camera"]["height"] = width, height
            for p in d["planes"] + d["objects"]:
                p["texture"]["seed"] = int(p["texture"]["seed"]) + seed_off
            d["hand_eye"] = {"rotvec_deg": list(rv), "t_mm": list(t_mm)}
            if light == "constant":
                d["lights"]["inspection"] = dict(d["lights"]["reference"])
            else:
                d["lights"]["inspection"] = {"direction": direction, "distance_m": dist, "ambient": 0.08}
            out.append((d["scene"]["name"], light, d))
    # Interleave so that a subset covers both lights.
    order = [i for pair in zip(range(4), range(4, 8)) for i in pair]
    return [out[i] for i in order][:n_scenes]


def _policy(method: str, stop_px: float | None):
    if method == "i2acr" and stop_px is not None:
        return I2ACRPolicy(I2ACRConfig(stop_image_px=stop_px))
    return make_policy(method)


def run_one(scene, run: int, config: InspectionConfig, methods=METHODS, stop_px: float | None = None) -> list[dict]:
    rig = TwinRig(scene, seed=run)
    reference = capture_reference(rig, scene.name, config, InspectionObserver())
    rows = []
    for method in methods:
        rig.set_epoch("inspection")
        rig.disturb(1000 + run, translation_m=PERTURB_MM * 1e-3, rotation_rad=math.radians(PERTURB_DEG))
        t0 = time.perf_counter()
        res = run_inspection(rig, reference, _policy(method, stop_px), config, InspectionObserver())
        rows.append({
            "scene": scene.name, "run": run, "method": method, "outcome": res.outcome.value,
            "reason": res.reason, "iterations": res.iterations, "afd_px": res.afd_px,
            "final_error_mm": res.final_error_mm, "final_error_deg": res.final_error_deg,
            "sim_seconds": res.sim_seconds, "compute_seconds": res.compute_seconds,
            "wall_seconds": time.perf_counter() - t0,
            "error_mm_per_iteration": [r.true_error_mm for r in res.per_iteration],
            "error_deg_per_iteration": [r.true_error_deg for r in res.per_iteration],
        })
        r = rows[-1]
        print(f"{scene.name} run {run} {method}: {r['outcome']} it={r['iterations']} AFD={r['afd_px']:.3f} "
              f"err={r['final_error_mm']:.3f} mm {r['final_error_deg']:.4f} deg sim={r['sim_seconds']:.1f} s "
              f"compute={r['compute_seconds']:.1f} s", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| light | method | runs | converged | failed | iterations | AFD (px) | final error (mm / deg) | "
             "sim time (s) | compute (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for light in ("constant", "varied"):
        for method in METHODS:
            rs = [r for r in rows if r["method"] == method and r["scene"].endswith(light)]
            if not rs:
                continue
            ok = [r for r in rs if r["outcome"] != "failed"]
            mean = lambda k: float(np.nanmean([r[k] for r in ok])) if ok else float("nan")
            lines.append(
                f"| {light} | {method} | {len(rs)} | {sum(r['outcome'] == 'converged' for r in rs)} | "
                f"{len(rs) - len(ok)} | {mean('iterations'):.1f} | {mean('afd_px'):.3f} | "
                f"{mean('final_error_mm'):.3f} / {mean('final_error_deg'):.4f} | {mean('sim_seconds'):.1f} | "
                f"{mean('compute_seconds'):.1f} |")
    return "\n".join(lines)


def plot(rows: list[dict], light: str, path: Path) -> None:
    """Remaining true position error (log mm) per iteration, one polyline per run (cv2)."""
    W, H, m = 900, 520, 60
    img = np.full((H, W, 3), 255, np.uint8)
    rs = [r for r in rows if r["scene"].endswith(light) and r["error_mm_per_iteration"]]
    max_it = max([len(r["error_mm_per_iteration"]) for r in rs] + [2])
    lo, hi = -2.0, 2.5       # log10 mm
    X = lambda i: int(m + (W - 2 * m) * i / (max_it - 1))
    Y = lambda e: int(H - m - (H - 2 * m) * (np.clip(math.log10(max(e, 1e-3)), lo, hi) - lo) / (hi - lo))
    cv2.rectangle(img, (m, m), (W - m, H - m), (0, 0, 0), 1)
    for p in range(int(lo), int(hi) + 1):
        cv2.line(img, (m, Y(10.0 ** p)), (W - m, Y(10.0 ** p)), (220, 220, 220), 1)
        cv2.putText(img, f"1e{p} mm", (2, Y(10.0 ** p) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for i in range(max_it):
        cv2.putText(img, str(i), (X(i) - 4, H - m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    colors = {"5pt-acr": (40, 40, 220), "i2acr": (200, 90, 20)}
    for r in rs:
        pts = np.array([[X(i), Y(e)] for i, e in enumerate(r["error_mm_per_iteration"]) if e is not None], np.int32)
        cv2.polylines(img, [pts], False, colors[r["method"]], 1, cv2.LINE_AA)
    cv2.putText(img, f"{light} light: remaining position error vs iteration (red 5pt-ACR, blue i2ACR)",
                (m, m - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def afd_floor(width: int, height: int) -> None:
    """AFD at the exact reference pose: light changed vs sensor noise only (no motion at all)."""
    from estimation.metrics import afd

    print("| scene | AFD, same pose, light changed (px) | AFD, same pose, same light (px) |")
    print("|---|---|---|")
    for name, light, d in scene_dicts(width, height, 8):
        if light != "varied":
            continue
        rig = TwinRig(parse_scene(d, source=name, base_dir=BASE_SCENE.parent), seed=0)
        a = rig.capture().image
        rig.set_epoch("inspection")
        b = rig.capture().image
        rig.set_epoch("reference")
        c = rig.capture().image
        print(f"| {name} | {afd(a, b):.3f} | {afd(a, c):.3f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2 scenes x 1 run at 640x427 (< 1 min)")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of " + ",".join(METHODS))
    ap.add_argument("--stop-px", type=float, default=None, help="i2ACR stop_image_px (default: the policy's)")
    ap.add_argument("--afd-floor", action="store_true", help="only measure the AFD floor of the varied-light scenes")
    args = ap.parse_args()
    methods = tuple(m for m in args.methods.split(",") if m)
    if not set(methods) <= set(METHODS):
        ap.error(f"--methods: unknown method in {args.methods!r}")
    if args.quick:
        args.scenes, args.runs, args.width = 2, 1, 640
    height = int(round(args.width * 2 / 3))
    if args.width == 640:
        height = 427
    if args.afd_floor:
        afd_floor(args.width, height)
        return
    config = InspectionConfig(afd_every_iteration=False, reference_planes=False)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for name, light, d in scene_dicts(args.width, height, args.scenes):
        scene = parse_scene(d, source=name, base_dir=BASE_SCENE.parent)
        for run in range(args.runs):
            rows.extend(run_one(scene, run, config, methods, args.stop_px))
            (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    md = table(rows)
    (args.out / "table.md").write_text(
        f"Table 1 on the twin ({args.scenes} scenes x {args.runs} runs, {args.width}x{height}), "
        f"{time.perf_counter() - t0:.0f} s wall\n\n{md}\n")
    for light in ("constant", "varied"):
        plot(rows, light, args.out / f"convergence_{light}.png")
    print(md)


if __name__ == "__main__":
    main()
