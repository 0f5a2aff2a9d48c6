"""Change detection (estimation/changes/): real FGCD pairs, the twin after a real inspection, time.

(a) FGCD (``$ACR_FGCD_DIR``, default ../shared/data/fgcd-dev; Feng et al., ICCV 2015, github
flybirdtian/FGCD-Dataset): per group, observation 1 is registered to observation 2 once (one
homography, the detector's own SIFT registration on the environment-light pair 1-1 / 2-1: the
camera did not move within an observation), then every one of the 7 x 7 lighting combinations
(1-i against 2-j) is compared and scored against GT.png inside mask.png (pixel F1). Baseline:
|grey difference| of the same registered pair with its best global threshold chosen on the
scored pair itself (ORACLE-tuned: an upper bound for that baseline). Parameters were tuned on
Db-1 and Db-2 only; Db-3..Db-5 are the validation half.
(b) twin: every scene of the given folders (with or without [[changes]]; ``--quick``: the first
two with changes); reference under the reference light, the rig disturbed to the scene's start
pose, acr's inspection procedure (i2acr) under the inspection light; the result's own change map
is scored against the true change mask at the final true pose (the inspection image rendered
with and without the scene's [[changes]], same light and noise; pixels that differ by >
TRUTH_LEVEL). F1 over true changes of >= 3 px (equivalent diameter; smaller ones are left out of
the scoring with a 2 px margin), false-alarm area = detected pixels farther than 2 px from any
true change, in % of the image; runs without a change map are counted. ``--diagnose``: what
limits F1: the warp the detector was given against the twin's true warp (residual px), F1 with
the true warp (ORACLE registration, same detector) and under stricter truth levels.
(c) time: detect_changes with the homography given (as in the daemon) and registering the pair
itself, 1920x1280 and 5760x3840 (an FGCD pair resized), and the whole `acr estimate changes`
command at 1920x1280 (with the package's bytecode, as installed); wall and CPU s with the load.

With ``--register pair`` each FGCD pair is registered by the detector itself (as `acr estimate
changes`: features, else dense, else identity; a pair without a map scores F1 0); the baseline
keeps the group's homography.

Usage: .venv/bin/python benchmarks/change_bench.py [--quick] [--fgcd] [--twin DIR ...] [--diagnose] [--time [--repeat N]] [--register pair]
(no part named: all three; --twin default twin/scenes/validation). Writes benchmarks/results/
change_bench.md and .json (change_bench_TAG.* with --tag) and change_bench_fgcd.png (reference, current, map, ground truth).
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
RESULTS = REPO / "benchmarks" / "results"
TUNE_GROUPS = ("Db-1", "Db-2")
VALIDATION_GROUPS = ("Db-3", "Db-4", "Db-5")

# A pixel of the true change mask differs by more than this (8-bit levels, any channel) between
# the renders with and without the changes (same pose, light and noise: only the change differs).
TRUTH_LEVEL = 3
MIN_CHANGE_PX = 3.0
MARGIN_PX = 2


def package_folders() -> tuple[str, ...]:
    """The package's folders as setup.py lists them (its LAYERS: the one owner of that list)."""
    for node in ast.parse((REPO / "setup.py").read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "LAYERS" for t in node.targets):
            return tuple(ast.literal_eval(node.value))
    raise SystemExit("setup.py: no LAYERS")


def fgcd_dir() -> Path:
    return Path(os.environ.get("ACR_FGCD_DIR", REPO / ".." / "shared" / "data" / "fgcd-dev"))


def f1(pred: np.ndarray, truth: np.ndarray) -> float:
    tp = int((pred & truth).sum())
    return 2 * tp / max(1, int(pred.sum()) + int(truth.sum()))


def best_threshold_f1(score: np.ndarray, truth: np.ndarray) -> float:
    """F1 at the best global threshold of ``score`` (chosen on this very pair: oracle)."""
    o = np.argsort(-score, kind="stable")
    t = truth[o]
    tp = np.cumsum(t)
    return float(np.max(2 * tp / (np.arange(1, t.size + 1) + t.sum())))


# The chromaticity-difference peer's one global threshold, chosen on the tune half (Db-1, Db-2,
# n = 98: mean F1 0.446 at 0.19, over 0.05-0.6 in steps of 0.01) and applied unchanged elsewhere.
PEER_CHROMA_THRESHOLD = 0.19


