"""The light floor: how far each displacement measurement is from the truth when the light changes.

Pairs with a known true displacement (issue 17):

- ``twin``: the split's twin scenes (``--split tune|validation``; never ``test``) rendered at the
  reference pose under the reference light (the reference image) and, surface changes off, under
  the same light (noise only) and the inspection light at the reference pose and at small known
  offsets (0.05-0.3 deg / 1-5 mm, seeded); the true displacement of every sample pixel from the
  renderer's true depth (lens distortion included), 1920x1280 unless ``--width``.
- ``fgcd``: FGCD same-pose lighting pairs (one observation, lighting 1 against 2..7; true
  displacement ~0; tune: Db-1..2, validation: Db-3..5; W. Feng et al., ICCV 2015, docs/DATA.md).

For each cue (estimation/light_cues.py: SIFT keypoints, DIS on intensity / locally normalized
intensity / log-chromaticity of linearized colour / unit gradient / rank transform, per-patch ECC
and phase correlation) and each combination (per-point median of the valid cues), per pair: the
median error of one measurement, and the shared shift = |component-wise median of the errors|
(what a robust mean over the pair cannot remove; a camera rotation looks the same). ``--final``
also runs the final stage (estimation/final_stage.py) on each pair with the true depth (oracle
depth) and reports its rotation error and the shared shift of its fitted field.

Table: median over pairs of each figure, n pairs beside it; per-pair rows in results.json.

    nice -n 5 .venv/bin/python benchmarks/light_floor.py --split tune --datasets twin,fgcd
    nice -n 5 .venv/bin/python benchmarks/light_floor.py --split validation --final

Writes benchmarks/results/light_floor_<split>_<datasets>/{table.md,results.json}; renders are cached in
benchmarks/results/light_floor_cache/. Figures: benchmarks/LIGHT_FLOOR.md.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acr.estimation.camera_model import Intrinsics  # noqa: E402
from acr.estimation.features import extract_features, match_features  # noqa: E402
from acr.estimation.geometry import Pose, rotvec_to_R  # noqa: E402
from acr.estimation.light_cues import DENSE_CUES, PATCH_CUES, Cue, measure  # noqa: E402
from acr.twin.render import Renderer  # noqa: E402
from acr.twin.scene import parse_scene, shipped_scene, shipped_scene_names  # noqa: E402

OUT = REPO / "benchmarks" / "results"
CACHE = OUT / "light_floor_cache"
FGCD_SPLIT = {"tune": ("Db-1", "Db-2"), "validation": ("Db-3", "Db-4", "Db-5")}
GRID_TWIN_PX = 16
GRID_FGCD_PX = 8
MARGIN_PX = 24
PATCH_EVERY = 4                 # patch matchers run on every 4th grid point (time)
SIFT_GROSS_PX = 3.0             # a SIFT match this far from the truth is a mismatch (a RANSAC removes it)
COMBOS = {
    "median(chroma, rank, gradient)": (Cue.DIS_CHROMA, Cue.DIS_RANK, Cue.DIS_GRADIENT),
    "median(chroma, rank)": (Cue.DIS_CHROMA, Cue.DIS_RANK),
    "median(chroma, normalized, rank)": (Cue.DIS_CHROMA, Cue.DIS_NORMALIZED, Cue.DIS_RANK),
    "median(all dense)": DENSE_CUES,
}


def progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def fgcd_dir() -> Path:
    return Path(os.environ.get("ACR_FGCD_DIR", REPO.parent.parent / "shared" / "data" / "fgcd-dev"))


# -- truth --------------------------------------------------------------------------------------
def undistorted_rays(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N,3) rays [x, y, 1] of distorted full-resolution pixels."""
    if intr.has_distortion:
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), intr.K, intr.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)).reshape(-1, 2)
    else:
        xy = (np.c_[uv, np.ones(len(uv))] @ intr.K_inv.T)[:, :2]
    return np.c_[xy, np.ones(len(xy))]


def project(X: np.ndarray, intr: Intrinsics) -> np.ndarray:
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K,
                              intr.dist if intr.has_distortion else np.zeros(5))
    return uv.reshape(-1, 2)


def true_displacement(uv: np.ndarray, depth: np.ndarray, intr: Intrinsics, T_cur_ref: Pose) -> np.ndarray:
    """(N,2) true image displacement of reference pixels uv (distorted) with true depth (nearest
    pixel) under T_cur_ref (X_cur = R X_ref + t, metres)."""
    h, w = depth.shape
    Z = depth[np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1), np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)]
    X = undistorted_rays(np.rint(uv), intr) * Z[:, None]
    return project(X @ T_cur_ref.R.T + T_cur_ref.t, intr) - np.rint(uv)


