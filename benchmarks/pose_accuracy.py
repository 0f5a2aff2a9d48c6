"""Relative-pose accuracy under lighting change, measured as the rig does it (issue 9).

Methods (columns):
- ``i2pe``: estimation.i2pe with the planes the rig has: the reference built by the daemon's own
  capture procedure on the twin (daemon/inspection.py: reference + aux image after the known stage
  translation, two-view planes), the current image alone, the rig's PoseConfig; on FGCD, which
  has no aux pair, i2PE's fallback planes (matches of the pair). Never true labels.
- ``i2pe (oracle planes)``: the same with the renderer's TRUE plane labels in both images
  (twin only; an oracle input, reported only under that heading).
- ``5pt``: OpenCV 5-point + RANSAC + recoverPose (estimation/baselines.py); ``deh``: De-H.
- ``i2pe (no reassignment)`` (``--ablation``): i2pe without the reassignment stage, same pairs.
- ``poselib``: the peer a user would pick: RootSIFT matches (the project's matcher) and PoseLib's
  LO-RANSAC 5-point with its non-linear refinement (``poselib.estimate_relative_pose``; the
  ``bench`` extra of pyproject.toml; the column is skipped with a note when it is not installed).

Datasets (``--datasets``; each on the half ``--split tune|validation``, default validation,
twin/scenes/SPLIT.md):
- ``render``: the split's twin scenes; per scene the paper's light sweep (13 directions: 1..12
  o'clock and front, x 3 distances) with a random 30-100 mm / 1-3 deg motion per cell, and the
  same pairs (same motion) without light change.
- ``near``: near convergence, 0.05-0.3 deg and 2-8 mm, light changed (random sweep cell).
- ``fgcd``: the split's FGCD groups (Feng et al., ICCV 2015; $ACR_FGCD_DIR, docs/DATA.md):
  ``fgcd same-pose`` 1-1 vs 1-k (k = 2..7), true pose the identity
  (pure rotation: the 5-point is degenerate there, it is reported anyway); ``fgcd warped`` the
  current image warped by a known rotation H = K R K^-1 with an ASSUMED K (f = 1.2 w, centred;
  the crops' intrinsics are not published); ``fgcd motion`` the two observations 1-k vs 2-k,
  whose true pose is unknown: agreement with a REGISTRATION, NOT GROUND TRUTH (one homography
  fitted by RANSAC on the RootSIFT matches of all seven lightings pooled, changed pixels of
  GT.png excluded, decomposed with the assumed K; the wall-facing solution).

Failures: error > 1 deg or no answer (a typed refusal counts as one). Medians count failures
as +inf ("median rot err") and over answered pairs only ("answered").

    .venv/bin/python benchmarks/pose_accuracy.py --quick                  # a few minutes
    .venv/bin/python benchmarks/pose_accuracy.py --split validation       # all datasets, 1920x1280
    .venv/bin/python benchmarks/pose_accuracy.py --split tune --datasets render,near --width 1280

Writes benchmarks/results/pose_accuracy_<split>[_quick]/{table.md, results.json, heat_*.png}.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acr.daemon.inspection import InspectionConfig, _ref_view, capture_reference  # noqa: E402
from acr.daemon.observer import InspectionObserver  # noqa: E402
from acr.estimation.camera_model import Intrinsics  # noqa: E402
from acr.estimation.errors import EstimationError  # noqa: E402
from acr.estimation.features import extract_features, match_features  # noqa: E402
from acr.estimation.geometry import Pose, direction_error_deg, rotation_error_deg, rotvec_to_R  # noqa: E402
from acr.estimation.i2pe import PosePrior, estimate_pose  # noqa: E402
from acr.estimation.types import PlaneSegmentation, View  # noqa: E402
from table1 import split_scene_dicts  # noqa: E402
from acr.twin.scene import PAPER_DIRECTIONS, SPLITS, parse_scene  # noqa: E402
from acr.twin.twin_rig import TwinRig  # noqa: E402

FGCD_SPLIT = {"tune": ("Db-1", "Db-2"), "validation": ("Db-3", "Db-4", "Db-5")}   # twin/scenes/SPLIT.md
FAIL_DEG = 1.0
ASSUMED_F_OVER_W = 1.2
SWEEP_DISTANCES_M = (3.0, 6.0, 10.0)      # three of the paper's 1..13 m (intensity)
ORACLE = "i2pe (oracle planes)"
NO_REASSIGN = "i2pe (no reassignment)"
PEER = "poselib"
GT_DILATE_PX = 15                          # margin around FGCD's changed pixels


def progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def fgcd_dir() -> Path:
    """$ACR_FGCD_DIR, else ../shared/data/fgcd-dev beside the repository (docs/DATA.md)."""
    return Path(os.environ.get("ACR_FGCD_DIR") or REPO.parent / "shared" / "data" / "fgcd-dev")


def poselib_or_none():
    try:
        import poselib
    except ImportError:
        return None
    return poselib


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def random_motion(rng: np.random.Generator, mm: tuple[float, float], deg: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """T_cur_ref (R, t metres) with |t| uniform in mm and the rotation angle uniform in deg."""
    return rotvec_to_R(_unit(rng) * math.radians(rng.uniform(*deg))), _unit(rng) * rng.uniform(*mm) * 1e-3


def peer_pose(poselib, ref: View, cur: View, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """RootSIFT matches + PoseLib LO-RANSAC 5-point: T_cur_ref (R, unit t)."""
    m = match_features(ref.features, cur.features)
    if len(m) < 5:
        raise EstimationError(f"poselib: {len(m)} matches")
    K = intr.K
    cam = {"model": "PINHOLE", "width": intr.width, "height": intr.height,
           "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    pose, info = poselib.estimate_relative_pose(ref.features.points[m.idx_a], cur.features.points[m.idx_b], cam, cam,
                                                {"max_epipolar_error": 1.0 * intr.width / 1920, "seed": 0}, {})
    if info.get("num_inliers", 0) < 5:
        raise EstimationError("poselib: no model")
    t = np.asarray(pose.t, np.float64)
    return np.asarray(pose.R, np.float64), t / max(np.linalg.norm(t), 1e-12)


def run_methods(ref: View, cur: View, intr: Intrinsics, R: np.ndarray | None, t: np.ndarray | None, methods,
                config: InspectionConfig, oracle: tuple[PlaneSegmentation, PlaneSegmentation] | None = None,
                poselib=None, prior: PosePrior | None = None) -> dict:
    """Each method's rotation / translation-direction error against (R, t) (T_cur_ref; t None or
    zero: rotation only)."""
    out = {}
    for m in methods:
        t0 = time.perf_counter()
        try:
            if m == "i2pe":
                p = estimate_pose(ref, cur, intr, "i2pe", config.pose, prior=prior)
                Re, te = p.R_cur_ref, p.t_cur_ref
            elif m == NO_REASSIGN:
                p = estimate_pose(ref, cur, intr, "i2pe", dataclasses.replace(config.pose, reassign_rounds=0))
                Re, te = p.R_cur_ref, p.t_cur_ref
            elif m == ORACLE:
                if oracle is None:
                    continue
                p = estimate_pose(View(ref.image, ref.features, planes=oracle[0]),
                                  View(cur.image, cur.features, planes=oracle[1]), intr, "i2pe", config.pose)
                Re, te = p.R_cur_ref, p.t_cur_ref
            elif m == PEER:
                Re, te = peer_pose(poselib, ref, cur, intr)
            else:
                p = estimate_pose(ref, cur, intr, m)
                Re, te = p.R_cur_ref, p.t_cur_ref
            rot = rotation_error_deg(Re, R)
            tdir = direction_error_deg(te, t) if t is not None and np.any(t) and np.any(te) else float("nan")
            out[m] = {"rot": float(rot), "tdir": float(tdir), "ok": True}
            if m != PEER:
                out[m].update(matches=int(p.n_matches), inliers=int(len(p.inlier_ref_idx)))
        except EstimationError as exc:
            out[m] = {"rot": float("nan"), "tdir": float("nan"), "ok": False, "error": str(exc)[:200]}
        out[m]["seconds"] = time.perf_counter() - t0
    return out


def _fmt(res: dict) -> str:
    return ", ".join(f"{m} {v['rot']:.3f}/{v['tdir']:.1f}" for m, v in res.items())


# -- twin datasets ---------------------------------------------------------------------------------
def _save(rows: list[dict], path: Path) -> None:
    path.write_text(json.dumps({"rows": rows}, default=float))


# ``+prior`` variants: the prior a loop has after one estimate and a motion, made from the true
# T_cur_ref with this error (a random rotation of PRIOR_ERR_DEG, a random step of PRIOR_ERR_MM)
# and a search radius of PRIOR_RADIUS_PX_AT_1920; the surface at the reference's median depth.
PRIOR_ERR_DEG = 0.1
PRIOR_ERR_MM = 5.0
PRIOR_RADIUS_PX_AT_1920 = 20.0
SUPPLY_PER_CELL = 40


@dataclasses.dataclass(frozen=True)
class Variant:
    """An i2pe column on the same pairs: its own feature configuration (reference and current
    image alike) and whether it is handed a prior."""

    config: InspectionConfig
    prior: bool


def variant_configs(specs: str | None, config: InspectionConfig) -> dict[str, Variant]:
    """``--variants 1280,960/4000,1920+supply+prior``: SIFT working size [/keypoint cap],
    ``+supply`` (FeatureConfig.supply_per_cell = SUPPLY_PER_CELL), ``+prior`` (a PosePrior, see
    PRIOR_ERR_DEG), ``+allseeds`` (PoseConfig.seed_keep = 0: every seed fully refined); each a
    column ``i2pe@SPEC``."""
    out = {}
    for spec in filter(None, (specs or "").split(",")):
        base, *flags = spec.split("+")
        if set(flags) - {"supply", "prior", "allseeds"}:
            raise ValueError(f"--variants: unknown flag in {spec!r} (supply, prior, allseeds)")
        side, _, cap = base.partition("/")
        feats = dataclasses.replace(config.features, working_max_side=int(side),
                                    supply_per_cell=SUPPLY_PER_CELL if "supply" in flags else 0,
                                    **({"max_features": int(cap)} if cap else {}))
        pose = dataclasses.replace(config.pose, seed_keep=0) if "allseeds" in flags else config.pose
        out[f"i2pe@{spec}"] = Variant(dataclasses.replace(config, features=feats, pose=pose), "prior" in flags)
    return out


def loop_prior(R: np.ndarray, t: np.ndarray, distance_m: float, intr: Intrinsics, rng: np.random.Generator) -> PosePrior:
    """The true T_cur_ref (t metres) off by PRIOR_ERR_DEG / PRIOR_ERR_MM, as a PosePrior."""
    R_err = rotvec_to_R(_unit(rng) * math.radians(PRIOR_ERR_DEG))
    return PosePrior.from_pose(R_err @ R, t + _unit(rng) * PRIOR_ERR_MM * 1e-3, distance_m, intr.K,
                               PRIOR_RADIUS_PX_AT_1920 * max(intr.width, intr.height) / 1920)


def run_variants(variants: dict[str, Variant], refs: dict, image: np.ndarray, intr: Intrinsics, R, t,
                 distance_m: float, seed: int) -> dict:
    """Each variant's i2pe on the same current image (its own SIFT of it, its own reference)."""
    out = {}
    for name, v in variants.items():
        t0 = time.perf_counter()
        try:
            cur = View(image, extract_features(image, intr, v.config.features))
        except EstimationError as exc:
            out[name] = {"rot": float("nan"), "tdir": float("nan"), "ok": False, "error": str(exc), "seconds": 0.0}
            continue
        sift_s = time.perf_counter() - t0
        prior = loop_prior(R, t, distance_m, intr, np.random.default_rng(seed)) if v.prior else None
        out[name] = run_methods(refs[name], cur, intr, R, t, ["i2pe"], v.config, prior=prior)["i2pe"]
        out[name]["sift_seconds"] = sift_s
    return out


