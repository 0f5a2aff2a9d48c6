"""The paper's Table 1 on the twin: 5pt-ACR vs i2ACR (and any registered ACR method), with the
twin's TRUE image displacement beside AFD.

Scenes (``--split``): ``validation`` (default) or ``tune``: the unseen-site scenes of
twin/scenes/<split>/ (twin/scenes/SPLIT.md: report validation, tune on tune), each with its own
lights (``--lights varied``: reference vs inspection epoch; ``constant``: the reference light in
both) and its own true hand-eye unless ``--hand-eye-deg LO,HI --hand-eye-mm LO,HI`` draws one per
scene and run (seeded, uniform magnitudes, random directions). ``dev``: the project's own eight
sites derived from twin/scenes/ci_small.toml (texture seeds, hand-eye 2-4 deg / 25-80 mm, four
constant-light and four varied-light). Per scene and run: one reference capture (the daemon's
procedure, daemon/inspection.py), then for each method the same disturbed start (40 mm / 3 deg,
perturbation seed 1000 + run) and one inspection.

Measured per inspection: outcome, motions, AFD (the rig's metric), the TRUE image displacement
(estimation.metrics.image_displacement_px: mean reprojection shift of the reference's visible
surface, every 16th pixel of its true depth, between the reference pose and the pose reached,
per iteration and at the end), the loop's own bound of that displacement (the i2ACR stop
rule's evidence, estimation.acr_policy.MotionUncertainty.bound_px), true remaining error,
divergence, internal errors (an exception that is not the loop's typed FAILED outcome is caught
here and counted), and whether
"converged" was reported with a true displacement above 1 px. n = scenes x runs per row.

    .venv/bin/python benchmarks/table1.py --quick                  # 2 validation scenes x 1 run, 640x427
    .venv/bin/python benchmarks/table1.py --split validation --runs 2 --width 1280
    .venv/bin/python benchmarks/table1.py --split tune --methods i2acr
    .venv/bin/python benchmarks/table1.py --hand-eye-deg 5,10 --hand-eye-mm 100,150
    .venv/bin/python benchmarks/table1.py --split dev --lights constant,varied   # the 8 derived sites
    .venv/bin/python benchmarks/table1.py --afd-floor     # AFD at the exact pose, light changed

Writes benchmarks/results/table1[_<split>]/{table.md,results.json,convergence_*.png}.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acr.daemon.commands.sim import true_displacement_px  # noqa: E402
from acr.daemon.inspection import InspectionConfig, capture_reference, run_inspection  # noqa: E402
from acr.daemon.observer import InspectionObserver  # noqa: E402
from acr.drivers.rig import Frame  # noqa: E402
from acr.estimation.acr_policy import I2ACRConfig, I2ACRPolicy  # noqa: E402
from acr.estimation.policies import POLICIES, make_policy  # noqa: E402
from acr.daemon.hand_eye import KEPT_MIN_ROTATION_SIGMA_RAD, KEPT_MIN_TRANSLATION_SIGMA_M  # noqa: E402
from acr.estimation.geometry import Pose, R_to_rotvec, rotvec_to_R  # noqa: E402
from acr.estimation.hand_eye import HandEyeEstimate  # noqa: E402
from acr.estimation.metrics import image_displacement_px, points_from_depth  # noqa: E402
from acr.twin.render import Renderer  # noqa: E402
from acr.twin.scene import SPLITS, parse_scene, shipped_scene, shipped_scene_names  # noqa: E402
from acr.twin.twin_rig import TwinRig  # noqa: E402

BASE_SCENE = REPO / "twin" / "scenes" / "ci_small.toml"
OUT = REPO / "benchmarks" / "results" / "table1"
# "i2acr-he-stored": i2acr-he seeded with the X the preceding i2acr-he inspection of the same
# scene and run ended with (as the daemon keeps it): "X learned in a previous inspection".
STORED_HE, STORED_HE_BASE = "i2acr-he-stored", "i2acr-he"
METHODS = ("5pt-acr", "i2acr")          # the default; any name of estimation.policies.POLICIES works
# Site variations of the dev split: texture seed offset, hand-eye (rotvec deg, t mm), varied inspection light.
SITES = (
    (0, (1.5, -2.0, 0.8), (12.0, -25.0, 40.0), (3, 6.0)),
    (100, (-2.5, 1.0, 1.5), (60.0, 30.0, -20.0), (9, 5.0)),
    (200, (2.0, 2.0, -1.0), (-40.0, 50.0, 50.0), (1, 8.0)),
    (300, (-1.0, -3.0, -1.5), (30.0, -70.0, 45.0), (11, 6.5)),
)
PERTURB_MM, PERTURB_DEG = 40.0, 3.0
TRUTH_STEP_PX = 16                      # every 16th pixel of the reference's true depth
CONVERGED_MAX_PX = 1.0                  # issue 9: "converged" never with a true displacement above 1 px
CONVERGED_MAX_PX_17 = 0.5               # issue 17: ... above 0.5 px


def dev_scene_dicts(width: int, height: int, lights: tuple[str, ...]) -> list[tuple[str, str, dict, Path]]:
    """The eight sites derived from ci_small (four per light), interleaved constant / varied."""
    base = tomllib.loads(BASE_SCENE.read_text())
    out = {"constant": [], "varied": []}
    for light in ("constant", "varied"):
        for k, (seed_off, rv, t_mm, (direction, dist)) in enumerate(SITES):
            d = copy.deepcopy(base)
            d["scene"]["name"] = f"site{k}-{light}"
            d["camera"]["width"], d["camera"]["height"] = width, height
            for p in d["planes"] + d["objects"]:
                p["texture"]["seed"] = int(p["texture"]["seed"]) + seed_off
            d["hand_eye"] = {"rotvec_deg": list(rv), "t_mm": list(t_mm)}
            if light == "constant":
                d["lights"]["inspection"] = dict(d["lights"]["reference"])
            else:
                d["lights"]["inspection"] = {"direction": direction, "distance_m": dist, "ambient": 0.08}
            out[light].append((d["scene"]["name"], light, d, BASE_SCENE.parent))
    return [x for pair in zip(out["constant"], out["varied"]) for x in pair if x[1] in lights]


def split_scene_dicts(split: str, width: int, height: int, lights: tuple[str, ...]) -> list[tuple[str, str, dict, Path]]:
    """The scenes of one half (twin/scenes/<split>/) at width x height, once per light."""
    out = []
    for name in shipped_scene_names(split):
        path = shipped_scene(name)
        base = tomllib.loads(path.read_text())
        base["camera"]["width"], base["camera"]["height"] = width, height
        for light in lights:
            d = copy.deepcopy(base)
            if light == "constant":
                d["lights"]["inspection"] = dict(d["lights"]["reference"])
            out.append((f"{name}-{light}", light, d, path.parent))
    return out


def with_random_hand_eye(d: dict, seed: int, deg: tuple[float, float], mm: tuple[float, float]) -> dict:
    """The scene dict with a seeded true hand-eye: rotation angle uniform in deg, translation
    length uniform in mm, both about / along uniformly random directions."""
    rng = np.random.default_rng(seed)
    unit = lambda: (lambda v: v / np.linalg.norm(v))(rng.standard_normal(3))  # noqa: E731
    d = copy.deepcopy(d)
    d["hand_eye"] = {"rotvec_deg": (unit() * rng.uniform(*deg)).tolist(), "t_mm": (unit() * rng.uniform(*mm)).tolist()}
    return d


class TruthObserver(InspectionObserver):
    """Twin truth per iteration: the true camera pose when each iteration's image was taken."""

    def __init__(self, rig: TwinRig) -> None:
        self.rig = rig
        self.T_world_cam: list[Pose] = []

    def on_frame(self, role: str, frame: Frame) -> None:
        if role in ("iteration", "init"):          # "init" is the first iteration's image on the init route
            self.T_world_cam.append(self.rig.true_T_world_cam())