def grid_points(depth: np.ndarray | None, shape: tuple[int, int], step: int) -> np.ndarray:
    """Grid pixels away from the border and, with depth, from depth edges and the background."""
    h, w = shape
    v, u = np.mgrid[MARGIN_PX:h - MARGIN_PX:step, MARGIN_PX:w - MARGIN_PX:step]
    uv = np.c_[u.ravel(), v.ravel()].astype(np.float64)
    if depth is None:
        return uv
    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    mx = cv2.dilate(d, np.ones((7, 7), np.uint8))
    mn = cv2.erode(np.where(d > 0, d, 1e9).astype(np.float32), np.ones((7, 7), np.uint8))
    ok = (d > 0) & (mx < 1.02 * mn)
    return uv[ok[uv[:, 1].astype(int), uv[:, 0].astype(int)]]


# -- measurements -----------------------------------------------------------------------------
def sift_errors(ref: np.ndarray, cur: np.ndarray, true_at) -> np.ndarray:
    fa, fb = extract_features(ref), extract_features(cur)
    m = match_features(fa, fb)
    a, b = fa.keypoints[m.idx_a], fb.keypoints[m.idx_b]
    e = (b - a) - true_at(a)
    return e[np.linalg.norm(e, axis=1) < SIFT_GROSS_PX]


def stats(e: np.ndarray) -> dict:
    if len(e) < 3:
        return {"median_px": math.nan, "shared_px": math.nan, "n": int(len(e))}
    return {"median_px": float(np.median(np.linalg.norm(e, axis=1))),
            "shared_px": float(np.linalg.norm(np.median(e, axis=0))), "n": int(len(e))}


def measure_pair(ref: np.ndarray, cur: np.ndarray, pts: np.ndarray, d_true: np.ndarray, true_at,
                 cues, with_patches: bool) -> dict:
    out, per = {}, {}
    t0 = time.perf_counter()
    out[Cue.SIFT.value] = stats(sift_errors(ref, cur, true_at))
    for cue in cues:
        if cue in PATCH_CUES and not with_patches:
            continue
        sel = slice(None, None, PATCH_EVERY) if cue in PATCH_CUES else slice(None)
        t1 = time.perf_counter()
        m = measure(cue, ref, cur, pts[sel])
        e = m.displacement - d_true[sel]
        out[cue.value] = {**stats(e[m.valid]), "valid": float(m.valid.mean()), "seconds": time.perf_counter() - t1}
        if cue in DENSE_CUES:
            per[cue] = np.where(m.valid[:, None], m.displacement, np.nan)
    for name, members in COMBOS.items():
        stack = np.stack([per[c] for c in members if c in per])
        if len(stack) == len(members):
            with np.errstate(all="ignore"):
                med = np.nanmedian(stack, axis=0)
            ok = np.isfinite(med).all(axis=1)
            out[name] = {**stats(med[ok] - d_true[ok]), "valid": float(ok.mean())}
    out["seconds"] = time.perf_counter() - t0
    return out


def final_stage_pair(ref: np.ndarray, cur: np.ndarray, intr: Intrinsics, pts: np.ndarray, depth: np.ndarray,
                     T_cur_ref: Pose) -> dict:
    """The final stage with the TRUE depth at the grid points (oracle depth): its rotation and
    translation error against T_cur_ref and the shared shift of its fitted displacement."""
    from acr.estimation.depth import ReferenceDepth
    from acr.estimation.final_stage import FinalStageConfig, run_final_stage
    from acr.estimation.geometry import rotation_error_deg

    h, w = depth.shape
    Z = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)].astype(np.float64)
    und = undistorted_rays(pts, intr)[:, :2] @ intr.K[:2, :2].T + intr.K[:2, 2]
    t0 = time.perf_counter()
    res = run_final_stage(ref, cur, intr, ReferenceDepth(und, Z), FinalStageConfig())
    secs = time.perf_counter() - t0
    X = undistorted_rays(pts, intr) * Z[:, None]
    d_true = project(X @ T_cur_ref.R.T + T_cur_ref.t, intr) - project(X, intr)
    d_fit = project(X @ res.T_cur_ref.R.T + res.T_cur_ref.t, intr) - project(X, intr)
    e = d_fit - d_true
    return {"rotation_err_deg": rotation_error_deg(res.T_cur_ref.R, T_cur_ref.R),
            "translation_err_mm": float(np.linalg.norm(res.T_cur_ref.t - T_cur_ref.t) * 1e3),
            "fit_shared_px": float(np.linalg.norm(np.median(e, axis=0))), "fit_mean_px": float(np.mean(np.linalg.norm(e, axis=1))),
            "true_px": float(np.mean(np.linalg.norm(d_true, axis=1))),
            "estimated_px": res.displacement_px, "sigma_px": res.displacement_sigma_px,
            "floor_px": res.floor_px, "verdict": res.verdict.value, "n_inliers": res.n_inliers,
            "seconds": secs}


