"""Cameras: a trigger board fires the shutter, a frame source delivers the image it took.

``Camera`` is the interface the rig uses; ``TriggeredCamera`` composes a ``TriggerBoard`` with
one ``FrameSource``:
- ``V4L2Source``: an OpenCV/V4L2 device read by a thread that keeps only the latest frame;
- ``HotFolderSource``: files written by a tethered-DSLR tool (gphoto2 --capture-tethered, or a
  vendor tool) into a folder; a new file counts once its size and mtime stop changing.
The digital twin's frame source lives in ``twin/camera.py``.

A frame carries the trigger's board timestamp and count. Every source accepts only an image
taken after the trigger: one that does not arrive in time is a CaptureError, never a stale image.
"""
from __future__ import annotations

import abc
import logging
import os
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Mapping

import cv2
import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import InputError
from acr.fileio.limits import read_image

from .camera_settings import apply_capture_properties
from .errors import CaptureError, DriverConfigError, NotSupportedError
from .rig import Frame, TriggerPing, check_exposure_scale
from .trigger import DEFAULT_PULSE_US, TriggerBoard, TriggerResult

log = logging.getLogger(__name__)

# Hot folder: a DSLR over USB writes a 25 MB JPEG in ~0.5-2 s. Poll every 50 ms (bounded CPU:
# one scandir per poll) and accept a file after its size/mtime held for 2 polls (>= 100 ms).
HOT_FOLDER_POLL_S = 0.05
HOT_FOLDER_STABLE_POLLS = 2
HOT_FOLDER_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
V4L2_JOIN_S = 2.0                 # grab() returns at the next frame or the device read timeout
V4L2_RETRY_S = 0.1                # back-off after a failed grab
# After an exposure change a free-running device still delivers frames exposed before it (the
# driver's queue, typically 2-4 buffers): that many frames, or this long, are let through.
V4L2_EXPOSURE_SETTLE_FRAMES = 4
V4L2_EXPOSURE_SETTLE_S = 1.0


class FrameSource(abc.ABC):
    """Delivers the image taken by one trigger. ``arm`` is called just before the trigger."""

    name = "frame source"

    def arm(self) -> object:
        """Snapshot what exists before the trigger (returned token goes to wait_frame)."""
        return None

    @abc.abstractmethod
    def wait_frame(self, token: object, trigger: TriggerResult, deadline: float) -> np.ndarray:
        """Block until the triggered image is there (``deadline`` on time.monotonic())."""

    def set_exposure_scale(self, scale: float) -> float:
        """Expose the next triggers ``scale`` times as long as configured; returns the scale the
        camera took (read back). NotSupportedError when the source cannot set its exposure."""
        raise NotSupportedError(f"{self.name} cannot set the camera's exposure")

    def shutdown(self) -> None:
        """Idempotent release of the source."""


class Camera(abc.ABC):
    """A triggered camera. Image pixel coordinates are full resolution (``intrinsics``)."""

    _camera_shut_down = False

    @abc.abstractmethod
    def capture(self, timeout: float = 10.0) -> Frame:
        """Trigger and return the fresh frame; CaptureError if none arrives within ``timeout`` s."""

    def capture_exposure(self, scale: float, timeout: float = 10.0) -> Frame:
        """One frame at ``scale`` times the configured exposure (drivers/rig.py Rig.capture_exposure)."""
        raise NotSupportedError(f"{type(self).__name__} cannot set its exposure")

    @property
    @abc.abstractmethod
    def intrinsics(self) -> Intrinsics: ...

    def ping_trigger(self) -> TriggerPing:
        """Ping the trigger board that fires this camera; NotSupportedError without one."""
        raise NotSupportedError(f"{type(self).__name__} has no trigger board")

    @abc.abstractmethod
    def _shutdown(self) -> None: ...

    def shutdown(self) -> None:
        if self._camera_shut_down:
            return
        self._camera_shut_down = True
        self._shutdown()

    def __enter__(self) -> "Camera":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


