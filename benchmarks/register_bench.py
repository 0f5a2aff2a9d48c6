"""Registration accuracy against a known homography, on real light changes (estimation/changes/register.py).

Within an FGCD observation the camera did not move: 1-i and 1-j of a group differ by the light
only. Both are resized to 1920 x 1280, 1-j is warped by a known homography G (corners moved by
up to ~55 px, a seeded draw per pair), and ``register`` is scored by the mean distance between
its H_cur_ref and G over a 64 px grid of the image (full-res px at 1920), with its method and
CPU time. Tune groups only by default (Db-1, Db-2: the registration's constants were set there).

Usage: .venv/bin/python benchmarks/register_bench.py [--groups Db-1,Db-2] [--quick]
       [--config feature_max_side=1920,max_features=12000,flow_max_side=0]   (main before: no flow, full-res features)
"""
from __future__ import annotations

import argparse
import importlib
import os
import time
import zlib
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SIZE = (1920, 1280)


def known_homography(key: str) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    w, h = SIZE
    src = np.float32([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]])
    dst = src + rng.uniform(-25, 25, (4, 2)).astype(np.float32) + rng.uniform(-30, 30, 2).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def mean_error(H: np.ndarray, G: np.ndarray) -> float:
    ys, xs = np.mgrid[0:SIZE[1]:64, 0:SIZE[0]:64]
    p = np.c_[xs.ravel(), ys.ravel()].astype(np.float64).reshape(-1, 1, 2)
    return float(np.linalg.norm(cv2.perspectiveTransform(p, H) - cv2.perspectiveTransform(p, G), axis=2).mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--groups", default="Db-1,Db-2")
    ap.add_argument("--quick", action="store_true", help="6 lighting combinations per group")
    ap.add_argument("--config", default="", help="RegisterConfig fields, k=v,...")
    args = ap.parse_args()
    R = importlib.import_module("acr.estimation.changes.register")
    cfg = R.RegisterConfig(**{k: int(v) for k, v in (kv.split("=") for kv in args.config.split(",") if kv)})
    d = Path(os.environ.get("ACR_FGCD_DIR", REPO / ".." / "shared" / "data" / "fgcd-dev"))
    combos = [(1, 1), (1, 4), (3, 6), (5, 2), (2, 7), (7, 3)] if args.quick else \
        [(i, j) for i in range(1, 8) for j in range(1, 8)]
    errs, methods, cpus = [], [], []
    for g in args.groups.split(","):
        imgs = {i: cv2.resize(cv2.imread(str(d / g / f"1-{i}.png")), SIZE, interpolation=cv2.INTER_CUBIC)
                for i in range(1, 8)}
        for i, j in combos:
            G = known_homography(f"{g}{i}{j}")
            cur = cv2.warpPerspective(imgs[j], G, SIZE, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            c0 = time.process_time()
            reg = R.register(imgs[i], cur, config=cfg)
            cpus.append(time.process_time() - c0)
            errs.append(mean_error(reg.H_cur_ref, G))
            methods.append(reg.method.value)
            print(f"{g} 1-{i} / 1-{j}: {reg.method.value} ({reg.confidence:.2f}) {errs[-1]:.2f} px, CPU {cpus[-1]:.2f} s",
                  flush=True)
    e = np.array(errs)
    print(f"{cfg}: n {len(e)}, mean grid error median {np.median(e):.2f} px, mean {e.mean():.2f}, p90 "
          f"{np.percentile(e, 90):.2f}, max {e.max():.2f}, > 1 px {int((e > 1).sum())}, > 2 px {int((e > 2).sum())}; "
          f"CPU s median {np.median(cpus):.2f}; {dict(Counter(methods))}; load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
