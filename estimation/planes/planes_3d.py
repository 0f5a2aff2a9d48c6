"""Planes fitted in 3-D to the survey's triangulated reference points, and their image masks.

Frame: the reference camera. A plane n . X = d (n unit, d > 0 metres) is fitted in inverse depth,
which is linear in the normalised image coordinates: with X = D (x, y, 1),
1/D = (n_x x + n_y y + n_z) / d = p . (x, y, 1). Each point's inverse depth has the sigma of its
triangulation (sigma_D / D^2), so the fit is a weighted linear least squares and its covariance
gives each pixel's depth uncertainty. Sequential RANSAC finds the planes; planes whose normals
and offsets agree are merged; each plane's mask comes from the survey views warped onto the
reference by the plane's homography (photometric residual summed over views), the nearest
inlier keypoint deciding where texture is poor.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera_model import Intrinsics
from ..features import undistort_pixels
from .base import PlaneConfig, label_scale, label_shape
from .multi_homography import clean_labels, model_hulls_full, seed_labels
from .two_view import PHOTO_EXPLAINED, TEXTURE_MIN, aux_maps, label_grey

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Plane3DConfig:
    """``inlier_sigmas``: a point is on a plane when its inverse-depth residual is within this many
    of its own sigmas (3: chi-square 1 dof, 99.7 %), and ``inlier_floor_rel`` of its depth (the
    relief of a real wall, our choice: 0.3 %, 3 cm at 10 m). ``min_inliers``: a plane needs this many
    points. ``merge_angle_deg``/``merge_offset_sigmas``: two planes merge when their normals are
    within this angle and each one's inliers sit, in median, within this many sigmas of the other.
    ``iterations``: RANSAC draws per plane."""

    inlier_sigmas: float = 3.0
    inlier_floor_rel: float = 0.003
    min_inliers: int = 20
    max_planes: int = 12
    iterations: int = 400
    merge_angle_deg: float = 2.0
    merge_offset_sigmas: float = 1.5
    seed: int = 0


@dataclass(frozen=True)
class Plane3D:
    """n_ref . X_ref = d_m (reference camera frame); ``p`` the inverse-depth parameters
    (p = n / d) and ``cov_p`` their 3x3 covariance; ``inliers`` indices into the points given;
    ``model_sigma_rel``: relative depth spread about the plane beyond the points' own noise
    (relief, slight curvature)."""

    normal: np.ndarray
    d_m: float
    p: np.ndarray
    cov_p: np.ndarray
    inliers: np.ndarray
    model_sigma_rel: float


def _fit(v: np.ndarray, rho: np.ndarray, s_rho: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted LS of rho = v . p; returns p, cov_p (scaled by the reduced chi-square when > 1)
    and the relative model spread."""
    w = 1.0 / s_rho
    A = v * w[:, None]
    p, *_ = np.linalg.lstsq(A, rho * w, rcond=None)
    r = (rho - v @ p) * w
    dof = max(len(rho) - 3, 1)
    chi2 = float(r @ r) / dof
    cov = np.linalg.pinv(A.T @ A) * max(chi2, 1.0)
    rel = (rho - v @ p) / np.maximum(v @ p, 1e-12)
    model = float(np.sqrt(max(np.median(rel ** 2) * 2.2 - np.median((s_rho / rho) ** 2), 0.0)))
    return p, cov, model


def _residual_sigmas(v: np.ndarray, rho: np.ndarray, s_rho: np.ndarray, p: np.ndarray,
                     config: Plane3DConfig) -> np.ndarray:
    """|residual| / allowed, per point (<= 1: inlier)."""
    allowed = np.maximum(config.inlier_sigmas * s_rho, config.inlier_floor_rel * rho)
    return np.abs(rho - v @ p) / allowed


def _plane(p: np.ndarray, cov: np.ndarray, inl: np.ndarray, model: float) -> Plane3D:
    n = float(np.linalg.norm(p))
    return Plane3D(p / n, 1.0 / n, p, cov, inl, model)


def fit_planes_3d(v: np.ndarray, depth_m: np.ndarray, sigma_m: np.ndarray, config: Plane3DConfig) -> list[Plane3D]:
    """Planes among points X_i = depth_m[i] * v[i] (v: (N,3) rays with unit Z, reference camera
    frame), largest first, merged where they agree."""
    rho = 1.0 / depth_m
    s_rho = sigma_m / depth_m ** 2
    rng = np.random.default_rng(config.seed)
    free = np.ones(len(rho), bool)
    planes: list[Plane3D] = []
    for _ in range(config.max_planes):
        cand = np.flatnonzero(free)
        if len(cand) < config.min_inliers:
            break
        best, best_score = None, 0.0
        for _ in range(config.iterations):
            tri = cand[rng.choice(len(cand), 3, replace=False)]
            try:
                p = np.linalg.solve(v[tri], rho[tri])
            except np.linalg.LinAlgError:
                continue
            e = _residual_sigmas(v[cand], rho[cand], s_rho[cand], p, config)
            score = float(np.sum(np.clip(1.0 - e ** 2, 0.0, None)))     # MSAC-like: near points count more
            if score > best_score:
                best, best_score = p, score
        if best is None:
            break
        inl = cand[_residual_sigmas(v[cand], rho[cand], s_rho[cand], best, config) <= 1.0]
        for _ in range(2):
            if len(inl) < 3:
                break
            p, cov, model = _fit(v[inl], rho[inl], s_rho[inl])
            inl = cand[_residual_sigmas(v[cand], rho[cand], s_rho[cand], p, config) <= 1.0]
        if len(inl) < config.min_inliers:
            break
        p, cov, model = _fit(v[inl], rho[inl], s_rho[inl])
        planes.append(_plane(p, cov, inl, model))
        free[inl] = False
    return merge_planes(planes, v, rho, s_rho, config)


