"""Lens calibration from images of a ChArUco or chessboard target (OpenCV calib3d + aruco).

``calibrate(images, board)`` detects the board's inner corners in every image (ChArUco:
``cv2.aruco.CharucoDetector.detectBoard``, which works with the board partly out of view;
chessboard: ``cv2.findChessboardCornersSB``, which needs the whole board), then runs
``cv2.calibrateCamera`` and returns full-resolution ``Intrinsics`` with the distortion and the
RMS reprojection error in pixels. Views whose corners cannot be used are listed with the reason,
never silently dropped. Board geometry in metres (the object frame: the board plane, z = 0).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np

from .camera_model import Intrinsics
from .errors import InputError

BOARD_KINDS: Final = ("charuco", "chessboard")
# Distortion models: OpenCV flags and the number of coefficients written (k1 k2 p1 p2 [k3]).
DIST_MODELS: Final = {
    "none": (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, 0),
    "k1k2": (cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, 5),
    "k1k2p1p2": (cv2.CALIB_FIX_K3, 5),
    "k1k2p1p2k3": (0, 5),
}
# A view needs enough corners to constrain a homography well beyond its 8 degrees of freedom;
# calibrateCamera itself accepts 4 (OpenCV's documentation), which makes noisy views dominate.
MIN_CORNERS_PER_VIEW: Final = 12
MIN_VIEWS: Final = 3                 # Zhang's method: 3 views for the 5 pinhole parameters
CRITERIA: Final = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration target. ``squares_x`` x ``squares_y`` squares of ``square_m``; ChArUco
    markers of ``marker_m`` from ``dictionary`` (a cv2.aruco DICT_* name); ``legacy``: the
    pre-4.6 ChArUco layout (boards with an even number of rows printed by older tools)."""

    kind: str
    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise InputError(f"board: kind '{self.kind}' is not one of {', '.join(BOARD_KINDS)}")
        if not (2 <= self.squares_x <= 100 and 2 <= self.squares_y <= 100):
            raise InputError(f"board: {self.squares_x}x{self.squares_y} squares; each side needs 2..100")
        if not 0 < self.square_m < 10:
            raise InputError(f"board: square size {self.square_m} m must be in (0, 10)")
        if self.kind == "charuco":
            if not 0 < self.marker_m < self.square_m:
                raise InputError(f"board: marker size {self.marker_m} m must be in (0, square size {self.square_m})")
            if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
                raise InputError(f"board: unknown ArUco dictionary '{self.dictionary}' (e.g. DICT_5X5_100)")
            n_markers = (self.squares_x * self.squares_y) // 2
            if n_markers > _dictionary(self.dictionary).bytesList.shape[0]:
                raise InputError(f"board: {n_markers} markers do not fit in {self.dictionary}")

    @property
    def inner_corners(self) -> tuple[int, int]:
        return self.squares_x - 1, self.squares_y - 1

    def charuco(self) -> "cv2.aruco.CharucoBoard":
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m,
                                       _dictionary(self.dictionary))
        board.setLegacyPattern(self.legacy)
        return board

    def object_corners(self) -> np.ndarray:
        """Inner corners in the board frame (metres, z = 0), row-major: the chessboard order."""
        nx, ny = self.inner_corners
        xx, yy = np.meshgrid(np.arange(1, nx + 1), np.arange(1, ny + 1))
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(nx * ny)], axis=1) * self.square_m


def _dictionary(name: str):
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def board_image(board: BoardSpec, px_per_square: int, margin_px: int = 0) -> np.ndarray:
    """The board to print (or to texture a twin scene with), grey uint8."""
    w = board.squares_x * px_per_square + 2 * margin_px
    h = board.squares_y * px_per_square + 2 * margin_px
    if board.kind == "charuco":
        return board.charuco().generateImage((w, h), marginSize=margin_px)
    img = np.full((h, w), 255, np.uint8)
    for r in range(board.squares_y):
        for c in range(board.squares_x):
            if (r + c) % 2 == 0:
                y, x = margin_px + r * px_per_square, margin_px + c * px_per_square
                img[y:y + px_per_square, x:x + px_per_square] = 0
    return img