def displacement_px(X_ref: np.ndarray, T_world_ref: Pose, T_world_cur: Pose, intrinsics) -> float:
    """True image displacement of the reference points X_ref (reference camera frame) at T_world_cur."""
    T_cur_ref = T_world_cur.inverse() @ T_world_ref
    return image_displacement_px(X_ref, T_cur_ref.R, T_cur_ref.t, intrinsics)


def displacement_max_px(X_ref: np.ndarray, T_world_ref: Pose, T_world_cur: Pose, intrinsics) -> float:
    """The largest true image displacement of one reference point at T_world_cur."""
    return true_displacement_px(X_ref, T_world_ref, T_world_cur, intrinsics)[1]


def _policy(method: str, stop_px: float | None):
    if method == "i2acr" and stop_px is not None:
        return I2ACRPolicy(I2ACRConfig(stop_image_px=stop_px))
    return make_policy(method)


def run_one(scene, run: int, config: InspectionConfig, methods=METHODS, stop_px: float | None = None,
            renderer: Renderer | None = None) -> list[dict]:
    rig = TwinRig(scene, seed=run, renderer=renderer)
    reference = capture_reference(rig, scene.name, config, InspectionObserver())
    T_world_ref = Pose.from_dict(reference.meta["true_T_world_cam"])
    intr = scene.camera.intrinsics
    X_ref = points_from_depth(rig.renderer.render(T_world_ref, "reference", seed=0).depth, intr, TRUTH_STEP_PX)
    rows = []
    learned = None              # the X the i2acr-he inspection ended with, kept as the daemon keeps it
    for method in methods:
        rig.set_epoch("inspection")
        rig.disturb(1000 + run, translation_m=PERTURB_MM * 1e-3, rotation_rad=math.radians(PERTURB_DEG))
        start_px = displacement_px(X_ref, T_world_ref, rig.true_T_world_cam(), intr)
        truth = TruthObserver(rig)
        t0 = time.perf_counter()
        row = {"scene": scene.name, "run": run, "method": method, "start_displacement_px": start_px}
        try:
            policy = _policy(STORED_HE_BASE if method == STORED_HE else method, stop_px)
            if method == STORED_HE:
                if learned is None:
                    raise ValueError(f"{STORED_HE} needs {STORED_HE_BASE} before it in --methods, with a usable result")
                policy.seed_hand_eye(learned)
            res = run_inspection(rig, reference, policy, config, truth)
        except Exception as exc:        # noqa: BLE001 -- counted: the loop must end typed (issue 9 item 6)
            row.update({"outcome": "internal_error", "reason": f"{type(exc).__name__}: {exc}", "iterations": 0,
                        "afd_px": float("nan"), "sim_seconds": float("nan"), "compute_seconds": float("nan"),
                        "error_mm_per_iteration": [], "error_deg_per_iteration": [], "displacement_px_per_iteration": []})
            fin_mm, fin_deg = rig.true_error_to(T_world_ref)
        else:
            row.update({"outcome": res.outcome.value, "reason": res.reason, "iterations": res.iterations,
                        "afd_px": res.afd_px, "sim_seconds": res.sim_seconds, "compute_seconds": res.compute_seconds,
                        "error_mm_per_iteration": [r.true_error_mm for r in res.per_iteration],
                        "error_deg_per_iteration": [r.true_error_deg for r in res.per_iteration],
                        "displacement_px_per_iteration": [displacement_px(X_ref, T_world_ref, T, intr)
                                                          for T in truth.T_world_cam],
                        "true_displacement_max_px_per_iteration": [displacement_max_px(X_ref, T_world_ref, T, intr)
                                                                   for T in truth.T_world_cam],
                        "stage_per_iteration": [r.stage for r in res.per_iteration],
                        "compute_seconds_per_iteration": [r.compute_seconds for r in res.per_iteration],
                        "predicted_px_per_iteration": [r.displacement_px for r in res.per_iteration],
                        "predicted_sigma_px_per_iteration": [r.displacement_sigma_px for r in res.per_iteration],
                        "note_per_iteration": [r.note for r in res.per_iteration],
                        "bound_px_per_iteration": [r.displacement_bound_px for r in res.per_iteration],
                        "remaining_bound_px": res.remaining_bound_px})
            fin_mm, fin_deg = res.final_error_mm, res.final_error_deg
            if res.hand_eye is not None:
                row.update(hand_eye_row(res.hand_eye, scene.T_ee_cam))
                if method == STORED_HE_BASE:
                    learned = kept_hand_eye(res.hand_eye)
        row.update({"final_error_mm": fin_mm, "final_error_deg": fin_deg,
                    "true_error_mm": fin_mm, "true_error_deg": fin_deg,
                    "final_displacement_px": displacement_px(X_ref, T_world_ref, rig.true_T_world_cam(), intr),
                    "true_displacement_max_px": displacement_max_px(X_ref, T_world_ref, rig.true_T_world_cam(), intr),
                    "wall_seconds": time.perf_counter() - t0})
        row["true_displacement_px"] = row["final_displacement_px"]
        rows.append(row)
        print(f"{scene.name} run {run} {method}: {row['outcome']} motions={row['iterations']} AFD={row['afd_px']:.3f} "
              f"true disp={row['final_displacement_px']:.3f} px (start {start_px:.1f}) err={fin_mm:.3f} mm "
              f"{fin_deg:.4f} deg sim={row['sim_seconds']:.1f} s wall={row['wall_seconds']:.0f} s "
              f"{'' if row['outcome'] == 'converged' else '(' + row['reason'][:90] + ')'}", file=sys.stderr, flush=True)
    return rows


