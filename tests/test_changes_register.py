"""Registration without given geometry (estimation/changes/register.py): every pair gets a map."""
import json

import cv2
import numpy as np
import pytest

from acr.daemon.cli import main
from acr.estimation.changes import ChangeRegion, Registration, RegistrationMethod, detect_changes, register
from acr.estimation.camera_model import Intrinsics
from acr.estimation.changes.align import dense_warp_homography, depth_warp, register_homography
from acr.estimation.changes.register import RegisterConfig, dense_homography, refine_by_flow
from acr.estimation.errors import TooFewFeaturesError
from test_changes import FGCD, H, H_SHIFT, PATCH, W, _changed, _shade, _texture, _warp


def _corner_error(H_a, H_b, shape=(H, W)) -> float:
    h, w = shape
    c = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64).reshape(-1, 1, 2)
    return float(np.abs(cv2.perspectiveTransform(c, H_a) - cv2.perspectiveTransform(c, H_b)).max())


@pytest.fixture(scope="module")
def inverted_pair():
    """The current image with its contrast inverted (as relief under the opposite light: every
    shading gradient flips): SIFT descriptors flip with it, gradient magnitudes do not."""
    alb = _texture(1)
    ref = _shade(alb, 0.8, 0.0)
    cur = 255 - _warp(_shade(_changed(alb), 0.8, 0.0))
    return ref, cur


def test_features_fail_but_the_dense_alignment_registers_the_pair(inverted_pair):
    ref, cur = inverted_pair
    with pytest.raises(TooFewFeaturesError):          # what `acr estimate changes` exited 8 on
        register_homography(ref, cur)
    reg = register(ref, cur)
    assert reg.method is RegistrationMethod.DENSE and reg.confidence > 0.3
    assert _corner_error(reg.H_cur_ref, H_SHIFT) < 0.5


def test_a_loose_feature_homography_is_refined_densely():
    """Twenty inliers can be a loose homography: the dense stage, started from one 6 px off,
    lands on the true one; register() refines what the features found."""
    alb = _texture(1)
    ref, cur = _shade(alb, 0.8, 0.0), _warp(_shade(_changed(alb), 0.6, 0.3))
    off = np.array([[1.0, 0, 6.0], [0, 1.0, -4.0], [0, 0, 1.0]]) @ H_SHIFT
    H_dense, cc = dense_homography(ref, cur, off)
    assert _corner_error(off, H_SHIFT) >= 6 and _corner_error(H_dense, H_SHIFT) < 0.3 and cc > 0.5
    reg = register(ref, cur)
    assert reg.method is RegistrationMethod.REFINED and _corner_error(reg.H_cur_ref, H_SHIFT) < 0.3


def test_nothing_in_common_gives_identity_with_a_warning_and_a_map():
    rng = np.random.default_rng(3)
    ref = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 1.5)
    cur = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 1.5)
    res = detect_changes(ref, cur)
    reg = res.registration
    assert reg.method is RegistrationMethod.IDENTITY and reg.confidence == 0.0 and "identity" in reg.warning
    assert np.allclose(reg.H_cur_ref, np.eye(3))
    assert res.changed.shape == (H, W)
    assert res.regions_json()["registration"]["method"] == "identity"


