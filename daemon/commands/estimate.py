"""`acr estimate pose`: relative pose T_cur_ref between a reference and a current image;
`acr estimate changes`: the change map of a current image against a reference.

Contract (kept stable for scripts): ``--json`` prints ONE JSON object on stdout with "R" (3x3,
X_cur = R X_ref + t), "t" (unit or zeros), "method", "n_matches", "planes", "seconds" (the pose
estimate, features excluded) plus "total_seconds", "pure_rotation", "n_inliers". Every bad input
raises estimation.errors.InputError/TooFewFeaturesError; daemon/cli.py turns it into one line.

`acr estimate changes` writes DIR/change_map.png (255 = changed), DIR/change_prob.png (0-255),
DIR/regions.json, all in CUR's pixel frame and size; ``--json`` prints regions.json's object
plus "out". Every readable pair gets a map: without enough matches the images are aligned
densely, at worst compared as they are ("registration" in regions.json says which, with a
confidence; a warning on stderr for the last). Without --intrinsics a plausible K is assumed (f = ASSUMED_FOCAL_PER_WIDTH x width,
centred); K serves the mm^2 areas (with --distance-m) and the size check.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import InputError
from acr.estimation.geometry import R_to_rotvec
from acr.estimation.settings import POSE_METHODS as METHODS
from acr.estimation.types import View
from acr.fileio.camera_file import load_camera_file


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
    p.add_argument("--final-stage", action="store_true",
                   help="the dense final stage instead (metric T_cur_ref with its uncertainty; needs --ref-aux "
                        "for the reference depth)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=run_pose)
    c = sub.add_parser("changes", help="change map of CUR against REF (binary, probability, regions)")
    c.add_argument("--ref", required=True, help="reference image")
    c.add_argument("--cur", required=True, help="current (relocalized) image")
    c.add_argument("--intrinsics", help="K.json of the current camera (default: an assumed K)")
    c.add_argument("--distance-m", type=float, help="distance to the surface (m): region areas in mm^2")
    c.add_argument("--out", required=True, help="output folder (created)")
    c.add_argument("--json", action="store_true", help="one JSON object on stdout")
    c.set_defaults(func=run_changes)
    est.set_defaults(func=lambda a: (est.print_help(), 2)[1])


# An uncalibrated camera: a normal lens (horizontal field of view ~45 deg), as for FGCD's crops.
ASSUMED_FOCAL_PER_WIDTH = 1.2
# --distance-m: the rig stands 2-4 m from the wall (drivers/kinematics.py); 30 m is already a telephoto
# survey of a facade, and 99 m was taken without a word.
DISTANCE_RANGE_M = (0.05, 30.0)


def read_image(path: str, what: str) -> np.ndarray:
    """An image file as a numpy array; missing, unreadable or undecodable files raise InputError."""
    from acr.fileio.limits import FileKind, decode_image, read_bounded

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} image '{p}': no such file")
    try:
        data = read_bounded(p, FileKind.IMAGE)
    except OSError as exc:
        raise InputError(f"{what} image '{p}': cannot read ({exc.strerror or exc})") from None
    return decode_image(data, f"{what} image '{p}'")


def _view(path: str, what: str, intr: Intrinsics, aux_path: str | None, baseline) -> View:
    from acr.estimation.features import extract_features

    img = read_image(path, what)
    h, w = img.shape[:2]
    if (w, h) != (intr.width, intr.height):
        raise InputError(f"{what} image '{path}': size {w}x{h} does not match the intrinsics file ({intr.width}x{intr.height})")
    aux = None
    if aux_path is not None:
        aux = _view(aux_path, f"{what}-aux", intr, None, None)
    return View(img, extract_features(img, intr), aux=aux, aux_baseline=baseline)


def _reference_depth(ref: View, K: np.ndarray, translation_m: float):
    """Metric depth at the reference's keypoints from its aux pair (a pure translation of known
    length, as the rig's reference capture does)."""
    from acr.estimation.acr_policy import pure_translation_depth
    from acr.estimation.errors import TooFewFeaturesError
    from acr.estimation.features import MatchConfig, match_features

    m = match_features(ref.features, ref.aux.features, MatchConfig(ratio=0.7, mutual=True))
    if len(m) < 8:
        raise TooFewFeaturesError(f"ref-aux pair: {len(m)} matches, need 8")
    depth, _ = pure_translation_depth(ref.features.points[m.idx_a], ref.aux.features.points[m.idx_b], m.idx_a,
                                      K, translation_m, "ref-aux")
    return depth


