"""The twin's frame source: renders the virtual stage's true camera pose at the trigger instant.

Plugs into ``drivers.camera.TriggeredCamera`` like any hardware frame source.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

import numpy as np

from acr.drivers.camera import FrameSource
from acr.drivers.errors import CaptureError, NotSupportedError
from acr.drivers.trigger import TriggerResult
from acr.estimation.geometry import Pose

log = logging.getLogger(__name__)


class TwinFrameSource(FrameSource):
    """Renders the twin's scene at the true camera pose of the trigger instant.

    Wire ``on_trigger`` as the trigger board emulator's callback: it snapshots
    ``true_T_world_cam()`` (camera -> world, X_world = R X_cam + t) and the lighting epoch at the
    pulse, and a worker thread renders ``render(T_world_cam, epoch, seed)`` with seed = the
    trigger count. Only the image of the awaited count is returned.
    """

    def __init__(self, render: Callable[[Pose, int, int], np.ndarray], true_T_world_cam: Callable[[], Pose],
                 epoch: Callable[[], int], *, seed_offset: int = 0,
                 render_at_exposure: Callable[[Pose, int, int, float], np.ndarray] | None = None) -> None:
        self.name = "twin renderer"
        self._render = render
        self._render_at_exposure = render_at_exposure    # None: the exposure cannot be set
        self._exposure_scale = 1.0
        self._pose = true_T_world_cam
        self._epoch = epoch
        self._seed_offset = int(seed_offset)
        self._cond = threading.Condition()
        self._done: dict[int, np.ndarray] = {}
        self._failed: dict[int, str] = {}
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._stopped = False
        self.poses: dict[int, Pose] = {}         # T_world_cam per trigger count (the latest few)
        self._thread = threading.Thread(target=self._run, name="twin-render", daemon=True)
        self._thread.start()

    def set_exposure_scale(self, scale: float) -> float:
        """The exposure of the next triggers, times the camera's (snapshotted at each pulse)."""
        if self._render_at_exposure is None:
            raise NotSupportedError("this twin frame source renders at one exposure", device=self.name)
        with self._cond:
            self._exposure_scale = float(scale)
        return float(scale)

    def on_trigger(self, count: int, board_time_s: float) -> None:
        T_world_cam = self._pose()
        epoch = self._epoch()
        with self._cond:
            self.poses[count] = T_world_cam
            for old in [c for c in self.poses if c < count - 8]:
                del self.poses[old]
            scale = self._exposure_scale
        self._jobs.put((count, T_world_cam, epoch, scale))

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            count, T_world_cam, epoch, scale = job
            try:
                if scale != 1.0:              # only set_exposure_scale, which needs the renderer, changes it
                    image = self._render_at_exposure(T_world_cam, epoch, count + self._seed_offset, scale)
                else:
                    image = self._render(T_world_cam, epoch, count + self._seed_offset)
                with self._cond:
                    self._done = {c: im for c, im in self._done.items() if c > count - 4}
                    self._done[count] = image
                    self._cond.notify_all()
            except Exception as exc:     # stored and raised on the capturing thread
                log.exception("twin render failed")
                with self._cond:
                    self._failed[count] = f"{type(exc).__name__}: {exc}"
                    self._cond.notify_all()

    def wait_frame(self, token: object, trigger: TriggerResult, deadline: float) -> np.ndarray:
        with self._cond:
            while True:
                if trigger.count in self._done:
                    return self._done.pop(trigger.count)
                if trigger.count in self._failed:
                    raise CaptureError(f"render of trigger {trigger.count} failed: {self._failed.pop(trigger.count)}",
                                       device=self.name)
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stopped:
                    raise CaptureError(f"no image for trigger {trigger.count} before the deadline", device=self.name)
                self._cond.wait(remaining)

    def shutdown(self) -> None:
        with self._cond:
            if self._stopped:
                return
            self._stopped = True
            self._cond.notify_all()
        self._jobs.put(None)
        self._thread.join(timeout=5.0)