def merge_planes(planes: list[Plane3D], v: np.ndarray, rho: np.ndarray, s_rho: np.ndarray,
                 config: Plane3DConfig) -> list[Plane3D]:
    """Merge pairs whose normals lie within merge_angle_deg and whose inliers fit the other plane
    (median residual within merge_offset_sigmas), the largest pair first, until none merges."""
    planes = list(planes)
    cos_max = np.cos(np.deg2rad(config.merge_angle_deg))
    merged = True
    while merged and len(planes) > 1:
        merged = False
        for i in range(len(planes)):
            for j in range(i + 1, len(planes)):
                a, b = planes[i], planes[j]
                if float(a.normal @ b.normal) < cos_max:
                    continue
                fit_ab = np.median(np.abs(rho[a.inliers] - v[a.inliers] @ b.p) / s_rho[a.inliers])
                fit_ba = np.median(np.abs(rho[b.inliers] - v[b.inliers] @ a.p) / s_rho[b.inliers])
                if max(fit_ab, fit_ba) > config.merge_offset_sigmas:
                    continue
                inl = np.union1d(a.inliers, b.inliers)
                p, cov, model = _fit(v[inl], rho[inl], s_rho[inl])
                planes[i] = _plane(p, cov, inl, model)
                del planes[j]
                merged = True
                break
            if merged:
                break
    planes.sort(key=lambda q: -len(q.inliers))
    return planes


def plane_homography(plane: Plane3D, t_cam_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Undistorted full-res pixels reference -> view with X_view = X_ref + t (on n . X_ref = d:
    X_view = (I + t n^T / d) X_ref)."""
    K = np.asarray(K, np.float64)
    return K @ (np.eye(3) + np.outer(t_cam_m, plane.p)) @ np.linalg.inv(K)


def plane_masks(image: np.ndarray, views: list[tuple[np.ndarray, np.ndarray]], planes: list[Plane3D],
                keypoints_full: np.ndarray, intrinsics: Intrinsics, config: PlaneConfig) -> tuple[np.ndarray, float]:
    """Label image (int16 at ``config.label_max_side``; label k+1 = planes[k]) and its scale.

    ``views``: (image, t_cam_m) of each survey view; ``keypoints_full``: the (distorted) reference
    keypoints of the triangulated points the planes' inliers index. A textured pixel takes the plane
    whose homographies best explain it over all views (photometric residual summed), when it is
    clearly better than the second; elsewhere the nearest inlier keypoint decides (two_view.py's rule).
    """
    w, h = intrinsics.width, intrinsics.height
    s = label_scale(w, h, config.label_max_side)
    shape = label_shape(w, h, s)
    if not planes:
        return np.zeros(shape, np.int16), s
    assignment = np.zeros(len(keypoints_full), np.int64)
    for k, pl in enumerate(planes):
        assignment[pl.inliers] = k + 1
    hulls = model_hulls_full(keypoints_full, assignment, shape, s, config)
    seeds = seed_labels(keypoints_full, assignment, w, h, s, config, hulls=hulls)
    gv = label_grey(image, shape)
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    full = (np.c_[xs.ravel(), ys.ravel()].astype(np.float64) + 0.5) / s - 0.5
    und = undistort_pixels(full, intrinsics)
    und = (np.ascontiguousarray(und[:, 0]), np.ascontiguousarray(und[:, 1]))
    win = (config.photo_window_px, config.photo_window_px)
    energy = cv2.boxFilter(np.abs(gv), -1, win)
    costs = np.zeros((len(planes),) + shape, np.float32)
    for view_image, t in views:
        ga = label_grey(view_image, shape)
        for k, pl in enumerate(planes):
            mx, my = aux_maps(plane_homography(pl, t, intrinsics.K), und, intrinsics, s, shape)
            valid = cv2.remap(np.ones(shape, np.float32), mx, my, cv2.INTER_NEAREST, borderValue=0.0) > 0
            warped = cv2.remap(ga, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            c = cv2.boxFilter(np.abs(gv - warped), -1, win)
            c[~valid] = np.inf
            costs[k] += c / len(views)
    for k in range(len(planes)):
        costs[k][hulls[k] == 0] = np.inf
    order = np.argsort(costs, axis=0)
    best = order[0]
    c1 = np.take_along_axis(costs, order[:1], axis=0)[0]
    c2 = (np.take_along_axis(costs, order[1:2], axis=0)[0] if len(planes) > 1
          else np.full(shape, np.inf, np.float32))
    explained = np.isfinite(c1) & (c1 < PHOTO_EXPLAINED * energy)
    distinct = c1 < config.photo_ratio * c2
    labels = np.zeros(shape, np.int16)
    sure = explained & distinct
    labels[sure] = best[sure] + 1
    amb = (explained & ~distinct) | (energy < TEXTURE_MIN) | ~np.isfinite(c1)
    labels[amb] = seeds[amb]
    return clean_labels(labels, config), s