def hand_eye_row(he: dict, X_true: Pose) -> dict:
    """Per i2acr-he inspection: which X each motion used, and the final estimate's true error."""
    out = {"hand_eye_sources": [u["source"] for u in he["uses"]], "remounted": bool(he.get("remounted"))}
    if "final" in he:
        X = Pose.from_dict(he["final"]["X"])
        out.update(hand_eye_err_deg=math.degrees(float(np.linalg.norm(R_to_rotvec(X.R @ X_true.R.T)))),
                   hand_eye_err_mm=float(np.linalg.norm(X.t - X_true.t)) * 1e3,
                   hand_eye_sigma_deg=he["final"]["sigma_rot_deg"])
    return out


def kept_hand_eye(he: dict):
    """The estimate the daemon would store after this inspection (daemon/hand_eye.py), or None."""
    if not he.get("final_consistent") or not he["final"].get("n_motion_pairs"):
        return None
    est = HandEyeEstimate.from_dict(he["final"])
    floor = np.diag([KEPT_MIN_ROTATION_SIGMA_RAD ** 2] * 3 + [KEPT_MIN_TRANSLATION_SIGMA_M ** 2] * 3)
    return dataclasses.replace(est, cov=np.asarray(est.cov) + floor)


def _med(xs) -> float:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.median(xs)) if xs else float("nan")