def twin_cases(split: str, width: int, sets: set[str], directions, distances, n_near: int, n_scenes: int | None,
               methods, poselib, config: InspectionConfig, rows: list[dict], partial: Path,
               variants: dict[str, Variant] | None = None, only: str | None = None) -> None:
    height = 427 if width == 640 else int(round(width * 2 / 3))
    scenes = split_scene_dicts(split, width, height, ("varied",))[:n_scenes]
    variants = variants or {}
    for k, (name, _, d, base_dir) in enumerate(scenes):
        if only is not None and only not in name:     # k stays the scene's index: the same pairs
            continue
        scene = parse_scene(d, source=name, base_dir=base_dir)
        # The same reference images for every variant: a fresh rig with the same seed each.
        var_refs = {name: _ref_view(capture_reference(TwinRig(scene, seed=k), scene.name, v.config, InspectionObserver()))
                    for name, v in variants.items()}
        rig = TwinRig(scene, seed=k)
        reference = capture_reference(rig, scene.name, config, InspectionObserver())
        T_world_ref = Pose.from_dict(reference.meta["true_T_world_cam"])
        intr = reference.intrinsics
        n_planes = len(scene.planes)
        ref_view = _ref_view(reference)
        distance_m = float(np.median(reference.depth.depth))          # the +prior variants' surface

        def planes_of(labels):
            return PlaneSegmentation(np.where(labels <= n_planes, labels, 0).astype(np.int16), 1.0, "ground-truth")

        ref_oracle = planes_of(rig.renderer.render(T_world_ref, "reference", seed=0).labels)
        base = scene.lighting("reference")
        rng = np.random.default_rng(1000 + k)

        def one(R, t, light, seed, dataset, case, light_diff, cell):
            T_world_cur = T_world_ref @ Pose(R, t).inverse()         # T_cur_ref = (R, t)
            r = rig.renderer.render(T_world_cur, light, seed=seed)
            t0 = time.perf_counter()
            try:
                cur = View(r.image, extract_features(r.image, intr, config.features))
            except EstimationError as exc:
                res = {m: {"rot": float("nan"), "tdir": float("nan"), "ok": False, "error": str(exc), "seconds": 0.0}
                       for m in methods if m != ORACLE}
            else:
                sift_s = time.perf_counter() - t0
                res = run_methods(ref_view, cur, intr, R, t, methods, config, (ref_oracle, planes_of(r.labels)), poselib)
                for v in res.values():
                    v["sift_seconds"] = sift_s
            res.update(run_variants(variants, var_refs, r.image, intr, R, t, distance_m, seed))
            rows.append({"dataset": dataset, "scene": name, "case": case, "light_diff": light_diff, "cell": cell,
                         "motion_mm": float(np.linalg.norm(t) * 1e3),
                         "motion_deg": float(np.degrees(np.linalg.norm(cv2.Rodrigues(R)[0]))), "results": res})
            progress(f"[{k + 1}/{len(scenes)}] {dataset} {name} {case}: {_fmt(res)}")
            _save(rows, partial)

        if "render" in sets:
            for dist in distances:
                for dr in directions:
                    R, t = random_motion(rng, (30.0, 100.0), (1.0, 3.0))
                    seed = int(rng.integers(1 << 30))
                    cell = ("front" if dr == 0 else f"{dr}h", dist)
                    one(R, t, base.with_(direction=dr, distance_m=dist), seed, "render", f"{cell[0]} {dist:g} m", True, cell)
                    one(R, t, base, seed, "render", f"{cell[0]} {dist:g} m same light", False, cell)
        if "near" in sets:
            for i in range(n_near):
                R, t = random_motion(rng, (2.0, 8.0), (0.05, 0.3))
                dr, dist = int(rng.choice(directions)), float(rng.choice(distances))
                one(R, t, base.with_(direction=dr, distance_m=dist), int(rng.integers(1 << 30)), "near",
                    f"near {i} dir {dr} {dist:g} m", True, None)


