"""Relative-pose accuracy under lighting change: i2PE vs 5-point vs De-H (paper Table 2 / Fig. 6).

Datasets:
- "fgcd": real same-pose pairs of the FGCD dataset (Feng et al., "Fine-Grained Change Detection
  of Misaligned Scenes with Varied Illuminations", ICCV 2015; $ACR_FGCD_DIR, see docs/DATA.md):
  reference 1-1, current 1-k (k = 2..7, other lights) warped by a known camera rotation
  H = K R K^-1 with an ASSUMED K (f = 1.2 x width, principal point at the centre: the
  images are crops, their intrinsics are not published). "no light diff": 1-k against itself
  warped. True translation is zero, so only rotation is measured there.
- "twin": the digital twin's building_a (twin/ renderer: point light of the paper's
  o'clock sweep, shadows, specular, vignetting, blur), planes from its exact labels.
- "render": the building of tests/planar_scene.py (4 planes with relief, exact geometry) under
  a reference light and 12 other light directions x motion sizes ("distance" of the current
  camera from the reference pose); "near": the near-convergence regime (< 2 mm, < 0.05 deg).
Failures: error > 1 deg or no answer (a typed refusal counts as a failure).

Usage: .venv/bin/python benchmarks/pose_accuracy.py [--quick] [--name NAME]
Writes benchmarks/results/NAME/{table.md, results.json, heat_<method>.png} and prints the table.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))      # the planar renderer lives with the tests

from estimation.camera_model import Intrinsics  # noqa: E402
from estimation.errors import EstimationError  # noqa: E402
from estimation.features import extract_features  # noqa: E402
from estimation.geometry import direction_error_deg, rotation_error_deg, rotvec_to_R  # noqa: E402
from estimation.i2pe import estimate_pose  # noqa: E402
from estimation.types import View  # noqa: E402
from planar_scene import building, default_intrinsics, light_from, render  # noqa: E402

FGCD = Path(os.environ.get("ACR_FGCD_DIR") or REPO.parent / "shared" / "data" / "fgcd-dev")   # docs/DATA.md
METHODS = ("i2pe", "5pt", "deh")
FAIL_DEG = 1.0
ASSUMED_F_OVER_W = 1.2


def progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    w = rng.normal(0, 1, 3)
    return rotvec_to_R(w / np.linalg.norm(w) * np.radians(rng.uniform(0.2, 1.0) * max_deg))


def run_methods(ref: View, cur: View, intr: Intrinsics, R: np.ndarray, t: np.ndarray | None, methods) -> dict:
    out = {}
    for m in methods:
        t0 = time.perf_counter()
        try:
            p = estimate_pose(ref, cur, intr, method=m)
            rot = rotation_error_deg(p.R_cur_ref, R)
            tdir = direction_error_deg(p.t_cur_ref, t) if t is not None and np.any(t) else float("nan")
            out[m] = {"rot": rot, "tdir": tdir, "ok": True, "pure": bool(p.pure_rotation)}
        except EstimationError as exc:
            out[m] = {"rot": float("nan"), "tdir": float("nan"), "ok": False, "error": str(exc)}
        out[m]["seconds"] = time.perf_counter() - t0
    return out


def fgcd_cases(quick: bool, rng: np.random.Generator, methods) -> list[dict]:
    rows = []
    dbs = sorted(FGCD.glob("Db-*"))[:3 if quick else None]
    ks = (3, 6) if quick else (2, 3, 4, 5, 6, 7)
    for db in dbs:
        ref_img = cv2.imread(str(db / "1-1.png"))
        h, w = ref_img.shape[:2]
        f = ASSUMED_F_OVER_W * w
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        intr = Intrinsics(K, w, h)
        ref = View(ref_img, extract_features(ref_img, intr))
        for k in ks:
            img = cv2.imread(str(db / f"1-{k}.png"))
            # the no-light-difference control once per group (its result hardly depends on k)
            for light_diff in ((True, False) if k == ks[0] else (True,)):
                R = random_rotation(rng, 2.0)
                H = K @ R @ np.linalg.inv(K)
                src = img if light_diff else ref_img
                cur_img = cv2.warpPerspective(src, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                try:
                    cur = View(cur_img, extract_features(cur_img, intr))
                except EstimationError as exc:
                    res = {m: {"rot": float("nan"), "tdir": float("nan"), "ok": False, "error": str(exc)} for m in methods}
                else:
                    r_ref = ref if light_diff else View(ref_img, ref.features)
                    res = run_methods(r_ref, cur, intr, R, None, methods)
                rows.append({"dataset": "fgcd", "case": f"{db.name} 1-1 vs 1-{k}" if light_diff else f"{db.name} 1-1 warped",
                             "light_diff": light_diff, "light": k, "motion_deg": float(np.degrees(np.linalg.norm(cv2.Rodrigues(R)[0]))),
                             "results": res})
                progress(f"fgcd {db.name} k={k} light_diff={light_diff}: " +
                         ", ".join(f"{m} {v['rot']:.3f}" for m, v in res.items()))
    return rows


def render_cases(quick: bool, rng: np.random.Generator, methods) -> list[dict]:
    intr = default_intrinsics(640, 427) if quick else default_intrinsics(1280, 853)
    scene = building(0)
    light_ref = light_from(0, 60)
    ref_img, ref_lab = render(scene, intr, np.eye(3), np.zeros(3), light_ref, seed=1)
    ref = View(ref_img, extract_features(ref_img, intr), planes=ref_lab)
    azimuths = (150,) if quick else (0, 60, 120, 180, 240, 300)
    # motion "distance": (translation m, rotation deg); "near" = near convergence
    motions = [("near", 0.0015, 0.04), ("30mm", 0.03, 0.5), ("100mm", 0.1, 2.0)]
    if quick:
        motions = [motions[0], motions[2]]
    rows = []
    for name, tm, rd in motions:
        for az in azimuths + (None,):
            R = random_rotation(rng, rd) if rd else np.eye(3)
            t = rng.normal(0, 1, 3)
            t = t / np.linalg.norm(t) * tm * rng.uniform(0.5, 1.0)
            if az is None:       # no lighting difference: same light, same exposure
                img, lab = render(scene, intr, R, t, light_ref, seed=7)
            else:
                img, lab = render(scene, intr, R, t, light_from(az, 35), gain=rng.uniform(0.7, 1.2),
                                  gamma=rng.uniform(0.8, 1.25), seed=7)
            cur = View(img, extract_features(img, intr), planes=lab)
            res = run_methods(ref, cur, intr, R, t, methods)
            rows.append({"dataset": "render", "case": f"{name} az={az}", "light_diff": az is not None, "light": az,
                         "motion": name, "results": res})
            progress(f"render {name} az={az}: " + ", ".join(f"{m} {v['rot']:.3f}/{v['tdir']:.2f}" for m, v in res.items()))
    return rows


def twin_cases(quick: bool, rng: np.random.Generator, methods) -> list[dict]:
    """The twin's heritage-like building (twin/, building_a) under the paper's light sweep."""
    from twin.render import Renderer
    from twin.scene import load_scene, shipped_scene
    from estimation.geometry import Pose
    from estimation.types import PlaneSegmentation

    scene = load_scene(shipped_scene("building_a"))
    rend = Renderer(scene)
    intr = scene.camera.intrinsics
    n_planes = len(scene.planes)
    base = scene.lighting("reference")
    T_world_ref = scene.T_world_cam_at(scene.poses.reference)

    def view(T_world_cam, light, seed):
        r = rend.render(T_world_cam, light, seed=seed)
        lab = np.where(r.labels <= n_planes, r.labels, 0).astype(np.int16)
        return View(r.image, extract_features(r.image, intr), planes=PlaneSegmentation(lab, 1.0, "ground-truth"))

    ref = view(T_world_ref, base, 1)
    directions = (3, 9) if quick else (1, 3, 5, 7, 9, 11)
    motions = [("near", 0.0015, 0.04), ("100mm", 0.1, 2.0)] if quick else \
        [("near", 0.0015, 0.04), ("30mm", 0.03, 0.5), ("100mm", 0.1, 2.0)]
    rows = []
    for name, tm, rd in motions:
        for dr in directions + (None,):
            R = random_rotation(rng, rd)
            t = rng.normal(0, 1, 3)
            t = t / np.linalg.norm(t) * tm * rng.uniform(0.5, 1.0)
            T_world_cur = T_world_ref @ Pose(R, t).inverse()          # T_cur_ref = (R, t)
            light = base if dr is None else base.with_(direction=dr, distance_m=6.0)
            cur = view(T_world_cur, light, 7)
            res = run_methods(ref, cur, intr, R, t, methods)
            rows.append({"dataset": "twin", "case": f"{name} dir={dr}", "light_diff": dr is not None, "light": dr,
                         "motion": name, "results": res})
            progress(f"twin {name} dir={dr}: " + ", ".join(f"{m} {v['rot']:.3f}/{v['tdir']:.2f}" for m, v in res.items()))
    return rows


def summarise(rows: list[dict], methods) -> list[dict]:
    groups = {}
    for r in rows:
        key = (r["dataset"] + (" near" if r.get("motion") == "near" else ""), r["light_diff"])
        groups.setdefault(key, []).append(r)
    out = []
    for (ds, ld), rs in sorted(groups.items()):
        for m in methods:
            rot = np.array([r["results"][m]["rot"] for r in rs])
            tdir = np.array([r["results"][m]["tdir"] for r in rs])
            fail = np.array([not r["results"][m]["ok"] or not rot_ok for r, rot_ok in zip(rs, rot <= FAIL_DEG)])
            ok_rot = rot[np.isfinite(rot)]
            ok_t = tdir[np.isfinite(tdir)]
            secs = np.array([r["results"][m]["seconds"] for r in rs])
            out.append({"dataset": ds, "light_diff": ld, "method": m, "n": len(rs),
                        # median over all cases, failures counted as +inf (a refusal is no answer)
                        "median_rot_deg": float(np.median(np.where(np.isfinite(rot), rot, np.inf))),
                        "median_rot_answered": float(np.median(ok_rot)) if ok_rot.size else float("nan"),
                        "median_tdir_deg": float(np.median(ok_t)) if ok_t.size else float("nan"),
                        "failures": float(fail.mean()), "median_seconds": float(np.median(secs))})
    return out


def table_md(summary: list[dict]) -> str:
    lines = ["| dataset | light diff | method | n | median rot err (deg) | median rot, answered | median t-dir err (deg) | failures (>1 deg or none) | median s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['dataset']} | {'yes' if s['light_diff'] else 'no'} | {s['method']} | {s['n']} | "
                     f"{s['median_rot_deg']:.4f} | {s['median_rot_answered']:.4f} | {s['median_tdir_deg']:.3f} | "
                     f"{100 * s['failures']:.1f}% | {s['median_seconds']:.2f} |")
    return "\n".join(lines)


def heat_map(rows: list[dict], method: str, path: Path, dataset: str = "render") -> None:
    """Rotation error over light direction (columns) x motion distance (rows), log colour scale."""
    rs = [r for r in rows if r["dataset"] == dataset]
    motions = list(dict.fromkeys(r["motion"] for r in rs))
    lights = list(dict.fromkeys(r["light"] for r in rs))
    cell, top, left = 70, 40, 90
    img = np.full((top + cell * len(motions) + 60, left + cell * len(lights), 3), 255, np.uint8)
    lo, hi = np.log10(0.001), np.log10(10.0)
    for i, mo in enumerate(motions):
        cv2.putText(img, mo, (5, top + i * cell + cell // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        for j, li in enumerate(lights):
            r = next(x for x in rs if x["motion"] == mo and x["light"] == li)
            e = r["results"][method]["rot"]
            v = 255 if not np.isfinite(e) else int(np.clip((np.log10(max(e, 1e-3)) - lo) / (hi - lo) * 255, 0, 255))
            colour = cv2.applyColorMap(np.array([[v]], np.uint8), cv2.COLORMAP_JET)[0, 0].tolist()
            x0, y0 = left + j * cell, top + i * cell
            cv2.rectangle(img, (x0, y0), (x0 + cell - 2, y0 + cell - 2), colour, -1)
            cv2.putText(img, "fail" if not np.isfinite(e) else f"{e:.3f}", (x0 + 4, y0 + cell // 2),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for j, li in enumerate(lights):
        cv2.putText(img, "same" if li is None else (f"az{li}" if dataset == "render" else f"{li}h"), (left + j * cell + 4, top - 10),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"{method}: rotation error (deg), light direction x motion; colour log10 0.001..10",
                (5, img.shape[0] - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small subset (< 1 min)")
    ap.add_argument("--name", default=None, help="results sub-directory (default quick/full)")
    ap.add_argument("--datasets", default="fgcd,render", help="comma list of fgcd, render, twin")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(2026)
    t0 = time.perf_counter()
    rows = []
    sets = args.datasets.split(",")
    if "fgcd" in sets and FGCD.is_dir():
        rows += fgcd_cases(args.quick, rng, METHODS)
    if "render" in sets:
        rows += render_cases(args.quick, rng, METHODS)
    if "twin" in sets:
        rows += twin_cases(args.quick, rng, METHODS)
    summary = summarise(rows, METHODS)
    out = REPO / "benchmarks" / "results" / (args.name or ("pose_accuracy_quick" if args.quick else "pose_accuracy"))
    out.mkdir(parents=True, exist_ok=True)
    md = table_md(summary)
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=1, default=float))
    for ds in ("render", "twin"):
        if any(r["dataset"] == ds for r in rows):
            for m in METHODS:
                heat_map(rows, m, out / f"heat_{ds}_{m}.png", ds)
    print(md)
    print(f"\n{len(rows)} pairs in {time.perf_counter() - t0:.0f} s; results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