def run_final_stage_pose(args: argparse.Namespace, t0: float) -> int:
    """`acr estimate pose --final-stage`: the dense final stage (estimation/final_stage.py) on REF/CUR
    with the reference depth from --ref-aux. JSON: the pose contract's "R" and "t" (unit or
    zeros) plus "t_m" (metres), "verdict", "reason", "displacement_px" (the mean image
    displacement the pose predicts on the reference points), "displacement_sigma_px",
    "measured_px" (median measured field), "light_floor_px", "bound_px" (2 sigma + floor),
    "n_points", "n_inliers", "cues", "covariance" (6x6 of Rodrigues r, t)."""
    if args.ref_aux is None:
        raise InputError("--final-stage needs --ref-aux (the reference depth comes from the aux pair)")
    cam = load_camera_file(args.intrinsics)
    intr = cam.intrinsics
    if cam.aux_baseline_ref is None:
        raise InputError(f"--ref-aux given but {args.intrinsics} has no 'aux_baseline_ref' (the aux camera's offset, metres)")
    ref = _view(args.ref, "ref", intr, args.ref_aux, cam.aux_baseline_ref)
    cur_img = read_image(args.cur, "cur")
    h, w = cur_img.shape[:2]
    if (w, h) != (intr.width, intr.height):
        raise InputError(f"cur image '{args.cur}': size {w}x{h} does not match the intrinsics file ({intr.width}x{intr.height})")
    from acr.estimation.final_stage import run_final_stage

    depth = _reference_depth(ref, intr.K, float(np.linalg.norm(cam.aux_baseline_ref)))
    t1 = time.perf_counter()
    res = run_final_stage(ref.image, cur_img, intr, depth)
    T = res.T_cur_ref
    S = float(np.linalg.norm(T.t))
    out = {"R": T.R.tolist(), "t": (T.t / S if S > 0 else np.zeros(3)).tolist(), "t_m": T.t.tolist(),
           "method": "final-stage", "verdict": res.verdict.value, "reason": res.reason,
           "displacement_px": res.displacement_px, "displacement_sigma_px": res.displacement_sigma_px,
           "measured_px": res.measured_px, "light_floor_px": res.floor_px, "bound_px": res.bound_px(2.0),
           "n_points": int(len(res.pts_ref)), "n_inliers": res.n_inliers, "cues": list(res.cues),
           "covariance": np.asarray(res.covariance).tolist(), "seconds": time.perf_counter() - t1,
           "total_seconds": time.perf_counter() - t0}
    out = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in out.items()}
    if not np.all(np.isfinite(res.covariance)):
        out["covariance"] = None
    rv = np.degrees(R_to_rotvec(T.R))
    print(json.dumps(out) if args.json else
          f"final stage: {res.verdict.value} ({res.reason}); rotation {np.linalg.norm(rv):.4f} deg about "
          f"[{rv[0]:+.4f} {rv[1]:+.4f} {rv[2]:+.4f}] deg, t [{T.t[0] * 1e3:+.3f} {T.t[1] * 1e3:+.3f} "
          f"{T.t[2] * 1e3:+.3f}] mm; displacement {res.displacement_px:.3f} +- {res.displacement_sigma_px:.3f} px, "
          f"light floor {res.floor_px:.3f} px; {out['total_seconds']:.2f} s")
    return 0


def run_pose(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if getattr(args, "final_stage", False):
        return run_final_stage_pose(args, t0)
    if args.method not in METHODS:
        raise InputError(f"--method '{args.method}': unknown (known: {', '.join(METHODS)})")
    if (args.ref_aux is None) != (args.cur_aux is None):
        raise InputError("--ref-aux and --cur-aux must be given together")
    cam = load_camera_file(args.intrinsics)
    intr = cam.intrinsics
    for flag, image, key in (("--ref-aux", args.ref_aux, "aux_baseline_ref"), ("--cur-aux", args.cur_aux, "aux_baseline_cur")):
        if image is not None and getattr(cam, key) is None:
            raise InputError(f"{flag} given but {args.intrinsics} has no '{key}' (the aux camera's offset, metres)")
    ref = _view(args.ref, "ref", intr, args.ref_aux, cam.aux_baseline_ref)
    cur = _view(args.cur, "cur", intr, args.cur_aux, cam.aux_baseline_cur)
    from acr.estimation.i2pe import estimate_pose        # scipy and the whole estimator: only for this command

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


def assumed_intrinsics(width: int, height: int) -> Intrinsics:
    f = ASSUMED_FOCAL_PER_WIDTH * width
    return Intrinsics(np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]]), width, height)


