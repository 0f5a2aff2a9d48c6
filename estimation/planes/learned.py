"""Learned plane source: a user-supplied ONNX instance segmenter run with onnxruntime on the CPU.

The model contract (input "image" 1x3xHxW float32 RGB in [0,1]; output 1xKxhxw logits with
channel 0 = no plane, or an integer label map) is documented in README.md beside this file.
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from ..camera_model import Intrinsics
from ..errors import InputError
from ..types import Matches, PlaneSegmentation, View
from .base import PlaneConfig, PlaneSource, erode, label_scale, label_shape
from .multi_homography import clean_labels

log = logging.getLogger(__name__)

INPUT_NAME = "image"


class LearnedPlaneSource(PlaneSource):
    name = "learned"

    def __init__(self, config: PlaneConfig) -> None:
        import onnxruntime as ort  # imported here: only this source needs it

        self.config = config
        path = Path(config.model_path)
        if not config.model_path or not path.is_file():
            raise InputError(f"planes: ONNX model file not found: '{config.model_path}' (config key model_path)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2   # the rig computer has 2 cores
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own pybind types (InvalidProtobuf, Fail, ...)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"planes: cannot load ONNX model '{path}': {first[:200]}") from None
        inputs = {i.name: i for i in self.session.get_inputs()}
        if INPUT_NAME not in inputs:
            raise InputError(f"planes: ONNX model '{path}' has no input named '{INPUT_NAME}' (has: {', '.join(inputs)})")
        shp = inputs[INPUT_NAME].shape
        if len(shp) != 4 or shp[1] not in (3, "3"):
            raise InputError(f"planes: ONNX model '{path}' input '{INPUT_NAME}' must be 1x3xHxW, got {shp}")
        # Fixed spatial size if the model declares integers, else run at label resolution.
        self.fixed_hw = (shp[2], shp[3]) if isinstance(shp[2], int) and isinstance(shp[3], int) else None
        self.output_name = self.session.get_outputs()[0].name
        self.path = path

    def segment(self, view: View, intrinsics: Intrinsics, *, partner: View | None = None,
                matches: Matches | None = None) -> PlaneSegmentation:
        img = view.image
        h, w = img.shape[:2]
        if (intrinsics.width, intrinsics.height) != (w, h):
            raise InputError(f"planes: image {w}x{h} does not match intrinsics {intrinsics.width}x{intrinsics.height}")
        s = label_scale(w, h, self.config.label_max_side)
        shape = label_shape(w, h, s)
        run_hw = self.fixed_hw or shape
        x = _to_rgb01(img, run_hw)
        try:
            out = self.session.run([self.output_name], {INPUT_NAME: x})[0]
        except Exception as exc:
            raise InputError(f"planes: ONNX model '{self.path}' failed on a {run_hw[1]}x{run_hw[0]} input: "
                             f"{str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__}") from None
        labels = _labels_from_output(np.asarray(out), self.path)
        if labels.shape != shape:
            labels = cv2.resize(labels.astype(np.uint16), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
        labels = clean_labels(labels.astype(np.int16), self.config)
        return erode(PlaneSegmentation(labels, s, "learned"), self.config.erosion_px)


def _to_rgb01(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if image.dtype not in (np.uint8, np.uint16):
        raise InputError(f"image: dtype must be uint8 or uint16, got {image.dtype}")
    top = 255.0 if image.dtype == np.uint8 else 65535.0
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        rgb = np.repeat(image.reshape(image.shape[0], image.shape[1], 1), 3, axis=2)
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        rgb = image[:, :, 2::-1]  # BGR(A) -> RGB
    else:
        raise InputError(f"image: expected HxW or HxWx3/4, got shape {image.shape}")
    rgb = np.ascontiguousarray(rgb).astype(np.float32) / top
    if rgb.shape[:2] != tuple(hw):
        rgb = cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None])


def _labels_from_output(out: np.ndarray, path: Path) -> np.ndarray:
    """1xKxhxw float logits -> argmax (K > 1); 1x1xhxw / 1xhxw / hxw -> integer label map."""
    if out.ndim == 4 and out.shape[0] == 1 and out.shape[1] > 1 and np.issubdtype(out.dtype, np.floating):
        return np.argmax(out[0], axis=0).astype(np.int16)
    a = out.reshape(out.shape[-2:]) if out.ndim >= 2 and int(np.prod(out.shape[:-2])) == 1 else None
    if a is None:
        raise InputError(f"planes: ONNX model '{path}' output has shape {out.shape}; expected 1xKxhxw or a label map")
    if np.issubdtype(a.dtype, np.floating):
        a = np.rint(a)
    if a.min() < 0 or a.max() > 255:
        raise InputError(f"planes: ONNX model '{path}' label map values outside 0..255")
    return a.astype(np.int16)
