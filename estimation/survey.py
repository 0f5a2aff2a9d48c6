"""The reference survey: metric depth and 3-D planes of the reference from a few stage translations.

Inputs: the reference image and its features, and a few survey views, each taken after a known
pure stage translation from the reference pose (``SurveyView.t_ee_m``, ee frame, metres). A stage
translation is a camera translation of the same length whatever the hand-eye (paper Eq. 13), so
view k is X_k = X_ref + t_k in the reference camera frame; the direction of t_k is estimated from
the images (estimation/survey_geometry.py), its length is the stage's. From them:
- every matched reference keypoint's depth (multi-view triangulation, sigma from the geometry
  and the reprojection residuals);
- planes fitted in 3-D (n_ref . X_ref = d, estimation/planes/planes_3d.py) with image masks;
- a dense depth map of the reference (camera-frame Z, metres) and its 1-sigma: from the plane
  inside each plane's mask, interpolated between triangulated points elsewhere, nan where
  nothing supports it. Stored at the label resolution; ``depth_at``/``sample`` answer in
  full-resolution pixels.

``plan_baselines`` chooses the translations from the site's distance and the travel allowed.
Pure computation: the caller (daemon/inspection.py) moves the stage and captures.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .camera_model import Intrinsics
from .depth import ReferenceDepth
from .errors import InputError, TooFewFeaturesError, numerical_errors
from .features import MatchConfig, match_features, undistort_pixels
from .planes.base import PlaneConfig
from .planes.planes_3d import Plane3D, Plane3DConfig, fit_planes_3d, plane_masks
from .survey_geometry import TriangulatedPoints, ViewMotion, rays, triangulate, view_motions
from .types import Features, PlaneSegmentation

log = logging.getLogger(__name__)

# Survey views share the reference's light and differ by a few degrees of view: a strict ratio
# and the mutual check keep the matches clean (as the aux pair's AUX_MATCH).
SURVEY_MATCH = MatchConfig(ratio=0.7, mutual=True)
# Baseline ~ distance / 30: ~2 deg of view change, where SIFT still matches well (its descriptors
# hold to ~20-30 deg) and depth precision sigma_D/D ~ 30 sigma_px / f is 0.5 % at f = 1650 px.
BASELINE_PER_DISTANCE = 1.0 / 30.0
MIN_BASELINE_M = 0.02
# Pattern of the survey views in the ee x-y plane (unit multiples of the baseline): a cross, then
# the diagonals. The aux view (+x, 40 mm by default) is added by the caller.
PATTERN = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0), (0.7071, 0.7071), (-0.7071, -0.7071))


DEFAULT_VIEWS = 4
DEFAULT_MAX_BASELINE_M = 0.2


@dataclass(frozen=True)
class SurveyConfig:
    """``views``: survey views beyond the aux view (2-6, ``PATTERN`` order); ``max_baseline_m``:
    the largest translation from the reference (the stage's travel may cut it further).
    ``max_residual_px``: a view's observation of a point beyond this reprojection error is dropped;
    ``prior_sigma_px``: the least keypoint noise assumed (the noise itself is measured from the
    reprojection residuals).
    ``dense_min_views``: points seen by fewer views are left out of the planes and the
    interpolation (one view cannot expose a wrong match along its epipolar line).
    ``interp_reach_frac``: interpolation only within this fraction of the image diagonal of a point."""

    views: int = DEFAULT_VIEWS
    max_baseline_m: float = DEFAULT_MAX_BASELINE_M
    max_residual_px: float = 1.5
    prior_sigma_px: float = 0.05
    dense_min_views: int = 2
    interp_reach_frac: float = 0.04
    planes: Plane3DConfig = Plane3DConfig()
    masks: PlaneConfig = field(default_factory=PlaneConfig)

    def __post_init__(self) -> None:
        # the config schema bounds both (daemon/config_schema.py [estimation] survey_*); what the
        # survey itself needs: a pattern entry per view, a clip range (plan_baselines)
        assert 1 <= self.views <= len(PATTERN), f"survey: views {self.views} outside 1-{len(PATTERN)}"
        assert self.max_baseline_m >= MIN_BASELINE_M, f"survey: max_baseline_m {self.max_baseline_m} < {MIN_BASELINE_M}"


@dataclass(frozen=True)
class SurveyView:
    """One view under the reference's light after the pure stage translation ``t_ee_m`` (ee frame,
    metres, from the reference pose)."""

    image: np.ndarray
    features: Features
    t_ee_m: np.ndarray


def plan_baselines(distance_m: float, config: SurveyConfig) -> list[np.ndarray]:
    """Stage translations (ee frame, metres, from the reference pose) of the survey views:
    ``PATTERN`` scaled to min(distance / 30, max_baseline_m). The caller halves any the travel
    limits refuse."""
    if not math.isfinite(distance_m) or distance_m <= 0:
        raise InputError(f"survey: site distance must be a positive number of metres, got {distance_m}")
    b = float(np.clip(distance_m * BASELINE_PER_DISTANCE, MIN_BASELINE_M, config.max_baseline_m))
    return [np.array([x * b, y * b, 0.0]) for x, y in PATTERN[:config.views]]


@dataclass(frozen=True)
class ReferenceSurvey:
    """The reference's metric geometry (reference camera frame, metres).

    ``depth_m``/``sigma_m``: (h, w) float32 camera-frame Z and its 1-sigma on the label grid
    (label_xy = full_xy * ``scale``, the image's own distorted grid), nan where unknown;
    ``labels``: (h, w) int16, label k+1 = ``planes[k]``, 0 = no plane; ``planes``: n_ref . X_ref = d;
    ``points``: the triangulated reference keypoints (indices into the reference Features);
    ``t_cam_m``/``t_ee_m``: (V,3) each view's camera translation (X_k = X_ref + t) and its stage
    translation; ``R_cam_ee``: the rotation mapping ee translations to camera ones (the hand-eye
    rotation's inverse, None when not observable); ``capture_seconds``/``travel_m``: what the
    survey cost on the rig's clock and in stage travel (set by the capturing code)."""

    intrinsics: Intrinsics
    depth_m: np.ndarray
    sigma_m: np.ndarray
    labels: np.ndarray
    scale: float
    planes: tuple[Plane3D, ...]
    points: TriangulatedPoints
    t_cam_m: np.ndarray
    t_ee_m: np.ndarray
    R_cam_ee: np.ndarray | None = None
    capture_seconds: float = math.nan
    travel_m: float = math.nan

    def segmentation(self) -> PlaneSegmentation:
        """The survey's planes as the plane sources' label image (source "survey")."""
        return PlaneSegmentation(self.labels.astype(np.int16), float(self.scale), "survey")

    def coverage(self) -> float:
        """Fraction of the reference image with a depth."""
        return float(np.mean(np.isfinite(self.depth_m)))

    def depth_at(self, points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth_m, sigma_m) at (N,2) full-resolution pixels of the reference image's own
        (distorted) grid, nan where unknown: from the plane's equation on a plane (exact at the
        point), from the nearest label pixel elsewhere."""
        p = np.asarray(points_px, np.float64).reshape(-1, 2)
        h, w = self.depth_m.shape
        x = np.floor((p[:, 0] + 0.5) * self.scale).astype(np.int64)
        y = np.floor((p[:, 1] + 0.5) * self.scale).astype(np.int64)
        inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        D = np.full(len(p), np.nan)
        S = np.full(len(p), np.nan)
        D[inside] = self.depth_m[y[inside], x[inside]]
        S[inside] = self.sigma_m[y[inside], x[inside]]
        lab = np.zeros(len(p), np.int64)
        lab[inside] = self.labels[y[inside], x[inside]]
        if np.any(lab > 0):
            v = rays(undistort_pixels(p[lab > 0], self.intrinsics), self.intrinsics.K)
            Dp, Sp = _plane_depth(v, lab[lab > 0], self.planes)
            D[lab > 0], S[lab > 0] = Dp, Sp
        return D, S

    def sample(self, step_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points_px (N,2) full-resolution pixels of the reference's own grid, every ``step_px``,
        depth_m (N,), sigma_m (N,)) where the survey has a depth."""
        if not step_px > 0:
            raise InputError(f"survey: step_px must be > 0, got {step_px}")
        W, H = self.intrinsics.width, self.intrinsics.height
        xs = np.arange(step_px / 2 - 0.5, W - 0.5, step_px)
        ys = np.arange(step_px / 2 - 0.5, H - 0.5, step_px)
        gx, gy = np.meshgrid(xs, ys)
        pts = np.c_[gx.ravel(), gy.ravel()]
        D, S = self.depth_at(pts)
        ok = np.isfinite(D) & np.isfinite(S)
        return pts[ok], D[ok], S[ok]

    def keypoint_depth(self, features: Features) -> ReferenceDepth:
        """Depth (with sigma, source "survey") at the reference keypoints: triangulated where the
        survey triangulated them, else the dense map at the keypoint; only finite ones."""
        D, S = self.depth_at(features.keypoints)
        D[self.points.idx], S[self.points.idx] = self.points.depth_m, self.points.sigma_m
        ok = np.isfinite(D) & np.isfinite(S) & (D > 0)
        return ReferenceDepth.at_keypoints(features, np.flatnonzero(ok), D[ok], "survey", S[ok])


def _plane_depth(v: np.ndarray, lab: np.ndarray, planes: tuple[Plane3D, ...] | list[Plane3D]) -> tuple[np.ndarray, np.ndarray]:
    """Depth and sigma of rays v (N,3, unit Z) on planes ``lab`` (1-based)."""
    P = np.array([pl.p for pl in planes])
    C = np.array([pl.cov_p for pl in planes])
    M = np.array([pl.model_sigma_rel for pl in planes])
    k = lab - 1
    rho = np.einsum("ij,ij->i", v, P[k])
    var = np.einsum("ij,ijk,ik->i", v, C[k], v)
    with np.errstate(divide="ignore", invalid="ignore"):
        D = np.where(rho > 0, 1.0 / rho, np.nan)
        S = np.sqrt(var / rho ** 4 + (M[k] * D) ** 2)
    return D, S


@numerical_errors("survey")
def build_survey(image: np.ndarray, features: Features, views: list[SurveyView], intrinsics: Intrinsics,
                 config: SurveyConfig = SurveyConfig()) -> ReferenceSurvey:
    """The reference's depth map, its uncertainty and its 3-D planes from ``views`` (see the module
    docstring for the frames). TooFewFeaturesError when fewer than 3 keypoints triangulate."""
    if not views:
        raise InputError("survey: no survey view")
    K = intrinsics.K
    pts_ref, pts_view, obs, t_ee, kept = [], [], [], [], []
    for vw in views:
        m = match_features(features, vw.features, SURVEY_MATCH)
        if len(m) < 8:
            log.warning("survey: view at ee %s mm has %d matches; left out", np.round(vw.t_ee_m * 1e3, 1), len(m))
            continue
        pts_ref.append(features.points[m.idx_a])
        pts_view.append(vw.features.points[m.idx_b])
        obs.append((m.idx_a, vw.features.points[m.idx_b]))
        t_ee.append(np.asarray(vw.t_ee_m, np.float64))
        kept.append(vw)
    if not obs:
        raise TooFewFeaturesError("survey: no survey view has 8 matches with the reference")
    motions, R_cam_ee = view_motions(pts_ref, pts_view, t_ee, K)
    tri = triangulate(features.points, obs, motions, K, max_residual_px=config.max_residual_px,
                      prior_sigma_px=config.prior_sigma_px)
    dense = tri.n_views >= min(config.dense_min_views, len(motions))
    sel = np.flatnonzero(dense)
    v = rays(features.points[tri.idx[sel]], K)
    planes = fit_planes_3d(v, tri.depth_m[sel], tri.sigma_m[sel], config.planes)
    # Inlier indices into ``sel`` -> indices into the triangulated points.
    planes = [replace(pl, inliers=sel[pl.inliers]) for pl in planes]
    labels, s = plane_masks(image, [(vw.image, mo.t_cam_m) for vw, mo in zip(kept, motions)], planes,
                            features.keypoints[tri.idx], intrinsics, config.masks)
    present = [k for k in range(len(planes)) if np.any(labels == k + 1)]
    remap = np.zeros(len(planes) + 1, np.int16)
    remap[[k + 1 for k in present]] = np.arange(1, len(present) + 1)
    labels = remap[labels]
    planes = [planes[k] for k in present]
    depth, sigma = _dense_depth(labels, s, planes, features.keypoints[tri.idx[sel]], tri.depth_m[sel],
                                tri.sigma_m[sel], intrinsics, config)
    return ReferenceSurvey(intrinsics, depth, sigma, labels, s, tuple(planes), tri,
                           np.array([mo.t_cam_m for mo in motions]), np.array([mo.t_ee_m for mo in motions]),
                           R_cam_ee)


def _dense_depth(labels: np.ndarray, s: float, planes: list[Plane3D], kp_full: np.ndarray, D: np.ndarray,
                 S: np.ndarray, intrinsics: Intrinsics, config: SurveyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Depth and sigma on the label grid: the plane inside its mask; elsewhere linear interpolation
    of the points' inverse depth within ``interp_reach_frac`` of one, its sigma the interpolated
    sigmas plus the gap between linear and nearest-point values (how much the surface bends)."""
    shape = labels.shape
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    full = (np.c_[xs.ravel(), ys.ravel()].astype(np.float64) + 0.5) / s - 0.5
    depth = np.full(labels.size, np.nan)
    sigma = np.full(labels.size, np.nan)
    lab = labels.ravel().astype(np.int64)
    on = lab > 0
    if on.any():
        v = rays(undistort_pixels(full[on], intrinsics), intrinsics.K)
        depth[on], sigma[on] = _plane_depth(v, lab[on], planes)
    off = ~on
    if off.any() and len(D) >= 3:
        pix = (kp_full + 0.5) * s - 0.5
        mask = np.full(shape, 255, np.uint8)
        ij = np.clip(np.round(pix).astype(np.int64), 0, [shape[1] - 1, shape[0] - 1])
        mask[ij[:, 1], ij[:, 0]] = 0
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5).ravel()
        near = off & (dist <= config.interp_reach_frac * float(np.hypot(*shape)))
        if near.any():
            simplices, tri_idx, bary = _triangles(pix, shape)
            tri_idx, bary = tri_idx.reshape(-1)[near], bary.reshape(-1, 3)[near]
            inside = tri_idx >= 0
            corners = simplices[tri_idx[inside]]
            rho = np.sum(bary[inside] * (1.0 / D)[corners], axis=1)
            sig = np.sum(bary[inside] * S[corners], axis=1)
            # The gap between the linear value and the nearest corner's: how much the surface bends.
            nearest = corners[np.arange(len(corners)), np.argmax(bary[inside], axis=1)]
            with np.errstate(divide="ignore", invalid="ignore"):
                d_lin = np.where(rho > 0, 1.0 / rho, np.nan)
            where = np.flatnonzero(near)[inside]
            depth[where] = d_lin
            sigma[where] = np.sqrt(sig ** 2 + (d_lin - D[nearest]) ** 2)
    depth = np.where(np.isfinite(sigma), depth, np.nan)
    return depth.reshape(shape).astype(np.float32), sigma.reshape(shape).astype(np.float32)


def _triangles(pix: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Delaunay triangles of ``pix`` (label-grid coordinates, (T,3) point indices) and per grid
    pixel the triangle holding it (-1: none) and its barycentric weights (h, w, 3). Triangles are
    rasterised with OpenCV (scipy's find_simplex took 2-5 s for 30k pixels here)."""
    from scipy.spatial import Delaunay

    simplices = Delaunay(pix).simplices
    owner = np.full(shape, -1, np.int32)
    shift = 4
    corners = np.round(pix * (1 << shift)).astype(np.int32)
    for k, tri in enumerate(simplices):
        cv2.fillConvexPoly(owner, corners[tri], int(k), lineType=cv2.LINE_8, shift=shift)
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    q = np.stack([xs, ys], -1).astype(np.float64)
    bary = np.zeros(shape + (3,))
    ok = owner >= 0
    t = simplices[owner[ok]]
    a, b, c = pix[t[:, 0]], pix[t[:, 1]], pix[t[:, 2]]
    p = q[ok]
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    w = np.stack([1.0 - l1 - l2, l1, l2], -1)
    good = np.all(np.isfinite(w), axis=1)
    w[~good] = [1.0, 0.0, 0.0]
    bary[ok] = w
    return simplices, owner, bary


# Arrays of a stored survey (daemon/store.py writes them as one npz member): the format's own
# version, so a bundle written by a later layout is refused by name rather than misread.
ARRAYS_VERSION = 1


def survey_to_arrays(survey: ReferenceSurvey) -> dict[str, np.ndarray]:
    """Plain arrays (no objects, no pickles) that ``survey_from_arrays`` reads back exactly."""
    n = len(survey.points.idx)
    point_plane = np.zeros(n, np.int16)
    for k, pl in enumerate(survey.planes):
        point_plane[pl.inliers] = k + 1
    P = len(survey.planes)
    return {
        "version": np.array(ARRAYS_VERSION, np.int64),
        "depth_m": np.asarray(survey.depth_m, np.float32), "sigma_m": np.asarray(survey.sigma_m, np.float32),
        "labels": np.asarray(survey.labels, np.int16), "scale": np.array(float(survey.scale)),
        "plane_p": np.array([pl.p for pl in survey.planes]).reshape(P, 3),
        "plane_cov_p": np.array([pl.cov_p for pl in survey.planes]).reshape(P, 3, 3),
        "plane_model_sigma_rel": np.array([pl.model_sigma_rel for pl in survey.planes], np.float64).reshape(P),
        "point_idx": np.asarray(survey.points.idx, np.int64), "point_depth_m": np.asarray(survey.points.depth_m),
        "point_sigma_m": np.asarray(survey.points.sigma_m), "point_views": np.asarray(survey.points.n_views, np.int64),
        "point_residual_px": np.asarray(survey.points.residual_px), "point_plane": point_plane,
        "t_cam_m": np.asarray(survey.t_cam_m, np.float64).reshape(-1, 3),
        "t_ee_m": np.asarray(survey.t_ee_m, np.float64).reshape(-1, 3),
        "R_cam_ee": np.full((3, 3), np.nan) if survey.R_cam_ee is None else np.asarray(survey.R_cam_ee, np.float64),
        "cost": np.array([survey.capture_seconds, survey.travel_m], np.float64),
    }


def survey_from_arrays(a: dict[str, np.ndarray], intrinsics: Intrinsics) -> ReferenceSurvey:
    """The survey stored by ``survey_to_arrays``; InputError naming what is wrong otherwise."""
    try:
        version = int(a["version"])
        if version != ARRAYS_VERSION:
            raise InputError(f"survey: stored layout {version}, this acr reads {ARRAYS_VERSION}")
        depth, sigma, labels = (np.asarray(a[k]) for k in ("depth_m", "sigma_m", "labels"))
        if depth.ndim != 2 or depth.shape != sigma.shape or depth.shape != labels.shape:
            raise InputError(f"survey: depth {depth.shape}, sigma {sigma.shape} and labels {labels.shape} differ")
        p, cov, model = np.asarray(a["plane_p"], np.float64), np.asarray(a["plane_cov_p"], np.float64), \
            np.asarray(a["plane_model_sigma_rel"], np.float64)
        if p.ndim != 2 or p.shape[1:] != (3,) or cov.shape != (len(p), 3, 3) or model.shape != (len(p),):
            raise InputError(f"survey: plane arrays of shapes {p.shape}, {cov.shape}, {model.shape}")
        if labels.size and (labels.min() < 0 or labels.max() > len(p)):
            raise InputError(f"survey: labels 0..{int(labels.max())} for {len(p)} planes")
        point_plane = np.asarray(a["point_plane"], np.int64)
        planes = []
        for k in range(len(p)):
            n = float(np.linalg.norm(p[k]))
            if not np.isfinite(n) or n <= 0:
                raise InputError(f"survey: plane {k + 1} has no normal")
            planes.append(Plane3D(p[k] / n, 1.0 / n, p[k], cov[k], np.flatnonzero(point_plane == k + 1), float(model[k])))
        pts = TriangulatedPoints(np.asarray(a["point_idx"], np.int64), np.asarray(a["point_depth_m"], np.float64),
                                 np.asarray(a["point_sigma_m"], np.float64), np.asarray(a["point_views"], np.int64),
                                 np.asarray(a["point_residual_px"], np.float64))
        if not (len(pts.idx) == len(pts.depth_m) == len(pts.sigma_m) == len(pts.n_views) == len(point_plane)):
            raise InputError("survey: point arrays differ in length")
        R = np.asarray(a["R_cam_ee"], np.float64).reshape(3, 3)
        cost = np.asarray(a["cost"], np.float64).reshape(2)
        return ReferenceSurvey(intrinsics, depth.astype(np.float32), sigma.astype(np.float32), labels.astype(np.int16),
                               float(a["scale"]), tuple(planes), pts, np.asarray(a["t_cam_m"], np.float64).reshape(-1, 3),
                               np.asarray(a["t_ee_m"], np.float64).reshape(-1, 3),
                               None if not np.all(np.isfinite(R)) else R, float(cost[0]), float(cost[1]))
    except KeyError as exc:
        raise InputError(f"survey: stored arrays lack {exc}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"survey: stored arrays unreadable ({exc})") from None