# -- FGCD --------------------------------------------------------------------------------------------
def _assumed_intrinsics(img: np.ndarray) -> Intrinsics:
    h, w = img.shape[:2]
    f = ASSUMED_F_OVER_W * w
    return Intrinsics(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]), w, h)


def registration(db: Path, intr: Intrinsics, views1: dict, views2: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """Registration of observation 2 to 1 (NOT ground truth): one RANSAC homography on the pooled
    RootSIFT matches of all lightings, matches on changed pixels (GT.png, dilated) excluded,
    decomposed with the assumed K; the solution whose plane faces the camera. Returns
    (R_cur_ref, t over d (ref frame units), info), ref = observation 1, cur = observation 2."""
    gt = cv2.imread(str(db / "GT.png"), cv2.IMREAD_GRAYSCALE)
    changed = cv2.dilate((gt > 0).astype(np.uint8), np.ones((2 * GT_DILATE_PX + 1,) * 2, np.uint8)) > 0 \
        if gt is not None else np.zeros((intr.height, intr.width), bool)
    pa, pb = [], []
    for k in views1:
        m = match_features(views1[k].features, views2[k].features)
        a, b = views1[k].features.points[m.idx_a], views2[k].features.points[m.idx_b]
        kp = views2[k].features.keypoints[m.idx_b]
        ok = ~changed[np.clip(kp[:, 1].round().astype(int), 0, intr.height - 1),
                      np.clip(kp[:, 0].round().astype(int), 0, intr.width - 1)]
        pa.append(a[ok])
        pb.append(b[ok])
    pa, pb = np.concatenate(pa), np.concatenate(pb)
    cv2.setRNGSeed(0)
    H, mask = cv2.findHomography(pa, pb, cv2.RANSAC, 1.5)
    inl = int(mask.sum())
    resid = np.linalg.norm(cv2.perspectiveTransform(pa[mask.ravel() > 0].reshape(-1, 1, 2), H).reshape(-1, 2)
                           - pb[mask.ravel() > 0], axis=1)
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H, intr.K)
    # OpenCV's H = R + t n^T / d with n^T X_ref = d > 0: a wall in front of the reference camera
    # has n along +z; the solution whose normal is closest to the optical axis
    i = int(np.argmax([float(n.ravel()[2]) for n in ns]))
    return np.asarray(Rs[i]), np.asarray(ts[i]).ravel(), {"matches": int(len(pa)), "inliers": inl,
                                                           "median_residual_px": float(np.median(resid))}


