"""A GenICam machine-vision camera through ``harvesters`` (extra ``genicam``) and the camera
maker's GenTL producer (a ``.cti`` file, configured as ``cti``).

The camera runs in hardware-trigger mode (``TriggerMode = On``, ``TriggerSelector =
FrameStart``, ``TriggerSource`` from the config, default ``Line1``): the trigger board's pulse
starts each exposure and the frame is fetched from the stream. Features are GenICam SFNC names
set on the remote device's node map, read back and reported if refused (e.g.
``{ ExposureTime = 8000.0, Gain = 0.0, BalanceWhiteAuto = "Off" }``; ExposureTime in us, Gain in dB
as SFNC defines them).

Library calls used (harvesters 1.4): ``Harvester.add_file``, ``update``, ``device_info_list``,
``create``, ``ImageAcquirer.remote_device.node_map``, ``start``, ``fetch(timeout=)``,
``try_fetch(timeout=)``, ``Buffer.payload.components[0]`` (``data``, ``width``, ``height``,
``num_components_per_pixel``), ``Buffer.queue``, ``stop``, ``destroy``, ``Harvester.reset``.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np

from .camera import FrameSource
from .camera_dslr import load_binding
from .camera_settings import SettingsReport
from .errors import CaptureError, NotSupportedError
from .trigger import TriggerResult

log = logging.getLogger(__name__)

FETCH_SLICE_S: Final = 0.2           # fetches in slices so that a shutdown is noticed
READBACK_REL_TOL: Final = 1e-3       # float features are quantised by the device (e.g. 1 us steps)
DRAIN_MAX_BUFFERS: Final = 16


class GenICamSource(FrameSource):
    """``harvester_cls``: harvesters.core.Harvester (tests pass a scripted stand-in)."""

    def __init__(self, cti: str | Path, *, serial_number: str = "", trigger_source: str = "Line1",
                 features: Mapping[str, Any] | None = None, harvester_cls: Any = None) -> None:
        if harvester_cls is None:
            harvester_cls = load_binding("harvesters.core", "genicam").Harvester
        self.name = f"GenICam camera {serial_number or '(first found)'}"
        self._closed = False
        self._base_exposure_us: float | None = None     # ExposureTime at the first bracket
        self._h = harvester_cls()
        self._ia = None
        try:
            if not Path(cti).is_file():
                raise CaptureError(f"GenTL producer {cti} not found (the camera maker's .cti file)", device=self.name)
            self._h.add_file(str(cti))
            self._h.update()
            infos = list(self._h.device_info_list)
            if not infos:
                raise CaptureError(f"no GenICam device found through {cti}", device=self.name)
            self._ia = self._h.create({"serial_number": serial_number} if serial_number else 0)
            nodes = self._ia.remote_device.node_map
            self.settings = self._apply(nodes, {"TriggerSelector": "FrameStart", "TriggerMode": "On",
                                                "TriggerSource": trigger_source, **dict(features or {})})
            for essential in ("TriggerMode", "TriggerSource"):
                if essential in self.settings.refused:
                    raise CaptureError(f"cannot use hardware trigger: {essential} "
                                       f"{self.settings.refused[essential]}", device=self.name)
            self.settings.log_refused(self.name)
            self._ia.start()
        except BaseException:
            self.shutdown()
            raise

    @staticmethod
    def _apply(nodes: Any, wanted: Mapping[str, Any]) -> SettingsReport:
        applied: dict[str, Any] = {}
        refused: dict[str, str] = {}
        for name, value in wanted.items():
            node = getattr(nodes, name, None)
            if node is None:
                refused[name] = "this camera has no such feature"
                continue
            try:
                node.value = value
                got = node.value
            except Exception as exc:       # genicam raises its own AccessException, OutOfRangeException, ...
                refused[name] = f"refused {value!r}: {type(exc).__name__}: {exc}"
                continue
            same = (abs(float(got) - float(value)) <= READBACK_REL_TOL * max(1.0, abs(float(value)))
                    if isinstance(value, (int, float)) and not isinstance(value, bool) else got == value)
            if same:
                applied[name] = got
            else:
                refused[name] = f"asked {value!r}, the camera reads back {got!r}"
        return SettingsReport(applied, refused)

    def set_exposure_scale(self, scale: float) -> float:
        """ExposureTime = its value at start (the configured one) times ``scale``, read back; in
        hardware-trigger mode the next pulse exposes with it."""
        node = getattr(self._ia.remote_device.node_map, "ExposureTime", None)
        if node is None:
            raise NotSupportedError("this camera has no ExposureTime feature", device=self.name)
        if self._base_exposure_us is None:
            self._base_exposure_us = float(node.value)
        report = self._apply(self._ia.remote_device.node_map, {"ExposureTime": self._base_exposure_us * scale})
        if "ExposureTime" not in report.applied:
            raise NotSupportedError(f"exposure not set: {report.refused['ExposureTime']}", device=self.name)
        return float(report.applied["ExposureTime"]) / self._base_exposure_us

    def arm(self) -> object:
        """Return buffers filled before the trigger (a stray pulse) to the stream."""
        for _ in range(DRAIN_MAX_BUFFERS):
            buf = self._ia.try_fetch(timeout=0.0)
            if buf is None:
                break
            log.warning("%s: dropping a frame taken before the trigger", self.name)
            buf.queue()
        return None

    def wait_frame(self, token: object, trigger: TriggerResult, deadline: float) -> np.ndarray:
        while not self._closed:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CaptureError(f"no frame after trigger {trigger.count} before the deadline (TriggerSource "
                                   "wired to the trigger board's output?)", device=self.name)
            buf = self._ia.try_fetch(timeout=min(remaining, FETCH_SLICE_S))
            if buf is None:
                continue
            try:
                return self._image(buf.payload.components[0])
            finally:
                buf.queue()
        raise CaptureError("source shut down while waiting", device=self.name)

    def _image(self, c: Any) -> np.ndarray:
        """The component as uint8 grey or BGR (copied: the buffer goes back to the stream)."""
        channels = int(getattr(c, "num_components_per_pixel", 1) or 1)
        a = np.asarray(c.data)
        shape = (int(c.height), int(c.width)) + ((channels,) if channels > 1 else ())
        if a.size != int(np.prod(shape)):
            raise CaptureError(f"frame of {a.size} values for {c.width}x{c.height}x{channels}", device=self.name)
        if a.dtype != np.uint8:       # Mono12/16 would need the format's bit alignment: not guessed here
            raise CaptureError(f"pixel format {getattr(c, 'data_format', '?')} is not 8-bit: set "
                               "features.PixelFormat = \"Mono8\" (or \"BGR8\")", device=self.name)
        a = a.reshape(shape)
        if channels == 3 and str(getattr(c, "data_format", "")).startswith("RGB"):
            return cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
        return a.copy()

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        ia = self._ia
        steps = [("stop", ia.stop), ("destroy", ia.destroy)] if ia is not None else []
        for step, call in [*steps, ("reset", self._h.reset)]:
            try:
                call()
            except Exception as exc:       # each step isolated: a failed stop still destroys and resets
                log.warning("%s: %s: %s", self.name, step, exc)
