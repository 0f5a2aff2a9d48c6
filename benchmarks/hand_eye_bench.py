"""Hand-eye from few, noisy pairs: our robust least squares vs cv2.calibrateHandEye (synthetic).

True X = T_ee_cam drawn per trial: rotation 2-10 deg about a random axis, offset 50-150 mm.
Two kinds of pair sets:

- ``loop``: what one inspection hands over: the reference's aux translation (40 mm along ee x,
  seen as a direction) and k steps shrinking as the loop converges (step j: 40 mm x 0.25^j and
  3 deg x 0.25^j about random axes).
- ``planned``: a commissioning run: the aux translation and k steps of 30 mm / 4 deg about
  random axes.

The camera side gets the estimator's nominal noise (estimation/hand_eye.py: 0.3 deg on the
translation direction, 0.01 deg on rotations, 0.3 mm on metric translations) times ``--noise``.
Methods: ``lsq`` (ours, all pairs), ``lsq-noaux`` (ours without the translation pair), and
cv2.calibrateHandEye with each of its methods on the steps (it needs >= 2 and cannot use a pure
translation). Figures: rotation and translation error of X, and the miss of the next hand
motion (a camera motion of 10 mm / 0.5 deg mapped with the estimate, the error it leaves, mm).

    .venv/bin/python benchmarks/hand_eye_bench.py --quick       # 40 trials per cell, ~10 s
    .venv/bin/python benchmarks/hand_eye_bench.py               # 100 trials per cell, ~5 min

Writes benchmarks/results/hand_eye/{table.md,results.json,rotation_error.png}.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acr.estimation.errors import EstimationError  # noqa: E402
from acr.estimation.geometry import Pose, R_to_rotvec, rotvec_to_R  # noqa: E402
from acr.estimation.hand_eye import (  # noqa: E402
    ROTATION_SIGMA_RAD, TRANSLATION_DIR_SIGMA_RAD, TRANSLATION_SIGMA_M, MotionPair, TranslationPair,
    calibrate_opencv, estimate_hand_eye,
)

OUT = REPO / "benchmarks" / "results" / "hand_eye"
CV2_METHODS = {"cv2-tsai": cv2.CALIB_HAND_EYE_TSAI, "cv2-park": cv2.CALIB_HAND_EYE_PARK,
               "cv2-horaud": cv2.CALIB_HAND_EYE_HORAUD, "cv2-andreff": cv2.CALIB_HAND_EYE_ANDREFF,
               "cv2-daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
METHODS = ("lsq", "lsq-noaux", *CV2_METHODS)


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def true_x(rng) -> Pose:
    return Pose(rotvec_to_R(_unit(rng) * math.radians(rng.uniform(2.0, 10.0))), _unit(rng) * rng.uniform(0.05, 0.15))


def pairs(X: Pose, rng, kind: str, k: int, noise: float) -> tuple[list[TranslationPair], list[MotionPair]]:
    t_aux = np.array([0.04, 0.0, 0.0])
    d = rotvec_to_R(rng.normal(0, noise * TRANSLATION_DIR_SIGMA_RAD / math.sqrt(2), 3)) @ (X.R.T @ t_aux)
    motions = []
    for j in range(k):
        f = 0.25 ** j if kind == "loop" else 1.0
        step_m, step_deg = (0.04 * f, 3.0 * f) if kind == "loop" else (0.03, 4.0)
        B = Pose(rotvec_to_R(_unit(rng) * math.radians(step_deg)), _unit(rng) * step_m)
        A = X.inverse() @ B @ X
        A_obs = Pose(rotvec_to_R(rng.normal(0, noise * ROTATION_SIGMA_RAD / math.sqrt(3), 3)) @ A.R,
                     A.t + rng.normal(0, noise * TRANSLATION_SIGMA_M / math.sqrt(3), 3))
        motions.append(MotionPair(B, A_obs))
    return [TranslationPair(t_aux, d)], motions


def next_step_miss_m(X_est: Pose, X: Pose, rng) -> float:
    """Camera position error left by one hand motion mapped with X_est instead of X, for a
    camera motion of 10 mm / 0.5 deg."""
    A = Pose(rotvec_to_R(_unit(rng) * math.radians(0.5)), _unit(rng) * 0.01)
    B = X_est @ A @ X_est.inverse()
    A_done = X.inverse() @ B @ X
    return float(np.linalg.norm((A_done.inverse() @ A).t))


def run(trials: int, noise: float, seed: int = 0) -> list[dict]:
    rows = []
    for kind in ("loop", "planned"):
        for k in (1, 2, 3, 5):
            rng = np.random.default_rng([seed, k, kind == "loop"])
            per = {m: {"rot_deg": [], "t_mm": [], "miss_mm": [], "failed": 0, "seconds": 0.0} for m in METHODS}
            for _ in range(trials):
                X = true_x(rng)
                tr, mo = pairs(X, rng, kind, k, noise)
                probe_seed = int(rng.integers(1 << 31))
                for m in METHODS:
                    t0 = time.perf_counter()
                    try:
                        if m == "lsq":
                            X_est = estimate_hand_eye(tr, mo).X
                        elif m == "lsq-noaux":
                            X_est = estimate_hand_eye([], mo).X
                        else:
                            X_est = calibrate_opencv(mo, CV2_METHODS[m])
                    except (EstimationError, cv2.error):
                        per[m]["failed"] += 1
                        continue
                    finally:
                        per[m]["seconds"] += time.perf_counter() - t0
                    per[m]["rot_deg"].append(math.degrees(float(np.linalg.norm(R_to_rotvec(X_est.R @ X.R.T)))))
                    per[m]["t_mm"].append(float(np.linalg.norm(X_est.t - X.t)) * 1e3)
                    per[m]["miss_mm"].append(next_step_miss_m(X_est, X, np.random.default_rng(probe_seed)) * 1e3)
            for m, v in per.items():
                ok = len(v["rot_deg"])
                q = lambda a, p: float(np.percentile(a, p)) if a else float("nan")
                rows.append({"kind": kind, "steps": k, "method": m, "trials": trials, "failed": v["failed"],
                             "rot_median_deg": q(v["rot_deg"], 50), "rot_p90_deg": q(v["rot_deg"], 90),
                             "t_median_mm": q(v["t_mm"], 50), "miss_median_mm": q(v["miss_mm"], 50),
                             "miss_p90_mm": q(v["miss_mm"], 90),
                             "ms_per_call": 1e3 * v["seconds"] / max(ok + v["failed"], 1)})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| pairs | steps | method | trials | failed | rotation err median / p90 (deg) | t err median (mm) | "
             "next-step miss median / p90 (mm) | ms per call |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['kind']} | {r['steps']} | {r['method']} | {r['trials']} | {r['failed']} | "
                     f"{r['rot_median_deg']:.3f} / {r['rot_p90_deg']:.3f} | {r['t_median_mm']:.1f} | "
                     f"{r['miss_median_mm']:.3f} / {r['miss_p90_mm']:.3f} | {r['ms_per_call']:.2f} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    """Median rotation error (log deg) vs number of steps, one polyline per method (cv2)."""
    W, H, m = 900, 520, 70
    img = np.full((H, W, 3), 255, np.uint8)
    lo, hi = -2.0, 1.5
    steps = sorted({r["steps"] for r in rows})
    X = lambda s: int(m + (W - 2 * m) * steps.index(s) / max(len(steps) - 1, 1))
    Y = lambda e: int(H - m - (H - 2 * m) * (np.clip(math.log10(max(e, 1e-3)), lo, hi) - lo) / (hi - lo))
    cv2.rectangle(img, (m, m), (W - m, H - m), (0, 0, 0), 1)
    for p in range(int(lo), int(hi) + 1):
        cv2.line(img, (m, Y(10.0 ** p)), (W - m, Y(10.0 ** p)), (220, 220, 220), 1)
        cv2.putText(img, f"1e{p} deg", (2, Y(10.0 ** p) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for s in steps:
        cv2.putText(img, str(s), (X(s) - 4, H - m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    palette = [(200, 90, 20), (230, 170, 60), (40, 40, 220), (40, 160, 40), (160, 40, 160), (0, 140, 200), (90, 90, 90)]
    for i, meth in enumerate(METHODS):
        for kind, thick in (("loop", 2), ("planned", 1)):
            rs = [r for r in rows if r["method"] == meth and r["kind"] == kind and math.isfinite(r["rot_median_deg"])]
            pts = np.array([[X(r["steps"]), Y(r["rot_median_deg"])] for r in rs], np.int32)
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, palette[i], thick, cv2.LINE_AA)
        cv2.putText(img, meth, (W - m - 130, m + 18 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, palette[i], 1)
    cv2.putText(img, "median rotation error of X vs steps (thick: loop pairs, thin: planned)", (m, m - 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="40 trials per cell")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--noise", type=float, default=1.0, help="times the estimator's nominal pair noise")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    trials = 40 if args.quick else args.trials
    t0 = time.perf_counter()
    rows = run(trials, args.noise)
    md = table(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    (args.out / "table.md").write_text(f"Hand-eye from few pairs, noise x{args.noise}, {trials} trials per row, "
                                       f"{time.perf_counter() - t0:.0f} s wall\n\n{md}\n")
    plot(rows, args.out / "rotation_error.png")
    print(md)


if __name__ == "__main__":
    main()