def _worst(xs) -> float:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.max(xs)) if xs else float("nan")


def summarise(rows: list[dict], methods) -> list[dict]:
    out = []
    for light in ("constant", "varied"):
        for method in methods:
            rs = [r for r in rows if r["method"] == method and r["scene"].endswith(light)]
            if not rs:
                continue
            conv = [r for r in rs if r["outcome"] == "converged"]
            out.append({
                "light": light, "method": method, "n": len(rs), "converged": len(conv),
                "diverged": sum(r["outcome"] == "diverged" for r in rs),
                "failed": sum(r["outcome"] == "failed" for r in rs),
                "internal_errors": sum(r["outcome"] == "internal_error" for r in rs),
                "motions_mean": float(np.mean([r["iterations"] for r in rs])),
                "afd_median_px": _med(r["afd_px"] for r in rs),
                "disp_median_px": _med(r["final_displacement_px"] for r in rs),
                "disp_worst_px": _worst(r["final_displacement_px"] for r in rs),
                "err_median_mm": _med(r["final_error_mm"] for r in rs),
                "err_median_deg": _med(r["final_error_deg"] for r in rs),
                "err_worst_mm": _worst(r["final_error_mm"] for r in rs),
                "converged_above_1px": sum(r["final_displacement_px"] > CONVERGED_MAX_PX for r in conv),
                "converged_above_05px": sum(r["final_displacement_px"] > CONVERGED_MAX_PX_17 for r in conv),
                "disp_max_worst_px": _worst(r.get("true_displacement_max_px") for r in rs),
                "final_stage_seconds_median": _med(t for r in rs for t, st in zip(r.get("compute_seconds_per_iteration", []),
                                                                                  r.get("stage_per_iteration", []))
                                                   if st == "final"),
                # the loop's own bound of its remaining true displacement, and how often the truth exceeded it
                "bound_median_px": _med(r.get("remaining_bound_px") for r in rs),
                "above_bound": sum(r["final_displacement_px"] > r["remaining_bound_px"] for r in rs
                                   if np.isfinite(r.get("remaining_bound_px", math.nan))),
                "with_bound": sum(np.isfinite(r.get("remaining_bound_px", math.nan)) for r in rs),
                "sim_mean_s": float(np.nanmean([r["sim_seconds"] for r in rs])),
                "err_mean_mm": float(np.nanmean([r["final_error_mm"] for r in rs])),
                "he_err_median_deg": _med(r.get("hand_eye_err_deg") for r in rs),
                "he_err_median_mm": _med(r.get("hand_eye_err_mm") for r in rs),
            })
    return out


