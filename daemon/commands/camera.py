"""`acr camera calibrate IMAGES... --board charuco|chessboard ... --out K.json` and `acr camera board`.

Calibrate: detects the board in every image (estimation/intrinsics_calibration.py), runs OpenCV's
calibration and writes K.json in the format every other command reads (estimation/camera_model.py):
K, width, height, dist, plus rms_px and a "calibration" record (board, images used and rejected,
corners, date). Board geometry at this edge in millimetres (``--square-mm``, ``--marker-mm``).
Board: writes the target to print (or to texture a twin scene) as PNG.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

from acr.estimation.errors import InputError
from acr.estimation.intrinsics_calibration import BOARD_KINDS, DIST_MODELS, BoardSpec, board_image, calibrate

from .estimate import read_image

# A worse RMS than this usually means a wrong board geometry or blurred views (OpenCV's
# tutorials quote 0.1-0.5 px for a good calibration); the file is still written, with a warning.
RMS_WARN_PX = 1.0


def _board(args: argparse.Namespace) -> BoardSpec:
    if args.board == "charuco" and args.marker_mm is None:
        raise InputError("--board charuco needs --marker-mm (the side of one ArUco marker)")
    return BoardSpec(args.board, args.squares_x, args.squares_y, args.square_mm * 1e-3,
                     (args.marker_mm or 0.0) * 1e-3, args.dictionary, args.legacy)


def cmd_calibrate(args: argparse.Namespace) -> int:
    board = _board(args)
    images = [read_image(p, "calibration") for p in args.images]
    res = calibrate(images, board, dist_model=args.dist_model)
    intr = res.intrinsics
    record = {
        "board": {"kind": board.kind, "squares_x": board.squares_x, "squares_y": board.squares_y,
                  "square_mm": board.square_m * 1e3, **({"marker_mm": board.marker_m * 1e3,
                                                        "dictionary": board.dictionary, "legacy": board.legacy}
                                                       if board.kind == "charuco" else {})},
        "dist_model": args.dist_model, "images_used": [args.images[i] for i in res.views_used],
        "images_rejected": {args.images[i]: why for i, why in res.rejected},
        "per_image_rms_px": [round(v, 4) for v in res.per_view_rms_px], "corners": res.corners,
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out = {**intr.to_dict(), "rms_px": res.rms_px, "calibration": record}
    if "dist" not in out:
        out["dist"] = []
    path = Path(args.out)
    try:
        path.write_text(json.dumps(out, indent=1) + "\n")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    for name, why in record["images_rejected"].items():
        print(f"acr: warning: {name} not used: {why}", file=sys.stderr)
    if res.rms_px > RMS_WARN_PX:
        print(f"acr: warning: RMS {res.rms_px:.2f} px is high: check --square-mm/--marker-mm and the focus",
              file=sys.stderr)
    if args.json:
        print(json.dumps({**out, "file": str(path)}, indent=1))
    else:
        K = intr.K
        print(f"calibrated from {len(res.views_used)} of {len(images)} images ({res.corners} corners): "
              f"RMS {res.rms_px:.3f} px\n  fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px, "
              f"{intr.width}x{intr.height}, dist {[round(float(v), 5) for v in intr.dist]}\nwritten to {path}")
    return 0


def cmd_board(args: argparse.Namespace) -> int:
    board = _board(args)
    img = board_image(board, args.px_per_square, args.margin_px)
    if not cv2.imwrite(args.out, img):
        raise InputError(f"cannot write {args.out} (the extension picks the format: .png)")
    if args.json:
        print(json.dumps({"ok": True, "file": str(args.out), "board": board.kind, "squares_x": board.squares_x,
                          "squares_y": board.squares_y, "square_mm": board.square_m * 1e3,
                          **({"marker_mm": board.marker_m * 1e3, "dictionary": board.dictionary, "legacy": board.legacy}
                             if board.kind == "charuco" else {}),
                          "width_px": int(img.shape[1]), "height_px": int(img.shape[0]),
                          "px_per_square": args.px_per_square, "margin_px": args.margin_px}, indent=1))
        return 0
    print(f"{board.kind} board {board.squares_x}x{board.squares_y}, {img.shape[1]}x{img.shape[0]} px, written to "
          f"{args.out}; print it so that one square measures {board.square_m * 1e3:g} mm")
    return 0


def cmd_twin_views(args: argparse.Namespace) -> int:
    """Views of the twin's ChArUco board (9x6 squares of 30 mm, markers 22 mm, DICT_5X5_100) to
    rehearse `acr camera calibrate` without a camera; the twin's lens is 640x480 with distortion."""
    from acr.daemon.composition import render_calibration_views

    files = render_calibration_views(args.views, args.seed, Path(args.out))
    if args.json:
        print(json.dumps({"ok": True, "files": [str(f) for f in files]}, indent=1))
    else:
        print(f"{len(files)} views of the twin's ChArUco board written to {args.out}; calibrate them with\n"
              f"  acr camera calibrate {args.out}/*.png --board charuco --squares-x 9 --squares-y 6 "
              f"--square-mm 30 --marker-mm 22 --out K.json")
    return 0


def _board_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", choices=BOARD_KINDS, required=True, help="target type")
    p.add_argument("--squares-x", type=int, required=True, help="squares along the board's width")
    p.add_argument("--squares-y", type=int, required=True, help="squares along the board's height")
    p.add_argument("--square-mm", type=float, required=True, help="side of one square, measured on the print")
    p.add_argument("--marker-mm", type=float, help="charuco: side of one ArUco marker")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="charuco: ArUco dictionary (default DICT_5X5_100)")
    p.add_argument("--legacy", action="store_true",
                   help="charuco: the pre-OpenCV-4.6 layout (even row counts printed by older tools)")


def register(sub: argparse._SubParsersAction) -> None:
    cam = sub.add_parser("camera", help="lens calibration (K.json) and calibration targets")
    cam_sub = cam.add_subparsers(dest="camera_command", metavar="ACTION", required=True)
    p = cam_sub.add_parser("calibrate", help="K.json with distortion and RMS from board images")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="views of the board, one camera mode, full resolution")
    _board_options(p)
    p.add_argument("--dist-model", choices=tuple(DIST_MODELS), default="k1k2",
                   help="distortion coefficients estimated (default k1k2: radial; k1k2p1p2 adds tangential)")
    p.add_argument("--out", required=True, help="the K.json to write")
    p.add_argument("--json", action="store_true", help="the written K.json (and its path) on stdout")
    p.set_defaults(func=cmd_calibrate)
    p = cam_sub.add_parser("board", help="write a calibration target as PNG")
    _board_options(p)
    p.add_argument("--px-per-square", type=int, default=200, help="resolution (default 200 px per square)")
    p.add_argument("--margin-px", type=int, default=0, help="white margin around the board")
    p.add_argument("--out", required=True, help="PNG file")
    p.add_argument("--json", action="store_true", help="the board's geometry and the file as one JSON object")
    p.set_defaults(func=cmd_board)
    p = cam_sub.add_parser("twin-views", help="the twin only: render views of its ChArUco board to rehearse calibrate")
    p.add_argument("--out", required=True, help="folder for the PNG views")
    p.add_argument("--views", type=int, default=12, help="how many (default 12)")
    p.add_argument("--seed", type=int, default=1, help="pose set (default 1)")
    p.add_argument("--json", action="store_true", help="the written files as one JSON object")
    p.set_defaults(func=cmd_twin_views)