class TriggeredCamera(Camera):
    """Trigger board + frame source. Trigger errors propagate as the board's own errors
    (CommunicationError / DeviceFault name the board); a missing image is a CaptureError."""

    def __init__(self, trigger: TriggerBoard, source: FrameSource, intrinsics: Intrinsics, *,
                 pulse_us: int = DEFAULT_PULSE_US, exposure_s: float = 0.0, device: str = "camera") -> None:
        self.trigger_board = trigger
        self.source = source
        self._intrinsics = intrinsics
        self.pulse_us = int(pulse_us)
        self.exposure_s = float(exposure_s)
        self.device = device

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def capture(self, timeout: float = 10.0) -> Frame:
        if self._camera_shut_down:
            raise CaptureError("camera is shut down", device=self.device)
        deadline = time.monotonic() + timeout
        token = self.source.arm()
        trig = self.trigger_board.trigger(self.pulse_us)
        image = self.source.wait_frame(token, trig, deadline)
        h, w = image.shape[:2]
        if (w, h) != (self._intrinsics.width, self._intrinsics.height):
            raise CaptureError(f"{self.source.name} delivered {w}x{h}, intrinsics are "
                               f"{self._intrinsics.width}x{self._intrinsics.height}", device=self.device)
        return Frame(image=image, timestamp=trig.board_time_s, sequence=trig.count, exposure_s=self.exposure_s,
                     meta={"source": self.source.name, "host_time_s": trig.host_time_s})

    def capture_exposure(self, scale: float, timeout: float = 10.0) -> Frame:
        """The source's exposure set to ``scale`` times the configured one (read back), one
        capture, the configured exposure restored. ``exposure_s`` is the configured exposure
        times the scale read back (0 when the configured exposure is not known)."""
        scale = check_exposure_scale(scale)
        try:
            got = self.source.set_exposure_scale(scale)
            frame = self.capture(timeout)
        except NotSupportedError:
            # refused; a device that clamped the value may hold it: back to the configured one
            try:
                self.source.set_exposure_scale(1.0)
            except NotSupportedError:
                pass                      # a source without the control changed nothing
            raise
        except BaseException:
            self._restore_exposure()
            raise
        self._restore_exposure()
        return replace(frame, exposure_s=self.exposure_s * got, meta={**frame.meta, "exposure_scale": got})

    def _restore_exposure(self) -> None:
        try:
            self.source.set_exposure_scale(1.0)
        except NotSupportedError as exc:       # the next capture would be at the wrong exposure
            raise CaptureError(f"the configured exposure could not be restored: {exc}", device=self.device) from None

    def ping_trigger(self) -> TriggerPing:
        board = self.trigger_board
        t0 = time.monotonic()
        version = board.ping()
        round_trip = time.monotonic() - t0
        st = board.status()
        return TriggerPing(board.device, f"{version.protocol_major}.{version.protocol_minor}", version.firmware_build,
                           round_trip, st.trigger_count, st.uptime_s, st.output_fault)

    def _shutdown(self) -> None:
        try:
            self.source.shutdown()
        finally:
            self.trigger_board.shutdown()


# -- OpenCV / V4L2 ------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grabbed:
    image: np.ndarray
    host_time_s: float        # time.monotonic() when grab() returned
    index: int


