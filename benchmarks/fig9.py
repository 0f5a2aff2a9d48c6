"""The paper's Fig. 9 ("Why not use the 5-point solver"): 1000 points on one plane seen by a
Canon 5D Mark III-like camera (5760x3840, f = 5600 px) before and after a rigid motion; a
fraction mu of the current points gets uniform noise U(-r, r) px per coordinate; rotation error
of 5-point (OpenCV RANSAC, as the baseline) vs homography decomposition (De-H: MAGSAC++
homography, decomposition, the selection rule of estimation/homography_pose.py).

    .venv/bin/python benchmarks/fig9.py [--quick] [--trials N]

Writes benchmarks/results/fig9/{table.md,fig9.png}.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acr.estimation.errors import EstimationError  # noqa: E402
from acr.estimation.geometry import rotation_error_deg, rotvec_to_R  # noqa: E402
from acr.estimation.homography_pose import decompose_homography, fit_homography, select_hypothesis  # noqa: E402

OUT = REPO / "benchmarks" / "results" / "fig9"
W, H, F = 5760, 3840, 5600.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
N_POINTS = 1000
FAIL_DEG = 180.0      # a failed estimate counts as this error (median-robust)


def scene(rng: np.random.Generator):
    """Plane ~4 m away, tilted up to 20 deg; camera motion: ~2 deg rotation, 100 mm translation."""
    n = rotvec_to_R(rng.normal(0, math.radians(12), 3)) @ np.array([0.0, 0.0, -1.0])
    c = np.array([0.0, 0.0, 4.0])
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = rng.uniform(-1.4, 1.4, (N_POINTS, 2)) * [1.0, 0.67]
    X = c + uv[:, :1] * e1 + uv[:, 1:] * e2
    R = rotvec_to_R(rng.normal(0, math.radians(1.2), 3))
    t = rng.normal(0, 1, 3)
    t *= 0.1 / np.linalg.norm(t)
    proj = lambda P: (P @ K.T)[:, :2] / (P @ K.T)[:, 2:]
    return proj(X), proj(X @ R.T + t), R


def five_point_R(pr, pc):
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(pr, pc, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    if E is None or E.shape != (3, 3):
        return None
    res = cv2.recoverPose(E, pr, pc, K, distanceThresh=1e6, mask=mask.copy())
    return res[1] if int(res[0]) >= 5 else None


def deh_R(pr, pc):
    try:
        fit = fit_homography(pr, pc, 2.0 * W / 1920)
        hyps = decompose_homography(fit.H_cur_ref, K, pr[fit.inliers], pc[fit.inliers])
    except EstimationError:
        return None
    sel = select_hypothesis(hyps)
    if sel.index is not None:
        return hyps[sel.index].R_cur_ref
    vis = [h for h in hyps if h.visible] or hyps
    return max(vis, key=lambda h: (round(h.score, 6), abs(h.normal_ref[2]))).R_cur_ref


def sweep(mus, rs, trials):
    res = {}
    for mu in mus:
        for r in rs:
            e5, ed = [], []
            rng = np.random.default_rng(int(mu * 1000) * 100 + int(r))
            for _ in range(trials):
                pr, pc, R = scene(rng)
                noisy = rng.random(N_POINTS) < mu
                pc = pc.copy()
                pc[noisy] += rng.uniform(-r, r, (int(noisy.sum()), 2))
                for est, acc in ((five_point_R(pr, pc), e5), (deh_R(pr, pc), ed)):
                    acc.append(FAIL_DEG if est is None else rotation_error_deg(est, R))
            res[(mu, r)] = (float(np.median(e5)), float(np.median(ed)))
            print(f"mu={mu:.2f} r={r:4.0f}: 5-pt {res[(mu, r)][0]:.4f} deg, De-H {res[(mu, r)][1]:.4f} deg", flush=True)
    return res


def plot(res, mus, rs, path: Path) -> None:
    cols = 3
    rows = math.ceil(len(mus) / cols)
    w, h, m = 360, 260, 40
    img = np.full((rows * h, cols * w, 3), 255, np.uint8)
    lo, hi = -3.0, 1.0       # log10 degrees
    for k, mu in enumerate(mus):
        ox, oy = (k % cols) * w, (k // cols) * h
        X = lambda r: int(ox + m + (w - 2 * m) * r / max(rs))
        Y = lambda e: int(oy + h - m - (h - 2 * m) * (np.clip(math.log10(max(e, 1e-4)), lo, hi) - lo) / (hi - lo))
        cv2.rectangle(img, (ox + m, oy + m), (ox + w - m, oy + h - m), (0, 0, 0), 1)
        for p in range(int(lo), int(hi) + 1):
            cv2.putText(img, f"1e{p}", (ox + 2, Y(10.0 ** p) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        for j, color in ((0, (40, 40, 220)), (1, (200, 90, 20))):
            pts = np.array([[X(r), Y(res[(mu, r)][j])] for r in rs], np.int32)
            cv2.polylines(img, [pts], False, color, 2, cv2.LINE_AA)
        cv2.putText(img, f"mu = {mu:.0%}  (x: r 0..{max(rs)} px)", (ox + m, oy + m - 10),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "rotation error (deg, log): red 5-pt, blue De-H", (5, rows * h - 8),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    mus = (0.01, 0.1, 0.3, 0.5, 0.8, 0.9)
    rs = tuple(range(0, 51, 10)) if args.quick else tuple(range(0, 51, 2))
    trials = 3 if args.quick else args.trials
    res = sweep(mus, rs, trials)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["| mu | r (px) | 5-pt rot. err (deg) | De-H rot. err (deg) |", "|---|---|---|---|"]
    lines += [f"| {mu:.0%} | {r} | {a:.4f} | {b:.4f} |" for (mu, r), (a, b) in res.items()]
    md = f"Fig. 9 sweep: median over {trials} trials, {N_POINTS} plane points, {W}x{H}, f={F:.0f} px\n\n" + \
        "\n".join(lines) + "\n"
    (args.out / "table.md").write_text(md)
    plot(res, mus, rs, args.out / "fig9.png")
    print(md)


if __name__ == "__main__":
    main()
