"""Pinhole intrinsics with optional OpenCV distortion, and the K.json file format.

K.json: {"K": 3x3, "width": W, "height": H} plus optional "dist" (OpenCV coefficients),
"aux_baseline_ref" and "aux_baseline_cur": where each auxiliary camera's centre sits, in
metres, in the frame of the camera of its main image (same orientation, X_aux = X_img - baseline);
"rms_px" (the calibration's RMS reprojection error) and "calibration" (an object saying how it
was made: `acr camera calibrate` writes board, images, corners) are kept for the record.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Intrinsics:
    """Full-resolution pinhole model. Pixel coordinates always refer to width x height."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(f"intrinsics: K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9:
            raise InputError("intrinsics: K needs positive focal lengths and K[2][2] == 1")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"intrinsics: width and height must be positive, got {self.width}x{self.height}")
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise InputError(f"intrinsics: dist must have 4, 5, 8, 12 or 14 finite coefficients, got {dist.size}")
        object.__setattr__(self, "K", K.copy())
        object.__setattr__(self, "dist", dist.copy())
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def has_distortion(self) -> bool:
        return self.dist.size > 0 and bool(np.any(self.dist != 0))

    @property
    def K_inv(self) -> np.ndarray:
        return np.linalg.inv(self.K)

    def horizontal_fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.K[0, 0])))

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention)."""
        S = np.diag([factor, factor, 1.0])
        K = S @ self.K
        K[0, 2] = (self.K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * factor - 0.5
        return Intrinsics(K, round(self.width * factor), round(self.height * factor), self.dist)

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """Nx3 camera-frame points to Nx2 pixels (no distortion)."""
        X = np.asarray(X_cam, dtype=np.float64)
        x = X @ self.K.T
        return x[:, :2] / x[:, 2:3]

    def to_dict(self) -> dict:
        d = {"K": self.K.tolist(), "width": self.width, "height": self.height}
        if self.dist.size:
            d["dist"] = self.dist.tolist()
        return d

    @staticmethod
    def from_dict(d: dict, source: str = "intrinsics") -> "Intrinsics":
        if not isinstance(d, dict):
            raise InputError(f"{source}: expected a JSON object")
        for key in ("K", "width", "height"):
            if key not in d:
                raise InputError(f"{source}: missing key '{key}'")
        try:
            K = np.asarray(d["K"], dtype=np.float64)
            w, h = d["width"], d["height"]
            if not isinstance(w, int) or not isinstance(h, int):
                raise InputError(f"{source}: 'width' and 'height' must be integers")
            dist = np.asarray(d.get("dist", []), dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{source}: malformed value ({exc})") from None
        return Intrinsics(K, w, h, dist)


@dataclass(frozen=True)
class CameraFile:
    """Content of a K.json file: intrinsics and the optional auxiliary baselines (metres)."""

    intrinsics: Intrinsics
    aux_baseline_ref: np.ndarray | None = None
    aux_baseline_cur: np.ndarray | None = None


def _baseline(d: dict, key: str, source: str) -> np.ndarray | None:
    if key not in d:
        return None
    try:
        b = np.asarray(d[key], dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise InputError(f"{source}: '{key}' must be a 3-vector in metres") from None
    if not np.all(np.isfinite(b)):
        raise InputError(f"{source}: '{key}' must be finite")
    return b


def load_camera_file(path: str | Path) -> CameraFile:
    """Read K.json; every problem raises InputError with a one-line message naming it."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read intrinsics file ({exc.strerror})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    known = {"K", "width", "height", "dist", "aux_baseline_ref", "aux_baseline_cur", "rms_px", "calibration"}
    if isinstance(d, dict):
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"{p}: unknown key '{unknown[0]}' (known: {', '.join(sorted(known))})")
        rms = d.get("rms_px", 0.0)
        if isinstance(rms, bool) or not isinstance(rms, (int, float)) or not 0.0 <= rms < 1e6:
            raise InputError(f"{p}: 'rms_px' must be a non-negative number of pixels")
        if not isinstance(d.get("calibration", {}), dict):
            raise InputError(f"{p}: 'calibration' must be an object")
    intr = Intrinsics.from_dict(d, source=str(p))
    return CameraFile(intr, _baseline(d, "aux_baseline_ref", str(p)), _baseline(d, "aux_baseline_cur", str(p)))
