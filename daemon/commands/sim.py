"""`acr sim run`: one inspection on the digital twin, with the procedure the daemon uses.

The reference is captured at the scene's reference pose under the reference light; then the light
switches to the scene's inspection epoch and the rig goes to the scene's start pose (or, with
``--seed``, a random disturbance of the scene perturbation's size (else the twin's default) drawn with that seed). Output
per iteration: estimated R (rotation vector, deg), t direction, S, the commanded T_ee_new, the
true remaining error (mm, deg) and AFD; at the end the totals. ``--json``: one JSON object.
The policy and the estimation options come from a daemon config's [policy] and [estimation]
(``--config``, default the shipped config/sim.toml), so `acr sim run` runs what the daemon runs.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from acr.estimation.policies import POLICIES, PolicySettings, make_policy
from acr.estimation.geometry import R_to_rotvec

from .. import exit_codes
# daemon.inspection imports the whole estimator (scipy: seconds): imported where it runs, so that
# every other `acr` command starts fast
from ..observer import InspectionObserver, IterationContext, ObserverGroup
from ..records import InspectionResult

if TYPE_CHECKING:
    from ..inspection import InspectionConfig

SITE = "sim"


class _Progress(InspectionObserver):
    """Human-readable progress lines on a stream (stdout without --json, else nothing)."""

    def __init__(self, stream) -> None:
        self.stream = stream

    def on_iteration(self, ctx: IterationContext) -> None:
        r = ctx.record
        rv = np.degrees(R_to_rotvec(r.R_cur_ref))
        S = "  n/a  " if not math.isfinite(r.scale_m) else f"{r.scale_m * 1e3:7.3f}"
        cmd = "no motion" if r.commanded is None else (
            f"t_mm=[{', '.join(f'{v * 1e3:.3f}' for v in r.commanded.t)}] "
            f"rot_deg={math.degrees(r.commanded.rotation_angle()):.4f}")
        truth = "" if r.true_error_mm is None else f" true {r.true_error_mm:.3f} mm {r.true_error_deg:.4f} deg"
        afd = "" if not math.isfinite(r.afd_px) else f" AFD {r.afd_px:.3f} px"
        if math.isfinite(r.displacement_px):
            afd += f" predicted {r.displacement_px:.3f} +- {r.displacement_sigma_px:.3f} px"
        if r.failed:
            afd += f" ({r.note})"
        print(f"iter {r.index}: R_rotvec_deg=[{', '.join(f'{v:.4f}' for v in rv)}] "
              f"t=[{', '.join(f'{v:.3f}' for v in r.t_cur_ref)}] S_mm={S} -> {cmd};{truth}{afd}",
              file=self.stream, flush=True)


def _finite(v):
    """JSON has no NaN: unknown numbers become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v


# The twin's true image displacement is measured on every TRUTH_STEP_PX-th pixel of the
# reference's visible surface (its true depth; benchmarks/table1.py uses the same).
TRUTH_STEP_PX = 16


def true_displacement_px(X_ref: np.ndarray, T_world_ref, T_world_cur, intrinsics) -> tuple[float, float]:
    """(mean, max) image displacement (px) of the reference's surface points X_ref (reference
    camera frame, metres) between the reference pose and T_world_cur (X_world = R X_cam + t)."""
    from acr.estimation.metrics import project_px

    T_cur_ref = T_world_cur.inverse() @ T_world_ref
    X_cur = X_ref @ T_cur_ref.R.T + T_cur_ref.t
    keep = (X_ref[:, 2] > 0) & (X_cur[:, 2] > 0)
    d = np.linalg.norm(project_px(X_cur[keep], intrinsics) - project_px(X_ref[keep], intrinsics), axis=1)
    return (float(np.mean(d)), float(np.max(d))) if len(d) else (math.nan, math.nan)


class TrueDisplacement(InspectionObserver):
    """Twin truth per iteration: the true camera pose at each iteration's image."""

    def __init__(self, truth) -> None:
        self.truth = truth
        self.T_world_cam: list = []

    def on_frame(self, role: str, frame) -> None:
        if role in ("iteration", "init"):          # "init": the first iteration's image on the init route
            self.T_world_cam.append(self.truth.T_world_cam())


def _truth_fields(result: InspectionResult, truth: dict | None) -> tuple[dict, list[dict]]:
    """Top-level and per-iteration true_displacement_px / true_displacement_max_px (twin only)."""
    if truth is None:
        return {}, [{} for _ in result.per_iteration]
    per = [{"true_displacement_px": m, "true_displacement_max_px": x} for m, x in truth["per_iteration"]]
    per += [{} for _ in range(len(result.per_iteration) - len(per))]
    top = {"true_displacement_px": truth["final"][0], "true_displacement_max_px": truth["final"][1],
           "true_error_mm": result.final_error_mm, "true_error_deg": result.final_error_deg}
    return top, per


def _summary(result: InspectionResult, truth: dict | None = None) -> dict:
    top, per = _truth_fields(result, truth)
    return _finite({
        "outcome": result.outcome.value,
        "converged": result.converged,
        "reason": result.reason,
        "iterations": result.iterations,
        "afd_px": None if not math.isfinite(result.afd_px) else result.afd_px,
        "remaining_displacement_px": result.remaining[0],
        "remaining_displacement_sigma_px": result.remaining[1],
        "final_error_mm": result.final_error_mm,
        "final_error_deg": result.final_error_deg,
        "sim_seconds": result.sim_seconds,
        "compute_seconds": result.compute_seconds,
        "wall_seconds": result.wall_seconds,
        "method": result.method,
        "recording": result.recording,
        **top,
        "per_iteration": [{**r.to_json(), **p} for r, p in zip(result.per_iteration, per)],
        **({} if result.hand_eye is None else {"hand_eye": result.hand_eye}),
    })