# -- datasets -----------------------------------------------------------------------------------
def _render_cached(renderer: Renderer, key: str, T_world_cam: Pose, epoch: str, seed: int):
    CACHE.mkdir(parents=True, exist_ok=True)
    img_p, dep_p = CACHE / f"{key}.png", CACHE / f"{key}.depth.npy"
    if img_p.exists() and dep_p.exists():
        return cv2.imread(str(img_p), cv2.IMREAD_UNCHANGED), np.load(dep_p)
    r = renderer.render(T_world_cam, epoch, seed=seed, changed=False)
    cv2.imwrite(str(img_p), r.image)
    np.save(dep_p, r.depth)
    return r.image, r.depth


def small_offset(rng: np.random.Generator) -> Pose:
    """T_cur_ref of 0.05-0.3 deg and 1-5 mm about/along random directions."""
    def unit():
        v = rng.standard_normal(3)
        return v / np.linalg.norm(v)
    return Pose(rotvec_to_R(unit() * math.radians(rng.uniform(0.05, 0.3))), unit() * rng.uniform(1e-3, 5e-3))


def twin_pairs(split: str, width: int, n_offsets: int, scenes: int | None):
    """Yields (scene, case, ref image, cur image, intrinsics, grid pts, true depth, T_cur_ref, light_changed)."""
    height = int(round(width * 2 / 3))
    for name in shipped_scene_names(split)[:scenes]:
        path = shipped_scene(name)
        d = tomllib.loads(path.read_text())
        d["camera"]["width"], d["camera"]["height"] = width, height
        scene = parse_scene(copy.deepcopy(d), source=name, base_dir=path.parent)
        renderer = Renderer(scene)
        intr = scene.camera.intrinsics
        T_world_ref = scene.T_world_cam_at(scene.poses.reference)
        key = f"{name.replace('/', '_')}_{width}"
        ref, depth = _render_cached(renderer, f"{key}_ref", T_world_ref, "reference", 1)
        pts = grid_points(depth, depth.shape, GRID_TWIN_PX)
        rng = np.random.default_rng(17)
        cases = [("same light, at reference", Pose.identity(), "reference", False),
                 ("light changed, at reference", Pose.identity(), "inspection", True)]
        cases += [(f"light changed, offset {i}", small_offset(rng), "inspection", True) for i in range(n_offsets)]
        for j, (case, T_cur_ref, epoch, changed) in enumerate(cases):
            cur, _ = _render_cached(renderer, f"{key}_{j}", T_world_ref @ T_cur_ref.inverse(), epoch, 100 + j)
            yield name, case, ref, cur, intr, pts, depth, T_cur_ref, changed


def fgcd_pairs(split: str):
    for db in FGCD_SPLIT[split]:
        folder = fgcd_dir() / db
        if not folder.exists():
            progress(f"fgcd: {folder} absent, skipped")
            continue
        for obs in (1, 2):
            ref = cv2.imread(str(folder / f"{obs}-1.png"))
            for k in range(2, 8):
                cur = cv2.imread(str(folder / f"{obs}-{k}.png"))
                yield db, f"{obs}-1 vs {obs}-{k}", ref, cur


def _assumed_intrinsics(img: np.ndarray) -> Intrinsics:
    h, w = img.shape[:2]
    f = 1.2 * w                 # benchmarks/pose_accuracy.py ASSUMED_F_OVER_W
    return Intrinsics(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]), w, h)


# -- summary ------------------------------------------------------------------------------------
def summarise(rows: list[dict]) -> list[dict]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["kind"]), []).append(r)
    out = []
    for (dataset, kind), rs in groups.items():
        names = [k for k in rs[0]["cues"] if k != "seconds"]
        for nm in names:
            med = [r["cues"][nm]["median_px"] for r in rs if nm in r["cues"]]
            sh = [r["cues"][nm]["shared_px"] for r in rs if nm in r["cues"]]
            ok = [x for x in med if np.isfinite(x)]
            out.append({"dataset": dataset, "kind": kind, "measurement": nm, "n": len(ok),
                        "median_px": float(np.median(ok)) if ok else math.nan,
                        "shared_px": float(np.nanmedian(sh)) if ok else math.nan,
                        "shared_worst_px": float(np.nanmax(sh)) if ok else math.nan})
        fs = [r["final"] for r in rs if "final" in r]
        if fs:
            out.append({"dataset": dataset, "kind": kind, "measurement": "FINAL STAGE (oracle depth)", "n": len(fs),
                        "median_px": float(np.median([f["fit_mean_px"] for f in fs])),
                        "shared_px": float(np.median([f["fit_shared_px"] for f in fs])),
                        "shared_worst_px": float(np.max([f["fit_shared_px"] for f in fs])),
                        "rotation_median_deg": float(np.median([f["rotation_err_deg"] for f in fs])),
                        "rotation_worst_deg": float(np.max([f["rotation_err_deg"] for f in fs])),
                        "seconds_median": float(np.median([f["seconds"] for f in fs]))})
    return out


