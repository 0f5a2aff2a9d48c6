"""`acr rig status|positions|home|jog|move|capture` and `acr trigger ping`: commissioning through
the daemon, which owns the hardware (daemon/rig_control.py serves them on its owner thread).

Values are given and shown as ``<axis>_<unit>=VALUE`` (``x_mm=5``, ``yaw_deg=-1.5``): mm or m for
a linear axis, deg or rad for a rotary one; ``acr rig positions --json`` prints the same keys,
so its output can be fed back to ``acr rig move``. Travel limits are enforced by the drivers
(nothing moves when a target is outside them). Motions and captures are refused while a job
runs or in fault; status and positions are answered in any state.
"""
from __future__ import annotations

import argparse
import base64
import binascii
import math
import time
from pathlib import Path

from acr.daemon.errors import DaemonError

from .service import _client, _common, _emit

MOTION_DEFAULT_TIMEOUT_S = 120.0     # daemon/rig_control.py DEFAULT_MOVE_TIMEOUT_S
CAPTURE_DEFAULT_TIMEOUT_S = 30.0    # daemon/rig_control.py DEFAULT_CAPTURE_TIMEOUT_S


def axis_value(text: str) -> tuple[str, float]:
    """'x_mm=5' -> ('x_mm', 5.0); argparse turns a ValueError into a usage error."""
    key, sep, value = text.partition("=")
    if not sep or "_" not in key:
        raise argparse.ArgumentTypeError(f"'{text}': expected AXIS_UNIT=VALUE, e.g. x_mm=5 or yaw_deg=-1.5")
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': '{value}' is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"'{text}': the value must be finite")
    return key, v


