"""Typed errors of the estimation layer. Each carries a one-line message naming the problem."""


class EstimationError(Exception):
    """Base class: anything the estimation core refuses to compute, with the reason."""


class InputError(EstimationError):
    """Bad input handed to the core: image size, dtype, intrinsics, malformed files."""


class TooFewFeaturesError(EstimationError):
    """Not enough features or matches to estimate what was asked."""


class DegenerateGeometryError(EstimationError):
    """The data does not determine the quantity (e.g. zero baseline for depth)."""
