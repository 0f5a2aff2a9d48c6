"""`acr estimate pose`: relative pose T_cur_ref between a reference and a current image.

Contract (kept stable for scripts): ``--json`` prints ONE JSON object on stdout with "R" (3x3,
X_cur = R X_ref + t), "t" (unit or zeros), "method", "n_matches", "planes", "seconds" (the pose
estimate, features excluded) plus "total_seconds", "pure_rotation", "n_inliers". Every bad input
raises estimation.errors.InputError/TooFewFeaturesError; daemon/cli.py turns it into one line.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from estimation.camera_model import Intrinsics, load_camera_file
from estimation.errors import InputError
from estimation.geometry import R_to_rotvec
from estimation.i2pe import METHODS, estimate_pose
from estimation.types import View


def register(subparsers: argparse._SubParsersAction) -> None:
    est = subparsers.add_parser("estimate", help="run the estimation core on image files")
    sub = est.add_subparsers(dest="estimate_command", metavar="WHAT")
    p = sub.add_parser("pose", help="relative pose of CUR with respect to REF (T_cur_ref)")
    p.add_argument("--ref", required=True, help="reference image")
    p.add_argument("--cur", required=True, help="current image")
    p.add_argument("--ref-aux", help="auxiliary image of the reference (same light, small known translation)")
    p.add_argument("--cur-aux", help="auxiliary image of the current view")
    p.add_argument("--intrinsics", required=True, help="K.json (estimation.camera_model)")
    p.add_argument("--method", default="i2pe", help=f"one of {', '.join(METHODS)} (default i2pe)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=run_pose)
    est.set_defaults(func=lambda a: (est.print_help(), 2)[1])


def read_image(path: str, what: str) -> np.ndarray:
    """An image file as a numpy array; missing, unreadable or undecodable files raise InputError."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} image '{p}': no such file")
    data = np.fromfile(p, dtype=np.uint8) if p.stat().st_size else np.zeros(0, np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError(f"{what} image '{p}': not a decodable image file")
    return img


def _view(path: str, what: str, intr: Intrinsics, aux_path: str | None, baseline) -> View:
    from estimation.features import extract_features

    img = read_image(path, what)
    h, w = img.shape[:2]
    if (w, h) != (intr.width, intr.height):
        raise InputError(f"{what} image '{path}': size {w}x{h} does not match the intrinsics file ({intr.width}x{intr.height})")
    aux = None
    if aux_path is not None:
        aux = _view(aux_path, f"{what}-aux", intr, None, None)
    return View(img, extract_features(img, intr), aux=aux, aux_baseline=baseline)


def run_pose(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.method not in METHODS:
        raise InputError(f"--method '{args.method}': unknown (known: {', '.join(METHODS)})")
    if (args.ref_aux is None) != (args.cur_aux is None):
        raise InputError("--ref-aux and --cur-aux must be given together")
    cam = load_camera_file(args.intrinsics)
    intr = cam.intrinsics
    ref = _view(args.ref, "ref", intr, args.ref_aux, cam.aux_baseline_ref)
    cur = _view(args.cur, "cur", intr, args.cur_aux, cam.aux_baseline_cur)
    pose = estimate_pose(ref, cur, intr, method=args.method)
    out = pose.to_json()
    out["total_seconds"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(out))
    else:
        rv = np.degrees(R_to_rotvec(pose.R_cur_ref))
        print(f"method {pose.method}: rotation {np.linalg.norm(rv):.4f} deg about "
              f"[{rv[0]:+.4f} {rv[1]:+.4f} {rv[2]:+.4f}] deg, t direction "
              f"[{pose.t_cur_ref[0]:+.4f} {pose.t_cur_ref[1]:+.4f} {pose.t_cur_ref[2]:+.4f}]"
              f"{' (pure rotation)' if pose.pure_rotation else ''}; {pose.n_matches} matches, "
              f"{len(pose.inlier_ref_idx)} inliers, {pose.planes} planes, {out['total_seconds']:.2f} s")
    return 0
