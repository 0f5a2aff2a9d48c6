"""The dense final stage (estimation/final_stage.py) on synthetic pairs with a known displacement:
a textured, tilted plane seen by a 640x480 camera, the current image rendered exactly by the
plane's homography for a known small T_cur_ref."""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from acr.estimation.camera_model import Intrinsics
from acr.estimation.depth import ReferenceDepth
from acr.estimation.final_stage import (
    FinalStageConfig, FinalVerdict, combine, predicted_displacement_px, robust_pose_fit,
    run_final_stage,
)
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.estimation.light_cues import Cue

W, H = 640, 480
K = np.array([[700.0, 0, (W - 1) / 2], [0, 700.0, (H - 1) / 2], [0, 0, 1]])
INTR = Intrinsics(K, W, H)
# plane n . X = d in the reference camera: 2 m away, tilted 20 deg about y
N_REF = np.array([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))])
D_REF = 2.0
T_TRUE = Pose(rotvec_to_R(np.radians([0.05, -0.08, 0.03])), np.array([1.5e-3, -1.0e-3, 2.0e-3]))


def _texture(seed: int, sigma: float, channels: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = cv2.GaussianBlur(rng.random((H + 64, W + 64, channels)).astype(np.float32), (0, 0), sigma)
    x = (x - x.min()) / (x.max() - x.min())
    return x[32:-32, 32:-32]


def _homography(T: Pose) -> np.ndarray:
    """Pixels ref -> cur of the plane under T_cur_ref."""
    return K @ (T.R + np.outer(T.t, N_REF) / D_REF) @ np.linalg.inv(K)


def _warp(lin: np.ndarray, T: Pose) -> np.ndarray:
    return cv2.warpPerspective(lin, _homography(T), (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def _encode(lin: np.ndarray) -> np.ndarray:
    return (np.clip(lin, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def _depth() -> ReferenceDepth:
    v, u = np.mgrid[20:H - 20:12, 20:W - 20:12]
    pts = np.c_[u.ravel(), v.ravel()].astype(np.float64)
    rays = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(K).T
    Z = D_REF / (rays @ N_REF)
    return ReferenceDepth(pts, Z, source="oracle")


def _field_error_px(T_est: Pose, depth: ReferenceDepth) -> float:
    """Mean image distance between the displacement fields of T_est and T_TRUE on the plane."""
    X = np.c_[depth.pts, np.ones(len(depth.pts))] @ np.linalg.inv(K).T * depth.depth[:, None]
    a = (X @ T_est.R.T + T_est.t) @ K.T
    b = (X @ T_TRUE.R.T + T_TRUE.t) @ K.T
    return float(np.mean(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1)))


def _albedo() -> np.ndarray:
    """Linear colour albedo: independent colour blobs so that chromaticity has texture."""
    a = _texture(1, 2.5)
    return 0.15 + 0.7 * a


def _shading(light_x: float) -> np.ndarray:
    """Relief shading (1 channel, linear) of a bumpy surface lit from the side ``light_x`` (+1 right,
    -1 left): the pattern a new light moves."""
    h = _texture(7, 3.0, 1)
    h = h[..., 0] if h.ndim == 3 else h
    gx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=5)
    gx /= np.abs(gx).max()
    return np.clip(0.8 + 0.6 * light_x * gx, 0.05, 2.0)


def test_known_displacement_recovered_same_light():
    alb = _albedo()
    ref, cur = _encode(alb), _encode(_warp(alb, T_TRUE))
    depth = _depth()
    res = run_final_stage(ref, cur, INTR, depth)
    assert res.verdict is FinalVerdict.MEASURED, res.reason
    X = np.c_[depth.pts, np.ones(len(depth.pts))] @ np.linalg.inv(K).T * depth.depth[:, None]
    true_px = predicted_displacement_px(X, T_TRUE.R, T_TRUE.t, K)
    assert true_px > 1.0                         # a real displacement, not zero
    assert _field_error_px(res.T_cur_ref, depth) < 0.05
    assert abs(res.displacement_px - true_px) < 0.05
    assert res.displacement_sigma_px < 0.05


def _relief_pair() -> tuple[np.ndarray, np.ndarray]:
    """Reference lit from the left, current (after T_TRUE) lit from the right: the relief's
    shading pattern changes with the light, the albedo's chromaticity does not."""
    alb = _albedo()
    ref = alb * _shading(-1.0)[..., None]
    cur = _warp(alb * _shading(+1.0)[..., None], T_TRUE)
    return _encode(ref), _encode(cur)


def test_light_change_does_not_fool_the_fit():
    ref, cur = _relief_pair()
    depth = _depth()
    res = run_final_stage(ref, cur, INTR, depth)
    assert res.verdict is FinalVerdict.MEASURED, res.reason
    assert _field_error_px(res.T_cur_ref, depth) < 0.1
    # the mechanism off: intensity alone is moved by the new shading
    off = run_final_stage(ref, cur, INTR, depth, FinalStageConfig(cues=(Cue.DIS_INTENSITY,)))
    assert _field_error_px(off.T_cur_ref, depth) > 2 * _field_error_px(res.T_cur_ref, depth)


def _moved_shadow_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A cast shadow (bluish: lit by the sky only) that stays at the same image position while
    the camera moved (its caster moved with the light): its edge is a strong, static pattern
    in both images over a quarter of the image. Returns ref, cur and the shadow mask."""
    alb = _albedo()
    mask = np.zeros((H, W), np.float32)
    cv2.fillPoly(mask, [np.array([[380, 0], [639, 0], [639, 300], [460, 300]], np.int32)], 1.0)
    mask = cv2.GaussianBlur(mask, (0, 0), 1.0)[..., None]
    sky = np.array([0.45, 0.25, 0.15], np.float32)       # BGR: blue-ish ambient in the shadow

    def shade(lin):
        return lin * (1 - mask) + lin * sky * mask

    return _encode(shade(alb)), _encode(shade(_warp(alb, T_TRUE))), mask[..., 0] > 0.5


def test_moved_shadow_rejected():
    ref, cur, mask = _moved_shadow_pair()
    depth = _depth()
    res = run_final_stage(ref, cur, INTR, depth)
    assert res.verdict is FinalVerdict.MEASURED, res.reason
    err = _field_error_px(res.T_cur_ref, depth)
    assert err < 0.1
    # points at the shadow's edge are among those rejected
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((9, 9), np.uint8)) > 0
    px = np.rint(res.pts_ref).astype(int)
    on_edge = edge[px[:, 1], px[:, 0]]
    assert on_edge.sum() > 10
    assert res.inliers[on_edge].mean() < res.inliers[~on_edge].mean()
    # the mechanism off (DIS without its forward-backward check, one least-squares step): the
    # edge points stay in
    off = run_final_stage(ref, cur, INTR, depth, FinalStageConfig(irls_rounds=1, fb_max_px=math.inf))
    assert off.inliers[on_edge].mean() > res.inliers[on_edge].mean()


def test_robust_fit_rejects_a_moved_region():
    """The IRLS fit itself: 30 % of the points displaced by 3 px more (a real change, a moved
    highlight) leave the pose untouched; least squares (one round, no reweighting) does not."""
    depth = _depth()
    X = np.c_[depth.pts, np.ones(len(depth.pts))] @ np.linalg.inv(K).T * depth.depth[:, None]
    q = (X @ T_TRUE.R.T + T_TRUE.t) @ K.T
    q = q[:, :2] / q[:, 2:]
    rng = np.random.default_rng(3)
    q = q + rng.normal(0, 0.05, q.shape)
    moved = depth.pts[:, 0] > 0.7 * W
    q[moved] += (3.0, -2.0)
    R, t, inl, _ = robust_pose_fit(X, q, K)
    assert _field_error_px(Pose(R, t), depth) < 0.03
    assert not inl[moved].any() and inl[~moved].mean() > 0.95
    R1, t1, _, _ = robust_pose_fit(X, q, K, rounds=1)          # first round: no rejection yet
    assert _field_error_px(Pose(R1, t1), depth) > 0.3


def test_combine_median_and_spread():
    d1 = np.array([[1.0, 0.0], [0.0, 0.0], [5.0, 5.0]])
    d2 = np.array([[1.2, 0.0], [0.0, 0.0], [0.0, 0.0]])
    v1 = np.array([True, True, False])
    v2 = np.array([True, False, False])
    med, spread = combine([(d1, v1), (d2, v2)])
    assert med[0] == pytest.approx([1.1, 0.0])
    assert med[1] == pytest.approx([0.0, 0.0]) and math.isnan(spread[1])
    assert np.isnan(med[2]).all()
    assert spread[0] == pytest.approx(0.1)


def test_too_large_and_too_few_are_verdicts():
    alb = _albedo()
    ref = _encode(alb)
    big = Pose(rotvec_to_R(np.radians([0.0, 4.0, 0.0])), np.zeros(3))      # ~50 px
    res = run_final_stage(ref, _encode(_warp(alb, big)), INTR, _depth())
    assert res.verdict in (FinalVerdict.TOO_LARGE, FinalVerdict.INCONSISTENT) and not res.ok, res.reason
    few = ReferenceDepth(np.array([[100.0, 100.0]] * 5), np.ones(5))
    res = run_final_stage(ref, ref, INTR, few)
    assert res.verdict is FinalVerdict.TOO_FEW


def test_reference_depth_checks_lengths():
    from acr.estimation.errors import InputError

    with pytest.raises(InputError, match="3 points, 2 depths"):
        ReferenceDepth(np.zeros((3, 2)), np.ones(2))


def test_reference_depth_looks_up_by_keypoint_index():
    """The one depth type serves the policy (lookup by keypoint), the store (idx) and the final
    stage (pts): keypoint depth carries the keypoints' own pixels; grid points have no index."""
    from acr.estimation.errors import InputError
    from acr.estimation.types import Features

    pts = np.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0], [70.0, 80.0]])
    z4 = np.zeros(4, np.float32)
    feats = Features(pts, pts, np.zeros((4, 128), np.float32), z4, z4, z4, 100, 100)
    d = ReferenceDepth.at_keypoints(feats, np.array([3, 1]), np.array([2.0, 3.0]), "init")
    np.testing.assert_array_equal(d.pts, pts[[3, 1]])
    np.testing.assert_array_equal(d.lookup(np.array([1, 2, 3])), [3.0, np.nan, 2.0])
    assert np.isnan(ReferenceDepth(pts[:2], np.ones(2)).lookup(np.array([0, 1]))).all()
    with pytest.raises(InputError, match="outside the 4 reference features"):
        ReferenceDepth.at_keypoints(feats, np.array([4]), np.array([1.0]), "init")


