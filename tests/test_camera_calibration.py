"""`acr camera calibrate`: ChArUco views rendered by the twin (true K and distortion known), and
chessboard views made by warping the board with a known K (a hand-made oracle)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from acr.daemon.cli import main
from acr.fileio.camera_file import load_camera_file
from acr.estimation.errors import InputError
from acr.estimation.intrinsics_calibration import BoardSpec, board_image, calibrate
from acr.twin.calibration_views import BOARD, SCENE, render_views
from acr.twin.scene import load_scene, shipped_scene

K_REL_TARGET = 0.005        # issue 12: K within 0.5 % of the twin's
CHARUCO_ARGS = ["--board", "charuco", "--squares-x", "9", "--squares-y", "6", "--square-mm", "30", "--marker-mm", "22"]


def test_charuco_calibration_of_the_twin(tmp_path, capsys):
    scene = load_scene(shipped_scene(SCENE))
    truth = scene.camera.intrinsics
    render_views(12, 1, tmp_path / "views", progress=False)      # 640x480: seconds per view
    files = sorted(str(p) for p in (tmp_path / "views").glob("*.png"))
    assert len(files) == 12
    out = tmp_path / "K.json"
    assert main(["camera", "calibrate", *files, *CHARUCO_ARGS, "--out", str(out)]) == 0
    assert "RMS" in capsys.readouterr().out
    cam = load_camera_file(out)                         # the format `acr estimate pose` reads
    K, K_true = cam.intrinsics.K, truth.K
    for (i, j) in ((0, 0), (1, 1), (0, 2), (1, 2)):
        assert abs(K[i, j] - K_true[i, j]) / K_true[i, j] < K_REL_TARGET, (i, j, K[i, j], K_true[i, j])
    assert (cam.intrinsics.width, cam.intrinsics.height) == (truth.width, truth.height)
    assert cam.intrinsics.dist[0] == pytest.approx(truth.dist[0], abs=0.015)        # k1 = -0.08
    # the distortion it found: undistorting with it moves an edge pixel as the true one does
    edge = np.array([[[5.0, 5.0]]])
    ud_est = cv2.undistortPoints(edge, K, cam.intrinsics.dist, P=K_true)
    ud_true = cv2.undistortPoints(edge, K_true, truth.dist, P=K_true)
    assert np.linalg.norm(ud_est - ud_true) < 2.0                  # px, at the far corner
    record = json.loads(out.read_text())
    assert 0 < record["rms_px"] < 0.5 and len(record["calibration"]["images_used"]) == 12
    assert record["calibration"]["board"]["marker_mm"] == 22.0


def _chessboard_views(K: np.ndarray, board: BoardSpec, n: int) -> list[np.ndarray]:
    """The board image mapped through H = K [r1 r2 t] S (S: board pixels to metres) at n poses."""
    px = 40
    img = board_image(board, px, margin_px=px)
    S = np.array([[board.square_m / px, 0, -board.square_m], [0, board.square_m / px, -board.square_m], [0, 0, 1]])
    rng = np.random.default_rng(4)
    views = []
    for i in range(n):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        R, _ = cv2.Rodrigues(rvec)
        w, h = board.squares_x * board.square_m, board.squares_y * board.square_m
        t = -R @ np.array([w / 2, h / 2, 0.0]) + np.array([0.0, 0.0, 0.45])
        H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        views.append(cv2.warpPerspective(img, H, (640, 480), flags=cv2.INTER_AREA, borderValue=128))
    return views


def test_chessboard_calibration_from_warped_views():
    K = np.array([[600.0, 0, 322.0], [0, 600.0, 236.0], [0, 0, 1]])
    board = BoardSpec("chessboard", 8, 6, 0.03)
    res = calibrate(_chessboard_views(K, board, 8), board, dist_model="none")
    assert len(res.views_used) == 8 and res.corners == 8 * 7 * 5
    assert res.rms_px < 0.3
    assert np.allclose(res.intrinsics.K, K, rtol=K_REL_TARGET)


def test_calibration_refusals(tmp_path, capsys):
    board = BoardSpec("chessboard", 8, 6, 0.03)
    blank = [np.full((480, 640), 128, np.uint8)] * 3
    with pytest.raises(InputError, match="found in 0 of 3 images, need 3"):
        calibrate(blank, board)
    with pytest.raises(InputError, match="image 1 is 320x240"):
        calibrate([blank[0], np.zeros((240, 320), np.uint8)], board)
    with pytest.raises(InputError, match="marker size"):
        BoardSpec("charuco", 9, 6, 0.03, 0.04)
    with pytest.raises(InputError, match="unknown ArUco dictionary"):
        BoardSpec("charuco", 9, 6, 0.03, 0.02, "DICT_9X9")
    img = tmp_path / "blank.png"
    cv2.imwrite(str(img), blank[0])
    assert main(["camera", "calibrate", str(img), *CHARUCO_ARGS, "--out", str(tmp_path / "K.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("acr: error: the board was found in 0 of 1 images") and err.count("\n") == 1
    assert not (tmp_path / "K.json").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"K": np.eye(3).tolist(), "width": 4, "height": 4, "rms_px": -1}))
    with pytest.raises(InputError, match="'rms_px' must be a non-negative"):
        load_camera_file(bad)