def table(summary: list[dict]) -> str:
    lines = ["| light | method | n | converged | diverged | failed | internal errors | motions (mean) | AFD median (px) | "
             "TRUE displacement median / worst (px) | true error median (mm / deg) | worst (mm) | "
             "\"converged\" with true displacement > 1 px / > 0.5 px | rig time mean (s) | true error mean (mm) | "
             "learned X true error median (deg / mm) | remaining bound median (px) | true displacement above the bound | "
             "worst single-point true displacement (px) | final-stage iteration compute median (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['light']} | {s['method']} | {s['n']} | {s['converged']} | {s['diverged']} | {s['failed']} | "
                     f"{s['internal_errors']} | {s['motions_mean']:.2f} | {s['afd_median_px']:.3f} | "
                     f"{s['disp_median_px']:.3f} / {s['disp_worst_px']:.3f} | {s['err_median_mm']:.2f} / "
                     f"{s['err_median_deg']:.4f} | {s['err_worst_mm']:.2f} | {s['converged_above_1px']} / {s['converged_above_05px']} of {s['converged']} | "
                     f"{s['sim_mean_s']:.1f} | {s['err_mean_mm']:.2f} | "
                     + ("-" if not math.isfinite(s['he_err_median_deg']) else
                        f"{s['he_err_median_deg']:.2f} / {s['he_err_median_mm']:.0f}")
                     + f" | {s['bound_median_px']:.3f} | {s['above_bound']} of {s['with_bound']} | "
                       f"{s['disp_max_worst_px']:.3f} | {s['final_stage_seconds_median']:.2f} |")
    return "\n".join(lines)


def per_scene_table(rows: list[dict]) -> str:
    lines = ["| scene | run | method | outcome | motions | AFD (px) | true displacement (px) | loop's bound (px) | "
             "true error (mm / deg) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['run']} | {r['method']} | {r['outcome']} | {r['iterations']} | {r['afd_px']:.3f} | "
                     f"{r['final_displacement_px']:.3f} | {r.get('remaining_bound_px', math.nan):.3f} | "
                     f"{r['final_error_mm']:.2f} / {r['final_error_deg']:.4f} |")
    return "\n".join(lines)