def _values(items: list[tuple[str, float]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in items:
        if k in out:
            raise DaemonError(f"'{k}' given twice", hint="give each axis once")
        out[k] = v
    return out


def _positions_text(pos: dict[str, float]) -> str:
    return "  ".join(f"{k}={v:.3f}" for k, v in pos.items())


def _rig_client(args: argparse.Namespace, motion_s: float = 0.0):
    client = _client(args)
    client.timeout = args.timeout + motion_s        # the reply comes when the motion ended
    return client


def cmd_status(args: argparse.Namespace) -> int:
    r = _client(args).request("rig_status")
    c = r["camera"]
    lines = [f"rig: {r['rig']}; camera {c['width']}x{c['height']} px, fx {c['fx_px']:.1f} px, "
             f"hfov {c['hfov_deg']:.1f} deg{', with distortion' if c['distortion'] else ''}",
             f"{'axis':<8} {'kind':<7} {'position':>12} {'limits':>24}  homed enabled fault"]
    for a in r["axes"]:
        u = a["unit"]
        lo, hi = a[f"limits_{u}"]
        lines.append(f"{a['name']:<8} {a['kind']:<7} {a[f'position_{u}']:>9.3f} {u:<3}"
                     f" [{lo:>9.3f}, {hi:>9.3f}] {u:<3} {_yn(a['homed']):<5} {_yn(a['enabled']):<7} "
                     f"{a['fault'] or '-'}")
    _emit(args, r, "\n".join(lines))
    return 0


def _yn(v: bool | None) -> str:
    return "?" if v is None else ("yes" if v else "no")


def cmd_positions(args: argparse.Namespace) -> int:
    r = _client(args).request("rig_positions")
    _emit(args, r, _positions_text(r["positions"]))
    return 0


def cmd_home(args: argparse.Namespace) -> int:
    r = _rig_client(args, args.timeout_s).request("rig_home", timeout_s=float(args.timeout_s))
    _emit(args, r, f"homed in {r['seconds']:.1f} s: {_positions_text(r['positions'])}")
    return 0


def cmd_move(args: argparse.Namespace) -> int:
    cmd, field = ("rig_move", "targets") if args.rig_command == "move" else ("rig_jog", "steps")
    r = _rig_client(args, args.timeout_s).request(cmd, **{field: _values(args.values)},
                                                  timeout_s=float(args.timeout_s))
    _emit(args, r, f"reached in {r['seconds']:.1f} s: {_positions_text(r['positions'])}")
    return 0


def cmd_capture(args: argparse.Namespace) -> int:
    r = _rig_client(args, args.timeout_s).request("rig_capture", timeout_s=float(args.timeout_s))
    try:
        data = base64.b64decode(r.pop("data_b64"), validate=True)
    except (KeyError, binascii.Error):
        raise DaemonError("the daemon's capture reply carries no decodable image") from None
    out = Path(args.out or time.strftime("capture-%Y%m%dT%H%M%SZ.png", time.gmtime()))
    try:
        out.write_bytes(data)
    except OSError as exc:
        raise DaemonError(f"cannot write {out}: {exc.strerror}", hint="choose another --out") from None
    r["file"] = str(out)
    _emit(args, r, f"frame {r['sequence']}: {r['width']}x{r['height']} px, mean {r['mean']:.1f}, "
                   f"min {r['min']}, max {r['max']}, saturated {100 * r['saturated_fraction']:.2f} %, "
                   f"sharpness {r['sharpness']:.1f}\nwritten to {out}")
    return 0


def cmd_calibrate_hand_eye(args: argparse.Namespace) -> int:
    fields = {"rotation_deg": float(args.rotation_deg), "translation_mm": [float(args.translation_mm), 0.0, 0.0],
              "timeout_s": float(args.timeout_s)}
    r = _rig_client(args, args.timeout_s).request("rig_calibrate_hand_eye", **fields)
    rv = ", ".join(f"{v:.3f}" for v in r["rotvec_deg"])
    t = ", ".join(f"{v:.1f}" for v in r["t_mm"])
    skipped = "".join(f"\n  skipped: rotation about {s['rotation_about']}: {s['reason']}" for s in r["report"]["skipped"])
    _emit(args, r, f"hand-eye {r['hand_eye_id']} stored: T_ee_cam rotation vector [{rv}] deg, "
                   f"t [{t}] mm; 1 sigma {r['sigma_rot_deg']:.3f} deg, {r['sigma_t_mm']:.1f} mm "
                   f"({len(r['report']['motions'])} rotations, {r['report']['reason']}){skipped}")
    return 0


def cmd_ping(args: argparse.Namespace) -> int:
    r = _client(args).request("trigger_ping")
    _emit(args, r, f"{r['device']}: protocol {r['protocol']}, firmware build {r['firmware_build']}, "
                   f"round trip {r['round_trip_ms']:.2f} ms; {r['trigger_count']} triggers, up "
                   f"{r['uptime_s']:.0f} s{', OUTPUT FAULT' if r['output_fault'] else ''}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    rig = sub.add_parser("rig", help="commissioning through the daemon: axes, homing, motion, test capture")
    rig_sub = rig.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    _common(rig_sub.add_parser("status", help="axes (position, limits, homed, fault) and camera")).set_defaults(
        func=cmd_status)
    _common(rig_sub.add_parser("positions", help="measured axis positions as AXIS_UNIT=VALUE")).set_defaults(
        func=cmd_positions)
    p = _common(rig_sub.add_parser("home", help="run every axis' homing"))
    p.add_argument("--timeout-s", type=float, default=MOTION_DEFAULT_TIMEOUT_S, help="homing deadline (s)")
    p.set_defaults(func=cmd_home)
    for name, what in (("move", "absolute targets, e.g. x_mm=10 yaw_deg=-2"),
                       ("jog", "relative steps, e.g. x_mm=5 (from the measured positions)")):
        p = _common(rig_sub.add_parser(name, help=f"move axes: {what}"))
        p.add_argument("values", nargs="+", type=axis_value, metavar="AXIS_UNIT=VALUE",
                       help="unit mm or m (linear axes), deg or rad (rotary axes)")
        p.add_argument("--timeout-s", type=float, default=MOTION_DEFAULT_TIMEOUT_S, help="motion deadline (s)")
        p.set_defaults(func=cmd_move)
    p = _common(rig_sub.add_parser("capture", help="one test frame: write it as PNG and show its levels"))
    p.add_argument("--out", help="PNG file to write (default capture-<UTC time>.png here)")
    p.add_argument("--timeout-s", type=float, default=CAPTURE_DEFAULT_TIMEOUT_S, help="capture deadline (s)")
    p.set_defaults(func=cmd_capture)

    p = _common(rig_sub.add_parser("calibrate-hand-eye", help="learn the hand-eye X = T_ee_cam from planned "
                                   "motions in front of any textured static scene, and store it for the policy"))
    p.add_argument("--rotation-deg", type=float, default=4.0, help="rotation about each ee axis (0.5-15, default 4)")
    p.add_argument("--translation-mm", type=float, default=30.0,
                   help="the pure translation along ee x that gives the depth (5-200, default 30)")
    p.add_argument("--timeout-s", type=float, default=900.0, help="bound of the whole calibration (default 900)")
    p.set_defaults(func=cmd_calibrate_hand_eye)
    trig = sub.add_parser("trigger", help="the camera trigger board, through the daemon")
    trig_sub = trig.add_subparsers(dest="trigger_command", metavar="ACTION", required=True)
    _common(trig_sub.add_parser("ping", help="board version and round trip")).set_defaults(func=cmd_ping)