def _out_dir(path: str) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out '{out}': exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out '{out}': cannot create the folder ({exc.strerror})") from None
    return out


def _write_png(path: Path, img: np.ndarray) -> None:
    # OpenCV's default PNG settings (level 1, RLE strategy) are the fastest here: any explicit
    # IMWRITE_PNG_COMPRESSION level encodes the probability map 1.8x slower or worse.
    ok, buf = cv2.imencode(".png", img)
    try:
        if not ok:
            raise OSError("encoding failed")
        path.write_bytes(buf.tobytes())
    except OSError as exc:
        raise InputError(f"'{path}': cannot write ({getattr(exc, 'strerror', None) or exc})") from None


def _write_outputs(out: Path, res, doc: dict) -> None:
    """change_map.png, change_prob.png and regions.json in ``out``: the two PNGs encode side by
    side (OpenCV releases the GIL) while this thread writes the JSON; the first failure in that
    order is raised after all three were tried."""
    with ThreadPoolExecutor(2) as pool:
        pngs = [pool.submit(lambda: _write_png(out / "change_map.png", res.changed.astype(np.uint8) * 255)),
                pool.submit(lambda: _write_png(out / "change_prob.png",
                                               np.round(res.probability * 255).astype(np.uint8)))]
        json_error = None
        try:
            (out / "regions.json").write_text(json.dumps(doc, indent=1))
        except OSError as exc:
            json_error = InputError(f"'{out / 'regions.json'}': cannot write ({exc.strerror})")
        for f in pngs:
            f.result()
    if json_error is not None:
        raise json_error


def run_changes(args: argparse.Namespace) -> int:
    from acr.daemon.commands.heap import keep_freed_memory

    keep_freed_memory()                 # a third of the command's CPU was the kernel re-zeroing freed arrays
    lo, hi = DISTANCE_RANGE_M
    if args.distance_m is not None and not lo <= args.distance_m <= hi:
        raise InputError(f"--distance-m {args.distance_m:g}: outside the plausible {lo:g}-{hi:g} m "
                         "(the rig works a few metres from the surface)")
    with ThreadPoolExecutor(2) as pool:
        # Both images decode side by side (cv2.imdecode releases the GIL) while this thread
        # imports the detector; the reference's error first, as when read one after the other.
        reads = [pool.submit(read_image, path, what) for path, what in ((args.ref, "ref"), (args.cur, "cur"))]
        from acr.estimation.changes import detect_changes     # seconds to import: only for this command

        ref, cur = (r.result() for r in reads)
    h, w = cur.shape[:2]
    if args.intrinsics is not None:
        intr = load_camera_file(args.intrinsics).intrinsics
        if (w, h) != (intr.width, intr.height):
            raise InputError(f"cur image '{args.cur}': size {w}x{h} does not match the intrinsics file "
                             f"({intr.width}x{intr.height})")
    else:
        intr = assumed_intrinsics(w, h)
    res = detect_changes(ref, cur, depth_m=args.distance_m, K=intr.K)
    out = _out_dir(args.out)
    doc = res.regions_json()
    doc["intrinsics"] = "file" if args.intrinsics is not None else "assumed"
    _write_outputs(out, res, doc)
    if res.registration is not None and res.registration.warning:
        print(f"warning: {res.registration.warning}", file=sys.stderr)
    if args.json:
        print(json.dumps({**doc, "out": str(out)}))
    else:
        area = sum(r.area_px for r in res.regions)
        print(f"{len(res.regions)} changed regions, {area:.0f} px ({100 * res.changed_fraction():.3f} % of the "
              f"image), comparable {100 * float(res.comparable.mean()):.1f} %, registered by "
              f"{res.registration.method.value} (confidence {res.registration.confidence:.2f}), {res.seconds:.2f} s; "
              f"written to {out}/change_map.png, change_prob.png, regions.json")
    return 0
