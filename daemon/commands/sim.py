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

from estimation.policies import POLICIES, PolicySettings, make_policy
from estimation.geometry import R_to_rotvec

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


def _summary(result: InspectionResult) -> dict:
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
        "per_iteration": [r.to_json() for r in result.per_iteration],
        **({} if result.hand_eye is None else {"hand_eye": result.hand_eye}),
    })


def run_sim(scene: str | Path, policy_settings: PolicySettings | str, seed: int | None, *,
            recording: str | None = None, progress: InspectionObserver | None = None,
            config: "InspectionConfig | None" = None) -> tuple[InspectionResult, str]:
    """Reference capture + one inspection on a fresh twin rig (built by daemon.composition: [rig]
    type "twin"); returns (result, recording path). ``scene``: a shipped scene name or a .toml
    path. ``policy_settings``: a method name (its defaults) or a config's [policy]."""
    from daemon.composition import build_rig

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
    observer = ObserverGroup(progress, recorder)
    with rig:
        reference = capture_reference(rig, SITE, config, InspectionObserver())
        truth.set_lighting_epoch("inspection")
        if seed is not None:
            truth.disturb(seed)
        else:
            truth.go_to_start()
        result = run_inspection(rig, reference, policy, config, observer)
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
    from daemon.composition import resolve_scene       # a shipped scene name, as configs accept, or a file

    scene = resolve_scene(args.scene, Path.cwd())
    result, rec_path = run_sim(scene, policy, args.seed, recording=args.recording, progress=progress,
                               config=config)
    summary = _summary(result)
    summary["recording"] = rec_path
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        err = "n/a" if result.final_error_mm is None else \
            f"{result.final_error_mm:.3f} mm, {result.final_error_deg:.4f} deg"
        print(f"{result.outcome.value}: {result.reason}")
        print(f"iterations {result.iterations}, final AFD {result.afd_px:.3f} px, final true error {err}, "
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
