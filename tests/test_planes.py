"""Plane sources against exact synthetic ground truth.

Scenes are ray-cast here: textured rectangles at known depth and orientation seen by a known
K, R, C; the label map of each rendering is the true plane segmentation.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import InputError
from acr.estimation.features import FeatureConfig, MatchConfig, extract_features, match_features
from acr.estimation.planes import PlaneConfig, erode, make_plane_source, segment_pair, segment_two_view
from acr.estimation.planes.multi_homography import fit_homographies
from acr.estimation.types import PlaneSegmentation, View

W, H, F = 960, 640, 1300.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])
INTR = Intrinsics(K, W, H)


def texture(rng, n=512):
    t = np.zeros((n, n), np.float32)
    for cell, amp in ((4, 1.0), (8, 0.7), (24, 0.5)):
        m = n // cell
        t += amp * cv2.resize(rng.random((m, m)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
    t = cv2.GaussianBlur(t, (0, 0), 1.0)
    t = (t - t.min()) / (t.max() - t.min())
    return (40 + 180 * t).astype(np.float32)


def rect(rng, o, u, v, Lu, Lv):
    u = np.asarray(u, float) / np.linalg.norm(u)
    v = np.asarray(v, float)
    v = v - u * (u @ v)
    v = v / np.linalg.norm(v)
    return dict(o=np.asarray(o, float), u=u, v=v, n=np.cross(u, v), Lu=Lu, Lv=Lv, tex=texture(rng))


def scene(seed=1):
    """A back wall at z = 4 m, a panel slanted 35 degrees at ~2.6 m, a box face tilted at ~2.4 m."""
    rng = np.random.default_rng(seed)
    a = np.radians(35)
    return [rect(rng, [-4, -3, 4.0], [1, 0, 0], [0, 1, 0], 8, 6),
            rect(rng, [-1.6, -1.5, 2.6], [np.cos(a), 0, np.sin(a)], [0, 1, 0], 1.8, 3.0),
            rect(rng, [0.3, -0.2, 2.4], [np.cos(-0.45), 0, np.sin(-0.45)], [0, 1, 0.4], 1.1, 1.4)]


def render(planes, R=np.eye(3), C=np.zeros(3), ppm=160.0):
    """Camera X_cam = R (X_world - C). Returns (uint8 image, int16 true labels 1..n)."""
    ys, xs = np.mgrid[0:H, 0:W]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(W * H)], 1).astype(float)
    rays = pix @ np.linalg.inv(K).T @ R
    best = np.full(W * H, np.inf)
    lab = np.zeros(W * H, np.int16)
    img = np.zeros(W * H, np.float32)
    for k, p in enumerate(planes, 1):
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((p["o"] - C) @ p["n"]) / (rays @ p["n"])
        X = C + lam[:, None] * rays
        a, b = (X - p["o"]) @ p["u"], (X - p["o"]) @ p["v"]
        hit = (lam > 0) & (a >= 0) & (a <= p["Lu"]) & (b >= 0) & (b <= p["Lv"]) & (lam < best)
        tx = (a * ppm).astype(np.float32).reshape(H, W)
        ty = (b * ppm).astype(np.float32).reshape(H, W)
        val = cv2.remap(p["tex"], tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101).ravel()
        best[hit], lab[hit], img[hit] = lam[hit], k, val[hit]
    return np.clip(img, 0, 255).astype(np.uint8).reshape(H, W), lab.reshape(H, W)


def best_iou(true_lab, seg: PlaneSegmentation, k):
    lab = cv2.resize(seg.labels, (W, H), interpolation=cv2.INTER_NEAREST) if seg.labels.shape != (H, W) else seg.labels
    gt = true_lab == k
    return max((np.logical_and(gt, lab == j).sum() / np.logical_or(gt, lab == j).sum(), j) for j in seg.plane_ids())


@pytest.fixture(scope="module")
def two_view():
    planes = scene()
    img, lab = render(planes)
    aux, _ = render(planes, C=np.array([0.12, 0.03, 0.0]))   # aux camera 12 cm right, 3 cm down
    fv, fa = extract_features(img, INTR), extract_features(aux, INTR)
    return planes, img, lab, aux, fv, fa


def test_two_view_segmentation_matches_true_planes(two_view):
    _, img, lab, aux, fv, fa = two_view
    src = make_plane_source(PlaneConfig(source="two-view", erosion_px=0.0))
    view = View(img, fv, aux=View(aux, fa))
    seg = src.segment(view, INTR)
    assert seg.source == "two-view" and seg.labels.dtype == np.int16 and seg.scale == 1.0
    assert len(seg.plane_ids()) == 3
    got = [best_iou(lab, seg, k) for k in (1, 2, 3)]
    assert len({j for _, j in got}) == 3                      # three distinct labels
    for iou, _ in got:
        assert iou >= 0.8                                     # measured: 0.95, 0.99, 0.97
    # Keypoint lookup agrees with the truth for almost all keypoints inside a plane.
    lk = seg.label_of(fv.keypoints)
    mapping = {j: k for k, (_, j) in zip((1, 2, 3), got)}
    true_k = lab[np.rint(fv.keypoints[:, 1]).astype(int), np.rint(fv.keypoints[:, 0]).astype(int)]
    has = lk > 0
    assert np.mean([mapping[j] == t for j, t in zip(lk[has], true_k[has])]) > 0.97
    assert has.mean() > 0.85


def test_two_view_homographies_are_the_true_plane_homographies(two_view):
    planes, img, lab, aux, fv, fa = two_view
    seg, models = segment_two_view(img, aux, fv, fa, INTR, PlaneConfig())
    b = np.array([0.12, 0.03, 0.0])          # X_aux = X_view - b (same orientation)
    truth = []
    for p in planes:
        n, d = p["n"], p["n"] @ p["o"]       # plane n . X = d in the view frame
        truth.append(K @ (np.eye(3) - np.outer(b, n) / d) @ np.linalg.inv(K))
    ys, xs = np.mgrid[20:H:40, 20:W:40]
    found = set()
    for Hm in models.H:
        errs = []
        for k, Ht in enumerate(truth, 1):       # compared over the true plane's own pixels
            inside = lab[ys, xs] == k
            pts = np.c_[xs[inside], ys[inside], np.ones(inside.sum())]
            x, y = pts @ Hm.T, pts @ Ht.T
            errs.append(np.max(np.linalg.norm(x[:, :2] / x[:, 2:] - y[:, :2] / y[:, 2:], axis=1)))
        assert min(errs) < 0.6, errs                           # measured: 0.08, 0.11, 0.21 px
        found.add(int(np.argmin(errs)))
    assert found == {0, 1, 2}


def test_learned_tiny_onnx_models(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    # Synthetic BGR image: a red block (plane 1), a green block (plane 2), black elsewhere.
    img = np.zeros((H, W, 3), np.uint8)
    img[50:300, 60:500] = (0, 0, 255)
    img[350:600, 400:900] = (0, 255, 0)
    truth = np.zeros((H, W), np.int16)
    truth[50:300, 60:500] = 1
    truth[350:600, 400:900] = 2
    # 1x1 conv: logit0 = 0.5, logit1 = R, logit2 = G (input is RGB) -> argmax = the truth.
    w = np.zeros((3, 3, 1, 1), np.float32)
    w[1, 0], w[2, 1] = 1.0, 1.0
    bias = np.array([0.5, 0, 0], np.float32)

    def save(name, hw, argmax):
        inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, *hw])
        nodes = [helper.make_node("Conv", ["image", "w", "b"], ["logits"])]
        out_name, out_type, out_shape = "logits", TensorProto.FLOAT, [1, 3, *hw]
        if argmax:
            nodes.append(helper.make_node("ArgMax", ["logits"], ["labels"], axis=1, keepdims=1))
            out_name, out_type, out_shape = "labels", TensorProto.INT64, [1, 1, *hw]
        graph = helper.make_graph(nodes, name, [inp], [helper.make_tensor_value_info(out_name, out_type, out_shape)],
                                  [helper.make_tensor("w", TensorProto.FLOAT, w.shape, w.ravel()),
                                   helper.make_tensor("b", TensorProto.FLOAT, [3], bias)])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        onnx.checker.check_model(model)
        path = tmp_path / f"{name}.onnx"
        onnx.save(model, str(path))
        return str(path)

    feats = extract_features(texture(np.random.default_rng(0), 640).astype(np.uint8)[:H, :W])
    view = View(img, feats)
    for name, hw, argmax in (("dyn_logits", ["h", "w"], False), ("fixed_labels", [160, 240], True)):
        src = make_plane_source(PlaneConfig(source="learned", model_path=save(name, hw, argmax), erosion_px=0.0,
                                            label_max_side=480))
        seg = src.segment(view, INTR)
        assert seg.labels.shape == (320, 480) and seg.scale == 0.5
        up = cv2.resize(seg.labels, (W, H), interpolation=cv2.INTER_NEAREST)
        assert np.mean(up == truth) > 0.995, name              # measured: > 0.998 (block edges)
        assert seg.plane_ids() == [1, 2]
    eroded = make_plane_source(PlaneConfig(source="learned", model_path=save("e", ["h", "w"], False),
                                           erosion_px=10.0, label_max_side=480)).segment(view, INTR)
    assert (eroded.labels == 1).sum() == pytest.approx((250 - 20) * (440 - 20) / 4, rel=0.05)
    # Bad model files name the path.
    with pytest.raises(InputError, match="not found: '.*missing.onnx'"):
        make_plane_source(PlaneConfig(source="learned", model_path=str(tmp_path / "missing.onnx")))
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"this is not a protobuf")
    with pytest.raises(InputError, match="corrupt.onnx"):
        make_plane_source(PlaneConfig(source="learned", model_path=str(bad)))


def test_erosion_in_full_resolution_pixels():
    lab = np.zeros((200, 300), np.int16)
    lab[:, :150] = 1
    lab[:, 150:] = 2
    lab[50:150, 50:100] = 0
    seg = PlaneSegmentation(lab, 0.5, "ground-truth")          # labels at half resolution
    out = erode(seg, 8.0)                                       # 8 full-res px = 4 label px
    assert out.scale == 0.5 and out.source == "ground-truth"
    # Plane 1 shrinks away from plane 2 (x = 150), from the hole, not from the image border.
    assert out.labels[100, 145] == 1 and out.labels[100, 146] == 0
    assert out.labels[100, 154] == 2 and out.labels[100, 153] == 0
    assert out.labels[100, 0] == 1 and out.labels[100, 45] == 1 and out.labels[100, 46] == 0
    assert np.array_equal(erode(seg, 0.0).labels, lab)
    with pytest.raises(InputError, match="radius_px"):
        erode(seg, -1.0)


def test_fallback_clusters_ref_cur_matches_in_both_images():
    planes = scene(seed=2)
    ref, lab_ref = render(planes)
    ang = np.radians(2.0)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    cur, lab_cur = render(planes, R=R, C=np.array([0.25, -0.05, 0.1]))
    fr, fc = extract_features(ref, INTR), extract_features(cur, INTR)
    m = match_features(fr, fc, MatchConfig(ratio=0.8))
    cfg = PlaneConfig(source="fallback", erosion_px=0.0)
    seg_r, seg_c, models = segment_pair(View(ref, fr), View(cur, fc), m, INTR, cfg)
    assert models.n_models == 3 and seg_r.source == "fallback"
    for true_lab, seg in ((lab_ref, seg_r), (lab_cur, seg_c)):
        got = [best_iou(true_lab, seg, k) for k in (1, 2, 3)]
        assert [j for _, j in got] == [j for _, j in [best_iou(lab_ref, seg_r, k) for k in (1, 2, 3)]]
        assert min(i for i, _ in got) >= 0.8                   # measured: ref 0.94 0.98 0.93, cur 0.94 0.98 0.90
    via_source = make_plane_source(cfg).segment(View(ref, fr), INTR, partner=View(cur, fc), matches=m)
    assert np.array_equal(via_source.labels, seg_r.labels)
    with pytest.raises(InputError, match="partner and matches"):
        make_plane_source(cfg).segment(View(ref, fr), INTR)


def test_fit_homographies_separates_planes_and_rejects_outliers():
    rng = np.random.default_rng(5)
    Hs = [np.array([[1.0, 0, 20], [0, 1, 0], [0, 0, 1]]), np.array([[1.05, 0.02, -10], [0, 1.1, 5], [1e-4, 0, 1]])]
    p = rng.uniform(0, 900, (400, 2))
    truth = np.r_[np.ones(200, int), 2 * np.ones(150, int), np.zeros(50, int)]
    q = np.empty_like(p)
    for k, Hm in enumerate(Hs, 1):
        x = np.c_[p[truth == k], np.ones((truth == k).sum())] @ Hm.T
        q[truth == k] = x[:, :2] / x[:, 2:] + rng.normal(0, 0.3, ((truth == k).sum(), 2))
    q[truth == 0] = rng.uniform(0, 900, (50, 2))
    models = fit_homographies(p, q, 2.0, PlaneConfig())
    assert models.n_models == 2
    agree = np.mean(models.assignment[truth > 0] == truth[truth > 0])
    assert agree > 0.97 and np.mean(models.assignment[truth == 0] == 0) > 0.9


def test_bad_inputs(two_view):
    _, img, lab, aux, fv, fa = two_view
    src = make_plane_source(PlaneConfig())
    with pytest.raises(InputError, match="view.aux"):
        src.segment(View(img, fv), INTR)
    small = Intrinsics(K, W // 2, H // 2)
    with pytest.raises(InputError, match="does not match intrinsics"):
        src.segment(View(img, fv, aux=View(aux, fa)), small)
    with pytest.raises(InputError, match="unknown source 'planercnn'"):
        PlaneConfig(source="planercnn")
    with pytest.raises(InputError, match="erosion_px"):
        PlaneConfig(erosion_px=-1)


def test_parallel_planes_at_similar_depth_merge_documented_limit():
    """Pure translation b: H = K (I - b n^T / d) K^-1. Fronto-parallel planes at 4.0 and 4.1 m
    differ by f |b| (1/4.0 - 1/4.1) = 0.95 px < the 1.5 px inlier threshold: one plane;
    at 3.0 and 4.0 m (13 px apart) they separate."""
    rng = np.random.default_rng(6)
    b = np.array([0.12, 0.0, 0.0])
    n = np.array([0.0, 0.0, 1.0])

    def pairs(d, left):
        x = rng.uniform(0, W / 2, 300) + (0 if left else W / 2)
        p = np.c_[x, rng.uniform(0, H, 300)]
        Hm = K @ (np.eye(3) - np.outer(b, n) / d) @ np.linalg.inv(K)
        q = np.c_[p, np.ones(300)] @ Hm.T
        return p, q[:, :2] / q[:, 2:] + rng.normal(0, 0.2, (300, 2))

    cfg = PlaneConfig()
    thr = cfg.inlier_threshold(W, H)
    for d2, expected in ((4.1, 1), (3.0, 2)):
        (p1, q1), (p2, q2) = pairs(4.0, True), pairs(d2, False)
        models = fit_homographies(np.r_[p1, p2], np.r_[q1, q2], thr, cfg)
        assert models.n_models == expected, d2


def test_two_view_with_lens_distortion(two_view):
    """Same scene seen through a distorting lens: labels stay on the distorted pixel grid."""
    _, img, lab, aux, _, _ = two_view
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    intr = Intrinsics(K, W, H, dist)
    ys, xs = np.mgrid[0:H, 0:W]
    grid = np.c_[xs.ravel(), ys.ravel()].astype(np.float64).reshape(-1, 1, 2)
    g = cv2.undistortImagePoints(grid, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6))
    mx, my = (g.reshape(H, W, 2)[..., i].astype(np.float32) for i in (0, 1))
    d_img, d_aux = (cv2.remap(x, mx, my, cv2.INTER_CUBIC) for x in (img, aux))
    d_lab = cv2.remap(lab, mx, my, cv2.INTER_NEAREST)
    fv, fa = extract_features(d_img, intr), extract_features(d_aux, intr)
    seg = make_plane_source(PlaneConfig(erosion_px=0.0)).segment(View(d_img, fv, aux=View(d_aux, fa)), intr)
    ious = [best_iou(d_lab, seg, k)[0] for k in (1, 2, 3)]
    assert min(ious) >= 0.8, ious               # measured: 0.92, 0.95, 0.92
