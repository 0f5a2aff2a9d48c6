"""Rendered views of the twin's ChArUco board scene (twin/scenes/charuco_board.toml) for lens
calibration: the poses, and the images with the scene's true intrinsics (and distortion).

Used by benchmarks/charuco_calibration.py and tests/test_camera_calibration.py. Frames: the
scene's ``world`` (y down, the board in the plane z = 0.6 m facing -z) and OpenCV camera axes.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np

from acr.estimation.geometry import Pose
from acr.estimation.intrinsics_calibration import BoardSpec

from .render import Renderer
from .scene import load_scene, shipped_scene

SCENE = "charuco_board"
# The board of twin/scenes/charuco_board.toml (its texture: board_image(BOARD, 80)).
BOARD = BoardSpec("charuco", 9, 6, 0.030, 0.022, "DICT_5X5_100")
BOARD_CENTRE_M = np.array([0.0, 0.0, 0.6])
DISTANCE_M = (0.30, 0.45)       # the board fills a third to a half of the view
TILT_DEG = (20.0, 45.0)
ROLL_DEG = 25.0
AIM_JITTER_M = 0.04


def look_at(centre_m: np.ndarray, target_m: np.ndarray, roll_rad: float) -> Pose:
    """T_world_cam of a camera at ``centre_m`` looking at ``target_m`` (OpenCV axes: x right,
    y down; the world's y points down too), rolled by ``roll_rad`` about its optical axis."""
    z = target_m - centre_m
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Pose(R, centre_m.astype(np.float64))


def view_poses(n: int, seed: int) -> list[Pose]:
    """``n`` camera poses T_world_cam in front of the board (world frame of the scene): tilts of
    TILT_DEG[0]..TILT_DEG[1] towards azimuths spread evenly around the board (foreshortening in
    every direction constrains fx, fy and the principal point), jittered by the seed."""
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(n):
        d = rng.uniform(*DISTANCE_M)
        tilt = math.radians(rng.uniform(*TILT_DEG))
        azimuth = 2 * math.pi * (i + rng.uniform(-0.3, 0.3)) / n
        direction = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
        target = BOARD_CENTRE_M + np.array([*rng.uniform(-AIM_JITTER_M, AIM_JITTER_M, 2), 0.0])
        poses.append(look_at(BOARD_CENTRE_M + d * direction, target, math.radians(rng.uniform(-ROLL_DEG, ROLL_DEG))))
    return poses


def render_views(n: int, seed: int, out: Path | None = None, renderer: Renderer | None = None,
                 progress: bool = True) -> list[np.ndarray]:
    """The board seen from ``view_poses(n, seed)`` (BGR uint8, noise seeded); written as
    ``out/charuco_<seed>_<i>.png`` when ``out`` is given. Progress on stderr."""
    renderer = renderer or Renderer(load_scene(shipped_scene(SCENE)))
    images = []
    for i, T in enumerate(view_poses(n, seed)):
        img = renderer.render(T, "reference", seed * 1000 + i).image
        images.append(img)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(out / f"charuco_{seed}_{i:02d}.png"), img)
        if progress:
            print(f"  rendered view {i + 1}/{n}", file=sys.stderr, flush=True)
    return images