def table_md(summary: list[dict]) -> str:
    lines = ["| dataset | pairs | measurement | n | median error of one (px) | shared shift median (px) | shared worst (px) | rotation (deg) |",
             "|---|---|---|---|---|---|---|---|"]
    for s in summary:
        rot = f"{s['rotation_median_deg']:.4f} (worst {s['rotation_worst_deg']:.4f})" if "rotation_median_deg" in s else ""
        lines.append(f"| {s['dataset']} | {s['kind']} | {s['measurement']} | {s['n']} | {s['median_px']:.3f} | "
                     f"{s['shared_px']:.3f} | {s['shared_worst_px']:.3f} | {rot} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", choices=("tune", "validation"), default="tune")
    ap.add_argument("--datasets", default="twin,fgcd")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--offsets", type=int, default=2, help="offset pairs per scene (light changed)")
    ap.add_argument("--scenes", type=int, default=None, help="first N scenes of the split")
    ap.add_argument("--cues", default=",".join(c.value for c in DENSE_CUES + PATCH_CUES))
    ap.add_argument("--no-patches", action="store_true", help="skip the per-patch matchers (slow)")
    ap.add_argument("--final", action="store_true", help="also run the final stage (oracle depth)")
    args = ap.parse_args(argv)
    cues = [Cue(c) for c in args.cues.split(",") if c]
    sets = set(args.datasets.split(","))
    rows: list[dict] = []
    out = OUT / f"light_floor_{args.split}_{'_'.join(sorted(sets))}"
    out.mkdir(parents=True, exist_ok=True)
    if "twin" in sets:
        for name, case, ref, cur, intr, pts, depth, T, changed in twin_pairs(args.split, args.width, args.offsets, args.scenes):
            true_at = lambda uv, d=depth, i=intr, T=T: true_displacement(uv, d, i, T)  # noqa: E731
            d_true = true_at(pts)
            row = {"dataset": f"twin {args.split} {args.width}px", "kind": "light changed" if changed else "same light",
                   "scene": name, "case": case, "cues": measure_pair(ref, cur, pts, d_true, true_at, cues, not args.no_patches)}
            if args.final:
                row["final"] = final_stage_pair(ref, cur, intr, pts, depth, T)
            rows.append(row)
            progress(f"{name} {case}: " + ", ".join(f"{k} {v['median_px']:.2f}/{v['shared_px']:.2f}"
                                                     for k, v in row["cues"].items() if k != "seconds")
                     + (f"; final rot {row['final']['rotation_err_deg']:.4f} deg shared {row['final']['fit_shared_px']:.3f}"
                        if "final" in row else ""))
    if "fgcd" in sets:
        for db, case, ref, cur in fgcd_pairs(args.split):
            pts = grid_points(None, ref.shape[:2], GRID_FGCD_PX)
            zero = lambda uv: np.zeros((len(uv), 2))  # noqa: E731
            row = {"dataset": f"fgcd {args.split}", "kind": "same pose, two lightings", "scene": db, "case": case,
                   "cues": measure_pair(ref, cur, pts, np.zeros((len(pts), 2)), zero, cues, not args.no_patches)}
            if args.final:
                intr = _assumed_intrinsics(ref)
                # true depth unknown: a fronto-parallel wall at 1 m (scale-free for the rotation)
                row["final"] = final_stage_pair(ref, cur, intr, pts, np.ones(ref.shape[:2], np.float32), Pose.identity())
            rows.append(row)
            progress(f"{db} {case}: " + ", ".join(f"{k} {v['median_px']:.2f}/{v['shared_px']:.2f}"
                                                  for k, v in row["cues"].items() if k != "seconds")
                     + (f"; final rot {row['final']['rotation_err_deg']:.4f} deg shared {row['final']['fit_shared_px']:.3f}"
                        if "final" in row else ""))
    summary = summarise(rows)
    md = table_md(summary)
    (out / "table.md").write_text(md)
    (out / "results.json").write_text(json.dumps({"rows": rows, "summary": summary}, default=float, indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
