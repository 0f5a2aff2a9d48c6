"""Typed errors of the estimation layer. Each carries a one-line message naming the problem."""
from __future__ import annotations

import contextlib
import sys


class EstimationError(Exception):
    """Base class: anything the estimation core refuses to compute, with the reason."""


class InputError(EstimationError):
    """Bad input handed to the core: image size, dtype, intrinsics, malformed files."""


class TooFewFeaturesError(EstimationError):
    """Not enough features or matches to estimate what was asked."""


class DegenerateGeometryError(EstimationError):
    """The data does not determine the quantity (e.g. zero baseline for depth)."""


class NumericalError(EstimationError):
    """A numerical routine (OpenCV, linear algebra) failed on this data, e.g. the polynomial solver
    inside cv2.findEssentialMat ("solvePoly") when every match has the same position in both
    images; the data, not the caller, is at fault, so the caller may retry with a fresh image."""


class numerical_errors(contextlib.ContextDecorator):
    """Context manager / decorator: an OpenCV or numpy linear-algebra exception raised inside
    becomes a NumericalError naming ``what`` and OpenCV's own one-line reason."""

    def __init__(self, what: str) -> None:
        self.what = what

    def __enter__(self) -> "numerical_errors":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None or isinstance(exc, EstimationError):
            return False
        # looked up, not imported: an OpenCV or numpy error comes from a module already loaded, and
        # the error types stay importable without them (`acr status` starts without OpenCV)
        cv2, np = sys.modules.get("cv2"), sys.modules.get("numpy")
        if cv2 is not None and isinstance(exc, cv2.error):
            raise NumericalError(f"{self.what}: OpenCV failed on this data ({_opencv_reason(exc)})") from None
        if np is not None and isinstance(exc, np.linalg.LinAlgError):
            raise NumericalError(f"{self.what}: linear algebra failed on this data ({exc})") from None
        return False


def _opencv_reason(exc: Exception) -> str:
    """OpenCV's message without its source path: '(-215:Assertion failed) ... in function 'solvePoly''."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(exc).__name__
    return text.split("error: ", 1)[-1]
