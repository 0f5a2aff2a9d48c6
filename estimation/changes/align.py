"""Residual alignment of the reference onto the current image: per pixel, per plane or by one homography.

Frames: ``H_cur_ref`` maps full-resolution reference pixels to current pixels (x_cur ~ H x_ref).
Per pixel where a ``DenseWarp`` is known (``depth_warp``: a reference depth map and the pose
X_cur = R_cur_ref X_ref + t_cur_ref); per plane elsewhere: each reference plane region is warped
by its own homography; pixels no plane covers use the global homography
(``register_homography``: RootSIFT matches, when the caller has no geometry).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError, TooFewFeaturesError
from ..features import FeatureConfig, MatchConfig, extract_features, match_features
from ..camera_model import Intrinsics
from ..types import Features, PlaneSegmentation

# RANSAC threshold of the fallback homography (full-res px): the residual loop leaves < 1 px on
# planar sites; 2 px keeps the matches of slightly non-planar relief.
RANSAC_PX = 2.0
# Fewest inliers for a homography we trust (global or per plane); a plane below it uses the global one.
MIN_INLIERS = 20
# Plane borders are masked over this many full-res px: two warps meet there (occlusion edges).
BORDER_PX = 3
# Dense warp inversion: fixed-point steps, the residual (full-res px) below which a pixel counts
# as converged, and the jump between neighbours (full-res px beyond their spacing) that marks a
# tear of the warp (an occlusion edge).
DENSE_STEPS = 4
DENSE_CONVERGED_PX = 0.1
DENSE_TEAR_PX = 1.0


@dataclass(frozen=True)
class PlaneWarp:
    """One reference plane (label in the reference PlaneSegmentation) and its H_cur_ref."""

    label: int
    H_cur_ref: np.ndarray


@dataclass(frozen=True)
class DenseWarp:
    """A per-pixel warp (a non-planar scene seen from a moved camera): ``x_cur``, ``y_cur``
    (h, w) float32, the full-res current pixel of the reference full-res pixel
    (``step_px`` * (j, i) + ``offset_px``) of grid node (i, j); nan where unknown (no depth).
    Where it is known it replaces the plane warps and the global homography."""

    x_cur: np.ndarray
    y_cur: np.ndarray
    step_px: float
    offset_px: float = 0.0
    source: str = "pose+depth"

    def __post_init__(self) -> None:
        if self.x_cur.shape != self.y_cur.shape or self.x_cur.ndim != 2 or min(self.x_cur.shape) < 2:
            raise InputError("changes: a dense warp needs two equal 2-D maps of at least 2 x 2 nodes")
        if not self.step_px > 0:
            raise InputError(f"changes: dense warp step_px must be > 0, got {self.step_px}")

    def coverage(self) -> float:
        return float(np.mean(np.isfinite(self.x_cur) & np.isfinite(self.y_cur)))


@dataclass(frozen=True)
class Alignment:
    """The reference as seen from the current camera, at working resolution.

    ``ref_in_cur``: the reference image warped into the current frame; ``valid``: bool, where a
    reference pixel landed; ``border``: bool, plane borders (not comparable); ``H_cur_ref``: the
    global homography (full-res px); ``per_plane``: number of planes warped by their own H.
    """

    ref_in_cur: np.ndarray
    valid: np.ndarray
    border: np.ndarray
    H_cur_ref: np.ndarray
    per_plane: int
    dense_fraction: float = 0.0


def _S(scale: float) -> np.ndarray:
    """Full-res -> working pixels (pixel-centre convention, as Intrinsics.scaled)."""
    return np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5], [0, 0, 1.0]])


def fit_homography(x_ref: np.ndarray, x_cur: np.ndarray) -> tuple[np.ndarray, int] | None:
    """H_cur_ref by RANSAC on (N,2) full-res correspondences, or None under MIN_INLIERS inliers."""
    if len(x_ref) < MIN_INLIERS:
        return None
    H, inl = cv2.findHomography(np.asarray(x_ref, np.float64), np.asarray(x_cur, np.float64),
                                cv2.USAC_MAGSAC, RANSAC_PX, maxIters=5000, confidence=0.9999)
    if H is None or inl is None or int(inl.sum()) < MIN_INLIERS:
        return None
    return H / H[2, 2], int(inl.sum())


def register_homography(ref: np.ndarray, cur: np.ndarray, ref_features: Features | None = None,
                        cur_features: Features | None = None, with_inliers: bool = False):
    """H_cur_ref (full-res px) from RootSIFT matches (with its number of inliers if
    ``with_inliers``); TooFewFeaturesError when none is trusted."""
    fr = ref_features if ref_features is not None else extract_features(ref, None, FeatureConfig())
    fc = cur_features if cur_features is not None else extract_features(cur, None, FeatureConfig())
    m = match_features(fr, fc, MatchConfig(ratio=0.8, mutual=True))
    fit = fit_homography(fr.points[m.idx_a], fc.points[m.idx_b])
    if fit is None:
        raise TooFewFeaturesError(f"changes: no homography between the images ({len(m)} matches, "
                                  f"need {MIN_INLIERS} consistent ones)")
    return fit if with_inliers else fit[0]


def plane_warps_from_matches(x_ref: np.ndarray, x_cur: np.ndarray, planes: PlaneSegmentation | None
                             ) -> tuple[np.ndarray, list[PlaneWarp]]:
    """(global H_cur_ref, per-plane warps) from inlier correspondences of the final pose
    (full-res px) grouped by the reference plane they fall on. TooFewFeaturesError without a
    global homography."""
    fit = fit_homography(x_ref, x_cur)
    if fit is None:
        raise TooFewFeaturesError(f"changes: {len(x_ref)} correspondences give no homography")
    warps = []
    if planes is not None:
        lab = planes.label_of(x_ref)
        for k in planes.plane_ids():
            sel = lab == k
            f = fit_homography(x_ref[sel], x_cur[sel])
            if f is not None:
                warps.append(PlaneWarp(k, f[0]))
    return fit[0], warps


def depth_warp(depth_m: np.ndarray, depth_scale: float, intrinsics: Intrinsics, R_cur_ref: np.ndarray,
               t_cur_ref: np.ndarray, source: str = "pose+depth") -> DenseWarp:
    """The forward warp of a reference with a depth map: ``depth_m`` (h, w) reference camera-frame
    Z (metres, nan unknown) on the grid label_xy = full_xy * ``depth_scale`` (the survey's
    convention: node (i, j) is the full-res pixel ((j, i) + 0.5) / depth_scale - 0.5), the
    reference camera's ``intrinsics`` (distortion included; the current camera is the same) and
    the pose X_cur = R_cur_ref X_ref + t_cur_ref (metres)."""
    Z = np.asarray(depth_m, np.float64)
    if Z.ndim != 2 or not depth_scale > 0:
        raise InputError("changes: a depth warp needs a 2-D depth map and a positive scale")
    h, w = Z.shape
    step, off = 1.0 / depth_scale, 0.5 / depth_scale - 0.5
    ys, xs = np.mgrid[0:h, 0:w]
    px = np.c_[xs.ravel() * step + off, ys.ravel() * step + off]
    z = Z.ravel()
    ok = np.isfinite(z) & (z > 0)
    xn = np.empty((ok.sum(), 2))
    if intrinsics.has_distortion:
        xn[:] = cv2.undistortPoints(px[ok].reshape(-1, 1, 2), intrinsics.K, intrinsics.dist).reshape(-1, 2)
    else:
        xn[:] = (px[ok] - intrinsics.K[:2, 2]) / np.diag(intrinsics.K)[:2]
    X = np.c_[xn, np.ones(len(xn))] * z[ok, None]
    Xc = X @ np.asarray(R_cur_ref, np.float64).T + np.asarray(t_cur_ref, np.float64).reshape(1, 3)
    front = Xc[:, 2] > 1e-6
    uv = np.full((len(Xc), 2), np.nan)
    if front.any():
        dist = intrinsics.dist if intrinsics.has_distortion else np.zeros(5)
        uv[front] = cv2.projectPoints(Xc[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K,
                                      dist)[0].reshape(-1, 2)
    full = np.full((h * w, 2), np.nan)
    full[ok] = uv
    return DenseWarp(full[:, 0].reshape(h, w).astype(np.float32), full[:, 1].reshape(h, w).astype(np.float32),
                     step, off, source)


def dense_warp_homography(dense: DenseWarp, max_nodes: int = 4000) -> np.ndarray | None:
    """H_cur_ref (full-res px) fitted by least squares to the warp's known nodes (None with fewer
    than MIN_INLIERS): the global geometry where the warp has none."""
    ok = np.isfinite(dense.x_cur) & np.isfinite(dense.y_cur)
    iy, ix = np.nonzero(ok)
    if len(iy) < MIN_INLIERS:
        return None
    sel = np.linspace(0, len(iy) - 1, min(len(iy), max_nodes)).astype(np.int64)
    iy, ix = iy[sel], ix[sel]
    x_ref = np.c_[ix, iy] * dense.step_px + dense.offset_px
    x_cur = np.c_[dense.x_cur[iy, ix], dense.y_cur[iy, ix]]
    H, _ = cv2.findHomography(x_ref.astype(np.float64), x_cur.astype(np.float64), 0)
    return None if H is None else H / H[2, 2]


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 grid at (x, y) grid coordinates (nan outside, nan spreads)."""
    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