class V4L2Source(FrameSource):
    """An OpenCV capture device read continuously by one thread; only the latest frame is kept.

    A frame is the trigger's when its grab completed after the trigger reply arrived (the
    camera is in external-trigger mode, or free-running at a rate well above the capture rate).
    ``open_capture`` builds the cv2.VideoCapture (default: ``cv2.VideoCapture(device, CAP_V4L2)``).
    """

    def __init__(self, device: int | str, *, width: int = 0, height: int = 0,
                 controls: Mapping[str, float] | None = None,
                 open_capture: Callable[[], "cv2.VideoCapture"] | None = None) -> None:
        self.name = f"video device {device}"
        if open_capture is None:
            def open_capture() -> "cv2.VideoCapture":
                cap = cv2.VideoCapture(device, cv2.CAP_V4L2) if isinstance(device, int) else cv2.VideoCapture(device)
                if width and height:
                    cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
                    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
                return cap
        self._cap = open_capture()
        if not self._cap.isOpened():
            raise CaptureError("cannot open the video device", device=self.name)
        # exposure, gain, white balance, focus lock: set, read back, refusals logged
        self.settings = apply_capture_properties(self._cap, controls or {})
        self.settings.log_refused(self.name)
        self._cond = threading.Condition()
        self._latest: _Grabbed | None = None
        self._error: str = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"v4l2-{device}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        index = 0
        while not self._stop.is_set():
            ok = self._cap.grab()            # blocks until the device delivers (no spinning)
            t = time.monotonic()
            if not ok:
                # A read timeout (external-trigger camera without a pulse) or an ended stream:
                # remembered for the error message, retried after a bounded back-off.
                with self._cond:
                    self._error = "grab failed (device timeout or end of stream)"
                self._stop.wait(V4L2_RETRY_S)
                continue
            ok, image = self._cap.retrieve()
            if not ok or image is None:
                continue
            index += 1
            with self._cond:
                self._latest = _Grabbed(image, t, index)
                self._error = ""
                self._cond.notify_all()

    def set_exposure_scale(self, scale: float) -> float:
        """Exposure = the configured ``exposure`` control times ``scale``, read back; then the
        frames exposed before the change are let through (V4L2_EXPOSURE_SETTLE_FRAMES)."""
        base = self.settings.applied.get("exposure")
        if not base:
            raise NotSupportedError("no manual exposure configured (the 'exposure' control), nothing to scale",
                                    device=self.name)
        report = apply_capture_properties(self._cap, {"exposure": base * scale})
        if "exposure" not in report.applied:
            raise NotSupportedError(f"exposure not set: {report.refused.get('exposure', 'refused')}", device=self.name)
        with self._cond:
            until = (self._latest.index if self._latest else 0) + V4L2_EXPOSURE_SETTLE_FRAMES
            self._cond.wait_for(lambda: self._latest is not None and self._latest.index >= until,
                                V4L2_EXPOSURE_SETTLE_S)
        return float(report.applied["exposure"]) / float(base)

    def arm(self) -> object:
        with self._cond:
            return self._latest.index if self._latest else 0

    def wait_frame(self, token: object, trigger: TriggerResult, deadline: float) -> np.ndarray:
        with self._cond:
            while True:
                g = self._latest
                if g is not None and g.index > int(token) and g.host_time_s >= trigger.host_time_s:
                    return g.image
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    why = f" (last device error: {self._error})" if self._error else ""
                    raise CaptureError(f"no frame after trigger {trigger.count} before the deadline{why}",
                                       device=self.name)
                self._cond.wait(remaining)

    def shutdown(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(V4L2_JOIN_S)       # grab() returns at the next frame or device timeout
        self._cap.release()


# -- hot folder ---------------------------------------------------------------------------
class HotFolderSource(FrameSource):
    """Image files appearing in ``folder`` (tethered DSLR). Waits by polling every
    HOT_FOLDER_POLL_S with Event.wait (interruptible by shutdown): a bounded, documented
    interval instead of inotify, which the stdlib does not offer. Hidden and partial files
    (``.*``, ``*.part``, ``*.tmp``) and other extensions are ignored; RAW files cannot be decoded
    by OpenCV, so configure the tool to write JPEG (gphoto2: --set-config imageformat=...)."""

    def __init__(self, folder: str | os.PathLike, *, extensions: tuple[str, ...] = HOT_FOLDER_EXTENSIONS,
                 poll_s: float = HOT_FOLDER_POLL_S, stable_polls: int = HOT_FOLDER_STABLE_POLLS) -> None:
        self.folder = Path(folder)
        self.name = f"hot folder {self.folder}"
        if not self.folder.is_dir():
            raise DriverConfigError("folder does not exist", device=self.name)
        if not 0.005 <= poll_s <= 1.0 or stable_polls < 1:
            raise DriverConfigError(f"poll_s={poll_s} outside [0.005, 1] or stable_polls={stable_polls} < 1",
                                    device=self.name)
        self.extensions = tuple(e.lower() for e in extensions)
        self.poll_s = poll_s
        self.stable_polls = stable_polls
        self._stop = threading.Event()

    def _scan(self) -> dict[str, tuple[int, int]]:
        out = {}
        with os.scandir(self.folder) as it:
            for e in it:
                n = e.name
                if n.startswith(".") or n.endswith((".part", ".tmp")) or not n.lower().endswith(self.extensions):
                    continue
                try:
                    st = e.stat()
                except FileNotFoundError:       # renamed away between listing and stat
                    continue
                if e.is_file():
                    out[n] = (st.st_mtime_ns, st.st_size)
        return out

    def arm(self) -> object:
        return self._scan()

    def wait_frame(self, token: object, trigger: TriggerResult, deadline: float) -> np.ndarray:
        before: dict[str, tuple[int, int]] = token  # type: ignore[assignment]
        seen: dict[str, tuple[tuple[int, int], int]] = {}   # name -> (stat, polls unchanged)
        undecodable = ""
        while True:
            now_files = self._scan()
            fresh = {n: s for n, s in now_files.items() if before.get(n) != s}
            for n, s in fresh.items():
                prev = seen.get(n)
                seen[n] = (s, prev[1] + 1 if prev and prev[0] == s else 0)
            ready = sorted((s[0][0], n) for n, s in seen.items()
                           if n in fresh and s[1] >= self.stable_polls and s[0][1] > 0)
            for _, n in ready:
                try:
                    return read_image(self.folder / n, cv2.IMREAD_COLOR)
                except InputError as exc:       # refused (too large, not an image) or undecodable
                    undecodable = f"{n} ({exc})"
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                why = f"; {undecodable} could not be decoded" if undecodable else ""
                raise CaptureError(f"no new complete image after trigger {trigger.count} before the deadline{why}",
                                   device=self.name)
            if self._stop.wait(min(self.poll_s, remaining)):
                raise CaptureError("source shut down while waiting", device=self.name)

    def shutdown(self) -> None:
        self._stop.set()


# -- digital twin -------------------------------------------------------------------------