def run_sim(scene: str | Path, policy_settings: PolicySettings | str, seed: int | None, *,
            recording: str | None = None, progress: InspectionObserver | None = None,
            config: "InspectionConfig | None" = None, truth_out: dict | None = None) -> tuple[InspectionResult, str]:
    """Reference capture + one inspection on a fresh twin rig (built by daemon.composition: [rig]
    type "twin"); returns (result, recording path). ``scene``: a shipped scene name or a .toml
    path. ``policy_settings``: a method name (its defaults) or a config's [policy].
    ``truth_out``: filled with the twin's true image displacement (mean, max px) per iteration
    ("per_iteration") and at the end ("final") (one more render of the reference's depth)."""
    from acr.daemon.composition import build_rig

    from ..inspection import InspectionConfig, capture_reference, run_inspection

    config = InspectionConfig() if config is None else config
    policy = make_policy(policy_settings)          # bad method: a typed error before any rendering
    rig = build_rig({"type": "twin", "scene": str(scene), "seed": 0 if seed is None else seed}, base_dir=Path.cwd())
    truth = rig.ground_truth()
    assert truth is not None, "a twin rig has a ground truth"
    recorder = None
    if recording:
        from ..recorder import RerunRecorder

        recorder = RerunRecorder(recording, SITE, "inspection")
    poses = TrueDisplacement(truth) if truth_out is not None else None
    observer = ObserverGroup(progress, recorder, poses)
    with rig:
        reference = capture_reference(rig, SITE, config, InspectionObserver())
        truth.set_lighting_epoch("inspection")
        if seed is not None:
            truth.disturb(seed)
        else:
            truth.go_to_start()
        result = run_inspection(rig, reference, policy, config, observer)
        if truth_out is not None:
            from acr.estimation.geometry import Pose
            from acr.estimation.metrics import points_from_depth

            T_world_ref = Pose.from_dict(reference.meta["true_T_world_cam"])
            X_ref = points_from_depth(rig.renderer.render(T_world_ref, "reference", seed=0).depth,
                                      rig.intrinsics, TRUTH_STEP_PX)
            truth_out["per_iteration"] = [true_displacement_px(X_ref, T_world_ref, T, rig.intrinsics)
                                          for T in poses.T_world_cam]
            truth_out["final"] = true_displacement_px(X_ref, T_world_ref, truth.T_world_cam(), rig.intrinsics)
    return result, "" if recorder is None else str(recorder.path)


def _settings(args: argparse.Namespace) -> tuple[PolicySettings, "InspectionConfig"]:
    """[policy] and [estimation] of --config; a --method other than the config's runs with that
    method's own defaults (the config's policy keys describe its own method)."""
    from ..config import load_config
    from ..procedures import inspection_config
    from ..profiles import profile_path

    cfg = load_config(args.config or profile_path(), env={})
    policy = cfg.policy
    if args.method is not None and args.method != policy.method:
        policy = PolicySettings(method=args.method)
    return policy, inspection_config(cfg)


def _cmd_run(args: argparse.Namespace) -> int:
    progress = None if args.json else _Progress(sys.stdout)
    policy, config = _settings(args)
    from acr.daemon.composition import resolve_scene       # a shipped scene name, as configs accept, or a file

    scene = resolve_scene(args.scene, Path.cwd())
    truth: dict = {}
    result, rec_path = run_sim(scene, policy, args.seed, recording=args.recording, progress=progress,
                               config=config, truth_out=truth)
    summary = _summary(result, truth)
    summary["recording"] = rec_path
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        err = "n/a" if result.final_error_mm is None else \
            f"{result.final_error_mm:.3f} mm, {result.final_error_deg:.4f} deg"
        print(f"{result.outcome.value}: {result.reason}")
        print(f"iterations {result.iterations}, final AFD {result.afd_px:.3f} px, final true error {err}, "
              f"true displacement {truth['final'][0]:.3f} px (max {truth['final'][1]:.3f}), "
              f"simulated time {result.sim_seconds:.1f} s, compute time {result.compute_seconds:.1f} s")
        if rec_path:
            print(f"recording {rec_path}")
    return exit_codes.OK if result.converged else exit_codes.NOT_CONVERGED


def register(subparsers) -> None:
    sim = subparsers.add_parser("sim", help="run the ACR loop on the digital twin")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    run = sim_sub.add_parser("run", help="capture a reference and run one inspection on a twin scene")
    run.add_argument("--scene", required=True,
                     help="a shipped scene name (e.g. ci_small, tune/corner_niche) or a scene TOML file (twin/SCENES.md)")
    run.add_argument("--method", choices=tuple(POLICIES), default=None,
                     help="ACR method (default: the config's [policy] method)")
    run.add_argument("--config", metavar="FILE", default=None,
                     help="daemon config whose [policy] and [estimation] to use (default: config/sim.toml)")
    run.add_argument("--seed", type=int, default=None,
                     help="seed of the twin's noise and of a random start disturbance (default: the scene's start)")
    run.add_argument("--json", action="store_true", help="one JSON object on stdout")
    run.add_argument("--recording", metavar="DIR", default=None,
                     help="write a Rerun .rrd recording of the inspection into DIR")
    run.set_defaults(func=_cmd_run)
    sim.set_defaults(func=lambda args: (sim.print_help(sys.stderr), 2)[1])