def test_cli_estimate_pose_final_stage(tmp_path, capsys):
    """`acr estimate pose --final-stage` on an image pair with the reference depth from the aux
    pair (a 40 mm translation): the fitted field matches the true one; no --ref-aux is refused."""
    import json

    from acr.daemon.cli import main

    alb = _albedo()
    aux_T = Pose(np.eye(3), np.array([-0.04, 0.0, 0.0]))      # X_aux = X_ref - baseline, baseline +40 mm in x
    for name, img in (("ref.png", _encode(alb)), ("aux.png", _encode(_warp(alb, aux_T))),
                      ("cur.png", _encode(_warp(alb, T_TRUE)))):
        cv2.imwrite(str(tmp_path / name), img)
    (tmp_path / "K.json").write_text(json.dumps({"K": K.tolist(), "width": W, "height": H,
                                                 "aux_baseline_ref": [0.04, 0.0, 0.0]}))
    args = ["estimate", "pose", "--ref", str(tmp_path / "ref.png"), "--cur", str(tmp_path / "cur.png"),
            "--intrinsics", str(tmp_path / "K.json"), "--final-stage", "--json"]
    assert main(args + ["--ref-aux", str(tmp_path / "aux.png"), "--cur-aux", str(tmp_path / "aux.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["verdict"] == "measured" and out["method"] == "final-stage"
    T = Pose(np.asarray(out["R"]), np.asarray(out["t_m"]))
    assert _field_error_px(T, _depth()) < 0.1
    assert out["light_floor_px"] > 0 and out["bound_px"] > out["displacement_px"]
    assert main(args) != 0
    assert "--ref-aux" in capsys.readouterr().err


def test_grey_surface_falls_back_to_intensity_cues_with_their_floor():
    """A colourless surface: chromaticity has nothing to measure, the rank and normalized
    intensity cues do, and the result carries their (larger) floor."""
    g = _texture(5, 2.5, 1)
    g = g[..., 0] if g.ndim == 3 else g
    alb = np.repeat((0.15 + 0.7 * g)[..., None], 3, axis=2)
    res = run_final_stage(_encode(alb), _encode(_warp(alb, T_TRUE)), INTR, _depth())
    assert res.verdict is FinalVerdict.MEASURED, res.reason
    assert res.cues == ("dis-rank", "dis-normalized")
    assert res.floor_px == pytest.approx(FinalStageConfig().grey_floor_px * W / 1920)
    assert _field_error_px(res.T_cur_ref, _depth()) < 0.1
