"""Absolute-scale solver figures: O(N) arrow solver time, dense SVD oracle time, and scale
accuracy with pixel noise and outliers on synthetic data (points 3-5 m away, 1920x1280, f=1600 px).

    .venv/bin/python benchmarks/scale_bench.py [--quick]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from acr.estimation.geometry import rotvec_to_R
from acr.estimation.scale import iteration_scale, scale_from_reference_depth, solve_depth_scale

K = np.array([[1600.0, 0, 960], [0, 1600.0, 640], [0, 0, 1]])


def synth(n, rng, S=0.06, noise_px=0.5, outliers=0.2):
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.3, 1.3, n), rng.uniform(3, 5, n)])
    R = rotvec_to_R(rng.normal(0, 0.02, 3))
    t = rng.normal(0, 1, 3)
    t /= np.linalg.norm(t)
    Xb = X @ R.T + t * S
    pa = (X @ K.T)[:, :2] / (X @ K.T)[:, 2:] + rng.normal(0, noise_px, (n, 2))
    pb = (Xb @ K.T)[:, :2] / (Xb @ K.T)[:, 2:] + rng.normal(0, noise_px, (n, 2))
    bad = rng.random(n) < outliers
    pb[bad] = rng.uniform([0, 0], [1920, 1280], (int(bad.sum()), 2))
    return pa, pb, R, t, X[:, 2]


def best_time(fn, repeats):
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def twin_depth_routes(scene_path: str) -> None:
    """Reference depth on the twin by both routes against the renderer's exact depth: 'ref-aux'
    (the reference's own aux pair, same light) and 'init' (the paper's I0/I_init pair under the
    inspection light, then Eq. 14 through the (ref, I0) estimate)."""
    from acr.daemon.inspection import InspectionConfig, _init_depth, _ref_view, capture_reference
    from acr.daemon.observer import InspectionObserver
    from acr.twin.twin_rig import TwinRig
    from acr.estimation.acr_policy import I2ACRPolicy
    from acr.estimation.geometry import Pose

    print(f"\nReference depth routes on the twin ({scene_path}), error vs exact rendered depth")
    print("| route | light at I0 | points | median rel. error | median abs rel. error |")
    print("|---|---|---|---|---|")
    cfg = InspectionConfig(reference_planes=False, afd_every_iteration=False)
    for epoch in ("reference", "inspection"):
        rig = TwinRig(scene_path, seed=0)
        ref = capture_reference(rig, "bench", cfg, InspectionObserver())
        T_w_ref = Pose.from_dict(ref.meta["true_T_world_cam"])
        exact = rig.renderer.render(T_w_ref, "reference", 0).depth
        kp = lambda idx: ref.features.keypoints[idx]

        def err(idx, D):
            p = np.round(kp(idx)).astype(int)
            p[:, 0] = np.clip(p[:, 0], 0, exact.shape[1] - 1)
            p[:, 1] = np.clip(p[:, 1], 0, exact.shape[0] - 1)
            rel = D / exact[p[:, 1], p[:, 0]] - 1
            return len(D), float(np.median(rel)), float(np.median(np.abs(rel)))

        if epoch == "reference":
            n, med, mad = err(ref.depth.idx, ref.depth.depth)
            print(f"| ref-aux | (reference light) | {n} | {100 * med:.2f}% | {100 * mad:.2f}% |")
        rig.set_epoch(epoch)
        rig.go_to_start_pose()
        depth, *_ = _init_depth(rig, ref, _ref_view(ref), I2ACRPolicy(), "i2pe", cfg, InspectionObserver())
        n, med, mad = err(depth.idx, depth.depth)
        print(f"| init (Eq. 14) | {epoch} | {n} | {100 * med:.2f}% | {100 * mad:.2f}% |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--twin", metavar="SCENE", default=None,
                    help="also compare the reference-depth routes on this twin scene")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print("| N | arrow (ms) | dense SVD oracle (ms) |")
    print("|---|---|---|")
    for n in (100, 500, 1000, 2000, 10000):
        pa, pb, R, t, _ = synth(n, rng)
        ta = best_time(lambda: solve_depth_scale(pa, pb, K, R, t), 5)
        td = "-"
        if n <= (1000 if args.quick else 2000):
            td = f"{1e3 * best_time(lambda: solve_depth_scale(pa, pb, K, R, t, method='dense'), 1):.0f}"
        print(f"| {n} | {1e3 * ta:.2f} | {td} |")
    print()
    print("Scale error, 0.5 px noise, 20% outliers, S = 60 mm, N = 2000 (trials: 20)")
    print("| route | median rel. error | max rel. error |")
    print("|---|---|---|")
    for label, fn in (
        ("Eq. 15 robust, paper system", lambda pa, pb, R, t, D: iteration_scale(solve_depth_scale(pa, pb, K, R, t), D).S),
        ("fixed reference depth", lambda pa, pb, R, t, D: scale_from_reference_depth(pa, pb, K, R, t, D).S),
    ):
        errs = []
        trial_rng = np.random.default_rng(1)
        for _ in range(20):
            pa, pb, R, t, D = synth(2000, trial_rng)
            errs.append(abs(fn(pa, pb, R, t, D) / 0.06 - 1))
        print(f"| {label} | {100 * np.median(errs):.3f}% | {100 * np.max(errs):.3f}% |")
    if args.twin:
        twin_depth_routes(args.twin)


if __name__ == "__main__":
    main()