def plot(rows: list[dict], light: str, path: Path, key: str = "displacement_px_per_iteration",
         unit: str = "px", lo: float = -2.0, hi: float = 2.5) -> None:
    """One polyline per inspection of ``key`` per iteration, log scale (cv2)."""
    W, H, m = 900, 520, 60
    img = np.full((H, W, 3), 255, np.uint8)
    rs = [r for r in rows if r["scene"].endswith(light) and r[key]]
    max_it = max([len(r[key]) for r in rs] + [2])
    X = lambda i: int(m + (W - 2 * m) * i / (max_it - 1))  # noqa: E731
    Y = lambda e: int(H - m - (H - 2 * m) * (np.clip(math.log10(max(e, 1e-3)), lo, hi) - lo) / (hi - lo))  # noqa: E731
    cv2.rectangle(img, (m, m), (W - m, H - m), (0, 0, 0), 1)
    for p in range(int(lo), int(hi) + 1):
        cv2.line(img, (m, Y(10.0 ** p)), (W - m, Y(10.0 ** p)), (220, 220, 220), 1)
        cv2.putText(img, f"1e{p} {unit}", (2, Y(10.0 ** p) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for i in range(max_it):
        cv2.putText(img, str(i), (X(i) - 4, H - m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    palette = [(200, 90, 20), (40, 40, 220), (30, 150, 30), (150, 40, 150)]
    methods = sorted({r["method"] for r in rs})
    for r in rs:
        pts = np.array([[X(i), Y(e)] for i, e in enumerate(r[key]) if e is not None], np.int32)
        cv2.polylines(img, [pts], False, palette[methods.index(r["method"]) % len(palette)], 1, cv2.LINE_AA)
    legend = ", ".join(f"{['blue', 'red', 'green', 'purple'][i % 4]} {mth}" for i, mth in enumerate(methods))
    cv2.putText(img, f"{light} light: {key} ({legend})", (m, m - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def afd_floor(scenes) -> None:
    """AFD at the exact reference pose: light changed vs sensor noise only (no motion at all)."""
    from acr.estimation.metrics import afd

    print("| scene | AFD, same pose, light changed (px) | AFD, same pose, same light (px) |")
    print("|---|---|---|")
    for name, light, d, base_dir in scenes:
        if light != "varied":
            continue
        rig = TwinRig(parse_scene(d, source=name, base_dir=base_dir), seed=0)
        a = rig.capture().image
        rig.set_epoch("inspection")
        b = rig.capture().image
        rig.set_epoch("reference")
        c = rig.capture().image
        print(f"| {name} | {afd(a, b):.3f} | {afd(a, c):.3f} |", flush=True)


def _range(text: str | None, what: str, ap: argparse.ArgumentParser) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        ap.error(f"{what}: expected LO,HI (two numbers), got {text!r}")
    if not 0 <= lo <= hi:
        ap.error(f"{what}: expected 0 <= LO <= HI, got {text!r}")
    return lo, hi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=(*SPLITS, "dev"), default="validation",
                    help="scene half (twin/scenes/SPLIT.md) or the dev sites derived from ci_small")
    ap.add_argument("--quick", action="store_true", help="2 scenes x 1 run at 640x427 (a few minutes)")
    ap.add_argument("--scenes", type=int, default=None, help="only the first N scenes of the split")
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--width", type=int, default=1920, help="render width (height = 2/3 of it)")
    ap.add_argument("--lights", default=None, help="comma list of constant, varied (default: varied; dev: both)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--methods", default=",".join(METHODS), help="comma list of " + ", ".join(POLICIES))
    ap.add_argument("--stop-px", type=float, default=None, help="i2ACR stop_image_px (default: the policy's)")
    ap.add_argument("--hand-eye-deg", default=None, metavar="LO,HI", help="draw the true hand-eye rotation angle per scene and run")
    ap.add_argument("--hand-eye-mm", default=None, metavar="LO,HI", help="draw the true hand-eye translation length per scene and run")
    ap.add_argument("--afd-floor", action="store_true", help="only measure the AFD floor of the varied-light scenes")
    args = ap.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    if not methods or not set(methods) <= set(POLICIES) | {STORED_HE}:
        ap.error(f"--methods: unknown method in {args.methods!r} (known: {', '.join(POLICIES)})")
    he_deg, he_mm = _range(args.hand_eye_deg, "--hand-eye-deg", ap), _range(args.hand_eye_mm, "--hand-eye-mm", ap)
    if (he_deg is None) != (he_mm is None):
        ap.error("--hand-eye-deg and --hand-eye-mm go together")
    lights = tuple((args.lights or ("constant,varied" if args.split == "dev" else "varied")).split(","))
    if not set(lights) <= {"constant", "varied"}:
        ap.error(f"--lights: expected constant and/or varied, got {args.lights!r}")
    if args.quick:
        args.scenes, args.runs, args.width = args.scenes or 2, 1, 640
    height = 427 if args.width == 640 else int(round(args.width * 2 / 3))
    scenes = (dev_scene_dicts(args.width, height, lights) if args.split == "dev"
              else split_scene_dicts(args.split, args.width, height, lights))[:args.scenes]
    if args.afd_floor:
        afd_floor(scenes)
        return 0
    out = args.out or OUT.with_name(f"table1_{args.split}" + ("_quick" if args.quick else ""))
    out.mkdir(parents=True, exist_ok=True)
    config = InspectionConfig(afd_every_iteration=False)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for k, (name, light, d, base_dir) in enumerate(scenes):
        renderer = None
        for run in range(args.runs):
            dd = d if he_deg is None else with_random_hand_eye(d, 7919 * k + run, he_deg, he_mm)
            scene = parse_scene(dd, source=name, base_dir=base_dir)
            scene = dataclasses.replace(scene, name=name)
            renderer = renderer or Renderer(scene)       # textures built once per scene
            print(f"[{k + 1}/{len(scenes)}] {name} run {run + 1}/{args.runs} ({time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
            rows.extend(run_one(scene, run, config, methods, args.stop_px, renderer))
            (out / "results.json").write_text(json.dumps({"rows": rows}, indent=1, default=float))
    summary = summarise(rows, methods)
    md = table(summary)
    he = "each scene's own" if he_deg is None else f"drawn {he_deg[0]:g}-{he_deg[1]:g} deg / {he_mm[0]:g}-{he_mm[1]:g} mm"
    title = (f"Table 1 on the twin, split {args.split} ({len(scenes)} scene-lights x {args.runs} runs, "
             f"{args.width}x{height}, hand-eye {he}, start {PERTURB_MM:g} mm / {PERTURB_DEG:g} deg), "
             f"{time.perf_counter() - t0:.0f} s wall")
    (out / "table.md").write_text(f"{title}\n\n{md}\n\nPer inspection:\n\n{per_scene_table(rows)}\n")
    (out / "results.json").write_text(json.dumps({"title": title, "summary": summary, "rows": rows}, indent=1, default=float))
    for light in lights:
        plot(rows, light, out / f"convergence_{light}.png")
        plot(rows, light, out / f"error_mm_{light}.png", "error_mm_per_iteration", "mm")
    print(title)
    print(md)
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
