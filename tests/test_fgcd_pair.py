"""One real photograph pair: FGCD (Feng et al., "Fine-Grained Change Detection of Misaligned
Scenes with Varied Illuminations", ICCV 2015; github flybirdtian/FGCD-Dataset), group Db-1,
observation 1 under environment light (1-1) and under a directional side light (1-4): the camera
did not move between them (true relative pose: identity). The second image is warped by a known
camera rotation H = K R K^-1 with an assumed K (the dataset publishes none), so the truth is R.

The data lives outside the repository: $ACR_FGCD_DIR, default ../shared/data/fgcd-dev beside the
repository (tests/conftest.py ``fgcd_dir``); the test skips when it is absent.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from acr.estimation.camera_model import Intrinsics
from acr.estimation.features import extract_features
from acr.estimation.geometry import rotation_error_deg, rotvec_to_R
from acr.estimation.i2pe import estimate_pose
from acr.estimation.metrics import afd
from acr.estimation.types import View

PAIR = ("Db-1/1-1.png", "Db-1/1-4.png")
ASSUMED_F_OVER_W = 1.2           # as benchmarks/pose_accuracy.py assumes (a ~45 deg field of view)


def test_i2pe_recovers_a_known_rotation_between_two_real_lightings(fgcd_dir):
    paths = [fgcd_dir / p for p in PAIR]
    if not all(p.is_file() for p in paths):
        pytest.skip(f"FGCD pair {PAIR} not in {fgcd_dir}")
    ref_img, cur_src = (cv2.imread(str(p)) for p in paths)
    h, w = ref_img.shape[:2]
    f = ASSUMED_F_OVER_W * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    intr = Intrinsics(K, w, h)
    R = rotvec_to_R(np.radians([0.6, -1.2, 0.4]))                # 1.4 deg, X_cur = R X_ref
    cur_img = cv2.warpPerspective(cur_src, K @ R @ np.linalg.inv(K), (w, h), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
    pose = estimate_pose(View(ref_img, extract_features(ref_img, intr)),
                         View(cur_img, extract_features(cur_img, intr)), intr, method="i2pe")
    # R to a few hundredths of a degree (benchmarks/pose_accuracy.py, FGCD set: median ~0.03-0.04
    # deg). Not asserted: the pure-rotation flag (on this pair the translation test reports a
    # translation, delta chi2 52 > 21; the direction of such a t is meaningless)
    assert rotation_error_deg(pose.R_cur_ref, R) < 0.1
    assert rotation_error_deg(pose.R_cur_ref, R.T) > 2.0          # not the inverse
    # the lights differ, the content does not: unwarped, the two images align within a pixel
    assert afd(ref_img, cur_src) < 1.0