def fgcd_cases(split: str, quick: bool, methods, poselib, config: InspectionConfig, sets: set[str],
               rows: list[dict], partial: Path) -> None:
    rng = np.random.default_rng(2026)
    ks = (2, 5) if quick else (2, 3, 4, 5, 6, 7)
    groups = FGCD_SPLIT[split][:1 if quick else None]
    meth = [m for m in methods if m != ORACLE]
    for db_name in groups:
        db = fgcd_dir() / db_name
        imgs = {(o, k): cv2.imread(str(db / f"{o}-{k}.png")) for o in (1, 2) for k in range(1, 8)}
        intr = _assumed_intrinsics(imgs[(1, 1)])
        views = {key: View(im, extract_features(im, intr, config.features)) for key, im in imgs.items()}
        ref = views[(1, 1)]
        if "fgcd" in sets:
            for k in ks:
                res = run_methods(ref, views[(1, k)], intr, np.eye(3), None, meth, config, poselib=poselib)
                rows.append({"dataset": "fgcd same-pose (identity)", "scene": db_name, "case": f"1-1 vs 1-{k}",
                             "light_diff": True, "results": res})
                progress(f"fgcd same-pose {db_name} 1-{k}: {_fmt(res)}")
                for light_diff in ((True, False) if k == ks[0] else (True,)):
                    R = rotvec_to_R(_unit(rng) * math.radians(rng.uniform(0.4, 2.0)))
                    H = intr.K @ R @ np.linalg.inv(intr.K)
                    src = imgs[(1, k)] if light_diff else imgs[(1, 1)]
                    warped = cv2.warpPerspective(src, H, (intr.width, intr.height), flags=cv2.INTER_LINEAR,
                                                 borderMode=cv2.BORDER_REFLECT)
                    try:
                        cur = View(warped, extract_features(warped, intr, config.features))
                        res = run_methods(ref, cur, intr, R, None, meth, config, poselib=poselib)
                    except EstimationError as exc:
                        res = {m: {"rot": float("nan"), "tdir": float("nan"), "ok": False, "error": str(exc), "seconds": 0.0}
                               for m in meth}
                    rows.append({"dataset": "fgcd warped (assumed K)", "scene": db_name,
                                 "case": f"1-1 vs 1-{k if light_diff else 1} warped", "light_diff": light_diff,
                                 "results": res})
                    progress(f"fgcd warped {db_name} 1-{k} light_diff={light_diff}: {_fmt(res)}")
        if "fgcd-motion" in sets or "fgcd" in sets:
            R_reg, t_reg, info = registration(db, intr, {k: views[(1, k)] for k in range(1, 8)},
                                              {k: views[(2, k)] for k in range(1, 8)})
            progress(f"fgcd registration {db_name}: {info}, rotation {np.degrees(np.linalg.norm(cv2.Rodrigues(R_reg)[0])):.3f} deg, "
                     f"|t/d| {np.linalg.norm(t_reg):.4f}")
            for k in ks:
                res = run_methods(views[(1, 1)], views[(2, k)], intr, R_reg, t_reg, meth, config, poselib=poselib)
                rows.append({"dataset": "fgcd motion (vs registration, not ground truth)", "scene": db_name,
                             "case": f"1-1 vs 2-{k}", "light_diff": k != 1, "registration": info, "results": res})
                progress(f"fgcd motion {db_name} 1-1 vs 2-{k}: {_fmt(res)}")
        _save(rows, partial)


