"""What a recording holds (daemon/recorder.py): entity names, the panels' constants, the plane
palette and images as they are stored (``rr.EncodedImage``: JPEG photographs, PNG otherwise)."""
from __future__ import annotations

import colorsys

import cv2
import numpy as np
import rerun as rr

# Frustum depth in the 3-D view: the rig's steps are centimetres to decimetres, so a 0.2 m
# frustum stays visible next to them without hiding the depth points (metres to tens).
FRUSTUM_DEPTH_M = 0.2
# Translation length drawn when S_i is unknown (policies that guess it): the direction is
# still shown; the text log says the length is nominal.
NOMINAL_TRANSLATION_M = 0.1
# Plane labels get distinct colours up to this id; higher ids reuse the palette cyclically.
ANNOTATED_PLANES = 32
MATCH_RADIUS_PX = 2.0
# Outline colours of changed regions by status (RGB): new red, known amber, unclassified white.
REGION_COLOURS = {"new": (230, 40, 40), "known": (240, 180, 30), "": (255, 255, 255)}
# Change map overlay: changed pixels red and half transparent over the probability (BGRA, a PNG).
CHANGED_BGRA = (40, 40, 230, 160)
# JPEG quality of photographs in recordings: at 85 a 640x427 twin frame is ~55 KB (raw 803 KiB)
# and a 1920x1280 one ~450 KB, with no blocking visible at 1:1 in the viewer (90: +25 %).
JPEG_QUALITY = 85
CHANGES_ENTITY = "world/ref_cam/changes"
# Capture roles of the reference procedure -> the camera entity that shows their image.
REFERENCE_ROLES = {"reference": "world/ref_cam", "reference-aux": "world/aux_cam"}
# Entities of the state lanes (rr.StateChange: rerun's state timeline view), the motion curves
# and the recording properties a search over many recordings reads.
STATES_ENTITY = "states"
MOTION_ENTITY = "motion/commanded"
AXES_ENTITY = "axes"
PROPERTIES_NAME = "acr"


def plane_annotation() -> rr.AnnotationContext:
    """Class 0 = no plane (transparent); 1..n = planes, colours spaced by the golden angle."""
    classes = [rr.ClassDescription(info=rr.AnnotationInfo(id=0, label="no plane", color=(0, 0, 0, 0)))]
    for i in range(1, ANNOTATED_PLANES + 1):
        r, g, b = colorsys.hsv_to_rgb((i * 0.618033988749895) % 1.0, 0.85, 1.0)
        classes.append(rr.ClassDescription(info=rr.AnnotationInfo(
            id=i, label=f"plane {i}", color=(int(r * 255), int(g * 255), int(b * 255), 255))))
    return rr.AnnotationContext(classes)


def class_ids(labels: np.ndarray) -> np.ndarray:
    """Plane ids -> annotation class ids (0 stays 0; ids beyond the palette wrap around), 8 bit:
    the palette has ANNOTATED_PLANES < 256 classes, and a label image is half the size of uint16."""
    ids = np.asarray(labels, dtype=np.int64)
    return np.where(ids > 0, (ids - 1) % ANNOTATED_PLANES + 1, 0).astype(np.uint8)


def encoded_image(image: np.ndarray, *, lossless: bool = False, opacity: float | None = None,
                  draw_order: float | None = None) -> rr.EncodedImage:
    """``image`` (BGR, BGRA or grey, as OpenCV holds it) as an rr.EncodedImage: an 8-bit photograph
    as JPEG at JPEG_QUALITY, anything else (``lossless``, 16-bit, an alpha channel) as PNG."""
    img = np.ascontiguousarray(image)
    jpeg = not lossless and img.dtype == np.uint8 and (img.ndim == 2 or img.shape[2] == 3)
    if img.dtype not in (np.uint8, np.uint16):
        img = np.clip(img, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg" if jpeg else ".png", img,
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if jpeg else [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise ValueError(f"cannot encode a {img.dtype} image of shape {img.shape}")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg" if jpeg else "image/png",
                           opacity=opacity, draw_order=draw_order)
