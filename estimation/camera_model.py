"""Pinhole intrinsics with optional OpenCV distortion, and the K.json file format (parsed here
from its text; acr.fileio.camera_file reads the file).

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

import numpy as np

from .errors import InputError

# Plausibility bounds of a K.json (refused outside, with the value named): a camera sees between
# ~0.1 deg (f = 1000 image widths, a long telephoto on a small sensor) and ~175 deg (f = 0.02
# widths, a fisheye) across; images up to 100k px a side.
FOCAL_MIN_WIDTHS = 0.02
FOCAL_MAX_WIDTHS = 1000.0
SIDE_MAX_PX = 100_000
# OpenCV calibrations of real lenses, the rational model's k4-k6 included, stay within +-100;
# far larger ones are a broken file, and make iterative undistortion run for seconds and
# gigabytes (1e6: 22 s and 2 GB).
DIST_COEFF_MAX = 100.0
# An auxiliary baseline below 0.1 mm gives no depth; above 10 m it is not a stage translation.
BASELINE_MIN_M = 1e-4
BASELINE_MAX_M = 10.0


@dataclass(frozen=True)
class Intrinsics:
    """Full-resolution pinhole model. Pixel coordinates always refer to width x height."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"intrinsics: K must be a 3x3 matrix, got shape {K.shape}")
        if not np.all(np.isfinite(K)):
            r, c = (int(i) for i in np.argwhere(~np.isfinite(K))[0])
            raise InputError(f"intrinsics: K[{r}][{c}] is {K[r, c]} (every entry of K must be a finite number)")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9:
            raise InputError("intrinsics: K needs positive focal lengths and K[2][2] == 1")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
            raise InputError("intrinsics: K must be upper triangular ([[fx, s, cx], [0, fy, cy], [0, 0, 1]])")
        if not 0 < int(self.width) <= SIDE_MAX_PX or not 0 < int(self.height) <= SIDE_MAX_PX:
            raise InputError(f"intrinsics: width and height must be 1-{SIDE_MAX_PX} px, got {self.width}x{self.height}")
        side = max(int(self.width), int(self.height))
        for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
            if not FOCAL_MIN_WIDTHS * side <= f <= FOCAL_MAX_WIDTHS * side:
                raise InputError(f"intrinsics: {name} = {f:.6g} px is not a camera's focal length for a {side} px "
                                 f"image (expected {FOCAL_MIN_WIDTHS:g}-{FOCAL_MAX_WIDTHS:g} x {side} px)")
        if abs(K[0, 1]) > K[0, 0]:
            raise InputError(f"intrinsics: skew K[0][1] = {K[0, 1]:.6g} larger than fx")
        if not -int(self.width) <= K[0, 2] <= 2 * int(self.width) or not -int(self.height) <= K[1, 2] <= 2 * int(self.height):
            raise InputError(f"intrinsics: principal point ({K[0, 2]:.6g}, {K[1, 2]:.6g}) far outside the "
                             f"{self.width}x{self.height} image")
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise InputError(f"intrinsics: dist must have 4, 5, 8, 12 or 14 finite coefficients, got {dist.size}")
        if dist.size and float(np.max(np.abs(dist))) > DIST_COEFF_MAX:
            raise InputError(f"intrinsics: distortion coefficient {float(dist[np.argmax(np.abs(dist))]):.6g} outside "
                             f"+-{DIST_COEFF_MAX:g} (not a real lens)")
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
        if isinstance(w, bool) or isinstance(h, bool):
            raise InputError(f"{source}: 'width' and 'height' must be integers")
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
    if not BASELINE_MIN_M <= float(np.linalg.norm(b)) <= BASELINE_MAX_M:
        raise InputError(f"{source}: '{key}' is {float(np.linalg.norm(b)):.6g} m long "
                         f"(a baseline is {BASELINE_MIN_M:g}-{BASELINE_MAX_M:g} m)")
    return b


def _refuse_constant(name: str, source: str) -> float:
    # json.loads takes NaN / Infinity (not JSON); a K.json holds measured, finite numbers
    raise InputError(f"{source}: {name} in the file (not JSON; every value of a K.json is a finite number)")


def parse_camera_file(text: str, source: str) -> CameraFile:
    """A K.json document from its text; ``source`` names the file in every error (InputError, one
    line naming the problem)."""
    try:
        d = json.loads(text, parse_constant=lambda name: _refuse_constant(name, source))
    except json.JSONDecodeError as exc:
        raise InputError(f"{source}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except (ValueError, RecursionError) as exc:      # 5000-digit integers, deep nesting
        raise InputError(f"{source}: not a usable JSON document ({str(exc)[:80]})") from None
    known = {"K", "width", "height", "dist", "aux_baseline_ref", "aux_baseline_cur", "rms_px", "calibration"}
    if isinstance(d, dict):
        unknown = sorted(set(d) - known)
        if unknown:
            # repr: a key is any JSON string (a newline in it would break the one-line error)
            raise InputError(f"{source}: unknown key {unknown[0][:40]!r} (known: {', '.join(sorted(known))})")
        rms = d.get("rms_px", 0.0)
        if isinstance(rms, bool) or not isinstance(rms, (int, float)) or not 0.0 <= rms < 1e6:
            raise InputError(f"{source}: 'rms_px' must be a non-negative number of pixels")
        if not isinstance(d.get("calibration", {}), dict):
            raise InputError(f"{source}: 'calibration' must be an object")
    intr = Intrinsics.from_dict(d, source=source)
    return CameraFile(intr, _baseline(d, "aux_baseline_ref", source), _baseline(d, "aux_baseline_cur", source))
