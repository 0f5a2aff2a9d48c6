"""Lens calibration from rendered ChArUco views of the twin, against the twin's true K.

Renders the board scene (twin/scenes/charuco_board.toml) from ``--views`` poses
(twin/calibration_views.py: camera 0.30-0.45 m from the board, tilted 20-45 deg towards evenly
spread azimuths, rolled up to 25 deg, looking near the board's centre), writes the images, calibrates them with estimation/intrinsics_calibration.py (what
`acr camera calibrate` runs) and compares fx, fy, cx, cy and the distortion with the scene's
camera. Two pose sets: ``--seed`` (the set the view sampling was tuned on) and ``--seed + 1000``
(validation, never tuned on); both are reported.

    .venv/bin/python benchmarks/charuco_calibration.py [--views 12] [--out DIR] [--render-only]

Results: benchmarks/results/charuco_calibration.{md,json}. ``--render-only --out DIR`` just
writes the images (the commissioning walk-through in docs/COMMISSIONING.md calibrates them with
`acr camera calibrate`).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acr.estimation.intrinsics_calibration import calibrate  # noqa: E402
from acr.twin.calibration_views import BOARD, SCENE, render_views  # noqa: E402
from acr.twin.render import Renderer  # noqa: E402
from acr.twin.scene import load_scene, shipped_scene  # noqa: E402

TARGET_K_REL = 0.005             # the target: K within 0.5 % of the twin's


def k_errors(K: np.ndarray, K_true: np.ndarray) -> dict[str, float]:
    """Relative errors of fx, fy, cx, cy (cx, cy relative to their true values)."""
    names = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}
    return {k: float(abs(K[i, j] - K_true[i, j]) / K_true[i, j]) for k, (i, j) in names.items()}


def distortion_error_px(intr, truth) -> float:
    """Largest difference, over a 17 x 13 grid of the image, between the pixels undistorted with
    the estimated and with the true model (both mapped through the true K): what the
    calibration's distortion would misplace a point by."""
    xs, ys = np.meshgrid(np.linspace(0, truth.width - 1, 17), np.linspace(0, truth.height - 1, 13))
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
    est = cv2.undistortPoints(pts, intr.K, intr.dist, P=truth.K)
    true = cv2.undistortPoints(pts, truth.K, truth.dist, P=truth.K)
    return float(np.max(np.linalg.norm((est - true).reshape(-1, 2), axis=1)))


def evaluate(images: list[np.ndarray], truth, dist_model: str) -> dict:
    t0 = time.perf_counter()
    res = calibrate(images, BOARD, dist_model=dist_model)
    K_true = truth.K
    err = k_errors(res.intrinsics.K, K_true)
    return {"n_images": len(images), "n_used": len(res.views_used), "corners": res.corners,
            "rms_px": res.rms_px, "K": res.intrinsics.K.tolist(), "dist": res.intrinsics.dist.tolist(),
            "rel_err": err, "max_rel_err": max(err.values()), "seconds": time.perf_counter() - t0,
            "distortion_err_px": distortion_error_px(res.intrinsics, truth),
            "rejected": [list(r) for r in res.rejected]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=12, help="views per pose set (default 12)")
    ap.add_argument("--seed", type=int, default=1, help="pose set tuned on; validation uses seed + 1000")
    ap.add_argument("--dist-model", default="k1k2", help="as `acr camera calibrate --dist-model`")
    ap.add_argument("--out", help="also write the rendered images here")
    ap.add_argument("--render-only", action="store_true", help="write the images of --seed and stop")
    args = ap.parse_args(argv)
    scene = load_scene(shipped_scene(SCENE))
    renderer = Renderer(scene)
    out = Path(args.out) if args.out else None
    if args.render_only:
        if out is None:
            ap.error("--render-only needs --out DIR")
        render_views(args.views, args.seed, out, renderer)
        print(f"{args.views} views written to {out}")
        return 0
    K_true = scene.camera.intrinsics.K
    rows = {}
    for name, seed in (("tuning", args.seed), ("validation", args.seed + 1000)):
        print(f"{name} set (seed {seed}): rendering {args.views} views ...", file=sys.stderr)
        rows[name] = evaluate(render_views(args.views, seed, out, renderer), scene.camera.intrinsics, args.dist_model)
    results = REPO / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    lines = ["| set | n images (used) | corners | RMS px | fx err | fy err | cx err | cy err | max | target | distortion err px |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        e = r["rel_err"]
        lines.append(f"| {name} | {r['n_images']} ({r['n_used']}) | {r['corners']} | {r['rms_px']:.3f} | "
                     f"{100 * e['fx']:.3f} % | {100 * e['fy']:.3f} % | {100 * e['cx']:.3f} % | {100 * e['cy']:.3f} % | "
                     f"{100 * r['max_rel_err']:.3f} % | {'met' if r['max_rel_err'] <= TARGET_K_REL else 'MISSED'} | "
                     f"{r['distortion_err_px']:.2f} |")
    table = "\n".join(lines)
    header = (f"ChArUco calibration on the twin ({SCENE}, {scene.camera.intrinsics.width}x{scene.camera.intrinsics.height}, true fx "
              f"{K_true[0, 0]:.2f} px, distortion {scene.camera.intrinsics.dist.tolist() or 'none'}; "
              f"model {args.dist_model})")
    print(header + "\n\n" + table)
    (results / "charuco_calibration.md").write_text(header + "\n\n" + table + "\n")
    (results / "charuco_calibration.json").write_text(json.dumps(
        {"scene": SCENE, "K_true": K_true.tolist(), "dist_true": scene.camera.intrinsics.dist.tolist(),
         "dist_model": args.dist_model, "sets": rows}, indent=1))
    return 0 if all(r["max_rel_err"] <= TARGET_K_REL for r in rows.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
