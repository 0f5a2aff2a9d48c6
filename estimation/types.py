"""Value types shared across the estimation core (and persisted by the reference store).

Coordinates: every pixel coordinate here is in full-resolution pixels of the original image,
whatever working resolution was used to compute it. Poses: ``R_cur_ref``, ``t_cur_ref`` map
reference-camera points into the current camera, X_cur = R_cur_ref X_ref + t_cur_ref.
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Features:
    """SIFT keypoints and descriptors of one image.

    ``keypoints``: (N,2) float64 full-resolution pixel coordinates as detected (distorted);
    ``points``: (N,2) float64 full-resolution *undistorted* pixel coordinates (equal to
    ``keypoints`` when the intrinsics have no distortion) - geometry uses these;
    ``descriptors``: (N,128) float32 (RootSIFT or SIFT, see ``descriptor``);
    ``sizes``/``angles``/``responses``: (N,) float32 in full-resolution units.
    """

    keypoints: np.ndarray
    points: np.ndarray
    descriptors: np.ndarray
    sizes: np.ndarray
    angles: np.ndarray
    responses: np.ndarray
    image_width: int
    image_height: int
    descriptor: str = "sift"

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            keypoints=self.keypoints, points=self.points, descriptors=self.descriptors,
            sizes=self.sizes, angles=self.angles, responses=self.responses,
            image_size=np.array([self.image_width, self.image_height], dtype=np.int64),
            descriptor=np.array(self.descriptor),
        )
        return buf.getvalue()

    @staticmethod
    def from_bytes(data: bytes) -> "Features":
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                w, h = (int(v) for v in z["image_size"])
                f = Features(
                    keypoints=z["keypoints"].astype(np.float64), points=z["points"].astype(np.float64),
                    descriptors=z["descriptors"].astype(np.float32), sizes=z["sizes"].astype(np.float32),
                    angles=z["angles"].astype(np.float32), responses=z["responses"].astype(np.float32),
                    image_width=w, image_height=h, descriptor=str(z["descriptor"]),
                )
        except (KeyError, ValueError, OSError, EOFError) as exc:
            raise InputError(f"features: not a valid feature file ({exc})") from None
        n = len(f)
        if f.points.shape != (n, 2) or f.descriptors.shape[0] != n or f.sizes.shape != (n,):
            raise InputError("features: arrays have inconsistent lengths")
        return f


@dataclass(frozen=True)
class Matches:
    """Correspondences between features A and B: indices into each, descriptor distance."""

    idx_a: np.ndarray      # (M,) int64
    idx_b: np.ndarray      # (M,) int64
    distance: np.ndarray   # (M,) float32

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])

    def subset(self, keep: np.ndarray) -> "Matches":
        return Matches(self.idx_a[keep], self.idx_b[keep], self.distance[keep])

    @staticmethod
    def empty() -> "Matches":
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


@dataclass(frozen=True)
class PlaneSegmentation:
    """Plane instances of one image as a label image: 0 = no plane, 1..n = plane id.

    ``labels`` may be stored at a reduced resolution; ``scale`` maps full-resolution pixel
    coordinates to label-image coordinates (label_xy = full_xy * scale). Use ``label_of``
    so callers never deal with the reduced grid.
    """

    labels: np.ndarray     # (h, w) int16
    scale: float
    source: str            # "two-view", "learned", "fallback", "ground-truth"

    @property
    def n_planes(self) -> int:
        return int(self.labels.max()) if self.labels.size else 0

    def plane_ids(self) -> list[int]:
        ids = np.unique(self.labels)
        return [int(i) for i in ids if i > 0]

    def label_of(self, points_full: np.ndarray) -> np.ndarray:
        """(N,2) full-resolution pixels -> (N,) plane ids (0 outside every plane)."""
        p = np.asarray(points_full, dtype=np.float64).reshape(-1, 2)
        h, w = self.labels.shape
        x = np.floor((p[:, 0] + 0.5) * self.scale).astype(np.int64)
        y = np.floor((p[:, 1] + 0.5) * self.scale).astype(np.int64)
        inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        out = np.zeros(p.shape[0], dtype=np.int64)
        out[inside] = self.labels[y[inside], x[inside]]
        return out


@dataclass(frozen=True)
class View:
    """One image handed to the core, with what is known of it.

    ``aux``: an auxiliary view under the same light after a small known camera translation;
    ``aux_baseline``: where the aux camera centre sits in this camera's frame, metres
    (X_aux = X_this - aux_baseline), if known; ``planes``: a precomputed segmentation.
    """

    image: np.ndarray
    features: Features
    aux: "View | None" = None
    aux_baseline: np.ndarray | None = None
    planes: PlaneSegmentation | None = None


@dataclass(frozen=True)
class PlanePose:
    """Pose hypothesis chosen for one matched plane pair (T_cur_ref, unit t or zeros)."""

    ref_plane: int
    cur_plane: int
    R_cur_ref: np.ndarray
    t_cur_ref: np.ndarray          # t / d direction normalised to unit length (zeros if pure rotation)
    t_over_d: np.ndarray           # t / d_ref as decomposed: d_ref = plane distance from ref camera
    normal_ref: np.ndarray         # plane normal in the reference camera frame
    n_inliers: int
    spread: float                  # spatial coverage of the inliers in [0, 1]
    weight: float                  # fusion weight (0 if rejected)
    rejected_reason: str = ""


@dataclass(frozen=True)
class RelativePose:
    """Result of one relative-pose estimate between a reference and a current view.

    X_cur = R_cur_ref X_ref + t_cur_ref; ``t_cur_ref`` is a unit vector, or zeros when the
    motion is a pure rotation (a converged rig). The inlier correspondences keep keypoint
    identities (indices into the reference and current Features) so that scale estimation can
    follow reference keypoints across pairs.
    """

    R_cur_ref: np.ndarray
    t_cur_ref: np.ndarray
    method: str
    n_matches: int
    planes: int
    seconds: float
    inlier_ref_idx: np.ndarray     # (P,) int64 indices into ref Features
    inlier_cur_idx: np.ndarray     # (P,) int64 indices into cur Features
    pure_rotation: bool = False
    per_plane: tuple[PlanePose, ...] = ()
    diagnostics: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "R": np.asarray(self.R_cur_ref).tolist(),
            "t": np.asarray(self.t_cur_ref).tolist(),
            "method": self.method,
            "n_matches": int(self.n_matches),
            "planes": int(self.planes),
            "seconds": float(self.seconds),
            "pure_rotation": bool(self.pure_rotation),
            "n_inliers": int(len(self.inlier_ref_idx)),
        }