def _ssim(a: np.ndarray, b: np.ndarray, sigma: float = 3.0) -> np.ndarray:
    """Per-pixel SSIM of two grey float32 images (Wang et al. 2004, Gaussian window)."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    g = lambda x: cv2.GaussianBlur(x, (0, 0), sigma)
    ma, mb = g(a), g(b)
    va, vb, cab = g(a * a) - ma * ma, g(b * b) - mb * mb, g(a * b) - ma * mb
    return ((2 * ma * mb + c1) * (2 * cab + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))


def peer_scores(ref_in_cur: np.ndarray, cur: np.ndarray) -> dict[str, np.ndarray]:
    """Change scores a user would try before ours, on the same registered pair: the grey absolute
    difference (the issue's baseline), 1 - SSIM (sigma 3 px) and the chromaticity difference
    (L1 of (b, g, r) / (b + g + r), smoothed by sigma 2 px: blind to shading and shadows)."""
    r, c = ref_in_cur.astype(np.float32), cur.astype(np.float32)
    gr, gc = r.mean(axis=2), c.mean(axis=2)
    chroma = lambda x: x / np.maximum(x.sum(axis=2, keepdims=True), 10.0)
    return {"absdiff": np.abs(gr - gc), "ssim": 1.0 - _ssim(gr, gc),
            "chroma": cv2.GaussianBlur(np.abs(chroma(r) - chroma(c)).sum(axis=2), (0, 0), 2.0)}


def peer_row(ref_in_cur: np.ndarray, cur: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """The peers' F1 inside ``valid``: each at its ORACLE threshold (best for this very pair), and
    the chromaticity peer at its tune-half threshold (what a user could actually run)."""
    sc = peer_scores(ref_in_cur, cur)
    return {"baseline_oracle_f1": best_threshold_f1(sc["absdiff"][valid], gt[valid]),
            "peer_ssim_oracle_f1": best_threshold_f1(sc["ssim"][valid], gt[valid]),
            "peer_chroma_oracle_f1": best_threshold_f1(sc["chroma"][valid], gt[valid]),
            "peer_chroma_f1": f1(sc["chroma"][valid] >= PEER_CHROMA_THRESHOLD, gt[valid])}


def _pair_registration(ref: np.ndarray, cur: np.ndarray, feats: dict, ref_name: str, cur_name: str) -> dict:
    """The detector's own registration of one pair (what detect_changes does without geometry),
    with each image's features extracted once per group: keyword arguments for detect_changes."""
    from acr.estimation import changes
    from acr.estimation.features import FeatureConfig, extract_features

    for name, img in ((ref_name, ref), (cur_name, cur)):
        if name not in feats:
            feats[name] = extract_features(img, None, FeatureConfig())
    if hasattr(changes, "register"):
        return {"registration": changes.register(ref, cur, feats[ref_name], feats[cur_name])}
    return {"H_cur_ref": changes.register_homography(ref, cur, feats[ref_name], feats[cur_name])}   # main before #22


def run_fgcd(groups: list[str], combos: list[tuple[int, int]], register: str = "group") -> dict:
    """``register`` "group": every pair of a group uses the group's homography (1-1 / 2-1);
    "pair": the detector registers each pair itself, as `acr estimate changes` does."""
    from acr.estimation.changes import detect_changes, register_homography
    from acr.estimation.errors import EstimationError

    d = fgcd_dir()
    rows, grid = [], []
    for g in groups:
        gd = d / g
        gt = cv2.imread(str(gd / "GT.png"), cv2.IMREAD_GRAYSCALE) > 127
        mask = cv2.imread(str(gd / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
        H = register_homography(cv2.imread(str(gd / "1-1.png")), cv2.imread(str(gd / "2-1.png")))
        feats: dict[str, object] = {}
        for i, j in combos:
            ref, cur = cv2.imread(str(gd / f"1-{i}.png")), cv2.imread(str(gd / f"2-{j}.png"))
            try:
                if register == "group":
                    res = detect_changes(ref, cur, H_cur_ref=H)
                else:
                    res = detect_changes(ref, cur, **_pair_registration(ref, cur, feats, f"1-{i}", f"2-{j}"))
            except EstimationError as exc:      # no map: F1 0, counted
                res = None
                note = f"{type(exc).__name__}: {exc}"
            valid = mask & (cv2.warpPerspective(np.full(ref.shape[:2], 255, np.uint8), H,
                                                (cur.shape[1], cur.shape[0]), flags=cv2.INTER_NEAREST) > 0)
            if res is None:
                ref_group = cv2.warpPerspective(ref, H, (cur.shape[1], cur.shape[0]))
                rows.append({"group": g, "ref_light": i, "cur_light": j, "f1": 0.0,
                             **peer_row(ref_group, cur, gt, valid), "seconds": float("nan"),
                             "registration": "none", "note": note})
                print(f"  FGCD {g} 1-{i} vs 2-{j}: NO MAP ({note})", flush=True)
                continue
            if register == "pair":       # the baseline keeps the group's registration (always found)
                ref_group = cv2.warpPerspective(ref, H, (cur.shape[1], cur.shape[0]), flags=cv2.INTER_LINEAR,
                                                borderMode=cv2.BORDER_REPLICATE)
            else:
                ref_group = res.ref_aligned
            ours = f1(res.changed[valid], gt[valid])
            # False alarms: detected outside the ground truth, % of the scored area (beside the
            # detector's stated rate, which bounds the unchanged pixels above its base threshold).
            fa_pct = 100.0 * float((res.changed & valid & ~gt).sum()) / max(1, int(valid.sum()))
            noise = res.diagnostics.get("noise", {})
            reg = getattr(res, "registration", None)        # None: a detector before registration was reported
            reg_name = reg.method.value if reg is not None else ("given" if register == "group" else "features")
            reg_conf = reg.confidence if reg is not None else float("nan")
            peers = peer_row(ref_group, cur, gt, valid)
            base = peers["baseline_oracle_f1"]
            rows.append({"group": g, "ref_light": i, "cur_light": j, "f1": ours, **peers,
                         "seconds": res.seconds, "registration": reg_name, "registration_confidence": reg_conf,
                         "false_alarm_pct": fa_pct, "stated_rate_pct": 100.0 * noise.get("false_alarm_rate", float("nan")),
                         "evidence_threshold": noise.get("evidence_threshold", float("nan"))})
            if (i, j) in ((1, 4), (3, 6)):
                grid.append((g, i, j, ref, cur, res.changed, gt))
            print(f"  FGCD {g} 1-{i} vs 2-{j}: F1 {ours:.3f}, baseline (oracle threshold) {base:.3f}, registration "
                  f"{reg_name} ({reg_conf:.2f}), false alarms {fa_pct:.2f} %", flush=True)
    if grid:
        _grid_png(grid)
    return {"rows": rows}


def _grid_png(items) -> None:
    tiles = []
    for g, i, j, ref, cur, cmap, gt in items:
        h = 240
        row = []
        for img in (ref, cur, cmap, gt):
            im = img if img.ndim == 3 else cv2.cvtColor(img.astype(np.uint8) * 255, cv2.COLOR_GRAY2BGR)
            im = cv2.resize(im, (round(im.shape[1] * h / im.shape[0]), h), interpolation=cv2.INTER_AREA)
            row.append(im)
        strip = np.hstack(row)
        cv2.putText(strip, f"{g} 1-{i} / 2-{j}: reference, current, change map, ground truth", (6, 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1, cv2.LINE_AA)
        tiles.append(strip)
    RESULTS.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(RESULTS / "change_bench_fgcd.png"), np.vstack(tiles))


def summarise_fgcd(rows: list[dict]) -> tuple[list[str], dict]:
    lines = ["| half | groups | n pairs | F1 ours (mean) | F1 baseline, oracle threshold (mean) | ratio | "
             "pairs with ratio >= 2 | no map | registered densely / identity |", "|---|---|---|---|---|---|---|---|---|"]
    summary = {}
    for half, groups in (("tune", TUNE_GROUPS), ("validation", VALIDATION_GROUPS)):
        sel = [r for r in rows if r["group"] in groups]
        if not sel:
            continue
        ours = float(np.mean([r["f1"] for r in sel]))
        base = float(np.mean([r["baseline_oracle_f1"] for r in sel]))
        n2 = sum(r["f1"] >= 2 * r["baseline_oracle_f1"] for r in sel)
        summary[half] = {"n": len(sel), "f1": ours, "baseline_oracle_f1": base, "ratio": ours / max(base, 1e-9),
                         "pairs_ratio_ge_2": n2}
        nomap = sum(r.get("registration") == "none" for r in sel)
        dense = sum(r.get("registration") == "dense" for r in sel)
        ident = sum(r.get("registration") == "identity" for r in sel)
        summary[half].update(no_map=nomap, dense=dense, identity=ident)
        lines.append(f"| {half} | {', '.join(g for g in groups if any(r['group'] == g for r in sel))} | {len(sel)} | "
                     f"{ours:.3f} | {base:.3f} | {ours / max(base, 1e-9):.2f}x | {n2} / {len(sel)} | {nomap} | "
                     f"{dense} / {ident} |")
    lines += ["", "| group | n pairs | F1 ours | F1 baseline (oracle) | ratio | no map | false alarms % of mask "
              "(mean, max) | stated rate % |", "|---|---|---|---|---|---|---|---|"]
    for g in sorted({r["group"] for r in rows}):
        sel = [r for r in rows if r["group"] == g]
        ours = float(np.mean([r["f1"] for r in sel]))
        base = float(np.mean([r["baseline_oracle_f1"] for r in sel]))
        fa = [r["false_alarm_pct"] for r in sel if np.isfinite(r.get("false_alarm_pct", float("nan")))]
        summary[g] = {"n": len(sel), "f1": ours, "baseline_oracle_f1": base, "ratio": ours / max(base, 1e-9),
                      "false_alarm_pct_mean": float(np.mean(fa)) if fa else float("nan")}
        stated = sorted({round(r["stated_rate_pct"], 4) for r in sel if np.isfinite(r.get("stated_rate_pct", float("nan")))})
        lines.append(f"| {g} | {len(sel)} | {ours:.3f} | {base:.3f} | {ours / max(base, 1e-9):.2f}x | "
                     f"{sum(r.get('registration') == 'none' for r in sel)} | "
                     + (f"{np.mean(fa):.2f}, {max(fa):.2f}" if fa else "-") + f" | {', '.join(map(str, stated)) or '-'} |")
    lines += ["", "Peers on the same pairs (each registered with its group's homography; ORACLE: the threshold "
              "best for each pair, chosen with its ground truth; the chromaticity peer also at one threshold "
              f"chosen on the tune half, {PEER_CHROMA_THRESHOLD}):", "",
              "| groups | n pairs | F1 ours | abs. difference (oracle) | 1 - SSIM (oracle) | chromaticity (oracle) | "
              "chromaticity (tune threshold) | ours / strongest oracle peer |", "|---|---|---|---|---|---|---|---|"]
    peer_keys = ("baseline_oracle_f1", "peer_ssim_oracle_f1", "peer_chroma_oracle_f1")
    for name, groups in [("tune", TUNE_GROUPS), ("validation", VALIDATION_GROUPS)] + [
            (g, (g,)) for g in sorted({r["group"] for r in rows})]:
        sel = [r for r in rows if r["group"] in groups and "peer_chroma_f1" in r]
        if not sel:
            continue
        m = {k: float(np.mean([r[k] for r in sel])) for k in ("f1", "peer_chroma_f1") + peer_keys}
        strongest = max(m[k] for k in peer_keys)
        lines.append(f"| {name} | {len(sel)} | {m['f1']:.3f} | " + " | ".join(f"{m[k]:.3f}" for k in peer_keys)
                     + f" | {m['peer_chroma_f1']:.3f} | {m['f1'] / max(strongest, 1e-9):.2f}x |")
        summary.setdefault(name, {}).update({k: m[k] for k in ("peer_chroma_f1",) + peer_keys[1:]})
    lines += ["", "Per lighting combination (validation half, mean over its groups; ref light i rows, cur light j "
              "columns; ours / baseline-oracle):", "",
              "| i \\ j | " + " | ".join(str(j) for j in range(1, 8)) + " |", "|---" * 8 + "|"]
    val = [r for r in rows if r["group"] in VALIDATION_GROUPS]
    for i in range(1, 8):
        cells = []
        for j in range(1, 8):
            s = [r for r in val if r["ref_light"] == i and r["cur_light"] == j]
            cells.append("-" if not s else f"{np.mean([r['f1'] for r in s]):.2f} / "
                                           f"{np.mean([r['baseline_oracle_f1'] for r in s]):.2f}")
        lines.append(f"| {i} | " + " | ".join(cells) + " |")
    return lines, summary


def change_renders(renderer, T_world_cam, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inspection renders with and without the changes and their per-pixel difference level."""
    a = renderer.render(T_world_cam, "inspection", seed, changed=True).image
    b = renderer.render(T_world_cam, "inspection", seed, changed=False).image
    d = cv2.absdiff(a, b)
    return a, b, (d.max(axis=2) if d.ndim == 3 else d)


def true_change_mask(renderer, T_world_cam, seed: int) -> np.ndarray:
    return change_renders(renderer, T_world_cam, seed)[2] > TRUTH_LEVEL


def score_twin(pred: np.ndarray, truth: np.ndarray, unscored: np.ndarray | None = None) -> dict:
    """F1 over true changes >= MIN_CHANGE_PX (smaller ones and their margin not scored, nor the
    pixels of ``unscored``) and the false-alarm area (detections farther than MARGIN_PX from any
    true change)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(truth.astype(np.uint8), connectivity=8)
    diam = np.sqrt(4 * stats[:, cv2.CC_STAT_AREA] / np.pi)
    big = (diam >= MIN_CHANGE_PX)
    big[0] = False
    k = np.ones((2 * MARGIN_PX + 1, 2 * MARGIN_PX + 1), np.uint8)
    small_zone = cv2.dilate((truth & ~big[lab]).astype(np.uint8), k) > 0
    t = big[lab]
    scored = ~(small_zone & ~t)
    if unscored is not None:
        # A true change mostly outside what is scored is left out whole (not a speck of it).
        hidden = np.bincount(lab[unscored & (lab > 0)], minlength=n) > 0.5 * stats[:, cv2.CC_STAT_AREA]
        unscored = unscored | (hidden[lab] & (lab > 0))
        scored &= ~unscored
        t = t & ~unscored
    near = cv2.dilate(truth.astype(np.uint8), k) > 0
    return {"f1": f1(pred[scored], t[scored]) if t.any() else float("nan"),
            "false_alarm_pct": 100.0 * float((pred & ~near).mean()), "true_changes": int(big.sum()),
            "true_px": int(t.sum()), "detected_px": int(pred.sum())}


def _rendered_depth_warp(renderer, intr, T_world_src, epoch: str, T_world_dst, **kw):
    """The true warp of the ``src`` camera's pixels into the ``dst`` camera, from the depth of the
    render at ``T_world_src`` under ``epoch`` (nan on background) and the true relative pose."""
    from acr.estimation.changes.align import depth_warp

    depth = renderer.render(T_world_src, epoch, 0).depth.astype(np.float64)
    depth[~np.isfinite(depth)] = np.nan
    T_dst_src = T_world_dst.inverse() @ T_world_src
    return depth_warp(depth, 1.0, intr, T_dst_src.R, T_dst_src.t, **kw)


def true_backward_map(renderer, intr, T_world_ref, T_world_cur) -> tuple[np.ndarray, np.ndarray]:
    """(x_ref, y_ref) full-res reference pixel of every current pixel, from the current render's
    depth at the true pose (nan on background): the twin's true warp (occlusions ignored)."""
    dw = _rendered_depth_warp(renderer, intr, T_world_cur, "inspection", T_world_ref)   # current -> reference pixels
    return dw.x_cur, dw.y_cur


def oracle_dense_warp(renderer, intr, T_world_ref, T_world_cur):
    """ORACLE: the true forward warp from the reference render's depth and the true relative pose."""
    return _rendered_depth_warp(renderer, intr, T_world_ref, "reference", T_world_cur, source="oracle")


def used_backward_map(ref_shape, cur_shape, kw: dict) -> tuple[np.ndarray, np.ndarray]:
    """The reference pixel the detector compared with each current pixel (full res): the
    geometry it was given, applied to images of the reference's own coordinates."""
    from acr.estimation.changes.align import align

    h, w = ref_shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    H = kw["registration"].H_cur_ref if kw.get("registration") is not None else kw["H_cur_ref"]
    out = []
    for c in (xs, ys):
        al = align(c, cur_shape, 1.0, H, kw.get("ref_planes"), kw.get("plane_warps", ()), kw.get("dense_warp"))
        out.append(np.where(al.valid & ~al.border, al.ref_in_cur, np.nan))
    return out[0], out[1]


def _residual_stats(used, true, where: np.ndarray) -> dict:
    d = np.hypot(used[0] - true[0], used[1] - true[1])
    d = d[where & np.isfinite(d)]
    if d.size == 0:
        return {"median_px": float("nan"), "p90_px": float("nan"), "max_px": float("nan")}
    return {"median_px": float(np.median(d)), "p90_px": float(np.percentile(d, 90)), "max_px": float(d.max())}


def diagnose_twin(rig, result, recorded: dict, T_world_ref, seed: int) -> dict:
    """What limits F1: the warp's residual against the twin's true warp (px, full res; over the
    comparable pixels and over the true changes), F1 with the true warp (ORACLE registration,
    same detector), and F1 under stricter truth definitions (TRUTH_LEVEL 6, 10)."""
    from acr.estimation.changes import detect_changes

    renderer, intr = rig.renderer, rig.intrinsics
    T_cur = rig.true_T_world_cam()
    args, kw = recorded["args"], dict(recorded["kwargs"])
    ref, cur = args[0], args[1]
    true = true_backward_map(renderer, intr, T_world_ref, T_cur)
    used = used_backward_map(ref.shape[:2], cur.shape[:2], kw)
    res = recorded["result"]
    a, b, dlev = change_renders(renderer, T_cur, seed + 1000)
    truth = dlev > TRUTH_LEVEL
    out = {"residual_comparable": _residual_stats(used, true, res.comparable),
           "residual_changes": _residual_stats(used, true, truth & res.comparable),
           "changes_comparable_fraction": float((truth & res.comparable).sum() / max(1, truth.sum()))}
    if kw.get("dense_warp") is not None:       # what the plane warps / global homography alone leave
        planes = used_backward_map(ref.shape[:2], cur.shape[:2], {**kw, "dense_warp": None})
        out["residual_comparable_without_depth_warp"] = _residual_stats(planes, true, res.comparable)
    # A change the sensor cannot show (clipped, or in a shadow core below DARK in either render)
    # is not scored (neither found nor missed), as the small changes' margin; a change mostly
    # hidden is left out whole.
    from acr.estimation.changes.detect import DARK, SATURATED      # what the sensor can show

    def shown(img):
        g = img if img.ndim == 2 else img.mean(axis=2)
        top = img if img.ndim == 2 else img.max(axis=2)
        return (g >= DARK) & (top < SATURATED)
    hidden = truth & ~(shown(a) & shown(b))
    out["changes_shown_fraction"] = float(1.0 - hidden.sum() / max(1, truth.sum()))
    kw_o = {**kw, "dense_warp": oracle_dense_warp(renderer, intr, T_world_ref, T_cur)}
    res_o = detect_changes(ref, cur, **kw_o)
    out["oracle_warp"] = score_twin(res_o.changed, truth)
    out["truth_shown"] = {"used": score_twin(result.change_map, truth, hidden),
                          "oracle_warp": score_twin(res_o.changed, truth, hidden)}
    for level in (6, 10):
        t2 = dlev > level
        out[f"truth_level_{level}"] = {"used": score_twin(result.change_map, t2), "oracle_warp": score_twin(res_o.changed, t2)}
    return out


def run_twin(folders: list[str], seed: int, diagnose: bool = False, quick: bool = False,
             only: tuple[str, ...] = (), bracket_clipped_frac: float | None = None) -> list[dict]:
    """Every scene of the folders (``quick``: the first two with changes); scenes without
    [[changes]] are run too (their change map must exist; F1 undefined, false alarms scored).
    ``bracket_clipped_frac``: InspectionConfig's (None: its default; 1: no bracket)."""
    from acr.daemon import inspection as insp
    from acr.estimation.errors import EstimationError
    from acr.daemon.inspection import InspectionConfig, capture_reference, run_inspection
    from acr.daemon.observer import InspectionObserver
    from acr.estimation.policies import make_policy
    from acr.twin.scene import load_scene
    from acr.twin.twin_rig import TwinRig

    rows = []
    recorded: dict = {}
    detect = insp.detect_changes

    def recording_detect(*args, **kwargs):         # the geometry the daemon gave the detector
        recorded.update(args=args, kwargs=kwargs, result=detect(*args, **kwargs))
        return recorded["result"]

    for folder in folders:
        paths = sorted(Path(folder).glob("*.toml"))
        if quick:
            paths = [p for p in paths if load_scene(p).changes][:2]
        for path in paths:
            if only and path.stem not in only:
                continue
            scene = load_scene(path)
            t0 = time.perf_counter()
            rig = TwinRig(scene, seed=seed)
            recorded.clear()
            with rig:
                config = InspectionConfig() if bracket_clipped_frac is None else \
                    InspectionConfig(bracket_clipped_frac=bracket_clipped_frac)
                T_world_ref = rig.true_T_world_cam()
                try:
                    reference = capture_reference(rig, "bench", config, InspectionObserver())
                except EstimationError as exc:     # the daemon refuses such a reference the same way
                    row = {"scene": path.stem, "folder": Path(folder).name, "outcome": "reference refused",
                           "reason": str(exc), "has_changes": bool(scene.changes), "f1": float("nan"),
                           "false_alarm_pct": float("nan"), "note": "no reference", "wall_s": time.perf_counter() - t0}
                    print(f"  twin {row['folder']}/{row['scene']}: reference refused ({exc})", flush=True)
                    rows.append(row)
                    continue
                rig.set_epoch("inspection")
                rig.go_to_start_pose()
                insp.detect_changes = recording_detect
                try:
                    result = run_inspection(rig, reference, make_policy("i2acr"), config, InspectionObserver())
                finally:
                    insp.detect_changes = detect
                row = {"scene": path.stem, "folder": Path(folder).name, "outcome": result.outcome.value,
                       "reason": result.reason, "sim_seconds": result.sim_seconds,
                       "final_error_mm": result.final_error_mm, "iterations": result.iterations,
                       "has_changes": bool(scene.changes)}
                if result.change_map is None:
                    row.update(f1=float("nan"), false_alarm_pct=float("nan"), note="no change map")
                else:
                    truth = true_change_mask(rig.renderer, rig.true_T_world_cam(), seed + 1000)
                    row.update(score_twin(result.change_map, truth))
                    row["regions"] = result.changes["n_regions"]
                    row["detector_seconds"] = result.changes["seconds"]
                    row["registration"] = result.changes.get("registration")
                    row["bracket"] = result.changes.get("bracket")
                    row["reference_bracket"] = reference.meta.get("bracket")
                    if recorded and ((row["bracket"] or {}).get("fused") or reference.change_image is not None):
                        # paired: the same final image and geometry mapped without either bracket
                        single = detect(reference.image, result.final_image, **recorded["kwargs"])
                        row["single_exposure"] = score_twin(single.changed, truth)
                    row["dense_warp_fraction"] = recorded["result"].diagnostics.get("dense_warp_fraction") if recorded else None
                    if diagnose and recorded:
                        row["diagnosis"] = diagnose_twin(rig, result, recorded, T_world_ref, seed)
            row["wall_s"] = time.perf_counter() - t0
            print(f"  twin {row['folder']}/{row['scene']}: {row['outcome']} ({row['reason'][:120]}), F1 {row.get('f1', float('nan')):.3f}, "
                  f"false alarms {row.get('false_alarm_pct', float('nan')):.3f} %, "
                  f"{row.get('true_changes', 0)} true changes, {row['wall_s']:.0f} s", flush=True)
            for key in ("reference_bracket", "bracket"):
                if row.get(key):
                    print(f"    {key}: " + json.dumps(row[key]), flush=True)
            if "single_exposure" in row:
                print(f"    the same final image unbracketed: F1 {row['single_exposure']['f1']:.3f}, false alarms "
                      f"{row['single_exposure']['false_alarm_pct']:.3f} %", flush=True)
            if "diagnosis" in row:
                print("    " + json.dumps(row["diagnosis"], default=float), flush=True)
            rows.append(row)
    return rows


def _time_row(size: str, mode: str, walls: list[float], cpus: list[float], loads: list[float]) -> dict:
    row = {"size": size, "mode": mode, "wall_s": float(np.median(walls)), "wall_min_s": float(min(walls)),
           "wall_max_s": float(max(walls)), "cpu_s": float(np.median(cpus)), "n": len(walls),
           "load": float(np.median(loads)), "load_min": float(min(loads)), "load_max": float(max(loads))}
    print(f"  time {size} {mode}: wall {row['wall_s']:.2f} s (min {row['wall_min_s']:.2f}, max {row['wall_max_s']:.2f}), "
          f"CPU {row['cpu_s']:.2f} s, n = {row['n']} (load {row['load_min']:.1f}-{row['load_max']:.1f})", flush=True)
    return row


def run_time(repeat: int) -> list[dict]:
    """detect_changes with the homography given (as in the daemon) and registering the pair
    itself (as `acr estimate changes`), and the whole command (Python's start, PNG reading and
    writing included) at 1920x1280; 5760x3840 in process only (at most 3 runs). Median, min and
    max wall and median CPU s (user + system) of n, with the 1-minute load at each run."""
    import compileall
    import resource
    import subprocess
    import tempfile

    from acr.estimation.changes import detect_changes, register_homography

    d = fgcd_dir() / "Db-3"
    ref0, cur0 = cv2.imread(str(d / "1-1.png")), cv2.imread(str(d / "2-4.png"))
    rows = []
    for w, h in ((1920, 1280), (5760, 3840)):
        ref = cv2.resize(ref0, (w, h), interpolation=cv2.INTER_CUBIC)
        cur = cv2.resize(cur0, (w, h), interpolation=cv2.INTER_CUBIC)
        H = register_homography(ref, cur)
        for mode in ("homography given", "registered by the detector"):
            walls, cpus, loads = [], [], []
            for _ in range(repeat if w == 1920 else min(repeat, 3)):
                loads.append(os.getloadavg()[0])
                t0, c0 = time.perf_counter(), time.process_time()
                detect_changes(ref, cur, H_cur_ref=H if mode == "homography given" else None)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            rows.append(_time_row(f"{w}x{h}", mode, walls, cpus, loads))
        if w != 1920:
            continue
        # The command as installed: pip writes the package's bytecode at install; an editable
        # tree under PYTHONDONTWRITEBYTECODE=1 (this machine) would compile ~25 modules at every
        # start (~0.2 CPU s). Written into the tree's git-ignored __pycache__ folders.
        for layer in package_folders():
            compileall.compile_dir(str(REPO / layer), quiet=1)
        with tempfile.TemporaryDirectory() as tmp:
            cv2.imwrite(f"{tmp}/ref.png", ref)
            cv2.imwrite(f"{tmp}/cur.png", cur)
            acr = Path(sys.executable).with_name("acr")
            walls, cpus, loads = [], [], []
            for _ in range(repeat):
                loads.append(os.getloadavg()[0])
                r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.perf_counter()
                subprocess.run([str(acr), "estimate", "changes", "--ref", f"{tmp}/ref.png", "--cur", f"{tmp}/cur.png",
                                "--out", f"{tmp}/out"], check=True, capture_output=True)
                walls.append(time.perf_counter() - t0)
                r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpus.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
            rows.append(_time_row(f"{w}x{h}", "`acr estimate changes`, whole command", walls, cpus, loads))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="FGCD: 4 lighting combinations per group; time: 1 repeat")
    ap.add_argument("--fgcd", action="store_true")
    ap.add_argument("--twin", nargs="*", help="scene folders (default twin/scenes/validation)")
    ap.add_argument("--time", action="store_true")
    ap.add_argument("--repeat", type=int, default=5, help="time: runs of each measurement (default 5; --quick: 1)")
    ap.add_argument("--scenes", default="", help="twin: only these scene names (comma-separated)")
    ap.add_argument("--diagnose", action="store_true",
                    help="twin: the warp's residual against the true warp, F1 with the true warp (oracle) and "
                         "under stricter truth definitions")
    ap.add_argument("--groups", default=",".join(TUNE_GROUPS + VALIDATION_GROUPS))
    ap.add_argument("--register", choices=("group", "pair"), default="group",
                    help="FGCD: one homography per group (default) or each pair registered by the detector "
                         "(as `acr estimate changes`)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--bracket-clipped-frac", type=float, default=None,
                    help="twin: the inspection's bracket_clipped_frac (default: InspectionConfig's; 1: no bracket)")
    ap.add_argument("--tag", default="", help="results to change_bench_TAG.md/.json (runs side by side)")
    args = ap.parse_args(argv)
    everything = not (args.fgcd or args.twin is not None or args.time)
    out: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    md = ["# Change detection benchmark", "", f"{out['date']}, this machine (2 cores, shared).", ""]
    if args.fgcd or everything:
        combos = [(1, 1), (1, 4), (3, 6), (5, 2)] if args.quick else [(i, j) for i in range(1, 8) for j in range(1, 8)]
        print("FGCD:", flush=True)
        fg = run_fgcd([g for g in args.groups.split(",") if g], combos, args.register)
        lines, summary = summarise_fgcd(fg["rows"])
        out["fgcd"] = {"rows": fg["rows"], "summary": summary, "combos": len(combos), "register": args.register}
        md += ["## (a) FGCD, pixel F1 inside mask.png (baseline threshold ORACLE-tuned per pair; parameters tuned "
               f"on Db-1, Db-2 only: Db-3..5 = validation; registration: {args.register})", ""] + lines + ["", "Picture grid: change_bench_fgcd.png", ""]
    if args.twin is not None or everything:
        folders = args.twin or [str(REPO / "twin" / "scenes" / "validation")]
        print("twin:", flush=True)
        rows = run_twin(folders, args.seed, args.diagnose, args.quick, tuple(x for x in args.scenes.split(",") if x),
                        args.bracket_clipped_frac)
        out["twin"] = rows
        ok = [r for r in rows if np.isfinite(r.get("f1", float("nan")))]
        md += ["## (b) twin after a real inspection (i2acr, start pose of each scene, inspection light)", "",
               "| scene | outcome | final error mm | true changes >= 3 px | F1 | false alarms % | regions |",
               "|---|---|---|---|---|---|---|"]
        md += [f"| {r['folder']}/{r['scene']} | {r['outcome']} | {r.get('final_error_mm') or float('nan'):.2f} | "
               f"{r.get('true_changes', '-')} | {r.get('f1', float('nan')):.3f} | {r.get('false_alarm_pct', float('nan')):.3f} | "
               f"{r.get('regions', '-')} |" for r in rows]
        if ok:
            md += ["", f"mean over {len(ok)} scenes: F1 {np.mean([r['f1'] for r in ok]):.3f}, false alarms "
                   f"{np.mean([r['false_alarm_pct'] for r in ok]):.3f} % (max {max(r['false_alarm_pct'] for r in ok):.3f} %)"]
            bracketed = [r for r in ok if "single_exposure" in r]
            if bracketed:
                one = [r.get("single_exposure", r) for r in ok]
                md += ["", f"{len(bracketed)} of {len(ok)} final images bracketed ("
                       + ", ".join(f"{r['scene']} {r['single_exposure']['f1']:.3f} -> {r['f1']:.3f}" for r in bracketed)
                       + f"); the same final images unbracketed: mean F1 {np.mean([r['f1'] for r in one]):.3f}, false "
                       f"alarms {np.mean([r['false_alarm_pct'] for r in one]):.3f} %"]
        refused = sum(r.get("note") == "no reference" for r in rows)
        mapped = sum("note" not in r for r in rows)
        md += ["", f"runs with a change map: {mapped} of {len(rows) - refused} inspections"
               + (f" ({refused} scene(s) whose reference capture was refused: no inspection)" if refused else "")
               + " (registration: "
               + ", ".join(f"{(r.get('registration') or {}).get('method', 'given')}" for r in rows) + ")"]
        diag = [r for r in rows if "diagnosis" in r and np.isfinite(r.get("f1", float("nan")))]
        if diag:
            md += ["", "Diagnosis (warp residual against the twin's true warp, full-res px, median / p90 over the "
                   "comparable pixels and over the true changes; F1 with the true warp = ORACLE registration; F1 "
                   "with the truth at > 6 and > 10 levels):", "",
                   "| scene | residual comparable | residual changes | F1 | F1 oracle warp | F1 truth>6 (oracle warp) | "
                   "F1 truth>10 (oracle warp) | changes shown by the sensor | F1 shown truth (oracle warp) |",
                   "|---|---|---|---|---|---|---|---|---|"]
            for r in diag:
                d = r["diagnosis"]
                md.append(f"| {r['scene']} | {d['residual_comparable']['median_px']:.2f} / {d['residual_comparable']['p90_px']:.2f} | "
                          f"{d['residual_changes']['median_px']:.2f} / {d['residual_changes']['p90_px']:.2f} | {r['f1']:.3f} | "
                          f"{d['oracle_warp']['f1']:.3f} | {d['truth_level_6']['used']['f1']:.3f} ({d['truth_level_6']['oracle_warp']['f1']:.3f}) | "
                          f"{d['truth_level_10']['used']['f1']:.3f} ({d['truth_level_10']['oracle_warp']['f1']:.3f}) | "
                          f"{100 * d.get('changes_shown_fraction', float('nan')):.0f} % | "
                          f"{d.get('truth_shown', {}).get('used', {}).get('f1', float('nan')):.3f} "
                          f"({d.get('truth_shown', {}).get('oracle_warp', {}).get('f1', float('nan')):.3f}) |")
            md.append(f"| mean (n = {len(diag)}) | | | {np.mean([r['f1'] for r in diag]):.3f} | "
                      f"{np.mean([r['diagnosis']['oracle_warp']['f1'] for r in diag]):.3f} | "
                      f"{np.mean([r['diagnosis']['truth_level_6']['used']['f1'] for r in diag]):.3f} | "
                      f"{np.mean([r['diagnosis']['truth_level_10']['used']['f1'] for r in diag]):.3f} | | "
                      f"{np.nanmean([r['diagnosis'].get('truth_shown', {}).get('used', {}).get('f1', np.nan) for r in diag]):.3f} |")
        md.append("")
    if args.time or everything:
        print("time:", flush=True)
        rows = run_time(1 if args.quick else max(1, args.repeat))
        out["time"] = rows
        md += ["## (c) time (median of n, min-max; machine shared by other jobs)", "",
               "| size | geometry | wall s | CPU s | n | load |", "|---|---|---|---|---|---|"] + [
            f"| {r['size']} | {r['mode']} | {r['wall_s']:.2f} ({r['wall_min_s']:.2f}-{r['wall_max_s']:.2f}) | "
            f"{r['cpu_s']:.2f} | {r['n']} | {r['load_min']:.1f}-{r['load_max']:.1f} |" for r in rows] + [""]
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = f"change_bench_{args.tag}" if args.tag else "change_bench"
    (RESULTS / f"{stem}.md").write_text("\n".join(md))
    (RESULTS / f"{stem}.json").write_text(json.dumps(out, indent=1, default=float))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