def invert_dense_warp(dense: DenseWarp, cur_shape: tuple[int, int], scale: float, H_cur_ref: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(map_x, map_y, border) at working resolution: for each current working pixel the working
    reference pixel it shows (nan where the warp is unknown or did not converge) and the
    occlusion edges. The forward warp is inverted by fixed-point steps x_ref += x_cur - f(x_ref)
    from the homography's inverse (a near pose: f is close to a shift, the steps contract)."""
    h, w = cur_shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xc, yc = (xs + 0.5) / scale - 0.5, (ys + 0.5) / scale - 0.5       # full-res current pixels
    Hi = np.linalg.inv(np.asarray(H_cur_ref, np.float64))
    den = Hi[2, 0] * xc + Hi[2, 1] * yc + Hi[2, 2]
    xr = ((Hi[0, 0] * xc + Hi[0, 1] * yc + Hi[0, 2]) / den).astype(np.float32)
    yr = ((Hi[1, 0] * xc + Hi[1, 1] * yc + Hi[1, 2]) / den).astype(np.float32)
    fx, fy = dense.x_cur.astype(np.float32), dense.y_cur.astype(np.float32)
    g = np.float32(1.0 / dense.step_px)
    off = np.float32(dense.offset_px)
    for _ in range(DENSE_STEPS):
        gx, gy = (xr - off) * g, (yr - off) * g
        ex, ey = xc - _sample(fx, gx, gy), yc - _sample(fy, gx, gy)
        xr, yr = xr + ex, yr + ey
    converged = np.hypot(ex, ey) < DENSE_CONVERGED_PX
    xr[~converged], yr[~converged] = np.nan, np.nan
    # Occlusion edges: where the warp folds or tears, neighbours' reference pixels jump.
    step = np.float32(1.0 / scale)
    jump = np.zeros((h, w), bool)
    for a, along_x, along_y in ((xr, step, 0.0), (yr, 0.0, step)):
        jump[:, 1:] |= np.abs(np.diff(a, axis=1) - along_x) > DENSE_TEAR_PX
        jump[1:, :] |= np.abs(np.diff(a, axis=0) - along_y) > DENSE_TEAR_PX
    sx, sy = xr * np.float32(scale) + np.float32(0.5 * scale - 0.5), yr * np.float32(scale) + np.float32(0.5 * scale - 0.5)
    return sx, sy, jump


def align(ref_work: np.ndarray, cur_shape: tuple[int, int], scale: float, H_cur_ref: np.ndarray,
          planes: PlaneSegmentation | None = None, warps: list[PlaneWarp] | tuple = (),
          dense: DenseWarp | None = None) -> Alignment:
    """Warp the working-resolution reference into the current working frame (see Alignment)."""
    H = np.asarray(H_cur_ref, np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise InputError("changes: H_cur_ref must be a finite invertible 3x3 matrix")
    h, w = cur_shape
    S = _S(scale)
    Hw = S @ H @ np.linalg.inv(S)
    flags = cv2.INTER_LINEAR
    out = cv2.warpPerspective(ref_work, Hw, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    ones = np.full(ref_work.shape[:2], 255, np.uint8)
    valid = cv2.warpPerspective(ones, Hw, (w, h), flags=cv2.INTER_NEAREST) > 0
    border = np.zeros((h, w), bool)
    r = max(1, int(round(BORDER_PX * scale)))
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)         # the border's dilation (BORDER_PX)
    if planes is not None and warps:
        # Reference labels at working resolution, then each warped plane overwrites its pixels.
        lab_ref = cv2.resize(planes.labels.astype(np.int16), (ref_work.shape[1], ref_work.shape[0]),
                             interpolation=cv2.INTER_NEAREST)
        lab_cur = cv2.warpPerspective(lab_ref, Hw, (w, h), flags=cv2.INTER_NEAREST)
        for pw in warps:
            Hk = S @ np.asarray(pw.H_cur_ref, np.float64) @ np.linalg.inv(S)
            mk = cv2.warpPerspective((lab_ref == pw.label).astype(np.uint8), Hk, (w, h),
                                     flags=cv2.INTER_NEAREST) > 0
            if not mk.any():
                continue
            wk = cv2.warpPerspective(ref_work, Hk, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
            out[mk] = wk[mk]
            lab_cur[mk] = pw.label
        border = cv2.dilate(lab_cur, k) != cv2.erode(lab_cur, k)
    dense_fraction = 0.0
    if dense is not None:
        mx, my, tear = invert_dense_warp(dense, (h, w), scale, H)
        known = np.isfinite(mx) & np.isfinite(my)
        if known.any():
            wd = cv2.remap(ref_work, np.nan_to_num(mx, nan=-1e4), np.nan_to_num(my, nan=-1e4), flags,
                           borderMode=cv2.BORDER_REPLICATE)
            hr, wr = ref_work.shape[:2]
            inside = known & (mx > -0.5) & (my > -0.5) & (mx < wr - 0.5) & (my < hr - 0.5)
            out[known] = wd[known]
            valid = np.where(known, inside, valid)
            # Where the depth-aware warp holds, the plane borders are no longer where two warps
            # meet; its own tears (occlusion edges) are.
            tear = cv2.dilate(tear.astype(np.uint8), k) > 0
            border = np.where(known, tear, border | (cv2.dilate(known.astype(np.uint8), k) > 0) & ~known)
            dense_fraction = float(known.mean())
    return Alignment(out, valid, border, H, len(warps), dense_fraction)
