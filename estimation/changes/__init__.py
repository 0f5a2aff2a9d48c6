"""Fine-grained change detection between a reference and a relocalized image (README.md here).

Pure computation: images and geometry in, maps and regions out. Entry point ``detect_changes``.
"""
from .align import Alignment, PlaneWarp, plane_warps_from_matches, register_homography
from .detect import ChangeConfig, ChangeResult, detect_changes
from .regions import ChangeRegion, classify_regions
from .register import Registration, RegistrationMethod, register

__all__ = ["Alignment", "PlaneWarp", "plane_warps_from_matches", "register_homography", "ChangeConfig",
           "ChangeResult", "detect_changes", "ChangeRegion", "classify_regions", "Registration",
           "RegistrationMethod", "register"]