# -- summary ----------------------------------------------------------------------------------------
def summarise(rows: list[dict], methods) -> list[dict]:
    groups: dict[tuple[str, bool], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["light_diff"]), []).append(r)
    out = []
    for (ds, ld), rs in groups.items():
        for m in methods:
            rr = [r["results"][m] for r in rs if m in r["results"]]
            if not rr:
                continue
            rot = np.array([x["rot"] for x in rr])
            tdir = np.array([x["tdir"] for x in rr])
            fail = np.array([not x["ok"] or not (x["rot"] <= FAIL_DEG) for x in rr])
            ok_rot, ok_t = rot[np.isfinite(rot)], tdir[np.isfinite(tdir)]
            out.append({"dataset": ds, "light_diff": ld, "method": m, "n": len(rr),
                        "median_rot_deg": float(np.median(np.where(np.isfinite(rot), rot, np.inf))),
                        "median_rot_answered": float(np.median(ok_rot)) if ok_rot.size else float("nan"),
                        "median_tdir_deg": float(np.median(ok_t)) if ok_t.size else float("nan"),
                        "failures": float(fail.mean()),
                        "median_seconds": float(np.median([x["seconds"] for x in rr])),
                        "median_matches": float(np.median([x.get("matches", np.nan) for x in rr])),
                        "median_sift_seconds": float(np.median([x.get("sift_seconds", np.nan) for x in rr]))})
    return out