@dataclass(frozen=True)
class ViewCorners:
    """The corners found in one image: board-frame points (metres) and their pixels."""

    object_points: np.ndarray      # Nx3
    image_points: np.ndarray       # Nx2, full-resolution pixels


def detect_corners(image: np.ndarray, board: BoardSpec) -> ViewCorners:
    """The board's inner corners in ``image``; InputError says why a view is unusable."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if board.kind == "charuco":
        cboard = board.charuco()
        corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(cboard).detectBoard(grey)
        if ids is None or len(ids) < MIN_CORNERS_PER_VIEW:
            n_markers = 0 if marker_ids is None else len(marker_ids)
            raise InputError(f"{0 if ids is None else len(ids)} ChArUco corners ({n_markers} markers) found, "
                             f"need {MIN_CORNERS_PER_VIEW}" + ("; a board with an even number of rows may need "
                                                               "--legacy" if n_markers and ids is None else ""))
        if cboard.checkCharucoCornersCollinear(ids):
            raise InputError("the ChArUco corners found are collinear")
        obj, img = cboard.matchImagePoints(corners, ids)
        return ViewCorners(obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64))
    found, corners = cv2.findChessboardCornersSB(grey, board.inner_corners, flags=cv2.CALIB_CB_ACCURACY)
    if not found:
        raise InputError(f"no {board.inner_corners[0]}x{board.inner_corners[1]} chessboard corners found "
                         "(the whole board must be in view)")
    return ViewCorners(board.object_corners(), corners.reshape(-1, 2).astype(np.float64))


@dataclass(frozen=True)
class CalibrationResult:
    intrinsics: Intrinsics
    rms_px: float                               # RMS reprojection error over all corners used
    views_used: tuple[int, ...]                 # indices into the images given
    per_view_rms_px: tuple[float, ...]          # one per used view
    rejected: tuple[tuple[int, str], ...]       # (index, why) of the views not used
    corners: int                                # corners used in total


def calibrate(images: Sequence[np.ndarray], board: BoardSpec, *, dist_model: str = "k1k2") -> CalibrationResult:
    """Intrinsics (full resolution, the images' size) from several views of ``board``."""
    if dist_model not in DIST_MODELS:
        raise InputError(f"distortion model '{dist_model}' is not one of {', '.join(DIST_MODELS)}")
    if not images:
        raise InputError("no images given")
    size = images[0].shape[:2]
    views: list[ViewCorners] = []
    used: list[int] = []
    rejected: list[tuple[int, str]] = []
    for i, img in enumerate(images):
        if img.shape[:2] != size:
            raise InputError(f"image {i} is {img.shape[1]}x{img.shape[0]}, the first is {size[1]}x{size[0]}: "
                             "calibrate one camera mode at a time")
        try:
            views.append(detect_corners(img, board))
            used.append(i)
        except InputError as exc:
            rejected.append((i, str(exc)))
    if len(views) < MIN_VIEWS:
        why = "; ".join(f"image {i}: {r}" for i, r in rejected[:3])
        raise InputError(f"the board was found in {len(views)} of {len(images)} images, need {MIN_VIEWS}"
                         + (f" ({why})" if why else ""))
    flags, n_dist = DIST_MODELS[dist_model]
    obj = [v.object_points.astype(np.float32) for v in views]
    pts = [v.image_points.astype(np.float32) for v in views]
    h, w = size
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, pts, (w, h), None, None, flags=flags, criteria=CRITERIA)
    per_view = []
    for o, p, rv, tv in zip(obj, pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=1)))))
    coeffs = np.asarray(dist, np.float64).ravel()[:n_dist]
    return CalibrationResult(Intrinsics(K, w, h, coeffs), float(rms), tuple(used), tuple(per_view),
                             tuple(rejected), int(sum(len(o) for o in obj)))
