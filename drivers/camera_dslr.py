"""A tethered DSLR through libgphoto2 (the python binding ``gphoto2``, extra ``dslr``).

The trigger board fires the shutter through the camera's remote socket (as for every source of
drivers/camera.py); the camera then announces the new file on USB (``GP_EVENT_FILE_ADDED``), which
is downloaded, decoded and deleted from the card (``keep_on_card`` keeps it). Configure the camera
to write JPEG (``settings.imageformat``): OpenCV cannot decode RAW. Exposure settings are
libgphoto2's config names and the camera's own value strings (``gphoto2 --list-config`` and
``--get-config NAME`` show them), e.g. ``{ iso = "100", shutterspeed = "1/125", aperture = "8" }``;
each is checked against the camera's choices, written, read back, and reported if refused.

Library calls used (python-gphoto2 2.x): ``Camera``, ``init``, ``get_config``, ``set_config``,
``CameraWidget.get_child_by_name/get_value/set_value/get_choices/get_readonly``,
``wait_for_event``, ``file_get``, ``CameraFile.get_data_and_size``, ``file_delete``, ``exit``.
"""
from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Mapping
from typing import Any, Final

import cv2
import numpy as np

from acr.estimation.errors import InputError
from acr.fileio.limits import decode_image

from .camera import FrameSource
from .camera_settings import SettingsReport, check_choice
from .errors import CaptureError, DriverConfigError
from .trigger import TriggerResult

log = logging.getLogger(__name__)

# A 25 MB JPEG over USB 2 takes ~1 s; events are polled in slices this long so that a shutdown
# is noticed (wait_for_event blocks inside libgphoto2).
EVENT_SLICE_MS: Final = 200
DRAIN_MAX_EVENTS: Final = 100        # stale events before a trigger (a busy camera queues a few)


def load_binding(name: str, extra: str) -> Any:
    """The optional binding module, or a config error saying which extra installs it."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise DriverConfigError(f"the '{name}' binding is not installed ({exc}): pip install 'acr[{extra}]'") from None


class GPhoto2Source(FrameSource):
    """``port``: a libgphoto2 port ("usb:001,004"; "" = the first camera found). ``gp``: the
    binding module (tests pass a scripted stand-in; default: ``import gphoto2``)."""

    def __init__(self, *, port: str = "", settings: Mapping[str, Any] | None = None, keep_on_card: bool = False,
                 gp: Any = None) -> None:
        self.gp = gp if gp is not None else load_binding("gphoto2", "dslr")
        self.name = f"DSLR {port or '(first found)'} (libgphoto2)"
        self.keep_on_card = keep_on_card
        self._closed = False
        self.camera = self.gp.Camera()
        try:
            if port:
                ports = self.gp.PortInfoList()
                ports.load()
                self.camera.set_port_info(ports[ports.lookup_path(port)])
            self.camera.init()
        except self.gp.GPhoto2Error as exc:
            raise CaptureError(f"libgphoto2 finds no usable camera ({exc}); check the USB cable, power, and "
                               "that no other program (gvfs, a file manager) holds it", device=self.name) from None
        try:
            self.settings = self._apply(dict(settings or {}))
        except BaseException:
            self.shutdown()
            raise
        self.settings.log_refused(self.name)

    # -- settings ---------------------------------------------------------------------------
    def _apply(self, wanted: dict[str, Any]) -> SettingsReport:
        gp = self.gp
        if not wanted:
            return SettingsReport()
        refused: dict[str, str] = {}
        config = self.camera.get_config()
        for name, value in wanted.items():
            value = str(value)
            try:
                widget = config.get_child_by_name(name)
            except gp.GPhoto2Error:
                refused[name] = "this camera has no such setting"
                continue
            if widget.get_readonly():
                refused[name] = "read-only on this camera (check the mode dial: M for exposure settings)"
                continue
            choices = list(widget.get_choices()) if widget.get_type() in (gp.GP_WIDGET_RADIO, gp.GP_WIDGET_MENU) else []
            why = check_choice(name, value, choices)
            if why:
                refused[name] = why
                continue
            widget.set_value(value)
        try:
            self.camera.set_config(config)
        except gp.GPhoto2Error as exc:
            raise CaptureError(f"the camera refused the settings ({exc})", device=self.name) from None
        back = self.camera.get_config()
        applied: dict[str, Any] = {}
        for name, value in wanted.items():
            if name in refused:
                continue
            got = back.get_child_by_name(name).get_value()
            if str(got) != str(value):
                refused[name] = f"asked '{value}', the camera reads back '{got}'"
            else:
                applied[name] = got
        return SettingsReport(applied, refused)

    # -- frames -----------------------------------------------------------------------------
    def arm(self) -> object:
        """Drop events (and files) announced before the trigger: they are not its image."""
        gp = self.gp
        for _ in range(DRAIN_MAX_EVENTS):
            kind, data = self.camera.wait_for_event(0)
            if kind == gp.GP_EVENT_TIMEOUT:
                break
            if kind == gp.GP_EVENT_FILE_ADDED:
                log.warning("%s: dropping %s/%s taken before the trigger", self.name, data.folder, data.name)
                self._delete(data.folder, data.name)
        return None

    def wait_frame(self, token: object, trigger: TriggerResult, deadline: float) -> np.ndarray:
        gp = self.gp
        while not self._closed:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms <= 0:
                raise CaptureError(f"no file from the camera after trigger {trigger.count} before the deadline "
                                   "(is the remote cable plugged, the camera awake, focus found?)", device=self.name)
            try:
                kind, data = self.camera.wait_for_event(min(remaining_ms, EVENT_SLICE_MS))
            except gp.GPhoto2Error as exc:
                raise CaptureError(f"lost the camera while waiting ({exc})", device=self.name) from None
            if kind == gp.GP_EVENT_FILE_ADDED:
                return self._download(data.folder, data.name)
        raise CaptureError("source shut down while waiting", device=self.name)

    def _download(self, folder: str, name: str) -> np.ndarray:
        gp = self.gp
        try:
            cam_file = self.camera.file_get(folder, name, gp.GP_FILE_TYPE_NORMAL)
            data = memoryview(cam_file.get_data_and_size())
        except gp.GPhoto2Error as exc:
            raise CaptureError(f"download of {folder}/{name} failed ({exc})", device=self.name) from None
        self._delete(folder, name)
        try:
            return decode_image(np.frombuffer(data, np.uint8), name, cv2.IMREAD_COLOR)
        except InputError as exc:
            raise CaptureError(f"{exc} (RAW? set imageformat to a JPEG setting)", device=self.name) from None

    def _delete(self, folder: str, name: str) -> None:
        if self.keep_on_card:
            return
        try:
            self.camera.file_delete(folder, name)
        except self.gp.GPhoto2Error as exc:     # a full card shows up later as a capture error
            log.warning("%s: could not delete %s/%s from the card: %s", self.name, folder, name, exc)

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.camera.exit()
        except self.gp.GPhoto2Error as exc:
            log.warning("%s: exit: %s", self.name, exc)
