"""Registration without given geometry (estimation/changes/register.py): every pair gets a map."""
import json

import cv2
import numpy as np
import pytest

from acr.daemon.cli import main
from acr.estimation.changes import ChangeRegion, Registration, RegistrationMethod, detect_changes, register
from acr.estimation.changes.align import register_homography
from acr.estimation.changes.register import dense_homography
from acr.estimation.errors import TooFewFeaturesError
from test_changes import FGCD, H, H_SHIFT, W, _changed, _shade, _texture, _warp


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
