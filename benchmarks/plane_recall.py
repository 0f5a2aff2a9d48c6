"""Plane recall of the rig's plane sources on the split's twin scenes (issue 9, item 3).

A true surface is one of the scene's planes covering >= 5 % of the reference image (objects,
which are curved or several faces under one label, are left out); it is recovered when one
predicted region overlaps it with IoU >= 0.7 (both at full resolution, the source's label image
resized by nearest neighbour). Sources, as the rig runs them:
- ``two-view``: the reference and its aux image after the known stage translation, captured
  and segmented by the daemon's reference procedure (daemon/inspection.py, same light);
- ``fallback``: the reference and a current image after the start disturbance (40 mm / 3 deg)
  under the inspection light, from their matches (estimation/planes/fallback.py), as i2PE does
  when the current image has no aux pair; scored on the reference's labels.
n = true surfaces over the split's scenes (and runs).

    .venv/bin/python benchmarks/plane_recall.py [--split validation|tune] [--width 1920] [--runs 1]

Writes benchmarks/results/plane_recall_<split>/{table.md, results.json, labels_<scene>.png}.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from daemon.inspection import InspectionConfig, capture_reference  # noqa: E402
from daemon.observer import InspectionObserver  # noqa: E402
from estimation.errors import EstimationError  # noqa: E402
from estimation.features import extract_features, match_features  # noqa: E402
from estimation.geometry import Pose  # noqa: E402
from estimation.planes.fallback import segment_pair  # noqa: E402
from estimation.types import PlaneSegmentation, View  # noqa: E402
from table1 import PERTURB_DEG, PERTURB_MM, split_scene_dicts  # noqa: E402
from twin.scene import SPLITS, parse_scene  # noqa: E402
from twin.twin_rig import TwinRig  # noqa: E402

MIN_AREA_FRACTION = 0.05      # issue 9: true surfaces >= 5 % of the image
MIN_IOU = 0.7                 # issue 9: recovered at IoU >= 0.7
SOURCES = ("two-view", "fallback")


def full_res_labels(seg: PlaneSegmentation | None, w: int, h: int) -> np.ndarray:
    if seg is None:
        return np.zeros((h, w), np.int32)
    return cv2.resize(seg.labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)


def recall_of(true_labels: np.ndarray, n_planes: int, pred: np.ndarray) -> list[dict]:
    """Per true plane (label 1..n_planes with >= MIN_AREA_FRACTION of the image): best IoU with
    one predicted region and whether it is recovered."""
    out = []
    total = true_labels.size
    preds = [p for p in np.unique(pred) if p > 0]
    for lab in range(1, n_planes + 1):
        t = true_labels == lab
        if t.sum() < MIN_AREA_FRACTION * total:
            continue
        best = 0.0
        for p in preds:
            q = pred == p
            inter = np.count_nonzero(t & q)
            if inter:
                best = max(best, inter / np.count_nonzero(t | q))
        out.append({"label": lab, "area": float(t.sum() / total), "iou": best, "recovered": best >= MIN_IOU})
    return out


def colour(labels: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(3)
    lut = rng.integers(40, 255, (max(int(labels.max()) + 1, 2), 3)).astype(np.uint8)
    lut[0] = 0
    return lut[labels]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=SPLITS, default="validation")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)
    height = 427 if args.width == 640 else int(round(args.width * 2 / 3))
    out = REPO / "benchmarks" / "results" / (args.name or f"plane_recall_{args.split}")
    out.mkdir(parents=True, exist_ok=True)
    config = InspectionConfig()
    rows = []
    t0 = time.perf_counter()
    scenes = split_scene_dicts(args.split, args.width, height, ("varied",))[:args.scenes]
    for k, (name, _, d, base_dir) in enumerate(scenes):
        scene = parse_scene(d, source=name, base_dir=base_dir)
        renderer = None
        for run in range(args.runs):
            rig = TwinRig(scene, seed=run, renderer=renderer)
            renderer = rig.renderer
            reference = capture_reference(rig, scene.name, config, InspectionObserver())
            T_world_ref = Pose.from_dict(reference.meta["true_T_world_cam"])
            intr = reference.intrinsics
            w, h = intr.width, intr.height
            true = rig.renderer.render(T_world_ref, "reference", seed=0).labels.astype(np.int32)
            preds = {"two-view": full_res_labels(reference.planes, w, h)}
            rig.set_epoch("inspection")
            rig.disturb(1000 + run, translation_m=PERTURB_MM * 1e-3, rotation_rad=math.radians(PERTURB_DEG))
            cur_img = rig.capture().image
            try:
                ref_v = View(reference.image, reference.features)
                cur_v = View(cur_img, extract_features(cur_img, intr, config.features))
                m = match_features(ref_v.features, cur_v.features, config.pose.match)
                seg_ref, _, _ = segment_pair(ref_v, cur_v, m, intr, dataclasses.replace(config.pose.planes, source="fallback"))
                preds["fallback"] = full_res_labels(seg_ref, w, h)
            except EstimationError as exc:
                print(f"{name}: fallback refused: {exc}", file=sys.stderr)
                preds["fallback"] = np.zeros((h, w), np.int32)
            for src in SOURCES:
                per = recall_of(true, len(scene.planes), preds[src])
                rows.append({"scene": name, "run": run, "source": src, "planes_found": int(len(np.unique(preds[src])) - (preds[src] == 0).any()),
                             "surfaces": per})
                ious = ", ".join(f"{p['iou']:.2f}" for p in per)
                print(f"[{k + 1}/{len(scenes)}] {name} run {run} {src}: {sum(p['recovered'] for p in per)} of {len(per)} "
                      f"surfaces recovered (IoU {ious}), "
                      f"{rows[-1]['planes_found']} regions", file=sys.stderr, flush=True)
            if run == 0:
                small = lambda a: cv2.resize(a, (480, int(480 * h / w)), interpolation=cv2.INTER_NEAREST)  # noqa: E731
                tiles = [small(cv2.cvtColor(reference.image, cv2.COLOR_BGR2RGB) if reference.image.ndim == 3 else
                               cv2.cvtColor(reference.image, cv2.COLOR_GRAY2RGB)),
                         small(colour(np.where(true <= len(scene.planes), true, 0))),
                         small(colour(preds["two-view"])), small(colour(preds["fallback"]))]
                for tile, txt in zip(tiles, ("reference", "true planes", "two-view (ref+aux)", "fallback (ref+cur)")):
                    cv2.putText(tile, txt, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
                cv2.imwrite(str(out / f"labels_{name.replace('/', '_')}.png"), cv2.cvtColor(np.hstack(tiles), cv2.COLOR_RGB2BGR))
    lines = [f"Plane recall, split {args.split} ({len(scenes)} scenes x {args.runs} runs, {args.width}x{height}): true planes "
             f">= {100 * MIN_AREA_FRACTION:g} % of the image recovered at IoU >= {MIN_IOU}, {time.perf_counter() - t0:.0f} s", "",
             "| source | n (true surfaces) | recovered | recall | median best IoU | regions per image (mean) |", "|---|---|---|---|---|---|"]
    summary = []
    for src in SOURCES:
        per = [p for r in rows if r["source"] == src for p in r["surfaces"]]
        rec = sum(p["recovered"] for p in per)
        s = {"source": src, "n": len(per), "recovered": rec, "recall": rec / len(per) if per else float("nan"),
             "median_iou": float(np.median([p["iou"] for p in per])) if per else float("nan"),
             "regions_mean": float(np.mean([r["planes_found"] for r in rows if r["source"] == src]))}
        summary.append(s)
        lines.append(f"| {src} | {s['n']} | {rec} | {100 * s['recall']:.1f} % | {s['median_iou']:.2f} | {s['regions_mean']:.1f} |")
    lines += ["", "| scene | source | surfaces recovered | best IoU per surface |", "|---|---|---|---|"]
    for r in rows:
        ious = ", ".join(f"{p['iou']:.2f}" for p in r["surfaces"])
        lines.append(f"| {r['scene']} r{r['run']} | {r['source']} | {sum(p['recovered'] for p in r['surfaces'])} of "
                     f"{len(r['surfaces'])} | {ious} |")
    md = "\n".join(lines)
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps({"summary": summary, "rows": rows}, indent=1, default=float))
    print(md)
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