def table_md(summary: list[dict]) -> str:
    lines = ["| dataset | light diff | method | n | median rot err (deg) | median rot, answered | "
             "median t-dir err (deg) | failures (>1 deg or none) | median s | median SIFT s (cur) | median matches |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['dataset']} | {'yes' if s['light_diff'] else 'no'} | {s['method']} | {s['n']} | "
                     f"{s['median_rot_deg']:.4f} | {s['median_rot_answered']:.4f} | {s['median_tdir_deg']:.3f} | "
                     f"{100 * s['failures']:.1f}% | {s['median_seconds']:.2f} | {s.get('median_sift_seconds', math.nan):.2f} | "
                     f"{s.get('median_matches', math.nan):.0f} |")
    return "\n".join(lines)


def heat_map(rows: list[dict], method: str, path: Path) -> None:
    """Median (over scenes) rotation error per light direction (columns) x distance (rows), light
    changed; log colour 0.001..10 deg; 'fail' when the median pair failed."""
    rs = [r for r in rows if r["dataset"] == "render" and r["light_diff"] and method in r["results"]]
    if not rs:
        return
    dirs = list(dict.fromkeys(r["cell"][0] for r in rs))
    dists = sorted({r["cell"][1] for r in rs})
    cell, top, left = 64, 40, 70
    img = np.full((top + cell * len(dists) + 50, left + cell * len(dirs), 3), 255, np.uint8)
    lo, hi = math.log10(0.001), math.log10(10.0)
    for i, dist in enumerate(dists):
        cv2.putText(img, f"{dist:g} m", (5, top + i * cell + cell // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        for j, dr in enumerate(dirs):
            es = [r["results"][method]["rot"] for r in rs if tuple(r["cell"]) == (dr, dist)]
            e = float(np.median([x if np.isfinite(x) else np.inf for x in es])) if es else float("nan")
            v = 255 if not np.isfinite(e) else int(np.clip((math.log10(max(e, 1e-3)) - lo) / (hi - lo) * 255, 0, 255))
            colour = cv2.applyColorMap(np.array([[v]], np.uint8), cv2.COLORMAP_JET)[0, 0].tolist()
            x0, y0 = left + j * cell, top + i * cell
            cv2.rectangle(img, (x0, y0), (x0 + cell - 2, y0 + cell - 2), colour, -1)
            cv2.putText(img, "fail" if not np.isfinite(e) else f"{e:.3f}", (x0 + 3, y0 + cell // 2),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1)
    for j, dr in enumerate(dirs):
        cv2.putText(img, dr, (left + j * cell + 4, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"{method}: median rotation error (deg) over scenes, light changed; log colour 0.001..10",
                (5, img.shape[0] - 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=SPLITS, default="validation")
    ap.add_argument("--quick", action="store_true", help="2 scenes, 4 directions x 1 distance, 640x427, 1 FGCD group")
    ap.add_argument("--datasets", default="render,near,fgcd", help="comma list of render, near, fgcd, fgcd-motion")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--scenes", type=int, default=None, help="only the first N scenes of the split")
    ap.add_argument("--only", default=None, help="only the split's scenes whose name contains this")
    ap.add_argument("--directions", default=None, help="comma list of o'clock directions (0 = front; default all 13)")
    ap.add_argument("--distances", default=None, help="comma list of light distances m (default 3,6,10)")
    ap.add_argument("--near", type=int, default=6, help="near-convergence pairs per scene")
    ap.add_argument("--name", default=None, help="results sub-directory")
    ap.add_argument("--ablation", action="store_true",
                    help=f"add the column '{NO_REASSIGN}': i2pe with PoseConfig.reassign_rounds = 0, same pairs")
    ap.add_argument("--from-partial", action="store_true", help="only summarise the pairs in NAME/partial.json")
    ap.add_argument("--methods", default=None, help="comma list of the methods to run (default all)")
    ap.add_argument("--variants", default=None,
                    help="comma list of i2pe variants SIDE[/CAP][+supply][+prior][+allseeds], e.g. 1280,1920+prior: "
                         "columns i2pe@SPEC on the same twin pairs (SIFT of reference and current at that working "
                         "size and keypoint cap; +supply: per-cell feature supply; +prior: a loop's prior)")
    args = ap.parse_args(argv)
    sets = set(args.datasets.split(","))
    if not sets <= {"render", "near", "fgcd", "fgcd-motion"}:
        ap.error(f"--datasets: unknown dataset in {args.datasets!r}")
    directions = PAPER_DIRECTIONS if args.directions is None else tuple(int(x) for x in args.directions.split(","))
    distances = SWEEP_DISTANCES_M if args.distances is None else tuple(float(x) for x in args.distances.split(","))
    if args.quick:
        args.width, args.scenes, args.near = 640, args.scenes or 2, 2
        directions, distances = (0, 3, 6, 9) if args.directions is None else directions, distances[1:2] if args.distances is None else distances
    poselib = poselib_or_none()
    methods = ["i2pe", ORACLE, "5pt", "deh"] + ([PEER] if poselib is not None else []) + ([NO_REASSIGN] if args.ablation else [])
    notes = [] if poselib is not None else ["poselib is not installed (pip install -e '.[bench]'): its column is skipped"]
    if args.methods:
        unknown = set(args.methods.split(",")) - set(methods)
        if unknown:
            ap.error(f"--methods: unknown or unavailable {', '.join(sorted(unknown))} (known: {', '.join(methods)})")
        methods = [m for m in methods if m in args.methods.split(",")]
    config = InspectionConfig()
    try:
        variants = variant_configs(args.variants, config)
    except ValueError as exc:
        ap.error(str(exc))
    out = REPO / "benchmarks" / "results" / (args.name or f"pose_accuracy_{args.split}{'_quick' if args.quick else ''}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # rows grow as pairs finish; partial.json is rewritten after each one (--from-partial reads it)
    rows: list[dict] = json.loads((out / "partial.json").read_text())["rows"] if args.from_partial else []
    if args.from_partial:
        methods = [m for m in methods if any(m in r["results"] for r in rows)]
        notes.append("summary of the pairs that finished (partial.json)")
        sets = set()
    if sets & {"render", "near"}:
        twin_cases(args.split, args.width, sets, directions, distances, args.near, args.scenes, methods, poselib, config,
                   rows, out / "partial.json", variants, args.only)
    if sets & {"fgcd", "fgcd-motion"}:
        if fgcd_dir().is_dir():
            fgcd_cases(args.split, args.quick, methods, poselib, config, sets, rows, out / "partial.json")
        else:
            notes.append(f"FGCD not found at {fgcd_dir()} (set ACR_FGCD_DIR): skipped")
    extra = sorted({m for r in rows for m in r["results"]} - set(methods))      # the variants' columns
    summary = summarise(rows, methods + extra)
    title = (f"Pose accuracy, split {args.split}, twin {args.width} px wide, {len(rows)} pairs, "
             f"{time.perf_counter() - t0:.0f} s wall. i2pe: the rig's plane source; '{ORACLE}': TRUE labels (oracle).")
    md = "\n".join([title, ""] + [f"Note: {n}" for n in notes] + ["", table_md(summary)])
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps({"title": title, "notes": notes, "summary": summary, "rows": rows},
                                                 indent=1, default=float))
    for m in (x for x in methods if x != NO_REASSIGN):     # its heat map would take i2pe's file name
        heat_map(rows, m, out / f"heat_{m.split()[0]}{'_oracle' if m == ORACLE else ''}.png")
    print(md)
    print(f"\nresults in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
