"""True image displacement (estimation/metrics.py) against hand-computed oracles."""
from __future__ import annotations

import math

import numpy as np
import pytest

from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import InputError
from acr.estimation.geometry import rotvec_to_R
from acr.estimation.metrics import image_displacement_px, points_from_depth, project_px

K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 479.5], [0, 0, 1]])
INTR = Intrinsics(K, 1280, 960)


def _plane_points(z: float) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, 1279, 9), np.linspace(0, 959, 7))
    x, y = (u.ravel() - 639.5) / 1000.0, (v.ravel() - 479.5) / 1000.0
    return np.c_[x * z, y * z, np.full(x.size, z)]


def test_translation_parallel_to_a_frontal_plane_shifts_every_point_by_f_t_over_z():
    X = _plane_points(4.0)
    # 2 mm sideways at 4 m: f * t / Z = 1000 * 0.002 / 4 = 0.5 px, the same for every point
    assert image_displacement_px(X, np.eye(3), [0.002, 0.0, 0.0], INTR) == pytest.approx(0.5, abs=1e-12)
    assert image_displacement_px(X, np.eye(3), np.zeros(3), INTR) == 0.0


def test_roll_about_the_optical_axis_moves_a_point_by_its_chord():
    # a point at radius r (px) from the principal point, rotated by theta about the axis: 2 r sin(theta / 2)
    X = np.array([[0.3, 0.0, 2.0], [0.0, -0.1, 3.0]])           # r = 150 px and 33.33 px
    theta = math.radians(0.5)
    got = image_displacement_px(X, rotvec_to_R([0, 0, theta]), np.zeros(3), INTR)
    assert got == pytest.approx(np.mean([2 * 150 * math.sin(theta / 2), 2 * (100 / 3) * math.sin(theta / 2)]), rel=1e-9)


def test_distortion_is_applied_to_both_images_and_points_behind_are_refused():
    dist = Intrinsics(K, 1280, 960, np.array([-0.1, 0.02, 0.0, 0.0, 0.0]))
    X = np.array([[0.4, 0.3, 2.0]])
    # barrel distortion shrinks the radial shift of an off-axis point moved outwards
    t = np.array([-0.002, 0.0, 0.0])
    x, r2 = 0.2, 0.2 ** 2 + 0.15 ** 2
    u0 = 1000 * x * (1 - 0.1 * r2 + 0.02 * r2 ** 2)
    x1 = (0.4 - 0.002) / 2.0
    r21 = x1 ** 2 + 0.15 ** 2
    u1, v1 = 1000 * x1 * (1 - 0.1 * r21 + 0.02 * r21 ** 2), 1000 * 0.15 * (1 - 0.1 * r21 + 0.02 * r21 ** 2)
    v0 = 1000 * 0.15 * (1 - 0.1 * r2 + 0.02 * r2 ** 2)
    assert image_displacement_px(X, np.eye(3), t, dist) == pytest.approx(math.hypot(u1 - u0, v1 - v0), rel=1e-6)
    with pytest.raises(InputError, match="no reference point in front"):
        image_displacement_px(X, np.eye(3), [0.0, 0.0, -3.0], INTR)


@pytest.mark.parametrize("dist", [None, np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])])
def test_points_from_depth_reproject_onto_their_pixels(dist):
    intr = INTR if dist is None else Intrinsics(K, 1280, 960, dist)
    depth = np.full((960, 1280), 3.5)
    depth[:100] = np.inf                                    # background: no point
    X = points_from_depth(depth, intr, step=40)
    assert len(X) == (len(range(0, 960, 40)) - 3) * len(range(0, 1280, 40))
    np.testing.assert_allclose(X[:, 2], 3.5)
    v, u = np.mgrid[120:960:40, 0:1280:40]
    np.testing.assert_allclose(project_px(X, intr), np.c_[u.ravel(), v.ravel()], atol=1e-6)


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    """Blob texture with corners at many scales (SIFT-friendly), uint8."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 3.0, 6.0):
        img += cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


@pytest.mark.parametrize("dx, dy, working_max_side", [(7, -4, 1920), (12, 5, 320)])
def test_afd_of_a_known_shift_is_its_length(dx, dy, working_max_side):
    """AFD (Eq. 21) of an image and its copy shifted by (dx, dy) px is sqrt(dx^2 + dy^2), also
    when SIFT runs on a downscaled copy (the distances are in full-resolution pixels)."""
    from acr.estimation.metrics import afd

    big = _texture(480 + 40, 640 + 40, seed=3)
    a = big[20:500, 20:660]
    b = big[20 - dy:500 - dy, 20 - dx:660 - dx]           # content moves by (+dx, +dy)
    assert afd(a, b, working_max_side=working_max_side) == pytest.approx(math.hypot(dx, dy), abs=0.05)
    assert afd(a, a, working_max_side=working_max_side) == pytest.approx(0.0, abs=1e-9)