def test_identity_of_differently_sized_images_keeps_the_field_of_view():
    rng = np.random.default_rng(4)
    ref = rng.integers(0, 255, (H, W), dtype=np.uint8)
    cur = rng.integers(0, 255, (H // 2, W // 2), dtype=np.uint8)
    reg = register(ref, cur)
    assert reg.method is RegistrationMethod.IDENTITY
    corners = cv2.perspectiveTransform(np.array([[[-0.5, -0.5]], [[W - 0.5, H - 0.5]]]), reg.H_cur_ref)
    assert np.allclose(corners.reshape(-1, 2), [[-0.5, -0.5], [W / 2 - 0.5, H / 2 - 0.5]])


def test_cli_maps_the_pair_features_could_not_register(inverted_pair, tmp_path, capsys):
    ref, cur = inverted_pair
    cv2.imwrite(str(tmp_path / "ref.png"), ref)
    cv2.imwrite(str(tmp_path / "cur.png"), cur)
    code = main(["estimate", "changes", "--ref", str(tmp_path / "ref.png"), "--cur", str(tmp_path / "cur.png"),
                 "--out", str(tmp_path / "out"), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    doc = json.loads(out)
    assert doc["registration"]["method"] == "dense" and (tmp_path / "out" / "change_map.png").is_file()
    assert np.abs(np.array(doc["H_cur_ref"]) - H_SHIFT).max() < 0.01


@pytest.mark.skipif(not (FGCD / "Db-1" / "GT.png").is_file(), reason=f"FGCD data absent ({FGCD})")
def test_real_pair_under_opposite_side_lights_is_registered_densely():
    """Db-1 (tune half) 1-1 vs 2-3: SIFT finds ~50 matches, under 20 consistent; the dense
    alignment lands within 2.5 px (corners) of the group's homography (environment light pair,
    the camera did not move within an observation)."""
    g = FGCD / "Db-1"
    H_group = register_homography(cv2.imread(str(g / "1-1.png")), cv2.imread(str(g / "2-1.png")))
    ref, cur = cv2.imread(str(g / "1-1.png")), cv2.imread(str(g / "2-3.png"))
    reg = register(ref, cur)
    assert reg.method is RegistrationMethod.DENSE
    assert _corner_error(reg.H_cur_ref, H_group, cur.shape[:2]) < 2.5


def test_region_confidence_carries_the_registration_confidence():
    alb = _texture(1)
    ref, cur = _shade(alb, 0.8, 0.0), _warp(_shade(_changed(alb), 0.6, 0.3))
    given = detect_changes(ref, cur, H_cur_ref=H_SHIFT)
    r = given.regions[0]
    assert r.confidence == pytest.approx(r.mean_probability) and given.registration.method is RegistrationMethod.GIVEN
    weak = Registration(H_SHIFT, RegistrationMethod.DENSE, 0.4)
    r2 = detect_changes(ref, cur, registration=weak).regions[0]
    assert r2.confidence == pytest.approx(0.4 * r2.mean_probability)
    assert ChangeRegion.from_json(r2.to_json()).confidence == pytest.approx(r2.confidence, abs=1e-4)


def test_flow_refinement_takes_a_coarse_homography_to_a_few_tenths_of_a_pixel():
    """What ECC at 960 px leaves at 1920 px (~1-2 px) is below the detector's 1 px tolerance
    after the LK refinement at the working resolution (the mechanism off: the coarse one stays)."""
    alb = _texture(1)
    ref, cur = _shade(alb, 0.8, 0.0), _warp(_shade(_changed(alb), 0.6, 0.3))
    coarse = np.array([[1.0, 0, 1.2], [0, 1.0, -0.9], [0, 0, 1.0]]) @ H_SHIFT
    fine = refine_by_flow(ref, cur, coarse)
    assert fine is not None and fine[1] >= 50
    assert _corner_error(coarse, H_SHIFT) > 1.0 and _corner_error(fine[0], H_SHIFT) < 0.25


@pytest.mark.skipif(not (FGCD / "Db-1" / "GT.png").is_file(), reason=f"FGCD data absent ({FGCD})")
def test_real_side_light_pair_at_1920_px_is_registered_within_a_pixel():
    """Db-1 (tune half) 1-7 against 1-3 (same camera, opposite side lights), resized to
    1920 x 1280 and the current one warped by a known homography: features fail, ECC's 960 px
    level leaves ~2 px (mean over the image), the refinement at the working resolution < 1.2 px."""
    g = FGCD / "Db-1"
    ref, cur0 = (cv2.resize(cv2.imread(str(g / f"1-{k}.png")), (1920, 1280), interpolation=cv2.INTER_CUBIC)
                 for k in (7, 3))
    G = np.array([[1.0, 0.003, 12.4], [-0.002, 1.0, -7.7], [2e-6, -3e-6, 1.0]])
    cur = cv2.warpPerspective(cur0, G, (1920, 1280), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    ys, xs = np.mgrid[0:1280:64, 0:1920:64]
    grid = np.c_[xs.ravel(), ys.ravel()].astype(np.float64).reshape(-1, 1, 2)

    def mean_error(Hm):
        return float(np.linalg.norm(cv2.perspectiveTransform(grid, Hm) - cv2.perspectiveTransform(grid, G), axis=2).mean())

    reg = register(ref, cur)
    coarse = register(ref, cur, config=RegisterConfig(flow_max_side=0))
    assert reg.method is RegistrationMethod.DENSE and mean_error(reg.H_cur_ref) < 1.2
    assert mean_error(coarse.H_cur_ref) > 1.5


def test_dense_alignment_from_identity_catches_a_shift_by_phase_correlation():
    """Features fail (inverted contrast) and the pair is 30 px apart: from identity alone ECC
    at 240 px does not reach it; phase correlation's shift is the second start."""
    alb = _texture(1)
    S = np.array([[1.0, 0, 30.0], [0, 1.0, -22.0], [0, 0, 1.0]])
    ref = _shade(alb, 0.8, 0.0)
    cur = 255 - cv2.warpPerspective(_shade(alb, 0.8, 0.0), S, (W, H), borderMode=cv2.BORDER_REFLECT)
    reg = register(ref, cur)
    assert reg.method is RegistrationMethod.DENSE and _corner_error(reg.H_cur_ref, S) < 0.5


PILLAR = (120, 280)      # reference columns of a pillar 2 m away, before a wall at 3 m


def _two_depth_scene(tx_m: float = 0.04, f: float = 500.0):
    """A pillar (reference columns PILLAR) at 2 m before a wall at 3 m; the camera moved by tx:
    x_cur = x_ref + f tx / Z. (ref, cur with a change on the wall, the reference depth map,
    intrinsics, the pillar's shift as a homography)."""
    alb = _texture(1)
    ref = _shade(alb, 0.8, 0.0)
    cur_src = _shade(_changed(alb), 0.6, 0.3)          # the change is at x 300-324: on the wall
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    cols = np.arange(W)[None, :]
    Z = np.where((cols >= PILLAR[0]) & (cols < PILLAR[1]), 2.0, 3.0) * np.ones((H, 1))
    d_near, d_far = f * tx_m / 2.0, f * tx_m / 3.0
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    # Each current pixel shows the pillar where that lands on it (it is in front), else the wall.
    x_near = xs - np.float32(d_near)
    on_pillar = (x_near >= PILLAR[0] - 0.5) & (x_near < PILLAR[1] - 0.5)
    map_x = np.where(on_pillar, x_near, xs - np.float32(d_far)).astype(np.float32)
    cur = cv2.remap(cur_src, map_x, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return ref, cur, Z, Intrinsics(K, W, H), np.array([[1.0, 0, d_near], [0, 1.0, 0], [0, 0, 1.0]])


def test_depth_aware_warp_compares_both_walls_where_one_homography_cannot():
    """One homography (the pillar's) leaves the wall 3.3 px off: false alarms there, and
    the structure cue's unit (its 90th percentile) grows 5x, which deafens the detector to weak
    changes; the reference warped with the pose and its depth (align.DenseWarp) leaves neither,
    and one homography from the images themselves cannot hold both depths either."""
    ref, cur, Z, intr, H_near = _two_depth_scene()
    truth = np.zeros((H, W), bool)
    x, y, w, h = PATCH
    d_far = round(500.0 * 0.04 / 3.0)
    truth[y:y + h, x + d_far:x + w + d_far] = True
    grown = cv2.dilate(truth.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    one = detect_changes(ref, cur, H_cur_ref=H_near)
    dense = depth_warp(Z, 1.0, intr, np.eye(3), np.array([0.04, 0, 0]))
    res = detect_changes(ref, cur, H_cur_ref=H_near, dense_warp=dense)
    assert (one.changed & ~grown).sum() > 30 and one.diagnostics["cue_units"][0] > 0.5
    assert (res.changed & ~grown).sum() < 10 and res.diagnostics["cue_units"][0] < 0.2
    assert (res.changed & truth).sum() > 0.9 * truth.sum()
    assert res.diagnostics["dense_warp_fraction"] > 0.9
    images = detect_changes(ref, cur)
    assert (images.changed & ~grown).sum() > 30


def test_dense_warp_homography_is_the_homography_of_a_planar_warp():
    Z = np.full((H // 4, W // 4), 2.5)
    K = np.array([[500.0, 0, (W - 1) / 2], [0, 500.0, (H - 1) / 2], [0, 0, 1.0]])
    dw = depth_warp(Z, 0.25, Intrinsics(K, W, H), np.eye(3), np.array([0.05, -0.02, 0.0]))
    G = dense_warp_homography(dw)
    assert np.allclose(G, [[1, 0, 10.0], [0, 1, -4.0], [0, 0, 1]], atol=1e-6)
