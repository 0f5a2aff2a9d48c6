"""SIFT/RootSIFT extraction at working resolution, undistortion, serialisation and matching,
checked against synthetic images warped by known homographies."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from acr.daemon.config_schema import validated
from acr.daemon.errors import ConfigError
from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import InputError, TooFewFeaturesError
from acr.estimation.features import (FeatureConfig, MatchConfig, extract_features, match_features, supply_cells,
                                 match_features_guided)
from acr.estimation.types import Features


def texture(rng, h, w):
    t = np.zeros((h, w), np.float32)
    for cell, amp in ((6, 1.0), (16, 0.6), (48, 0.4)):
        t += amp * cv2.resize(rng.random((h // cell, w // cell)).astype(np.float32), (w, h),
                              interpolation=cv2.INTER_CUBIC)
    t = (t - t.min()) / (t.max() - t.min())
    return (30 + 200 * t).astype(np.uint8)


def H_known(w, h):
    """A homography with rotation, scale and perspective about the image centre."""
    c, s = np.cos(0.1), np.sin(0.1)
    T = np.array([[1, 0, w / 2], [0, 1, h / 2], [0, 0, 1.0]])
    A = np.array([[1.1 * c, -1.1 * s, 7.3], [1.1 * s, 1.1 * c, -4.1], [2e-5, -1e-5, 1.0]])
    return T @ A @ np.linalg.inv(T)


def transfer(H, p):
    return cv2.perspectiveTransform(np.asarray(p, np.float64).reshape(-1, 1, 2), H).reshape(-1, 2)


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(0)
    w, h = 1440, 960
    a = texture(rng, h, w)
    H = H_known(w, h)
    b = cv2.warpPerspective(a, H, (w, h), flags=cv2.INTER_CUBIC)
    return a, b, H


def test_keypoints_in_full_resolution_at_reduced_working_resolution(pair):
    a, b, H = pair
    cfg = FeatureConfig(working_max_side=720)          # SIFT at half resolution
    fa, fb = extract_features(a, config=cfg), extract_features(b, config=cfg)
    assert (fa.image_width, fa.image_height) == (1440, 960)
    assert fa.keypoints[:, 0].max() > 1300 and fa.keypoints[:, 1].max() > 850
    m = match_features(fa, fb)
    err = np.linalg.norm(transfer(H, fa.keypoints[m.idx_a]) - fb.keypoints[m.idx_b], axis=1)
    assert len(m) > 500
    assert np.median(err) < 0.5                        # measured: ~0.2 px
    # The pixel-centre convention: the same image at full and half working resolution gives
    # keypoints with no systematic shift (a corner convention would shift them by 0.5 px).
    ff = extract_features(a, config=FeatureConfig(working_max_side=1440))
    m2 = match_features(fa, ff)
    d = ff.keypoints[m2.idx_b] - fa.keypoints[m2.idx_a]
    close = np.linalg.norm(d, axis=1) < 2.0
    assert close.sum() > 300
    assert np.all(np.abs(np.median(d[close], axis=0)) < 0.15)   # measured: < 0.05 px
    assert np.median(fa.sizes) > 1.5 * np.median(ff.sizes) * 0.5   # sizes reported in full-res units


def test_undistortion_at_keypoint_level():
    rng = np.random.default_rng(1)
    w, h = 960, 640
    K = np.array([[700.0, 0, 479.5], [0, 700.0, 319.5], [0, 0, 1]])
    intr = Intrinsics(K, w, h, np.array([-0.25, 0.08, 0.0, 0.0, 0.0]))
    und_a = texture(rng, h, w)
    Hm = H_known(w, h)
    und_b = cv2.warpPerspective(und_a, Hm, (w, h), flags=cv2.INTER_CUBIC)
    # Distorted image: pixel y shows the undistorted image at undistort(y).
    ys, xs = np.mgrid[0:h, 0:w]
    grid = np.c_[xs.ravel(), ys.ravel()].astype(np.float64).reshape(-1, 1, 2)
    g = cv2.undistortImagePoints(grid, K, intr.dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6))
    mx, my = (g.reshape(h, w, 2)[..., i].astype(np.float32) for i in (0, 1))
    dist_a = cv2.remap(und_a, mx, my, cv2.INTER_CUBIC)
    dist_b = cv2.remap(und_b, mx, my, cv2.INTER_CUBIC)
    fa, fb = extract_features(dist_a, intr), extract_features(dist_b, intr)
    # points re-distorted give back the keypoints
    xn = np.c_[(fa.points - K[:2, 2]) / 700.0, np.ones(len(fa))]
    back, _ = cv2.projectPoints(xn.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, intr.dist)
    assert np.max(np.linalg.norm(back.reshape(-1, 2) - fa.keypoints, axis=1)) < 1e-3
    m = match_features(fa, fb)
    err_und = np.linalg.norm(transfer(Hm, fa.points[m.idx_a]) - fb.points[m.idx_b], axis=1)
    err_raw = np.linalg.norm(transfer(Hm, fa.keypoints[m.idx_a]) - fb.keypoints[m.idx_b], axis=1)
    assert np.median(err_und) < 0.5 and np.median(err_raw) > 2.0   # measured: ~0.2 vs ~4 px
    plain = extract_features(und_a, Intrinsics(K, w, h))
    assert np.array_equal(plain.points, plain.keypoints)


def test_serialisation_round_trip(pair):
    f = extract_features(pair[0], config=FeatureConfig(max_features=500))
    g = Features.from_bytes(f.to_bytes())
    for name in ("keypoints", "points", "descriptors", "sizes", "angles", "responses"):
        assert np.array_equal(getattr(f, name), getattr(g, name)), name
    assert (g.image_width, g.image_height, g.descriptor) == (1440, 960, "rootsift")
    assert len(f) == 500


def test_rootsift_descriptors_and_kind(pair):
    r = extract_features(pair[0], config=FeatureConfig(max_features=300))
    s = extract_features(pair[0], config=FeatureConfig(max_features=300, root_sift=False))
    assert np.allclose(np.linalg.norm(r.descriptors, axis=1), 1.0, atol=1e-4)
    assert r.descriptor == "rootsift" and s.descriptor == "sift"
    assert np.allclose(r.descriptors, np.sqrt(s.descriptors / s.descriptors.sum(axis=1, keepdims=True)), atol=1e-4)
    with pytest.raises(InputError, match="descriptor kinds differ"):
        match_features(r, s)


@pytest.mark.parametrize("root", [True, False])   # unit-norm fast path and the general path
def test_matching_equals_opencv_brute_force(pair, root):
    a, b, _ = pair
    cfg = FeatureConfig(max_features=2000, root_sift=root)
    fa, fb = extract_features(a, config=cfg), extract_features(b, config=cfg)
    m = match_features(fa, fb, MatchConfig(ratio=0.8, mutual=True))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(fa.descriptors, fb.descriptors, k=2)
    back = {x.queryIdx: x.trainIdx for x in bf.match(fb.descriptors, fa.descriptors)}
    ref = {(k[0].queryIdx, k[0].trainIdx) for k in knn
           if k[0].distance < 0.8 * k[1].distance and back[k[0].trainIdx] == k[0].queryIdx}
    ours = set(zip(m.idx_a.tolist(), m.idx_b.tolist()))
    assert len(ours ^ ref) <= 0.002 * len(ref)    # float ties only; measured 0
    assert len(np.unique(m.idx_b)) == len(m)
    d = np.linalg.norm(fa.descriptors[m.idx_a] - fb.descriptors[m.idx_b], axis=1)
    assert np.allclose(d, m.distance, atol=1e-4 * (1 if root else 512))


def test_subsets_return_global_indices(pair):
    a, b, H = pair
    cfg = FeatureConfig(max_features=2000)
    fa, fb = extract_features(a, config=cfg), extract_features(b, config=cfg)
    sa = np.flatnonzero(fa.keypoints[:, 0] < 700)
    sb = np.flatnonzero(fb.keypoints[:, 0] < 800)
    m = match_features(fa, fb, subset_a=sa, subset_b=sb)
    assert len(m) > 100
    assert np.all(np.isin(m.idx_a, sa)) and np.all(np.isin(m.idx_b, sb))
    err = np.linalg.norm(transfer(H, fa.keypoints[m.idx_a]) - fb.keypoints[m.idx_b], axis=1)
    assert np.mean(err < 2.0) > 0.95
    assert len(match_features(fa, fb, subset_a=np.zeros(0, np.int64))) == 0
    with pytest.raises(InputError, match="subset_a"):
        match_features(fa, fb, subset_a=np.array([len(fa)]))


def test_guided_matching_finds_more_and_only_near_the_prediction(pair):
    a, b, H = pair
    cfg = FeatureConfig(max_features=3000)
    fa, fb = extract_features(a, config=cfg), extract_features(b, config=cfg)
    plain = match_features(fa, fb, MatchConfig(ratio=0.8))
    g = match_features_guided(fa, fb, H, radius_px=3.0)
    g_fn = match_features_guided(fa, fb, lambda p: transfer(H, p), radius_px=3.0)
    assert np.array_equal(g.idx_a, g_fn.idx_a) and np.array_equal(g.idx_b, g_fn.idx_b)
    err = np.linalg.norm(transfer(H, fa.points[g.idx_a]) - fb.points[g.idx_b], axis=1)
    assert err.max() <= 3.0
    assert len(g) > len(plain)
    assert len(np.unique(g.idx_b)) == len(g)
    # A wrong prediction (shifted 40 px) finds nothing that fits the true homography.
    shift = np.array([[1, 0, 40.0], [0, 1, 0], [0, 0, 1]])
    bad = match_features_guided(fa, fb, shift @ H, radius_px=3.0)
    err_bad = np.linalg.norm(transfer(H, fa.points[bad.idx_a]) - fb.points[bad.idx_b], axis=1)
    assert len(bad) < 0.05 * len(g) and np.all(err_bad > 30.0)   # measured: 57 of 2033, all ~40 px off
    with pytest.raises(InputError, match="3x3"):
        match_features_guided(fa, fb, np.eye(2), radius_px=3.0)
    with pytest.raises(InputError, match="radius_px"):
        match_features_guided(fa, fb, H, radius_px=0.0)


def test_uint16_and_bgr_inputs(pair):
    a = pair[0][:480, :720]
    cfg = FeatureConfig(max_features=400)
    f8 = extract_features(a, config=cfg)
    f16 = extract_features(a.astype(np.uint16) * 16, config=cfg)   # 12-bit range
    fbgr = extract_features(np.dstack([a, a, a]), config=cfg)
    near, _ = cKDTree(f8.keypoints).query(f16.keypoints)
    assert np.mean(near < 0.5) > 0.8                    # same corners, contrast stretched
    assert len(f16) == 400 and np.array_equal(f8.keypoints, fbgr.keypoints)


def test_bad_inputs():
    intr = Intrinsics(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), 640, 480)
    with pytest.raises(InputError, match="dtype"):
        extract_features(np.zeros((480, 640), np.float32))
    with pytest.raises(InputError, match="empty"):
        extract_features(np.zeros((0, 0), np.uint8))
    with pytest.raises(InputError, match="shape"):
        extract_features(np.zeros((480, 640, 2), np.uint8))
    with pytest.raises(InputError, match="does not match intrinsics"):
        extract_features(np.zeros((479, 640), np.uint8), intr)
    with pytest.raises(InputError, match="mask"):
        extract_features(np.full((480, 640), 128, np.uint8), mask=np.ones((10, 10), np.uint8))
    with pytest.raises(TooFewFeaturesError, match="0 keypoints"):
        extract_features(np.full((480, 640), 128, np.uint8), intr)
    with pytest.raises(InputError, match="numpy array"):
        extract_features([[1, 2], [3, 4]])


def test_mask_restricts_detection(pair):
    a = pair[0]
    mask = np.zeros(a.shape, np.uint8)
    mask[:, :500] = 1
    f = extract_features(a, config=FeatureConfig(working_max_side=720), mask=mask)
    assert f.keypoints[:, 0].max() < 505


def _feat(points, desc):
    p = np.asarray(points, np.float64)
    z = np.zeros(len(p), np.float32)
    return Features(p, p.copy(), np.asarray(desc, np.float32), z, z, z, 100, 100)


def test_guided_ratio_rival_sought_in_the_wider_disc():
    d = np.eye(128, dtype=np.float32)[:3]
    fa = _feat([[50, 50]], d[:1])
    # B: a candidate 2 px from the prediction, a same-looking rival 6 px away, a distinct one 8 px away.
    fb = _feat([[52, 50], [56, 50], [50, 58]], np.r_[d[:1] * 0.99 + 0.01, d[:1], d[2:3]])
    assert len(match_features_guided(fa, fb, np.eye(3), radius_px=3.0)) == 0      # rival at 6 <= 9 px
    only_inner = match_features_guided(fa, fb, np.eye(3), radius_px=3.0, ratio_radius_px=3.0)
    assert only_inner.idx_b.tolist() == [0]                                         # lone inner candidate passes
    fb2 = _feat([[52, 50], [50, 58]], np.r_[d[:1], d[2:3]])
    m = match_features_guided(fa, fb2, np.eye(3), radius_px=3.0)
    assert m.idx_b.tolist() == [0] and m.distance[0] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(InputError, match="ratio_radius_px"):
        match_features_guided(fa, fb, np.eye(3), radius_px=3.0, ratio_radius_px=1.0)


def test_photometric_normalisation_options(pair):
    a = pair[0][:480, :720]
    # Dim, unevenly lit copy: a left-to-right ramp of gain 0.1 .. 0.6.
    ramp = np.linspace(0.1, 0.6, a.shape[1])[None, :]
    dim = np.clip(a * ramp, 0, 255).astype(np.uint8)
    counts = {mode: len(extract_features(dim, config=FeatureConfig(max_features=0, normalise=mode, supply_per_cell=0)))
              for mode in ("none", "clahe", "local")}
    assert counts["clahe"] > 1.3 * counts["none"] and counts["local"] > 1.3 * counts["none"], counts  # measured 2310, 4056, 4307
    # an unknown normalisation is the config schema's error (daemon/config_schema.py), not FeatureConfig's
    with pytest.raises(ConfigError, match=r"^\[estimation.features\] option 'normalise' = 'histeq': not one of none"):
        validated("estimation.features", {"normalise": "histeq"})


def test_supply_fills_the_cells_of_a_low_contrast_image(pair):
    a, b, H = pair[0][:480, :720], pair[1][:480, :720], pair[2]
    # The warped view at 18 % of the contrast (grey levels 5..41, as an underexposed capture).
    dim = np.clip(b.astype(np.float32) * 0.18, 0, 255).astype(np.uint8)
    cfg = FeatureConfig(max_features=1000, supply_per_cell=0)
    fa = extract_features(a, config=cfg)
    plain = extract_features(dim, config=cfg)
    fed = extract_features(dim, config=replace(cfg, supply_per_cell=40))
    cells = np.prod(supply_cells((dim.shape[0], dim.shape[1])))       # 3 x 4 cells of 160-180 px
    assert len(plain) < 0.3 * cells * 40 and len(fed) >= 0.9 * cells * 40, (len(plain), len(fed))

    def correct(f):
        m = match_features(fa, f)
        return int(np.sum(np.linalg.norm(transfer(H, fa.points[m.idx_a]) - f.points[m.idx_b], axis=1) < 2.0))

    # The added keypoints are real: correct matches to the full-contrast view grow with them.
    assert correct(fed) > 5 * correct(plain), (correct(plain), correct(fed))   # measured 45 -> 348
    # A textured image is left alone: every cell already holds its 40.
    fed_a = extract_features(a, config=replace(cfg, supply_per_cell=40))
    assert np.array_equal(fed_a.keypoints, fa.keypoints)
