"""Plane sources (two-view, learned ONNX, fallback clustering) and their factory."""
from __future__ import annotations

from .base import PlaneConfig, PlaneSource, erode
from .fallback import FallbackPlaneSource, segment_pair
from .learned import LearnedPlaneSource
from .two_view import TwoViewPlaneSource, segment_two_view


def make_plane_source(config: PlaneConfig) -> PlaneSource:
    """The source named by ``config.source`` (validated by PlaneConfig)."""
    classes = {"two-view": TwoViewPlaneSource, "learned": LearnedPlaneSource, "fallback": FallbackPlaneSource}
    return classes[config.source](config)


__all__ = ["PlaneConfig", "PlaneSource", "erode", "make_plane_source", "segment_pair", "segment_two_view",
           "TwoViewPlaneSource", "LearnedPlaneSource", "FallbackPlaneSource"]
