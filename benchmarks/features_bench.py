"""Feature figures: extraction time at 5760x3840 and 1920x1280, matching 12k x 12k (ours vs
cv2.BFMatcher knn), guided matching, two-view plane segmentation time, and on real photographs
(FGCD dataset, Feng et al., ICCV 2015: same-pose pairs under 7 lightings) how many matches
survive between light k=1 and k=2..7 with RootSIFT vs SIFT and ratio 0.8 vs 0.7.

    .venv/bin/python benchmarks/features_bench.py [--speed] [--planes] [--twin] [--fgcd]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

from acr.estimation.features import FeatureConfig, MatchConfig, extract_features, match_features, match_features_guided

# $ACR_FGCD_DIR, default beside the checkout (docs/DATA.md)
FGCD = Path(os.environ.get("ACR_FGCD_DIR") or Path(__file__).resolve().parents[2] / "shared" / "data" / "fgcd-dev")
# A match between two same-pose images is correct when it moved less than this (pixels).
CORRECT_PX = 3.0
# Guided within 3 px: a chance match lands within 1 px with probability (1/3)^2; subtracted.
CHANCE_1PX = 1.0 / 9.0


def texture(rng, h, w):
    t = np.zeros((h, w), np.float32)
    for cell, amp in ((6, 1.0), (16, 0.6), (48, 0.4)):
        t += amp * cv2.resize(rng.random((h // cell, w // cell)).astype(np.float32), (w, h),
                              interpolation=cv2.INTER_CUBIC)
    return (30 + 200 * (t - t.min()) / (t.max() - t.min())).astype(np.uint8)


def timed(fn, repeat=3):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def speed() -> None:
    rng = np.random.default_rng(0)
    for w, h in ((1920, 1280), (5760, 3840)):
        img = texture(rng, h, w)
        dt, f = timed(lambda: extract_features(img))
        print(f"extract_features {w}x{h} (working 1920, max 12000): {dt:.2f} s, {len(f)} keypoints")
    H = np.array([[1.01, 0.02, 5], [-0.01, 0.99, 3], [1e-6, 0, 1]]) @ np.diag([3.0, 3.0, 1.0]) @ np.linalg.inv(np.diag([3.0, 3.0, 1.0]))
    img2 = cv2.warpPerspective(img, H, (w, h))
    f2 = extract_features(img2)
    dt, m = timed(lambda: match_features(f, f2))
    print(f"match_features {len(f)} x {len(f2)}: {dt:.2f} s, {len(m)} matches")
    bf = cv2.BFMatcher(cv2.NORM_L2)
    dt, _ = timed(lambda: bf.knnMatch(f.descriptors, f2.descriptors, k=2), repeat=1)
    print(f"cv2.BFMatcher.knnMatch k=2 (no mutual check) same sizes: {dt:.2f} s")
    dt, g = timed(lambda: match_features_guided(f, f2, H, radius_px=8.0))
    print(f"match_features_guided {len(f)} x {len(f2)}, radius 8 px: {dt:.3f} s, {len(g)} matches")


def planes_speed() -> None:
    """Two-view segmentation time at 5760x3840 given both images' features: two planes (left,
    right half) whose aux images differ by two known homographies (12 and 36 px shifts)."""
    from acr.estimation.camera_model import Intrinsics
    from acr.estimation.planes import PlaneConfig, segment_two_view

    rng = np.random.default_rng(1)
    w, h = 5760, 3840
    tex = [texture(rng, h // 3, w // 3) for _ in range(2)]
    tex = [cv2.resize(t, (w, h), interpolation=cv2.INTER_CUBIC) for t in tex]
    Hs = [np.array([[1, 0, -12.0], [0, 1, 0], [0, 0, 1]]), np.array([[1.01, 0, -36.0], [0, 1.0, 2], [0, 0, 1]])]
    left = np.zeros((h, w), bool)
    left[:, : w // 2] = True
    view = np.where(left, tex[0], tex[1]).astype(np.uint8)
    # aux(x') = plane texture at H^-1 x': warpPerspective(src, H) gives dst(x) = src(H^-1 x).
    aux_parts = [cv2.warpPerspective(t, Hm, (w, h)) for t, Hm in zip(tex, Hs)]
    left_aux = cv2.warpPerspective(left.astype(np.uint8), Hs[0], (w, h)) > 0
    aux = np.where(left_aux, aux_parts[0], aux_parts[1]).astype(np.uint8)
    K = np.array([[6000.0, 0, w / 2 - 0.5], [0, 6000.0, h / 2 - 0.5], [0, 0, 1]])
    intr = Intrinsics(K, w, h)
    fv, fa = extract_features(view, intr), extract_features(aux, intr)
    dt, (seg, models) = timed(lambda: segment_two_view(view, aux, fv, fa, intr, PlaneConfig()), repeat=2)
    lab = cv2.resize(seg.labels, (w, h), interpolation=cv2.INTER_NEAREST)
    ious = []
    for gt in (left, ~left):
        ious.append(max((np.logical_and(gt, lab == j).sum() / np.logical_or(gt, lab == j).sum()) for j in seg.plane_ids()))
    print(f"segment_two_view {w}x{h} ({len(fv)} x {len(fa)} features, labels {seg.labels.shape[1]}x{seg.labels.shape[0]}): "
          f"{dt:.2f} s incl. matching, {models.n_models} models, IoU {', '.join(f'{i:.3f}' for i in ious)}")


def twin_planes(scene_name: str = "heritage_default", baselines_m=(0.04, 0.12)) -> None:
    """Two-view segmentation on a rendered twin scene (twin/) against its exact labels:
    aux camera translated along its x axis by each baseline, same light; best IoU per primitive
    covering >= 1% of the image (objects are not planar: listed for information)."""
    from acr.twin.render import Renderer
    from acr.twin.scene import load_scene, shipped_scene
    from acr.estimation.geometry import Pose
    from acr.estimation.planes import PlaneConfig, segment_two_view

    sc = load_scene(shipped_scene(scene_name))
    r = Renderer(sc)
    T = sc.T_world_cam_at(sc.poses.reference)
    a = r.render(T, "reference", seed=1)
    intr = r.intr
    fa = extract_features(a.image, intr)
    for base in baselines_m:
        b = r.render(T @ Pose(np.eye(3), np.array([base, 0.0, 0.0])), "reference", seed=2)
        fb = extract_features(b.image, intr)
        seg, models = segment_two_view(a.image, b.image, fa, fb, intr, PlaneConfig())
        lab = cv2.resize(seg.labels, (intr.width, intr.height), interpolation=cv2.INTER_NEAREST)
        rows, ious = [], []
        for k, name in enumerate(sc.primitive_names, 1):
            gt = a.labels == k
            if gt.mean() < 0.01:
                continue
            iou = max((np.logical_and(gt, lab == j).sum() / np.logical_or(gt, lab == j).sum()
                       for j in seg.plane_ids()), default=0.0)
            rows.append(f"{name}{'' if k <= len(sc.planes) else '*'} {iou:.2f}")
            ious.append(iou)
        # Purity: share of the labelled area whose region's dominant true primitive it is.
        purity = sum(np.bincount(a.labels[lab == j]).max() for j in seg.plane_ids()) / max(1, int((lab > 0).sum()))
        print(f"twin {scene_name} {intr.width}x{intr.height}, aux baseline {base * 1000:.0f} mm: {models.n_models} models, "
              f"coverage {(lab > 0).mean():.2f}, purity {purity:.3f}, mean best IoU {np.mean(ious):.3f}; "
              f"best IoU per primitive (* = not planar): {', '.join(rows)}")


def fgcd() -> None:
    groups = sorted(FGCD.glob("Db-*"))
    if not groups:
        print(f"FGCD images not found under {FGCD}")
        return
    variants = [("rootsift", True, 0.8), ("rootsift", True, 0.7), ("sift", False, 0.8), ("sift", False, 0.7),
                ("rootsift+clahe", True, 0.8), ("rootsift+clahe", True, 0.7),
                ("rootsift+local", True, 0.8), ("rootsift+local", True, 0.7)]
    print("FGCD (Feng et al., ICCV 2015), observation 1, light 1 vs light k; matches (correct < 3 px), "
          "mutual NN; summed over", len(groups), "groups; 'guided': identity prediction, 3 px, ratio 0.9 "
          "(correct < 1 px minus the 1/9 expected by chance)")
    table = {}
    for name, root, _ in variants[::2]:
        cfg = FeatureConfig(root_sift=root, normalise=name.split("+")[1] if "+" in name else "none")
        feats = {g: [extract_features(cv2.imread(str(g / f"1-{k}.png"), cv2.IMREAD_COLOR), config=cfg) for k in range(1, 8)]
                 for g in groups}
        for _, _, ratio in [v for v in variants if v[0] == name]:
            row = []
            for k in range(2, 8):
                tot = ok = 0
                for g in groups:
                    fa, fb = feats[g][0], feats[g][k - 1]
                    m = match_features(fa, fb, MatchConfig(ratio=ratio))
                    d = np.linalg.norm(fa.keypoints[m.idx_a] - fb.keypoints[m.idx_b], axis=1)
                    tot += len(m)
                    ok += int((d < CORRECT_PX).sum())
                row.append((tot, ok))
            table[(name, ratio)] = row
        # Guided by the true (identity) pose, as near convergence: candidates within 3 px, ratio 0.9.
        row = []
        for k in range(2, 8):
            tot = ok = 0
            for g in groups:
                fa, fb = feats[g][0], feats[g][k - 1]
                m = match_features_guided(fa, fb, np.eye(3), radius_px=CORRECT_PX)
                d = np.linalg.norm(fa.keypoints[m.idx_a] - fb.keypoints[m.idx_b], axis=1)
                tot += len(m)
                ok += int((d < 1.0).sum())
            row.append((tot, ok - round(tot * CHANCE_1PX)))
        table[(name, "guided")] = row
    print(f"{'variant':<18}" + "".join(f"{'k=' + str(k):>14}" for k in range(2, 8)))
    for (name, ratio), row in table.items():
        print(f"{name + ' r=' + str(ratio):<18}" + "".join(f"{f'{t}({o})':>14}" for t, o in row))


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", action="store_true")
    ap.add_argument("--fgcd", action="store_true")
    ap.add_argument("--planes", action="store_true")
    ap.add_argument("--twin", action="store_true")
    a = ap.parse_args()
    everything = not (a.speed or a.fgcd or a.planes or a.twin)
    if a.speed or everything:
        speed()
    if a.planes or everything:
        planes_speed()
    if a.twin or everything:
        twin_planes()
    if a.fgcd or everything:
        fgcd()
