"""Plane recall of the rig's plane sources and the reference survey's depth error on the split's
twin scenes (issue 9 item 3, issue 17 item 1).

A true surface is one of the scene's planes covering >= 5 % of the reference image (objects,
which are curved or several faces under one label, are left out); it is recovered when one
predicted region overlaps it with IoU >= 0.7 (both at full resolution, the source's label image
resized by nearest neighbour). Sources, as the rig runs them:
- ``survey``: the reference survey's 3-D planes (estimation/survey.py), from the views the
  daemon's reference procedure takes (daemon/inspection.py capture_reference, same light);
- ``two-view``: the reference and its aux image after the known stage translation (40 mm),
  segmented by the two-view source on the same capture;
- ``fallback``: the reference and a current image after the start disturbance (40 mm / 3 deg)
  under the inspection light, from their matches (estimation/planes/fallback.py), as i2PE does
  when the current image has no aux pair; scored on the reference's labels.
n = true surfaces over the split's scenes (and runs).

Depth (survey and the aux pair): the twin's TRUE depth (oracle, used only to score, never by the
survey) at the survey's depth samples (every 4 full-res px) and at the aux pair's keypoints:
median relative error, 90th percentile, coverage (fraction of the image with a survey depth) and
the median |error| / sigma (1 for an honest sigma, about 0.67 for a Gaussian). The survey's cost:
the twin clock's seconds and the stage travel (mm) of its motions.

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

from acr.daemon.inspection import InspectionConfig, capture_reference  # noqa: E402
from acr.daemon.observer import InspectionObserver  # noqa: E402
from acr.estimation.errors import EstimationError  # noqa: E402
from acr.estimation.features import extract_features, match_features  # noqa: E402
from acr.estimation.geometry import Pose  # noqa: E402
from acr.estimation.planes import PlaneConfig, TwoViewPlaneSource  # noqa: E402
from acr.estimation.planes.fallback import segment_pair  # noqa: E402
from acr.estimation.types import PlaneSegmentation, View  # noqa: E402
from table1 import PERTURB_DEG, PERTURB_MM, split_scene_dicts  # noqa: E402
from acr.twin.scene import SPLITS, parse_scene  # noqa: E402
from acr.twin.twin_rig import TwinRig  # noqa: E402

MIN_AREA_FRACTION = 0.05      # issue 9: true surfaces >= 5 % of the image
MIN_IOU = 0.7                 # issue 9: recovered at IoU >= 0.7
SOURCES = ("survey", "two-view", "fallback")
DEPTH_STEP_PX = 4.0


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


def _pct(x: float, digits: int = 1) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.{digits}f} %"


def depth_scores(name: str, run: int, reference, true_depth: np.ndarray) -> dict:
    """The survey's and the aux pair's depth against the twin's true depth (oracle, scoring only)."""
    h, w = true_depth.shape
    nan = float("nan")
    d = {"scene": name, "run": run, "views": 0, "planes": 0, "coverage": 0.0, "median_rel": nan, "p90_rel": nan,
         "median_z": nan, "aux_median_rel": nan, "seconds": nan, "travel_mm": nan}
    sv = reference.survey
    if sv is not None:
        pts, D, S = sv.sample(DEPTH_STEP_PX)
        ij = np.clip(np.round(pts).astype(np.int64), 0, [w - 1, h - 1])
        Dt = true_depth[ij[:, 1], ij[:, 0]].astype(np.float64)
        ok = np.isfinite(Dt)
        rel = np.abs(D[ok] - Dt[ok]) / Dt[ok]
        d.update(views=len(sv.t_ee_m), planes=len(sv.planes), coverage=sv.coverage(), seconds=sv.capture_seconds,
                 travel_mm=sv.travel_m * 1e3)
        if ok.any():
            d.update(median_rel=float(np.median(rel)), p90_rel=float(np.percentile(rel, 90)),
                     median_z=float(np.median(np.abs(D[ok] - Dt[ok]) / S[ok])))
    # The aux pair's own depth (the one-aux path), recomputed: reference.depth is the survey's.
    from acr.daemon.inspection import _pair_depth
    try:
        aux_depth, _ = _pair_depth(reference.features, reference.aux_features, reference.intrinsics,
                                   float(np.linalg.norm(reference.aux_translation_ee)), "ref-aux")
        kp = reference.features.keypoints[aux_depth.idx]
        ij = np.clip(np.round(kp).astype(np.int64), 0, [w - 1, h - 1])
        Dt = true_depth[ij[:, 1], ij[:, 0]].astype(np.float64)
        ok = np.isfinite(Dt)
        if ok.any():
            d["aux_median_rel"] = float(np.median(np.abs(aux_depth.depth[ok] - Dt[ok]) / Dt[ok]))
    except EstimationError:
        pass
    return d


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
    depth_rows = []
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
            truth = rig.renderer.render(T_world_ref, "reference", seed=0)     # oracle: scoring only
            true = truth.labels.astype(np.int32)
            sv = reference.survey
            preds = {"survey": full_res_labels(None if sv is None else sv.segmentation(), w, h)}
            try:
                aux_v = View(reference.aux_image, reference.aux_features)
                tv = TwoViewPlaneSource(PlaneConfig(source="two-view")).segment(
                    View(reference.image, reference.features, aux_v), intr)
            except EstimationError as exc:
                print(f"{name}: two-view refused: {exc}", file=sys.stderr)
                tv = None
            preds["two-view"] = full_res_labels(tv, w, h)
            depth_rows.append(depth_scores(name, run, reference, truth.depth))
            print(f"    depth: {json.dumps({k: v for k, v in depth_rows[-1].items() if k not in ('scene', 'run')}, default=float)}",
                  file=sys.stderr, flush=True)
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
                         small(colour(preds["survey"])), small(colour(preds["two-view"])), small(colour(preds["fallback"]))]
                for tile, txt in zip(tiles, ("reference", "true planes", "survey (3-D planes)", "two-view (ref+aux)",
                                             "fallback (ref+cur)")):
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
    lines += ["", "Depth against the twin's true depth (oracle, scoring only):", "",
              "| scene | survey views | survey planes | survey coverage | survey median rel. error | p90 | median abs(err)/sigma "
              "| aux pair (40 mm) median rel. error at keypoints | survey cost s (twin clock) | travel mm |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for d in depth_rows:
        lines.append(f"| {d['scene']} r{d['run']} | {d['views']} | {d['planes']} | {_pct(d['coverage'])} | {_pct(d['median_rel'], 2)} | "
                     f"{_pct(d['p90_rel'], 2)} | {d['median_z']:.2f} | {_pct(d['aux_median_rel'], 2)} | {d['seconds']:.1f} | {d['travel_mm']:.0f} |")
    if depth_rows:
        med = {k: float(np.nanmedian([d[k] for d in depth_rows])) for k in
               ("coverage", "median_rel", "p90_rel", "median_z", "aux_median_rel", "seconds", "travel_mm")}
        lines.append(f"| median (n = {len(depth_rows)} scenes) | | | {_pct(med['coverage'])} | {_pct(med['median_rel'], 2)} | "
                     f"{_pct(med['p90_rel'], 2)} | {med['median_z']:.2f} | {_pct(med['aux_median_rel'], 2)} | {med['seconds']:.1f} | "
                     f"{med['travel_mm']:.0f} |")
    lines += ["", "| scene | source | surfaces recovered | best IoU per surface |", "|---|---|---|---|"]
    for r in rows:
        ious = ", ".join(f"{p['iou']:.2f}" for p in r["surfaces"])
        lines.append(f"| {r['scene']} r{r['run']} | {r['source']} | {sum(p['recovered'] for p in r['surfaces'])} of "
                     f"{len(r['surfaces'])} | {ious} |")
    md = "\n".join(lines)
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps({"summary": summary, "rows": rows, "depth": depth_rows}, indent=1, default=float))
    print(md)
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
