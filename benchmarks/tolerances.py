"""The errors the estimation tests' synthetic pairs give, over render seeds: what the tests'
tolerances stand on (tests/test_i2pe.py, tests/test_cli_estimate.py).

Each case is a test's pair (tests/planar_scene.py: the same scene, motion, light and size as the
test) rendered with ``--seeds`` pairs of noise seeds (the tests use seeds 1 and 2, the first
row); per case and method the worst and median error over the seeds. A test's bound is the worst
error here times a stated margin (in the test's comment).

    .venv/bin/python benchmarks/tolerances.py --seeds 8          # about 3 min on 2 idle cores
    .venv/bin/python benchmarks/tolerances.py --unit --seeds 50  # the point-geometry tests, seconds

``--unit``: the tests on exact point geometry with added noise (tests/test_homography_pose.py,
test_fusion.py, test_scale.py), their own helpers with ``--seeds`` generator seeds (the test's
own seed first).

Prints a markdown table; writes nothing.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from acr.estimation.features import extract_features  # noqa: E402
from acr.estimation.geometry import direction_error_deg, rotation_error_deg, rotvec_to_R  # noqa: E402
from acr.estimation.i2pe import estimate_pose  # noqa: E402
from acr.estimation.types import View  # noqa: E402
from planar_scene import building, default_intrinsics, light_from, render  # noqa: E402

# (name, width, height, scene, rotvec deg, t metres, current light, gain, gamma, planes: "labels"
# (the renderer's true labels), "fallback" (none: i2PE's fallback planes) or "aux" (true labels and
# the reference's aux image 50 mm aside, as test_aux_pair_gives_each_plane_its_normal))
CASES = (
    ("test_i2pe moved", 640, 427, 0, (0.6, -1.2, 0.3), (0.08, 0.01, 0.03), (0, 60), 1.0, 1.0, "labels"),
    ("test_i2pe moved, fallback planes", 640, 427, 0, (0.6, -1.2, 0.3), (0.08, 0.01, 0.03), (0, 60), 1.0, 1.0,
     "fallback"),
    ("test_i2pe moved, aux pair", 640, 427, 0, (0.6, -1.2, 0.3), (0.08, 0.01, 0.03), (0, 60), 1.0, 1.0, "aux"),
    ("test_i2pe pure rotation", 640, 427, 0, (0.02, -0.03, 0.01), (0.0, 0.0, 0.0), (0, 60), 1.0, 1.0, "labels"),
    ("test_i2pe light change", 640, 427, 0, (0.3, 0.8, 0.0), (0.05, 0.0, 0.02), (120, 40), 0.8, 1.2, "labels"),
    ("test_i2pe light change, fallback planes", 640, 427, 0, (0.3, 0.8, 0.0), (0.05, 0.0, 0.02), (120, 40),
     0.8, 1.2, "fallback"),
    ("test_cli_estimate (fallback planes)", 480, 320, 3, (0.4, -0.9, 0.2), (0.06, 0.01, 0.02), (0, 60), 1.0, 1.0,
     "fallback"),
)
METHODS = ("i2pe", "5pt", "deh")


def run_case(case: tuple, seeds: int, methods: tuple[str, ...] = METHODS) -> dict[str, list[tuple[float, float]]]:
    """{method: [(rotation error deg, direction error deg or nan), ...]} over the seeds."""
    _, w, h, scene_seed, rv, t, light, gain, gamma, planes = case
    labels = planes != "fallback"
    intr = default_intrinsics(w, h)
    scene = building(scene_seed)
    R, t = rotvec_to_R(np.radians(rv)), np.asarray(t, dtype=np.float64)
    out: dict[str, list[tuple[float, float]]] = {m: [] for m in methods}
    for k in range(seeds):
        a, la = render(scene, intr, np.eye(3), np.zeros(3), light_from(0, 60), seed=1 + 2 * k)
        b, lb = render(scene, intr, R, t, light_from(*light), gain=gain, gamma=gamma, seed=2 + 2 * k)
        ref = View(a, extract_features(a, intr), planes=la if labels else None)
        if planes == "aux":           # X_aux = X_ref - b, the test's aux image (its own noise seed)
            base = np.array([0.05, 0.0, 0.0])
            aux, _ = render(scene, intr, np.eye(3), -base, light_from(0, 60), seed=3 + 2 * k)
            ref = View(a, ref.features, aux=View(aux, extract_features(aux, intr)), aux_baseline=base, planes=la)
        cur = View(b, extract_features(b, intr), planes=lb if labels else None)
        for m in methods:
            pose = estimate_pose(ref, cur, intr, method=m)
            d = direction_error_deg(pose.t_cur_ref, t) if np.linalg.norm(t) > 0 and not pose.pure_rotation \
                else float("nan")
            out[m].append((rotation_error_deg(pose.R_cur_ref, R), d))
    return out


def unit_cases(seeds: int) -> dict[str, list[float]]:
    """{test: [error deg per seed]}: each test's scene from its own helper, generator seeds
    varied (the test's own seed first)."""
    from test_fusion import F as F_FUSION, _corr, _decomposition_seeds
    from test_homography_pose import _scene
    from test_scale import K as K_SCALE, synth

    from acr.estimation.fusion import rank_seeds, refine_joint
    from acr.estimation.homography_pose import decompose_homography, fit_homography
    from acr.estimation.scale import translation_direction_pure
    from test_homography_pose import K as K_HOMOGRAPHY

    out: dict[str, list[float]] = {}

    def add(name: str, value: float) -> None:
        out.setdefault(name, []).append(float(value))

    for k in range(seeds):
        rng = np.random.default_rng(4 + k)           # test_robust_fit_ignores_outliers...
        R, t, _, _, pr, pc = _scene(rng)
        pc_noisy = pc + rng.normal(0, 0.2, pc.shape)
        pc_noisy[:20] += rng.uniform(-80, 80, (20, 2))
        fit = fit_homography(pr, pc_noisy, 2.0)
        hyps = decompose_homography(fit.H_cur_ref, K_HOMOGRAPHY, pr[fit.inliers], pc_noisy[fit.inliers])
        best = min((h for h in hyps if h.visible), key=lambda h: rotation_error_deg(h.R_cur_ref, R))
        add("homography robust fit: rotation", rotation_error_deg(best.R_cur_ref, R))
        add("homography robust fit: t/d direction", direction_error_deg(best.t_over_d, t))

        rng = np.random.default_rng(0 + k)           # test_joint_refinement_recovers...
        R = rotvec_to_R(np.radians([0.7, -1.2, 0.3]))
        t = np.array([0.08, 0.01, 0.03])
        corr, _ = _corr(R, t, rng, noise_px=0.3)
        R0 = rotvec_to_R(np.radians([0.3, 0.2, -0.2])) @ R
        t0 = t / np.linalg.norm(t) + np.array([0.1, -0.1, 0.05])
        res = refine_joint(R0, t0 / np.linalg.norm(t0), corr, F_FUSION, 1.0)
        add("fusion joint refinement: rotation", rotation_error_deg(res.R_cur_ref, R))
        add("fusion joint refinement: direction", direction_error_deg(res.t_cur_ref, t))

        R, t, corr, seeds_, _ = _decomposition_seeds(2 + k)    # test_every_decomposition...
        ranking = rank_seeds(seeds_, corr, F_FUSION, 1.0)
        best = ranking.refined[ranking.best]
        add("fusion seed ranking: rotation", rotation_error_deg(best.R_cur_ref, R))
        add("fusion seed ranking: direction", direction_error_deg(best.t_cur_ref, t))

        rng = np.random.default_rng(8 + k)           # test_pure_translation_direction_and_sign
        pa, pb, _, t, _, _ = synth(500, rng, S=0.05, noise_px=0.5, outliers=0.2, R=np.eye(3),
                                   t=np.array([0.3, -0.9, 0.1]))
        t_est, _ = translation_direction_pure(pa, pb, K_SCALE)
        add("pure translation direction", np.degrees(np.arccos(np.clip(t_est @ t, -1, 1))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--unit", action="store_true", help="the point-geometry tests instead of the rendered pairs")
    ap.add_argument("--cases", default="", help="only the cases whose name contains this")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.unit:
        print(f"n = {args.seeds} generator seeds per test (the test's own seed first)\n")
        print("| test | error deg: test's seed | median | worst |")
        print("|---|---|---|---|")
        for name, e in unit_cases(args.seeds).items():
            print(f"| {name} | {e[0]:.4f} | {np.median(e):.4f} | {max(e):.4f} |")
        print(f"\n{time.perf_counter() - t0:.0f} s")
        return
    print(f"n = {args.seeds} seed pairs per case (seeds 1+2k, 2+2k; k = 0 is the tests' pair)\n")
    print("| case | method | rot err deg: seed 1/2 | median | worst | dir err deg: seed 1/2 | median | worst |")
    print("|---|---|---|---|---|---|---|---|")
    for case in (c for c in CASES if args.cases in c[0]):
        # the baselines use no planes: their rows would repeat the labelled pair's
        methods = METHODS if case[-1] == "labels" or case[0].startswith("test_cli") else ("i2pe",)
        for m, errs in run_case(case, args.seeds, methods).items():
            r, d = np.array([e[0] for e in errs]), np.array([e[1] for e in errs])
            dd = f"{d[0]:.3f} | {np.nanmedian(d):.3f} | {np.nanmax(d):.3f}" if np.isfinite(d).any() else "- | - | -"
            print(f"| {case[0]} | {m} | {r[0]:.4f} | {np.median(r):.4f} | {r.max():.4f} | {dd} |", flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
